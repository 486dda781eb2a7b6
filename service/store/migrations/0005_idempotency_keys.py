"""POST /v1/jobs's Idempotency-Key: the job each key's first submit created, and the sha256
of that request."""
from __future__ import annotations

import sqlalchemy as sa


def upgrade(conn) -> None:
    tables = sa.MetaData()
    sa.Table("jobs", tables, autoload_with=conn)  # what the foreign key names
    idempotency_keys = sa.Table(
        "idempotency_keys", tables,
        sa.Column("key", sa.String(200), primary_key=True),
        sa.Column("job_id", sa.Integer, sa.ForeignKey("jobs.id"), nullable=False),
        sa.Column("request_sha256", sa.String(64), nullable=False),
        sa.Column("created_at", sa.Float, nullable=False),
    )
    idempotency_keys.create(conn, checkfirst=False)
