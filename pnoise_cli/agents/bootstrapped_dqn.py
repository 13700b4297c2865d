"""Bootstrapped DQN (Osband et al. 2016; thesis 2.3.2, Algorithm 2).

K heads on a shared torso. One head, drawn uniformly, acts for a whole training episode; each
stored transition carries a Bernoulli(p) mask saying which heads train on it; evaluation acts by
majority vote over all heads (thesis 5.1.1).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from pnoise_cli.agents.dqn import DQNAgent
from pnoise_cli.agents.networks import MultiHeadMLP
from pnoise_cli.agents.replay import Batch


class BootstrappedDQNAgent(DQNAgent):
    """Each head is its own Q-function with its own target head."""

    def build_network(self, obs_dim: int) -> nn.Module:
        c = self.config
        if c.heads < 1:
            raise ValueError(f"Bootstrapped DQN needs at least one head, got heads={c.heads}")
        return MultiHeadMLP(obs_dim, c.hidden_sizes, self.n_actions, c.heads, c.shared_layers, c.layer_norm)

    def mask_heads(self) -> int:
        return self.config.heads

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.active_head = 0

    def on_episode_start(self) -> None:
        # k ~ U({1..K}): the head that acts for this whole episode (Algorithm 2).
        self.active_head = int(self.rng.integers(self.config.heads))

    def explorer_state(self) -> dict[str, float | int]:
        return {"head": self.active_head}

    @torch.no_grad()
    def head_values(self, obs: np.ndarray) -> torch.Tensor:
        """Q_k(obs, .) for every head: (K, A)."""
        return self.q_net(torch.as_tensor(obs).unsqueeze(0))[:, 0, :]

    def behaviour_action(self, obs: np.ndarray) -> int:
        return int(self.head_values(obs)[self.active_head].argmax())

    def eval_action(self, obs: np.ndarray) -> int:
        """Majority vote over the heads' greedy actions; ties go to the larger mean Q-value."""
        values = self.head_values(obs)
        votes = torch.bincount(values.argmax(dim=1), minlength=self.n_actions).float()
        tied = votes == votes.max()
        mean_q = values.mean(dim=0)
        return int(torch.where(tied, mean_q, torch.full_like(mean_q, -torch.inf)).argmax())

    @torch.no_grad()
    def act_with(self, policy: nn.Module, obs: np.ndarray) -> int:
        return int(policy(torch.as_tensor(obs).unsqueeze(0))[self.active_head, 0].argmax())

    @torch.no_grad()
    def action_values(self, obs: np.ndarray) -> np.ndarray:
        return self.head_values(obs)[self.active_head].numpy()

    def policy_distance(self, perturbed: nn.Module, states: torch.Tensor) -> float:
        raise NotImplementedError("Bootstrapped DQN explores with its heads, not with parameter noise")

    def bootstrap_mask(self) -> np.ndarray:
        # m ~ Bernoulli(p)^K: which heads may train on this transition.
        return (self.rng.random(self.config.heads) < self.config.mask_probability).astype(np.float32)

    def update(self, batch: Batch) -> torch.Tensor:
        """Every head k takes the DQN step of eq. 2.10 on the transitions its mask admits."""
        assert batch.masks is not None
        q_all = self.q_net(batch.obs)  # (K, B, A)
        index = batch.actions.view(1, -1, 1).expand(q_all.shape[0], -1, 1)
        q = q_all.gather(2, index).squeeze(2)  # (K, B)
        with torch.no_grad():
            next_q = self.target_net(batch.next_obs).max(dim=2).values  # (K, B): each head's own target
            target = batch.rewards + self.config.gamma * (1.0 - batch.dones) * next_q
        masks = batch.masks.T  # (K, B)
        # Sum over heads, mean over the batch: a head's gradient equals a DQN step on its samples.
        loss = (masks * self.td_loss(q, target)).sum() / q.shape[1]
        self.torch_optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return loss.detach()
