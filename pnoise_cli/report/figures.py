"""The report's figures (matplotlib, Agg backend), in the thesis' style: the median over seeds as
a line with the interquartile range shaded, one panel per env, one colour per curve.

Under every curve panel a thin strip shows how many runs each bin holds, per curve in its colour
(solid: all runs with a value there; dotted: of them, solved runs carried forward at their final
value; dashed: the curve's runs, where some have no value in this series at all), so a stretch
drawn from fewer runs than its group has reads as such. A series of few
points is drawn with markers (a single point, which a line cannot show, with its IQR as a bar),
so no panel with data is empty.

Every function returns a matplotlib Figure (or None when there is nothing to draw); ``save``
writes it as PNG and SVG and returns the PNG bytes for inlining.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")  # no display: the report is written by a CLI and in CI

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import Figure
from matplotlib.gridspec import GridSpec
from matplotlib.lines import Line2D
from matplotlib.transforms import blended_transform_factory, offset_copy

from pnoise_cli.report.curves import Band, Panel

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
# Inches of the runs-per-bin strip under a curve panel, and of the gap between the two.
STRIP_HEIGHT = 0.5
STRIP_GAP = 0.08
#: A series of at most this many points gets markers (a line through one point draws nothing).
FEW_POINTS = 5
MAX_COLUMNS = 3
LEGEND_COLUMNS = 4
# Inches a legend entry takes at legend.fontsize 8: the handle and padding, and per character.
LEGEND_HANDLE_WIDTH = 0.75
LEGEND_CHAR_WIDTH = 0.065
DPI = 110
#: Inches a panel title's line takes at axes.titlesize 9.
TITLE_LINE_HEIGHT = 0.16
SOLVED_COLOUR = "tab:green"
UNSOLVED_COLOUR = "tab:blue"
FROM_START_COLOUR = "tab:orange"
COUNTS_LABEL = "runs per bin (strip under each panel)"
CARRIED_LABEL = "of them solved and carried forward (dotted)"
GROUP_LABEL = "runs of the curve, some without a value here (dashed)"


def colours(labels: Sequence[str]) -> dict[str, Any]:
    """One colour per group label, the same in every figure (tab10, then tab20 for more groups)."""
    unique = list(dict.fromkeys(labels))
    cmap = plt.get_cmap("tab10" if len(unique) <= 10 else "tab20")
    return {label: cmap(i % cmap.N) for i, label in enumerate(unique)}


def _layout(
    count: int, columns: int, legend_labels: Sequence[str], cell_height: float, title_lines: int = 1
) -> tuple[Figure, GridSpec, int]:
    """A figure for ``count`` cells of ``cell_height`` inches of axes, ``columns`` per row, with
    room for a suptitle on top and a legend of ``legend_labels`` below; its grid and columns.
    Margins are fixed in inches rather than found by tight_layout, which measures every tick label
    and took most of a report's time. Panel titles of ``title_lines`` lines get that much more room
    above each row."""
    cols = min(columns, count)
    rows = math.ceil(count / cols)
    width = PANEL_SIZE[0] * cols
    legend_rows = _legend_layout(legend_labels, width)[1]
    title = TITLE_LINE_HEIGHT * (title_lines - 1)
    top, bottom = 0.8 + title, 0.5 + (0.22 * legend_rows + 0.3 if legend_rows else 0.0)
    gap = 0.85 + title
    height = (cell_height + gap) * rows + top + bottom - 0.5
    fig = plt.figure(figsize=(width, height))
    grid = fig.add_gridspec(
        rows,
        cols,
        left=0.85 / width,
        right=1 - 0.15 / width,
        top=1 - top / height,
        bottom=bottom / height,
        wspace=0.85 / (PANEL_SIZE[0] - 0.85),
        hspace=gap / cell_height,
    )
    return fig, grid, cols


def _grid(
    count: int, columns: int = MAX_COLUMNS, legend_labels: Sequence[str] = (), title_lines: int = 1
) -> tuple[Figure, list[Any]]:
    """A figure of ``count`` panels (see _layout)."""
    fig, grid, cols = _layout(count, columns, legend_labels, PANEL_SIZE[1] - 0.85, title_lines)
    return fig, [fig.add_subplot(grid[k // cols, k % cols]) for k in range(count)]


def _strip_grid(
    count: int, columns: int = MAX_COLUMNS, legend_labels: Sequence[str] = ()
) -> tuple[Figure, list[tuple[Any, Any]]]:
    """A figure of ``count`` curve panels, each with its runs-per-bin strip under it sharing its
    x axis: (panel, strip) pairs. The panels are made first, so ``fig.axes[:count]`` are the
    panels in order, as in a figure without strips."""
    main = PANEL_SIZE[1] - 0.85
    fig, grid, cols = _layout(count, columns, legend_labels, main + STRIP_GAP + STRIP_HEIGHT)
    cells = [
        grid[k // cols, k % cols].subgridspec(
            2, 1, height_ratios=[main, STRIP_HEIGHT], hspace=STRIP_GAP / ((main + STRIP_HEIGHT) / 2)
        )
        for k in range(count)
    ]
    axes = [fig.add_subplot(cell[0]) for cell in cells]
    pairs = []
    for ax, cell in zip(axes, cells, strict=True):
        ax.tick_params(labelbottom=False)
        pairs.append((ax, fig.add_subplot(cell[1], sharex=ax)))
    return fig, pairs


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


def _runs_without_values(band: Band) -> bool:
    """Whether some of the band's selected runs have no value in its series at all."""
    return band.group_runs is not None and band.group_runs > band.runs


def _count_handles(bands: Sequence[Band]) -> dict[str, Any]:
    """The legend's key to the strips: grey proxies, the dotted and dashed ones only where a band
    has carried runs or runs without a value."""
    handles = {COUNTS_LABEL: Line2D([], [], color="grey", linewidth=1)}
    if any(band.carried_per_bin().any() for band in bands):
        handles[CARRIED_LABEL] = Line2D([], [], color="grey", linewidth=1, linestyle=":")
    if any(_runs_without_values(band) for band in bands):
        handles[GROUP_LABEL] = Line2D([], [], color="grey", linewidth=0.8, linestyle="--")
    return handles


def _draw_band(ax: Any, band: Band, colour: Any) -> Any:
    """``band``'s median line and IQR on ``ax``; markers where it has few points, and a bar for
    the IQR of a single point (fill_between of one point is nothing). Returns the line."""
    few = len(band.steps) <= FEW_POINTS
    (line,) = ax.plot(band.steps, band.median, color=colour, marker="o" if few else None, markersize=4)
    if len(band.steps) == 1:
        ax.vlines(band.steps, band.q25, band.q75, color=colour, alpha=0.6, linewidth=3)
    else:
        ax.fill_between(band.steps, band.q25, band.q75, color=colour, alpha=IQR_ALPHA, linewidth=0)
    return line


def _draw_counts(strip: Any, bands: Sequence[Band], palette: Mapping[str, Any]) -> None:
    """The runs per bin of each band, a step line per band in its colour (dotted: the carried
    ones). Bands of equal counts would hide each other, so each is drawn a point and a half off
    the next (an offset on the page, not in runs, so it reads the same at any count)."""
    top = 1
    for j, band in enumerate(bands):
        lift = offset_copy(
            strip.transData, fig=strip.figure, y=1.5 * (j - (len(bands) - 1) / 2), units="points"
        )
        counts, carried = band.runs_per_bin(), band.carried_per_bin()
        colour = palette.get(band.colour_key(), "black")
        marker = "." if len(band.steps) <= FEW_POINTS else None
        strip.step(band.steps, counts, where="mid", color=colour, linewidth=1, marker=marker, transform=lift)
        if carried.any():
            strip.step(
                band.steps, carried, where="mid", color=colour, linewidth=1, linestyle=":", transform=lift
            )
        if _runs_without_values(band):
            across = blended_transform_factory(strip.transAxes, lift)  # the strip's width, at a count
            strip.plot([0, 1], [band.group_runs] * 2, color=colour, linewidth=0.8, linestyle="--", alpha=0.7,
                       transform=across)  # fmt: skip
        top = max(top, int(counts.max(initial=0)), band.group_runs or 0)
    strip.set_ylim(-0.15 * top - 0.2, 1.2 * top + 0.2)
    strip.set_yticks([0, top])
    strip.set_ylabel("runs")
    strip.set_xlabel("env steps")
    _steps_axis(strip)


def _log_fits(bands: Sequence[Band]) -> bool:
    """Whether every value of ``bands`` is > 0, so a log y axis can show them all."""
    return all(np.all(band.q25 > 0) and np.all(band.median > 0) for band in bands)


def curve_figure(
    panels: Sequence[Panel],
    title: str,
    ylabel: str,
    palette: dict[str, Any],
    legend_title: str,
    ylim: tuple[float, float] | None = None,
    *,
    log_scale: bool = False,
) -> Figure | None:
    """One panel per env: each curve's median over seeds against env steps, IQR shaded, and its
    runs per bin in the strip under the panel. ``ylim`` fixes every panel's y range (a rate's
    0..1), else matplotlib fits it to the data; ``log_scale`` asks for a log y axis (losses),
    used in the panels whose values are all positive."""
    if not panels:
        return None
    bands = [b for p in panels for b in p.bands]
    counts = _count_handles(bands)
    with plt.rc_context(STYLE):
        labels = sorted({b.label for b in bands})
        fig, pairs = _strip_grid(len(panels), legend_labels=[*labels, *counts])
        handles: dict[str, Any] = {}
        for (ax, strip), panel in zip(pairs, panels, strict=True):
            for band in panel.bands:
                handles.setdefault(band.label, _draw_band(ax, band, palette.get(band.colour_key(), "black")))
            _draw_counts(strip, panel.bands, palette)
            ax.set_title(panel.env_key)
            ax.set_ylabel(ylabel)
            if ylim is not None:
                # A little margin, so a median at exactly 0 or 1 is not drawn on the frame.
                pad = 0.02 * (ylim[1] - ylim[0])
                ax.set_ylim(ylim[0] - pad, ylim[1] + pad)
            if log_scale and _log_fits(panel.bands):
                ax.set_yscale("log")
        fig.suptitle(title)
        _legend(fig, {**handles, **counts}, legend_title)
    return fig


def noise_figure(
    sigma: Sequence[Panel],
    distance: Sequence[Panel],
    palette: dict[str, Any],
    legend_title: str,
    delta: Sequence[Panel] = (),
) -> Figure | None:
    """Parameter noise over time, per env: the perturbation scale sigma and the measured policy
    distance side by side, median over seeds with IQR shaded and the runs per bin under each; the
    distance panel draws each group's target delta (eq. 4.7) dashed, so a reader sees at a glance
    whether sigma has brought the distance to it."""
    envs = list(dict.fromkeys([p.env_key for p in sigma] + [p.env_key for p in distance]))
    if not envs:
        return None
    series = {"sigma": {p.env_key: p for p in sigma}, "distance": {p.env_key: p for p in distance}}
    targets = {p.env_key: p for p in delta}
    bands = [b for panels in (sigma, distance) for p in panels for b in p.bands]
    counts = _count_handles(bands)
    labels = sorted({b.label for b in bands})
    with plt.rc_context(STYLE):
        # Each env gets a (sigma, distance) pair of panels side by side, two envs per row.
        fig, pairs = _strip_grid(
            2 * len(envs), columns=4 if len(envs) > 1 else 2, legend_labels=[*labels, *counts]
        )
        handles: dict[str, Any] = {}
        for k, env in enumerate(envs):
            for j, (name, ylabel) in enumerate(
                (("sigma", "sigma (parameter std)"), ("distance", "distance"))
            ):
                ax, strip = pairs[2 * k + j]
                panel = series[name].get(env)
                for band in panel.bands if panel else []:
                    handles.setdefault(
                        band.label, _draw_band(ax, band, palette.get(band.colour_key(), "black"))
                    )
                _draw_counts(strip, panel.bands if panel else [], palette)
                for band in targets[env].bands if name == "distance" and env in targets else []:
                    ax.plot(
                        band.steps, band.median, color=palette.get(band.colour_key(), "black"), linestyle="--"
                    )
                if name == "distance" and env in targets:
                    ax.text(0.99, 0.98, "dashed: delta", ha="right", va="top", transform=ax.transAxes)
                if panel is None:
                    ax.text(0.5, 0.5, "not logged", ha="center", va="center", transform=ax.transAxes)
                ax.set_title(f"{env}: {name}")
                ax.set_ylabel(ylabel)
        fig.suptitle("Adaptive parameter noise: sigma and measured distance")
        _legend(fig, {**handles, **counts}, legend_title)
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
