"""Training with K parallel envs through a gymnasium vector env (thesis 5.4.1.1: "we use an
implementation that uses 16 simulations in parallel").

The conventions are those of :mod:`pnoise_cli.training.loop`: one run row (``RunStore``), one episode
row per finished training episode and per evaluation episode, evaluation blocks of noise-free
rollouts (``agent.eval_action``, never the explorer) in a separate env every
``protocol.eval_every_steps`` env steps, metrics, checkpoints and MCAP recordings. What differs:

- A vector step advances K envs; ``global_step`` counts env steps over all of them (500 000 in
  Table 5.4), so an epoch of 2500 steps is ~156 vector steps with K = 16. The agent observes the
  K transitions one by one and ``learn`` runs after each, so updates per env step are as with
  one env. Explorers are stepped once per vector step (``after_step(vector_step)``): parameter
  noise adapts sigma every T_adapt = 50 env steps counted over all envs.
- Each env's episode has its own start: the explorer is told which env starts
  (``on_env_episode_start``), so parameter noise re-samples that env's perturbation only.
- The vector env resets an env in the same step its episode ends (``AutoresetMode.SAME_STEP``);
  the real last observation and info come from ``final_obs`` / ``final_info``.
- Goal-based envs (Dict observations): an episode is solved by the solve rule from
  ``info["is_success"]`` at its final step (:mod:`pnoise_cli.evaluation.success`), the success rate of
  each evaluation block is stored as the metric ``eval_success_rate``, and recordings carry the
  goals on their own channel ``/episode/goal`` (desired and achieved goal of each step's state,
  and whether the step ended in success); ``/episode/step`` holds the ``observation`` part.

A run stops at the step (or episode) budget; episodes still running then are not stored.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv, VectorEnv

from pnoise_cli.agents.base import Agent
from pnoise_cli.agents.her import GoalDDPGAgent
from pnoise_cli.config.run_config import RunConfig
from pnoise_cli.evaluation.success import FinalSuccessRule, step_success
from pnoise_cli.explorers.vector import PerEnvExplorers, VectorExplorer, VectorParamNoise, env_slice
from pnoise_cli.registry import ENVS, Seeds, build_agent, build_explorer, make_env
from pnoise_cli.training.loop import (
    EpisodeTrace,
    Recorder,
    TrainingLoop,
    TrainResult,
    small_frame,
)
from pnoise_cli.training.progress import TrainingProgress
from pnoise_cli.training.record_policy import RecordPolicy
from storage.db import Database

#: The env families trained by this loop (``training.train`` routes them here).
VECTOR_FAMILIES = ("fetch",)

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

#: ``(env index, render) -> env``: how the loop makes its K training envs (index 0..K-1) and
#: its evaluation env (index K). The default is the run's env (``registry.make_env``).
EnvFactory = Callable[[int, bool], gym.Env]


def uses_vector_training(config: RunConfig) -> bool:
    """Whether ``config`` trains with this loop (the Fetch family)."""
    return ENVS[config.env.id].family in VECTOR_FAMILIES


def num_envs_of(config: RunConfig) -> int:
    """K: ``agent.num_envs`` where the agent config has it (Fetch: 16), else 1."""
    return int(getattr(config.agent, "num_envs", 1))


# -- goal recordings -----------------------------------------------------------------------------


@dataclass
class GoalEpisodeTrace(EpisodeTrace):
    """An episode trace with the goals of each step: (desired goal, achieved goal, success)."""

    goals: list[tuple[np.ndarray, np.ndarray, bool]] = field(default_factory=list)

    def add_goals(self, obs: Any, success: bool) -> None:
        if isinstance(obs, Mapping) and "desired_goal" in obs:
            self.goals.append((obs["desired_goal"], obs["achieved_goal"], success))


def observation_part(obs: Any) -> Any:
    """What ``/episode/step`` records as the observation: the ``observation`` part of a Dict."""
    return obs["observation"] if isinstance(obs, Mapping) and "observation" in obs else obs


class GoalRecorder(Recorder):
    """A Recorder whose files also carry ``/episode/goal`` (one message per step)."""

    def new_trace(self, phase: str, index: int) -> GoalEpisodeTrace | None:
        if not self.policy.records(phase):
            return None
        return GoalEpisodeTrace(phase, index, frames=[] if self.frames else None)

    def step_observation(self, obs: Any) -> Any:
        return observation_part(obs)

    def extra_channels(self, trace: EpisodeTrace) -> list[tuple[str, dict[str, Any], list[dict[str, Any]]]]:
        goals = getattr(trace, "goals", [])
        if not goals:
            return []
        payloads = [
            {"t": t, "desired_goal": desired, "achieved_goal": achieved, "is_success": bool(success)}
            for t, (desired, achieved, success) in enumerate(goals)
        ]
        return [(GOAL_TOPIC, GOAL_SCHEMA, payloads)]


# -- building ------------------------------------------------------------------------------------


def make_vector_env(env_fns: list[Callable[[], gym.Env]], mode: str = "sync") -> VectorEnv:
    """K envs that reset in the step their episode ends (final obs/info in the step's info)."""
    if mode == "async":
        return AsyncVectorEnv(env_fns, autoreset_mode=AutoresetMode.SAME_STEP)
    if mode != "sync":
        raise ValueError(f"unknown vector env mode {mode!r}; use sync or async")
    return SyncVectorEnv(env_fns, autoreset_mode=AutoresetMode.SAME_STEP)


def build_vector_explorer(config: RunConfig, agent: Agent, seeds: Seeds, num_envs: int) -> VectorExplorer:
    """Parameter noise: one perturbed copy per env and a shared sigma; any other explorer: one
    instance per env (all on the run's explorer stream)."""
    if config.explorer_name in ("param", "param-eps"):
        return VectorParamNoise(agent, seeds.explorer, config.explorer, seeds.noise, num_envs)
    return PerEnvExplorers([build_explorer(config, agent, seeds) for _ in range(num_envs)])


def default_env_factory(config: RunConfig, index: int, render: bool) -> gym.Env:
    return make_env(config, render=render)


def env_info(infos: Mapping[str, Any], k: int) -> dict[str, Any]:
    """Env ``k``'s entries of a vector env's info dict (keys with a ``_key`` mask set for k)."""
    out: dict[str, Any] = {}
    for key, value in infos.items():
        if key.startswith("_") or key in ("final_obs", "final_info"):
            continue
        mask = infos.get(f"_{key}")
        if mask is None or mask[k]:
            out[key] = env_info(value, k) if isinstance(value, Mapping) else value[k]
    return out


@dataclass
class RunningEpisode:
    """A training episode in progress in one env."""

    index: int
    trace: GoalEpisodeTrace | None
    state_at_start: dict[str, float | None]
    episode_return: float = 0.0
    length: int = 0
    reached_goal: bool = False  # some step succeeded
    final_success: bool = False  # the last step so far succeeded


# -- the loop ------------------------------------------------------------------------------------


class VectorTrainer(TrainingLoop):
    """One run with K parallel envs; ``run()`` returns when the budget is spent."""

    recorder_type = GoalRecorder
    explorer: VectorExplorer

    def __init__(
        self,
        config: RunConfig,
        db: Database,
        *,
        name: str | None = None,
        tag: str | None = None,
        record: RecordPolicy | None = None,
        record_frames: bool = False,
        show_progress: bool = True,
        env_factory: EnvFactory | None = None,
    ) -> None:
        self.env_factory = env_factory or partial(default_env_factory, config)  # for build()
        super().__init__(
            config,
            db,
            name=name,
            tag=tag,
            record=record,
            record_frames=record_frames,
            show_progress=show_progress,
        )
        self.vector_steps = 0
        self.episodes_started = 0
        self.final_success_rate: float | None = None
        self.last_return: float = 0.0
        self.last_losses: dict[str, float] | None = None
        self.running: list[RunningEpisode] = []

    def build(self, record_frames: bool) -> None:
        config, factory = self.config, self.env_factory
        self.num_envs = num_envs_of(config)
        render_train = record_frames and self.record.records("train")
        self.envs = make_vector_env(
            [partial(factory, k, render_train) for k in range(self.num_envs)],
            getattr(config.agent, "vector_env", "sync"),
        )
        self.eval_env = factory(self.num_envs, record_frames and self.record.records("eval"))
        self.agent = build_agent(config, self.eval_env, self.seeds)
        if isinstance(self.agent, GoalDDPGAgent):
            # The env's reward function, for HER (compute_reward is stateless in the goal envs).
            self.agent.set_reward_function(self.eval_env.unwrapped.compute_reward)  # type: ignore[attr-defined]
        self.explorer = build_vector_explorer(config, self.agent, self.seeds, self.num_envs)

    def episode_solved(self, episode_return: float, reached_goal: bool, final_success: bool) -> bool:
        """The solve rule's verdict; goal tasks (FinalSuccessRule) judge by the final step."""
        if self.rule is None:
            return False
        success = final_success if isinstance(self.rule, FinalSuccessRule) else reached_goal
        return self.rule.episode_solved(episode_return, success)

    # -- training episodes --------------------------------------------------------------------

    def start_episode(self, k: int) -> None:
        """Env ``k`` begins a new training episode: the explorer re-samples for that env only."""
        index = self.episodes_started
        self.episodes_started += 1
        self.agent.on_episode_start()
        self.explorer.on_env_episode_start(k, index)
        episode = RunningEpisode(index, self.recorder.new_trace("train", index), self.explorer.state())
        if k < len(self.running):
            self.running[k] = episode
        else:
            self.running.append(episode)

    def finish_episode(self, k: int) -> None:
        episode = self.running[k]
        self.train_episodes += 1
        self.last_return = episode.episode_return
        solved = self.episode_solved(episode.episode_return, episode.reached_goal, episode.final_success)
        fields = self.episode_fields(
            "train", episode.index, episode.episode_return, episode.length, solved, episode.state_at_start
        )
        self.store_episode(fields, episode.trace)
        p = self.config.protocol
        if p.checkpoint_every_episodes and self.train_episodes % p.checkpoint_every_episodes == 0:
            self.checkpoint()

    def vector_step(self, obs: Any) -> Any:
        """One step of all K envs; returns the next observations (reset ones where an episode ended)."""
        self.collect_frames()
        actions = self.explorer.select_actions(obs)
        next_obs, rewards, terminated, truncated, infos = self.envs.step(self.agent.env_action(actions))
        self.vector_steps += 1
        final_obs = infos.get("final_obs")
        final_info = infos.get("final_info", {})
        for k in range(self.num_envs):
            over = bool(terminated[k] or truncated[k])
            obs_k = env_slice(obs, k)
            next_k = final_obs[k] if over else env_slice(next_obs, k)
            info_k = env_info(final_info, k) if over else env_info(infos, k)
            self.on_env_step(
                k,
                obs_k,
                actions[k],
                float(rewards[k]),
                next_k,
                bool(terminated[k]),
                bool(truncated[k]),
                info_k,
            )
            if over:
                self.finish_episode(k)
            if not self.budget_left():
                break
            if over:
                self.start_episode(k)
        self.explorer.after_step(self.vector_steps)
        return next_obs

    def on_env_step(
        self,
        k: int,
        obs: Any,
        action: np.ndarray,
        reward: float,
        next_obs: Any,
        terminated: bool,
        truncated: bool,
        info: dict[str, Any],
    ) -> None:
        episode = self.running[k]
        success = step_success(info)
        if episode.trace is not None:
            episode.trace.log_state(episode.length, self.explorer_numbers())
            episode.trace.steps.append((obs, action, reward, terminated, truncated))
            episode.trace.add_goals(obs, success)
        episode.episode_return += reward
        episode.length += 1
        episode.reached_goal = episode.reached_goal or success
        episode.final_success = success
        if isinstance(self.agent, GoalDDPGAgent):
            self.agent.observe(obs, action, reward, next_obs, terminated, truncated, env_index=k, info=info)
        else:
            self.agent.observe(obs, action, reward, next_obs, terminated, truncated)
        self.global_step += 1
        losses = self.agent.learn(self.global_step, self.train_episodes)
        if losses:
            self.last_losses = losses
        self.after_env_step(self.last_losses)

    def collect_frames(self) -> None:
        """The rendered frame of each env's current state, for the traces that record frames."""
        if not any(e.trace is not None and e.trace.frames is not None for e in self.running):
            return
        frames = self.envs.call("render")
        for episode, frame in zip(self.running, frames, strict=True):
            if episode.trace is not None and episode.trace.frames is not None:
                episode.trace.frames.append(small_frame(frame))

    # -- evaluation ---------------------------------------------------------------------------

    def evaluate(self) -> list[bool]:
        """An evaluation block: ``eval_episodes`` noise-free episodes (``agent.eval_action``) in the
        evaluation env; each solved by its final step's success. Returns the solved flags."""
        flags, returns = [], []
        for _ in range(self.config.protocol.eval_episodes):
            index = self.eval_episodes
            trace = self.recorder.new_trace("eval", index)
            last = {"success": False}

            def on_step(
                obs: Any,
                a: Any,
                r: float,
                nxt: Any,
                term: bool,
                trunc: bool,
                info: dict[str, Any],
                trace: GoalEpisodeTrace | None = trace,
                last: dict[str, bool] = last,
            ) -> None:
                last["success"] = step_success(info)
                if trace is not None:
                    trace.add_goals(obs, last["success"])

            result = self.eval_rollout(index, trace, on_step)
            self.eval_episodes += 1
            solved = self.episode_solved(result.episode_return, result.reached_goal, last["success"])
            state = self.explorer.state()
            self.store_episode(
                self.episode_fields("eval", index, result.episode_return, result.length, solved, state), trace
            )
            flags.append(solved)
            returns.append(result.episode_return)
        if flags:
            self.final_eval_return = float(np.mean(returns))
            self.final_success_rate = float(np.mean(flags))
            self.store.add_metric(self.global_step, "eval_success_rate", self.final_success_rate)
            self.store.add_metric(self.global_step, "eval_return", self.final_eval_return)
            if self.tracker is not None:
                self.tracker.record_block(flags, returns, self.train_episodes)
        return flags

    # -- the run ------------------------------------------------------------------------------

    def loop(self, progress: TrainingProgress) -> None:
        obs, _ = self.envs.reset(seed=self.seeds.env)  # env k gets seed + k
        for k in range(self.num_envs):
            self.start_episode(k)
        while self.budget_left():
            obs = self.vector_step(obs)
            self.update_progress(progress, self.last_return)
            self.heartbeat_if_due()

    def close_envs(self) -> None:
        self.envs.close()
        self.eval_env.close()


def train_vector(config: RunConfig, db: Database, **kwargs: Any) -> TrainResult:
    """``training.train`` for the families of ``VECTOR_FAMILIES``."""
    return VectorTrainer(config, db, **kwargs).run()
