"""Population training (issue #13): K runs of DQN in one process, stepped together, their
networks trained as one computation (``agents/population_dqn.py``).

Each member is a :class:`MemberTrainer`, a ``Trainer`` built exactly as the single run of its
config is (its env, evaluation env, agent, explorer, solve tracker and run row, from its own
``Seeds``), so it stores the single run's rows under the single run's config hash. The
population replaces only the loop: one step of the population is one env step of every member
still running, in the order of the single run's ``Trainer.vector_step`` (K = 1):

1. act: one batched forward gives every member's greedy action under its acting network (its
   Q-network, or parameter noise's perturbed copy theta~ of eq. 4.4); each member's explorer
   then decides as it would alone, drawing from its own generator (``MemberDQN.act_with``
   hands it the precomputed action);
2. each member steps its own env (reset where its episode ended, as the vector env's
   same-step autoreset does), stores the transition and, where an update is due, samples its
   batch (``MemberDQN.learn``);
3. one batched update for every member that sampled (eq. 2.10), and the target copies due;
4. each member goes on alone: its explorer's step (parameter noise adapts its own sigma from
   its own distance every T_adapt = 50 steps, eq. 4.7), metrics, the end of its episode with
   the evaluation rollout (thesis 5.1.1), its budget and solve rule, its policy checkpoints.

A member that is solved or out of budget is closed ``finished`` and the rest go on; one that
raises is closed ``failed`` with its error, alone. Ctrl-C or SIGTERM (at a step boundary)
closes every running member ``interrupted``. Members take no resume checkpoints (#12 restores a
single run's ``Trainer``, not a population): a stopped member is started over by the next
sweep (``pnoise resume`` of a member refuses, having nothing to resume from).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from gymnasium.vector import SyncVectorEnv
from torch import nn

from pnoise_cli.agents.population_dqn import MemberDQN, Net, PopulationQ
from pnoise_cli.config import memory
from pnoise_cli.config.run_config import RunConfig
from pnoise_cli.errors import UsageError
from pnoise_cli.explorers.param_noise import VectorParamNoise
from pnoise_cli.registry import ENVS, EXPLORERS, env_key
from pnoise_cli.training.loop import INTERRUPTED, Trainer, TrainResult, run_error
from pnoise_cli.training.run_row import create_run_store
from pnoise_cli.training.stopping import DeferredStop
from storage.db import Database
from storage.run_store import RunStore

#: Agent settings that shape the batched computation, so members must share them; every other
#: agent setting (gamma, learning rate, update and target schedules, ...) may differ per member.
SHARED_AGENT_SETTINGS = ("hidden_sizes", "layer_norm", "batch_size", "buffer_size", "loss")
POPULATION_AGENTS = ("dqn",)
#: Seconds between calls of ``Population.on_heartbeat`` (the sweep beats its cells' claims there).
HEARTBEAT_SECONDS = 5.0


def population_key(config: RunConfig) -> tuple[Any, ...] | None:
    """The cells with equal keys can train in one population; None: this cell cannot (so far:
    DQN on flat observations only)."""
    if config.agent_name not in POPULATION_AGENTS or ENVS[config.env.id].family == "atari":
        return None
    shared = tuple(repr(getattr(config.agent, name)) for name in SHARED_AGENT_SETTINGS)
    return (config.agent_name, env_key(config.env.id, config.env.kwargs), shared, config.protocol.threads)


def check_population(configs: Sequence[RunConfig], available: int | None = None) -> None:
    """One line (UsageError) unless ``configs`` can train as one population that fits in memory."""
    keys = {population_key(c) for c in configs}
    if None in keys:
        bad = next(c for c in configs if population_key(c) is None)
        raise UsageError(
            f"--population trains {', '.join(POPULATION_AGENTS)} on flat observations only (so far):"
            f" not {bad.agent_name} on {bad.env.id}"
        )
    if len(keys) > 1:
        raise UsageError(
            "a population's cells must share agent, env with its kwargs, protocol.threads and the"
            f" agent settings {', '.join(SHARED_AGENT_SETTINGS)}"
        )
    check_population_memory(configs, available)


def check_population_memory(configs: Sequence[RunConfig], available: int | None = None) -> int:
    """K members cost K single runs (``config.memory.estimate``: their replay memories, now rows
    of one (K, capacity, ...) array, dominate; the (K, P) parameter tensors replace the
    members' own); refuse, in one line, a population that would not fit. Returns the bytes."""
    estimates = [
        memory.estimate(c, ENVS[c.env.id].family, perturbs_policy=EXPLORERS[c.explorer_name].perturbs_policy)
        for c in configs
    ]
    total = sum(e.total for e in estimates)
    if available is None:
        available = memory.available_memory()
    if available is not None and total > available:
        replay = sum(e.parts["replay"] for e in estimates)
        raise UsageError(
            f"--population {len(configs)} needs about {memory.format_bytes(total)} of memory"
            f" ({len(configs)} members, {memory.format_bytes(replay)} of it replay, sized by"
            f" agent.buffer_size) but {memory.format_bytes(available)} is available here:"
            " lower --population or agent.buffer_size"
        )
    return total


def create_member_store(
    db: Database, config: RunConfig, *, tag: str | None, population: dict[str, Any]
) -> RunStore:
    """The member's run row: a single run's, with the population it trains in recorded beside
    the package versions (``package_versions["population"]``)."""
    return create_run_store(db, config, name=None, tag=tag, provenance_extra={"population": population})


def population_record(configs: Sequence[RunConfig], index: int, first_run: int | None) -> dict[str, Any]:
    """What a member's row records of its population: its size, this member's place, the run id
    of its first member (None for the first itself) and every member's explorer and seed."""
    return {
        "size": len(configs),
        "index": index,
        "first_run": first_run,
        "members": [f"{c.explorer_name} seed {c.seed}" for c in configs],
    }


class MemberTrainer(Trainer):
    """One member: its ``Trainer`` as the single run builds it, stepped by the population."""

    def __init__(self, config: RunConfig, db: Database, store: RunStore, position: int) -> None:
        super().__init__(config, db, store=store, show_progress=False)
        self.position = position
        assert self.num_envs == 1, "a member runs one env"
        self.member = MemberDQN.adopt(self.agent)  # type: ignore[arg-type]
        assert isinstance(self.envs, SyncVectorEnv), "a member's env is stepped in this process"
        self.env = self.envs.envs[0]
        self.obs: np.ndarray = np.zeros(0)
        self.action: Any = None
        self.transition: tuple[Any, ...] = ()
        self.result: TrainResult | None = None
        # Fixed for the run (parameter noise perturbs its copy in place): looked up once.
        self.policy = self.acting_policy()

    def acting_policy(self) -> nn.Module:
        """The network this member's explorer acts with: parameter noise's perturbed copy, else
        the Q-network itself (eps-greedy, none)."""
        if isinstance(self.explorer, VectorParamNoise):
            return self.explorer.perturbed_policies[0]
        return self.agent.policy

    def begin(self) -> None:
        obs, _ = self.envs.reset(seed=self.seeds.env)
        self.obs = obs
        self.start_episode(0)

    def act(self, action: int) -> None:
        """The explorer's choice, given the population's greedy ``action`` of its acting network."""
        member = self.member
        member.acting = (self.policy, action)
        self.action = self.explorer.select_actions(self.obs)[0]
        member.acting = None

    def act_and_step(self, action: int) -> bool:
        """``act`` and ``step_env``; True where the member sampled a batch to learn from."""
        self.act(action)
        self.step_env()
        return self.member.pending is not None

    def step_env(self) -> None:
        """``Trainer.vector_step`` up to the update: the env step (with the vector env's same-step
        reset), the transition stored and learned from (the update itself is the population's)."""
        next_obs, reward, terminated, truncated, info = self.env.step(self.agent.env_action(self.action))
        over = bool(terminated or truncated)
        final_obs = next_obs
        if over:
            next_obs, _ = self.env.reset()
        self.vector_steps += 1
        self.learn_from(
            0, self.obs[0], self.action, float(reward), final_obs, bool(terminated), bool(truncated), info
        )
        self.obs = np.asarray(next_obs)[None]
        self.transition = (over,)

    def after_update(self) -> bool:
        """The rest of the vector step and of the loop's turn; False once the run is done."""
        (over,) = self.transition
        self.explorer.after_step(self.vector_steps)
        self.after_env_step()
        if over:
            self.finish_episode(0)
        if not self.budget_left():
            self.end("finished", None)
            return False
        if over:
            self.start_episode(0)
        self.heartbeat_if_due()
        if self._policy_checkpoint_due:
            self._policy_checkpoint_due = False
            self.checkpoint()
        return True

    def report_loss(self, loss: float) -> None:
        # DQNAgent.learn reports every 100th gradient step's loss.
        if self.agent.gradient_steps % 100 == 0:
            self.last_losses = {"loss": loss}

    def end(self, status: str, error: str | None, fault: BaseException | None = None) -> None:
        self.result = self.result_of(self.close(status, error, fault))


@dataclass
class Acting:
    """Which networks the population evaluates to act: the Q-networks, the perturbed copies
    (rows of ``perturbed``), or both, and per member which one it acts with."""

    q_net: Net
    perturbed: Net | None
    uses_perturbed: list[bool]


class Population:
    """K members trained in lockstep; ``run()`` returns each member's result, in order."""

    def __init__(self, configs: Sequence[RunConfig], db: Database, *, tag: str | None = None) -> None:
        check_population(configs)
        self.db = db
        self.members: list[MemberTrainer] = []
        first_run: int | None = None
        for i, config in enumerate(configs):
            store = self.create_store(config, tag, population_record(configs, i, first_run))
            first_run = first_run if first_run is not None else store.run_id
            self.members.append(MemberTrainer(config, db, store, i))
        self.q = PopulationQ([m.member for m in self.members])
        self.acting = self.bind_acting()
        self.stop = DeferredStop()
        self.on_heartbeat: Callable[[], None] | None = None
        self._beat = time.monotonic()

    def create_store(self, config: RunConfig, tag: str | None, population: dict[str, Any]) -> RunStore:
        """Overridden by the sweep to link each member's row to its cell's claim."""
        return create_member_store(self.db, config, tag=tag, population=population)

    def bind_acting(self) -> Acting:
        perturbed_rows = torch.zeros_like(self.q.params)
        uses = []
        for i, m in enumerate(self.members):
            policy = m.acting_policy()
            uses.append(policy is not m.agent.policy)
            if uses[-1]:
                self.q.bind_policy(i, policy, perturbed_rows)
        perturbed = Net.of(self.q.layout, perturbed_rows) if any(uses) else None
        return Acting(self.q.q_net, perturbed, uses)

    def greedy_actions(self) -> list[int]:
        """Every member's greedy action under its acting network (finished members' too: one
        batched forward of all K costs what one of the running ones would)."""
        obs = torch.from_numpy(np.concatenate([m.obs for m in self.members]))
        acting = self.acting
        greedy = self.q.greedy(acting.q_net, obs) if not all(acting.uses_perturbed) else []
        if acting.perturbed is None:
            return greedy
        perturbed = self.q.greedy(acting.perturbed, obs)
        return [perturbed[i] if p else greedy[i] for i, p in enumerate(acting.uses_perturbed)]

    def step(self, running: list[MemberTrainer]) -> list[MemberTrainer]:
        """One env step of every running member; returns those still running."""
        greedy = self.greedy_actions()
        alive, learners = [], []
        for m in running:
            # ``guard`` inlined: this loop runs K times a step.
            try:
                learns = m.act_and_step(greedy[m.position])
            except Exception as exc:
                self.fail(m, exc)
                continue
            alive.append(m)
            if learns:
                learners.append(m.position)  # in member order, as ``running`` is
        losses = self.q.update(learners)
        if losses is not None:
            for i, loss in zip(learners, losses.tolist(), strict=True):
                self.members[i].report_loss(loss)
        still = []
        for m in alive:
            try:
                if m.after_update():
                    still.append(m)
            except Exception as exc:
                self.fail(m, exc)
        return still

    def guard(self, member: MemberTrainer, work: Callable[[], object]) -> bool:
        """Run ``work`` for ``member``; if it raises, the member alone ends failed. False when
        the member is no longer running."""
        try:
            result = work()
        except Exception as exc:
            self.fail(member, exc)
            return False
        return result is not False

    def fail(self, member: MemberTrainer, exc: Exception) -> None:
        """``member`` raised ``exc``: it alone ends failed."""
        member.member.pending, member.member.pending_target = None, False
        # close stored what it could (a full disk raises once the row says so); the others go on.
        with contextlib.suppress(Exception):
            member.end("failed", run_error(exc, self.db), fault=exc)
        if member.result is None:
            member.result = TrainResult(
                member.run_id, "failed", member.train_episodes, member.global_step, False, None, None
            )

    def run(self) -> list[TrainResult]:
        running = list(self.members)
        for m in running:
            m._metric_time, m._last_beat = time.perf_counter(), time.monotonic()
        running = [m for m in running if self.guard(m, m.begin)]
        try:
            with self.stop:
                while running:
                    running = self.step(running)
                    self.heartbeat()
                    if self.stop.requested:
                        raise KeyboardInterrupt
        except KeyboardInterrupt:
            for m in running:
                if m.result is None:
                    m.end("interrupted", INTERRUPTED)
            raise
        except BaseException as exc:
            for m in running:
                if m.result is None:
                    m.end("failed", run_error(exc, self.db))
            raise
        return [m.result for m in self.members if m.result is not None]

    def heartbeat(self) -> None:
        if self.on_heartbeat is not None and time.monotonic() - self._beat > HEARTBEAT_SECONDS:
            self._beat = time.monotonic()
            self.on_heartbeat()
