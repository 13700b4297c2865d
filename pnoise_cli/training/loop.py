"""The training loop: act, step, store, learn, adapt, evaluate, checkpoint, log.

Every run trains here, over a gymnasium vector env of K copies of its env (K = 1 for one env;
the Fetch tasks use 16, thesis 5.4.1.1), as stable-baselines3 and cleanrl do:

- A vector step advances K envs; ``global_step`` counts env steps over all of them (500 000 in
  Table 5.4), so an epoch of 2500 steps is ~156 vector steps with K = 16. The agent observes the
  K transitions one by one and ``learn`` runs after each, so updates per env step do not depend
  on K. The explorer acts on the K observations at once and is stepped once per vector step,
  right after the last env's transition is learned from (parameter noise adapts sigma every
  T_adapt = 50 env steps counted over all envs, Algorithm 5).
- Each env's episode has its own start: the explorer is told which env starts
  (``on_env_episode_start``), so parameter noise re-samples that env's perturbation only and
  every env's policy stays fixed through its episode (thesis 4.1).
- Evaluation runs in a separate env (so evaluating mid-episode leaves the training episodes as
  they are) with ``agent.eval_action``, never the explorer, so noise is off: after every
  ``protocol.eval_every_episodes`` training episodes (the chain protocol of thesis 5.1.1: one
  rollout after each) and/or every ``protocol.eval_every_steps`` env steps (a block of
  ``eval_episodes``, continuous control and Fetch).
- Whether an episode is solved is the solve rule's verdict alone (``rule.episode_solved``); the
  run is solved when its tracker says so (the chain: ``solve_window`` consecutive optimal
  evaluation returns) and stops there unless ``protocol.stop_when_solved`` is false.
- The budget (``protocol.episodes``, ``protocol.steps``) is checked after every env step; an
  episode the budget cuts short is not stored.
- Every ``protocol.checkpoint_every_steps`` env steps and ``protocol.checkpoint_every_minutes``
  of wall time, and when Ctrl-C or SIGTERM stops it
  (``stopping.DeferredStop``), the run saves its whole state between two vector steps
  (``resume_state``: agent, explorer, every env and random generator, the counters, the running
  episodes, the solve tracker), from which ``pnoise resume`` continues it exactly
  (``training.resume``); policy checkpoints due after a training episode are written there too.
- Everything stored goes through the run's ``RunRecord`` (training/run_record.py): its row,
  episodes, metrics (``StepMetrics``), heartbeat, checkpoints, and, however the run ends
  (``close``), what it has and how it ended, a write without room included (``StorageFull``).
  When checkpoints are due is ``CheckpointPacing``'s; what a resume checkpoint holds,
  ``resume_state``'s; what a run's end stores and reports, ``ending``'s.
"""

from __future__ import annotations

from collections.abc import Generator
from functools import partial
from typing import Any

import torch

from pnoise_cli.agents.base import Agent
from pnoise_cli.config.run_config import RunConfig
from pnoise_cli.episodes.record_policy import RecordPolicy
from pnoise_cli.episodes.rollout import drive
from pnoise_cli.explorers.vector import env_slice
from pnoise_cli.registry import Seeds, build_agent, build_explorer, solve_rule
from pnoise_cli.registry.solve import EpisodeOutcome, SolveRule, SolveTracker
from pnoise_cli.training import checkpoint_pacing, ending, evaluation_block, resume_state, vector_env
from pnoise_cli.training.checkpoint_pacing import CheckpointPacing
from pnoise_cli.training.metrics import StepMetrics
from pnoise_cli.training.progress import TrainingProgress
from pnoise_cli.training.result import TrainResult
from pnoise_cli.training.run_record import RunRecord, StorageFull, create_run_store, run_error
from pnoise_cli.training.running_episode import RunningEpisode, collect_frames, collect_scene
from pnoise_cli.training.stopping import DeferredStop
from pnoise_cli.training.vector_env import EnvFactory, Transition, default_env_factory, num_envs_of, run_envs
from storage.db import Database
from storage.errors import no_room
from storage.run_store import RunStore, RunTakenOver

INTERRUPTED = "interrupted by the user (Ctrl-C or SIGTERM)"
#: The status a member reports when another process took its run over (``RunTakenOver``): the
#: stored status is the new owner's.
TAKEN_OVER = "taken over"
#: Vector steps between progress-bar updates (and after every finished episode).
PROGRESS_EVERY_VECTOR_STEPS = 64
#: What ``Trainer.steps`` yields once an env's transition is learned from: a population's member
#: deferred its update there, which its population runs batched for every member.
LEARNED = "learned"


class Trainer:
    """One run of the protocol; ``run()`` returns when the budget is spent or the run is solved."""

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
        store: RunStore | None = None,
    ) -> None:
        """``store``: the run's row exists already (``pnoise resume`` continues it); else a new
        row is made."""
        self.config = config
        self.db = db
        torch.set_num_threads(config.protocol.threads)
        self.seeds = Seeds.from_seed(config.seed)
        self.record = record or RecordPolicy()
        self.record_frames = record_frames
        self.num_envs = num_envs_of(config)
        # Only the envs whose episodes are recorded render: rendering is slow.
        self.envs, self.eval_env = run_envs(
            config,
            env_factory or partial(default_env_factory, config),
            render_train=record_frames and self.record.records("train"),
            render_eval=record_frames and self.record.records("eval"),
        )
        self.agent: Agent = build_agent(config, self.eval_env, self.seeds)
        self.agent.bind_env(self.eval_env)
        self.explorer = build_explorer(config, self.agent, self.seeds, self.num_envs)
        self.rule: SolveRule | None = solve_rule(config)
        self.tracker: SolveTracker | None = self.rule.tracker() if self.rule else None
        self.show_progress = show_progress
        store = store or create_run_store(db, config, name=name, tag=tag)
        self.run_record = RunRecord(db, store, config, self.record, frames=record_frames)
        self.metrics = StepMetrics(self.run_record)
        self.pacing = CheckpointPacing(config.protocol)
        self.global_step = 0
        self.vector_steps = 0
        self.train_episodes = 0
        self.episodes_started = 0
        self.eval_episodes = 0
        self.final_eval_return: float | None = None
        self.final_eval_successes: tuple[int, int] | None = None
        self.last_return = 0.0
        self.last_losses: dict[str, float] | None = None
        self.running: list[RunningEpisode] = []
        #: There is a resume checkpoint to go on from (one saved, or the one this run resumed
        #: from): an interrupted run then says `pnoise resume`.
        self.resumable = False
        self._resumed_obs: Any = None  # the observations to go on from, once restore_state ran
        self.stop = DeferredStop()

    # -- the run's state ----------------------------------------------------------------------

    @property
    def run_id(self) -> int:
        return self.run_record.run_id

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

    def episode_solved(self, outcome: EpisodeOutcome) -> bool:
        return self.rule is not None and self.rule.episode_solved(outcome)

    def explorer_numbers(self) -> dict[str, float]:
        state = {**self.explorer.state(), **self.agent.explorer_state()}
        return {k: float(v) for k, v in state.items() if v is not None}

    # -- training episodes --------------------------------------------------------------------

    def start_episode(self, k: int) -> None:
        """Env ``k`` begins a new training episode: the explorer re-samples for that env only."""
        index = self.episodes_started
        self.episodes_started += 1
        self.agent.on_episode_start()
        self.explorer.on_env_episode_start(k, index)
        trace = self.run_record.new_trace("train", index)
        episode = RunningEpisode(index, trace, self.explorer.state())
        if k < len(self.running):
            self.running[k] = episode
        else:
            self.running.append(episode)

    def finish_episode(self, k: int) -> Generator[Any, Any, None]:
        """Store env ``k``'s finished episode (with the explorer's state at its start), then
        whatever is due after a training episode: an evaluation (as steps), a checkpoint."""
        episode = self.running[k]
        self.train_episodes += 1
        self.last_return = episode.episode_return
        outcome = episode.outcome()
        solved = self.episode_solved(outcome)
        self.run_record.add_episode(
            "train", episode.index, self.global_step, outcome, solved, episode.state_at_start, episode.trace
        )
        p = self.config.protocol
        if p.eval_every_episodes and self.train_episodes % p.eval_every_episodes == 0:
            yield from self.evaluate_after_episode()
        self.pacing.episode_done(self.train_episodes)

    def vector_step(self, obs: Any) -> Any:
        """One step of all K envs, ``steps`` driven straight through: the agent updates in its own
        ``learn``, and its ``eval_action`` answers the evaluations due. Returns the next
        observations (reset ones where an episode ended)."""
        steps = self.steps(obs)
        try:
            asked = next(steps)
            while True:
                asked = steps.send(None if asked is LEARNED else self.agent.eval_action(asked))
        except StopIteration as end:
            return end.value

    def steps(self, obs: Any) -> Generator[Any, Any, Any]:
        """One step of all K envs, in the one order a step has: the single run drives it through
        (``vector_step``), a population each of its members side by side (population/population.py:
        to ``LEARNED`` it runs their deferred updates batched; each observation an evaluation yields
        it answers for all of them in one batch). Returns the next observations."""
        collect_frames(self.envs, self.running)
        collect_scene(self.envs, self.running, self.eval_env)
        actions = self.select_actions(obs)
        next_obs, transitions = self.step_envs(actions)
        self.vector_steps += 1
        explorer_stepped = False
        for k, (reward, last_obs, terminated, truncated, info) in enumerate(transitions):
            self.learn_from(k, env_slice(obs, k), actions[k], reward, last_obs, terminated, truncated, info)
            yield LEARNED
            if k == self.num_envs - 1:
                # After the vector step's last transition, before what is due at its env step:
                # with one env, an evaluation at step t sees the explorer as adapted at t.
                self.explorer.after_step(self.vector_steps)
                explorer_stepped = True
            self.after_env_step()
            over = terminated or truncated
            if over:
                yield from self.finish_episode(k)
            if not self.budget_left():
                break
            if over:
                self.start_episode(k)
        if not explorer_stepped:
            self.explorer.after_step(self.vector_steps)
        return next_obs

    def select_actions(self, obs: Any) -> Any:
        """The explorer's actions for the K observations (a population's member is handed the
        action its population computed: ``MemberTrainer``)."""
        return self.explorer.select_actions(obs)

    def step_envs(self, actions: Any) -> tuple[Any, list[Transition]]:
        """Step the K envs: the next observations and each env's transition (a population's
        member steps its one env itself: ``MemberTrainer``)."""
        return vector_env.step_envs(self.envs, self.agent.env_action(actions))

    def learn_from(
        self,
        k: int,
        obs: Any,
        action: Any,
        reward: float,
        next_obs: Any,
        terminated: bool,
        truncated: bool,
        info: dict[str, Any],
    ) -> None:
        """Env ``k``'s transition: into its episode (and trace), to the agent, one env step."""
        self.running[k].add_step(self.explorer_numbers, obs, action, reward, terminated, truncated, info)
        self.agent.observe(obs, action, reward, next_obs, terminated, truncated, env_index=k, info=info)
        self.global_step += 1
        losses = self.agent.learn(self.global_step, self.train_episodes)
        if losses:
            self.last_losses = losses

    def after_env_step(self) -> None:
        """What is due once ``global_step`` has counted an env step: metrics, an evaluation block."""
        p = self.config.protocol
        if self.global_step % p.metrics_every_steps == 0:
            self.metrics.write(self.global_step, self.last_losses, self.explorer_numbers())
        if p.eval_every_steps and self.global_step % p.eval_every_steps == 0:
            evaluation_block.store_block_metrics(self, self.evaluate())

    # -- evaluation ---------------------------------------------------------------------------

    def evaluate(self) -> list[bool]:
        """``eval_episodes`` noise-free rollouts in the evaluation env, each stored and judged by
        the solve rule; the tracker sees them as one block. Returns the solved flags."""
        return drive(self.evaluation(), self.agent.eval_action)

    def evaluate_after_episode(self) -> Generator[Any, Any, list[bool]]:
        """The evaluation due after a training episode (thesis 5.1.1), as steps (``steps``)."""
        return self.evaluation()

    def evaluation(self) -> Generator[Any, Any, list[bool]]:
        """``evaluate`` as steps (``evaluation_block.evaluation``)."""
        return evaluation_block.evaluation(self)

    def checkpoint(self) -> None:
        self.run_record.save_checkpoint(self.agent, self.explorer, self.global_step, self.train_episodes)

    def heartbeat_if_due(self) -> None:
        self.run_record.heartbeat_if_due(partial(ending.outcome, self))

    # -- the run ------------------------------------------------------------------------------

    def loop(self, progress: TrainingProgress) -> None:
        if self._resumed_obs is not None:  # a resumed run goes on where it stopped: no reset
            obs, self._resumed_obs = self._resumed_obs, None
        else:
            obs, _ = self.envs.reset(seed=self.seeds.env)  # env k gets seed + k
            for k in range(self.num_envs):
                self.start_episode(k)
        with self.stop:
            while self.budget_left():
                episodes_before = self.train_episodes
                obs = self.vector_step(obs)
                if progress.enabled and (
                    self.train_episodes != episodes_before
                    or self.vector_steps % PROGRESS_EVERY_VECTOR_STEPS == 0
                ):
                    progress.show(self)
                self.heartbeat_if_due()
                self.at_boundary(obs)

    def at_boundary(self, obs: Any) -> None:
        """Between two vector steps: the checkpoints due, and the stop a signal asked for (after
        saving the state to resume from, ``KeyboardInterrupt``: the run ends interrupted)."""
        if self.pacing.take_policy_checkpoint():
            self.checkpoint()
        if self.stop.requested or self.resume_point_due():
            self.save_resume_point(obs)
        if self.stop.requested:
            raise KeyboardInterrupt

    def resume_point_due(self) -> bool:
        """A periodic resume checkpoint is due (``CheckpointPacing``) with budget left to resume into."""
        return self.pacing.resume_point_due(self.global_step) and self.budget_left()

    def save_resume_point(self, obs: Any) -> None:
        started = checkpoint_pacing.now()
        state = resume_state.capture(self, obs)
        self.run_record.save_resume_point(state, self.global_step, self.train_episodes)
        self.pacing.resume_point_saved(self.global_step, started)
        self.resumable = True

    # -- resuming -----------------------------------------------------------------------------

    def parts(self) -> dict[str, Any]:
        """The run's stateful parts besides its envs and the loop's own counters."""
        return {"agent": self.agent, "explorer": self.explorer, "tracker": self.tracker, "seeds": self.seeds}

    def restore_state(self, state: dict[str, Any]) -> None:
        """Put this freshly built run (same config) in the state ``resume_state`` saved; ``run``
        then goes on from there without resetting the envs."""
        self._resumed_obs = resume_state.restore(self, state)

    def start_clocks(self) -> None:
        """The heartbeat, steps/s and the resume checkpoints' time rule count from now (``run``,
        and a population's start)."""
        self.metrics.start_clock()
        self.pacing.start()
        self.run_record.start_heartbeat()

    def run(self) -> TrainResult:
        self.start_clocks()
        progress = TrainingProgress(
            self.config,
            enabled=self.show_progress,
            run_id=self.run_id,
            start_episodes=self.train_episodes,
            start_steps=self.global_step,
        )
        try:
            with progress:
                self.loop(progress)
                progress.show(self)
        except KeyboardInterrupt:
            ending.close(self, "interrupted", INTERRUPTED)
            raise
        except RunTakenOver:
            ending.abandon(self)
            raise
        except Exception as exc:
            ending.close(self, "failed", run_error(exc, self.db), fault=exc)
            raise
        except BaseException as exc:  # SystemExit and the like: the run did not get to its end
            ending.close(self, "failed", f"{type(exc).__name__}: {exc}")
            raise
        return ending.result_of(self, ending.close(self, "finished", None))


def train(config: RunConfig, db: Database, **kwargs: Any) -> TrainResult:
    """Train one run (see ``Trainer``)."""
    try:
        trainer = Trainer(config, db, **kwargs)
    except Exception as exc:
        full = no_room(exc)
        if full is None:
            raise
        raise StorageFull(f"cannot start the run: {full.describe(db.where, db.data_dir)}") from exc
    return trainer.run()
