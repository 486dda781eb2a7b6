"""What `serve`'s sweeper runs, every half lease: expired leases back to the queue (claims
sweep too, in their own transaction), the queued frames no live worker may claim failed, and
published frames whose file went missing or changed queued again (`outputs` checks the
files). Every change is fenced as the leases' are, and takes its locks in `locks`' order."""
from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import sqlalchemy as sa

from .. import outputs
from .database import Database
from .locks import finish_job_if_done, lock_job
from .schema import (FAILED, QUEUED, RUNNING, SUCCEEDED, attempts, frames, jobs,
                     worker_failures, workers)

log = logging.getLogger("warpshade.service")

# How much of a worker's last error a block's message quotes.
QUOTED_ERROR = 200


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


def sweep_expired(conn, now: float, max_lost: int) -> list[Swept]:
    """Send frames whose lease expired before `now` back to the queue, or fail them at
    `max_lost` losses in a row; returns what changed."""
    # Read without locks, then change each row fenced by its attempt, state and lease:
    # a lease renewed in between (or swept by another sweeper) is left alone. Rows are
    # taken in id order, after the jobs of frames about to fail (lock order).
    expired = conn.execute(sa.select(frames.c.id, frames.c.attempt, frames.c.lost,
                                     frames.c.worker_id, frames.c.job_id, frames.c.frame,
                                     frames.c.output)
                           .where(frames.c.state == RUNNING, frames.c.lease_expires < now)
                           .order_by(frames.c.id)).all()
    for job_id in sorted({r.job_id for r in expired if r.lost + 1 >= max_lost}):
        lock_job(conn, job_id)
    swept = []
    for row in expired:
        lost = row.lost + 1
        failed = lost >= max_lost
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
            finish_job_if_done(conn, row.job_id, now)
        swept.append(Swept(row.id, row.job_id, row.frame, row.attempt, row.worker_id,
                           row.output, failed))
    return swept


class Sweeps(Database):
    """The sweeper's passes over the store (see the module)."""

    max_lost: int  # leases lost in a row that fail a frame (set by JobStore)

    def sweep(self) -> list[Swept]:
        """Send frames whose lease expired back to the queue (or fail them after `max_lost`
        losses in a row). Claims sweep too; `serve` also sweeps on a timer."""
        with self._write() as conn:
            return sweep_expired(conn, self._now(conn), self.max_lost)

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
                lock_job(conn, job_id)
                numbers = conn.execute(
                    frames.update().where(frames.c.job_id == job_id,
                                          frames.c.state == QUEUED)
                    .values(state=FAILED, error=error, finished_at=now)
                    .returning(frames.c.frame)).scalars().all()
                finish_job_if_done(conn, job_id, now)
                failed.extend((job_id, n, error) for n in sorted(numbers))
        for job_id, frame, error in failed:
            log.warning("job %s frame %s: %s", job_id, frame, error)
        return failed

    def check_outputs(self, outputs_dir: Path, grace: float,
                      job_id: int | None = None) -> list[tuple[int, int, str]]:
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
        # Hashing happens outside any transaction.
        bad = outputs.check_published(Path(outputs_dir), published)
        requeued = []
        with self._write() as conn:
            for row, reason in sorted(bad, key=lambda b: (b[0].job_id, b[0].id)):
                lock_job(conn, row.job_id)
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
