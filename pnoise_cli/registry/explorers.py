"""The explorer table. An explorer is its module (``pnoise_cli/explorers/``: its config with
``check()``, its class, its ``ExplorerSpec``); registering it is one line here. Order is the
order ``pnoise list`` and "choose one of" show."""

from __future__ import annotations

from typing import Any

from pnoise_cli.explorers import (
    boltzmann,
    eps_gaussian,
    eps_greedy,
    gaussian,
    none,
    ornstein_uhlenbeck,
    param_noise,
)
from pnoise_cli.explorers.spec import ExplorerSpec

EXPLORERS: dict[str, ExplorerSpec[Any]] = {}


def register_explorer(spec: ExplorerSpec[Any]) -> ExplorerSpec[Any]:
    """Make ``spec`` available as ``--explore spec.name``; a name taken already is refused."""
    if spec.name in EXPLORERS:
        raise ValueError(f"an explorer named {spec.name!r} is registered already")
    EXPLORERS[spec.name] = spec
    return spec


def unregister_explorer(name: str) -> None:
    """Remove a registered explorer (tests register their own and remove it again)."""
    del EXPLORERS[name]


register_explorer(none.SPEC)
register_explorer(eps_greedy.SPEC)
register_explorer(boltzmann.SPEC)
register_explorer(gaussian.SPEC)
register_explorer(ornstein_uhlenbeck.SPEC)
register_explorer(param_noise.SPEC)
register_explorer(param_noise.EPS_SPEC)
register_explorer(eps_gaussian.SPEC)


def parameter_noise_explorers() -> frozenset[str]:
    """The registered explorers that perturb the policy (``ExplorerSpec.perturbs_policy``): their
    stored ``sigma`` is the adapted parameter-space scale, not an action-noise std."""
    return frozenset(name for name, spec in EXPLORERS.items() if spec.perturbs_policy)
