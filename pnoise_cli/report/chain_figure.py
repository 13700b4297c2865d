"""Thesis Fig. 5.2 in the report: median training episodes until solved against the chain
length N, one panel per group and setting (``chain_panels``), in the style and layout of
``report.figures``."""

from __future__ import annotations

import textwrap
from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib.pyplot as plt
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import MaxNLocator
from matplotlib.transforms import blended_transform_factory

from pnoise_cli.report.compare.model import CompareRow
from pnoise_cli.report.curve_runs import group_label
from pnoise_cli.report.figures import FROM_START_COLOUR, SOLVED_COLOUR, STYLE, UNSOLVED_COLOUR, _grid, _legend
from pnoise_cli.report.settings import describe_setting, differing_settings

#: The config key a chain figure's x axis is: never a reason to draw a chain's cells apart.
CHAIN_LENGTH_KEY = "env.kwargs.n"
#: Characters of a panel title's line at axes.titlesize 9 on a PANEL_SIZE panel: a longer title
#: (a group and its differing settings) is wrapped, so it does not run into its neighbours'.
TITLE_CHARS = 40
#: Seeds solved from the start are drawn as one triangle each, stacked at the panel's foot, up to
#: this many; a cell with more gets its count written beside them instead.
STACKED_SEEDS = 5
#: Axes fraction between two stacked triangles (a triangle of markersize 4 on a 1.85-inch axes).
STACK_STEP = 0.035
FROM_START_LABEL = (
    f"seeds solved at their first evaluation window (one each; over {STACKED_SEEDS}: count beside)"
)


def chain_panels(
    rows: Sequence[CompareRow], configs: Mapping[str, Mapping[str, Any]] | None = None
) -> dict[str, list[CompareRow]]:
    """The chain rows of ``rows`` per panel of the chain figure: one panel per group and setting.
    A group's rows of different settings (other than the chain length, the figure's x axis) are
    different panels, titled with the keys that differ ("dqn / param (protocol.episodes=5)"), so
    a 5-episode test run is not drawn beside 2000-episode runs under two caps. ``configs`` (setting
    hash -> stored config, report.settings.configs_of) tells the settings apart across chain
    lengths; without it, each row's own ``setting`` (the keys that differ within its env) does.
    A row that pools settings says so in its panel's title."""
    chain = [r for r in rows if r.env_id == "Chain-v0" and "n" in r.env_kwargs]
    groups: dict[str, list[CompareRow]] = {}
    for row in chain:
        label = group_label(row.group_values) if row.group else f"{row.agent} / {row.explorer}"
        groups.setdefault(label, []).append(row)
    keyed: dict[tuple[str, str], list[CompareRow]] = {}
    for label, cells in groups.items():
        for row, text in zip(cells, _chain_settings(cells, configs), strict=True):
            keyed.setdefault((text, label), []).append(row)
    # Setting by setting, each its groups in order: with as many groups as columns, a row of the
    # figure is one setting (e.g. one --scale of an experiment), as the thesis' figure is one.
    texts = list(dict.fromkeys(text for text, _ in keyed))
    labels = list(groups)
    order = sorted(keyed, key=lambda key: (texts.index(key[0]), labels.index(key[1])))
    return {(f"{label} ({text})" if text else label): keyed[(text, label)] for text, label in order}


def panel_title(label: str, note: str = "") -> str:
    """A chain panel's title: its group on the first line, its differing settings (the
    parenthesis chain_panels adds) and ``note`` wrapped under it at TITLE_CHARS."""
    group, paren, settings = label.partition(" (")
    lines = [group]
    if paren:
        lines += textwrap.wrap("(" + settings, TITLE_CHARS, break_on_hyphens=False)
    if note:
        lines += textwrap.wrap(note, TITLE_CHARS)
    return "\n".join(lines)


def _chain_settings(
    cells: Sequence[CompareRow], configs: Mapping[str, Mapping[str, Any]] | None
) -> list[str]:
    """Each of one group's chain rows described by its values of the keys, other than the chain
    length, that differ among the group's settings; "" where none differ."""
    hashes = [row.setting_hash for row in cells]
    if configs is not None and all(h is not None and h in configs for h in hashes):
        differing = differing_settings({h: configs[h] for h in hashes if h is not None})
        values = [differing[h] for h in hashes if h is not None]
    else:
        values = [dict(row.setting) for row in cells]
    return [describe_setting({k: v for k, v in each.items() if k != CHAIN_LENGTH_KEY}) for each in values]


def _chain_handles(rows: Sequence[CompareRow], caps: bool) -> dict[str, Any]:
    handles = {
        "solved (median over seeds)": Line2D(
            [], [], marker="o", linestyle="none", color=SOLVED_COLOUR, markerfacecolor=SOLVED_COLOUR
        ),
        "not solved within the cap (median >= cap)": Line2D(
            [], [], marker="o", linestyle="none", color=UNSOLVED_COLOUR, markerfacecolor="none"
        ),
    }
    if any(row.solved_from_start for row in rows):
        handles[FROM_START_LABEL] = Line2D([], [], marker="v", linestyle="none", color=FROM_START_COLOUR)
    if caps:
        handles["episode cap"] = Line2D([], [], color="grey", linestyle=":")
    return handles


def _chain_cell(ax: Any, cell: CompareRow) -> None:
    """One cell's median marker, and its solved-from-start seeds as a marker at the panel's foot
    with their count: they solved before exploring, so they are not evidence for the explorer."""
    n = cell.env_kwargs["n"]
    if cell.median_episodes_to_solve is not None:
        # The median is over the runs that finished or solved; stopped runs are not in it.
        censored = 2 * cell.unsolved_at_cap >= cell.runs - cell.stopped
        ax.plot(
            n,
            cell.median_episodes_to_solve,
            marker="o",
            linestyle="none",
            markersize=6,
            color=UNSOLVED_COLOUR if censored else SOLVED_COLOUR,
            markerfacecolor="none" if censored else SOLVED_COLOUR,
        )
    if cell.solved_from_start:
        # At the panel's foot, below any median a cell can have (a median is at least the solve
        # window): one triangle per seed, stacked, so neighbouring lengths' counts do not run
        # into each other as written counts did (97 lengths on one panel); more than
        # STACKED_SEEDS seeds get their count written beside a stack of that many.
        foot = blended_transform_factory(ax.transData, ax.transAxes)
        stacked = min(cell.solved_from_start, STACKED_SEEDS)
        heights = [0.02 + STACK_STEP * i for i in range(stacked)]
        ax.plot([n] * stacked, heights, marker="v", linestyle="none", markersize=4, color=FROM_START_COLOUR,
                transform=foot, clip_on=False)  # fmt: skip
        if cell.solved_from_start > STACKED_SEEDS:
            ax.annotate(f"{cell.solved_from_start}/{cell.runs}", (n, heights[-1]), xycoords=foot,
                        xytext=(4, 0), textcoords="offset points", ha="left", va="center", fontsize=7,
                        color=FROM_START_COLOUR)  # fmt: skip


def _pooled_note(cells: Sequence[CompareRow]) -> str:
    """ "pooled: 2 settings at N=10, 3 at N=20" for a panel's rows that pool settings; "" for none."""
    pooled = [(c.settings_pooled, c.env_kwargs["n"]) for c in cells if c.settings_pooled > 1]
    if not pooled:
        return ""
    parts = [
        f"{count} settings at N={n}" if i == 0 else f"{count} at N={n}" for i, (count, n) in enumerate(pooled)
    ]
    return "pooled: " + ", ".join(parts)


def chain_figure(
    rows: Sequence[CompareRow], configs: Mapping[str, Mapping[str, Any]] | None = None
) -> Figure | None:
    """Thesis Fig. 5.2: median training episodes until solved against chain length N, one panel per
    group and setting (chain_panels). A filled marker is a median reached by solving runs; a hollow
    one rests on runs that did not solve within the cap (at least half of them), so it is only a
    lower bound. An orange triangle at the panel's foot counts the seeds solved at their first
    evaluation window (CompareRow.solved_from_start). Each panel draws its own rows' caps."""
    panels = chain_panels(rows, configs)
    if not panels:
        return None
    chain = [row for cells in panels.values() for row in cells]
    handles = _chain_handles(chain, any(r.cap is not None for r in chain))
    titles = [panel_title(label, _pooled_note(cells)) for label, cells in panels.items()]
    with plt.rc_context(STYLE):
        fig, axes = _grid(
            len(panels), legend_labels=list(handles), title_lines=max(t.count("\n") + 1 for t in titles)
        )
        for ax, title, cells in zip(axes, titles, panels.values(), strict=True):
            cells = sorted(cells, key=lambda r: r.env_kwargs["n"])
            for cell in cells:
                _chain_cell(ax, cell)
            caps = sorted({c.cap for c in cells if c.cap is not None})
            for cap in caps:
                ax.axhline(cap, color="grey", linestyle=":", linewidth=1)
            ax.set_title(title)
            lengths = sorted({c.env_kwargs["n"] for c in cells})
            if len(lengths) <= 8:
                ax.set_xticks(lengths)  # the lengths run, not fractions of one (a single N: 9.6 .. 10.4)
            else:
                ax.xaxis.set_major_locator(MaxNLocator(integer=True))
            ax.set_xlabel("chain length N")
            ax.set_ylabel("episodes to solve (median)")
            if caps:
                ax.set_ylim(0, max(caps) * 1.08)
        fig.suptitle("Chain: median episodes until solved")
        _legend(fig, handles)
    return fig
