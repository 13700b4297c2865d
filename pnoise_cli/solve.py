"""Solve rules: when an episode, and when a whole run, counts as solved."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class OptimalReturnRule:
    """Chain (thesis 5.1.1): an episode is solved when it earns the optimal return; a run is
    solved once ``window`` consecutive evaluation rollouts were solved."""

    optimal_return: float
    window: int

    def episode_solved(self, episode_return: float) -> bool:
        return math.isclose(episode_return, self.optimal_return, rel_tol=1e-6, abs_tol=1e-9)


class SolveTracker:
    """Counts consecutive solved evaluation episodes and remembers when the window first filled."""

    def __init__(self, window: int) -> None:
        if window < 1:
            raise ValueError(f"solve_window must be >= 1, got {window}")
        self.window = window
        self.streak = 0
        self.episodes_to_solve: int | None = None

    @property
    def solved(self) -> bool:
        return self.episodes_to_solve is not None

    def record(self, eval_solved: bool, train_episodes_done: int) -> None:
        """Record one evaluation episode, run after ``train_episodes_done`` training episodes."""
        self.streak = self.streak + 1 if eval_solved else 0
        if self.streak >= self.window and self.episodes_to_solve is None:
            self.episodes_to_solve = train_episodes_done
