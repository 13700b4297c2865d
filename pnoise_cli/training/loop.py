"""The training loop: act, step, store, learn, adapt, evaluate, checkpoint, log.

The chain protocol of thesis 5.1.1: after every training episode, one evaluation rollout with all
exploration off; the run is solved after ``solve_window`` consecutive optimal evaluation returns,
and stops there unless ``protocol.stop_when_solved`` is false.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from pnoise_cli.agents.base import Agent
from pnoise_cli.config.run_config import RunConfig
from pnoise_cli.evaluation.solve import SolveRule, SolveTracker
from pnoise_cli.explorers.base import Explorer
from pnoise_cli.explorers.vector import VectorExplorer
from pnoise_cli.registry import ENVS, Seeds, build_agent, build_explorer, env_key, make_env, solve_rule
from pnoise_cli.training import provenance
from pnoise_cli.training.progress import TrainingProgress
from pnoise_cli.training.record_policy import RecordPolicy
from storage.db import Database
from storage.recording import EpisodeRecorder
from storage.run_store import RunStore

HEARTBEAT_SECONDS = 5.0


@dataclass
class EpisodeTrace:
    """The steps of one episode, kept in memory until it is known whether to record it."""

    phase: str
    index: int
    steps: list[tuple[np.ndarray, Any, float, bool, bool]] = field(default_factory=list)
    explorer_states: list[tuple[int, dict[str, Any]]] = field(default_factory=list)
    frames: list[np.ndarray] | None = None  # rendered frame of each step's state, with --record-frames

    def log_state(self, t: int, state: dict[str, Any]) -> None:
        if not self.explorer_states or self.explorer_states[-1][1] != state:
            self.explorer_states.append((t, dict(state)))


@dataclass
class EpisodeResult:
    episode_return: float
    length: int
    trace: EpisodeTrace | None
    reached_goal: bool = False  # some step's info["is_success"] was true
    final_success: bool = False  # the last step's info["is_success"] (the Fetch metric)


@dataclass
class TrainResult:
    run_id: int
    status: str
    train_episodes: int
    total_steps: int
    solved: bool
    episodes_to_solve: int | None
    final_eval_return: float | None


def run_episode(
    env: gym.Env,
    choose_action: Any,
    *,
    seed: int | None,
    trace: EpisodeTrace | None,
    on_step: Any = None,
    explorer_state: Any = None,
    env_action: Any = None,
    should_stop: Any = None,
) -> EpisodeResult:
    """Roll out one episode with ``choose_action(obs)``; ``on_step(obs, a, r, next_obs, term, trunc, info)``
    is called after each step (the training loop learns there). ``env_action`` maps the agent's
    action to the env's (DDPG's rescaling); the agent's own action is what is stored.
    ``should_stop()`` ends the episode early after a step (the training budget ran out mid-episode)."""
    obs, _ = env.reset(seed=seed)
    episode_return, length, done, reached_goal, success = 0.0, 0, False, False, False
    while not done:
        if trace is not None and trace.frames is not None:
            trace.frames.append(small_frame(env.render()))
        action = choose_action(obs)
        next_obs, reward, terminated, truncated, info = env.step(
            action if env_action is None else env_action(action)
        )
        reward = float(reward)
        success = bool(info.get("is_success", False))
        reached_goal = reached_goal or success
        if trace is not None:
            if explorer_state is not None:
                trace.log_state(length, explorer_state())
            trace.steps.append((obs, action, reward, terminated, truncated))
        if on_step is not None:
            on_step(obs, action, reward, next_obs, terminated, truncated, info)
        episode_return += reward
        length += 1
        obs = next_obs
        done = terminated or truncated or (should_stop is not None and should_stop())
    return EpisodeResult(episode_return, length, trace, reached_goal, final_success=success)


MAX_FRAME_SIDE = 320  # px: larger renders are subsampled, to keep recordings small


def small_frame(frame: np.ndarray) -> np.ndarray:
    """The rendered RGB frame, subsampled by an integer factor until it fits MAX_FRAME_SIDE."""
    factor = max(1, -(-max(frame.shape[:2]) // MAX_FRAME_SIDE))
    return np.ascontiguousarray(frame[::factor, ::factor, :3])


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

    def write(self, trace: EpisodeTrace, episode_id: int | None) -> None:
        folder = self.db.ensure_data_dir() / "runs" / str(self.store.run_id)
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{self.file_prefix or trace.phase}-{trace.index:06d}.mcap"
        metadata = {
            "run_id": str(self.store.run_id),
            "agent": self.config.agent_name,
            "explorer": self.config.explorer_name,
            "env": env_key(self.config.env.id, self.config.env.kwargs),
            "seed": str(self.config.seed),
            "phase": trace.phase,
            "episode_index": str(trace.index),
            "config": json.dumps(self.config.to_dict(), sort_keys=True),
        }
        recorder = EpisodeRecorder(path, metadata)
        extra = self.extra_channels(trace)
        # Channels are numbered as they are added: the extra ones come before the steps' own.
        for topic, schema, _ in extra:
            recorder.add_channel(topic, schema["title"], schema)
        states = iter(trace.explorer_states)
        next_state = next(states, None)
        for t, (obs, action, reward, terminated, truncated) in enumerate(trace.steps):
            while next_state is not None and next_state[0] <= t:
                recorder.log_explorer_state(next_state[0], next_state[1])
                next_state = next(states, None)
            recorder.log_step(t, self.step_observation(obs), action, reward, terminated, truncated)
        for topic, _, payloads in extra:
            for t, payload in enumerate(payloads):
                recorder.log(topic, t, payload)
        for t, frame in enumerate(trace.frames or []):
            recorder.log_frame(t, frame)
        info = recorder.close()
        self.store.add_recording(
            episode_id=episode_id, phase=trace.phase, episode_index=trace.index, info=info
        )

    def step_observation(self, obs: Any) -> Any:
        """What ``/episode/step`` records as the observation of a step."""
        return obs

    def extra_channels(self, trace: EpisodeTrace) -> list[tuple[str, dict[str, Any], list[dict[str, Any]]]]:
        """Topics beyond steps, explorer states and frames: (topic, JSON schema, the payload of
        each step from t = 0); none here."""
        return []


def save_checkpoint(
    db: Database,
    store: RunStore,
    agent: Agent,
    explorer: Explorer | VectorExplorer,
    config: RunConfig,
    step: int,
    episode: int,
) -> None:
    folder = db.ensure_data_dir() / "runs" / str(store.run_id)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"checkpoint-{step:09d}.pt"
    torch.save(
        {
            "agent": agent.state_dict(),
            "explorer": explorer.state_dict(),
            "global_step": step,
            "episode": episode,
            "config": config.to_dict(),
        },
        path,
    )
    store.add_checkpoint(step=step, episode=episode, path=path)


def create_run_store(db: Database, config: RunConfig, *, name: str | None, tag: str | None) -> RunStore:
    """The run's row, with everything that identifies it: config and its hash, env with its
    family and key, code version, package versions and host."""
    return RunStore.create(
        db,
        name=name,
        tag=tag,
        agent=config.agent_name,
        explorer=config.explorer_name,
        env_id=config.env.id,
        env_family=ENVS[config.env.id].family,
        env_kwargs=config.env.kwargs,
        env_key=env_key(config.env.id, config.env.kwargs),
        seed=config.seed,
        config=config.to_dict(),
        config_hash=config.config_hash(),
        code_version=provenance.code_version(),
        package_versions=provenance.package_versions(),
        host=provenance.host(),
    )


class RunOutcome:
    """What every training loop does at its end (``Trainer``, and ``VectorTrainer`` for Fetch):
    store what the run has, whatever the way it ended (pending rows, the final checkpoint, the
    'last' recording, the outcome), and report it. Subclasses provide the attributes used here,
    ``checkpoint()`` and ``close_envs()``."""

    store: RunStore
    recorder: Recorder
    run_id: int
    global_step: int
    train_episodes: int
    final_eval_return: float | None
    solved: bool
    episodes_to_solve: int | None

    def checkpoint(self) -> None:
        raise NotImplementedError

    def close_envs(self) -> None:
        raise NotImplementedError

    def close(self, status: str, error: str | None) -> None:
        try:
            if self.train_episodes:
                self.checkpoint()
            self.recorder.flush_last()
        finally:
            self.store.finish(
                status,
                error,
                total_steps=self.global_step,
                train_episodes=self.train_episodes,
                solved=self.solved,
                episodes_to_solve=self.episodes_to_solve,
                final_eval_return=self.final_eval_return,
            )
            self.close_envs()

    def result(self, status: str) -> TrainResult:
        return TrainResult(
            run_id=self.run_id,
            status=status,
            train_episodes=self.train_episodes,
            total_steps=self.global_step,
            solved=self.solved,
            episodes_to_solve=self.episodes_to_solve,
            final_eval_return=self.final_eval_return,
        )


class TrainingLoop(RunOutcome):
    """What both training loops share (``Trainer``, and ``VectorTrainer`` for Fetch): the run's
    setup (seeds, record policy, solve rule, run row, recorder), its budget, metrics, episode rows,
    heartbeats, checkpoints, evaluation rollouts and the frame of ``run()``. Subclasses build the
    envs, agent and explorer (``build``) and run the loop itself (``loop``)."""

    recorder_type: type[Recorder] = Recorder
    #: Training envs; the evaluation env comes after them, so its seed is the env seed + this.
    num_envs: int = 1
    agent: Agent
    explorer: Explorer | VectorExplorer
    eval_env: gym.Env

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
    ) -> None:
        self.config = config
        self.db = db
        torch.set_num_threads(config.protocol.threads)
        self.seeds = Seeds.from_seed(config.seed)
        self.record = record or RecordPolicy()
        self.build(record_frames)
        self.rule: SolveRule | None = solve_rule(config)
        self.tracker: SolveTracker | None = self.rule.tracker() if self.rule else None
        self.show_progress = show_progress
        self.store = create_run_store(db, config, name=name, tag=tag)
        self.recorder = self.recorder_type(self.store, db, config, self.record, frames=record_frames)
        self.global_step = 0
        self.train_episodes = 0
        self.eval_episodes = 0
        self.final_eval_return: float | None = None
        self._metric_time, self._metric_step = time.perf_counter(), 0
        self._last_beat = time.monotonic()

    def build(self, record_frames: bool) -> None:
        """Make the envs, the agent and the explorer (in that order: the agent needs an env)."""
        raise NotImplementedError

    def loop(self, progress: TrainingProgress) -> None:
        """Train until ``budget_left()`` says stop."""
        raise NotImplementedError

    @property
    def run_id(self) -> int:
        return self.store.run_id

    @property
    def solved(self) -> bool:
        return self.tracker is not None and self.tracker.solved

    @property
    def episodes_to_solve(self) -> int | None:
        return None if self.tracker is None else self.tracker.episodes_to_solve

    def budget_left(self) -> bool:
        p = self.config.protocol
        if p.episodes is not None and self.train_episodes >= p.episodes:
            return False
        if p.steps is not None and self.global_step >= p.steps:
            return False
        return not (p.stop_when_solved and self.solved)

    def after_env_step(self, losses: dict[str, float] | None) -> None:
        """What is due once ``global_step`` has counted an env step: metrics, an evaluation block."""
        p = self.config.protocol
        if self.global_step % p.metrics_every_steps == 0:
            self.log_metrics(losses)
        if p.eval_every_steps and self.global_step % p.eval_every_steps == 0:
            # A separate env, so evaluating mid-episode leaves the training episodes as they are.
            self.evaluate()

    def evaluate(self) -> Any:
        """An evaluation block in ``eval_env`` (see ``eval_rollout``)."""
        raise NotImplementedError

    def eval_rollout(self, index: int, trace: EpisodeTrace | None, on_step: Any = None) -> EpisodeResult:
        """Evaluation episode ``index``: ``agent.eval_action``, never the explorer, so noise is off."""
        return run_episode(
            self.eval_env,
            self.agent.eval_action,
            seed=self.seeds.env + self.num_envs if index == 0 else None,
            trace=trace,
            on_step=on_step,
            explorer_state=lambda: {"exploration_on": 0},
            env_action=self.agent.env_action,
        )

    def log_metrics(self, losses: dict[str, float] | None) -> None:
        now = time.perf_counter()
        steps_per_second = (self.global_step - self._metric_step) / max(now - self._metric_time, 1e-9)
        self._metric_time, self._metric_step = now, self.global_step
        self.store.add_metric(self.global_step, "steps_per_second", steps_per_second)
        for key, value in {**(losses or {}), **self.explorer_numbers()}.items():
            self.store.add_metric(self.global_step, key, value)

    def explorer_numbers(self) -> dict[str, float]:
        state = {**self.explorer.state(), **self.agent.explorer_state()}
        return {k: float(v) for k, v in state.items() if v is not None}

    def episode_fields(
        self,
        phase: str,
        index: int,
        episode_return: float,
        length: int,
        solved: bool,
        state: dict[str, float | None],
    ) -> dict[str, Any]:
        """An episode row, with the explorer's ``state`` (training episodes: at their start)."""
        return {
            "phase": phase,
            "index": index,
            "global_step": self.global_step,
            "return_": episode_return,
            "length": length,
            "solved": solved,
            "epsilon": state.get("epsilon"),
            "sigma": state.get("sigma"),
            "distance": state.get("distance"),
        }

    def store_episode(self, fields: dict[str, Any], trace: EpisodeTrace | None) -> None:
        """Buffered insert, unless a recording must point at the row: then insert it now."""
        if trace is not None and (self.record.wants(trace.phase, trace.index) or self.record.wants_last):
            self.recorder.finish_episode(trace, self.store.add_episode_now(**fields))
        else:
            self.store.add_episode(**fields)

    def checkpoint(self) -> None:
        save_checkpoint(
            self.db, self.store, self.agent, self.explorer, self.config, self.global_step, self.train_episodes
        )

    def heartbeat(self) -> None:
        self.store.heartbeat(
            total_steps=self.global_step,
            train_episodes=self.train_episodes,
            solved=self.solved,
            episodes_to_solve=self.episodes_to_solve,
            final_eval_return=self.final_eval_return,
        )

    def heartbeat_if_due(self) -> None:
        if time.monotonic() - self._last_beat > HEARTBEAT_SECONDS:
            self.heartbeat()
            self._last_beat = time.monotonic()

    def update_progress(self, progress: TrainingProgress, last_return: float) -> None:
        progress.update(
            episodes=self.train_episodes,
            steps=self.global_step,
            last_return=last_return,
            eval_return=self.final_eval_return,
            explorer=self.explorer_numbers(),
            solved=self.solved,
        )

    def run(self) -> TrainResult:
        status, error = "finished", None
        self._metric_time, self._metric_step = time.perf_counter(), 0
        self._last_beat = time.monotonic()
        progress = TrainingProgress(self.config, enabled=self.show_progress, run_id=self.run_id)
        try:
            with progress:
                self.loop(progress)
        except KeyboardInterrupt:
            status, error = "interrupted", "interrupted by the user (Ctrl-C or SIGTERM)"
            raise
        except Exception as exc:
            status, error = "failed", f"{type(exc).__name__}: {exc}"
            raise
        finally:
            self.close(status, error)
        return self.result(status)


class Trainer(TrainingLoop):
    """One run of the protocol; ``run()`` returns when the budget is spent or the run is solved."""

    explorer: Explorer

    def build(self, record_frames: bool) -> None:
        # Only the env whose episodes are recorded renders: rendering is slow.
        self.env = make_env(self.config, render=record_frames and self.record.records("train"))
        self.eval_env = make_env(self.config, render=record_frames and self.record.records("eval"))
        self.agent = build_agent(self.config, self.env, self.seeds)
        self.explorer = build_explorer(self.config, self.agent, self.seeds)

    def solved_by_rule(self, result: EpisodeResult) -> bool:
        return self.rule is not None and self.rule.episode_solved(result.episode_return, result.reached_goal)

    def step_budget_spent(self) -> bool:
        steps = self.config.protocol.steps
        return steps is not None and self.global_step >= steps

    def on_train_step(
        self,
        obs: np.ndarray,
        action: Any,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool,
        info: dict[str, Any],
    ) -> None:
        # A lost life is terminal for learning only (Atari): the episode itself goes on.
        if info.get("life_lost") and getattr(self.config.agent, "terminal_on_life_loss", False):
            terminated = True
        self.agent.observe(obs, action, reward, next_obs, terminated, truncated)
        self.global_step += 1
        losses = self.agent.learn(self.global_step, self.train_episodes)
        self.explorer.after_step(self.global_step)
        self.after_env_step(losses)

    def train_episode(self) -> EpisodeResult:
        index = self.train_episodes
        self.agent.on_episode_start()
        self.explorer.on_episode_start(index)
        trace = self.recorder.new_trace("train", index)
        state_at_start = self.explorer.state()
        result = run_episode(
            self.env,
            self.explorer.select_action,
            seed=self.seeds.env if index == 0 else None,
            trace=trace,
            on_step=self.on_train_step,
            explorer_state=self.explorer_numbers,
            env_action=self.agent.env_action,
            should_stop=self.step_budget_spent,
        )
        self.train_episodes += 1
        self.store_episode(self.result_fields("train", index, result, state_at_start), trace)
        return result

    def evaluate(self) -> list[EpisodeResult]:
        """Evaluation rollouts: ``agent.eval_action``, never the explorer, so noise is off."""
        results = []
        for _ in range(self.config.protocol.eval_episodes):
            index = self.eval_episodes
            trace = self.recorder.new_trace("eval", index)
            result = self.eval_rollout(index, trace)
            self.eval_episodes += 1
            self.store_episode(self.result_fields("eval", index, result, self.explorer.state()), trace)
            results.append(result)
        if results:
            returns = [r.episode_return for r in results]
            self.final_eval_return = float(np.mean(returns))
            if self.tracker is not None:
                self.tracker.record_block(
                    [self.solved_by_rule(r) for r in results], returns, self.train_episodes
                )
        return results

    def result_fields(
        self, phase: str, index: int, result: EpisodeResult, state: dict[str, float | None]
    ) -> dict[str, Any]:
        """The episode row of a finished rollout, judged by the solve rule."""
        solved = self.solved_by_rule(result)
        return self.episode_fields(phase, index, result.episode_return, result.length, solved, state)

    def loop(self, progress: TrainingProgress) -> None:
        p = self.config.protocol
        while self.budget_left():
            result = self.train_episode()
            if p.eval_every_episodes and self.train_episodes % p.eval_every_episodes == 0:
                self.evaluate()
            self.update_progress(progress, result.episode_return)
            if p.checkpoint_every_episodes and self.train_episodes % p.checkpoint_every_episodes == 0:
                self.checkpoint()
            self.heartbeat_if_due()

    def close_envs(self) -> None:
        self.env.close()
        self.eval_env.close()


def train(config: RunConfig, db: Database, **kwargs: Any) -> TrainResult:
    """Train one run: the Fetch family through the vector-env loop (16 parallel rollouts, HER),
    everything else through ``Trainer``."""
    from pnoise_cli.training.vector_loop import train_vector, uses_vector_training  # it imports this module

    if uses_vector_training(config):
        return train_vector(config, db, **kwargs)
    return Trainer(config, db, **kwargs).run()
