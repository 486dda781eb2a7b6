"""The store's database: one SQLAlchemy engine set up for its dialect, the store's clock,
and the two kinds of transaction every store method runs in.

What differs between databases is how a claim is made exclusive:
- SQLite (the embedded default, one file in WAL mode): write transactions start with
  ``BEGIN IMMEDIATE``, which takes the database's write lock up front, so two claims never
  read the same queued row and no transaction has to upgrade a read lock (no deadlocks).
- PostgreSQL (issue 5): the candidate rows are read ``FOR UPDATE SKIP LOCKED``, so claimers on
  many machines lock different rows instead of waiting on one. The statements are written
  with ``with_for_update(skip_locked=True)`` already; SQLite ignores the clause.
The fencing ``WHERE attempt = ...`` (`leases`) makes every update safe on its own in either
case.

Times are seconds since the epoch. SQLite (one machine) takes them from this process's
clock; PostgreSQL (many machines) from the database server's ``clock_timestamp()``, read in
the same transaction that uses it, so leases, heartbeats and sweeps agree whatever the
workers' clocks say. Tests pass a fake `clock`, which then serves either database.

Opening a store brings its database to the current schema (`migrations.upgrade`), in one
transaction that processes opening the same database at once take in turn.
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable

import sqlalchemy as sa
from sqlalchemy import event

from warpshade.errors import WarpshadeError

from ..settings import normalize_url, redact_url
from . import migrations


class StoreGone(WarpshadeError):
    """The store's SQLite file was deleted or replaced while the store was open: whatever
    is written now would go to a file nobody reads again, so nothing is."""


class StoreUnreachable(WarpshadeError):
    """The job store's database cannot be reached now (not up yet, restarting, the network
    away): `reason` is the driver's one line. A worker waits for it (`worker.connect`)."""

    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason


def unreachable(error: BaseException) -> bool:
    """Whether `error` is the database being away (a connection refused, cut or timed out,
    SQLite's file locked), which passes, rather than a fault that stays (a damaged file, a
    schema newer than this code, a bug). The driver does not say which of its connection
    errors last (a wrong password, a database not created yet): all of them count as
    passing, and whoever waits logs each try."""
    return isinstance(error, (StoreUnreachable, sa.exc.OperationalError, sa.exc.InterfaceError,
                              sa.exc.DisconnectionError, sa.exc.TimeoutError))


def store_unavailable(error: Exception) -> str | None:
    """One line saying why the store cannot answer now (a lost connection, a locked or
    corrupt database, its file gone), or None when `error` is not about the store's state
    (a bug, a constraint)."""
    if isinstance(error, StoreGone):
        return str(error)
    if isinstance(error, (sa.exc.IntegrityError, sa.exc.ProgrammingError, sa.exc.DataError,
                          sa.exc.NotSupportedError)):
        return None
    if isinstance(error, (sa.exc.DBAPIError, sa.exc.DisconnectionError, sa.exc.TimeoutError)):
        reason = str(getattr(error, "orig", None) or error).strip()
        reason = reason.splitlines()[0] if reason else type(error).__name__
        if type(error) is sa.exc.DatabaseError:  # SQLite: "file is not a database", ...
            reason += " (the database file is damaged: restore it from a backup)"
        return reason
    return None


class Database:
    """An engine, its dialect's set-up and the store's clock; the base of every part of
    `JobStore`."""

    def __init__(self, url: str, *, clock: Callable[[], float] | None = None):
        url = normalize_url(url)
        self.url = url
        self.sqlite = url.startswith("sqlite")
        self.postgresql = url.startswith("postgresql")
        # The database's clock on PostgreSQL (unless a test gives a fake one); else ours.
        self.db_clock = clock is None and self.postgresql
        self.clock = clock or time.time
        self.file: Path | None = None  # SQLite's database file, watched (`check_file`)
        self._identity = None
        if self.sqlite:
            database = sa.engine.make_url(url).database
            if database and database != ":memory:" and not database.startswith("file:"):
                self.file = Path(database).absolute()
                self.file.parent.mkdir(parents=True, exist_ok=True)
            # A generous busy timeout: writers queue on SQLite's one write lock.
            self.engine = sa.create_engine(url, connect_args={"timeout": 60,
                                                              "check_same_thread": False})
            self._sqlite_transactions(self.engine)
            self._migrate()
            if self.file is not None:
                self._identity = _identity(self.file)
        elif self.postgresql:
            self.engine = sa.create_engine(url, pool_pre_ping=True, pool_size=4,
                                           max_overflow=8, pool_recycle=1800)
            self._postgresql_sessions(self.engine)
            self._migrate_postgresql()
        else:
            self.engine = sa.create_engine(url, pool_pre_ping=True)
            self._migrate()

    # A session that sits inside a transaction this long (its process SIGSTOPped, its
    # machine gone) is ended by the server, so its row locks never hold up the others.
    IDLE_IN_TRANSACTION = "10s"

    @classmethod
    def _postgresql_sessions(cls, engine) -> None:
        @event.listens_for(engine, "connect")
        def _connect(dbapi_connection, _record):
            autocommit = dbapi_connection.autocommit
            dbapi_connection.autocommit = True
            with dbapi_connection.cursor() as cursor:
                cursor.execute("SET idle_in_transaction_session_timeout = "
                               f"'{cls.IDLE_IN_TRANSACTION}'")
                cursor.execute("SET application_name = 'warpshade'")
            dbapi_connection.autocommit = autocommit

    # Any number, the same in every process: serializes migrations (serve and its workers
    # start at once against an empty database).
    _CREATE_LOCK = 0x77617270  # "warp"

    def _migrate_postgresql(self) -> None:
        with self.engine.begin() as conn:
            schema = conn.execute(sa.text("SELECT current_schema()")).scalar()
            if schema is None:
                path = conn.execute(sa.text("SHOW search_path")).scalar()
                raise ValueError(f"database {redact_url(self.url)}: no schema of search_path "
                                 f"{path!r} exists (create it, or name another with "
                                 "?options=-csearch_path%3DNAME)")
            conn.execute(sa.text("SELECT pg_advisory_xact_lock(:key)"),
                         {"key": self._CREATE_LOCK})
            migrations.upgrade(conn, self._now(conn))

    def _migrate(self) -> None:
        """Migrate under the database's write lock (SQLite: BEGIN IMMEDIATE)."""
        with self._write() as conn:
            migrations.upgrade(conn, self._now(conn))

    def _now(self, conn) -> float:
        """Seconds since the epoch: the database server's clock on PostgreSQL."""
        if self.db_clock:
            return conn.execute(sa.text(
                "SELECT CAST(EXTRACT(EPOCH FROM clock_timestamp()) AS DOUBLE PRECISION)")).scalar()
        return self.clock()

    def now(self) -> float:
        """The store's clock (the database's on PostgreSQL)."""
        if not self.db_clock:
            return self.clock()
        with self._read() as conn:
            return self._now(conn)

    @staticmethod
    def _sqlite_transactions(engine) -> None:
        """WAL (readers never block the writer, and survive a crash of any process), and
        explicit transactions: BEGIN IMMEDIATE for writes, plain BEGIN for reads (the
        SQLAlchemy recipe for pysqlite, which otherwise begins transactions lazily)."""

        @event.listens_for(engine, "connect")
        def _connect(dbapi_connection, _record):
            dbapi_connection.isolation_level = None
            cursor = dbapi_connection.cursor()
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute("PRAGMA synchronous=FULL")  # a committed publish survives power loss
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.close()

        @event.listens_for(engine, "begin")
        def _begin(connection):
            immediate = connection.get_execution_options().get("write", False)
            connection.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")

    def check_file(self) -> None:
        """Raise StoreGone when SQLite's file is no longer the one this store opened (deleted,
        or replaced by another file): its pooled connections would go on writing to the
        unlinked file, lost at stop, and new ones would create an empty database."""
        if self._identity is not None and _identity(self.file) != self._identity:
            raise StoreGone(f"{self.file} was deleted or replaced while the service ran; "
                            "nothing is accepted until `warpshade serve` is restarted on it")

    def check_health(self) -> None:
        """Raise what a store that cannot serve raises: the file gone or replaced, the
        database unreachable, damaged (SQLite's quick_check) or not migrated."""
        with self._read() as conn:
            if self.sqlite:
                verdict = conn.exec_driver_sql("PRAGMA quick_check(1)").scalar()
                if verdict != "ok":
                    found = " ".join(verdict.split())
                    raise sa.exc.DatabaseError("PRAGMA quick_check", None, Exception(
                        f"database disk image is malformed (quick_check: {found})"))
            conn.execute(sa.select(sa.func.max(migrations.schema_migrations.c.version)))

    def _write(self):
        self.check_file()
        return self.engine.execution_options(write=True).begin()

    def _read(self):
        self.check_file()
        return self.engine.begin()

    def close(self) -> None:
        self.engine.dispose()


def _identity(path: Path) -> tuple[int, int] | None:
    """(device, inode) of a file, None when it is gone."""
    try:
        stat = os.stat(path)
    except FileNotFoundError:
        return None
    return stat.st_dev, stat.st_ino
