"""Parquet through pyarrow, the export extra: the bundle's Arrow schemas and its fixed writer
settings. pyarrow is imported when a bundle is written or read, never at CLI start; without it
the command says in one line which extra to install (``require_pyarrow``).

Why pyarrow (docs/api.md has the measurements): pandas reads Parquet through it (polars' own
reader would not give the API pandas DataFrames without pyarrow too), and it adds less to the
install than pyarrow and polars together would.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

from pnoise_cli.errors import UsageError
from pnoise_cli.export.tables import Column, RowDict, columns_of

if TYPE_CHECKING:
    import pyarrow as pa

#: The writer settings, fixed so that the same rows give the same bytes (docs/api.md, "Bundles").
COMPRESSION = "zstd"
COMPRESSION_LEVEL = 9
#: Rows per row group: row groups end at fixed row counts, never where a query's batch ended.
ROW_GROUP_ROWS = 65_536
PARQUET_FORMAT_VERSION = "2.6"
DATA_PAGE_VERSION = "1.0"
#: Dictionaries for text (names, JSON configs repeat), deltas for integers and times (ids, steps
#: and timestamps rise), floats plain: a dictionary of ids or timestamps, which never repeat,
#: made the chain's bundle 70 % larger (236 kB against 138 kB for 50 runs; polars: 170 kB).
DICTIONARY_KINDS = frozenset({"str", "json", "bool"})
ENCODINGS = {"int": "DELTA_BINARY_PACKED", "time": "DELTA_BINARY_PACKED", "float": "PLAIN"}


def require_pyarrow(command: str) -> ModuleType:
    """pyarrow, or the one-line error naming the extra that installs it."""
    try:
        import pyarrow
        import pyarrow.parquet  # the writer and reader live in this submodule
    except ImportError:
        # Quoted: zsh would read the brackets as a glob.
        raise UsageError(f"{command} needs the export extra: pip install 'pnoise[export]'") from None
    return pyarrow


def _arrow_type(column: Column) -> pa.DataType:
    import pyarrow as pa

    return {
        "int": pa.int64(),
        "float": pa.float64(),
        "bool": pa.bool_(),
        "str": pa.string(),
        "json": pa.string(),
        "time": pa.timestamp("us"),
    }[column.kind]


def schema_of(table: str) -> pa.Schema:
    """The Arrow schema of bundle table ``table``, without metadata (no writer's or pandas'
    metadata that could differ between two exports of the same rows)."""
    import pyarrow as pa

    return pa.schema([pa.field(c.name, _arrow_type(c), nullable=c.nullable) for c in columns_of(table)])


class TableWriter:
    """One bundle table written to a Parquet file in row groups of ROW_GROUP_ROWS rows."""

    def __init__(self, table: str, path: Path) -> None:
        import pyarrow.parquet as pq

        self.schema = schema_of(table)
        self.rows = 0
        self._names = self.schema.names
        self._pending: list[RowDict] = []
        columns = columns_of(table)
        self._writer = pq.ParquetWriter(
            str(path),
            self.schema,
            compression=COMPRESSION,
            compression_level=COMPRESSION_LEVEL,
            version=PARQUET_FORMAT_VERSION,
            data_page_version=DATA_PAGE_VERSION,
            use_dictionary=[c.name for c in columns if c.kind in DICTIONARY_KINDS],
            column_encoding={c.name: ENCODINGS[c.kind] for c in columns if c.kind in ENCODINGS},
            write_statistics=True,
            store_schema=False,  # the Arrow schema is the bundle's, written out by schema_of
        )

    def add(self, rows: Iterable[RowDict]) -> None:
        self._pending.extend(rows)
        while len(self._pending) >= ROW_GROUP_ROWS:
            self._flush(self._pending[:ROW_GROUP_ROWS])
            del self._pending[:ROW_GROUP_ROWS]

    def _flush(self, rows: Sequence[RowDict]) -> None:
        import pyarrow as pa

        columns = {name: [row[name] for row in rows] for name in self._names}
        self._writer.write_table(pa.table(columns, schema=self.schema), row_group_size=ROW_GROUP_ROWS)
        self.rows += len(rows)

    def close(self) -> None:
        if self._pending:
            self._flush(self._pending)
            self._pending = []
        self._writer.close()


def read_table(path: Path) -> Any:
    """A bundle file as a pyarrow Table."""
    import pyarrow.parquet as pq

    return pq.read_table(str(path))
