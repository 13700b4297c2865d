"""Episode-based goal replay with Hindsight Experience Replay (Andrychowicz et al. 2017; thesis
2.3.4, Algorithm 4).

The replay keeps the parts of goal-based observations apart: per episode the observations
o_0..o_L, the achieved goals ag_0..ag_L, the desired goals g_0..g_{L-1}, actions, rewards and
done flags, in slots of T steps (T = 50 on Fetch; a ring buffer of ``capacity // T`` episodes).
Nothing outside this module and the goal agent ever sees a concatenated observation.

Sampling draws transitions uniformly over all stored ones. With the "future" strategy each
sampled transition (episode e, step t) is, with probability ``relabel_probability``
(k / (k + 1) = 0.8 for the 4:1 ratio of Table 5.4), given the goal g' = ag_i with
i ~ U({t+1, ..., L}) (eq. 2.13: a goal achieved later in the same episode; ag_{t+1} is what
step t itself achieved), and its reward is recomputed as ``compute_reward(ag_{t+1}, g', info)``,
the env's own reward function. Transitions that keep their goal keep the reward the env gave.
This is the "future" sampler of the HER reference code (baselines her_sampler), which relabels
at sampling time rather than storing k extra copies (the same distribution, less memory).

The batch is a plain :class:`Batch` whose obs / next_obs are observation || goal, so any
off-policy agent that learns from a ``Batch`` (DDPG here; DQN alike) can use HER unchanged.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from pnoise_cli.agents.replay import Batch

#: ``compute_reward(achieved_goal, desired_goal, info)`` of a gymnasium-robotics GoalEnv,
#: vectorized over a leading batch dimension.
RewardFunction = Callable[[np.ndarray, np.ndarray, Mapping[str, Any]], np.ndarray]


def relabel_probability(replay_k: float) -> float:
    """HER's replay ratio k:1 as the probability that a sampled transition is relabelled:
    k / (k + 1) (0.8 for k = 4; baselines her: ``future_p = 1 - 1 / (1 + replay_k)``)."""
    if replay_k < 0:
        raise ValueError(f"replay_k must be >= 0, got {replay_k}")
    return replay_k / (replay_k + 1.0)


@dataclass
class OpenEpisode:
    """The steps of an episode still running in one env (one stream of a vector env)."""

    obs: list[np.ndarray] = field(default_factory=list)  # o_0 .. o_t (o_{t+1} appended at the end)
    achieved: list[np.ndarray] = field(default_factory=list)
    desired: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)
    rewards: list[float] = field(default_factory=list)
    dones: list[float] = field(default_factory=list)
    successes: list[float] = field(default_factory=list)
    penalties: list[float] = field(default_factory=list)
    last_obs: np.ndarray | None = None
    last_achieved: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.actions)


@dataclass
class GoalTransitions:
    """Sampled transitions with their parts and where they came from (for the agent and tests)."""

    episodes: np.ndarray  # (B,) slot of each transition
    steps: np.ndarray  # (B,) t within its episode
    relabelled: np.ndarray  # (B,) bool
    goal_steps: np.ndarray  # (B,) i with g' = ag_i where relabelled, else -1
    obs: np.ndarray  # (B, obs_dim) o_t
    next_obs: np.ndarray  # (B, obs_dim) o_{t+1}
    achieved_next: np.ndarray  # (B, goal_dim) ag_{t+1}
    goals: np.ndarray  # (B, goal_dim) the (possibly relabelled) goal
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray

    def batch(self) -> Batch:
        """As a :class:`Batch` with obs = o_t || g and next_obs = o_{t+1} || g."""
        return Batch(
            obs=torch.from_numpy(np.concatenate([self.obs, self.goals], axis=1)),
            actions=torch.from_numpy(self.actions),
            rewards=torch.from_numpy(self.rewards),
            next_obs=torch.from_numpy(np.concatenate([self.next_obs, self.goals], axis=1)),
            dones=torch.from_numpy(self.dones),
        )


class EpisodeGoalReplay:
    """Stores whole episodes of goal-based observations; samples with HER relabelling.

    ``add(stream, ...)`` appends one transition to the open episode of ``stream`` (the env index
    of a vector env); the episode is stored when it ends (terminated or truncated) or reaches
    ``horizon`` steps, and ``add`` then returns its slot. ``len()`` counts stored transitions.
    """

    def __init__(
        self,
        capacity: int,
        horizon: int,
        obs_dim: int,
        goal_dim: int,
        act_dim: int,
        rng: np.random.Generator,
        *,
        compute_reward: RewardFunction | None = None,
        strategy: str = "future",
        relabel_probability: float = 0.8,
    ) -> None:
        if horizon < 1 or capacity < horizon:
            raise ValueError(f"the replay needs 1 <= horizon <= capacity, got {horizon} and {capacity}")
        if strategy not in ("future", "final", "none"):
            raise ValueError(f"unknown replay strategy {strategy!r}; use future, final or none")
        if not 0.0 <= relabel_probability <= 1.0:
            raise ValueError(f"relabel_probability must be in [0, 1], got {relabel_probability}")
        self.horizon = horizon
        self.max_episodes = capacity // horizon
        self.obs_dim, self.goal_dim, self.act_dim = obs_dim, goal_dim, act_dim
        self.rng = rng
        self.compute_reward = compute_reward
        self.strategy = strategy
        self.relabel_probability = 0.0 if strategy == "none" else relabel_probability
        e, t = self.max_episodes, horizon
        self.obs = np.zeros((e, t + 1, obs_dim), dtype=np.float32)
        self.achieved = np.zeros((e, t + 1, goal_dim), dtype=np.float32)
        self.desired = np.zeros((e, t, goal_dim), dtype=np.float32)
        self.actions = np.zeros((e, t, act_dim), dtype=np.float32)
        self.rewards = np.zeros((e, t), dtype=np.float32)
        self.dones = np.zeros((e, t), dtype=np.float32)
        self.successes = np.zeros((e, t), dtype=np.float32)
        self.penalties = np.zeros((e, t), dtype=np.float32)  # goal-independent reward terms
        self.lengths = np.zeros(e, dtype=np.int64)
        self.stored_episodes = 0
        self._next = 0
        self._open: dict[int, OpenEpisode] = {}
        self._starts = np.zeros(0, dtype=np.int64)  # first flat transition index of each slot
        self._total = 0

    def __run_state__(self) -> dict[str, Any]:
        """For an exact resume (training/run_state.py): the episode arrays cut to the slots
        stored so far, [0, stored_episodes) (the ring fills from slot 0); the rest are zeros."""
        # Every per-slot array (first axis = the slots), so one added later is not forgotten.
        slotted = {
            name: value
            for name, value in vars(self).items()
            if isinstance(value, np.ndarray) and value.ndim and value.shape[0] == self.max_episodes
        }
        return {name: value[: self.stored_episodes] for name, value in slotted.items()}

    def __restore_run_state__(self, parts: dict[str, np.ndarray]) -> None:
        for name, part in parts.items():
            getattr(self, name)[: len(part)] = part

    def __len__(self) -> int:
        return self._total

    # -- storing ----------------------------------------------------------------------------------

    def add(
        self,
        stream: int,
        obs: Mapping[str, np.ndarray],
        action: np.ndarray,
        reward: float,
        next_obs: Mapping[str, np.ndarray],
        done: bool,
        episode_over: bool,
        info: Mapping[str, Any] | None = None,
    ) -> int | None:
        """Append (o_t, a_t, r_t, o_{t+1}) to ``stream``'s episode. ``done``: the TD target stops
        here; ``episode_over``: the env's episode ended (terminated or truncated). Returns the
        slot the episode went to when it was stored, else None."""
        episode = self._open.setdefault(stream, OpenEpisode())
        episode.obs.append(np.asarray(obs["observation"], dtype=np.float32))
        episode.achieved.append(np.asarray(obs["achieved_goal"], dtype=np.float32))
        episode.desired.append(np.asarray(obs["desired_goal"], dtype=np.float32))
        episode.actions.append(np.asarray(action, dtype=np.float32).reshape(self.act_dim))
        episode.rewards.append(float(reward))
        episode.dones.append(float(done))
        episode.successes.append(float((info or {}).get("is_success", 0.0)))
        # A goal-independent part of the reward (the Push penetration penalty, envs/fetch.py):
        # kept, so that a relabelled reward is compute_reward(ag', g') plus it.
        episode.penalties.append(float((info or {}).get("penetration_penalty", 0.0)))
        episode.last_obs = np.asarray(next_obs["observation"], dtype=np.float32)
        episode.last_achieved = np.asarray(next_obs["achieved_goal"], dtype=np.float32)
        if episode_over or done or len(episode) >= self.horizon:
            return self.store(stream)
        return None

    def store(self, stream: int) -> int | None:
        """Move ``stream``'s open episode into the next slot (overwriting the oldest); its slot."""
        episode = self._open.pop(stream, None)
        if episode is None or not len(episode):
            return None
        assert episode.last_obs is not None and episode.last_achieved is not None
        slot, n = self._next, len(episode)
        self.obs[slot, :n] = episode.obs
        self.obs[slot, n] = episode.last_obs
        self.achieved[slot, :n] = episode.achieved
        self.achieved[slot, n] = episode.last_achieved
        self.desired[slot, :n] = episode.desired
        self.actions[slot, :n] = episode.actions
        self.rewards[slot, :n] = episode.rewards
        self.dones[slot, :n] = episode.dones
        self.successes[slot, :n] = episode.successes
        self.penalties[slot, :n] = episode.penalties
        self.lengths[slot] = n
        self._next = (slot + 1) % self.max_episodes
        self.stored_episodes = min(self.stored_episodes + 1, self.max_episodes)
        lengths = self.lengths[: self.stored_episodes]
        self._starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
        self._total = int(lengths.sum())
        return slot

    # -- sampling ---------------------------------------------------------------------------------

    def sample_steps(self, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """(episode slots, steps t) of ``batch_size`` transitions drawn uniformly over all stored
        transitions (an episode is drawn in proportion to its length)."""
        flat = self.rng.integers(0, self._total, size=batch_size)
        episodes = np.searchsorted(self._starts, flat, side="right") - 1
        return episodes, flat - self._starts[episodes]

    def sample_goal_steps(self, episodes: np.ndarray, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Which of the transitions are relabelled (probability ``relabel_probability``) and the
        index i of their new goal ag_i: future, i ~ U({t+1, ..., L}) (eq. 2.13); final, i = L."""
        relabel = self.rng.random(len(steps)) < self.relabel_probability
        lengths = self.lengths[episodes]
        final = self.strategy == "final"
        future = lengths.copy() if final else self.rng.integers(steps + 1, lengths + 1)
        return relabel, np.where(relabel, future, -1)

    def transitions(
        self, episodes: np.ndarray, steps: np.ndarray, *, recompute_rewards: bool = True
    ) -> GoalTransitions:
        """The transitions (episodes, steps), relabelled with HER; rewards recomputed where so
        (``recompute_rewards=False`` leaves the stored ones, for callers that need only goals)."""
        relabel, goal_steps = self.sample_goal_steps(episodes, steps)
        goals = self.desired[episodes, steps].copy()
        goals[relabel] = self.achieved[episodes[relabel], goal_steps[relabel]]
        achieved_next = self.achieved[episodes, steps + 1]
        rewards = self.rewards[episodes, steps].copy()
        if recompute_rewards and relabel.any():
            if self.compute_reward is None:
                raise ValueError("HER needs the env's compute_reward to relabel transitions")
            info = {"is_success": self.successes[episodes[relabel], steps[relabel]]}
            recomputed = self.compute_reward(achieved_next[relabel], goals[relabel], info)
            rewards[relabel] = np.asarray(recomputed, dtype=np.float32).reshape(-1)
            rewards[relabel] += self.penalties[episodes[relabel], steps[relabel]]
        return GoalTransitions(
            episodes=episodes,
            steps=steps,
            relabelled=relabel,
            goal_steps=goal_steps,
            obs=self.obs[episodes, steps],
            next_obs=self.obs[episodes, steps + 1],
            achieved_next=achieved_next,
            goals=goals,
            actions=self.actions[episodes, steps],
            rewards=rewards,
            dones=self.dones[episodes, steps],
        )

    def sample_transitions(self, batch_size: int) -> GoalTransitions:
        return self.transitions(*self.sample_steps(batch_size))

    def sample(self, batch_size: int) -> Batch:
        """A training batch: uniform transitions, HER-relabelled, goals concatenated."""
        return self.sample_transitions(batch_size).batch()

    def episode_transitions(self, slot: int) -> GoalTransitions:
        """As many HER-sampled transitions of the episode in ``slot`` as it has steps (what the
        HER reference updates its observation and goal statistics with); rewards not recomputed."""
        n = int(self.lengths[slot])
        return self.transitions(np.full(n, slot), self.rng.integers(0, n, size=n), recompute_rewards=False)

    def sample_states(self, batch_size: int) -> torch.Tensor:
        """States o_t || g_t with their own goals: what the parameter-noise distance is measured on."""
        episodes, steps = self.sample_steps(batch_size)
        states = np.concatenate([self.obs[episodes, steps], self.desired[episodes, steps]], axis=1)
        return torch.from_numpy(states)
