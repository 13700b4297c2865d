"""The generated docs cannot drift from the code: docs/cli.md's option tables are what the Typer
app gives (pnoise_cli.cli.docs), the README's registry tables are `pnoise list --format
markdown`, and the README's command table names every command the app has."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path
from typing import Annotated

import pytest
import typer
from typer.testing import CliRunner

from pnoise_cli.cli import docs
from pnoise_cli.cli.app import app

ROOT = Path(__file__).parents[1]
REGENERATE = f"run `{docs.REGENERATE}`"
runner = CliRunner()


def test_docs_cli_md_is_what_the_app_gives() -> None:
    files = docs.generated(ROOT)
    now, fresh = files[docs.CLI_DOC]
    assert now == fresh, f"docs/cli.md is stale: {REGENERATE}"


def test_every_command_and_option_has_its_row_in_docs_cli_md() -> None:
    """Read from the app's own parameters, not through the renderer: each command's section
    names each of its options."""
    text = (ROOT / docs.CLI_DOC).read_text()
    group = docs.click_app()
    for name, command in group.commands.items():
        start = text.index(docs.start_marker(f"pnoise {name}"))
        section = text[start : text.index(docs.end_marker(f"pnoise {name}"), start)]
        for param in command.params:
            if type(param).__name__ == "TyperOption" and not param.hidden:
                assert (
                    f"| `{', '.join(sorted(param.opts, key=lambda o: (o.startswith('--'), o)))}" in section
                ), f"pnoise {name} {param.opts} is not in docs/cli.md: {REGENERATE}"


def test_the_readme_registry_is_pnoise_list_markdown() -> None:
    result = runner.invoke(app, ["list", "--format", "markdown"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    readme = (ROOT / "README.md").read_text()
    start = readme.index(docs.REGISTRY_START) + len(docs.REGISTRY_START)
    block = readme[start : readme.index(docs.REGISTRY_END)]
    assert block.strip() == result.stdout.strip(), f"README.md's registry is stale: {REGENERATE}"


def test_the_readme_command_table_names_every_command() -> None:
    readme = (ROOT / "README.md").read_text()
    table = readme[readme.index("## Commands") :]
    listed = set(re.findall(r"^\| \[`([\w-]+)`\]\(docs/cli\.md#pnoise-\1\)", table, re.MULTILINE))
    assert listed == set(docs.click_app().commands), "README.md's command table and the app's commands differ"


def test_the_check_runs_as_a_script() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "pnoise_cli.cli.docs", "--check"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr


def test_pnoise_list_markdown_has_every_name_and_refuses_a_bad_format() -> None:
    from pnoise_cli.registry import AGENTS, ENVS, EXPLORERS

    result = runner.invoke(app, ["list", "--format", "markdown"], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    rows = [line for line in result.stdout.splitlines() if line.startswith("| `")]
    firsts = [row.split(" | ")[0].removeprefix("| `").removesuffix("`") for row in rows]
    # agents, explorers, environments, then the combinations' agents again
    assert firsts == [*AGENTS, *EXPLORERS, *ENVS, *AGENTS]
    headings = [line for line in result.stdout.splitlines() if line.startswith("### ")]
    assert headings == [
        "### agents",
        "### explorers",
        "### environments",
        "### valid combinations (agent x explorer, per action kind)",
    ]
    bad = runner.invoke(app, ["list", "--format", "markdwn"])
    assert bad.exit_code == 2
    assert bad.stderr.strip().splitlines() == [
        "error: unknown --format 'markdwn'; did you mean 'markdown'? choose one of: table, markdown, json"
    ]


# -- the generator, on an app of its own ----------------------------------------------------------

toy = typer.Typer()


@toy.command()
def fit(
    run: Annotated[int, typer.Argument(metavar="RUN", help="The run.")],
    folders: Annotated[list[str] | None, typer.Argument(help="Folders.")] = None,
    rate: Annotated[float, typer.Option(help="Learning | rate, 2**-4 <tag>.")] = 0.5,
    tags: Annotated[list[str] | None, typer.Option("--tag", help="Tag; repeatable.")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Say less.")] = False,
    dry_run: Annotated[bool, typer.Option("--dry-run/--no-dry-run", help="Do nothing.")] = False,
    secret: Annotated[str, typer.Option(hidden=True)] = "x",
) -> None:
    """Fit a model.

    Paragraph two,
    over two lines."""


@toy.command()
def other() -> None:
    """Another command."""


def toy_docs() -> list[docs.CommandDoc]:
    return docs.command_docs(typer.main.get_command(toy))


def test_a_command_row_per_option_with_flags_value_and_default() -> None:
    fit_doc = next(d for d in toy_docs() if d.name == "pnoise fit")
    assert fit_doc.usage == "pnoise fit [OPTIONS] RUN [FOLDERS...]"
    assert fit_doc.help == "Fit a model.\n\nParagraph two, over two lines."
    assert fit_doc.rows == (
        ("RUN", "<int>", "", "The run. [required]"),
        ("[FOLDERS...]", "<str>", "", "Folders."),
        ("--rate", "<float>", "0.5", "Learning | rate, 2**-4 <tag>."),
        ("--tag", "<str> ...", "", "Tag; repeatable."),
        ("-q, --quiet", "", "", "Say less."),
        ("--dry-run / --no-dry-run", "", "no-dry-run", "Do nothing."),
    )
    block = docs.render_block(fit_doc)
    assert "| `--rate` | `<float>` | `0.5` | Learning \\| rate, 2\\*\\*-4 &lt;tag>. |" in block
    assert "secret" not in block


def test_refresh_fills_blocks_keeps_prose_appends_new_commands_and_refuses_gone_ones() -> None:
    text = (
        "# Toy\n\nIntro.\n\n## fit\n\n"
        + docs.start_marker("pnoise fit")
        + "\nold table\n"
        + docs.end_marker("pnoise fit")
        + "\n\nHand-written prose about fit.\n"
    )
    fresh = docs.refresh_cli_doc(text, toy_docs())
    assert "old table" not in fresh
    assert "Intro." in fresh and "Hand-written prose about fit." in fresh
    assert fresh.index("Hand-written prose") > fresh.index(docs.end_marker("pnoise fit"))
    assert "## `pnoise other`" in fresh and "Another command." in fresh  # appended: it had no block
    assert docs.refresh_cli_doc(fresh, toy_docs()) == fresh  # a second run changes nothing
    gone = fresh + "\n" + docs.start_marker("pnoise gone") + "\n" + docs.end_marker("pnoise gone") + "\n"
    with pytest.raises(docs.StaleDocs, match="pnoise gone, which the app does not have"):
        docs.refresh_cli_doc(gone, toy_docs())


def test_the_readme_quick_start_is_what_ci_runs() -> None:
    """The quick start's setup and test commands are the steps .ci/run takes on a fresh machine,
    so CI proves them: the venv, the CPU torch before the package, the test extra, pytest."""
    readme = (ROOT / "README.md").read_text()
    quick = readme[readme.index("## Quick start") : readme.index("\n## ", readme.index("## Quick start") + 1)]
    setup, tests = [line.strip() for line in quick.splitlines() if line.startswith("    ")]
    ci = (ROOT / ".ci" / "run").read_text()
    steps = setup.split(" && ")
    assert steps[:5] == [
        "python3 -m venv .venv",
        ". .venv/bin/activate",
        "pip install torch==2.13.0",
        'pip install -e ".[test]"',
        "pnoise train",
    ]
    assert "python3 -m venv .venv\n" in ci and ". .venv/bin/activate\n" in ci
    assert "python -m pip install --quiet torch==2.13.0\n" in ci
    assert 'python -m pip install --quiet -e ".[test]"\n' in ci
    assert ci.index("torch==2.13.0") < ci.index('-e ".[test]"')
    assert tests == ". .venv/bin/activate && python -m pytest -n 2 --dist loadgroup"
    assert "# The README's test command:\npython -m pytest -n 2 --dist loadgroup\n" in ci
