"""Blocking a bad worker: internal errors counted per (worker, job), and when the worker
was blocked from the job."""
from __future__ import annotations

import sqlalchemy as sa


def upgrade(conn) -> None:
    tables = sa.MetaData()
    sa.Table("jobs", tables, autoload_with=conn)  # what the foreign key names
    worker_failures = sa.Table(
        "worker_failures", tables,
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("worker_id", sa.String(100), nullable=False),
        sa.Column("job_id", sa.Integer, sa.ForeignKey("jobs.id"), nullable=False),
        sa.Column("failures", sa.Integer, nullable=False),
        sa.Column("last_error", sa.Text, nullable=False),
        sa.Column("blocked_at", sa.Float),
        sa.UniqueConstraint("worker_id", "job_id"),
        sa.Index("worker_failures_by_job", "job_id"),
    )
    worker_failures.create(conn, checkfirst=False)
