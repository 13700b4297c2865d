"""The report's figures (matplotlib, Agg backend), in the thesis' style: the median over seeds as
a line with the interquartile range shaded, one panel per env, one colour per group.

Every function returns a matplotlib Figure (or None when there is nothing to draw); ``save``
writes it as PNG and SVG and returns the PNG bytes for inlining.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")  # no display: the report is written by a CLI and in CI

import matplotlib.pyplot as plt
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from pnoise_cli.report.compare import CompareRow
from pnoise_cli.report.curves import Panel, group_label

if TYPE_CHECKING:
    from matplotlib.typing import RcKeyType

STYLE: dict[RcKeyType, Any] = {
    "font.size": 9,
    "axes.titlesize": 9,
    "axes.labelsize": 9,
    "legend.fontsize": 8,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "lines.linewidth": 1.5,
    "svg.fonttype": "none",  # text stays text in the SVG (smaller, searchable)
    "svg.hashsalt": "pnoise",  # stable ids, so the same data gives the same SVG
}
IQR_ALPHA = 0.25
PANEL_SIZE = (3.6, 2.7)  # inches per panel
MAX_COLUMNS = 3
LEGEND_COLUMNS = 4
# Inches a legend entry takes at legend.fontsize 8: the handle and padding, and per character.
LEGEND_HANDLE_WIDTH = 0.75
LEGEND_CHAR_WIDTH = 0.065
DPI = 110
SOLVED_COLOUR = "tab:green"
UNSOLVED_COLOUR = "tab:blue"


def colours(labels: Sequence[str]) -> dict[str, Any]:
    """One colour per group label, the same in every figure (tab10, then tab20 for more groups)."""
    unique = list(dict.fromkeys(labels))
    cmap = plt.get_cmap("tab10" if len(unique) <= 10 else "tab20")
    return {label: cmap(i % cmap.N) for i, label in enumerate(unique)}


def _grid(
    count: int, columns: int = MAX_COLUMNS, legend_labels: Sequence[str] = ()
) -> tuple[Figure, list[Any]]:
    """A figure of ``count`` panels, ``columns`` per row, with room for a suptitle on top and a
    legend of ``legend_labels`` below. Margins are fixed in inches rather than found by
    tight_layout, which measures every tick label and took most of a report's time."""
    cols = min(columns, count)
    rows = math.ceil(count / cols)
    width = PANEL_SIZE[0] * cols
    legend_rows = _legend_layout(legend_labels, width)[1]
    top, bottom = 0.8, 0.5 + (0.22 * legend_rows + 0.3 if legend_rows else 0.0)
    height = PANEL_SIZE[1] * rows + top + bottom - 0.5
    fig, axes = plt.subplots(rows, cols, figsize=(width, height), squeeze=False)
    fig.subplots_adjust(
        left=0.85 / width,
        right=1 - 0.15 / width,
        top=1 - top / height,
        bottom=bottom / height,
        wspace=0.85 / (PANEL_SIZE[0] - 0.85),
        hspace=0.85 / (PANEL_SIZE[1] - 0.85),
    )
    flat = list(axes.flat)
    for ax in flat[count:]:
        ax.set_visible(False)
    return fig, flat[:count]


def _legend_layout(labels: Sequence[str], width: float) -> tuple[int, int]:
    """(columns, rows) of a legend of ``labels`` under a figure ``width`` inches wide: as many
    columns (up to LEGEND_COLUMNS) as entries of the longest label fit side by side, so a
    one-panel figure's legend is not cut off at the figure's edges."""
    if not labels:
        return 0, 0
    entry = LEGEND_HANDLE_WIDTH + LEGEND_CHAR_WIDTH * max(len(label) for label in labels)
    columns = max(1, min(LEGEND_COLUMNS, len(labels), int(width // entry)))
    return columns, math.ceil(len(labels) / columns)


def _legend(fig: Figure, handles: dict[str, Any], title: str | None = None) -> None:
    if handles:
        fig.legend(
            list(handles.values()),
            list(handles),
            loc="lower center",
            ncol=_legend_layout(list(handles), fig.get_figwidth())[0],
            frameon=False,
            title=title,
            bbox_to_anchor=(0.5, 0.0),
        )


def _steps_axis(ax: Any) -> None:
    ax.ticklabel_format(axis="x", style="sci", scilimits=(-3, 4), useMathText=True)


def curve_figure(
    panels: Sequence[Panel],
    title: str,
    ylabel: str,
    palette: dict[str, Any],
    legend_title: str,
    ylim: tuple[float, float] | None = None,
) -> Figure | None:
    """One panel per env: each group's median over seeds against env steps, IQR shaded. ``ylim``
    fixes every panel's y range (a rate's 0..1), else matplotlib fits it to the data."""
    if not panels:
        return None
    with plt.rc_context(STYLE):
        labels = sorted({b.label for p in panels for b in p.bands})
        fig, axes = _grid(len(panels), legend_labels=labels)
        handles: dict[str, Any] = {}
        for ax, panel in zip(axes, panels, strict=True):
            for band in panel.bands:
                colour = palette.get(band.label, "black")
                (line,) = ax.plot(band.steps, band.median, color=colour)
                ax.fill_between(band.steps, band.q25, band.q75, color=colour, alpha=IQR_ALPHA, linewidth=0)
                handles.setdefault(band.label, line)
            ax.set_title(panel.env_key)
            ax.set_xlabel("env steps")
            ax.set_ylabel(ylabel)
            if ylim is not None:
                # A little margin, so a median at exactly 0 or 1 is not drawn on the frame.
                pad = 0.02 * (ylim[1] - ylim[0])
                ax.set_ylim(ylim[0] - pad, ylim[1] + pad)
            _steps_axis(ax)
        fig.suptitle(title)
        _legend(fig, handles, legend_title)
    return fig


def noise_figure(
    sigma: Sequence[Panel],
    distance: Sequence[Panel],
    palette: dict[str, Any],
    legend_title: str,
    delta: Sequence[Panel] = (),
) -> Figure | None:
    """Parameter noise over time, per env (columns): the perturbation scale sigma (top row) and
    the measured policy distance (bottom row), median over seeds with IQR shaded; the distance
    panel draws each group's target delta (eq. 4.7) dashed, so a reader sees at a glance whether
    sigma has brought the distance to it."""
    envs = list(dict.fromkeys([p.env_key for p in sigma] + [p.env_key for p in distance]))
    if not envs:
        return None
    series = {"sigma": {p.env_key: p for p in sigma}, "distance": {p.env_key: p for p in distance}}
    targets = {p.env_key: p for p in delta}
    labels = sorted({b.label for panels in (sigma, distance) for p in panels for b in p.bands})
    with plt.rc_context(STYLE):
        # Each env gets a (sigma, distance) pair of panels side by side, two envs per row.
        fig, axes = _grid(2 * len(envs), columns=4 if len(envs) > 1 else 2, legend_labels=labels)
        handles: dict[str, Any] = {}
        for k, env in enumerate(envs):
            for j, (name, ylabel) in enumerate(
                (("sigma", "sigma (parameter std)"), ("distance", "distance"))
            ):
                ax = axes[2 * k + j]
                panel = series[name].get(env)
                for band in panel.bands if panel else []:
                    colour = palette.get(band.label, "black")
                    (line,) = ax.plot(band.steps, band.median, color=colour)
                    ax.fill_between(
                        band.steps, band.q25, band.q75, color=colour, alpha=IQR_ALPHA, linewidth=0
                    )
                    handles.setdefault(band.label, line)
                for band in targets[env].bands if name == "distance" and env in targets else []:
                    ax.plot(band.steps, band.median, color=palette.get(band.label, "black"), linestyle="--")
                if name == "distance" and env in targets:
                    ax.text(0.99, 0.98, "dashed: delta", ha="right", va="top", transform=ax.transAxes)
                if panel is None:
                    ax.text(0.5, 0.5, "not logged", ha="center", va="center", transform=ax.transAxes)
                ax.set_title(f"{env}: {name}")
                ax.set_xlabel("env steps")
                ax.set_ylabel(ylabel)
                _steps_axis(ax)
        fig.suptitle("Adaptive parameter noise: sigma and measured distance")
        _legend(fig, handles, legend_title)
    return fig


def chain_figure(rows: Sequence[CompareRow]) -> Figure | None:
    """Thesis Fig. 5.2: median training episodes until solved against chain length N, one panel per
    group. A filled marker is a median reached by solving runs; a hollow one rests on runs that did
    not solve within the cap (at least half of them), so it is only a lower bound."""
    chain = [r for r in rows if r.env_id == "Chain-v0" and "n" in r.env_kwargs]
    if not chain:
        return None
    groups: dict[str, list[CompareRow]] = {}
    for row in chain:
        groups.setdefault(
            group_label(row.group_values) if row.group else f"{row.agent} / {row.explorer}", []
        ).append(row)
    caps = [r.cap for r in chain if r.cap is not None]
    handles = {
        "solved (median over seeds)": Line2D(
            [], [], marker="o", linestyle="none", color=SOLVED_COLOUR, markerfacecolor=SOLVED_COLOUR
        ),
        "not solved within the cap (median >= cap)": Line2D(
            [], [], marker="o", linestyle="none", color=UNSOLVED_COLOUR, markerfacecolor="none"
        ),
    }
    if caps:
        handles["episode cap"] = Line2D([], [], color="grey", linestyle=":")
    with plt.rc_context(STYLE):
        fig, axes = _grid(len(groups), legend_labels=list(handles))
        for ax, (label, cells) in zip(axes, groups.items(), strict=True):
            cells = sorted(cells, key=lambda r: r.env_kwargs["n"])
            for cell in cells:
                if cell.median_episodes_to_solve is None:
                    continue
                # The median is over the runs that finished or solved; stopped runs are not in it.
                censored = 2 * cell.unsolved_at_cap >= cell.runs - cell.stopped
                ax.plot(
                    cell.env_kwargs["n"],
                    cell.median_episodes_to_solve,
                    marker="o",
                    linestyle="none",
                    markersize=6,
                    color=UNSOLVED_COLOUR if censored else SOLVED_COLOUR,
                    markerfacecolor="none" if censored else SOLVED_COLOUR,
                )
            for cap in sorted(set(caps)):
                ax.axhline(cap, color="grey", linestyle=":", linewidth=1)
            ax.set_title(label)
            ax.set_xlabel("chain length N")
            ax.set_ylabel("episodes to solve (median)")
            if caps:
                ax.set_ylim(0, max(caps) * 1.08)
        fig.suptitle("Chain: median episodes until solved")
        _legend(fig, handles)
    return fig


def save(fig: Figure, out_dir: Path, name: str) -> bytes:
    """Write ``name``.png and ``name``.svg into ``out_dir``; return the PNG bytes. Closes ``fig``."""
    try:
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png", dpi=DPI)
        png = buffer.getvalue()
        (out_dir / f"{name}.png").write_bytes(png)
        # No date in the SVG metadata: the same data gives the same file.
        fig.savefig(out_dir / f"{name}.svg", format="svg", metadata={"Date": None})
        return png
    finally:
        plt.close(fig)
