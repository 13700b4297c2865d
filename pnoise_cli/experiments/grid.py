"""A cell of an experiment's grid and how a scale is printed: the plain data that both an
experiment (``spec``) and the runs its claims read (``runs``) name, so that neither imports the
other through the claims."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Cell:
    """One cell of an experiment's grid, without its seed."""

    agent: str
    explorer: str
    env_id: str
    kwargs: Mapping[str, Any] = field(default_factory=dict)


def format_scale(scale: float) -> str:
    """A scale as the tables print it: at most 3 significant digits (0.05, 1, 0.333)."""
    return f"{scale:.3g}"
