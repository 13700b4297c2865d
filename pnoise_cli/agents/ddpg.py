"""DDPG (Lillicrap et al. 2015; thesis 2.3.3, Algorithm 3) with the setup of thesis 5.3.2.

The actor outputs tanh actions in [-1, 1]; everything inside the agent (replay, explorers,
the parameter-noise distance of eq. 4.12) lives in that normalized action space, and
``env_action`` rescales to the env's bounds only at the boundary.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from pnoise_cli.agents.base import Agent
from pnoise_cli.agents.networks import MLP, hidden_block
from pnoise_cli.agents.normalizer import IdentityNormalizer, RunningNormalizer
from pnoise_cli.agents.replay import Batch, ReplayBuffer
from pnoise_cli.config import DDPGConfig


class Actor(nn.Module):
    """pi(s) = tanh(MLP(s)): hidden blocks of eq. 4.5, then a linear layer and tanh."""

    def __init__(self, obs_dim: int, hidden_sizes: Sequence[int], act_dim: int, layer_norm: bool) -> None:
        super().__init__()
        self.body = MLP(obs_dim, hidden_sizes, act_dim, layer_norm)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.body(obs))


class Critic(nn.Module):
    """Q(s, a): the action joins at hidden layer ``action_layer`` (1-based; 2 in thesis 5.3.2)."""

    def __init__(
        self, obs_dim: int, act_dim: int, hidden_sizes: Sequence[int], layer_norm: bool, action_layer: int
    ) -> None:
        super().__init__()
        if not 1 <= action_layer <= len(hidden_sizes):
            raise ValueError(f"critic_action_layer must be in 1..{len(hidden_sizes)}, got {action_layer}")
        before: list[nn.Module] = []
        width = obs_dim
        for size in hidden_sizes[: action_layer - 1]:
            before += hidden_block(width, size, layer_norm)
            width = size
        after: list[nn.Module] = []
        width += act_dim
        for size in hidden_sizes[action_layer - 1 :]:
            after += hidden_block(width, size, layer_norm)
            width = size
        self.state_layers = nn.Sequential(*before)
        self.joint_layers = nn.Sequential(*after)
        self.output = nn.Linear(width, 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        features = torch.cat([self.state_layers(obs), action], dim=-1)
        return self.output(self.joint_layers(features)).squeeze(-1)

    def l2_weights(self) -> list[torch.Tensor]:
        """Weights the L2 term applies to: hidden linear layers, not biases, not the output."""
        return [m.weight for m in self.modules() if isinstance(m, nn.Linear) and m is not self.output]


def rms_action_distance(actions: torch.Tensor, perturbed_actions: torch.Tensor) -> torch.Tensor:
    """eq. 4.12: sqrt(1/|A| sum_i E_s[(pi(s)_i - pi~(s)_i)^2]), over a batch of states."""
    return (actions - perturbed_actions).pow(2).mean().sqrt()


@torch.no_grad()
def soft_update(target: list[torch.Tensor], online: list[torch.Tensor], tau: float) -> None:
    """theta_target <- (1 - tau) theta_target + tau theta (Lillicrap et al. 2015), for the
    parameter lists of a target network and its online network."""
    torch._foreach_lerp_(target, online, tau)


class DDPGAgent(Agent):
    distance_kind = "rms"

    def __init__(
        self,
        observation_space: gym.Space,
        action_space: gym.Space,
        config: DDPGConfig,
        rng: np.random.Generator,
    ) -> None:
        super().__init__(observation_space, action_space)
        if not isinstance(action_space, gym.spaces.Box) or not np.all(np.isfinite(action_space.low)):
            raise ValueError("DDPG needs a bounded continuous (Box) action space")
        self.config = config
        obs_dim = int(np.prod(observation_space.shape))
        self.act_dim = int(np.prod(action_space.shape))
        self.low = action_space.low.astype(np.float64)
        self.high = action_space.high.astype(np.float64)
        c = config
        self.actor = Actor(obs_dim, c.actor_hidden_sizes, self.act_dim, c.layer_norm)
        self.critic = Critic(
            obs_dim, self.act_dim, c.critic_hidden_sizes, c.layer_norm, c.critic_action_layer
        )
        self.target_actor = copy.deepcopy(self.actor).requires_grad_(False)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=c.actor_learning_rate, fused=True)
        # The critic's L2 term 0.5 * l2 * sum(w^2) on its hidden weights (the reference's
        # tf l2_regularizer) has gradient l2 * w: exactly Adam's coupled weight_decay on that group.
        l2_ids = {id(w) for w in self.critic.l2_weights()}
        self.critic_optimizer = torch.optim.Adam(
            [
                {"params": self.critic.l2_weights(), "weight_decay": c.critic_l2},
                {"params": [p for p in self.critic.parameters() if id(p) not in l2_ids], "weight_decay": 0.0},
            ],
            lr=c.critic_learning_rate,
            fused=True,
        )
        self._actor_params = list(self.actor.parameters())
        # Parameter lists, built once: soft updates run after every gradient step.
        self._target_pairs = [
            (list(self.target_critic.parameters()), list(self.critic.parameters())),
            (list(self.target_actor.parameters()), list(self.actor.parameters())),
        ]
        self.normalizer = (
            RunningNormalizer((obs_dim,), clip=c.observation_clip)
            if c.normalize_observations
            else IdentityNormalizer((obs_dim,))
        )
        self.replay = ReplayBuffer(c.buffer_size, (obs_dim,), (self.act_dim,), np.float32, rng)
        self.rng = rng
        self.gradient_steps = 0

    @property
    def policy(self) -> nn.Module:
        return self.actor

    @torch.no_grad()
    def act_with(self, policy: nn.Module, obs: np.ndarray) -> np.ndarray:
        obs_t = torch.as_tensor(obs, dtype=torch.float32).reshape(1, -1)
        return policy(self.normalizer(obs_t))[0].numpy()

    def env_action(self, action: np.ndarray) -> np.ndarray:
        """[-1, 1] -> [low, high], the rescaling of thesis 5.3.2."""
        clipped = np.clip(action, -1.0, 1.0)
        return (self.low + (clipped + 1.0) * 0.5 * (self.high - self.low)).astype(self.action_space.dtype)

    def random_action(self, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, size=self.act_dim).astype(np.float32)

    @torch.no_grad()
    def policy_distance(self, perturbed: nn.Module, states: torch.Tensor) -> float:
        normalized = self.normalizer(states)
        return float(rms_action_distance(self.actor(normalized), perturbed(normalized)))

    def observe(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool,
    ) -> None:
        done = self.ends_bootstrap(terminated, truncated)
        self.replay.add(obs, np.clip(action, -1.0, 1.0), reward, next_obs, done)
        self.normalizer.update(obs)

    def learn(self, global_step: int, completed_episodes: int) -> dict[str, float] | None:
        c = self.config
        if global_step < c.learning_starts_steps or len(self.replay) < c.batch_size:
            return None
        if global_step % c.train_frequency:
            return None
        critic_loss, actor_loss = self.update(self.replay.sample(c.batch_size))
        self.gradient_steps += 1
        if self.gradient_steps % 100 == 0:
            return {"critic_loss": float(critic_loss), "actor_loss": float(actor_loss)}
        return None

    def update(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
        """One critic step on eq. 2.11 (+ L2), one actor step on eq. 2.12, then soft target updates."""
        c = self.config
        obs, next_obs = self.normalizer(batch.obs), self.normalizer(batch.next_obs)
        with torch.no_grad():
            next_q = self.target_critic(next_obs, self.target_actor(next_obs))
            target = batch.rewards + c.gamma * (1.0 - batch.dones) * next_q
        q = self.critic(obs, batch.actions)
        critic_loss = (q - target).pow(2).mean()  # + the L2 term, applied as the optimizer's weight decay
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()

        actor_loss = -self.critic(obs, self.actor(obs)).mean()
        self.actor_optimizer.zero_grad(set_to_none=True)
        # Only the actor's gradients: the critic's would be computed for nothing (eq. 2.12 moves theta).
        actor_loss.backward(inputs=self._actor_params)
        self.actor_optimizer.step()

        for target_params, online_params in self._target_pairs:
            soft_update(target_params, online_params, c.tau)
        return critic_loss.detach(), actor_loss.detach()

    def state_dict(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "target_actor": self.target_actor.state_dict(),
            "target_critic": self.target_critic.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "normalizer": self.normalizer.state_dict(),
            "gradient_steps": self.gradient_steps,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.target_actor.load_state_dict(state["target_actor"])
        self.target_critic.load_state_dict(state["target_critic"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.normalizer.load_state_dict(state["normalizer"])
        self.gradient_steps = int(state["gradient_steps"])
