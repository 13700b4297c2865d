"""The rich progress bar shown while training: episodes, last return, epsilon or sigma, steps/s."""

from __future__ import annotations

import time
from types import TracebackType

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from pnoise_cli.config.run_config import RunConfig
from pnoise_cli.registry import env_key

REFRESH_SECONDS = 0.2


class TrainingProgress:
    """A progress bar over training episodes; a no-op when disabled (``--quiet``)."""

    def __init__(self, config: RunConfig, *, enabled: bool, run_id: int) -> None:
        self.enabled = enabled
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
            console=Console(stderr=True),
            disable=not enabled,
        )
        self.task = self.progress.add_task(self.label, total=self.total, info="")
        self.started = time.perf_counter()
        self.last_refresh = 0.0

    def __enter__(self) -> TrainingProgress:
        if self.enabled:
            self.progress.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self.enabled:
            self.progress.refresh()
            self.progress.stop()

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
        if solved:
            parts.append("[green]solved[/green]")
        if self.by_steps:
            parts.insert(0, f"episode {episodes}")
        self.progress.update(self.task, completed=done, info="  ".join(parts))
