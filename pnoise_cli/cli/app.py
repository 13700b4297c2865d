"""The `pnoise` Typer app: its consoles, the options several commands share, how a user's mistake
is reported, and `main()`. Each command lives in a module of its own (``pnoise_cli.cli.train``,
...) that registers it on ``app`` when imported; ``pnoise_cli.cli`` imports them all, so they are
registered whenever this module is. This module imports none of them: they import it.

Bad input is one line on stderr and exit code 2, before anything is stored. User text (names,
paths, values) is never read as rich markup."""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from enum import StrEnum
from functools import wraps
from typing import Annotated, Any, ParamSpec, TypeVar

import typer
from rich.console import Console
from rich.text import Text
from typer.core import TyperGroup

from pnoise_cli.cli.signals import sigterm_as_interrupt
from pnoise_cli.errors import UsageError
from storage.db import DatabaseError

stdout = Console()
stderr = Console(stderr=True)

P = ParamSpec("P")
R = TypeVar("R")


def print_error(message: str) -> None:
    """``error: message`` on stderr, one line; the message is plain text, never markup."""
    stderr.print(Text.assemble(("error:", "bold red"), " ", message), highlight=False, soft_wrap=True)


# -- options with a fixed set of values ---------------------------------------------------------

#: Each option whose value is one of an enum's, by its name (e.g. "--format"), so that a bad value
#: is reported in one line like every other mistake (see PnoiseGroup), not as Typer's usage box.
CHOICE_OPTIONS: dict[str, type[StrEnum]] = {}


def choice_option(enum_type: type[StrEnum], name: str, *, help: str, metavar: str | None = None) -> Any:
    """``typer.Option(name, ...)`` for an option typed ``enum_type``: Typer checks the value."""
    registered = CHOICE_OPTIONS.setdefault(name, enum_type)
    if registered is not enum_type:
        raise ValueError(f"{name} is already an option of {registered.__name__}, not {enum_type.__name__}")
    return typer.Option(name, help=help, metavar=metavar)


def given_value(args: Sequence[str], names: Sequence[str], valid: set[str]) -> str | None:
    """The first value in ``args`` given to one of the option ``names`` that is not in ``valid``
    (``--format xml`` or ``--format=xml``), or None."""
    for index, arg in enumerate(args):
        if arg == "--":
            break
        for name in names:
            if arg == name and index + 1 < len(args):
                value = args[index + 1]
            elif arg.startswith(f"{name}="):
                value = arg[len(name) + 1 :]
            else:
                continue
            if value not in valid:
                return value
    return None


def choice_error(exc: typer.BadParameter, args: Sequence[str]) -> str | None:
    """The one-line message for a bad value of a choice option (None: ``exc`` is about another)."""
    names = list(getattr(exc.param, "opts", None) or [])
    name = next((n for n in names if n in CHOICE_OPTIONS), None)
    if name is None:
        return None
    values = [member.value for member in CHOICE_OPTIONS[name]]
    value = given_value(args, names, set(values))
    what = name if value is None else f"{name} {value!r}"
    return f"unknown {what}; choose one of: {', '.join(values)}"


class PnoiseGroup(TyperGroup):
    """Typer's group, with a bad value of a choice option reported as one line and exit code 2.
    The command's arguments are kept (``resolve_command``) to name the value: Typer's error does
    not carry it."""

    ARGS_KEY = "pnoise.command_args"

    def resolve_command(self, ctx: Any, args: list[str]) -> Any:
        name, command, command_args = super().resolve_command(ctx, args)
        ctx.meta[self.ARGS_KEY] = list(command_args)
        return name, command, command_args

    def invoke(self, ctx: Any) -> Any:
        try:
            return super().invoke(ctx)
        except typer.BadParameter as exc:
            message = choice_error(exc, ctx.meta.get(self.ARGS_KEY, []))
            if message is None:
                raise
            print_error(message)
            raise typer.Exit(2) from None


class RunStatus(StrEnum):
    """``--status``: the statuses of storage.models.RUN_STATUSES."""

    running = "running"
    finished = "finished"
    failed = "failed"
    interrupted = "interrupted"


# -- shared options ------------------------------------------------------------------------------

DbOption = Annotated[
    str | None,
    typer.Option(
        "--db",
        envvar="PNOISE_DB",
        help="Database: an SQLite file path or an SQLAlchemy URL (default ./pnoise.db; env PNOISE_DB).",
    ),
]
# Not an enum: "cuda:N" names one GPU of several. The registry checks the value (one line, exit 2).
DeviceOption = Annotated[
    str | None,
    typer.Option(
        "--device", help="auto|cpu|cuda|cuda:N: where the Atari agents run (default auto: a GPU if present)."
    ),
]
EnvFilter = Annotated[
    list[str] | None, typer.Option("--env", help="Env id or env key (e.g. 'Chain-v0(n=20)'); repeatable.")
]
AgentFilter = Annotated[list[str] | None, typer.Option("--agent", help="Agent; repeatable.")]
ExploreFilter = Annotated[list[str] | None, typer.Option("--explore", help="Explorer; repeatable.")]
TagFilter = Annotated[list[str] | None, typer.Option("--tag", help="Tag; repeatable.")]
StatusFilter = Annotated[
    list[RunStatus] | None,
    choice_option(
        RunStatus,
        "--status",
        metavar="STATUS",
        help="Run status to include: running, finished, failed or interrupted (default finished).",
    ),
]
ByOption = Annotated[
    str | None,
    typer.Option(
        "--by",
        help="Comma-separated fields to group by: agent, explorer, code_version, tag, ... or a config key "
        "such as agent.learning_rate (default agent,explorer).",
    ),
]

app = typer.Typer(
    name="pnoise",
    cls=PnoiseGroup,
    help="A benchmark for exploration in deep RL built around adaptive parameter space noise.",
    add_completion=False,
    pretty_exceptions_enable=False,
    no_args_is_help=True,
)


def user_errors(command: Callable[P, R]) -> Callable[P, R]:
    """Turn the errors a user can fix into one line on stderr and exit code 2."""

    @wraps(command)
    def wrapper(*args: P.args, **kwargs: P.kwargs) -> R:
        try:
            return command(*args, **kwargs)
        except (UsageError, DatabaseError) as exc:
            print_error(str(exc))
            raise typer.Exit(2) from None

    return wrapper


def main() -> None:
    sigterm_as_interrupt()
    try:
        app()
    except KeyboardInterrupt:
        stderr.print("interrupted")
        sys.exit(130)
