"""A replay memory for stacked Atari frames that stores every frame once, as uint8.

Consecutive observations of a frame-stacking env share all but one frame: s_t = (f_{t-3}, ...,
f_t) and s_{t+1} = (f_{t-2}, ..., f_{t+1}). Storing stacks would keep each frame 8 times (4 in
obs, 4 in next_obs); this ring keeps it once, so 1M transitions of 84x84 frames take ~7 GB
instead of ~56 GB, and rebuilds stacks by index when sampling.

Layout: a ring of ``capacity`` frame slots. An episode's first observation writes all of its
``stack`` frames (whatever padding the stacking wrapper used at reset: repeated first frame or
zeros), every transition then writes only the newest frame of its next observation. Slot k
*starts* a transition when its action, reward and done flag are stored there; that transition's
obs is slots k-stack+1..k and its next obs slots k-stack+2..k+1 (mod capacity). Writing a slot
invalidates the transitions whose frames it overwrites, so what is sampled is always exactly
what the env produced. An episode of T transitions takes T + stack slots.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from pnoise_cli.agents.replay import Batch


class FrameReplay:
    """Uniform replay over the transitions whose frames are all still in the ring."""

    def __init__(
        self,
        capacity: int,
        frame_shape: tuple[int, ...],
        stack: int,
        rng: np.random.Generator,
        device: torch.device | str = "cpu",
    ) -> None:
        if capacity < stack + 1:
            raise ValueError(f"a frame replay of stack {stack} needs capacity >= {stack + 1}, got {capacity}")
        self.capacity = capacity
        self.stack = stack
        self.frame_shape = tuple(frame_shape)
        self.rng = rng
        self.device = torch.device(device)
        self.frames = np.zeros((capacity, *self.frame_shape), dtype=np.uint8)
        self.actions = np.zeros(capacity, dtype=np.int64)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.dones = np.zeros(capacity, dtype=np.float32)
        self.valid = np.zeros(capacity, dtype=bool)  # slot k starts a sampleable transition
        self.size = 0  # number of valid slots
        self.written = 0  # frames written so far (the ring is full once this reaches capacity)
        self.newest: int | None = None  # slot of the newest frame of the last next_obs
        self.last_next_obs: np.ndarray | None = None
        self.offsets = np.arange(1 - stack, 1)

    def __len__(self) -> int:
        return self.size

    @property
    def nbytes(self) -> int:
        """Bytes of the preallocated arrays (frames dominate: capacity x 84 x 84)."""
        arrays = (self.frames, self.actions, self.rewards, self.dones, self.valid)
        return sum(a.nbytes for a in arrays)

    def __run_state__(self) -> dict[str, Any]:
        """For an exact resume (training/run_state.py): the arrays cut to the slots written so
        far, [0, min(written, capacity)) (the ring fills from slot 0); the rest are zeros."""
        n = min(self.written, self.capacity)
        names = ("frames", "actions", "rewards", "dones", "valid")
        return {name: getattr(self, name)[:n] for name in names}

    def __restore_run_state__(self, parts: dict[str, np.ndarray]) -> None:
        for name, part in parts.items():
            getattr(self, name)[: len(part)] = part

    def _invalidate(self, slot: int) -> None:
        if self.valid[slot]:
            self.valid[slot] = False
            self.size -= 1

    def _write_frame(self, frame: np.ndarray) -> int:
        """Store one frame in the next slot; transitions that used the old frame there are gone."""
        slot = self.written % self.capacity
        # Slot k's transition reads slots k-stack+1..k+1; overwriting `slot` breaks k = slot..slot+stack-1.
        for k in range(slot, slot + self.stack):
            self._invalidate(k % self.capacity)
        self.frames[slot] = frame
        self.written += 1
        return slot

    def add(
        self,
        obs: np.ndarray,
        action: int,
        reward: float,
        next_obs: np.ndarray,
        done: bool,
        mask: np.ndarray | None = None,
    ) -> None:
        """Store (obs, action, reward, next_obs, done); obs and next_obs are (stack, *frame) uint8."""
        if mask is not None:
            raise ValueError("the frame replay stores no bootstrap masks")
        expected = (self.stack, *self.frame_shape)
        if obs.shape != expected or next_obs.shape != expected:
            raise ValueError(
                f"expected stacked frames of shape {expected}, got {obs.shape} and {next_obs.shape}"
            )
        if not np.array_equal(next_obs[:-1], obs[1:]):
            raise ValueError("next_obs is not obs shifted by one frame: the env does not stack frames")
        continues = (
            self.newest is not None
            and self.last_next_obs is not None
            and (obs is self.last_next_obs or np.array_equal(obs, self.last_next_obs))
        )
        if continues:
            assert self.newest is not None
            slot = self.newest
        else:  # an episode starts here: store its first observation whole, padding included
            for frame in obs:
                slot = self._write_frame(frame)
        self.actions[slot] = action
        self.rewards[slot] = reward
        self.dones[slot] = float(done)
        self.newest = self._write_frame(next_obs[-1])
        self.valid[slot] = True
        self.size += 1
        self.last_next_obs = next_obs

    def sample_indices(self, batch_size: int) -> np.ndarray:
        """``batch_size`` starting slots, uniform over the valid ones, with replacement
        (rejection sampling: only ``stack`` slots per episode are not valid)."""
        if self.size == 0:
            raise ValueError("sampling from an empty replay memory")
        filled = min(self.written, self.capacity)
        chosen: list[np.ndarray] = []
        missing = batch_size
        while missing > 0:
            candidates = self.rng.integers(0, filled, size=2 * missing)
            accepted = candidates[self.valid[candidates]][:missing]
            chosen.append(accepted)
            missing -= len(accepted)
        return np.concatenate(chosen)

    def stacks(self, slots: np.ndarray) -> np.ndarray:
        """The observations starting at ``slots``: (len(slots), stack, *frame) uint8."""
        return self.frames[(slots[:, None] + self.offsets) % self.capacity]

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(array).to(self.device)

    def sample(self, batch_size: int) -> Batch:
        slots = self.sample_indices(batch_size)
        return Batch(
            obs=self._tensor(self.stacks(slots)),
            actions=self._tensor(self.actions[slots]),
            rewards=self._tensor(self.rewards[slots]),
            next_obs=self._tensor(self.stacks((slots + 1) % self.capacity)),
            dones=self._tensor(self.dones[slots]),
        )

    def sample_states(self, batch_size: int) -> torch.Tensor:
        """States only, uint8 on the device: what the parameter-noise distance is estimated on."""
        return self._tensor(self.stacks(self.sample_indices(batch_size)))
