"""What a worker renders with (device, threads, cores, memory, versions), as it registers;
NULL for the rows of workers registered before."""
from __future__ import annotations

import sqlalchemy as sa


def upgrade(conn) -> None:
    kind = sa.JSON().compile(dialect=conn.dialect)
    conn.execute(sa.text(f"ALTER TABLE workers ADD COLUMN capabilities {kind}"))
