"""The store's schema as it is now, whole: every table, column and index the queries use
(procrastinate's ``schema.sql``). A fresh database is created from this; an existing one
reaches the same by its numbered migrations (`migrations/`), and
tests/service/test_store_migrations.py checks that the two agree. A change to a table here
comes with the migration that makes it."""
from __future__ import annotations

import sqlalchemy as sa

# Frame task states. queued → running → succeeded | failed | canceled; running → queued when
# its lease is swept or its worker hands it back.
QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELED = "queued", "running", "succeeded", "failed", "canceled"
FRAME_STATES = (QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELED)
# Attempt outcomes: running while it holds the lease; lost when its lease was swept (worker
# died or hung); released when its worker stopped and gave the frame back; stopped when the
# job was canceled under it.
ATTEMPT_STATES = ("running", "succeeded", "failed", "lost", "released", "stopped")
# Job states, derived from the job's flags and its frames' states.
JOB_STATES = ("queued", "running", "paused", "succeeded", "failed", "canceled")

metadata = sa.MetaData()

scenes = sa.Table(
    "scenes", metadata,
    sa.Column("id", sa.String(64), primary_key=True),       # sha256 of the bytes
    sa.Column("filename", sa.String(255), nullable=False),
    sa.Column("format", sa.String(8), nullable=False),      # usda, usdc, usdz, usd
    sa.Column("size", sa.BigInteger, nullable=False),
    sa.Column("created_at", sa.Float, nullable=False),
)

jobs = sa.Table(
    "jobs", metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("name", sa.String(100), nullable=False),
    sa.Column("scene", sa.Text, nullable=False),            # as submitted: id or path
    sa.Column("scene_path", sa.Text, nullable=False),       # absolute file workers open
    sa.Column("render", sa.JSON, nullable=False),           # shared RenderSettings fields
    sa.Column("output", sa.Text, nullable=False),           # template under DIR/outputs
    sa.Column("priority", sa.Integer, nullable=False, default=0),
    sa.Column("paused", sa.Boolean, nullable=False, default=False),
    sa.Column("canceled", sa.Boolean, nullable=False, default=False),
    sa.Column("created_at", sa.Float, nullable=False),
    sa.Column("finished_at", sa.Float),
)

frames = sa.Table(
    "frames", metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("job_id", sa.Integer, sa.ForeignKey("jobs.id"), nullable=False),
    sa.Column("frame", sa.Integer, nullable=False),
    sa.Column("state", sa.String(16), nullable=False, default=QUEUED),
    sa.Column("attempt", sa.Integer, nullable=False, default=0),    # rises with every claim
    sa.Column("lost", sa.Integer, nullable=False, default=0),       # leases swept in a row
    sa.Column("failures", sa.Integer, nullable=False, default=0),   # internal errors
    sa.Column("worker_id", sa.String(100)),
    sa.Column("lease_expires", sa.Float),
    sa.Column("output", sa.Text, nullable=False, unique=True),      # relative to DIR/outputs
    sa.Column("size", sa.BigInteger),
    sa.Column("sha256", sa.String(64)),
    sa.Column("error", sa.Text),
    sa.Column("seconds", sa.Float),
    sa.Column("progress", sa.Float),                                # rows traced / rows, 0..1
    sa.Column("started_at", sa.Float),
    sa.Column("finished_at", sa.Float),
    sa.UniqueConstraint("job_id", "frame"),
    sa.Index("frames_by_state", "state", "job_id", "frame"),
)

attempts = sa.Table(
    "attempts", metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("frame_id", sa.Integer, sa.ForeignKey("frames.id"), nullable=False),
    sa.Column("attempt", sa.Integer, nullable=False),
    sa.Column("worker_id", sa.String(100), nullable=False),
    sa.Column("state", sa.String(16), nullable=False),
    sa.Column("started_at", sa.Float, nullable=False),
    sa.Column("finished_at", sa.Float),
    sa.Column("error", sa.Text),
    sa.Column("log", sa.Text, nullable=False, default=""),
    sa.UniqueConstraint("frame_id", "attempt"),
)

# One row per published frame: what its render did (for GET /metrics).
renders = sa.Table(
    "renders", metadata,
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

workers = sa.Table(
    "workers", metadata,
    sa.Column("id", sa.String(100), primary_key=True),
    sa.Column("host", sa.String(255), nullable=False),
    sa.Column("pid", sa.Integer, nullable=False),
    sa.Column("state", sa.String(16), nullable=False),      # idle, rendering, stopped
    sa.Column("frame_id", sa.Integer),
    sa.Column("started_at", sa.Float, nullable=False),
    sa.Column("last_heartbeat", sa.Float, nullable=False),
    # What the worker renders with (worker.capabilities()): device, threads, cores, memory,
    # versions. Shown by GET /v1/workers; NULL for rows written before the column existed.
    sa.Column("capabilities", sa.JSON),
)

# Internal errors of one worker's renders of one job; blocked_at is set when they reach the
# worker's block_after, and the worker's claims then skip the job.
worker_failures = sa.Table(
    "worker_failures", metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("worker_id", sa.String(100), nullable=False),
    sa.Column("job_id", sa.Integer, sa.ForeignKey("jobs.id"), nullable=False),
    sa.Column("failures", sa.Integer, nullable=False),
    sa.Column("last_error", sa.Text, nullable=False),
    sa.Column("blocked_at", sa.Float),
    sa.UniqueConstraint("worker_id", "job_id"),
    sa.Index("worker_failures_by_job", "job_id"),
)

# POST /v1/jobs's Idempotency-Key: the job a key's first submit created, and the sha256 of
# that request, so a retry of it returns the job and another request under the key is a 409.
idempotency_keys = sa.Table(
    "idempotency_keys", metadata,
    sa.Column("key", sa.String(200), primary_key=True),
    sa.Column("job_id", sa.Integer, sa.ForeignKey("jobs.id"), nullable=False),
    sa.Column("request_sha256", sa.String(64), nullable=False),
    sa.Column("created_at", sa.Float, nullable=False),
)

# Which migrations a database has had: one row per version, in the same transaction as the
# change. applied_at is NULL for versions found in a database made before they were recorded.
schema_migrations = sa.Table(
    "schema_migrations", metadata,
    sa.Column("version", sa.Integer, primary_key=True, autoincrement=False),
    sa.Column("name", sa.String(100), nullable=False),
    sa.Column("applied_at", sa.Float),
)
