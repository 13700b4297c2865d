"""Opening the pnoise database: URL resolution, safety checks, SQLite tuning and migrations.

``open_database`` never writes to a file it has not first recognised as empty or as a pnoise
database, so pointing ``--db`` at the wrong file cannot damage it.
"""

from __future__ import annotations

import os
import sqlite3
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

from sqlalchemy import Engine, create_engine, event, inspect, text
from sqlalchemy.engine import URL, Connection, make_url
from sqlalchemy.exc import ArgumentError, NoSuchModuleError, OperationalError, SQLAlchemyError
from sqlalchemy.orm import Session
from sqlalchemy.pool import StaticPool

from storage import migrate

T = TypeVar("T")

DB_ENV = "PNOISE_DB"
DATA_DIR_ENV = "PNOISE_DATA_DIR"
DEFAULT_DB_NAME = "pnoise.db"
DEFAULT_DATA_DIR_NAME = "pnoise-data"

# How long a SQLite writer waits for another process's write lock before "database is locked" (ms).
SQLITE_BUSY_TIMEOUT_MS = 30_000
# Seconds a PostgreSQL connection attempt may take before we call the server unreachable.
POSTGRES_CONNECT_TIMEOUT_S = 10
# Extra attempts of a write transaction that still hit "database is locked" after the busy timeout.
LOCKED_RETRIES = 5

# Execution option read by the SQLite "begin" hook: which BEGIN flavour to emit.
_SQLITE_BEGIN_OPTION = "pnoise_sqlite_begin"


class DatabaseError(Exception):
    """A database problem the user must fix; ``str()`` is one line the CLI prints before exit 2."""


def resolve_url(db: str | None) -> str:
    """The SQLAlchemy URL for ``db``: the argument, else env ``PNOISE_DB``, else ``./pnoise.db``.

    A value without ``://`` is a path to an SQLite file (made absolute against the cwd); anything
    else is passed through as an SQLAlchemy URL such as ``postgresql+psycopg://user@host/name``.
    """
    if db is None:
        # An empty PNOISE_DB counts as unset, the usual shell convention for "no value".
        db = os.environ.get(DB_ENV) or None
    if db is None:
        return _sqlite_url(Path.cwd() / DEFAULT_DB_NAME)
    if not db.strip():
        raise DatabaseError("the database path is empty")
    if "://" in db:
        return db
    return _sqlite_url(Path(db).expanduser().absolute())


def _sqlite_url(path: Path) -> str:
    return URL.create("sqlite", database=str(path)).render_as_string()


def _safe(url: URL) -> str:
    """The URL for messages: never shows a password."""
    return url.render_as_string(hide_password=True)


def _one_line(exc: BaseException) -> str:
    """The first line of the driver's message: what a user can act on, without the traceback."""
    inner = getattr(exc, "orig", None) or exc
    lines = [line.strip() for line in str(inner).strip().splitlines() if line.strip()]
    return lines[0] if lines else type(inner).__name__


def _sqlite_file(url: URL) -> Path | None:
    """The file behind an SQLite URL, or None for an in-memory database."""
    database = url.database or ""
    if database in ("", ":memory:") or database.startswith("file::memory:"):
        return None
    return Path(database).expanduser().absolute()


class Database:
    """An open pnoise database (schema at the newest revision) and its data folder.

    ``data_dir`` holds recordings and checkpoints, which rows refer to by paths relative to it.
    """

    def __init__(self, url: str, engine: Engine, data_dir: Path) -> None:
        self.url = url
        self.engine = engine
        self.data_dir = data_dir
        self.is_sqlite = engine.dialect.name == "sqlite"
        # Writers on SQLite take the write lock at BEGIN: a deferred transaction that reads and then
        # writes can fail at once with SQLITE_BUSY when another process committed in between, and
        # the busy timeout does not help there. BEGIN IMMEDIATE waits for the lock instead.
        self._write_engine = (
            engine.execution_options(**{_SQLITE_BEGIN_OPTION: "IMMEDIATE"}) if self.is_sqlite else engine
        )

    def __repr__(self) -> str:
        return f"Database({_safe(make_url(self.url))!r})"

    def ensure_data_dir(self) -> Path:
        """Create the data folder if needed and return it."""
        try:
            self.data_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DatabaseError(f"cannot create the data folder {self.data_dir}: {exc.strerror}") from exc
        return self.data_dir

    @contextmanager
    def session(self, *, write: bool = False) -> Iterator[Session]:
        """An ORM session that commits when the block ends and rolls back if it raises.

        ``write=True`` marks a transaction that will write: on SQLite it takes the write lock up
        front (see ``__init__``). Objects stay readable after the block (no expiry on commit).
        """
        session = Session(self._write_engine if write else self.engine, expire_on_commit=False)
        try:
            yield session
            session.commit()
        except BaseException:
            # BaseException: a KeyboardInterrupt mid-transaction must not leave it half open.
            session.rollback()
            raise
        finally:
            session.close()

    def write(self, work: Callable[[Session], T]) -> T:
        """Run ``work`` in one write transaction, retrying it if SQLite stays locked.

        The busy timeout already waits 30 s for other writers; the retry covers the rare lock that
        outlasts it (e.g. a long reader on a slow disk). ``work`` must be safe to run again, which
        it is when it only adds rows: a failed attempt was rolled back.
        """
        for attempt in range(LOCKED_RETRIES + 1):
            try:
                with self.session(write=True) as session:
                    return work(session)
            except OperationalError as exc:
                if not (self.is_sqlite and _is_locked(exc)) or attempt == LOCKED_RETRIES:
                    raise
                time.sleep(0.05 * 2**attempt)
        raise AssertionError("unreachable")

    def close(self) -> None:
        """Close all pooled connections."""
        self.engine.dispose()

    def __enter__(self) -> Database:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


def _is_locked(exc: OperationalError) -> bool:
    message = str(exc.orig).lower()
    return "database is locked" in message or "database is busy" in message


def open_database(db: str | None = None, *, create: bool = True) -> Database:
    """Open (and with ``create``, create) the pnoise database ``db`` and migrate it to the newest schema.

    ``db`` is resolved by ``resolve_url``. Raises ``DatabaseError`` with a one-line message for
    anything the user must fix: a foreign or unwritable file, an unreachable server, or a database
    written by a newer pnoise.
    """
    url_text = resolve_url(db)
    try:
        url = make_url(url_text)
    except ArgumentError as exc:
        raise DatabaseError(f"{url_text!r} is neither a file path nor a database URL") from exc

    if url.get_backend_name() == "sqlite":
        path = _sqlite_file(url)
        if path is not None:
            _check_sqlite_file(path, create=create)
        engine = _sqlite_engine(url, in_memory=path is None)
        data_dir = path.with_name(path.stem + "-data") if path is not None else _default_data_dir()
        where = str(path) if path is not None else _safe(url)
    else:
        engine = _server_engine(url)
        data_dir = _default_data_dir()
        where = _safe(url)

    try:
        _migrate(engine, where)
    except DatabaseError:
        engine.dispose()
        raise
    except SQLAlchemyError as exc:
        engine.dispose()
        if url.get_backend_name() == "sqlite":
            raise DatabaseError(f"cannot open {where}: {_one_line(exc)}") from exc
        raise DatabaseError(f"cannot connect to {where}: {_one_line(exc)}") from exc
    return Database(url_text, engine, data_dir)


def _default_data_dir() -> Path:
    value = os.environ.get(DATA_DIR_ENV)
    return Path(value).expanduser().absolute() if value else Path.cwd() / DEFAULT_DATA_DIR_NAME


# --- SQLite ---------------------------------------------------------------------------------------


def _check_sqlite_file(path: Path, *, create: bool) -> None:
    """Refuse, before anything opens it for writing, a path pnoise must not write to."""
    if path.is_dir():
        raise DatabaseError(f"{path} is a folder, not a database file")
    parent = path.parent
    if not parent.exists():
        raise DatabaseError(f"cannot use {path}: the folder {parent} does not exist")
    if not parent.is_dir():
        raise DatabaseError(f"cannot use {path}: {parent} is a file, not a folder")
    if not path.exists():
        if not create:
            raise DatabaseError(f"no pnoise database at {path}")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise DatabaseError(f"cannot create {path}: the folder {parent} is not writable")
        return
    # The file is read through SQLite only, never with open()/close(): closing any descriptor of
    # the file drops every POSIX lock this process holds on it, including those of live SQLite
    # connections elsewhere in the process, and that can corrupt a database in WAL mode.
    # A zero-byte file is an empty SQLite database to SQLite itself (e.g. made with `touch`).
    tables, revisions = _sqlite_inventory(path)
    _check_inventory(str(path), tables, revisions)
    # SQLite in WAL mode writes the -wal and -shm files next to the database.
    if not os.access(path, os.W_OK) or not os.access(parent, os.W_OK | os.X_OK):
        raise DatabaseError(f"cannot write {path} (or its folder {parent})")


def _sqlite_inventory(path: Path) -> tuple[set[str], list[str]]:
    """Table names and alembic revisions of an SQLite file, read through a read-only connection."""
    try:
        conn = sqlite3.connect(path.as_uri() + "?mode=ro", uri=True)
    except sqlite3.Error as exc:
        raise DatabaseError(f"cannot read {path}: {exc}") from exc
    try:
        rows = conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'").fetchall()
        tables = {name for (name,) in rows if not name.startswith("sqlite_")}
        revisions: list[str] = []
        if migrate.VERSION_TABLE in tables:
            revisions = [str(v) for (v,) in conn.execute(f"SELECT version_num FROM {migrate.VERSION_TABLE}")]
        return tables, revisions
    except sqlite3.DatabaseError as exc:
        # "file is not a database", an encrypted or corrupt file: not something we may write to.
        raise DatabaseError(f"{path} is not a pnoise database ({exc}); choose another path") from exc
    finally:
        conn.close()


def _sqlite_engine(url: URL, *, in_memory: bool) -> Engine:
    extra: dict[str, Any] = {}
    if in_memory:
        # One shared connection, else every pooled connection would see its own empty database.
        extra = {"poolclass": StaticPool, "connect_args": {"check_same_thread": False}}
    engine = create_engine(url, **extra)
    event.listen(engine, "connect", _configure_sqlite_connection)
    event.listen(engine, "begin", _begin_sqlite_transaction)
    return engine


def _configure_sqlite_connection(dbapi_connection: sqlite3.Connection, _record: object) -> None:
    # Take transaction control from the sqlite3 module, which would not BEGIN before DDL or SELECT;
    # `_begin_sqlite_transaction` emits BEGIN itself, so migrations are atomic.
    dbapi_connection.isolation_level = None
    cursor = dbapi_connection.cursor()
    try:
        # busy_timeout first: switching to WAL needs a lock another process may hold.
        cursor.execute(f"PRAGMA busy_timeout = {SQLITE_BUSY_TIMEOUT_MS}")
        # WAL: readers never block the writer and several processes can share the file.
        cursor.execute("PRAGMA journal_mode = WAL")
        # NORMAL in WAL mode: no fsync per commit; a power cut may lose the last commits, never corrupt.
        cursor.execute("PRAGMA synchronous = NORMAL")
        cursor.execute("PRAGMA foreign_keys = ON")
    finally:
        cursor.close()


def _begin_sqlite_transaction(conn: Connection) -> None:
    mode = conn.get_execution_options().get(_SQLITE_BEGIN_OPTION, "DEFERRED")
    conn.exec_driver_sql(f"BEGIN {mode}")


# --- servers (PostgreSQL) -------------------------------------------------------------------------


def _server_engine(url: URL) -> Engine:
    connect_args: dict[str, Any] = {}
    if url.get_backend_name() == "postgresql" and "connect_timeout" not in url.query:
        connect_args["connect_timeout"] = POSTGRES_CONNECT_TIMEOUT_S
    try:
        return create_engine(url, connect_args=connect_args, pool_pre_ping=True)
    except NoSuchModuleError as exc:
        raise DatabaseError(f"unsupported database URL {_safe(url)}: {_one_line(exc)}") from exc
    except ImportError as exc:
        raise DatabaseError(
            f"the driver for {_safe(url)} is not installed ({exc.name});"
            " for PostgreSQL install pnoise[postgres]"
        ) from exc


# --- schema checks and migration ------------------------------------------------------------------


def _check_inventory(where: str, tables: set[str], revisions: list[str]) -> None:
    """Refuse a database that holds tables but none of pnoise's."""
    if not tables:
        return
    if revisions and all(migrate.is_pnoise_revision(r) for r in revisions):
        return
    if not revisions and "runs" in tables:
        return  # pnoise tables without a version row: `_migrate` checks them against the models
    shown = ", ".join(sorted(tables)[:5]) + (", ..." if len(tables) > 5 else "")
    raise DatabaseError(
        f"{where} is not a pnoise database (it has other tables: {shown}); choose another path or URL"
    )


def _migrate(engine: Engine, where: str) -> None:
    """Bring the schema to the newest revision, in one transaction that excludes other openers."""
    options = {_SQLITE_BEGIN_OPTION: "IMMEDIATE"} if engine.dialect.name == "sqlite" else {}
    with engine.connect().execution_options(**options) as conn, conn.begin():
        if conn.dialect.name == "postgresql":
            # Two processes opening a fresh database would both try to create the tables.
            conn.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": migrate.ADVISORY_LOCK_KEY})
        tables = set(inspect(conn).get_table_names())
        revisions = migrate.current_revisions(conn)
        _check_inventory(where, tables, revisions)
        unknown = [r for r in revisions if not migrate.is_known_revision(r)]
        if unknown:
            raise DatabaseError(
                f"{where} was written by a newer pnoise (schema revision {unknown[0]});"
                " upgrade pnoise to use it"
            )
        if not revisions and "runs" in tables:
            # Made by metadata.create_all (e.g. a script): adopt it only if it is exactly our schema.
            if migrate.schema_differences(conn):
                raise DatabaseError(f"{where} has pnoise-like tables that do not match the pnoise schema")
            migrate.stamp_head(conn)
        else:
            migrate.upgrade_head(conn)
