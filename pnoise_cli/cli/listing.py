"""`pnoise list`: the registry's agents, explorers and environments, and which combinations work."""

from __future__ import annotations

from rich.console import Group
from rich.table import Table
from rich.text import Text

from pnoise_cli.cli.app import app, user_errors
from pnoise_cli.cli.output import show


@app.command(name="list")
@user_errors
def list_() -> None:
    """The registry: agents, explorers, environments, and which combinations work."""
    show(Group(agents_table(), explorers_table(), environments_table(), combinations_table()))


def row(*cells: str) -> list[Text]:
    """Table cells as Text: a name or summary is never read as rich markup (a registered
    explorer's summary may well hold "[0, 1]")."""
    return [Text(cell) for cell in cells]


def agents_table() -> Table:
    from pnoise_cli.registry import AGENTS

    table = Table(title="agents")
    for column in ("name", "actions", "description"):
        table.add_column(column, overflow="fold")
    for spec in AGENTS.values():
        table.add_row(*row(spec.name, spec.action_kind, spec.summary))
    return table


def explorers_table() -> Table:
    from pnoise_cli.registry import EXPLORERS

    table = Table(title="explorers")
    for column in ("name", "actions", "description"):
        table.add_column(column, overflow="fold")
    for spec in EXPLORERS.values():
        table.add_row(*row(spec.name, ", ".join(spec.action_kinds), spec.summary))
    return table


def environments_table() -> Table:
    from pnoise_cli.registry import ENVS, kwarg_range

    table = Table(title="environments")
    for column in ("id", "family", "actions", "kwargs", "description"):
        table.add_column(column, overflow="fold")
    for spec in ENVS.values():
        kwargs = ", ".join(
            f"{k}={v.default} ({kwarg_range(k, v)})"
            if v.minimum is not None or v.maximum is not None
            else f"{k}={v.default}"
            for k, v in spec.kwargs.items()
        )
        table.add_row(*row(spec.id, spec.family, spec.action_kind, kwargs, spec.summary))
    return table


def combinations_table() -> Table:
    """Per agent, which explorers work with it, on an env of its action kind (and family)."""
    from pnoise_cli.registry import AGENTS, ENVS, EXPLORERS, combination_problem

    table = Table(title="valid combinations (agent x explorer, per action kind)")
    table.add_column("agent", overflow="fold")
    for explorer_name in EXPLORERS:
        table.add_column(Text(explorer_name), justify="center", overflow="fold")
    for agent_name, agent in AGENTS.items():
        env_id = next(
            env_id
            for env_id, env in ENVS.items()
            if env.action_kind == agent.action_kind and (not agent.families or env.family in agent.families)
        )
        table.add_row(
            *row(
                agent_name,
                *("yes" if combination_problem(agent_name, e, env_id) is None else "-" for e in EXPLORERS),
            )
        )
    return table
