"""Goal-conditioned DDPG, with or without Hindsight Experience Replay (Andrychowicz et al. 2017;
thesis 2.3.4 and 5.4).

The policy is pi(s || g) and the critic Q(s || g, a) (a UVFA, Schaul et al. 2015): the agent
concatenates ``observation`` and ``desired_goal`` of the env's Dict observation for its networks,
internally; the replay (:mod:`pnoise_cli.agents.goal_replay`) keeps the parts. Everything else
is :class:`~pnoise_cli.agents.ddpg.DDPGAgent`'s (networks, update, targets, the RMS distance of
eq. 4.12 for parameter noise): this class only swaps its replay and its normalizer and teaches
it to read Dict observations, so improvements of DDPG carry over.

Normalization follows the HER reference code: running mean/std (eq. 5.1) with separate
statistics for the observation and the goal, clipped to [-5, 5], updated at the end of each
episode with HER-sampled transitions of that episode (so the goal statistics cover the goals the
networks are trained on).

``replay_strategy = "none"`` is plain DDPG on the goal task (the stored goals only, thesis 5.4's
"DDPG"); ``"future"`` with ``replay_k = 4`` is HER (thesis 5.4's "HER").
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from pnoise_cli.agents.ddpg import DDPGAgent
from pnoise_cli.agents.goal_replay import EpisodeGoalReplay, RewardFunction, relabel_probability
from pnoise_cli.agents.normalizer import IdentityNormalizer, RunningNormalizer
from pnoise_cli.config.agents import GoalDDPGConfig

GOAL_OBSERVATION_KEYS = ("observation", "achieved_goal", "desired_goal")


class GoalNormalizer:
    """Normalizes observation || goal with separate running statistics for the two parts, each
    clipped to [-clip, clip] (the HER reference's o_stats and g_stats). With ``raw_clip`` the
    raw values are first clipped to [-raw_clip, raw_clip], for the statistics and the networks
    alike (the reference's clip_obs = 200): one absurd reading cannot wreck the statistics."""

    def __init__(
        self, obs_dim: int, goal_dim: int, clip: float, enabled: bool = True, raw_clip: float | None = None
    ) -> None:
        kind = RunningNormalizer if enabled else IdentityNormalizer
        self.obs_dim = obs_dim
        self.obs = kind((obs_dim,), clip=clip)
        self.goal = kind((goal_dim,), clip=clip)
        self.raw_clip = raw_clip

    def update_parts(self, obs: np.ndarray, goals: np.ndarray) -> None:
        if self.raw_clip is not None:
            obs, goals = (
                np.clip(obs, -self.raw_clip, self.raw_clip),
                np.clip(goals, -self.raw_clip, self.raw_clip),
            )
        self.obs.update(obs)
        self.goal.update(goals)

    def update(self, batch: np.ndarray) -> None:
        """Update from concatenated observation || goal rows."""
        batch = np.asarray(batch).reshape(-1, self.obs.mean.shape[0] + self.goal.mean.shape[0])
        self.update_parts(batch[:, : self.obs_dim], batch[:, self.obs_dim :])

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        if self.raw_clip is not None:
            states = states.clamp(-self.raw_clip, self.raw_clip)
        return torch.cat([self.obs(states[..., : self.obs_dim]), self.goal(states[..., self.obs_dim :])], -1)

    def state_dict(self) -> dict[str, Any]:
        return {"obs": self.obs.state_dict(), "goal": self.goal.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.obs.load_state_dict(state["obs"])
        self.goal.load_state_dict(state["goal"])


def flat_size(space: gym.Space) -> int:
    """The number of entries of a Box-like space's values."""
    assert space.shape is not None, f"{space} has no shape"
    return int(np.prod(space.shape))


def goal_parts(space: gym.Space) -> tuple[int, int]:
    """(observation dim, goal dim) of a goal-based Dict observation space."""
    if not isinstance(space, gym.spaces.Dict) or set(space.spaces) != set(GOAL_OBSERVATION_KEYS):
        raise ValueError(
            f"a goal-conditioned agent needs a Dict observation space with {', '.join(GOAL_OBSERVATION_KEYS)}"
        )
    obs_dim, goal_dim = flat_size(space["observation"]), flat_size(space["desired_goal"])
    if flat_size(space["achieved_goal"]) != goal_dim:
        raise ValueError("achieved_goal and desired_goal must have the same size")
    return obs_dim, goal_dim


def policy_input(obs: Mapping[str, np.ndarray]) -> np.ndarray:
    """observation || desired_goal, for one observation (D,) or a batch of them (K, D)."""
    return np.concatenate(
        [np.asarray(obs["observation"], dtype=np.float32), np.asarray(obs["desired_goal"], dtype=np.float32)],
        axis=-1,
    )


class GoalDDPGAgent(DDPGAgent):
    """DDPG on Dict goal observations with an episode-based goal replay (HER when configured).

    ``compute_reward`` is the env's ``compute_reward(achieved_goal, desired_goal, info)``; HER
    needs it to relabel, an agent built only to act (``pnoise eval``) does not.
    """

    def __init__(
        self,
        observation_space: gym.Space,
        action_space: gym.Space,
        config: GoalDDPGConfig,
        rng: np.random.Generator,
        compute_reward: RewardFunction | None = None,
    ) -> None:
        obs_dim, goal_dim = goal_parts(observation_space)
        flat = gym.spaces.Box(-np.inf, np.inf, (obs_dim + goal_dim,), np.float32)
        super().__init__(flat, action_space, config, rng)
        self.observation_space = observation_space
        self.obs_dim, self.goal_dim = obs_dim, goal_dim
        # DDPG's update reads ``self.normalizer``; here it normalizes the two parts apart.
        self.goal_normalizer = GoalNormalizer(
            obs_dim,
            goal_dim,
            config.observation_clip,
            config.normalize_observations,
            config.raw_observation_clip,
        )
        self.normalizer = self.goal_normalizer  # type: ignore[assignment]
        self.replay = EpisodeGoalReplay(  # type: ignore[assignment]
            config.buffer_size,
            config.horizon,
            obs_dim,
            goal_dim,
            self.act_dim,
            rng,
            compute_reward=compute_reward,
            strategy=config.replay_strategy,
            relabel_probability=relabel_probability(config.replay_k),
        )

    def set_reward_function(self, compute_reward: RewardFunction) -> None:
        """The env's ``compute_reward``, for HER's relabelling."""
        self.replay.compute_reward = compute_reward

    def bind_env(self, env: gym.Env) -> None:
        """HER relabels with the env's reward function (stateless in the goal envs)."""
        self.set_reward_function(env.unwrapped.compute_reward)  # type: ignore[attr-defined]

    @torch.no_grad()
    def act_with(self, policy: nn.Module, obs: Any) -> np.ndarray:
        """pi(s || g) for one Dict observation (-> (act_dim,)) or a vector env's batch (-> (K, act_dim))."""
        states = policy_input(obs)
        normalized = self.normalizer(torch.from_numpy(states).reshape(-1, states.shape[-1]))
        # The actor and its perturbed copies have a functional pass without module overhead.
        forward = getattr(policy, "fast_forward", policy)
        actions = forward(normalized).numpy()
        return actions[0] if states.ndim == 1 else actions

    def observe(
        self,
        obs: Any,
        action: np.ndarray,
        reward: float,
        next_obs: Any,
        terminated: bool,
        truncated: bool,
        *,
        env_index: int = 0,
        info: Mapping[str, Any] | None = None,
    ) -> None:
        """Append the transition to env ``env_index``'s episode; at its end the episode is stored
        and the normalizer updated with HER-sampled transitions of it."""
        slot = self.replay.add(
            env_index,
            obs,
            np.clip(action, -1.0, 1.0),
            reward,
            next_obs,
            done=self.ends_bootstrap(terminated, truncated),
            episode_over=terminated or truncated,
            info=info,
        )
        if slot is not None:
            sample = self.replay.episode_transitions(slot)
            self.goal_normalizer.update_parts(sample.obs, sample.goals)
