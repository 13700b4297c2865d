"""One member of a population: its ``Trainer`` as the single run builds it, stepped by the
population (``population.Population``)."""

from __future__ import annotations

from collections.abc import Callable, Generator
from typing import Any

import numpy as np
from gymnasium.vector import SyncVectorEnv
from torch import nn

from pnoise_cli.config.run_config import RunConfig
from pnoise_cli.episodes.record_policy import RecordPolicy
from pnoise_cli.explorers.param_noise import VectorParamNoise
from pnoise_cli.population.hook import attach
from pnoise_cli.population.learners import check_member
from pnoise_cli.training import ending
from pnoise_cli.training.loop import LEARNED, Trainer, TrainResult
from pnoise_cli.training.vector_env import Transition
from storage.db import Database
from storage.run_store import RunStore


class MemberTrainer(Trainer):
    """One member: its ``Trainer`` as the single run builds it, stepped by the population."""

    def __init__(
        self,
        config: RunConfig,
        db: Database,
        store: RunStore,
        position: int,
        record: RecordPolicy | None = None,
        record_frames: bool = False,
    ) -> None:
        """``record``, ``record_frames``: a resumed member's, as its run was started with
        (``population.resume``)."""
        super().__init__(
            config, db, store=store, show_progress=False, record=record, record_frames=record_frames
        )
        self.position = position
        assert self.num_envs == 1, "a member runs one env"
        check_member(self.agent)
        #: The agent defers its updates to the population, and takes the actions it computes.
        self.hook = attach(self.agent)
        assert isinstance(self.envs, SyncVectorEnv), "a member's env is stepped in this process"
        self.env = self.envs.envs[0]
        self.obs: np.ndarray = np.zeros(0)
        self.given_action: Any = None
        #: The step in progress (``begin_step``): yields the observations its evaluation asks
        #: actions for, returns at the step's end.
        self.stepping: Generator[Any, Any, Any] | None = None
        self.episode_over = False
        self.result: TrainResult | None = None
        #: Brings the member's own tensors up to date with the population's (``Learner.to_host``).
        self.host_sync: Callable[[], None] = lambda: None
        # Fixed for the run (parameter noise perturbs its copy in place): looked up once.
        self.policy = self.acting_policy()

    def acting_policy(self) -> nn.Module:
        """The network this member's explorer acts with: parameter noise's perturbed copy, else
        the agent's policy itself (eps-greedy, Gaussian, OU, none)."""
        if isinstance(self.explorer, VectorParamNoise):
            return self.explorer.perturbed_policies[0]
        return self.agent.policy

    def begin(self) -> bool:
        """The member's start, as ``Trainer.loop``'s: a fresh one resets its env and begins its
        first episode; a resumed one goes on from its restored observation and episode in
        progress (and one stopped with no budget left ends finished here). False: it is done."""
        if self._resumed_obs is not None:
            self.obs, self._resumed_obs = np.asarray(self._resumed_obs), None
            if not self.budget_left():
                self.end("finished", None)
                return False
            return True
        obs, _ = self.envs.reset(seed=self.seeds.env)
        self.obs = obs
        self.start_episode(0)
        return True

    def restore_state(self, state: dict[str, Any]) -> None:
        """``Trainer.restore_state``, then the population's hook back on the agent: a state a
        single run saved holds its agent without one (``deferred`` None)."""
        super().restore_state(state)
        self.agent.deferred = self.hook

    def begin_step(self, action: Any) -> None:
        """The member's step (``Trainer.steps``, its single run's) with the population's
        ``action`` of its acting network, up to its update (``LEARNED``), which it deferred to
        the population; ``stepping`` goes on from there (``Population.advance``)."""
        self.given_action = action
        self.stepping = self.steps(self.obs)
        asked = next(self.stepping)
        assert asked is LEARNED, "a member's step learns before it evaluates"

    def select_actions(self, obs: Any) -> Any:
        """The explorer's choice, given the population's action of its acting network."""
        hook = self.hook
        hook.acting = (self.policy, self.given_action)
        actions = super().select_actions(obs)
        hook.acting = None
        return actions

    def step_envs(self, actions: Any) -> tuple[Any, list[Transition]]:
        """The member's one env stepped in this process, reset where its episode ended (as the
        vector env's same-step autoreset does)."""
        next_obs, reward, terminated, truncated, info = self.env.step(self.agent.env_action(actions[0]))
        self.episode_over = bool(terminated or truncated)
        final_obs = next_obs
        if self.episode_over:
            next_obs, _ = self.env.reset()
        self.obs = np.asarray(next_obs)[None]
        return self.obs, [(float(reward), final_obs, bool(terminated), bool(truncated), info)]

    def end_step(self) -> bool:
        """What ``Trainer.loop`` does between two steps (heartbeat, the checkpoints due), then its
        budget; False once the run is done."""
        self.heartbeat_if_due()
        self.at_boundary(self.obs)
        if not self.budget_left():
            self.end("finished", None)
            return False
        return True

    def save_own_resume_point(self) -> None:
        self.save_resume_point(self.obs)

    def checkpoint(self) -> None:
        self.host_sync()  # a policy checkpoint, and the final one (``ending.close``)
        super().checkpoint()

    def save_resume_point(self, obs: Any) -> None:
        """A single run's resume checkpoint: the member's state is its single run's (its agent is
        the single run's, its population's hook left out: ``hook.MemberHook``), so ``pnoise
        resume`` continues it as a single run, or the next sweep as a member again
        (``population.resume``), to the episodes the uninterrupted single run stores."""
        self.host_sync()
        super().save_resume_point(obs)

    def end(self, status: str, error: str | None, fault: BaseException | None = None) -> None:
        self.result = ending.result_of(self, ending.close(self, status, error, fault))
