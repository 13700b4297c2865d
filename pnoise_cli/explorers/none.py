"""No exploration noise: the agent acts with its own behaviour policy (Bootstrapped DQN
explores through its heads, Osband et al. 2016)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pnoise_cli.explorers.base import Explorer
from pnoise_cli.explorers.spec import ExplorerSpec


@dataclass
class NoExplorerConfig:
    """No exploration noise: the agent acts with its own behaviour policy."""

    def check(self) -> None:
        """Nothing to check: there are no settings."""


class NoExplorer(Explorer):
    """The agent's behaviour policy as it is (Bootstrapped DQN explores through its heads)."""

    def select_action(self, obs: np.ndarray) -> Any:
        return self.agent.behaviour_action(obs)


SPEC: ExplorerSpec[NoExplorerConfig] = ExplorerSpec(
    name="none",
    summary="no noise: the agent's own behaviour policy",
    action_kinds=("discrete", "continuous"),
    config_type=NoExplorerConfig,
    factory=lambda agent, config, seeds: NoExplorer(agent, seeds.explorer),
)
