"""DQN on Atari pixels (thesis 5.2.2): the Nature CNN with LayerNorm in its FC part, and the
variant with a separate policy head that parameter noise perturbs.

Both keep DQNAgent's learning rule (eq. 2.10, Huber loss = output-layer gradient clipped to
[-1, 1], hard target copies every ``target_update_interval`` env steps, rewards clipped for
learning) and its interface; what changes is the network, the replay memory (each frame stored
once, :mod:`pnoise_cli.agents.frame_replay`) and the device the tensors live on.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from pnoise_cli.agents.base import Agent
from pnoise_cli.agents.cnn import CNNQNetwork, fc_head
from pnoise_cli.agents.dqn import DQNAgent, kl_of_softmax
from pnoise_cli.agents.frame_replay import FrameReplay
from pnoise_cli.agents.replay import Batch
from pnoise_cli.config.agents import AtariDQNConfig
from pnoise_cli.errors import UsageError

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(name: str) -> torch.device:
    """'auto' -> cuda when torch.cuda.is_available(), else cpu; 'cpu'; 'cuda' or 'cuda:N'."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name != "cpu" and name != "cuda" and not name.startswith("cuda:"):
        raise UsageError(f"device {name!r}: use one of {', '.join(DEVICES)} (or cuda:N)")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise UsageError(f"device {name!r}: torch.cuda.is_available() is False here; use auto or cpu")
    return torch.device(name)


class AtariDQNAgent(DQNAgent):
    """DQN with the Nature CNN (thesis 5.2.2, Table 5.1). ``policy`` is the whole Q-network;
    parameter noise perturbs its FC part only (convs are not ``nn.Linear``)."""

    config: AtariDQNConfig
    q_net: CNNQNetwork  # narrows DQNAgent's nn.Module: the torso and head are reached by name
    target_net: CNNQNetwork

    def __init__(
        self,
        observation_space: gym.Space,
        action_space: gym.Space,
        config: AtariDQNConfig,
        rng: np.random.Generator,
    ) -> None:
        Agent.__init__(self, observation_space, action_space)
        assert isinstance(action_space, gym.spaces.Discrete)
        shape = observation_space.shape
        if shape is None or len(shape) != 3 or shape[1] != shape[2]:
            raise ValueError(f"the Atari agents need stacked square frames (C, H, H), got {shape}")
        self.config = config
        self.device = resolve_device(config.device)
        if self.device.type == "cuda":
            # Deterministic convolutions: runs repeat on the same GPU (not bitwise across devices).
            torch.backends.cudnn.deterministic = True
            torch.backends.cudnn.benchmark = False
        self.n_actions = int(action_space.n)
        self.stack, self.screen_size = int(shape[0]), int(shape[1])
        # Built on the CPU from the seeded torch RNG, then moved: the same initial weights on any device.
        self.q_net = CNNQNetwork(
            self.stack, self.screen_size, config.hidden_sizes, self.n_actions, config.layer_norm
        )
        self.build_extra_modules()
        self.to_device()
        self.target_net = copy.deepcopy(self.q_net).requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.trainable_parameters(), lr=config.learning_rate, fused=True)
        self.replay = FrameReplay(
            config.buffer_size, (self.screen_size, self.screen_size), self.stack, rng, self.device
        )
        self.rng = rng
        self.gradient_steps = 0
        self.transitions_seen = 0

    def build_extra_modules(self) -> None:
        """Modules beyond the Q-network (the policy head), created before the optimizer."""

    def to_device(self) -> None:
        self.q_net.to(self.device)

    def trainable_parameters(self) -> list[nn.Parameter]:
        return list(self.q_net.parameters())

    @property
    def warming_up(self) -> bool:
        """True until ``learning_starts_steps`` transitions are stored: the warm-up explorer acts
        uniformly at random then (thesis 5.2.2: "we perform 50 000 random actions")."""
        return self.config.random_warmup and self.transitions_seen < self.config.learning_starts_steps

    def as_batch(self, obs: np.ndarray) -> torch.Tensor:
        """One uint8 observation as a batch of one on the device."""
        return torch.as_tensor(obs, device=self.device).unsqueeze(0)

    @torch.no_grad()
    def act_with(self, policy: nn.Module, obs: np.ndarray) -> int:
        return int(policy(self.as_batch(obs)).argmax())

    @torch.no_grad()
    def action_values(self, obs: np.ndarray) -> np.ndarray:
        return self.q_net(self.as_batch(obs))[0].cpu().numpy()

    def observe(
        self,
        obs: np.ndarray,
        action: int,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
        truncated: bool,
        *,
        env_index: int = 0,
        info: Mapping[str, Any] | None = None,
    ) -> None:
        self.transitions_seen += 1
        # A lost life is terminal for learning only (Mnih et al. 2015): the episode goes on. Only
        # Atari's episodes have lives, so only Atari's config has this setting.
        if info is not None and info.get("life_lost") and self.config.terminal_on_life_loss:
            terminated = True
        super().observe(obs, action, reward, next_obs, terminated, truncated, env_index=env_index, info=info)

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "transitions_seen": self.transitions_seen, "device": str(self.device)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.transitions_seen = int(state.get("transitions_seen", 0))


class PolicyHeadDQNAgent(AtariDQNAgent):
    """DQN with a separate policy head (thesis 5.2.2): a second FC head of the same architecture
    on the shared conv torso, with a softmax output, trained by cross-entropy towards
    y = argmax_a Q(s, a) of the Q-head with the convs frozen for that loss.

    Rollouts use the policy head: ``policy`` is the head alone, so parameter noise perturbs it
    (never the torso), ``act_with(head, s)`` = argmax head(torso(s)), and the distance is the KL
    between the head's softmax and the perturbed head's. The control of thesis Fig. 5.4
    ("separate policy network head but regular eps-greedy") is this agent with --explore
    eps-greedy: eps-greedy around the policy head's greedy action. Evaluation is greedy w.r.t.
    the policy head too; Q-values (``action_values``) come from the Q-head.
    """

    def build_extra_modules(self) -> None:
        c = self.config
        self.policy_head = fc_head(self.q_net.torso.out_dim, c.hidden_sizes, self.n_actions, c.layer_norm)
        self.last_policy_loss: torch.Tensor | None = None

    def to_device(self) -> None:
        super().to_device()
        self.policy_head.to(self.device)

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [*super().trainable_parameters(), *self.policy_head.parameters()]

    @property
    def policy(self) -> nn.Module:
        return self.policy_head

    @torch.no_grad()
    def act_with(self, policy: nn.Module, obs: np.ndarray) -> int:
        return int(policy(self.q_net.torso(self.as_batch(obs))).argmax())

    @torch.no_grad()
    def policy_distance(self, perturbed: nn.Module, states: torch.Tensor) -> float:
        features = self.q_net.torso(states)
        # KL(pi || pi~) of the heads' softmax distributions, unperturbed first (eq. 4.9).
        return float(kl_of_softmax(self.policy_head(features), perturbed(features)))

    def update(self, batch: Batch) -> torch.Tensor:
        """The DQN step of eq. 2.10 on torso + Q-head, plus cross-entropy of the policy head
        towards argmax_a Q(s, a) on detached features (thesis 5.2.2: "freeze the convolutional
        layers"). One optimizer: the two losses share no parameter, so Adam treats them apart."""
        features = self.q_net.torso(batch.obs)
        q_all = self.q_net.head(features)
        q = q_all.gather(1, batch.actions.unsqueeze(1)).squeeze(1)
        with torch.no_grad():
            next_q = self.target_net(batch.next_obs).max(dim=1).values
            target = batch.rewards + self.config.gamma * (1.0 - batch.dones) * next_q
        td_loss = self.td_loss(q, target).mean()
        labels = q_all.detach().argmax(dim=1)
        policy_loss = F.cross_entropy(self.policy_head(features.detach()), labels)
        self.torch_optimizer.zero_grad(set_to_none=True)
        (td_loss + policy_loss).backward()
        self.optimizer.step()
        self.last_policy_loss = policy_loss.detach()
        return td_loss.detach()

    def learn(self, global_step: int, completed_episodes: int) -> dict[str, float] | None:
        losses = super().learn(global_step, completed_episodes)
        if losses is not None and self.last_policy_loss is not None:
            losses["policy_loss"] = float(self.last_policy_loss)
        return losses

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), "policy_head": self.policy_head.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self.policy_head.load_state_dict(state["policy_head"])
