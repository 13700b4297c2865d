"""The `pnoise` command line. Each command parses and checks its input, then calls one function
elsewhere. Bad input is one line on stderr and exit code 2, before anything is stored."""

from __future__ import annotations

import sys
from collections.abc import Callable
from functools import wraps
from typing import Annotated, Any, TypeVar

import typer
from rich.console import Console

from pnoise_cli.cli.signals import sigterm_as_interrupt
from pnoise_cli.errors import UsageError
from storage.db import DatabaseError
from storage.reap import DEFAULT_OLDER_THAN_MINUTES

app = typer.Typer(
    name="pnoise",
    help="A benchmark for exploration in deep RL built around adaptive parameter space noise.",
    add_completion=False,
    pretty_exceptions_enable=False,
    no_args_is_help=True,
)
stdout = Console()
stderr = Console(stderr=True)

F = TypeVar("F", bound=Callable[..., Any])

DbOption = Annotated[
    str | None,
    typer.Option(
        "--db",
        envvar="PNOISE_DB",
        help="Database: an SQLite file path or an SQLAlchemy URL (default ./pnoise.db; env PNOISE_DB).",
    ),
]


def user_errors(command: F) -> F:
    """Turn the errors a user can fix into one line on stderr and exit code 2."""

    @wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except (UsageError, DatabaseError) as exc:
            stderr.print(f"[bold red]error:[/bold red] {exc}", highlight=False, soft_wrap=True)
            raise typer.Exit(2) from None

    return wrapper  # type: ignore[return-value]


@app.command()
@user_errors
def train(
    agent: Annotated[str, typer.Option(help="Agent (see `pnoise list`).")] = "dqn",
    explore: Annotated[str, typer.Option(help="Explorer (see `pnoise list`).")] = "param",
    env: Annotated[str, typer.Option(help="Environment id.")] = "Chain-v0",
    env_kwarg: Annotated[
        list[str] | None, typer.Option(help="Env keyword argument key=value; repeatable.")
    ] = None,
    seed: Annotated[int, typer.Option(help="Run seed: everything random derives from it.")] = 0,
    episodes: Annotated[int | None, typer.Option(help="Cap on training episodes (chain: 2000).")] = None,
    steps: Annotated[int | None, typer.Option(help="Cap on training env steps.")] = None,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="Override a setting: section.key=value or key=value.")
    ] = None,
    tag: Annotated[str | None, typer.Option(help="A label to group and filter runs by.")] = None,
    name: Annotated[str | None, typer.Option(help="A name for the run.")] = None,
    device: Annotated[
        str | None,
        typer.Option(help="auto|cpu|cuda: where the Atari agents run (default auto: a GPU if present)."),
    ] = None,
    db: DbOption = None,
    record: Annotated[
        str | None,
        typer.Option(help="Episodes to record as MCAP: none, all, every:N, first-last; prefix train:."),
    ] = None,
    record_frames: Annotated[
        bool,
        typer.Option(
            "--record-frames",
            help="Also record rendered frames (MuJoCo; MUJOCO_GL=egl|osmesa); Atari always has them.",
        ),
    ] = False,
    quiet: Annotated[
        bool, typer.Option("--quiet", "-q", help="No progress bar; print only the run id.")
    ] = False,
) -> None:
    """Train one agent with one explorer on one environment and store everything.

    With no options: DQN with adaptive parameter noise on the chain of length 10 (about a minute).
    """
    from pnoise_cli.cli.commands import run_train

    run_train(
        agent=agent,
        explore=explore,
        env=env,
        env_kwargs=env_kwarg or [],
        seed=seed,
        episodes=episodes,
        steps=steps,
        overrides=set_ or [],
        tag=tag,
        name=name,
        db=db,
        record=record,
        record_frames=record_frames,
        device=device,
        quiet=quiet,
    )


@app.command()
@user_errors
def sweep(
    agent: Annotated[str, typer.Option(help="Comma-separated agents.")] = "dqn",
    explore: Annotated[str, typer.Option(help="Comma-separated explorers.")] = "param",
    env: Annotated[str, typer.Option(help="Comma-separated environment ids.")] = "Chain-v0",
    env_kwarg: Annotated[
        list[str] | None, typer.Option(help="key=v1,v2,...: one grid axis per kwarg; repeatable.")
    ] = None,
    seeds: Annotated[int, typer.Option(help="Seeds 0..K-1 per cell.")] = 3,
    first_seed: Annotated[int, typer.Option(help="Start the seeds here.")] = 0,
    episodes: Annotated[int | None, typer.Option(help="Cap on training episodes.")] = None,
    steps: Annotated[int | None, typer.Option(help="Cap on training env steps.")] = None,
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="Override a setting in every cell whose config has it.")
    ] = None,
    tag: Annotated[str | None, typer.Option(help="A label for every run of the sweep.")] = None,
    jobs: Annotated[int, typer.Option(help="Runs in parallel (processes).")] = 1,
    device: Annotated[
        str | None,
        typer.Option(help="auto|cpu|cuda: where the Atari agents run (default auto: a GPU if present)."),
    ] = None,
    db: DbOption = None,
    dry_run: Annotated[
        bool, typer.Option(help="List the cells and what would be skipped; run nothing.")
    ] = False,
) -> None:
    """Run a grid of agents x explorers x env kwargs x seeds; cells already finished are skipped,
    so running the same sweep again fills in only what is missing."""
    from pnoise_cli.cli.commands import run_sweep

    run_sweep(
        agents=agent,
        explorers=explore,
        envs=env,
        env_kwargs=env_kwarg or [],
        seeds=seeds,
        first_seed=first_seed,
        episodes=episodes,
        steps=steps,
        overrides=set_ or [],
        tag=tag,
        jobs=jobs,
        db=db,
        dry_run=dry_run,
        device=device,
    )


@app.command(name="eval")
@user_errors
def eval_(
    run_id: Annotated[int, typer.Argument(help="The run to evaluate (its final checkpoint).")],
    episodes: Annotated[int, typer.Option(help="Evaluation episodes.")] = 10,
    explore: Annotated[str, typer.Option(help="Explorer during evaluation; 'none' = noise off.")] = "none",
    record: Annotated[
        bool, typer.Option("--record", help="Record every evaluation episode as MCAP.")
    ] = False,
    record_frames: Annotated[
        bool,
        typer.Option(
            "--record-frames",
            help="Record the episodes with rendered frames (MuJoCo; Atari always has them).",
        ),
    ] = False,
    seed: Annotated[
        int | None, typer.Option(help="Evaluation seed (default: derived from the run's).")
    ] = None,
    device: Annotated[
        str | None, typer.Option(help="auto|cpu|cuda: where to evaluate an Atari run (default auto).")
    ] = None,
    db: DbOption = None,
) -> None:
    """Evaluate a run's final policy, exploration off by default, and store the evaluation."""
    from pnoise_cli.cli.commands import run_eval

    run_eval(
        run_id=run_id,
        episodes=episodes,
        explore=explore,
        record=record or record_frames,
        record_frames=record_frames,
        seed=seed,
        db=db,
        device=device,
    )


EnvFilter = Annotated[
    list[str] | None, typer.Option("--env", help="Env id or env key (e.g. 'Chain-v0(n=20)'); repeatable.")
]
AgentFilter = Annotated[list[str] | None, typer.Option("--agent", help="Agent; repeatable.")]
ExploreFilter = Annotated[list[str] | None, typer.Option("--explore", help="Explorer; repeatable.")]
TagFilter = Annotated[list[str] | None, typer.Option("--tag", help="Tag; repeatable.")]
StatusFilter = Annotated[
    list[str] | None, typer.Option("--status", help="Run status to include (default finished).")
]
ByOption = Annotated[
    str | None,
    typer.Option(
        "--by",
        help="Comma-separated fields to group by: agent, explorer, code_version, tag, ... or a config key "
        "such as agent.learning_rate (default agent,explorer).",
    ),
]


@app.command()
@user_errors
def compare(
    env: EnvFilter = None,
    agent: AgentFilter = None,
    explore: ExploreFilter = None,
    tag: TagFilter = None,
    status: StatusFilter = None,
    by: ByOption = None,
    aggregate: Annotated[
        bool,
        typer.Option(
            "--aggregate",
            help="Across the envs of each family: normalized scores, IQM with stratified-bootstrap 95% CIs, "
            "and the probability that one group improves on another (Agarwal et al. 2021).",
        ),
    ] = False,
    format_: Annotated[str, typer.Option("--format", help="table, csv, json or markdown.")] = "table",
    db: DbOption = None,
) -> None:
    """Median final evaluation return [IQR], solved k/n, episodes to solve, per (env, agent, explorer);
    on sparse and Fetch envs also the median final success rate [IQR] and successful eval episodes k/n."""
    from pnoise_cli.cli.commands import run_compare

    run_compare(
        env=env,
        agent=agent,
        explore=explore,
        tag=tag,
        status=status,
        by=by,
        aggregate=aggregate,
        fmt=format_,
        db=db,
    )


@app.command()
@user_errors
def report(
    html: Annotated[
        str | None,
        typer.Option("--out", "--html", help="Write the HTML report and its figures to this folder."),
    ] = None,
    save_baseline: Annotated[
        str | None, typer.Option(help="Save the per-cell final returns as a baseline JSON file.")
    ] = None,
    check: Annotated[
        str | None,
        typer.Option(help="Compare with a saved baseline; exit 1 when a cell got significantly worse."),
    ] = None,
    alpha: Annotated[
        float, typer.Option(help="Significance level of --check (one-sided Mann-Whitney).")
    ] = 0.05,
    holm: Annotated[bool, typer.Option("--holm", help="Holm-correct --check across cells.")] = False,
    env: EnvFilter = None,
    agent: AgentFilter = None,
    explore: ExploreFilter = None,
    tag: TagFilter = None,
    status: StatusFilter = None,
    by: ByOption = None,
    db: DbOption = None,
) -> None:
    """What the database holds; with --out, a self-contained HTML report with the thesis' figures."""
    from pnoise_cli.cli.commands import run_report

    code = run_report(
        db=db,
        html=html,
        save_baseline=save_baseline,
        check=check,
        alpha=alpha,
        holm=holm,
        env=env,
        agent=agent,
        explore=explore,
        tag=tag,
        status=status,
        by=by,
    )
    if code:
        raise typer.Exit(code)


@app.command()
@user_errors
def reap(
    older_than: Annotated[
        float,
        typer.Option(
            metavar="MINUTES",
            help="Only runs whose last heartbeat is older than this (runs heartbeat every 5 s).",
        ),
    ] = DEFAULT_OLDER_THAN_MINUTES,
    dry_run: Annotated[bool, typer.Option(help="List the runs it would mark; change nothing.")] = False,
    db: DbOption = None,
) -> None:
    """Mark failed the runs left "running" by a process that is gone (killed hard, machine lost):
    those without a heartbeat for --older-than minutes. What they stored is kept."""
    from pnoise_cli.cli.commands import run_reap

    run_reap(older_than=older_than, dry_run=dry_run, db=db)


@app.command(name="list")
@user_errors
def list_() -> None:
    """The registry: agents, explorers, environments, and which combinations work."""
    from pnoise_cli.cli.commands import run_list

    run_list()


def main() -> None:
    sigterm_as_interrupt()
    try:
        app()
    except KeyboardInterrupt:
        stderr.print("interrupted")
        sys.exit(130)
