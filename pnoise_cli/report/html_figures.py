"""The HTML report's figures: the learning curves, noise, success and loss panels of the
selected runs and the chain's figure, each inlined as base64 PNG and written next to the report
as PNG and SVG files."""

from __future__ import annotations

import base64
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

from sqlalchemy.orm import Session

from pnoise_cli.report import chain_figure, figures
from pnoise_cli.report.aggregate_format import by_header
from pnoise_cli.report.compare.model import (
    CompareFilters,
)
from pnoise_cli.report.curve_runs import group_label, selected_runs
from pnoise_cli.report.curves import Panel, binned_panels, loss_panels, noise_panels, success_panels
from pnoise_cli.report.html_markup import esc
from pnoise_cli.report.settings import configs_of


@dataclass(frozen=True)
class FigureFile:
    """A figure written by the report: its stem (``<stem>.png`` / ``.svg`` in out_dir) and caption."""

    name: str
    title: str
    caption: str
    png: bytes


def figure_html(fig: FigureFile) -> str:
    data = base64.b64encode(fig.png).decode("ascii")
    return (
        f'<figure id="fig-{esc(fig.name)}"><img class="figure" alt="{esc(fig.title)}" '
        f'src="data:image/png;base64,{data}">'
        f'<figcaption>{esc(fig.caption)} Files: <a href="{quote(fig.name)}.png">PNG</a>, '
        f'<a href="{quote(fig.name)}.svg">SVG</a>.</figcaption></figure>'
    )


#: What every curve figure's caption says about its bins and its strips (see report.curves).
CURVE_NOTE = (
    "The strip under each panel counts the runs each bin holds, per curve: a stretch drawn from fewer "
    "runs than its group has shows there."
)


CARRY_NOTE = (
    " A run that solved and stopped is carried forward at its final value to the end of the panel "
    "(dotted in the strip: how many are); a run that stopped unsolved ends its line."
)


#: The losses' names in a figure title.
LOSS_NAMES = {
    "loss": "TD loss",
    "critic_loss": "critic loss",
    "actor_loss": "actor loss (-Q of the policy's action)",
    "policy_loss": "policy-head loss (cross-entropy)",
}


def _settings_note(panels: Sequence[Panel], pool: bool) -> str:
    """What a figure's legend says about settings: split curves, or pooled ones."""
    bands = [b for p in panels for b in p.bands]
    if any(b.settings_pooled > 1 for b in bands):
        return (
            ' Curves labelled "pooled: N settings" merge the runs of N settings of one group (--pool); '
            "their median mixes those settings."
        )
    if not pool and any(b.label != group_label(b.group) for b in bands):
        return (
            " A group whose runs have different settings is drawn as one curve per setting, labelled "
            "with the keys that differ."
        )
    return ""


def figure_files(
    session: Session,
    filters: CompareFilters,
    by: Sequence[str],
    rows: Sequence[Any],
    out_dir: Path,
    bins: int,
    pool: bool = False,
) -> list[FigureFile]:
    runs = selected_runs(session, filters, by, pool=pool)
    train = binned_panels(session, runs, filters, "episodes", "train", bins=bins)
    evals = binned_panels(session, runs, filters, "episodes", "eval", bins=bins)
    sigma = noise_panels(session, runs, filters, "sigma", bins=bins)
    distance = noise_panels(session, runs, filters, "distance", bins=bins)
    delta = noise_panels(session, runs, filters, "delta", bins=bins)
    success = success_panels(session, runs, filters, bins=bins)  # [] without a sparse or Fetch env
    losses = loss_panels(session, runs, filters, bins=bins)
    # The success and loss groups come last, so they do not shift the colours of the other figures.
    labels = [
        b.colour_key()
        for panels in (train, evals, sigma, distance, success, *losses.values())
        for p in panels
        for b in p.bands
    ]
    palette = figures.colours(labels)
    legend = by_header(by)
    what = (
        "Median over seeds (line) and interquartile range (shaded), returns averaged per run within each "
        f"bin. {CURVE_NOTE}{CARRY_NOTE}"
    )
    made = [
        (
            "learning_curves_train",
            "Training returns (exploration on)",
            f"Training episode returns with exploration noise on, against env steps. {what}"
            + _settings_note(train, pool),
            figures.curve_figure(train, "Training returns (exploration on)", "return", palette, legend),
        ),
        (
            "learning_curves_eval",
            "Evaluation returns (noise off)",
            f"Evaluation episode returns with exploration off, against env steps. {what}"
            + _settings_note(evals, pool),
            figures.curve_figure(evals, "Evaluation returns (noise off)", "return", palette, legend),
        ),
        (
            "success_rate_eval",
            "Evaluation success rate (noise off)",
            "Success rate of the noise-free evaluation blocks of training (exploration off) against env "
            "steps, for the sparse-reward and Fetch envs: the fraction of a block's episodes that succeeded. "
            'Fetch: info["is_success"] at the episode\'s final step; sparse: the sparse goal was reached. '
            "Evaluations of a later `pnoise eval` are not included. Median over seeds (line) and "
            "interquartile range (shaded), block success rates averaged per run within each bin. "
            f"{CURVE_NOTE}{CARRY_NOTE}" + _settings_note(success, pool),
            figures.curve_figure(
                success, "Evaluation success rate (noise off)", "success rate", palette, legend, (0.0, 1.0)
            ),
        ),
        _chain_figure(session, rows),
        (
            "parameter_noise",
            "Parameter noise",
            "Perturbation scale sigma and measured policy distance of the parameter-noise runs, against env "
            "steps; median over seeds with interquartile range. Dashed: the target distance delta that "
            f"sigma adapts towards (eq. 4.7), where the runs stored it. {CURVE_NOTE} A stopped run's "
            "sigma ends with it." + _settings_note([*sigma, *distance], pool),
            figures.noise_figure(sigma, distance, palette, legend, delta),
        ),
        *(_loss_figure(key, panels, palette, legend, pool) for key, panels in losses.items()),
    ]
    return [
        FigureFile(name, title, caption, figures.save(fig, out_dir, name))
        for name, title, caption, fig in made
        if fig is not None
    ]


def _chain_figure(session: Session, rows: Sequence[Any]) -> tuple[str, str, str, Any]:
    """The chain figure and its caption; the configs of its rows' settings tell its panels apart."""
    hashes = [r.setting_hash for r in rows if r.env_id == "Chain-v0" and r.setting_hash is not None]
    fig = chain_figure.chain_figure(rows, configs_of(session, hashes) if hashes else {})
    return (
        "chain_episodes_to_solve",
        "Chain: episodes to solve",
        "Median training episodes until solved against chain length N (thesis Fig. 5.2). Filled: solved; "
        "hollow: at least half the seeds did not solve within the cap, so the median is a lower bound. "
        "Orange triangle at a panel's foot: seeds (of the cell's) solved at their first evaluation window, "
        "before any exploring; they are in the median. One panel per group and setting; dotted: the "
        "panel's episode caps.",
        fig,
    )


def _loss_figure(
    key: str, panels: Sequence[Panel], palette: dict[str, Any], legend: str, pool: bool
) -> tuple[str, str, str, Any]:
    """One loss key's figure: a panel per env whose runs logged it."""
    title = f"Training loss: {LOSS_NAMES.get(key, key)}"
    caption = (
        f"The agents' stored {key!r} (the metrics table: the last update's loss, every "
        "protocol.metrics_every_steps env steps) against env steps; median over seeds (line) and "
        f"interquartile range (shaded), averaged per run within each bin; a log axis where every value "
        f"is positive. {CURVE_NOTE} A stopped run's loss ends with it." + _settings_note(panels, pool)
    )
    return (
        f"loss_{key}",
        title,
        caption,
        figures.curve_figure(panels, title, key, palette, legend, log_scale=True),
    )
