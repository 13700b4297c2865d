"""Uniform experience replay in preallocated numpy arrays (a ring buffer)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch


@dataclass
class Batch:
    """A sampled mini-batch as torch tensors: obs (B, *obs_shape), actions (B,) or (B, act_dim),
    rewards (B,), next_obs (B, *obs_shape), dones (B,) 1.0 where the target must not bootstrap,
    masks (B, K) for Bootstrapped DQN or None."""

    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_obs: torch.Tensor
    dones: torch.Tensor
    masks: torch.Tensor | None = None


class ReplayBuffer:
    """Holds the last ``capacity`` transitions; ``sample`` draws uniformly with replacement.

    ``mask_heads`` > 0 stores a Bernoulli bootstrap mask per transition (Osband et al. 2016).
    """

    def __init__(
        self,
        capacity: int,
        obs_shape: tuple[int, ...],
        action_shape: tuple[int, ...],
        action_dtype: type[np.generic],
        rng: np.random.Generator,
        mask_heads: int = 0,
    ) -> None:
        self.capacity = capacity
        self.rng = rng
        self.obs = np.zeros((capacity, *obs_shape), dtype=np.float32)
        self.next_obs = np.zeros((capacity, *obs_shape), dtype=np.float32)
        self.actions = np.zeros((capacity, *action_shape), dtype=action_dtype)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.dones = np.zeros(capacity, dtype=np.float32)
        self.masks = np.zeros((capacity, mask_heads), dtype=np.float32) if mask_heads else None
        self.size = 0
        self._next = 0

    def __len__(self) -> int:
        return self.size

    def __run_state__(self) -> dict[str, Any]:
        """For an exact resume (training/run_state.py): the arrays cut to their filled part,
        slots [0, size), since the ring fills from slot 0; the rest are still the zeros of
        ``__init__``, so a 1M-slot buffer holding 10k transitions saves 10k."""
        arrays: dict[str, np.ndarray | None] = {"obs": self.obs, "next_obs": self.next_obs}
        arrays |= {"actions": self.actions, "rewards": self.rewards, "dones": self.dones, "masks": self.masks}
        return {name: a[: self.size] for name, a in arrays.items() if a is not None}

    def __restore_run_state__(self, parts: dict[str, np.ndarray]) -> None:
        for name, part in parts.items():
            getattr(self, name)[: len(part)] = part

    def add(
        self,
        obs: np.ndarray,
        action: int | np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        done: bool,
        mask: np.ndarray | None = None,
    ) -> None:
        i = self._next
        self.obs[i] = obs
        self.actions[i] = action
        self.rewards[i] = reward
        self.next_obs[i] = next_obs
        self.dones[i] = float(done)
        if self.masks is not None:
            self.masks[i] = mask
        self._next = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample_indices(self, batch_size: int) -> np.ndarray:
        return self.rng.integers(0, self.size, size=batch_size)

    def sample(self, batch_size: int) -> Batch:
        idx = self.sample_indices(batch_size)
        return Batch(
            obs=torch.from_numpy(self.obs[idx]),
            actions=torch.from_numpy(self.actions[idx]),
            rewards=torch.from_numpy(self.rewards[idx]),
            next_obs=torch.from_numpy(self.next_obs[idx]),
            dones=torch.from_numpy(self.dones[idx]),
            masks=None if self.masks is None else torch.from_numpy(self.masks[idx]),
        )

    def sample_states(self, batch_size: int) -> torch.Tensor:
        """States only: what the parameter-noise distance (thesis eq. 4.8) is estimated on."""
        return torch.from_numpy(self.obs[self.sample_indices(batch_size)])
