"""The report's curves read what the runs did (issue 28, "Curves"): a run that solved and stopped
is carried forward, one that stopped unsolved ends, every panel counts the runs of each bin,
series of few points are drawn, losses have figures, runs of different settings are not pooled
unless asked, and the chain figure marks the seeds solved at their first evaluation window.
Real SQLite files; runs and episodes inserted by hand (tests/helpers.py)."""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import insert
from sqlalchemy.orm import Session

from pnoise_cli.report import chain_figure, figures
from pnoise_cli.report.compare.model import CompareFilters, CompareRow
from pnoise_cli.report.curve_runs import selected_runs
from pnoise_cli.report.curves import Band, Panel, binned_panels, loss_panels, success_panels
from pnoise_cli.report.html import write_report
from pnoise_cli.report.stats import summarize
from storage.db import Database, open_database
from storage.models import Episode, Metric, Run
from tests import helpers

OPTIMAL = 10.0  # a solved chain run's return in these tests
TRYING = 0.5  # an unsolved one's


@pytest.fixture
def database(tmp_path: Path) -> Iterator[Database]:
    db = open_database(str(tmp_path / "x.db"))
    yield db
    db.close()


def chain_run(
    session: Session, *, last_step: int, solved: bool, value: float, every: int = 100, **fields: Any
) -> Run:
    """A chain run whose training episodes (and an evaluation rollout after each) end every
    ``every`` env steps up to ``last_step``, each with return ``value``; ``solved``: it solved at
    its last episode and stopped there."""
    episodes = last_step // every
    run = helpers.add_run(
        session,
        total_steps=last_step,
        train_episodes=episodes,
        solved=solved,
        episodes_to_solve=episodes if solved else None,
        **fields,
    )
    rows = [
        {"run_id": run.id, "phase": phase, "index": i, "global_step": (i + 1) * every, "return_": value,
         "length": every, "solved": solved}
        for i in range(episodes) for phase in ("train", "eval")
    ]  # fmt: skip
    session.execute(insert(Episode), rows)
    return run


def panels_of(session: Session, phase: str, bins: int, **selection: Any) -> list[Panel]:
    filters = CompareFilters(**selection)
    return binned_panels(session, selected_runs(session, filters), filters, "episodes", phase, bins=bins)


# -- carried forward, or ended ---------------------------------------------------------------------


@pytest.mark.parametrize("phase", ["train", "eval"])
def test_a_run_that_solved_and_stopped_counts_at_its_final_value(database: Database, phase: str) -> None:
    """One seed solved and stopped at step 2000, the other is unsolved to step 5000: after 2000 the
    median is not the unsolved seed alone (the fall "from 6 to 0" of the issue), but both, the
    solved one at its final value; the bin counts say 2 throughout, 1 of them carried."""
    with database.session() as session:
        chain_run(session, last_step=2000, solved=True, value=OPTIMAL)
        chain_run(session, last_step=5000, solved=False, value=TRYING)
        session.flush()
        (panel,) = panels_of(session, phase, bins=10)  # bins of ceil(5001 / 10) = 501 steps
    (band,) = panel.bands
    assert band.runs == 2
    # The solved run's steps 100..2000 fill bins 0..3 (bin 3 holds 1503..2003); bins 4..9 carry it.
    assert band.counts is not None and band.carried is not None
    assert band.counts.tolist() == [2] * 10
    assert band.carried.tolist() == [0] * 4 + [1] * 6
    assert band.median == pytest.approx([(OPTIMAL + TRYING) / 2] * 10)
    assert band.q75[-1] == pytest.approx(TRYING + 0.75 * (OPTIMAL - TRYING))


@pytest.mark.parametrize(
    ("status", "selection"),
    [("finished", {}), ("interrupted", {"status": ["finished", "interrupted"]})],
    ids=["budget", "interrupted"],
)
def test_a_run_that_stopped_unsolved_ends_its_line(
    database: Database, status: str, selection: dict[str, Any]
) -> None:
    """A run that stopped unsolved at step 2000 (its budget spent, or interrupted where the reading
    includes interrupted runs) contributes nothing after its last step, and the counts show it."""
    with database.session() as session:
        chain_run(session, last_step=2000, solved=False, value=OPTIMAL, status=status)
        chain_run(session, last_step=5000, solved=False, value=TRYING)
        session.flush()
        (panel,) = panels_of(session, "eval", bins=10, **selection)
    (band,) = panel.bands
    assert band.counts is not None and band.carried is not None
    assert band.counts.tolist() == [2] * 4 + [1] * 6
    assert band.carried.tolist() == [0] * 10
    assert band.median[4:] == pytest.approx([TRYING] * 6)


def test_a_solved_run_is_carried_only_where_a_curve_is_drawn(database: Database) -> None:
    """Carried values go into the bins where some run of the env measured a value, up to the end of
    the panel's range: a solved run does not make a curve of bins nobody measured (evaluation blocks
    sparser than the bins), and it reaches the last bin another run measured."""
    with database.session() as session:
        chain_run(session, last_step=1000, solved=True, value=OPTIMAL, every=500)
        chain_run(session, last_step=5000, solved=False, value=TRYING, every=1000)
        session.flush()
        (panel,) = panels_of(session, "eval", bins=10)  # blocks at 500, 1000 (solved), 1000..5000
    (band,) = panel.bands
    # Bins of 501 steps: measured in bins 0 (500), 1 (1000 both), 3 (2000), 5 (3000), 7 (4000), 9 (5000).
    assert band.steps.tolist() == pytest.approx([250.5, 751.5, 1753.5, 2755.5, 3757.5, 4759.5])
    assert band.counts is not None and band.counts.tolist() == [1, 2, 2, 2, 2, 2]
    assert band.carried is not None and band.carried.tolist() == [0, 0, 1, 1, 1, 1]


def test_solved_runs_are_not_carried_in_a_loss_or_sigma(database: Database) -> None:
    """A stopped run's loss or sigma no longer exists: those series end with every run."""
    with database.session() as session:
        for last, solved in ((2000, True), (5000, False)):
            run = chain_run(session, last_step=last, solved=solved, value=OPTIMAL)
            session.execute(
                insert(Metric),
                [
                    {"run_id": run.id, "step": s, "key": "loss", "value": 0.5}
                    for s in range(1000, last + 1, 1000)
                ],
            )
        session.flush()
        filters = CompareFilters()
        (panel,) = loss_panels(session, selected_runs(session, filters), filters, bins=5)["loss"]
    (band,) = panel.bands
    assert band.counts is not None and band.counts.tolist() == [2, 2, 1, 1, 1]  # bins of 1001 steps
    assert band.carried is not None and not band.carried.any()


# -- few points, counts on the figure -------------------------------------------------------------


def test_a_success_panel_of_one_evaluation_block_is_drawn(database: Database, tmp_path: Path) -> None:
    """The FetchReach repro: a run with a single evaluation block. A line through one point draws
    nothing; the point gets a marker and its IQR a bar, so the panel is not empty. The strip says
    the group has a second run, without a block yet."""
    with database.session() as session:
        run = helpers.add_run(session, env_id="FetchReach-v4", n=None, family="fetch", agent="her",
                              total_steps=1000)  # fmt: skip
        session.execute(
            insert(Episode),
            [{"run_id": run.id, "phase": "eval", "index": i, "global_step": 1000, "return_": -1.0,
              "length": 50, "solved": i < 3} for i in range(10)],
        )  # fmt: skip
        # A second run of the group with no evaluation block yet: no value, but not unsaid.
        helpers.add_run(session, env_id="FetchReach-v4", n=None, family="fetch", agent="her", total_steps=500)
        session.flush()
        filters = CompareFilters()
        (panel,) = success_panels(session, selected_runs(session, filters), filters)
    (band,) = panel.bands
    assert band.median == pytest.approx([0.3])
    assert (band.runs, band.group_runs) == (1, 2)
    fig = figures.curve_figure([panel], "t", "success rate", figures.colours([band.label]), "g")
    assert fig is not None
    dashed = [line for line in fig.axes[1].get_lines() if line.get_linestyle() == "--"]
    assert [np.asarray(line.get_ydata()).tolist() for line in dashed] == [[2, 2]]  # the group's 2 runs
    assert figures.GROUP_LABEL in [t.get_text() for t in fig.legends[0].get_texts()]
    (line,) = fig.axes[0].get_lines()
    assert line.get_marker() == "o" and np.asarray(line.get_xdata()).tolist() == band.steps.tolist()
    assert fig.axes[0].collections, "the single point's IQR bar"
    figures.save(fig, tmp_path, "one_block")
    assert (tmp_path / "one_block.png").stat().st_size > 0


def test_every_curve_panel_shows_its_runs_per_bin() -> None:
    """Each panel has a strip under it with one step line per band of its runs per bin (dotted: the
    carried ones), in the band's colour; the legend names both."""
    steps = np.arange(20.0)
    counts = np.array([3] * 10 + [2] * 10)
    carried = np.array([0] * 15 + [1] * 5)
    solved = Band("dqn / param", ("dqn", "param"), steps, steps, steps, steps, 3, counts, carried)
    other = Band("dqn / eps-greedy", ("dqn", "eps-greedy"), steps, steps, steps, steps, 3)
    palette = figures.colours([solved.label, other.label])
    fig = figures.curve_figure([Panel("Chain-v0(n=10)", [solved, other])], "t", "return", palette, "g")
    assert fig is not None
    _, strip = fig.axes
    assert strip.get_ylabel() == "runs" and strip.get_xlabel() == "env steps"
    lines = strip.get_lines()
    assert [line.get_linestyle() for line in lines] == ["-", ":", "-"]
    ydata = [np.asarray(line.get_ydata()) for line in lines]
    assert ydata[0].tolist() == counts.tolist() and ydata[1].tolist() == carried.tolist()
    assert ydata[2].tolist() == [3] * 20  # a band without counts: all its runs in every bin
    assert lines[0].get_color() == lines[1].get_color() != lines[2].get_color()
    # Equal counts (3 at the start) are drawn apart on the page, so neither hides the other.
    heights = [line.get_transform().transform((0.0, 3.0))[1] for line in lines]
    assert heights[0] == heights[1] and abs(heights[0] - heights[2]) >= 1.0
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    assert texts[-2:] == [figures.COUNTS_LABEL, figures.CARRIED_LABEL]
    figures.plt.close(fig)


# -- losses ---------------------------------------------------------------------------------------


def test_loss_curves_median_and_iqr_per_key(database: Database, tmp_path: Path) -> None:
    """The agents' stored losses: one figure per key (DQN's "loss", DDPG's "critic_loss" and
    "actor_loss"), one panel per env whose runs logged it, median and IQR over runs."""
    with database.session() as session:
        for value in (1.0, 2.0, 4.0):
            run = chain_run(session, last_step=3000, solved=False, value=TRYING)
            session.execute(
                insert(Metric),
                [{"run_id": run.id, "step": s, "key": "loss", "value": value * s / 1000}
                 for s in (1000, 2000, 3000)],
            )  # fmt: skip
        ddpg = helpers.add_run(session, env_id="HalfCheetah-v5", n=None, family="dense", agent="ddpg",
                               total_steps=3000)  # fmt: skip
        session.execute(
            insert(Metric),
            [{"run_id": ddpg.id, "step": s, "key": key, "value": v}
             for s in (1000, 2000, 3000) for key, v in (("critic_loss", 0.1), ("actor_loss", -3.0))],
        )  # fmt: skip
        session.flush()
        filters = CompareFilters()
        losses = loss_panels(session, selected_runs(session, filters), filters, bins=3)
        path = write_report(session, database.data_dir, tmp_path / "report", filters)
    assert list(losses) == ["loss", "critic_loss", "actor_loss"]
    (chain,) = losses["loss"]
    (band,) = chain.bands
    assert chain.env_key == "Chain-v0(n=10)" and band.runs == 3
    assert band.median == pytest.approx([2.0, 4.0, 6.0])
    assert band.q25 == pytest.approx([1.5, 3.0, 4.5]) and band.q75 == pytest.approx([3.0, 6.0, 9.0])
    assert [p.env_key for p in losses["critic_loss"]] == ["HalfCheetah-v5"]
    text = path.read_text()
    names = re.findall(r'<figure id="fig-([^"]+)">', text)
    assert names[-3:] == ["loss_loss", "loss_critic_loss", "loss_actor_loss"]
    for name in names[-3:]:
        assert (tmp_path / "report" / f"{name}.png").read_bytes().startswith(b"\x89PNG")
    assert "Training loss: TD loss" in text and "a log axis where every value is positive" in text
    # Positive losses on a log axis; the actor's -Q is negative, so its axis stays linear.
    palette = figures.colours(["dqn / param", "ddpg / param"])
    for key, scale in (("loss", "log"), ("critic_loss", "log"), ("actor_loss", "linear")):
        fig = figures.curve_figure(losses[key], key, key, palette, "g", log_scale=True)
        assert fig is not None and fig.axes[0].get_yscale() == scale
        figures.plt.close(fig)


# -- settings: split unless pooled ----------------------------------------------------------------


def two_settings(session: Session) -> None:
    """The issue's repro: a 5-episode test run and two 2000-episode runs of dqn + param on the
    chain n = 10, all stored with their protocol.episodes."""
    for cap, value in ((5, OPTIMAL), (2000, TRYING), (2000, TRYING)):
        chain_run(session, last_step=500 if cap == 5 else 5000, solved=False, value=value,
                  config={"protocol": {"episodes": cap}})  # fmt: skip
    session.flush()


def test_runs_of_different_settings_are_separate_curves(database: Database) -> None:
    with database.session() as session:
        two_settings(session)
        (panel,) = panels_of(session, "eval", bins=10)
        filters = CompareFilters()
        (pooled,) = binned_panels(
            session, selected_runs(session, filters, pool=True), filters, "episodes", "eval", bins=10
        )
        by_hash = binned_panels(
            session,
            selected_runs(session, filters, ["agent", "explorer", "setting_hash"], pool=True),
            filters,
            "episodes",
            "eval",
            bins=10,
        )
    labels = [band.label for band in panel.bands]
    assert labels == ["dqn / param (protocol.episodes=2000)", "dqn / param (protocol.episodes=5)"]
    assert [band.runs for band in panel.bands] == [2, 1]
    assert all(band.setting_hash is not None and band.settings_pooled == 1 for band in panel.bands)
    # Pooled on purpose: one curve, and its label says what it merges.
    (band,) = pooled.bands
    assert (band.label, band.runs, band.settings_pooled, band.setting_hash) == (
        "dqn / param (pooled: 2 settings)", 3, 2, None
    )  # fmt: skip
    assert band.counts is not None and band.counts.tolist()[0] == 3
    # Grouped by the setting hash, the groups are the settings: two curves, nothing pooled.
    assert [b.runs for b in by_hash[0].bands] == [2, 1] or [b.runs for b in by_hash[0].bands] == [1, 2]
    assert all(b.settings_pooled == 1 for b in by_hash[0].bands)


def test_report_pool_option_says_it_pools(database: Database, tmp_path: Path) -> None:
    """`pnoise report --pool`: one curve per group, its legend and caption say "pooled: 2
    settings"; without it, a curve per setting named by the key that differs."""
    from typer.testing import CliRunner

    from pnoise_cli.cli.app import app

    with database.session() as session:
        two_settings(session)
        session.commit()
    runner = CliRunner()
    split = runner.invoke(app, ["report", "--db", database.url, "--out", str(tmp_path / "split")])
    assert split.exit_code == 0, split.output
    pooled = runner.invoke(app, ["report", "--db", database.url, "--out", str(tmp_path / "pooled"), "--pool"])
    assert pooled.exit_code == 0, pooled.output
    svg = (tmp_path / "split" / "learning_curves_eval.svg").read_text()
    assert "dqn / param (protocol.episodes=5)" in svg and "dqn / param (protocol.episodes=2000)" in svg
    assert "labelled with the keys that differ" in (tmp_path / "split" / "report.html").read_text()
    svg = (tmp_path / "pooled" / "learning_curves_eval.svg").read_text()
    assert "dqn / param (pooled: 2 settings)" in svg and "protocol.episodes=5" not in svg
    text = (tmp_path / "pooled" / "report.html").read_text()
    assert "pooled: N settings" in text and "settings of one group pooled (--pool)" in text


# -- the chain figure -----------------------------------------------------------------------------


def chain_row(
    n: int,
    cap: int,
    *,
    setting_hash: str | None,
    solved: int = 3,
    from_start: int = 0,
    runs: int = 3,
    explorer: str = "param",
    **fields: Any,
) -> CompareRow:
    """A compare row of dqn / ``explorer`` on the chain of length ``n`` (``runs`` runs, ``solved``
    of them)."""
    return CompareRow(
        env_family="chain", env_id="Chain-v0", env_kwargs={"n": n}, env_key=f"Chain-v0(n={n})",
        agent="dqn", explorer=explorer, runs=runs, final_return=summarize([1.0]), solved_runs=solved,
        median_episodes_to_solve=min(cap, 100 + 10 * n), unsolved_at_cap=runs - solved, cap=cap,
        median_solved_train_episodes=None, group=(("agent", "dqn"), ("explorer", explorer)),
        solved_from_start=from_start, setting_hash=setting_hash, **fields,
    )  # fmt: skip


def markers(ax: Any, marker: str) -> list[Any]:
    return [line for line in ax.get_lines() if line.get_marker() == marker]


def test_the_chain_figure_marks_seeds_solved_from_the_start() -> None:
    """A seed solved at its first evaluation window (the initial network already optimal) is
    "solved at 100" in the median; the figure marks the cell with one triangle per such seed,
    stacked (a written count per length ran into its neighbours' on 97 lengths), and writes the
    count only beside a cell of more than STACKED_SEEDS."""
    many = chain_row(30, 2000, setting_hash="c", from_start=7, runs=10)
    rows = [chain_row(10, 2000, setting_hash="a", from_start=2), chain_row(20, 2000, setting_hash="b"), many]
    fig = chain_figure.chain_figure(rows)
    assert fig is not None
    (ax,) = fig.axes
    two, seven = markers(ax, "v")
    assert list(two.get_xdata()) == [10, 10] and two.get_color() == figures.FROM_START_COLOUR
    assert len(set(two.get_ydata())) == 2  # stacked, not drawn over each other
    assert list(seven.get_xdata()) == [30] * chain_figure.STACKED_SEEDS
    assert [t.get_text() for t in ax.texts] == ["7/10"]
    assert len(markers(ax, "o")) == 3  # every median still drawn
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert chain_figure.FROM_START_LABEL in legend
    figures.plt.close(fig)
    plain = chain_figure.chain_figure([chain_row(10, 2000, setting_hash="a")])
    assert plain is not None and not markers(plain.axes[0], "v")
    assert chain_figure.FROM_START_LABEL not in [t.get_text() for t in plain.legends[0].get_texts()]
    figures.plt.close(plain)


def test_chain_panels_go_setting_by_setting_under_titles_that_fit() -> None:
    """Two groups at two settings: the panels are the first setting's groups, then the second's
    (a row of the figure per setting, as an experiment's two --scale runs), each titled with its
    group over its settings, wrapped at TITLE_CHARS so it does not run into the next panel."""
    settings = {"a": (100, 5), "b": (2000, 100)}
    configs = {
        f"{h}{n}": {
            "env": {"id": "Chain-v0", "kwargs": {"n": n}},
            "protocol": {"episodes": e, "solve_window": w},
        }
        for h, (e, w) in settings.items()
        for n in (10, 20)
    }
    rows = [
        chain_row(n, settings[h][0], setting_hash=f"{h}{n}", explorer=explorer)
        for explorer in ("eps-greedy", "param")
        for h in ("b", "a")
        for n in (10, 20)
    ]  # fmt: skip
    panels = list(chain_figure.chain_panels(rows, configs))
    assert panels == [
        "dqn / eps-greedy (protocol.episodes=2000, protocol.solve_window=100)",
        "dqn / param (protocol.episodes=2000, protocol.solve_window=100)",
        "dqn / eps-greedy (protocol.episodes=100, protocol.solve_window=5)",
        "dqn / param (protocol.episodes=100, protocol.solve_window=5)",
    ]
    fig = chain_figure.chain_figure(rows, configs)
    assert fig is not None
    titles = [ax.get_title() for ax in fig.axes]
    assert titles[0] == "dqn / eps-greedy\n(protocol.episodes=2000,\nprotocol.solve_window=100)"
    assert all(len(line) <= chain_figure.TITLE_CHARS for title in titles for line in title.split("\n"))
    figures.plt.close(fig)


def test_the_chain_figure_draws_settings_apart_each_under_its_own_cap() -> None:
    """The repro: a 5-episode run and 2000-episode runs of one group at N = 10 were one panel under
    two caps. Now each setting is a panel under its own cap, titled with the key that differs; the
    chain length (the x axis) never splits, so N = 20 of the 2000-episode setting joins its panel."""
    configs = {
        h: {"env": {"id": "Chain-v0", "kwargs": {"n": n}}, "protocol": {"episodes": cap}}
        for h, n, cap in (("a", 10, 5), ("b", 10, 2000), ("c", 20, 2000))
    }
    rows = [
        chain_row(10, 5, setting_hash="a", solved=0, setting=(("protocol.episodes", 5),)),
        chain_row(10, 2000, setting_hash="b", setting=(("protocol.episodes", 2000),)),
        chain_row(20, 2000, setting_hash="c"),
    ]
    panels = chain_figure.chain_panels(rows, configs)
    assert {label: [r.env_kwargs["n"] for r in cells] for label, cells in panels.items()} == {
        "dqn / param (protocol.episodes=5)": [10],
        "dqn / param (protocol.episodes=2000)": [10, 20],
    }
    fig = chain_figure.chain_figure(rows, configs)
    assert fig is not None
    for ax, cap in zip(fig.axes, (5, 2000), strict=True):
        caps = [line for line in ax.get_lines() if line.get_linestyle() == ":"]
        assert [np.asarray(line.get_ydata())[0] for line in caps] == [cap]
    figures.plt.close(fig)
    # Without the configs, each row's own differing keys (within its env) decide.
    assert list(chain_figure.chain_panels(rows)) == [
        "dqn / param (protocol.episodes=5)", "dqn / param (protocol.episodes=2000)", "dqn / param"
    ]  # fmt: skip


def test_a_pooled_chain_panel_says_so() -> None:
    rows = [chain_row(10, 2000, setting_hash=None, settings_pooled=2), chain_row(20, 2000, setting_hash="c")]
    fig = chain_figure.chain_figure(rows)
    assert fig is not None
    assert fig.axes[0].get_title() == "dqn / param\npooled: 2 settings at N=10"
    figures.plt.close(fig)


def test_one_setting_keeps_its_label_and_colour_on_every_env(database: Database) -> None:
    """The keys that name a split are found across the group's envs of one family (the chain
    length left out), so the 2000-episode setting is "protocol.episodes=2000" on N = 20 too, where
    it is the only one, and keeps one colour; a pooled curve takes its group's colour."""
    with database.session() as session:
        two_settings(session)
        chain_run(
            session, last_step=5000, solved=False, value=TRYING, n=20, config={"protocol": {"episodes": 2000}}
        )
        session.flush()
        split = panels_of(session, "eval", bins=10)
        filters = CompareFilters()
        pooled = binned_panels(
            session, selected_runs(session, filters, pool=True), filters, "episodes", "eval", bins=10
        )
    assert [[b.label for b in p.bands] for p in split] == [
        ["dqn / param (protocol.episodes=2000)", "dqn / param (protocol.episodes=5)"],
        ["dqn / param (protocol.episodes=2000)"],
    ]
    assert [[(b.label, b.colour_key()) for b in p.bands] for p in pooled] == [
        [("dqn / param (pooled: 2 settings)", "dqn / param")],
        [("dqn / param", "dqn / param")],
    ]
