"""DQN (Mnih et al. 2015; thesis 2.3.1, Algorithm 1) with a hard-updated target network."""

from __future__ import annotations

import copy
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from pnoise_cli.agents.base import Agent
from pnoise_cli.agents.networks import MLP
from pnoise_cli.agents.replay import Batch, ReplayBuffer
from pnoise_cli.config import DQNConfig


def kl_of_softmax(q: torch.Tensor, q_perturbed: torch.Tensor) -> torch.Tensor:
    """Mean over the batch of KL(softmax(q) || softmax(q~)), summed over actions (eq. 4.9).

    Computed from log-softmaxes for stability; direction: the unperturbed policy first.
    """
    log_p = F.log_softmax(q, dim=-1)
    log_p_perturbed = F.log_softmax(q_perturbed, dim=-1)
    return (log_p.exp() * (log_p - log_p_perturbed)).sum(dim=-1).mean()


class DQNAgent(Agent):
    """DQN on a flat observation with an MLP Q-network (chain: 2x16 ReLU with LayerNorm)."""

    distance_kind = "kl"

    def __init__(
        self,
        observation_space: gym.Space,
        action_space: gym.Space,
        config: DQNConfig,
        rng: np.random.Generator,
    ) -> None:
        super().__init__(observation_space, action_space)
        assert isinstance(action_space, gym.spaces.Discrete)
        self.config = config
        self.n_actions = int(action_space.n)
        obs_dim = int(np.prod(observation_space.shape))
        self.q_net = self.build_network(obs_dim)
        self.target_net = copy.deepcopy(self.q_net).requires_grad_(False)
        # fused: one kernel for all parameters; ~1.5x faster per update than the default on CPU.
        self.optimizer = torch.optim.Adam(self.q_net.parameters(), lr=config.learning_rate, fused=True)
        self.replay = ReplayBuffer(
            config.buffer_size,
            (obs_dim,),
            (),
            np.int64,
            rng,
            mask_heads=self.mask_heads(),
        )
        self.rng = rng
        self.gradient_steps = 0

    def build_network(self, obs_dim: int) -> nn.Module:
        return MLP(obs_dim, self.config.hidden_sizes, self.n_actions, self.config.layer_norm)

    def mask_heads(self) -> int:
        return 0

    @property
    def policy(self) -> nn.Module:
        return self.q_net

    @staticmethod
    def _forward(net: nn.Module, x: torch.Tensor) -> torch.Tensor:
        # MLPs (the Q-network and its perturbed copies) have the functional pass: same result, less overhead.
        return net.fast_forward(x) if isinstance(net, MLP) else net(x)

    @torch.no_grad()
    def act_with(self, policy: nn.Module, obs: np.ndarray) -> int:
        # pi(s) = argmax_a Q(s, a) (eq. 2.9): the rollout policy stays deterministic.
        return int(self._forward(policy, torch.as_tensor(obs).unsqueeze(0)).argmax())

    @torch.no_grad()
    def action_values(self, obs: np.ndarray) -> np.ndarray:
        return self._forward(self.q_net, torch.as_tensor(obs).unsqueeze(0))[0].numpy()

    @torch.no_grad()
    def policy_distance(self, perturbed: nn.Module, states: torch.Tensor) -> float:
        return float(kl_of_softmax(self._forward(self.q_net, states), self._forward(perturbed, states)))

    def observe(
        self,
        obs: np.ndarray,
        action: int,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool,
    ) -> None:
        done = self.ends_bootstrap(terminated, truncated)
        self.replay.add(obs, action, self.learning_reward(reward), next_obs, done)

    def learning_reward(self, reward: float) -> float:
        """The reward the TD target sees: clipped where the config asks (Atari), else as is."""
        clip = self.config.reward_clip
        return reward if clip is None else max(-clip, min(clip, reward))

    def learning_started(self, global_step: int, completed_episodes: int) -> bool:
        c = self.config
        return (
            completed_episodes >= c.learning_starts_episodes
            and global_step >= c.learning_starts_steps
            and len(self.replay) >= c.batch_size
        )

    def learn(self, global_step: int, completed_episodes: int) -> dict[str, float] | None:
        c = self.config
        if not self.learning_started(global_step, completed_episodes):
            return None
        loss = None
        if global_step % c.train_frequency == 0:
            loss = self.update(self.replay.sample(c.batch_size))
            self.gradient_steps += 1
        # "update the target network every 100 timesteps" (thesis 5.1.1): counted in env steps.
        if global_step % c.target_update_interval == 0:
            self.target_net.load_state_dict(self.q_net.state_dict())
        # Reading the loss out of the graph costs time, so only every 100th is reported.
        if loss is not None and self.gradient_steps % 100 == 0:
            return {"loss": float(loss)}
        return None

    def td_loss(self, q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        if self.config.loss == "huber":
            return F.smooth_l1_loss(q, target, reduction="none")
        return (q - target).pow(2)

    def update(self, batch: Batch) -> torch.Tensor:
        """One gradient step on (r + gamma max_a' Q_target(s', a') - Q(s, a))^2 (eq. 2.10)."""
        q = self.q_net(batch.obs).gather(1, batch.actions.unsqueeze(1)).squeeze(1)
        with torch.no_grad():
            next_q = self.target_net(batch.next_obs).max(dim=1).values
            target = batch.rewards + self.config.gamma * (1.0 - batch.dones) * next_q
        loss = self.td_loss(q, target).mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return loss.detach()

    def state_dict(self) -> dict[str, Any]:
        return {
            "q_net": self.q_net.state_dict(),
            "target_net": self.target_net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "gradient_steps": self.gradient_steps,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.q_net.load_state_dict(state["q_net"])
        self.target_net.load_state_dict(state["target_net"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.gradient_steps = int(state["gradient_steps"])
