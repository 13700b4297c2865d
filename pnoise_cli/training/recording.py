"""Episode traces and the Recorder that writes the chosen ones as MCAP files.

A trace keeps an episode's steps in memory until it is known whether to record it (the record
policy may want only the last episode). Every file has ``/episode/step`` (the observation acted
on, the action, the env's reply) and ``/explorer/state``; goal-based envs (Dict observations with
``desired_goal``) add ``/episode/goal`` (desired and achieved goal of each step's state, and
whether the step ended in success), and ``/episode/step`` then holds the ``observation`` part;
``--record-frames`` (and Atari always) adds the rendered frames.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pnoise_cli.config.run_config import RunConfig
from pnoise_cli.registry import env_key
from pnoise_cli.training.record_policy import RecordPolicy
from storage.db import Database
from storage.recording import EpisodeRecorder
from storage.run_store import RunStore

MAX_FRAME_SIDE = 320  # px: larger renders are subsampled, to keep recordings small

GOAL_TOPIC = "/episode/goal"
GOAL_SCHEMA: dict[str, Any] = {
    "title": "pnoise.EpisodeGoal",
    "description": "The goals at step t: the desired goal, the goal the state at t achieves, and "
    "whether the step ended in success (info.is_success).",
    "type": "object",
    "properties": {
        "t": {"type": "integer", "description": "step index within the episode, from 0"},
        "desired_goal": {"type": "array", "items": {"type": ["number", "null"]}},
        "achieved_goal": {"type": "array", "items": {"type": ["number", "null"]}},
        "is_success": {"type": "boolean"},
    },
    "required": ["t", "desired_goal", "achieved_goal", "is_success"],
}

#: A channel beyond steps, explorer states and frames: (topic, JSON schema, each step's payload).
ExtraChannel = tuple[str, dict[str, Any], list[dict[str, Any]]]


def small_frame(frame: np.ndarray) -> np.ndarray:
    """The rendered RGB frame, subsampled by an integer factor until it fits MAX_FRAME_SIDE."""
    factor = max(1, -(-max(frame.shape[:2]) // MAX_FRAME_SIDE))
    return np.ascontiguousarray(frame[::factor, ::factor, :3])


def observation_part(obs: Any) -> Any:
    """What ``/episode/step`` records as the observation: the ``observation`` part of a Dict."""
    return obs["observation"] if isinstance(obs, Mapping) and "observation" in obs else obs


@dataclass
class EpisodeTrace:
    """The steps of one episode, kept in memory until it is known whether to record it."""

    phase: str
    index: int
    steps: list[tuple[Any, Any, float, bool, bool]] = field(default_factory=list)
    explorer_states: list[tuple[int, dict[str, Any]]] = field(default_factory=list)
    frames: list[np.ndarray] | None = None  # rendered frame of each step's state, with --record-frames
    goals: list[tuple[np.ndarray, np.ndarray, bool]] = field(default_factory=list)

    def log_state(self, t: int, state: dict[str, Any]) -> None:
        if not self.explorer_states or self.explorer_states[-1][1] != state:
            self.explorer_states.append((t, dict(state)))

    def add_step(
        self,
        state: Callable[[], dict[str, Any]] | None,
        obs: Any,
        action: Any,
        reward: float,
        terminated: bool,
        truncated: bool,
        success: bool,
    ) -> None:
        """Step ``len(steps)``: the explorer's state (when it changed), the step, and its goals."""
        if state is not None:
            self.log_state(len(self.steps), state())
        self.steps.append((obs, action, reward, terminated, truncated))
        if isinstance(obs, Mapping) and "desired_goal" in obs:
            self.goals.append((obs["desired_goal"], obs["achieved_goal"], success))


class Recorder:
    """Writes chosen episode traces as MCAP files and registers them with the run."""

    def __init__(
        self,
        store: RunStore,
        db: Database,
        config: RunConfig,
        policy: RecordPolicy,
        file_prefix: str = "",
        frames: bool = False,
    ) -> None:
        self.store, self.db, self.config, self.policy = store, db, config, policy
        self.file_prefix = file_prefix
        self.frames = frames
        self.last_unwritten: tuple[EpisodeTrace, int] | None = None

    def new_trace(self, phase: str, index: int) -> EpisodeTrace | None:
        """A trace for this episode if the policy may record it, collecting frames if asked."""
        if not self.policy.records(phase):
            return None
        return EpisodeTrace(phase, index, frames=[] if self.frames else None)

    def finish_episode(self, trace: EpisodeTrace, episode_id: int) -> None:
        """Record ``trace`` now if the policy wants it, else keep it as the possible 'last'."""
        if self.policy.wants(trace.phase, trace.index):
            self.write(trace, episode_id)
            self.last_unwritten = None
        elif self.policy.wants_last:
            self.last_unwritten = (trace, episode_id)

    def flush_last(self) -> None:
        if self.last_unwritten is not None:
            self.write(*self.last_unwritten)
            self.last_unwritten = None

    def metadata(self, trace: EpisodeTrace) -> dict[str, str]:
        return {
            "run_id": str(self.store.run_id),
            "agent": self.config.agent_name,
            "explorer": self.config.explorer_name,
            "env": env_key(self.config.env.id, self.config.env.kwargs),
            "seed": str(self.config.seed),
            "phase": trace.phase,
            "episode_index": str(trace.index),
            "config": json.dumps(self.config.to_dict(), sort_keys=True),
        }

    def write(self, trace: EpisodeTrace, episode_id: int | None) -> None:
        folder = self.db.ensure_data_dir() / "runs" / str(self.store.run_id)
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{self.file_prefix or trace.phase}-{trace.index:06d}.mcap"
        recorder = EpisodeRecorder(path, self.metadata(trace))
        extra = extra_channels(trace)
        # Channels are numbered as they are added: the extra ones come before the steps' own.
        for topic, schema, _ in extra:
            recorder.add_channel(topic, schema["title"], schema)
        states = iter(trace.explorer_states)
        next_state = next(states, None)
        for t, (obs, action, reward, terminated, truncated) in enumerate(trace.steps):
            while next_state is not None and next_state[0] <= t:
                recorder.log_explorer_state(next_state[0], next_state[1])
                next_state = next(states, None)
            recorder.log_step(t, observation_part(obs), action, reward, terminated, truncated)
        for topic, _, payloads in extra:
            for t, payload in enumerate(payloads):
                recorder.log(topic, t, payload)
        for t, frame in enumerate(trace.frames or []):
            recorder.log_frame(t, frame)
        info = recorder.close()
        self.store.add_recording(
            episode_id=episode_id, phase=trace.phase, episode_index=trace.index, info=info
        )


def extra_channels(trace: EpisodeTrace) -> list[ExtraChannel]:
    """The goal channel, where the episode's observations carried goals."""
    if not trace.goals:
        return []
    payloads = [
        {"t": t, "desired_goal": desired, "achieved_goal": achieved, "is_success": bool(success)}
        for t, (desired, achieved, success) in enumerate(trace.goals)
    ]
    return [(GOAL_TOPIC, GOAL_SCHEMA, payloads)]
