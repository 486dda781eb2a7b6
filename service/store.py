"""The job store: jobs → frame tasks → attempts, plus workers and uploaded scenes, in SQL
(SQLAlchemy Core).

Every state change is one short transaction, and every change a worker makes to its frame is
fenced by the frame's attempt number: ``UPDATE frames ... WHERE id = :frame AND attempt =
:attempt AND state = 'running'``. A worker whose lease was swept, or whose job was canceled,
changes nothing and learns so from the row count.

One class serves every database SQLAlchemy speaks; what differs is how a claim is made
exclusive:
- SQLite (the embedded default, one file in WAL mode): write transactions start with
  ``BEGIN IMMEDIATE``, which takes the database's write lock up front, so two claims never
  read the same queued row and no transaction has to upgrade a read lock (no deadlocks).
- PostgreSQL (issue 5): the candidate rows are read ``FOR UPDATE SKIP LOCKED``, so claimers on
  many machines lock different rows instead of waiting on one. The statements are written
  with ``with_for_update(skip_locked=True)`` already; SQLite ignores the clause.
The fencing ``WHERE attempt = ...`` makes every update safe on its own in either case.

Times are seconds since the epoch. SQLite (one machine) takes them from this process's
clock; PostgreSQL (many machines) from the database server's ``clock_timestamp()``, read in
the same transaction that uses it, so leases, heartbeats and sweeps agree whatever the
workers' clocks say. Tests pass a fake `clock`, which then serves either database.

Lock order, so concurrent PostgreSQL transactions never deadlock: a job row, then its frame
rows (in id order), then attempt rows, then worker rows, then worker-failure rows. Whoever
decides that a job is finished holds its job row (``FOR NO KEY UPDATE``), so two workers
publishing a job's last two frames at once cannot both miss it.

Blocking a bad worker (issue 5): every internal error a worker's render of a job raises is
counted per (worker, job) in ``worker_failures``; when the count reaches the worker's
`block_after`, the row is stamped ``blocked_at`` in the same transaction, and from then on
that worker's claims skip the job's frames (``NOT EXISTS`` in the claim query; the row locks,
lease and attempt fencing are unchanged). Other workers still take them. Scene errors do not
count: they fail their frame at once, and would fail the same way on any worker. A block
lasts as long as the worker (its id is one process's): a fixed machine restarts its worker.
When every live worker is blocked from a job, `fail_unclaimable` fails the job's queued
frames with an error naming the blocked workers, instead of leaving them queued for nobody.
"""
from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Callable

import sqlalchemy as sa
from sqlalchemy import event

from .errors import Conflict, NotFound
from .outputs import finish_rename, remove_partial_outputs, sha256_file
from .settings import normalize_url, redact_url

log = logging.getLogger("warpshade.service")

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

# Columns added to a table after its first release. `create_all` creates missing tables but
# never alters existing ones, so a store opened on an older database adds these (NULL).
ADDED_COLUMNS = (("workers", "capabilities"),)
# How much of a worker's last error a block's message quotes.
QUOTED_ERROR = 200


def log_stamp(seconds: float) -> str:
    """The time stamp of an attempt-log line: local HH:MM:SS.mmm."""
    return (time.strftime("%H:%M:%S", time.localtime(seconds))
            + f".{int(seconds * 1000) % 1000:03d}")


@dataclasses.dataclass(frozen=True)
class Claim:
    """A frame leased to one worker under one attempt number."""

    frame_id: int
    job_id: int
    frame: int
    attempt: int
    scene_path: str
    render: dict
    output: str           # relative to DIR/outputs
    lease_expires: float


@dataclasses.dataclass(frozen=True)
class Swept:
    """A lease that expired: its frame went back to the queue, or failed after `max_lost`."""

    frame_id: int
    job_id: int
    frame: int
    attempt: int
    worker_id: str | None
    output: str
    failed: bool


def next_frame_query(frame_id: int | None = None, worker_id: str | None = None):
    """The next frame to claim: highest priority, then oldest job, then lowest frame, of jobs
    neither paused nor canceled (or only frame `frame_id`, if it is such a frame), and, for
    `worker_id`, not of a job that worker is blocked from. Row-locked ``FOR UPDATE OF frames
    SKIP LOCKED`` where the database has it (PostgreSQL), so concurrent claimers take
    different rows."""
    query = (sa.select(frames.c.id, frames.c.attempt)
             .join(jobs, jobs.c.id == frames.c.job_id)
             .where(frames.c.state == QUEUED, jobs.c.paused == sa.false(),
                    jobs.c.canceled == sa.false()))
    if frame_id is not None:
        query = query.where(frames.c.id == frame_id)
    if worker_id is not None:
        query = query.where(~sa.exists().where(
            worker_failures.c.worker_id == worker_id,
            worker_failures.c.job_id == frames.c.job_id,
            worker_failures.c.blocked_at.is_not(None)))
    return (query.order_by(jobs.c.priority.desc(), jobs.c.id, frames.c.frame)
            .limit(1).with_for_update(of=frames, skip_locked=True))


def job_state(job, counts: dict[str, int]) -> str:
    """A job's state from its flags and its frames' states."""
    total = sum(counts.values())
    if job.canceled:
        return "canceled"
    if counts.get(SUCCEEDED, 0) == total:
        return "succeeded"
    active = counts.get(QUEUED, 0) + counts.get(RUNNING, 0)
    if active == 0:
        return "failed" if counts.get(FAILED, 0) else "canceled"
    if job.paused:
        return "paused"
    return "running" if counts.get(RUNNING, 0) else "queued"


class JobStore:
    """The service's state behind one SQLAlchemy engine. Safe to share between threads; every
    process (API, each worker) opens its own."""

    def __init__(self, url: str, *, clock: Callable[[], float] | None = None,
                 max_lost: int = 3, max_retries: int = 1, block_after: int = 3):
        url = normalize_url(url)
        self.url = url
        self.max_lost = max_lost
        self.max_retries = max_retries
        self.block_after = block_after  # 0: never block a worker
        self.sqlite = url.startswith("sqlite")
        self.postgresql = url.startswith("postgresql")
        # The database's clock on PostgreSQL (unless a test gives a fake one); else ours.
        self.db_clock = clock is None and self.postgresql
        self.clock = clock or time.time
        if self.sqlite:
            database = sa.engine.make_url(url).database
            if database and database != ":memory:":
                Path(database).parent.mkdir(parents=True, exist_ok=True)
            # A generous busy timeout: writers queue on SQLite's one write lock.
            self.engine = sa.create_engine(url, connect_args={"timeout": 60,
                                                              "check_same_thread": False})
            self._sqlite_transactions(self.engine)
            metadata.create_all(self.engine)
            with self._write() as conn:
                self._add_missing_columns(conn)
        elif self.postgresql:
            self.engine = sa.create_engine(url, pool_pre_ping=True, pool_size=4,
                                           max_overflow=8, pool_recycle=1800)
            self._postgresql_sessions(self.engine)
            self._create_postgresql_tables()
        else:
            self.engine = sa.create_engine(url, pool_pre_ping=True)
            metadata.create_all(self.engine)
            with self._write() as conn:
                self._add_missing_columns(conn)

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

    # Any number, the same in every process: serializes table creation (serve and its
    # workers start at once against an empty database).
    _CREATE_LOCK = 0x77617270  # "warp"

    def _create_postgresql_tables(self) -> None:
        with self.engine.begin() as conn:
            schema = conn.execute(sa.text("SELECT current_schema()")).scalar()
            if schema is None:
                path = conn.execute(sa.text("SHOW search_path")).scalar()
                raise ValueError(f"database {redact_url(self.url)}: no schema of search_path "
                                 f"{path!r} exists (create it, or name another with "
                                 "?options=-csearch_path%3DNAME)")
            conn.execute(sa.text("SELECT pg_advisory_xact_lock(:key)"),
                         {"key": self._CREATE_LOCK})
            metadata.create_all(conn)
            self._add_missing_columns(conn)

    @staticmethod
    def _add_missing_columns(conn) -> None:
        """Add `ADDED_COLUMNS` to tables an older warpshade created without them."""
        inspector = sa.inspect(conn)
        for table_name, column_name in ADDED_COLUMNS:
            present = {c["name"] for c in inspector.get_columns(table_name)}
            if column_name in present:
                continue
            column = metadata.tables[table_name].c[column_name]
            kind = column.type.compile(dialect=conn.dialect)
            conn.execute(sa.text(f"ALTER TABLE {table_name} ADD COLUMN {column_name} {kind}"))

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

    def _write(self):
        return self.engine.execution_options(write=True).begin()

    def _read(self):
        return self.engine.begin()

    def close(self) -> None:
        self.engine.dispose()

    # -- scenes -------------------------------------------------------------------------

    def add_scene(self, scene_id: str, filename: str, fmt: str, size: int) -> None:
        try:
            with self._write() as conn:
                if conn.execute(sa.select(scenes.c.id).where(scenes.c.id == scene_id)).first():
                    return  # content-addressed: the same bytes are the same scene
                conn.execute(scenes.insert().values(id=scene_id, filename=filename, format=fmt,
                                                    size=size, created_at=self._now(conn)))
        except sa.exc.IntegrityError:
            pass  # the same upload, committed by another request in between

    def scene(self, scene_id: str):
        with self._read() as conn:
            return conn.execute(sa.select(scenes).where(scenes.c.id == scene_id)).first()

    # -- jobs ---------------------------------------------------------------------------

    def create_job(self, spec) -> int:
        """Insert a job (a `jobs.JobSpec`) and one queued task per frame; returns the job id.
        Raises Conflict when a frame's output path belongs to another job."""
        try:
            with self._write() as conn:
                now = self._now(conn)
                job_id = conn.execute(jobs.insert().values(
                    name=spec.name, scene=spec.scene, scene_path=spec.scene_path,
                    render=spec.render, output=spec.output, priority=spec.priority,
                    paused=spec.paused, canceled=False,
                    created_at=now)).inserted_primary_key[0]
                outputs = [spec.output_path(job_id, f) for f in spec.frames]
                taken = conn.execute(sa.select(frames.c.output, frames.c.job_id)
                                     .where(frames.c.output.in_(outputs)).limit(1)).first()
                if taken:
                    raise Conflict(f"output: {taken.output} already belongs to job "
                                   f"{taken.job_id}")
                conn.execute(frames.insert(), [
                    {"job_id": job_id, "frame": f, "state": QUEUED, "attempt": 0, "lost": 0,
                     "failures": 0, "output": out} for f, out in zip(spec.frames, outputs)])
        except sa.exc.IntegrityError:
            # Two jobs naming the same outputs, submitted at the same moment (PostgreSQL:
            # neither saw the other's uncommitted frames): the unique index refused one.
            raise Conflict("output: another job submitted at the same time owns these "
                           "outputs") from None
        return job_id

    def job(self, job_id: int):
        with self._read() as conn:
            row = conn.execute(sa.select(jobs).where(jobs.c.id == job_id)).first()
        if row is None:
            raise NotFound(f"job {job_id}: no such job")
        return row

    def frame_counts(self, job_ids=None) -> dict[int, dict[str, int]]:
        query = sa.select(frames.c.job_id, frames.c.state, sa.func.count()).group_by(
            frames.c.job_id, frames.c.state)
        if job_ids is not None:
            query = query.where(frames.c.job_id.in_(list(job_ids)))
        counts: dict[int, dict[str, int]] = {}
        with self._read() as conn:
            for job_id, state, count in conn.execute(query):
                counts.setdefault(job_id, {})[state] = count
        return counts

    def list_jobs(self, limit: int, state: str | None = None) -> list[tuple[object, dict]]:
        """(job row, frame counts by state), newest first."""
        with self._read() as conn:
            rows = conn.execute(sa.select(jobs).order_by(jobs.c.id.desc()).limit(limit)).all()
        counts = self.frame_counts([r.id for r in rows])
        listed = [(r, counts.get(r.id, {})) for r in rows]
        if state is not None:
            listed = [(r, c) for r, c in listed if job_state(r, c) == state]
        return listed

    def frames_of(self, job_id: int):
        self.job(job_id)
        with self._read() as conn:
            return conn.execute(sa.select(frames).where(frames.c.job_id == job_id)
                                .order_by(frames.c.frame)).all()

    def frame(self, job_id: int, frame: int):
        with self._read() as conn:
            row = conn.execute(sa.select(frames).where(frames.c.job_id == job_id,
                                                       frames.c.frame == frame)).first()
        if row is None:
            self.job(job_id)
            raise NotFound(f"job {job_id}: no frame {frame}")
        return row

    def attempts_of(self, frame_id: int):
        with self._read() as conn:
            return conn.execute(sa.select(attempts).where(attempts.c.frame_id == frame_id)
                                .order_by(attempts.c.attempt)).all()

    def cancel(self, job_id: int) -> None:
        """Cancel every queued and running frame; a running render stops at its worker's next
        heartbeat (the renewal finds the frame no longer running under its attempt)."""
        with self._write() as conn:
            self._locked_job(conn, job_id)
            now = self._now(conn)
            conn.execute(jobs.update().where(jobs.c.id == job_id)
                         .values(canceled=True, finished_at=now))
            conn.execute(frames.update().where(frames.c.job_id == job_id,
                                               frames.c.state.in_([QUEUED, RUNNING]))
                         .values(state=CANCELED, lease_expires=None, worker_id=None,
                                 finished_at=now))

    def set_paused(self, job_id: int, paused: bool) -> None:
        """Pause: no new frame of the job is claimed (running ones finish). Resume: undo."""
        with self._write() as conn:
            job = self._locked_job(conn, job_id)
            if job.canceled:
                raise Conflict(f"job {job_id}: is canceled (retry it to run it again)")
            conn.execute(jobs.update().where(jobs.c.id == job_id).values(paused=paused))

    def retry(self, job_id: int) -> int:
        """Queue the job's failed and canceled frames again, with fresh retry budgets, and
        lift a cancel. Blocked workers stay blocked (restart a fixed worker to lift its
        blocks). Returns how many frames were queued."""
        with self._write() as conn:
            self._locked_job(conn, job_id)
            count = conn.execute(frames.update().where(
                frames.c.job_id == job_id, frames.c.state.in_([FAILED, CANCELED])).values(
                state=QUEUED, lost=0, failures=0, error=None, finished_at=None)).rowcount
            # Still finished when nothing was queued again (every frame had succeeded).
            conn.execute(jobs.update().where(jobs.c.id == job_id).values(
                canceled=False, **({"finished_at": None} if count else {})))
        return count

    def _locked_job(self, conn, job_id: int):
        row = conn.execute(sa.select(jobs).where(jobs.c.id == job_id)
                           .with_for_update(key_share=True)).first()
        if row is None:
            raise NotFound(f"job {job_id}: no such job")
        return row

    # -- leases -------------------------------------------------------------------------

    def claim(self, worker_id: str, lease_ttl: float, swept: list[Swept] | None = None,
              frame_id: int | None = None) -> Claim | None:
        """Lease the next frame to `worker_id`: highest job priority first, then the oldest
        job, then the lowest frame; skip paused and canceled jobs, and jobs `worker_id` is
        blocked from. With `frame_id`, only that frame, if it is queued and its job runnable
        and not blocked for this worker ("try to advance frame X"). Expired
        leases are swept first, in the same transaction (appended to `swept` when given).
        Returns None when there is nothing to claim."""
        with self._write() as conn:
            now = self._now(conn)
            expired = self._sweep(conn, now)
            candidate = conn.execute(next_frame_query(frame_id, worker_id)).first()
            claimed = 0
            if candidate is not None:
                attempt = candidate.attempt + 1
                expires = now + lease_ttl
                claimed = conn.execute(frames.update().where(
                    frames.c.id == candidate.id, frames.c.state == QUEUED,
                    frames.c.attempt == candidate.attempt).values(
                    state=RUNNING, attempt=attempt, worker_id=worker_id, lease_expires=expires,
                    progress=0.0, started_at=now, finished_at=None)).rowcount
            if claimed == 1:
                conn.execute(attempts.insert().values(frame_id=candidate.id, attempt=attempt,
                                                      worker_id=worker_id, state="running",
                                                      started_at=now, log=""))
                conn.execute(workers.update().where(workers.c.id == worker_id).values(
                    state="rendering", frame_id=candidate.id, last_heartbeat=now))
                row = conn.execute(
                    sa.select(frames.c.job_id, frames.c.frame, frames.c.output,
                              jobs.c.scene_path, jobs.c.render)
                    .join(jobs, jobs.c.id == frames.c.job_id)
                    .where(frames.c.id == candidate.id)).one()
        if swept is not None:  # only what committed
            swept.extend(expired)
        if claimed != 1:
            return None
        return Claim(frame_id=candidate.id, job_id=row.job_id, frame=row.frame,
                     attempt=attempt, scene_path=row.scene_path, render=row.render,
                     output=row.output, lease_expires=expires)

    def renew(self, claim: Claim, worker_id: str, lease_ttl: float, log: str | None = None,
              progress: float | None = None) -> bool:
        """Extend the lease (a heartbeat), recording the render's progress and the log so far.
        False when the frame is no longer running under this attempt (canceled, swept,
        re-queued): the worker must stop and publish nothing."""
        with self._write() as conn:
            now = self._now(conn)
            ok = conn.execute(frames.update().where(
                frames.c.id == claim.frame_id, frames.c.attempt == claim.attempt,
                frames.c.state == RUNNING).values(lease_expires=now + lease_ttl,
                                                  progress=progress)).rowcount == 1
            if log is not None:
                conn.execute(self._attempt(claim).values(log=log))
            conn.execute(workers.update().where(workers.c.id == worker_id)
                         .values(last_heartbeat=now))
        return ok

    def publish(self, claim: Claim, size: int, sha256: str, seconds: float, log: str,
                rays: int | None = None, trace_seconds: float | None = None) -> bool:
        """Commit "succeeded" for this attempt only. True: the caller now renames its file
        into place. False: the attempt was superseded; the caller must discard its file.
        `rays` traced in `trace_seconds` are recorded for the metrics."""
        with self._write() as conn:
            self._lock_job(conn, claim.job_id)
            now = self._now(conn)
            ok = conn.execute(frames.update().where(
                frames.c.id == claim.frame_id, frames.c.attempt == claim.attempt,
                frames.c.state == RUNNING).values(
                state=SUCCEEDED, size=size, sha256=sha256, seconds=seconds, error=None,
                lost=0, worker_id=None, lease_expires=None, progress=1.0,
                finished_at=now)).rowcount == 1
            conn.execute(self._attempt(claim).values(
                state="succeeded" if ok else self._superseded_state(conn, claim),
                finished_at=now, log=log))
            if ok:
                self._finish_job_if_done(conn, claim.job_id, now)
                if rays is not None and trace_seconds is not None:
                    conn.execute(renders.insert().values(
                        frame_id=claim.frame_id, attempt=claim.attempt,
                        worker_id=self._attempt_worker(conn, claim), rays=rays,
                        trace_seconds=trace_seconds, seconds=seconds, finished_at=now))
        return ok

    @staticmethod
    def _attempt_worker(conn, claim: Claim):
        return conn.execute(sa.select(attempts.c.worker_id).where(
            attempts.c.frame_id == claim.frame_id, attempts.c.attempt == claim.attempt)).scalar()

    def fail(self, claim: Claim, error: str, log: str, retryable: bool) -> str | None:
        """Record an attempt's error. A retryable (internal) error re-queues the frame while
        its retry budget lasts; otherwise the frame fails with `error`. A retryable error
        also counts against the attempt's worker for this job: at `block_after` of them the
        worker is blocked from the job (a line saying so ends the attempt's log). Returns
        the frame's new state, or None when the attempt was superseded."""
        with self._write() as conn:
            self._lock_job(conn, claim.job_id)
            now = self._now(conn)
            row = conn.execute(sa.select(frames.c.failures).where(
                frames.c.id == claim.frame_id, frames.c.attempt == claim.attempt,
                frames.c.state == RUNNING).with_for_update(key_share=True)).first()
            if row is None:
                conn.execute(self._attempt(claim).values(
                    state=self._superseded_state(conn, claim), finished_at=now, error=error,
                    log=log))
                return None
            again = retryable and row.failures < self.max_retries
            state = QUEUED if again else FAILED
            conn.execute(frames.update().where(frames.c.id == claim.frame_id).values(
                state=state, failures=row.failures + 1, error=error, worker_id=None,
                lease_expires=None, finished_at=None if again else now))
            conn.execute(self._attempt(claim).values(state="failed", finished_at=now,
                                                     error=error, log=log))
            if retryable:  # worker-failure rows come last (lock order)
                blocked = self._count_failure(conn, self._attempt_worker(conn, claim),
                                              claim.job_id, error, now)
                if blocked:
                    conn.execute(self._attempt(claim).values(
                        log=f"{log}{log_stamp(now)} {blocked}\n"))
            if not again:
                self._finish_job_if_done(conn, claim.job_id, now)
        return state

    def _count_failure(self, conn, worker_id: str, job_id: int, error: str,
                       now: float) -> str | None:
        """Count one internal error of `worker_id` on `job_id` (the caller holds the job's
        row, so no other transaction changes this row meanwhile). Returns the log line when
        this failure blocks the worker from the job."""
        row = conn.execute(sa.select(worker_failures.c.failures, worker_failures.c.blocked_at)
                           .where(worker_failures.c.worker_id == worker_id,
                                  worker_failures.c.job_id == job_id)).first()
        count = (row.failures if row else 0) + 1
        blocks = (self.block_after > 0 and count >= self.block_after
                  and (row is None or row.blocked_at is None))
        values = dict(failures=count, last_error=error)
        if blocks:
            values["blocked_at"] = now
        if row is None:
            conn.execute(worker_failures.insert().values(worker_id=worker_id, job_id=job_id,
                                                         **values))
        else:
            conn.execute(worker_failures.update().where(
                worker_failures.c.worker_id == worker_id,
                worker_failures.c.job_id == job_id).values(**values))
        if not blocks:
            return None
        message = (f"worker {worker_id} is now blocked from job {job_id}: {count} of its "
                   f"attempts failed (block after {self.block_after}); other workers take "
                   "the job's frames")
        log.warning("%s", message)
        return message

    def release(self, claim: Claim, log: str) -> bool:
        """A worker that stops (SIGTERM) hands its frame back; this costs no retry budget."""
        with self._write() as conn:
            now = self._now(conn)
            ok = conn.execute(frames.update().where(
                frames.c.id == claim.frame_id, frames.c.attempt == claim.attempt,
                frames.c.state == RUNNING).values(
                state=QUEUED, worker_id=None, lease_expires=None)).rowcount == 1
            conn.execute(self._attempt(claim).values(
                state="released" if ok else self._superseded_state(conn, claim),
                finished_at=now, log=log))
        return ok

    def end_superseded(self, claim: Claim, log: str) -> None:
        """Close the record of an attempt that stopped because its lease was taken away."""
        with self._write() as conn:
            conn.execute(self._attempt(claim).values(
                state=self._superseded_state(conn, claim), finished_at=self._now(conn),
                log=log))

    def _attempt(self, claim: Claim):
        return attempts.update().where(attempts.c.frame_id == claim.frame_id,
                                       attempts.c.attempt == claim.attempt)

    @staticmethod
    def _lock_job(conn, job_id: int) -> None:
        """Hold the job's row until commit (first, before any of its frames: lock order).
        ``FOR NO KEY UPDATE``: these locks exclude each other, but not the key-share lock a
        frame update's foreign-key check may take on the job, which would close a cycle."""
        conn.execute(sa.select(jobs.c.id).where(jobs.c.id == job_id)
                     .with_for_update(key_share=True))

    @staticmethod
    def _superseded_state(conn, claim: Claim) -> str:
        """Why an attempt lost its frame: swept (lost) or canceled under it (stopped)."""
        current = conn.execute(sa.select(attempts.c.state).where(
            attempts.c.frame_id == claim.frame_id, attempts.c.attempt == claim.attempt)).scalar()
        return "lost" if current == "lost" else "stopped"

    def sweep(self) -> list[Swept]:
        """Send frames whose lease expired back to the queue (or fail them after `max_lost`
        losses in a row). Claims sweep too; `serve` also sweeps on a timer."""
        with self._write() as conn:
            return self._sweep(conn, self._now(conn))

    def _sweep(self, conn, now: float) -> list[Swept]:
        # Read without locks, then change each row fenced by its attempt, state and lease:
        # a lease renewed in between (or swept by another sweeper) is left alone. Rows are
        # taken in id order, after the jobs of frames about to fail (lock order).
        expired = conn.execute(sa.select(frames.c.id, frames.c.attempt, frames.c.lost,
                                         frames.c.worker_id, frames.c.job_id, frames.c.frame,
                                         frames.c.output)
                               .where(frames.c.state == RUNNING, frames.c.lease_expires < now)
                               .order_by(frames.c.id)).all()
        for job_id in sorted({r.job_id for r in expired if r.lost + 1 >= self.max_lost}):
            self._lock_job(conn, job_id)
        swept = []
        for row in expired:
            lost = row.lost + 1
            failed = lost >= self.max_lost
            values = dict(state=QUEUED, lost=lost, worker_id=None, lease_expires=None)
            if failed:
                values.update(state=FAILED, finished_at=now, error=(
                    f"lost its worker {lost} times in a row (the worker died or stopped "
                    f"heartbeating while rendering this frame; last: {row.worker_id})"))
            changed = conn.execute(frames.update().where(
                frames.c.id == row.id, frames.c.attempt == row.attempt,
                frames.c.state == RUNNING, frames.c.lease_expires < now).values(
                **values)).rowcount
            if not changed:
                continue
            conn.execute(attempts.update().where(
                attempts.c.frame_id == row.id, attempts.c.attempt == row.attempt).values(
                state="lost", finished_at=now,
                error=f"lease expired: no heartbeat from {row.worker_id}"))
            if failed:
                self._finish_job_if_done(conn, row.job_id, now)
            swept.append(Swept(row.id, row.job_id, row.frame, row.attempt, row.worker_id,
                               row.output, failed))
        return swept

    def _finish_job_if_done(self, conn, job_id: int, now: float) -> None:
        """Stamp the job finished when no frame is queued or running (the caller holds the
        job's row)."""
        active = conn.execute(sa.select(sa.func.count()).where(
            frames.c.job_id == job_id, frames.c.state.in_([QUEUED, RUNNING]))).scalar()
        if active == 0:
            conn.execute(jobs.update().where(jobs.c.id == job_id, jobs.c.finished_at.is_(None))
                         .values(finished_at=now))

    def fail_unclaimable(self, lease_ttl: float) -> list[tuple[int, int, str]]:
        """Fail the queued frames of every runnable job that every live worker (heartbeat
        within `lease_ttl`, not stopped) is blocked from: nobody would ever claim them.
        With no live worker at all nothing fails (frames wait for workers). Returns (job,
        frame, error) of each frame failed. `serve`'s sweeper calls this every sweep."""
        with self._write() as conn:
            now = self._now(conn)
            live = set(conn.execute(sa.select(workers.c.id).where(
                workers.c.state != "stopped",
                workers.c.last_heartbeat >= now - lease_ttl)).scalars())
            if not live:
                return []
            waiting = sorted(set(conn.execute(
                sa.select(frames.c.job_id).join(jobs, jobs.c.id == frames.c.job_id).where(
                    frames.c.state == QUEUED, jobs.c.paused == sa.false(),
                    jobs.c.canceled == sa.false())).scalars()))
            blocks: dict[int, list] = {}
            if waiting:
                for row in conn.execute(sa.select(worker_failures).where(
                        worker_failures.c.job_id.in_(waiting),
                        worker_failures.c.blocked_at.is_not(None),
                        worker_failures.c.worker_id.in_(sorted(live)))
                        .order_by(worker_failures.c.worker_id)):
                    blocks.setdefault(row.job_id, []).append(row)
            failed = []
            for job_id in waiting:
                blocked = blocks.get(job_id, [])
                if {b.worker_id for b in blocked} != live:
                    continue
                who = "; ".join(f"{b.worker_id} ({b.failures} failed attempts, last: "
                                f"{b.last_error[:QUOTED_ERROR]})" for b in blocked)
                error = (f"not rendered: every live worker is blocked from job {job_id}: "
                         f"{who}; start a worker that can render it, then retry the job")
                self._lock_job(conn, job_id)
                numbers = conn.execute(
                    frames.update().where(frames.c.job_id == job_id,
                                          frames.c.state == QUEUED)
                    .values(state=FAILED, error=error, finished_at=now)
                    .returning(frames.c.frame)).scalars().all()
                self._finish_job_if_done(conn, job_id, now)
                failed.extend((job_id, n, error) for n in sorted(numbers))
        for job_id, frame, error in failed:
            log.warning("job %s frame %s: %s", job_id, frame, error)
        return failed

    # -- published outputs --------------------------------------------------------------

    def check_outputs(self, outputs_dir: Path, grace: float, job_id: int | None = None) -> list[tuple[int, int, str]]:
        """Re-queue every succeeded frame whose file is missing or whose size or sha256
        differs from the record. Frames published less than `grace` seconds ago are left
        alone (their worker may be between its commit and its rename); after that, a missing
        file whose published bytes wait under the attempt's temporary name (its worker died
        between the two) is renamed instead, and other temporary files of the attempt are
        removed. Returns (job, frame, reason) of each frame re-queued."""
        with self._read() as conn:
            now = self._now(conn)
            query = sa.select(frames.c.id, frames.c.job_id, frames.c.frame, frames.c.output,
                              frames.c.size, frames.c.sha256, frames.c.attempt).where(
                frames.c.state == SUCCEEDED, frames.c.finished_at < now - grace)
            if job_id is not None:
                query = query.where(frames.c.job_id == job_id)
            published = conn.execute(query).all()
        bad = []
        for row in published:  # hashing happens outside any transaction
            path = Path(outputs_dir) / row.output
            if not path.is_file():
                if finish_rename(path, row.attempt, row.size, row.sha256) is not None:
                    log.warning("job %s frame %s: its worker died before renaming the "
                                "published file; renamed", row.job_id, row.frame)
                    continue
                remove_partial_outputs(path, row.attempt)
                bad.append((row, "output missing"))
                continue
            size, digest = sha256_file(path)
            if (size, digest) != (row.size, row.sha256):
                bad.append((row, f"output changed (size {size}, sha256 {digest[:12]}, "
                                 f"recorded {row.size}, {row.sha256[:12]})"))
        requeued = []
        with self._write() as conn:
            for row, reason in sorted(bad, key=lambda b: (b[0].job_id, b[0].id)):
                self._lock_job(conn, row.job_id)
                changed = conn.execute(frames.update().where(
                    frames.c.id == row.id, frames.c.state == SUCCEEDED,
                    frames.c.attempt == row.attempt, frames.c.sha256 == row.sha256).values(
                    state=QUEUED, size=None, sha256=None, finished_at=None,
                    error=f"{reason}; re-queued")).rowcount
                if changed:
                    conn.execute(jobs.update().where(jobs.c.id == row.job_id)
                                 .values(finished_at=None))
                    requeued.append((row.job_id, row.frame, reason))
        return requeued

    # -- workers ------------------------------------------------------------------------

    def register_worker(self, worker_id: str, host: str, pid: int,
                        capabilities: dict | None = None) -> None:
        """A worker starts: its host, pid and what it renders with (`worker.capabilities`)."""
        with self._write() as conn:
            now = self._now(conn)
            conn.execute(workers.insert().values(id=worker_id, host=host, pid=pid, state="idle",
                                                 started_at=now, last_heartbeat=now,
                                                 capabilities=capabilities))

    def worker_heartbeat(self, worker_id: str) -> None:
        """The worker is alive (whatever it is doing)."""
        with self._write() as conn:
            conn.execute(workers.update().where(workers.c.id == worker_id).values(
                last_heartbeat=self._now(conn)))

    def runnable_frames(self, job_id: int | None = None) -> list[tuple[int, int]]:
        """(frame id, job priority) of every queued frame of a job neither paused nor
        canceled, in claim order."""
        query = (sa.select(frames.c.id, jobs.c.priority)
                 .join(jobs, jobs.c.id == frames.c.job_id)
                 .where(frames.c.state == QUEUED, jobs.c.paused == sa.false(),
                        jobs.c.canceled == sa.false())
                 .order_by(jobs.c.priority.desc(), jobs.c.id, frames.c.frame))
        if job_id is not None:
            query = query.where(frames.c.job_id == job_id)
        with self._read() as conn:
            return [(r.id, r.priority) for r in conn.execute(query)]

    def worker_idle(self, worker_id: str) -> None:
        with self._write() as conn:
            conn.execute(workers.update().where(workers.c.id == worker_id).values(
                state="idle", frame_id=None, last_heartbeat=self._now(conn)))

    def worker_stopped(self, worker_id: str) -> None:
        with self._write() as conn:
            conn.execute(workers.update().where(workers.c.id == worker_id).values(
                state="stopped", frame_id=None, last_heartbeat=self._now(conn)))

    def metrics(self, buckets, window: float) -> dict:
        """What GET /metrics serves: queue depth, frames by state, a histogram (cumulative
        counts at each bucket bound, then +Inf) of published frames' seconds, rays traced
        in all and per trace second over the last `window` seconds."""
        runnable = (sa.select(sa.func.count()).select_from(frames.join(
            jobs, jobs.c.id == frames.c.job_id)).where(
            frames.c.state == QUEUED, jobs.c.paused == sa.false(),
            jobs.c.canceled == sa.false()))
        done = frames.c.state == SUCCEEDED
        histogram = sa.select(
            *[sa.func.coalesce(sa.func.sum(sa.case((frames.c.seconds <= le, 1), else_=0)), 0)
              for le in buckets],
            sa.func.count(), sa.func.coalesce(sa.func.sum(frames.c.seconds), 0.0)).where(
            done, frames.c.seconds.is_not(None))
        with self._read() as conn:
            now = self._now(conn)
            depth = conn.execute(runnable).scalar()
            by_state = dict(conn.execute(sa.select(frames.c.state, sa.func.count())
                                         .group_by(frames.c.state)).all())
            *counts, total, seconds_sum = conn.execute(histogram).one()
            rays_total = conn.execute(sa.select(
                sa.func.coalesce(sa.func.sum(renders.c.rays), 0))).scalar()
            recent_rays, recent_seconds = conn.execute(sa.select(
                sa.func.coalesce(sa.func.sum(renders.c.rays), 0),
                sa.func.coalesce(sa.func.sum(renders.c.trace_seconds), 0.0)).where(
                renders.c.finished_at >= now - window)).one()
        return {"queue_depth": int(depth), "frames": {k: int(v) for k, v in by_state.items()},
                "render_seconds": {"buckets": [int(c) for c in counts] + [int(total)],
                                   "count": int(total), "sum": float(seconds_sum)},
                "rays_total": int(rays_total),
                "rays_per_second": (float(recent_rays) / float(recent_seconds)
                                    if recent_seconds else 0.0)}

    def list_workers(self, lease_ttl: float, include_stopped: bool = False) -> list[dict]:
        """Workers with their current frame, capabilities and the jobs they are blocked
        from; one silent for longer than a lease is "lost"."""
        query = (sa.select(workers, frames.c.job_id, frames.c.frame)
                 .outerjoin(frames, frames.c.id == workers.c.frame_id)
                 .order_by(workers.c.started_at, workers.c.id))
        if not include_stopped:
            query = query.where(workers.c.state != "stopped")
        with self._read() as conn:
            now = self._now(conn)
            rows = conn.execute(query).all()
            blocked: dict[str, list[int]] = {}
            for worker_id, job_id in conn.execute(
                    sa.select(worker_failures.c.worker_id, worker_failures.c.job_id)
                    .where(worker_failures.c.blocked_at.is_not(None))
                    .order_by(worker_failures.c.job_id)):
                blocked.setdefault(worker_id, []).append(job_id)
        listed = []
        for r in rows:
            state = r.state
            if state != "stopped" and now - r.last_heartbeat > lease_ttl:
                state = "lost"
            listed.append({"id": r.id, "host": r.host, "pid": r.pid, "state": state,
                           "job": r.job_id, "frame": r.frame, "started_at": r.started_at,
                           "last_heartbeat": r.last_heartbeat,
                           "capabilities": r.capabilities or {},
                           "blocked_jobs": blocked.get(r.id, [])})
        return listed


def open_store(settings) -> JobStore:
    """The store a `ServiceSettings` names (creating DIR and the tables when new)."""
    from warpshade.errors import WarpshadeError

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    try:
        return JobStore(settings.db_url, max_lost=settings.max_lost,
                        max_retries=settings.max_retries, block_after=settings.block_after)
    except (sa.exc.OperationalError, sa.exc.ProgrammingError, ValueError) as error:
        reason = str(getattr(error, "orig", None) or error).strip().splitlines()[0]
        raise WarpshadeError(f"--db {redact_url(settings.db_url)}: cannot open the job "
                             f"store: {reason}") from None
