"""The first schema with a recorded shape: scenes, jobs, their frame tasks, attempts and
workers (warpshade as of frame progress, before metrics and worker blocking). Frozen: the
current tables are in `schema.py`."""
from __future__ import annotations

import sqlalchemy as sa


def upgrade(conn) -> None:
    tables = sa.MetaData()
    sa.Table(
        "scenes", tables,
        sa.Column("id", sa.String(64), primary_key=True),
        sa.Column("filename", sa.String(255), nullable=False),
        sa.Column("format", sa.String(8), nullable=False),
        sa.Column("size", sa.BigInteger, nullable=False),
        sa.Column("created_at", sa.Float, nullable=False),
    )
    sa.Table(
        "jobs", tables,
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("name", sa.String(100), nullable=False),
        sa.Column("scene", sa.Text, nullable=False),
        sa.Column("scene_path", sa.Text, nullable=False),
        sa.Column("render", sa.JSON, nullable=False),
        sa.Column("output", sa.Text, nullable=False),
        sa.Column("priority", sa.Integer, nullable=False),
        sa.Column("paused", sa.Boolean, nullable=False),
        sa.Column("canceled", sa.Boolean, nullable=False),
        sa.Column("created_at", sa.Float, nullable=False),
        sa.Column("finished_at", sa.Float),
    )
    sa.Table(
        "frames", tables,
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("job_id", sa.Integer, sa.ForeignKey("jobs.id"), nullable=False),
        sa.Column("frame", sa.Integer, nullable=False),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("attempt", sa.Integer, nullable=False),
        sa.Column("lost", sa.Integer, nullable=False),
        sa.Column("failures", sa.Integer, nullable=False),
        sa.Column("worker_id", sa.String(100)),
        sa.Column("lease_expires", sa.Float),
        sa.Column("output", sa.Text, nullable=False, unique=True),
        sa.Column("size", sa.BigInteger),
        sa.Column("sha256", sa.String(64)),
        sa.Column("error", sa.Text),
        sa.Column("seconds", sa.Float),
        sa.Column("progress", sa.Float),
        sa.Column("started_at", sa.Float),
        sa.Column("finished_at", sa.Float),
        sa.UniqueConstraint("job_id", "frame"),
        sa.Index("frames_by_state", "state", "job_id", "frame"),
    )
    sa.Table(
        "attempts", tables,
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("frame_id", sa.Integer, sa.ForeignKey("frames.id"), nullable=False),
        sa.Column("attempt", sa.Integer, nullable=False),
        sa.Column("worker_id", sa.String(100), nullable=False),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("started_at", sa.Float, nullable=False),
        sa.Column("finished_at", sa.Float),
        sa.Column("error", sa.Text),
        sa.Column("log", sa.Text, nullable=False),
        sa.UniqueConstraint("frame_id", "attempt"),
    )
    sa.Table(
        "workers", tables,
        sa.Column("id", sa.String(100), primary_key=True),
        sa.Column("host", sa.String(255), nullable=False),
        sa.Column("pid", sa.Integer, nullable=False),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("frame_id", sa.Integer),
        sa.Column("started_at", sa.Float, nullable=False),
        sa.Column("last_heartbeat", sa.Float, nullable=False),
    )
    tables.create_all(conn, checkfirst=False)
