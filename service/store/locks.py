"""The lock order, so concurrent PostgreSQL transactions never deadlock: a job row, then its
frame rows (in id order), then attempt rows, then worker rows, then worker-failure rows.
Whoever decides that a job is finished holds its job row (``FOR NO KEY UPDATE``), so two
workers publishing a job's last two frames at once cannot both miss it. SQLite's one write
lock (``BEGIN IMMEDIATE``) orders its transactions whole; the same statements run there."""
from __future__ import annotations

import sqlalchemy as sa

from ..errors import NotFound
from .schema import QUEUED, RUNNING, frames, jobs


def lock_job(conn, job_id: int) -> None:
    """Hold the job's row until commit (first, before any of its frames: lock order).
    ``FOR NO KEY UPDATE``: these locks exclude each other, but not the key-share lock a
    frame update's foreign-key check may take on the job, which would close a cycle."""
    conn.execute(sa.select(jobs.c.id).where(jobs.c.id == job_id)
                 .with_for_update(key_share=True))


def locked_job(conn, job_id: int):
    """The job's row, held until commit as `lock_job` holds it. Raises NotFound."""
    row = conn.execute(sa.select(jobs).where(jobs.c.id == job_id)
                       .with_for_update(key_share=True)).first()
    if row is None:
        raise NotFound(f"job {job_id}: no such job")
    return row


def finish_job_if_done(conn, job_id: int, now: float) -> None:
    """Stamp the job finished when no frame is queued or running (the caller holds the
    job's row)."""
    active = conn.execute(sa.select(sa.func.count()).where(
        frames.c.job_id == job_id, frames.c.state.in_([QUEUED, RUNNING]))).scalar()
    if active == 0:
        conn.execute(jobs.update().where(jobs.c.id == job_id, jobs.c.finished_at.is_(None))
                     .values(finished_at=now))
