"""Atari 2600 (thesis 5.2): the 21 games of thesis 5.2.1 by short name, and any other ale-py game
by its ALE id ('ALE/Asteroids-v5'), all with the DQN preprocessing of ``envs/atari.py``."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from functools import cache
from typing import Any

from envs.atari import THESIS_GAMES, ale_game_of, fire_action, register_atari
from pnoise_cli.config.run_config import ProtocolConfig
from pnoise_cli.registry.specs import EnvEntry, EnvFamily, KwargSpec

#: Atari env kwargs; the rest of the DQN preprocessing (thesis 5.2.1) is fixed.
ATARI_KWARGS = {
    "sticky": KwargSpec(
        float, 0.0, 0.0, "sticky-action probability (ALE repeat_action_probability; Machado: 0.25)", 1.0
    ),
    "fire": KwargSpec(
        int, 0, 0, "1: press FIRE at the start of every life (baselines' FireResetEnv; Breakout)", 1
    ),
}


def atari_protocol() -> ProtocolConfig:
    """Thesis 5.2: 40M frames = 10M agent steps; Table 5.2 scores the final policy, noise off,
    over 10 episodes: the last of the blocks every 1M steps."""
    return ProtocolConfig(
        episodes=None,
        steps=10_000_000,
        eval_every_episodes=0,
        eval_every_steps=1_000_000,
        eval_episodes=10,
        stop_when_solved=False,
        metrics_every_steps=10_000,
    )


FAMILY = EnvFamily(
    name="atari",
    summary="Atari 2600 with the DQN preprocessing, thesis 5.2",
    protocol=atari_protocol,
    always_records_frames=True,
    needs_agent_variant="has no pixel (CNN) version; on Atari use dqn or dqn-policy-head",
)


def atari_kwargs_problem(rom: str) -> Callable[[Mapping[str, Any]], str | None]:
    def problem(kwargs: Mapping[str, Any]) -> str | None:
        if kwargs.get("fire") and fire_action(rom) is None:
            return f"fire=1 needs a FIRE action, and {rom} has none in its minimal action set"
        return None

    return problem


def atari_entry(env_id: str, game: str, rom: str, summary: str) -> EnvEntry:
    # No solve rule: a game has no "solved"; Table 5.2 compares final scores.
    return EnvEntry(
        env_id,
        "atari",
        "discrete",
        summary,
        kwargs=ATARI_KWARGS,
        gym_id=register_atari(game, rom),
        kwargs_problem=atari_kwargs_problem(rom),
    )


@cache
def ale_env_entry(env_id: str) -> EnvEntry | None:
    """The entry of any ale-py game named by its ALE id ('ALE/Asteroids-v5'): the same DQN
    preprocessing and kwargs as the short names (so no sticky actions unless asked), or None."""
    rom = ale_game_of(env_id)
    if rom is None:
        return None
    game = env_id.removeprefix("ALE/").rsplit("-v", 1)[0]
    return atari_entry(env_id, game, rom, f"Atari 2600 {game} by its ALE id, with the DQN preprocessing")


ENTRIES = [
    atari_entry(
        game,
        game,
        rom,
        f"Atari 2600, {n_actions} actions (thesis 5.2.1): 4x84x84 frames, skip 4, <= 30 no-ops",
    )
    for game, (rom, n_actions) in THESIS_GAMES.items()
]
