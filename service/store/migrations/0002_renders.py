"""One row per published frame, what its render did: rays traced and trace seconds, for
GET /metrics."""
from __future__ import annotations

import sqlalchemy as sa


def upgrade(conn) -> None:
    tables = sa.MetaData()
    sa.Table("frames", tables, autoload_with=conn)  # what the foreign key names
    renders = sa.Table(
        "renders", tables,
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("frame_id", sa.Integer, sa.ForeignKey("frames.id"), nullable=False),
        sa.Column("attempt", sa.Integer, nullable=False),
        sa.Column("worker_id", sa.String(100)),
        sa.Column("rays", sa.BigInteger, nullable=False),
        sa.Column("trace_seconds", sa.Float, nullable=False),
        sa.Column("seconds", sa.Float, nullable=False),
        sa.Column("finished_at", sa.Float, nullable=False),
        sa.Index("renders_by_time", "finished_at"),
    )
    renders.create(conn, checkfirst=False)
