"""Versioned changes of the store's schema, applied and recorded when a store opens.

Each change is one file here, ``NNNN_name.py``, numbered from 0001 without gaps, with one
function ``upgrade(conn)`` that makes it (SQLAlchemy DDL, so one file serves SQLite and
PostgreSQL). `upgrade` brings a database to the latest version inside the caller's
transaction (the store's open holds SQLite's write lock or a PostgreSQL advisory lock, so
processes opening one database at once apply each migration once):

- a fresh database gets `schema.metadata` whole (the current schema) and is recorded at the
  latest version, as procrastinate applies ``schema.sql``;
- a recorded one gets each migration above its version, in order, each recorded in
  ``schema_migrations`` in the same transaction;
- one made before versions were recorded (its tables came from ``create_all`` and ad-hoc
  ``ALTER TABLE``s at open) is recognised by what it holds (`LEGACY_MARKS`), recorded at
  that version, and upgraded from there.

To change the schema: change the table in `schema.py`, and add the next numbered file that
makes the same change to an existing database; tests/service/test_store_migrations.py checks
that a database migrated step by step equals a fresh one. A migration is frozen: it spells
out its tables as they were then and never imports them from `schema.py`, which moves on.
"""
from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path
from typing import Callable

import sqlalchemy as sa

from ..schema import metadata, schema_migrations


@dataclasses.dataclass(frozen=True)
class Migration:
    """One numbered change: its version and name (from its file's name) and its upgrade."""

    version: int
    name: str
    upgrade: Callable


def _discover() -> tuple[Migration, ...]:
    found = []
    for path in sorted(Path(__file__).parent.glob("[0-9][0-9][0-9][0-9]_*.py")):
        module = importlib.import_module(f"{__name__}.{path.stem}")
        found.append(Migration(int(path.stem[:4]), path.stem[5:], module.upgrade))
    numbers = [m.version for m in found]
    if numbers != list(range(1, len(found) + 1)):
        raise RuntimeError(f"store migrations must be numbered 1..N without gaps: {numbers}")
    return tuple(found)


MIGRATIONS = _discover()
LATEST = MIGRATIONS[-1].version

# What each early migration left in a database made before versions were recorded: (version,
# table, column or None). Such a database is at the last version of the leading run of marks
# it holds.
LEGACY_MARKS = ((1, "jobs", None), (2, "renders", None), (3, "worker_failures", None),
                (4, "workers", "capabilities"))


def recorded_version(conn) -> int | None:
    """The latest version recorded in the database, or None when it records none."""
    if not sa.inspect(conn).has_table(schema_migrations.name):
        return None
    return conn.execute(sa.select(sa.func.max(schema_migrations.c.version))).scalar() or 0


def legacy_version(conn) -> int:
    """The version of a database made before versions were recorded (0: fresh, no jobs
    table)."""
    inspector = sa.inspect(conn)
    tables = set(inspector.get_table_names())
    version = 0
    for number, table, column in LEGACY_MARKS:
        if table not in tables:
            break
        if column is not None and column not in {c["name"] for c in
                                                 inspector.get_columns(table)}:
            break
        version = number
    return version


def upgrade(conn, now: float) -> list[int]:
    """Bring the database on `conn` to `LATEST` (in the caller's transaction). Returns the
    versions applied by migration (none for a fresh database, which is created whole).
    Raises ValueError for a database a newer warpshade has migrated past `LATEST`."""
    version = recorded_version(conn)
    if version is None:
        version = legacy_version(conn)
        if version == 0:  # fresh: the current schema whole; a stray table of ours fails
            metadata.create_all(conn, checkfirst=False)
            _record(conn, MIGRATIONS, now)
            return []
        schema_migrations.create(conn)
        _record(conn, MIGRATIONS[:version], None)
    if version > LATEST:
        raise ValueError(f"the job store's schema is at version {version}, newer than this "
                         f"warpshade's {LATEST}: upgrade warpshade to open it")
    applied = []
    for migration in MIGRATIONS[version:]:
        migration.upgrade(conn)
        _record(conn, [migration], now)
        applied.append(migration.version)
    return applied


def _record(conn, migrations, applied_at: float | None) -> None:
    if migrations:
        conn.execute(schema_migrations.insert(), [
            {"version": m.version, "name": m.name, "applied_at": applied_at}
            for m in migrations])
