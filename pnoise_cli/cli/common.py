"""Helpers that more than one command uses. Light at import time, like the command modules: what
needs the report package is imported when called."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING

from pnoise_cli.errors import UsageError

if TYPE_CHECKING:
    from pnoise_cli.cli.app import RunStatus
    from pnoise_cli.report.compare import CompareFilters


def use_software_rendering_by_default() -> None:
    """MuJoCo renders through MUJOCO_GL; without a GPU, OSMesa (Debian's libosmesa6) works."""
    os.environ.setdefault("MUJOCO_GL", "osmesa")


def split_list(text: str, what: str) -> list[str]:
    """'a,b,c' -> ['a', 'b', 'c']; an empty item is a mistake, not something to skip."""
    items = [item.strip() for item in text.split(",")]
    if not all(items):
        raise UsageError(f"malformed --{what} {text!r}: expected comma-separated values without empty ones")
    return items


def compare_filters(
    env: list[str] | None,
    agent: list[str] | None,
    explore: list[str] | None,
    tag: list[str] | None,
    status: list[RunStatus] | None,
) -> CompareFilters:
    """The runs `compare` and `report` look at (``--status`` defaults to finished runs)."""
    from pnoise_cli.report.compare import CompareFilters

    statuses = [s.value for s in status] if status else ["finished"]
    return CompareFilters(env=env, agent=agent, explorer=explore, tag=tag, status=statuses)


def group_fields(by: str | None) -> list[str]:
    """``--by a,b`` checked: the fields to group runs by (default agent, explorer)."""
    from pnoise_cli.report.compare import DEFAULT_BY, check_by

    fields = split_list(by, "by") if by else list(DEFAULT_BY)
    try:
        check_by(fields)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    return fields
