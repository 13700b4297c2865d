"""Training progress: episodes, last return, epsilon or sigma, steps/s. On a terminal a rich
progress bar; elsewhere (a pipe, a log file under nohup) plain lines, every ``LOG_SECONDS`` and at
the end, that are never cut to a width (a bar rendered off a terminal is cropped to 80 columns)."""

from __future__ import annotations

import sys
import time
from types import TracebackType

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from pnoise_cli.config.run_config import RunConfig
from pnoise_cli.registry import env_key

REFRESH_SECONDS = 0.2
#: Seconds between two plain progress lines where stderr is not a terminal.
LOG_SECONDS = 60.0


class TrainingProgress:
    """Progress over training episodes (a bar, or plain lines off a terminal); a no-op when
    disabled (``--quiet``)."""

    def __init__(self, config: RunConfig, *, enabled: bool, run_id: int) -> None:
        self.enabled = enabled
        console = Console(stderr=True)
        #: Plain lines instead of the bar: stderr is not a terminal.
        self.plain = not console.is_terminal
        # Over episodes where the budget is in episodes (the chain), else over env steps.
        self.by_steps = config.protocol.episodes is None
        self.total = config.protocol.steps if self.by_steps else config.protocol.episodes
        env = env_key(config.env.id, config.env.kwargs)
        self.label = f"run {run_id} {config.agent_name}+{config.explorer_name} {env}"
        self.progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[info]}"),
            TimeElapsedColumn(),
            console=console,
            disable=not enabled or self.plain,
        )
        # The label holds the user's env kwargs: shown as text, never read as markup.
        self.task = self.progress.add_task(escape(self.label), total=self.total, info="")
        self.started = time.perf_counter()
        self.last_refresh = 0.0
        self.last_line = 0.0
        self.line = ""  # the latest plain line, written every LOG_SECONDS and at the end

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
                self.write_line()
            return
        self.progress.refresh()
        self.progress.stop()

    def write_line(self) -> None:
        print(self.line, file=sys.stderr, flush=True)
        self.last_line = time.perf_counter()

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
        parts.append(f"{steps / max(now - self.started, 1e-9):.0f} steps/s")
        if self.by_steps:
            parts.insert(0, f"episode {episodes}")
        if self.plain:
            total = "" if self.total is None else f"/{self.total}"
            unit = "steps" if self.by_steps else "episodes"
            flags = ["solved"] if solved else []
            self.line = "  ".join([self.label, f"{done}{total} {unit}", *parts, *flags])
            if now - self.last_line >= LOG_SECONDS:
                self.write_line()
            return
        if solved:
            parts.append("[green]solved[/green]")
        self.progress.update(self.task, completed=done, info="  ".join(parts))
