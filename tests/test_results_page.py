"""docs/results/README.md is generated from the committed bundles (pnoise_cli.experiments.
results_page): regenerating it from docs/results/data/ gives the committed page byte for byte,
so a bundle committed without its page (or a page edited by hand) fails here."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq

from pnoise_cli.experiments.results_page import (
    README_END,
    README_START,
    bundles_in,
    cause_bundles_in,
    checked_claims,
    generate,
    readme_block,
)

ROOT = Path(__file__).parents[1]
RESULTS = ROOT / "docs" / "results"
REGENERATE = "run `pnoise claims --page docs/results --readme README.md`"


def test_the_committed_page_and_readme_summary_are_what_the_bundles_give() -> None:
    experiments, checked = checked_claims(RESULTS)
    committed = (RESULTS / "README.md").read_text()
    assert generate(RESULTS, (experiments, checked)) == committed, (
        f"docs/results/README.md is stale: {REGENERATE}"
    )
    readme = (ROOT / "README.md").read_text()
    block = readme[readme.index(README_START) : readme.index(README_END) + len(README_END)]
    assert block == readme_block(experiments, checked, "docs/results/README.md"), (
        f"README.md is stale: {REGENERATE}"
    )


def test_every_bundle_is_named_on_the_page() -> None:
    page = (RESULTS / "README.md").read_text()
    for folder in bundles_in(RESULTS):
        assert f"`data/{folder.name}/`" in page


def test_the_bundle_table_counts_each_bundles_runs_and_lists_the_cause_bundles() -> None:
    page = (RESULTS / "README.md").read_text()
    for folder in [*bundles_in(RESULTS), *cause_bundles_in(RESULTS)]:
        runs = len(pq.read_table(folder / "runs.parquet", columns=["id"]))
        name = folder.relative_to(RESULTS).as_posix()
        assert f"| `{name}/` |" in page
        row = next(line for line in page.splitlines() if line.startswith(f"| `{name}/` |"))
        assert row.split(" | ")[2] == str(runs), row
