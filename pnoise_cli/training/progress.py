"""Training progress: episodes or steps done of the budget (which one is said), the time left
at the current rate, last return, epsilon or sigma, steps/s. On a terminal a rich progress bar;
elsewhere (a pipe, a log file under nohup) plain lines, every ``LOG_SECONDS`` and at the end, that
are never cut to a width (a bar rendered off a terminal is cropped to 80 columns).

The time left is an upper bound, and said so ("ETA at most"), where the run may end before its
budget: it stops when solved, or a second budget (steps beside episodes) may end it first."""

from __future__ import annotations

import sys
import time
from types import TracebackType
from typing import Protocol

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from pnoise_cli.config.run_config import RunConfig
from pnoise_cli.eta import LOG_SECONDS, REFRESH_SECONDS, EtaColumn, eta_text
from pnoise_cli.registry import env_key


class ShownRun(Protocol):
    """What the progress shows of a run (``Trainer`` is one)."""

    train_episodes: int
    global_step: int
    last_return: float
    final_eval_return: float | None

    @property
    def solved(self) -> bool: ...

    def explorer_numbers(self) -> dict[str, float]: ...


class TrainingProgress:
    """Progress over training episodes (a bar, or plain lines off a terminal); a no-op when
    disabled (``--quiet``)."""

    def __init__(
        self, config: RunConfig, *, enabled: bool, run_id: int, start_episodes: int = 0, start_steps: int = 0
    ) -> None:
        """``start_episodes``, ``start_steps``: what a resumed run did before, so that the rates,
        and the time left, count only what this process does."""
        self.enabled = enabled
        console = Console(stderr=True)
        #: Plain lines instead of the bar: stderr is not a terminal.
        self.plain = not console.is_terminal
        # Over episodes where the budget is in episodes (the chain), else over env steps.
        self.by_steps = config.protocol.episodes is None
        self.total = config.protocol.steps if self.by_steps else config.protocol.episodes
        self.unit = "steps" if self.by_steps else "episodes"
        p = config.protocol
        self.upper_bound = p.stop_when_solved or (p.episodes is not None and p.steps is not None)
        env = env_key(config.env.id, config.env.kwargs)
        self.label = f"run {run_id} {config.agent_name}+{config.explorer_name} {env}"
        self.progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn(self.unit),
            EtaColumn(upper_bound=self.upper_bound),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
            console=console,
            disable=not enabled or self.plain,
        )
        # The label holds the user's env kwargs: shown as text, never read as markup.
        start = start_steps if self.by_steps else start_episodes
        self.task = self.progress.add_task(escape(self.label), total=self.total, completed=start, info="")
        self.start_steps = start_steps
        self.started = time.perf_counter()
        self.last_refresh = 0.0
        self.last_line = 0.0
        # The latest plain line, before and after its ETA: written every LOG_SECONDS and
        # (without the ETA) at the end.
        self.line: tuple[str, str] | None = None
        self.eta = ""

    def __enter__(self) -> TrainingProgress:
        if self.enabled and not self.plain:
            self.progress.start()
        self.last_line = time.perf_counter()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if not self.enabled:
            return
        if self.plain:
            if self.line:
                self.eta = ""  # the run is over, whether its budget is spent or not
                self.write_line()
            return
        self.progress.update(self.task, ended=True)  # EtaColumn: no time left to show
        self.progress.refresh()
        self.progress.stop()

    def write_line(self) -> None:
        assert self.line is not None
        head, tail = self.line
        print("  ".join(part for part in (head, self.eta, tail) if part), file=sys.stderr, flush=True)
        self.last_line = time.perf_counter()

    def show(self, run: ShownRun) -> None:
        """``update`` with the run's counters, its last return, evaluation and explorer."""
        self.update(
            episodes=run.train_episodes,
            steps=run.global_step,
            last_return=run.last_return,
            eval_return=run.final_eval_return,
            explorer=run.explorer_numbers(),
            solved=run.solved,
        )

    def update(
        self,
        *,
        episodes: int,
        steps: int,
        last_return: float,
        eval_return: float | None,
        explorer: dict[str, float],
        solved: bool,
    ) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        done = steps if self.by_steps else episodes
        finished = self.total is not None and done >= self.total
        if now - self.last_refresh < REFRESH_SECONDS and not finished:
            return
        self.last_refresh = now
        parts = [f"return {last_return:.3g}"]
        if eval_return is not None:
            parts.append(f"eval {eval_return:.3g}")
        for key in ("epsilon", "sigma", "distance", "head"):
            if key in explorer:
                parts.append(f"{key} {explorer[key]:.3g}" if key != "head" else f"head {int(explorer[key])}")
        parts.append(f"{(steps - self.start_steps) / max(now - self.started, 1e-9):.0f} steps/s")
        if self.by_steps:
            parts.insert(0, f"episode {episodes}")
        # Also off a terminal: the task's samples give the rate the plain line's ETA is from.
        self.progress.update(self.task, completed=done)
        if self.plain:
            total = "" if self.total is None else f"/{self.total}"
            self.eta = eta_text(self.progress.tasks[0], upper_bound=self.upper_bound)
            flags = ["solved"] if solved else []
            self.line = (f"{self.label}  {done}{total} {self.unit}", "  ".join([*parts, *flags]))
            if now - self.last_line >= LOG_SECONDS:
                self.write_line()
            return
        if solved:
            parts.append("[green]solved[/green]")
        self.progress.update(self.task, info="  ".join(parts))
