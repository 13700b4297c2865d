"""Adaptive parameter space noise (thesis ch. 4, Algorithm 5).

The behaviour policy is a perturbed copy of the agent's policy, theta~ = theta + N(0, sigma^2 I)
(eq. 4.4), drawn once at the start of every episode and held fixed through it ("consistent
exploration", 4.1). Every T_adapt steps a *separate* measuring copy is perturbed from the current
weights at the current sigma, its distance to the unperturbed policy is estimated on a replay
batch (eq. 4.8), and sigma moves by the factor alpha towards the threshold delta (eq. 4.7).
Only weights and biases of linear layers are perturbed; layer-norm gains and biases are copied
(thesis 4.2). What the distance is belongs to the agent (KL for DQN, eq. 4.9; RMS for DDPG,
eq. 4.12), so every agent shares this code.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import numpy as np
import torch
from torch import nn

from pnoise_cli.agents.base import Agent
from pnoise_cli.config.run_config import ParamNoiseConfig
from pnoise_cli.explorers.base import Explorer


def kl_threshold_from_eps(eps: float, n_actions: int) -> float:
    """delta = -log(1 - eps + eps/|A|) (eq. 4.11): the KL between a greedy policy and its
    eps-greedy version, so parameter noise matches eps-greedy in magnitude."""
    return -math.log(1.0 - eps + eps / n_actions)


def is_perturbable(module: nn.Module) -> bool:
    """Linear layers (and modules that declare themselves alike) are perturbed; nothing else is:
    not layer norm (thesis 4.2), not convolutions (thesis 5.2.2)."""
    return isinstance(module, nn.Linear) or bool(getattr(module, "perturbable", False))


def perturbable_mask(policy: nn.Module) -> list[bool]:
    """For each entry of ``policy.parameters()``, whether it is perturbed."""
    owner_perturbable = {
        id(p): is_perturbable(m) for m in policy.modules() for p in m.parameters(recurse=False)
    }
    return [owner_perturbable[id(p)] for p in policy.parameters()]


class AdaptiveParamNoise(Explorer):
    """Parameter noise with adaptive sigma; optionally eps-greedy on top (``config.eps``)."""

    def __init__(
        self,
        agent: Agent,
        rng: np.random.Generator,
        config: ParamNoiseConfig,
        noise_generator: torch.Generator,
    ) -> None:
        super().__init__(agent, rng)
        if config.sigma_init <= 0 or config.alpha <= 0 or config.adapt_interval < 1:
            raise ValueError("parameter noise needs sigma_init > 0, alpha > 0 and adapt_interval >= 1")
        self.config = config
        self.noise_generator = noise_generator
        self.sigma = config.sigma_init
        self.delta = self.distance_threshold()
        self.last_distance: float | None = None
        self.mask = perturbable_mask(agent.policy)
        # Two copies, never the same object: measuring must not change the acting policy mid-episode.
        self.perturbed_policy = copy.deepcopy(agent.policy).requires_grad_(False)
        self.measuring_policy = copy.deepcopy(agent.policy).requires_grad_(False)

    def distance_threshold(self) -> float:
        c = self.config
        if c.delta is not None:
            return c.delta
        if self.agent.distance_kind == "kl":
            return kl_threshold_from_eps(c.delta_eps, int(self.agent.action_space.n))
        return c.action_sigma  # thesis 4.3.2: delta := sigma of the matched Gaussian action noise

    @torch.no_grad()
    def perturb(self, target: nn.Module) -> None:
        """target <- agent.policy + N(0, sigma^2 I) on the perturbable parameters (eq. 4.4)."""
        for perturb, source, dest in zip(
            self.mask, self.agent.policy.parameters(), target.parameters(), strict=True
        ):
            dest.copy_(source)
            if perturb:
                # Drawn on the CPU generator (the same draws on every device), then moved.
                noise = torch.randn(source.shape, generator=self.noise_generator)
                dest.add_(noise.to(dest.device), alpha=self.sigma)
        for source, dest in zip(self.agent.policy.buffers(), target.buffers(), strict=True):
            dest.copy_(source)

    def on_episode_start(self, episode: int) -> None:
        self.perturb(self.perturbed_policy)

    def select_action(self, obs: np.ndarray) -> Any:
        if self.config.eps > 0 and self.rng.random() < self.config.eps:
            return self.agent.random_action(self.rng)
        return self.agent.act_with(self.perturbed_policy, obs)

    def adapt_sigma(self, distance: float) -> None:
        """eq. 4.7: grow sigma by alpha while the perturbation is within delta, else shrink it."""
        if distance <= self.delta:
            self.sigma *= self.config.alpha
        else:
            self.sigma /= self.config.alpha

    def after_step(self, global_step: int) -> None:
        if global_step % self.config.adapt_interval == 0:
            self.measure_and_adapt()

    def measure_and_adapt(self) -> None:
        """One adaptation of Algorithm 5: perturb the measuring copy, estimate d, move sigma."""
        states = self.agent.sample_states(self.config.distance_batch_size)
        if states is None:
            return
        self.perturb(self.measuring_policy)
        self.last_distance = self.agent.policy_distance(self.measuring_policy, states)
        self.adapt_sigma(self.last_distance)

    def state(self) -> dict[str, float | None]:
        state: dict[str, float | None] = {"sigma": self.sigma, "distance": self.last_distance}
        if self.config.eps > 0:
            state["epsilon"] = self.config.eps
        return state

    def state_dict(self) -> dict[str, Any]:
        return {"sigma": self.sigma, "last_distance": self.last_distance}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.sigma = float(state["sigma"])
        self.last_distance = state["last_distance"]
