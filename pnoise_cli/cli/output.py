"""Printing tables so that no value is ever cut.

On a terminal wide enough for every word of a table, a rich Table is drawn with its columns
wrapping long values at spaces (rich's default would end them with "…"). Anywhere else (a pipe, a
file, a test's CliRunner, or a terminal so narrow that an id or a number would be split) the same
tables are written as plain rows, one line per row with the cells separated by tabs, so that
`pnoise list | grep`, `pnoise compare | cut -f1` and `> file` see every id and number whole, at
any width. Light at import time, like the command modules."""

from __future__ import annotations

from collections.abc import Iterator

from rich.cells import cell_len
from rich.console import Console, Group, RenderableType
from rich.measure import Measurement
from rich.table import Table
from rich.text import Text

from pnoise_cli.cli.app import stdout


def show(renderable: RenderableType, console: Console = stdout) -> None:
    """Print ``renderable`` (a Table, Text, str or a Group of them) on ``console``: each table
    drawn on a terminal where it fits (see fit_columns), as plain lines elsewhere. A str is
    printed as it is, never read as markup."""
    if isinstance(renderable, Group):
        for index, part in enumerate(renderable.renderables):
            if index and isinstance(part, Table) and not console.is_terminal:
                console.file.write("\n")  # tables apart, as drawn titles set them apart
            show(part, console)
        return
    if console.is_terminal and (not isinstance(renderable, Table) or fit_columns(console, renderable)):
        console.print(renderable, markup=False, highlight=False)
        return
    # Straight to the file: rich would expand the tabs into spaces.
    file = console.file
    for line in plain_lines(renderable):
        file.write(line + "\n")
    file.flush()


UNLIMITED = 1_000_000


def fit_columns(console: Console, table: Table) -> bool:
    """Size the columns of ``table`` (in place) so that each value wraps at spaces only: each
    column gets its longest word, and the rest of the console's width in proportion to how much
    more its longest line needs. False when even the words and borders do not fit. (Rich's own
    narrowing would split words, ids and numbers included; its default cuts them with "…".)"""
    words = [max(longest_word(c) for c in (column.header, *column.cells)) for column in table.columns]
    lines = [max(longest_line(c) for c in (column.header, *column.cells)) for column in table.columns]
    # Borders and padding: the table's natural width less its columns' natural content widths.
    natural = Measurement.get(console, console.options.update(width=UNLIMITED, max_width=UNLIMITED), table)
    overhead = natural.maximum - sum(lines)
    room = console.width - overhead - sum(words)
    if room < 0:
        return False
    wanted = [line - word for word, line in zip(words, lines, strict=True)]
    total = sum(wanted)
    for column, word, want in zip(table.columns, words, wanted, strict=True):
        extra = want if total <= room else want * room // total
        column.width, column.no_wrap, column.overflow = word + extra, False, "fold"
    return True


def longest_word(cell: RenderableType) -> int:
    return max((cell_len(word) for word in plain_text(cell).split()), default=0)


def longest_line(cell: RenderableType) -> int:
    return max((cell_len(line) for line in plain_text(cell).splitlines()), default=0)


def plain_lines(renderable: RenderableType) -> Iterator[str]:
    """The lines of ``renderable`` without box drawing: for a table its title, a header row and
    one row per line, cells separated by tabs; tables of a Group separated by a blank line."""
    if isinstance(renderable, Group):
        for index, part in enumerate(renderable.renderables):
            if index and isinstance(part, Table):
                yield ""
            yield from plain_lines(part)
    elif isinstance(renderable, Table):
        yield from table_lines(renderable)
    else:
        yield from plain_text(renderable).splitlines()


def table_lines(table: Table) -> Iterator[str]:
    if table.title is not None:
        yield plain_text(table.title)
    columns = table.columns
    if table.show_header:
        yield "\t".join(cell_text(column.header) for column in columns)
    cells = [list(column.cells) for column in columns]
    for index in range(table.row_count):
        yield "\t".join(cell_text(column[index]) if index < len(column) else "" for column in cells)


def cell_text(cell: RenderableType) -> str:
    """A cell on one line: its tabs and line breaks become spaces, so a row stays one line."""
    return " ".join(plain_text(cell).replace("\t", " ").splitlines())


def plain_text(value: RenderableType) -> str:
    """The text of a Text or str (a str is taken literally, as pnoise never writes markup into
    cells); another renderable by its str()."""
    if isinstance(value, Text):
        return value.plain
    return value if isinstance(value, str) else str(value)
