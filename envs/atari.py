"""Atari 2600 games through ale-py with the DQN preprocessing of Mnih et al. (2015) (thesis 5.2.1).

The pipeline, innermost first:

1. ``ale_py.env.AtariEnv`` at one emulator frame per step, the minimal action set, no sticky
   actions unless ``sticky`` > 0 (Machado et al. 2018 use 0.25), at most ``max_frames`` frames
   per episode (108 000 = 30 minutes of play; the episode is then *truncated*).
2. :class:`DQNPreprocessing`: 1..``noop_max`` no-op frames after every reset, each action
   repeated ``frame_skip`` times with the TRUE game rewards summed, the observation is the
   pixel-wise maximum of the last two raw RGB frames (to remove the flicker of sprites drawn on
   alternate frames), converted to luminance and area-resized to 84 x 84 uint8.
3. :class:`LifeLossInfo`: ``info["life_lost"] = True`` on the step a life is lost. The episode
   goes on: the training loop makes that step terminal for learning only
   (``AtariDQNConfig.terminal_on_life_loss``), so the stored return is the real game score.
   Optional (``fire=1``, off by default as in Mnih et al.): :class:`FireAtLifeStart` presses
   FIRE at the start of every life, as baselines' ``FireResetEnv`` (with its EpisodicLifeEnv)
   does; in games such as Breakout nothing happens until FIRE, so a greedy policy that never
   fires plays the whole 108 000 frames of an episode scoring 0.
4. gymnasium's ``FrameStackObservation``: the last 4 frames, shape (4, 84, 84) uint8; at reset
   the first frame is repeated (``padding_type="reset"``).

This follows openai/baselines ``atari_wrappers`` (NoopResetEnv + MaxAndSkipEnv + WarpFrame +
FrameStack), the preprocessing code the thesis cites, except that the reward is *not* clipped
here (the agent clips it for learning, ``reward_clip``) and a lost life does not end the episode.
gymnasium's ``AtariPreprocessing`` is not used: it max-pools grayscale frames rather than RGB
ones, ends the episode on a lost life when asked for life-loss terminals, and needs OpenCV.
"""

from __future__ import annotations

from functools import cache
from typing import TYPE_CHECKING, Any, Literal, SupportsFloat, cast

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import FrameStackObservation

if TYPE_CHECKING:
    from ale_py.env import AtariEnv

#: The 21 games of thesis 5.2.1: short name -> (ale-py ROM id, |A| of the minimal action set).
THESIS_GAMES: dict[str, tuple[str, int]] = {
    "Alien": ("alien", 18),
    "Amidar": ("amidar", 10),
    "BankHeist": ("bank_heist", 18),
    "BeamRider": ("beam_rider", 9),
    "Breakout": ("breakout", 4),
    "Enduro": ("enduro", 9),
    "Freeway": ("freeway", 3),
    "Frostbite": ("frostbite", 18),
    "Gravitar": ("gravitar", 18),
    "MontezumaRevenge": ("montezuma_revenge", 18),
    "Pitfall": ("pitfall", 18),
    "Pong": ("pong", 6),
    "PrivateEye": ("private_eye", 18),
    "Qbert": ("qbert", 6),
    "Seaquest": ("seaquest", 18),
    "Solaris": ("solaris", 18),
    "SpaceInvaders": ("space_invaders", 6),
    "Tutankham": ("tutankham", 8),
    "Venture": ("venture", 18),
    "WizardOfWor": ("wizard_of_wor", 10),
    "Zaxxon": ("zaxxon", 18),
}

SCREEN_SIZE = 84
FRAME_STACK = 4
FRAME_SKIP = 4
NOOP_MAX = 30
MAX_FRAMES = 108_000  # emulator frames per episode (ale-py's v5 default, Machado et al. 2018)
NOOP = 0  # action 0 of every minimal action set is NOOP

#: ITU-R BT.601 luma in OpenCV's 14-bit fixed point (its RGB2GRAY, which baselines' WarpFrame
#: uses): Y = (4899 R + 9617 G + 1868 B + 2^13) >> 14, i.e. 0.299 R + 0.587 G + 0.114 B rounded.
LUMA_FIXED = (4899, 9617, 1868)
LUMA_SHIFT = 14


def gym_id(game: str) -> str:
    """The gymnasium id pnoise registers a game under, e.g. 'pnoise/Pong-v0'."""
    return f"pnoise/{game}-v0"


def register_atari(game: str, rom: str) -> str:
    """Register ``game`` (ale-py ROM id ``rom``) with the DQN preprocessing; returns its gym id."""
    env_id = gym_id(game)
    if env_id not in gym.registry:
        gym.register(id=env_id, entry_point="envs.atari:make_atari_env", kwargs={"game": rom})
    return env_id


@cache
def ale_game_of(ale_id: str) -> str | None:
    """The ROM id behind an ale-py id like 'ALE/Pong-v5', or None when ``ale_id`` is not an
    ale-py pixel (RGB) environment."""
    if not ale_id.startswith("ALE/"):
        return None
    import ale_py

    gym.register_envs(ale_py)
    spec = gym.registry.get(ale_id)
    if spec is None or "game" not in spec.kwargs or spec.kwargs.get("obs_type", "rgb") != "rgb":
        return None
    return str(spec.kwargs["game"])


def luma(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (H, W) uint8 luminance (OpenCV's fixed-point RGB2GRAY)."""
    wide = rgb.astype(np.uint32)
    r, g, b = LUMA_FIXED
    y = wide[..., 0] * r + wide[..., 1] * g + wide[..., 2] * b + (1 << (LUMA_SHIFT - 1))
    return (y >> LUMA_SHIFT).astype(np.uint8)


def area_taps(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray]:
    """The area-average downscale of a length-``n_in`` axis to ``n_out`` (OpenCV's INTER_AREA):
    output pixel i covers [i s, (i + 1) s) with s = n_in / n_out, and is the mean of the input
    pixels j over it, each weighted by its overlap |[j, j + 1) n [i s, (i + 1) s)| / s.

    Returns (index, weight), both (n_out, K): output i = sum_k weight[i, k] x[index[i, k]].
    Gathering a few taps is used instead of a dense matrix product, whose BLAS threads crawl on
    a busy machine.
    """
    scale = n_in / n_out
    lo = np.arange(n_out)[:, None] * scale
    j = np.arange(n_in)[None, :]
    weights = np.clip(np.minimum(lo + scale, j + 1) - np.maximum(lo, j), 0.0, None) / scale
    taps = int((weights > 0).sum(axis=1).max())
    index = np.zeros((n_out, taps), dtype=np.intp)
    weight = np.zeros((n_out, taps), dtype=np.float64)
    for i in range(n_out):
        (nonzero,) = np.nonzero(weights[i] > 0)
        index[i, : len(nonzero)] = nonzero
        index[i, len(nonzero) :] = nonzero[-1]  # padding taps carry weight 0
        weight[i, : len(nonzero)] = weights[i, nonzero]
    return index, weight


def ale_env(env: gym.Env) -> AtariEnv:
    """The ale-py ``AtariEnv`` under the wrappers of ``env``, one of this module's pipelines."""
    # Cast: gymnasium types ``unwrapped`` as a plain Env whatever it wraps.
    return cast("AtariEnv", env.unwrapped)


def to_uint8(x: np.ndarray) -> np.ndarray:
    """Round to the nearest integer (halves to even) and saturate to [0, 255]."""
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


class DQNPreprocessing(gym.Wrapper):
    """No-op starts, frame skip with summed rewards, max over the last two RGB frames, luminance,
    84 x 84 area resize (Mnih et al. 2015, "Methods: preprocessing"; thesis 5.2.1).

    ``reset`` plays 1..``noop_max`` NOOP frames (uniform, drawn from the env's seeded
    ``np_random``; ``info["noops"]`` says how many) and returns the last frame preprocessed.
    ``step`` repeats the action ``frame_skip`` times, stopping early at the end of the episode;
    the reward is the sum of the raw rewards (the true score); the observation is
    ``resize(luma(max(f_prev, f_last)))`` over the last two raw frames seen, which at an early
    end may include the previous step's last frame.
    """

    def __init__(
        self,
        env: gym.Env,
        noop_max: int = NOOP_MAX,
        frame_skip: int = FRAME_SKIP,
        screen_size: int = SCREEN_SIZE,
    ) -> None:
        super().__init__(env)
        if noop_max < 0 or frame_skip < 1 or screen_size < 1:
            raise ValueError("DQNPreprocessing needs noop_max >= 0, frame_skip >= 1 and screen_size >= 1")
        if ale_env(env).get_action_meanings()[NOOP] != "NOOP":
            raise ValueError("action 0 of this game is not NOOP")
        self.noop_max = noop_max
        self.frame_skip = frame_skip
        shape = env.observation_space.shape
        if shape is None:
            raise ValueError("DQNPreprocessing needs an image observation space")
        height, width = shape[:2]
        self.row_index, self.row_weight = area_taps(height, screen_size)
        self.col_index, self.col_weight = area_taps(width, screen_size)
        self.observation_space = gym.spaces.Box(0, 255, (screen_size, screen_size), np.uint8)
        self.last_frame: np.ndarray | None = None

    def preprocess(self, rgb: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB -> (84, 84) uint8: luminance as uint8, then the area resize
        (rows, then columns, in float64), rounded to the nearest integer."""
        gray = luma(rgb).astype(np.float64)
        rows = np.einsum("ikw,ik->iw", gray[self.row_index], self.row_weight)
        return to_uint8(np.einsum("ijk,jk->ij", rows[:, self.col_index], self.col_weight))

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        # "a random number of no-op actions (up to 30)" (Mnih et al. 2015); baselines: 1..30.
        noops = int(self.np_random.integers(1, self.noop_max + 1)) if self.noop_max > 0 else 0
        for _ in range(noops):
            obs, _, terminated, truncated, info = self.env.step(NOOP)
            if terminated or truncated:
                obs, info = self.env.reset()
        self.last_frame = obs
        return self.preprocess(obs), {**info, "noops": noops}

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict]:
        total = 0.0
        previous = self.last_frame
        terminated = truncated = False
        info: dict[str, Any] = {}
        for _ in range(self.frame_skip):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            previous, self.last_frame = self.last_frame, obs
            if terminated or truncated:
                break
        assert previous is not None and self.last_frame is not None, "step before reset"
        return self.preprocess(np.maximum(previous, self.last_frame)), total, terminated, truncated, info


class LifeLossInfo(gym.Wrapper):
    """``info["life_lost"] = True`` on the step the ALE's life counter drops (thesis 5.2.1:
    "during training, we further consider a state as terminal as soon as the agent loses a single
    life"). Unlike baselines' EpisodicLifeEnv and gymnasium's ``terminal_on_life_loss``, the
    episode does not end: the training loop cuts the TD target there, evaluation ignores it."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.lives = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        obs, info = self.env.reset(seed=seed, options=options)
        self.lives = ale_env(self.env).ale.lives()
        return obs, {**info, "life_lost": False}

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        lives = ale_env(self.env).ale.lives()
        lost = lives < self.lives
        self.lives = lives
        return obs, reward, terminated, truncated, {**info, "life_lost": lost}


@cache
def fire_action(game: str) -> int | None:
    """The index of FIRE in ``game``'s minimal action set (ale-py ROM id), or None."""
    import ale_py
    from ale_py import roms

    ale_py.ALEInterface.setLoggerMode(ale_py.LoggerMode.Error)  # no banner: errors stay one line
    ale = ale_py.ALEInterface()
    rom_path = roms.get_rom_path(game)
    if rom_path is None:
        raise ValueError(f"ale-py has no ROM {game!r}")
    ale.loadROM(rom_path)
    actions = list(ale.getMinimalActionSet())
    return actions.index(ale_py.Action.FIRE) if ale_py.Action.FIRE in actions else None


class FireAtLifeStart(gym.Wrapper):
    """Press FIRE after every reset and after every lost life (baselines' FireResetEnv; there a
    lost life is a reset, EpisodicLifeEnv). The FIRE step is part of the env: after a lost life
    its reward is added to that step's and the observation is the one after FIRE; after a reset
    the observation is the one after FIRE (its reward, 0 in Breakout's serve, is not counted)."""

    def __init__(self, env: gym.Env, fire: int) -> None:
        super().__init__(env)
        self.fire = fire

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        _, reset_info = self.env.reset(seed=seed, options=options)
        obs, _, terminated, truncated, info = self.env.step(self.fire)
        if terminated or truncated:  # (not seen in practice) start over without the FIRE
            return self.env.reset()
        return obs, {**reset_info, **info, "life_lost": False}

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if info.get("life_lost") and not (terminated or truncated):
            obs, fire_reward, terminated, truncated, info = self.env.step(self.fire)
            reward = float(reward) + float(fire_reward)
            info = {**info, "life_lost": True}
        return obs, reward, terminated, truncated, info


def make_atari_env(
    game: str,
    sticky: float = 0.0,
    fire: int = 0,
    noop_max: int = NOOP_MAX,
    frame_skip: int = FRAME_SKIP,
    screen_size: int = SCREEN_SIZE,
    frame_stack: int = FRAME_STACK,
    max_frames: int = MAX_FRAMES,
    render_mode: Literal["human", "rgb_array"] | None = None,
) -> gym.Env:
    """``game`` (an ale-py ROM id, e.g. 'pong') with the DQN preprocessing; observations
    (frame_stack, screen_size, screen_size) uint8; rewards are the true game score."""
    if not 0.0 <= sticky <= 1.0:
        raise ValueError(f"sticky must be a probability in [0, 1], got {sticky}")
    from ale_py.env import AtariEnv

    env: gym.Env = AtariEnv(
        game=game,
        obs_type="rgb",
        frameskip=1,
        repeat_action_probability=float(sticky),
        full_action_space=False,
        max_num_frames_per_episode=max_frames,
        render_mode=render_mode,
    )
    env = DQNPreprocessing(env, noop_max=noop_max, frame_skip=frame_skip, screen_size=screen_size)
    env = LifeLossInfo(env)
    if fire:
        fire_index = fire_action(game)
        if fire_index is None:
            raise ValueError(f"fire=1: {game} has no FIRE action")
        env = FireAtLifeStart(env, fire_index)
    return FrameStackObservation(env, frame_stack, padding_type="reset")
