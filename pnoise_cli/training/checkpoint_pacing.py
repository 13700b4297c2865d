"""When a run takes its checkpoints: a policy checkpoint after every
``protocol.checkpoint_every_episodes`` training episodes, written once the vector step is over;
a resume checkpoint every ``protocol.checkpoint_every_steps`` env steps and every
``protocol.checkpoint_every_minutes`` of wall time (``ResumeClock``), as long as they cost at
most MAX_CHECKPOINT_SHARE of training time.

The time rule is what keeps a crash from costing more than a few minutes of work: a run shorter
than ``checkpoint_every_steps`` (100 000 steps, a whole run at scale 0.1) never reaches its first
periodic resume checkpoint by steps. Neither rule changes what a run stores: both are left out of
the config hash (``run_config.RESULT_NEUTRAL``)."""

from __future__ import annotations

import time

from pnoise_cli.config.run_config import ProtocolConfig

#: Periodic resume checkpoints cost at most this share of training time: after one that took
#: more than ``CHEAP_CHECKPOINT_SECONDS`` (an Atari replay of 1M frames is 7 GB), the next is
#: taken no sooner than its duration / share later, whatever ``checkpoint_every_steps`` says.
MAX_CHECKPOINT_SHARE = 0.02
CHEAP_CHECKPOINT_SECONDS = 1.0


def now() -> float:
    """The pacing's clock (``time.monotonic``); a test replaces it to make time pass."""
    return time.monotonic()


def affordable(cost: float, done: float) -> bool:
    """Whether checkpoints that took ``cost`` seconds, ending at ``done``, may be followed by
    another now (MAX_CHECKPOINT_SHARE)."""
    if cost <= CHEAP_CHECKPOINT_SECONDS:
        return True
    return now() - done >= cost * (1 - MAX_CHECKPOINT_SHARE) / MAX_CHECKPOINT_SHARE


class ResumeClock:
    """The time rule (``checkpoint_every_minutes``): a round of resume checkpoints is due once
    that much wall time has passed since the last round, or since the clock started (the run's
    start or resume). A single run has its own, and any of its resume checkpoints restarts it.
    A population's members share one (``share``): the population advances it once at each step
    boundary, before its members ask, so that every member takes its checkpoint at the same
    boundary, and K members
    write one round of K checkpoints per period, not K checkpoints at K moments; the round's
    cost, all K together, is what MAX_CHECKPOINT_SHARE caps."""

    def __init__(self, minutes: float) -> None:
        self.every = minutes * 60.0
        self.since = now()
        self.round = 0
        self.shared = False
        #: Seconds the newest round's checkpoints took, all together, and when its last ended.
        self.cost = (0.0, 0.0)
        self._cost_round = 0

    @classmethod
    def share(cls, minutes: list[float]) -> ResumeClock:
        """One clock for a population whose members set ``minutes`` (the most frequent that is
        not off wins; a member with 0 still takes none by time: ``CheckpointPacing``)."""
        clock = cls(min((m for m in minutes if m > 0), default=0.0))
        clock.shared = True
        return clock

    def start(self) -> None:
        self.since = now()

    def advance(self) -> None:
        """A new round once ``every`` has passed and the last round's cost allows it: a shared
        clock's population calls it once at each step boundary, before its members ask."""
        if self.every and now() - self.since >= self.every and affordable(*self.cost):
            self.round += 1
            self.since = now()

    def current_round(self) -> int:
        """The round to be in now (a single run's clock advances as it is asked)."""
        if not self.shared:
            self.advance()
        return self.round

    def saved(self, round_: int, seconds: float, done: float) -> None:
        """A checkpoint of round ``round_`` took ``seconds``, ending at ``done``."""
        if not self.shared:  # a single run: the next is due that long after its newest
            self.since, self.cost = done, (seconds, done)
            return
        if round_ != self._cost_round:
            self._cost_round, self.cost = round_, (0.0, 0.0)
        self.cost = (self.cost[0] + seconds, done)


class CheckpointPacing:
    """What is due, and when the newest resume checkpoint was taken."""

    def __init__(self, protocol: ProtocolConfig) -> None:
        self.every_episodes = protocol.checkpoint_every_episodes
        self.every_steps = protocol.checkpoint_every_steps
        self.by_time = protocol.checkpoint_every_minutes > 0
        self.clock = ResumeClock(protocol.checkpoint_every_minutes)
        #: The clock's round of the newest resume checkpoint: one is due when the clock is past it.
        self.clock_round = 0
        #: A policy checkpoint is due at the end of this vector step (``Trainer.at_boundary``),
        #: where the state is whole.
        self.policy_due = False
        self.resume_step = 0  # global_step of the newest resume checkpoint (0: none yet)
        self.resume_cost = (0.0, 0.0)  # seconds the newest one took, now() when done

    def share_clock(self, clock: ResumeClock) -> None:
        """Pace the time rule by a population's ``clock`` (``ResumeClock.share``)."""
        self.clock = clock
        self.clock_round = clock.round

    def start(self) -> None:
        """The run starts (or resumes): the time rule counts from now."""
        self.clock.start()
        self.clock_round = self.clock.round

    def episode_done(self, train_episodes: int) -> None:
        if self.every_episodes and train_episodes % self.every_episodes == 0:
            self.policy_due = True

    def take_policy_checkpoint(self) -> bool:
        """Whether a policy checkpoint is due now; it then counts as taken."""
        due, self.policy_due = self.policy_due, False
        return due

    def resume_point_due(self, global_step: int) -> bool:
        """``checkpoint_every_steps`` more env steps, or a round of the time rule, since the last
        resume checkpoint, and affordable (MAX_CHECKPOINT_SHARE); the caller checks that budget
        is left to resume into."""
        every = self.every_steps
        due = bool(every) and global_step // every > self.resume_step // every
        due = due or (self.by_time and self.clock.current_round() > self.clock_round)
        return due and self.resume_point_affordable()

    def resume_point_affordable(self) -> bool:
        return affordable(*self.resume_cost)

    def resume_point_saved(self, global_step: int, started: float) -> None:
        """A resume checkpoint at ``global_step``, begun at ``started`` (``now()``), is saved."""
        self.resume_step = global_step
        done = now()
        self.resume_cost = (done - started, done)
        self.clock_round = self.clock.round
        self.clock.saved(self.clock_round, done - started, done)
