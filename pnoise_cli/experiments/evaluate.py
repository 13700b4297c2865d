"""Every claim of the chosen experiments checked against a database, at every scale it has runs of.

A claim is checked once per scale at which its experiment has finished runs (largest first), so
a verdict at scale 0.05 never stands in for one at scale 1; with no run at any scale it is
listed as "not run", with the command that would run it (or the claim's own reason, e.g. that
it needs a GPU)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

from sqlalchemy.orm import Session

from pnoise_cli.experiments.claims import Claim, Finding
from pnoise_cli.experiments.runs import ExperimentRuns
from pnoise_cli.experiments.selection import experiment_runs
from pnoise_cli.experiments.spec import Experiment


@dataclass(frozen=True)
class ClaimResult:
    """One claim's finding at one scale (``scale`` None: not run at any)."""

    experiment: Experiment
    claim: Claim
    scale: float | None
    finding: Finding
    notes: tuple[str, ...] = ()  # what the experiment's reading left out at this scale


def scales_of(session: Session, experiment: Experiment, scale: float | None = None) -> list[ExperimentRuns]:
    """The experiment's runs at ``scale``, or at every scale with finished runs (largest first)."""
    if scale is not None:
        return [experiment_runs(session, experiment, scale)]
    largest = experiment_runs(session, experiment)
    if largest.scale is None:
        return [largest]
    others = [experiment_runs(session, experiment, s) for s in sorted(largest.other_scales, reverse=True)]
    return [largest, *others]


def evaluate(
    session: Session, experiments: Sequence[Experiment], scale: float | None = None
) -> list[ClaimResult]:
    """Every claim of ``experiments``, in order, at each scale (see the module docstring)."""
    results = []
    for experiment in experiments:
        for runs in scales_of(session, experiment, scale):
            notes = tuple(runs.notes())
            for claim in experiment.claims:
                finding = claim.check(runs)
                if finding.verdict == "not run" and finding.reason in ("", "not run at this scale"):
                    at = runs.scale if runs.scale is not None else 1.0
                    finding = replace(finding, reason=f"not run: {experiment.command(at)}")
                results.append(ClaimResult(experiment, claim, runs.scale, finding, notes))
    return results


@contextmanager
def session_of(source: str | Path | None, bundles: Sequence[Path] | None = None) -> Iterator[Session]:
    """A session over a database (``source``: a URL or an SQLite file, opened read-only), or, when
    ``bundles`` is given (even empty), over those bundle folders imported into a temporary SQLite
    file (claims are SQL queries, as compare's)."""
    import tempfile

    from storage.db import open_database

    if bundles is None:
        db = None if source is None else str(source)
        with open_database(db, create=False, read_only=True) as database, database.session() as session:
            yield session
        return
    from pnoise_cli.export.import_bundle import import_bundle, read_bundle

    with (
        tempfile.TemporaryDirectory(prefix="pnoise-claims-") as folder,
        open_database(str(Path(folder) / "bundles.db")) as database,
    ):
        for bundle in bundles:
            import_bundle(database, read_bundle(bundle))
        with database.session() as session:
            yield session
