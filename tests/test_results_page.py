"""docs/results/README.md is generated from the committed bundles (pnoise_cli.experiments.
results_page): regenerating it from docs/results/data/ gives the committed page byte for byte,
so a bundle committed without its page (or a page edited by hand) fails here."""

from __future__ import annotations

from pathlib import Path

from pnoise_cli.experiments.results_page import bundles_in, generate

RESULTS = Path(__file__).parents[1] / "docs" / "results"


def test_the_committed_page_is_what_the_bundles_give() -> None:
    committed = (RESULTS / "README.md").read_text()
    assert generate(RESULTS) == committed, (
        "docs/results/README.md differs from what its bundles give: run `pnoise claims --page docs/results`"
    )


def test_every_bundle_is_named_on_the_page() -> None:
    page = (RESULTS / "README.md").read_text()
    for folder in bundles_in(RESULTS):
        assert f"`data/{folder.name}/`" in page
