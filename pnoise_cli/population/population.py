"""Population training (issue #13): K runs of DQN, Bootstrapped DQN or DDPG in one process,
stepped together, their networks trained as one computation (``population/dqn.py``,
``population/bootstrapped.py``, ``population/ddpg.py``, through ``population/learners.py``).

Each member is a :class:`MemberTrainer`, a ``Trainer`` built exactly as the single run of its
config is (its env, evaluation env, agent, explorer, solve tracker and run row, from its own
``Seeds``), so it stores the single run's rows under the single run's config hash. The
population replaces only the loop: one step of the population is one env step of every member
still running, each member's step the single run's own (``Trainer.steps``, K = 1), advanced by
the population to where it does the members' work batched:

1. act: one batched forward gives every member's action under its acting network (DQN's greedy
   action of its Q-network, DDPG's actor output; or of parameter noise's perturbed copy theta~
   of eq. 4.4); each member's explorer then decides as it would alone, drawing from its own
   generator (the member's ``select_actions`` hands it the precomputed action);
2. each member steps its own env (reset where its episode ended, as the vector env's
   same-step autoreset does), stores the transition and, where an update is due, samples its
   batch (the member's ``learn``), up to ``LEARNED``;
3. one batched update for every member that sampled (DQN: eq. 2.10 and the target copies due;
   DDPG: eqs. 2.11 and 2.12 and the soft target updates);
4. each member's step goes on: its explorer's step (parameter noise adapts its own sigma from
   its own distance every T_adapt = 50 steps, eq. 4.7), metrics, the end of its episode with
   the evaluation rollout (thesis 5.1.1: the members' rollouts stepped side by side, their
   actions in one batched forward), its budget and solve rule; then, between two steps, its
   policy checkpoints and resume points, as ``Trainer.loop``'s.

A member that is solved or out of budget is closed ``finished`` and the rest go on; one that
raises is closed ``failed`` with its error, alone. Ctrl-C or SIGTERM (at a step boundary)
closes every running member ``interrupted``. Each member takes the resume checkpoints a single
run takes (every ``protocol.checkpoint_every_steps``; every ``protocol.checkpoint_every_minutes``,
on one clock for all the members, so all of them at one step boundary; and when stopped), in the
single run's format: its state is its single run's, so ``pnoise resume`` continues a stopped
member as a single run, and the next sweep resumes it as a member of its population again
(``create_member``, ``population/resume.py``), to the episodes the uninterrupted run stores.

With a ``device`` (``--device cuda``) the batched computation runs on copies of the
members' rows there (``population/placement.py``): the learner brings the rows up to date where a
member's own code reads them (its checkpoints call ``Learner.to_host``; what parameter noise
reads at every step, the learner copies itself), and members match their single runs to
floating-point tolerance rather than bit for bit.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch

from pnoise_cli.config.run_config import RunConfig
from pnoise_cli.population.checks import (
    HEARTBEAT_SECONDS,
    check_population,
    create_member_store,
    observation_rows,
    population_record,
)
from pnoise_cli.population.learners import learner_for
from pnoise_cli.population.member import MemberTrainer
from pnoise_cli.training import ending
from pnoise_cli.training.checkpoint_pacing import ResumeClock
from pnoise_cli.training.loop import INTERRUPTED, TAKEN_OVER, TrainResult
from pnoise_cli.training.run_record import run_error
from pnoise_cli.training.stopping import DeferredStop
from storage.db import Database
from storage.run_store import RunStore, RunTakenOver


class Population:
    """K members trained in lockstep; ``run()`` returns each member's result, in order."""

    def __init__(
        self,
        configs: Sequence[RunConfig],
        db: Database,
        *,
        tag: str | None = None,
        device: torch.device | None = None,
    ) -> None:
        check_population(configs)
        self.db = db
        self.device = device
        self.members: list[MemberTrainer] = []
        first_run: int | None = None
        for i, config in enumerate(configs):
            member = self.create_member(config, i, tag, population_record(configs, i, first_run, device))
            first_run = first_run if first_run is not None else member.run_id
            self.members.append(member)
        #: The members in ``learner`` (each at its ``position``): all of them, then, where the
        #: learner compacts, those still running. Built once every member is in its state (a
        #: resumed one restored): it batches views of their parameters, replays and optimizers.
        self.active = list(self.members)
        self.learner = learner_for([m.agent for m in self.members], [m.policy for m in self.members], device)
        # One time rule for all (``ResumeClock.share``): a round of the members' resume
        # checkpoints at one step boundary, its cost counted all together.
        self.resume_clock = ResumeClock.share([c.protocol.checkpoint_every_minutes for c in configs])
        for m in self.members:
            m.host_sync = self.sync_host
            m.pacing.share_clock(self.resume_clock)
        self.stop = DeferredStop()
        self.on_heartbeat: Callable[[], None] | None = None
        self._beat = time.monotonic()
        self._in_step = False

    def sync_host(self) -> None:
        self.learner.to_host()

    def create_member(
        self, config: RunConfig, position: int, tag: str | None, population: dict[str, Any]
    ) -> MemberTrainer:
        """A fresh member on a new row (``population``: what the row records of its population);
        the sweep overrides it to resume a cell's stopped run as the member
        (``population.resume``)."""
        return MemberTrainer(config, self.db, self.create_store(config, tag, population), position)

    def create_store(self, config: RunConfig, tag: str | None, population: dict[str, Any]) -> RunStore:
        return create_member_store(self.db, config, tag=tag, population=population)

    def actions(self) -> list[Any]:
        """Every active member's action under its acting network (stopped members' too where
        the learner keeps them: one batched forward of all K costs what one of the running
        ones would)."""
        return self.learner.actions(observation_rows([m.obs[0] for m in self.active]))

    def update(self, learners: list[int]) -> dict[int, dict[str, float]]:
        """The batched update of the members at positions ``learners`` (those that sampled a
        batch this step); the losses of those that report them."""
        return self.learner.update(learners)

    def step(self, running: list[MemberTrainer]) -> list[MemberTrainer]:
        """One env step of every running member (each its single run's ``Trainer.steps``);
        returns those still running."""
        actions = self.actions()
        stepping, learners = [], []
        for m in running:
            # ``guard`` inlined: this loop runs K times a step.
            try:
                m.begin_step(actions[m.position])
            except Exception as exc:
                self.fail(m, exc)
                continue
            stepping.append(m)
            if m.hook.has_pending():
                learners.append(m.position)  # in member order, as ``running`` is
        for i, losses in self.update(learners).items():
            self.active[i].last_losses = losses
        self.finish_steps(stepping)
        if any(m.episode_over for m in stepping):
            self.learner.episodes_started()  # their explorers perturbed at ``start_episode``
        self.resume_clock.advance()  # before any member asks: one round for all of them
        still = [m for m in stepping if m.result is None and self.guard(m, m.end_step)]
        if self.learner.COMPACTS and still and len(still) < len(self.active):
            self.compact(still)
        return still

    def compact(self, running: list[MemberTrainer]) -> None:
        """Rebuild the learner for the ``running`` members only (each keeps its values, in the
        same order); the stopped ones take their tensors along as their own."""
        stopped = [m for m in self.active if m.result is not None]
        self.learner.to_host()  # the rebuilt learner starts from the members' own rows
        for m in stopped:
            self.learner.detach(m.position, m.policy)
        for position, m in enumerate(running):
            m.position = position
        self.active = running
        self.learner = learner_for([m.agent for m in running], [m.policy for m in running], self.device)

    def finish_steps(self, members: list[MemberTrainer]) -> None:
        """The rest of the members' steps, past their update, with the evaluations due stepped
        side by side: at each step one batched forward gives every evaluating member's noise-free
        action (its ``eval_action`` takes it, as ``select_actions`` takes the acting network's),
        and each member's rollout steps its own evaluation env. The chain evaluates after every
        training episode, and all its episodes have N + 9 steps, so the members' evaluations
        fall on the same env step."""
        asking: dict[int, Any] = {}  # position -> the observation its evaluation asks about
        for m in members:
            self.advance(m, None, asking)
        while asking:
            # Members not evaluating fill their rows with their training observation.
            rows = [asking[m.position] if m.position in asking else m.obs[0] for m in self.active]
            actions = self.learner.greedy_actions(observation_rows(rows))
            for position, obs in list(asking.items()):
                m = self.active[position]
                m.hook.acting = (m.agent.policy, actions[position])
                self.advance(m, obs, asking)

    def advance(self, member: MemberTrainer, obs: Any, asking: dict[int, Any]) -> None:
        """``member``'s step on to its evaluation's next question or its end, with its answer to
        ``obs`` (None: on from the update); it stays in ``asking`` while it asks for actions. If
        it raises, the member alone ends failed."""
        steps = member.stepping
        assert steps is not None

        def work() -> None:
            try:
                asked = steps.send(None if obs is None else member.agent.eval_action(obs))
            except StopIteration:
                asking.pop(member.position, None)
            else:
                asking[member.position] = asked

        if not self.guard(member, work):
            asking.pop(member.position, None)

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
        """``member`` raised ``exc``: it alone ends failed; or, when another process took its run
        over (``RunTakenOver``), it alone stops and stores nothing more."""
        member.hook.drop_pending()
        if isinstance(exc, RunTakenOver):
            ending.abandon(member)
            member.result = TrainResult(
                member.run_id, TAKEN_OVER, member.train_episodes, member.global_step, False, None, None
            )
            return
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
            m.start_clocks()
        running = [m for m in running if self.guard(m, m.begin)]
        try:
            with self.stop:
                while running:
                    self._in_step = True
                    running = self.step(running)
                    self._in_step = False
                    self.heartbeat()
                    if self.stop.requested:
                        raise KeyboardInterrupt
        except KeyboardInterrupt:
            # At a step boundary (a stop asked for; not a second, impatient signal in mid-step)
            # every running member first saves its resume checkpoint, as a single run does.
            at_boundary = self.stop.requested and not self._in_step
            for m in running:
                if m.result is None:
                    if at_boundary:
                        self.guard(m, m.save_own_resume_point)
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
