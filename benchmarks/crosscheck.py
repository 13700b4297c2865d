"""Cross-check: pnoise's HER next to stable-baselines3's DDPG + ``HerReplayBuffer`` at matched settings.

    python benchmarks/crosscheck.py --env FetchReach-v4 --seeds 2 --steps 20000 --out reach.png
    python benchmarks/crosscheck.py --smoke        # 300 steps, 1 seed, FetchReach (the test's mode)

Both libraries train the same algorithm (DDPG + HER "future" k = 4) with the same networks, batch,
buffer, gamma, learning rates, tau, updates per env step, action noise (``--setup``: Gaussian, or
the HER reference's random actions plus Gaussian) and observation normalization, one env each, for
the same env steps and seeds; both are evaluated the same way: every epoch (``--epoch`` env steps)
``--eval-episodes`` noise-free episodes in a separate env, success = ``info["is_success"]`` at the
final step. pnoise runs through its own training loop (``resolve_config`` + ``Trainer`` into a
throwaway SQLite database; the curve is the stored ``eval_success_rate`` metric), SB3 through
``model.learn`` with an evaluation callback.

Prints a table of both success-rate curves per epoch (per seed and the mean), per-run timings,
and as its last line ``crosscheck <env> pnoise=<x> sb3=<y>`` (final success rates, mean over
seeds). ``--out FIG.png`` writes the curves as a figure and the numbers beside it (FIG.json).
What is matched and what is not: benchmarks/README.md, "Cross-check against stable-baselines3".
"""

from __future__ import annotations

import argparse
import json
import math
import sqlite3
import statistics
import tempfile
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any

ENVS = ("FetchReach-v4", "FetchPush-v4")
LIBRARIES = ("pnoise", "sb3")
GAMMA = 0.98
LEARNING_RATE = 1e-3  # actor and critic (SB3 has one rate for both; Table 5.4 sets 1e-3 for both)
REPLAY_K = 4  # HER "future", 4:1 (SB3: n_sampled_goal=4 -> her_ratio 0.8)
OBS_CLIP = 5.0  # normalized observations clipped to [-5, 5] in both
HORIZON = 50  # T of every Fetch task


@dataclass(frozen=True)
class Schedule:
    """The update schedule and the sizes it goes with, the same for both libraries."""

    batch_size: int
    buffer_size: int
    train_frequency: int  # env steps between trainings (SB3: train_freq)
    gradient_steps: int  # updates per training (SB3: gradient_steps)
    tau: float  # soft target update after every update, in both


SCHEDULES = {
    # Table 5.4 (pnoise's `her` defaults): 1 update of batch 128 per env step, tau 1e-3.
    "thesis": Schedule(128, 100_000, 1, 1, 1e-3),
    # The HER reference (baselines her, pnoise's `her-baselines`): 40 updates of batch 256 every 100
    # transitions. Its polyak 0.95 once per cycle cannot be set in SB3 (DDPG moves the targets after
    # every update), so both move them by 1 - 0.95^(1/40) per update: the same 0.95 per cycle.
    "baselines": Schedule(256, 1_000_000, 100, 40, 1.0 - 0.95 ** (1.0 / 40)),
}


@dataclass(frozen=True)
class Job:
    """One training run: a library, an env, a seed and the shared protocol."""

    library: str
    env: str
    seed: int
    steps: int
    epoch: int
    eval_episodes: int
    schedule: str
    setup: str = "thesis"
    pnoise_overrides: dict[str, Any] = field(default_factory=dict)
    keep: str | None = None  # a folder for pnoise's database (else a throwaway one)


@dataclass
class Curve:
    """What a run gives back: success rate per epoch, its wall time, its network sizes."""

    library: str
    seed: int
    steps: list[int]
    success: list[float]
    seconds: float
    env_steps: int
    parameters: tuple[int, int]  # (actor, critic)


@dataclass(frozen=True)
class Setup:
    """The networks and the exploration, the same for both libraries."""

    hidden: tuple[int, ...]  # ReLU layers of actor and critic
    random_eps: float  # probability of a uniformly random action (0: Gaussian noise only)
    sigma: float  # Gaussian action noise on the [-1, 1] actions


SETUPS = {
    # Table 5.4's 3 x 64 ReLU and N(0, 0.1^2) action noise (the random actions of its eps-Gaussian
    # explorer left out: SB3 has no such noise; `reference` adds them through random_action_ddpg).
    "thesis": Setup((64, 64, 64), 0.0, 0.1),
    # The HER reference (baselines her, experiment/config.py): 3 x 256 ReLU, random_eps 0.3,
    # noise_eps 0.2 (pnoise's eps-gaussian explorer with eps 0.3, sigma 0.2).
    "reference": Setup((256, 256, 256), 0.3, 0.2),
}


def learning_starts(schedule: Schedule) -> int:
    """The env step after which both train: pnoise trains once its replay holds a batch of
    transitions of complete episodes, SB3's HER buffer needs complete episodes too."""
    episodes = math.ceil(schedule.batch_size / HORIZON)
    starts = episodes * HORIZON
    # pnoise trains only at multiples of train_frequency.
    return math.ceil(starts / schedule.train_frequency) * schedule.train_frequency


# --- pnoise -------------------------------------------------------------------------------------


def pnoise_settings(job: Job) -> dict[str, Any]:
    """The ``--set`` overrides of the matched pnoise run (the `her` agent, `gaussian` explorer)."""
    s, setup = SCHEDULES[job.schedule], SETUPS[job.setup]
    return {
        "agent.num_envs": 1,  # SB3 runs one env
        "agent.actor_hidden_sizes": list(setup.hidden),
        "agent.critic_hidden_sizes": list(setup.hidden),
        "agent.critic_action_layer": 1,  # SB3's critic takes obs || action at its input
        "agent.layer_norm": False,  # SB3's MlpPolicy has none (pnoise's Table 5.4 default: on)
        "agent.action_l2": 0.0,  # SB3 has no action penalty (pnoise's HER default: 1.0)
        "agent.clip_return": False,  # SB3 does not clip TD targets (pnoise's HER default: clipped)
        "agent.critic_l2": 0.0,
        "agent.gamma": GAMMA,
        "agent.actor_learning_rate": LEARNING_RATE,
        "agent.critic_learning_rate": LEARNING_RATE,
        "agent.batch_size": s.batch_size,
        "agent.buffer_size": s.buffer_size,
        "agent.train_frequency": s.train_frequency,
        "agent.gradient_steps_per_train": s.gradient_steps,
        "agent.target_update": "update",
        "agent.tau": s.tau,
        "agent.replay_strategy": "future",
        "agent.replay_k": float(REPLAY_K),
        "agent.normalize_observations": True,
        "agent.observation_clip": OBS_CLIP,
        "explorer.sigma": setup.sigma,
        **({"explorer.eps": setup.random_eps} if setup.random_eps else {}),
        "protocol.steps": job.steps,
        "protocol.eval_every_steps": job.epoch,
        "protocol.eval_episodes": job.eval_episodes,
        "protocol.metrics_every_steps": job.epoch,
        "protocol.threads": 1,
        **job.pnoise_overrides,
    }


def pnoise_config(job: Job, overrides: dict[str, Any] | None = None) -> Any:
    """The matched pnoise run's resolved config (the `her` agent; `eps-gaussian` where the setup
    takes random actions, else `gaussian`), with ``overrides`` on top."""
    from pnoise_cli.registry import resolve_config

    # gymnasium-robotics' env as SB3 gets it: no penetration penalty (pnoise's Push option), stated
    # explicitly so that a changed default cannot make the two envs differ.
    env_kwargs = {} if job.env == "FetchReach-v4" else {"penetration_penalty": 0.0}
    explorer = "eps-gaussian" if SETUPS[job.setup].random_eps else "gaussian"
    settings = {**pnoise_settings(job), **(overrides or {})}
    config = resolve_config("her", explorer, job.env, env_kwargs, job.seed, settings)
    # The default init is what SB3 uses too (torch's nn.Linear default for both networks).
    assert config.agent.output_init is None, config.agent.output_init
    return config


def pnoise_curve(job: Job) -> Curve:
    """pnoise's own path: resolve_config -> Trainer(...).run() into a throwaway SQLite file; the
    curve is the ``eval_success_rate`` metric the loop stores after each epoch's block."""
    import torch

    from pnoise_cli.training.loop import Trainer
    from storage.db import open_database

    torch.set_num_threads(1)
    config = pnoise_config(job)
    with tempfile.TemporaryDirectory(prefix="pnoise-crosscheck-") as tmp:
        # --keep: the run stays readable while it trains (pnoise compare --db) and after.
        folder = Path(job.keep) if job.keep else Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        name = f"pnoise-{job.env}-{job.setup}-{job.schedule}-s{job.seed}.db"
        path = folder / (name if job.keep else "crosscheck.db")
        with open_database(str(path)) as db:
            trainer = Trainer(config, db, show_progress=False)
            agent = trainer.agent
            parameters = (count(agent.actor), count(agent.critic))  # type: ignore[attr-defined]
            start = time.perf_counter()
            trainer.run()
            seconds = time.perf_counter() - start
            env_steps = trainer.global_step
        with sqlite3.connect(path) as con:
            rows = con.execute(
                "SELECT step, value FROM metrics WHERE key = 'eval_success_rate' ORDER BY step"
            ).fetchall()
    return Curve(
        "pnoise",
        job.seed,
        [int(s) for s, _ in rows],
        [float(v) for _, v in rows],
        seconds,
        env_steps,
        parameters,
    )


def count(module: Any) -> int:
    return sum(p.numel() for p in module.parameters())


# --- stable-baselines3 --------------------------------------------------------------------------


def sb3_curve(job: Job) -> Curve:
    """SB3 DDPG + HerReplayBuffer (``sb3_model``), evaluated by ``EpochEval``."""
    import gymnasium as gym

    model, env = sb3_model(job)
    eval_env = gym.make(job.env)
    live = job.keep is not None
    callback = epoch_eval_callback()(job.epoch, job.eval_episodes, eval_env, env, job.seed, live)
    start = time.perf_counter()
    model.learn(total_timesteps=job.steps, callback=callback)
    seconds = time.perf_counter() - start
    env.close()
    eval_env.close()
    parameters = (count(model.actor), count(model.critic))
    steps, success = zip(*callback.points, strict=True) if callback.points else ((), ())
    return Curve("sb3", job.seed, list(steps), list(success), seconds, int(model.num_timesteps), parameters)


def sb3_model(job: Job) -> tuple[Any, Any]:
    """SB3 DDPG + HerReplayBuffer on gymnasium-robotics' env (not pnoise's registration), with
    VecNormalize for the observations: the model and its (normalizing) env."""
    import gymnasium as gym
    import numpy as np
    import torch
    from stable_baselines3.common.noise import NormalActionNoise
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize
    from stable_baselines3.her import HerReplayBuffer

    from envs.fetch import import_robotics

    torch.set_num_threads(1)
    import_robotics()
    s, setup = SCHEDULES[job.schedule], SETUPS[job.setup]
    # VecNormalize: running mean/std per key of the Dict observation, clipped to [-5, 5]; the
    # replay keeps raw observations and normalizes sampled (and HER-relabelled) batches, as pnoise.
    env = VecNormalize(
        DummyVecEnv([lambda: gym.make(job.env)]),
        norm_obs=True,
        norm_reward=False,
        clip_obs=OBS_CLIP,
        gamma=GAMMA,
    )
    act_dim = int(np.prod(env.action_space.shape))
    model = random_action_ddpg()(
        setup.random_eps,
        "MultiInputPolicy",
        env,
        learning_rate=LEARNING_RATE,
        buffer_size=s.buffer_size,
        learning_starts=learning_starts(s),
        batch_size=s.batch_size,
        tau=s.tau,
        gamma=GAMMA,
        train_freq=(s.train_frequency, "step"),
        gradient_steps=s.gradient_steps,
        action_noise=NormalActionNoise(np.zeros(act_dim), setup.sigma * np.ones(act_dim)),
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs={"n_sampled_goal": REPLAY_K, "goal_selection_strategy": "future"},
        policy_kwargs={
            "net_arch": list(setup.hidden),
            "features_extractor_class": observation_goal_extractor(),
        },
        seed=job.seed,
        device="cpu",
        verbose=0,
    )
    return model, env


def random_action_ddpg() -> type:
    """SB3's DDPG, but with probability ``random_eps`` an exploration action is replaced by a
    uniformly random one (the HER reference's random_eps; pnoise's eps-gaussian explorer: uniform
    over [-1, 1]^d with probability eps, else clip(pi(s) + N(0, sigma^2), -1, 1)). SB3 has no
    such noise; only the choice of the action is changed, not its learning."""
    import numpy as np
    from stable_baselines3 import DDPG

    class RandomActionDDPG(DDPG):
        def __init__(self, random_eps: float, *args: Any, **kwargs: Any) -> None:
            self.random_eps = random_eps
            super().__init__(*args, **kwargs)
            self.random_actions = np.random.default_rng(kwargs.get("seed"))

        def _sample_action(self, learning_starts: int, action_noise: Any = None, n_envs: int = 1) -> Any:
            action, buffer_action = super()._sample_action(learning_starts, action_noise, n_envs)
            if self.random_eps and self.num_timesteps >= learning_starts:
                for i in range(n_envs):
                    if self.random_actions.random() < self.random_eps:
                        # Fetch's actions are [-1, 1]^4: the buffer's scaled action is the action.
                        buffer_action[i] = self.random_actions.uniform(-1.0, 1.0, buffer_action.shape[1:])
                        action[i] = self.policy.unscale_action(buffer_action[i])
            return action, buffer_action

    return RandomActionDDPG


def observation_goal_extractor() -> type:
    """SB3's MultiInputPolicy would feed all three keys (observation, achieved_goal, desired_goal)
    to the networks; pnoise's see observation || desired_goal (the achieved goal is part of the
    Fetch observation anyway). This extractor gives SB3 the same input, so the networks match."""
    import torch
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    class ObservationGoal(BaseFeaturesExtractor):
        def __init__(self, observation_space: Any) -> None:
            dim = observation_space["observation"].shape[0] + observation_space["desired_goal"].shape[0]
            super().__init__(observation_space, features_dim=dim)

        def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
            return torch.cat([observations["observation"], observations["desired_goal"]], dim=1)

    return ObservationGoal


def epoch_eval_callback() -> type:
    """A callback that evaluates after every ``epoch`` env steps, as pnoise's loop does: at the
    start of the next rollout (after that step's updates) and at the end of training."""
    from stable_baselines3.common.callbacks import BaseCallback

    class EpochEval(BaseCallback):
        def __init__(
            self, epoch: int, episodes: int, eval_env: Any, vec_normalize: Any, seed: int, live: bool
        ) -> None:
            super().__init__()
            self.live = live  # print each block as it ends (a long run shows its curve)
            self.epoch, self.episodes = epoch, episodes
            self.eval_env, self.vec_normalize = eval_env, vec_normalize
            self.next_eval = epoch
            self.reset_seed: int | None = seed + 1  # seeds the eval env's first reset only
            self.seed = seed
            self.points: list[tuple[int, float]] = []

        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:
            self.evaluate_if_due()

        def _on_training_end(self) -> None:
            self.evaluate_if_due()

        def evaluate_if_due(self) -> None:
            if self.num_timesteps < self.next_eval:
                return
            successes = [self.episode() for _ in range(self.episodes)]
            self.points.append((self.num_timesteps, sum(successes) / len(successes)))
            if self.live:
                step, success = self.points[-1]
                print(f"sb3 seed {self.seed} step {step}: success {success:.2f}", flush=True)
            while self.next_eval <= self.num_timesteps:
                self.next_eval += self.epoch

        def episode(self) -> bool:
            """One noise-free episode; success = ``info["is_success"]`` at its final step."""
            obs, _ = self.eval_env.reset(seed=self.reset_seed)
            self.reset_seed = None
            while True:
                # The training statistics, not updated by evaluation (normalize_obs only reads them).
                action, _ = self.model.predict(self.vec_normalize.normalize_obs(obs), deterministic=True)
                obs, _, terminated, truncated, info = self.eval_env.step(action)
                if terminated or truncated:
                    return bool(info.get("is_success", 0.0))

    return EpochEval


# --- running and reporting ----------------------------------------------------------------------


def run_job(job: Job) -> Curve:
    return pnoise_curve(job) if job.library == "pnoise" else sb3_curve(job)


def run_jobs(jobs: list[Job], workers: int) -> list[Curve]:
    """Each job in its own process when ``workers`` > 1 (spawned: no torch state shared by fork)."""
    if workers <= 1:
        curves = []
        for job in jobs:
            curves.append(run_job(job))
            report_run(curves[-1])
        return curves
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(run_job, job) for job in jobs]
        for future in as_completed(futures):
            report_run(future.result())  # as each run ends: a long run shows its progress
        return [future.result() for future in futures]


def report_run(curve: Curve) -> None:
    rate = curve.env_steps / max(curve.seconds, 1e-9)
    final = f"{curve.success[-1]:.2f}" if curve.success else "-"
    print(
        f"run {curve.library} seed {curve.seed}: {curve.env_steps} env steps in {curve.seconds:.0f} s "
        f"({rate:.0f} steps/s), {len(curve.steps)} epochs, final success {final}",
        flush=True,
    )


def mean_curve(curves: Sequence[Curve]) -> list[float]:
    """The mean over seeds at each epoch (all runs of a library share the epoch steps)."""
    return [
        statistics.fmean(c.success[i] for c in curves) for i in range(min(len(c.success) for c in curves))
    ]


def print_table(env: str, by_library: dict[str, list[Curve]]) -> None:
    """One row per epoch: each library's seeds and their mean."""
    pnoise, sb3 = by_library["pnoise"], by_library["sb3"]
    steps = pnoise[0].steps
    headers = ["step"]
    for name, curves in by_library.items():
        headers += [f"{name} s{c.seed}" for c in curves] + [f"{name} mean"]
    means = {name: mean_curve(curves) for name, curves in by_library.items()}
    rows = []
    for i, step in enumerate(steps):
        row = [str(step)]
        for name, curves in by_library.items():
            row += [cell(c.success, i) for c in curves] + [cell(means[name], i)]
        rows.append(row)
    if [c.steps for c in pnoise] + [c.steps for c in sb3] != [steps] * (len(pnoise) + len(sb3)):
        print(
            "note: the runs evaluated at different steps: " + str({c.library: c.steps for c in pnoise + sb3})
        )
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    print(f"\n{env}: success rate per epoch (noise-free evaluation)")
    print("  ".join(h.rjust(w) for h, w in zip(headers, widths, strict=True)))
    for row in rows:
        print("  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)))


def cell(values: Sequence[float], i: int) -> str:
    return f"{values[i]:.2f}" if i < len(values) else "-"


def write_figure(path: Path, env: str, schedule: str, by_library: dict[str, list[Curve]]) -> None:
    import matplotlib

    matplotlib.use("Agg")  # no display on the benchmark machines
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for (name, curves), color in zip(by_library.items(), ("tab:blue", "tab:orange"), strict=True):
        for c in curves:
            ax.plot(c.steps, c.success, color=color, alpha=0.3, linewidth=0.8)
        mean = mean_curve(curves)
        ax.plot(
            curves[0].steps[: len(mean)],
            mean,
            color=color,
            linewidth=2,
            label=f"{name} (mean of {len(curves)})",
        )
    ax.set_xlabel("env steps")
    ax.set_ylabel("success rate (noise-free evaluation)")
    ax.set_ylim(-0.03, 1.03)
    ax.set_title(f"{env}, {schedule} schedule: pnoise HER vs SB3 DDPG + HerReplayBuffer", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", choices=ENVS, default="FetchReach-v4")
    parser.add_argument("--seeds", type=int, default=2, help="seeds per library")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=20_000, help="env steps per run")
    parser.add_argument("--epoch", type=int, default=2500, help="env steps between evaluation blocks")
    parser.add_argument("--eval-episodes", type=int, default=10, help="noise-free episodes per block")
    parser.add_argument("--schedule", choices=list(SCHEDULES), default="thesis")
    parser.add_argument(
        "--setup",
        choices=list(SETUPS),
        default="thesis",
        help="networks and exploration: thesis (3x64, N(0, 0.1^2)) or reference (baselines her: 3x256, "
        "30%% random actions, else N(0, 0.2^2))",
    )
    parser.add_argument(
        "--keep",
        type=Path,
        help="keep pnoise's databases in this folder and print SB3's blocks as they end (long runs)",
    )
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel processes")
    parser.add_argument(
        "--pnoise-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an extra pnoise --set override (e.g. agent.action_l2=1.0): a deliberate mismatch",
    )
    parser.add_argument("--out", type=Path, help="figure (PNG); the numbers go beside it as .json")
    parser.add_argument("--smoke", action="store_true", help="300 steps, 1 seed, FetchReach, 2 eval episodes")
    parser.add_argument(
        "--from-json",
        type=Path,
        help="no training: the table, figure and final line of an earlier --out's .json",
    )
    args = parser.parse_args(argv)
    if args.from_json is not None:
        report_saved(args.from_json, args.out)
        return
    if args.smoke:
        args.env, args.seeds, args.steps, args.epoch, args.eval_episodes = "FetchReach-v4", 1, 300, 150, 2

    from pnoise_cli.config.run_config import parse_assignments

    extra = parse_assignments(args.pnoise_set, "--pnoise-set")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    # Interleaved (pnoise, sb3, pnoise, ...) so that drifting machine load hits both alike.
    jobs = [
        Job(
            lib,
            args.env,
            seed,
            args.steps,
            args.epoch,
            args.eval_episodes,
            args.schedule,
            args.setup,
            extra,
            str(args.keep) if args.keep else None,
        )
        for seed in seeds
        for lib in LIBRARIES
    ]
    print(
        f"crosscheck {args.env}: {args.seeds} seed(s) x {args.steps} env steps, epoch {args.epoch}, "
        f"{args.eval_episodes} eval episodes, schedule {args.schedule} {SCHEDULES[args.schedule]}, "
        f"setup {args.setup} {SETUPS[args.setup]}" + (f", pnoise extra {extra}" if extra else ""),
        flush=True,
    )
    curves = run_jobs(jobs, args.jobs)
    report(args.env, args.schedule, curves, args.out, {k: str(v) for k, v in vars(args).items()})


def report_saved(path: Path, out: Path | None) -> None:
    saved = json.loads(path.read_text())
    curves = [Curve(**{**c, "parameters": tuple(c["parameters"])}) for c in saved["curves"]]
    report(saved["args"]["env"], saved["args"]["schedule"], curves, out, saved["args"])


def report(env: str, schedule: str, curves: list[Curve], out: Path | None, settings: dict[str, str]) -> None:
    """The parameter counts, the table, the figure and numbers (with ``out``) and the final line."""
    by_library = {lib: [c for c in curves if c.library == lib] for lib in LIBRARIES}
    sizes = {lib: {c.parameters for c in cs} for lib, cs in by_library.items()}
    print(f"parameters (actor, critic): {sizes}")
    if len(set().union(*sizes.values())) != 1:
        print("note: the two libraries' networks differ in size")
    print_table(env, by_library)
    if out is not None:
        write_figure(out, env, schedule, by_library)
        numbers = {"args": settings, "curves": [asdict(c) for c in curves]}
        out.with_suffix(".json").write_text(json.dumps(numbers, indent=1))
        print(f"figure: {out}, numbers: {out.with_suffix('.json')}")
    finals = {
        lib: statistics.fmean(c.success[-1] if c.success else 0.0 for c in cs)
        for lib, cs in by_library.items()
    }
    print(f"crosscheck {env} pnoise={finals['pnoise']:.3f} sb3={finals['sb3']:.3f}", flush=True)


if __name__ == "__main__":
    main()
