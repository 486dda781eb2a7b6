"""Leases, the frame task's state machine as its worker drives it: claim (queued → running
under a new attempt number), renew (the heartbeat), publish (→ succeeded; resumable after a
database outage, see `Leases.publish`), fail (→ queued while the retry budget lasts, else
failed), release (→ queued, a stopping worker's hand-back) and the record of an attempt
that lost its frame. Expired leases are swept by `sweeps`.

Every change a worker makes to its frame is fenced by the frame's attempt number: ``UPDATE
frames ... WHERE id = :frame AND attempt = :attempt AND state = 'running'``. A worker whose
lease was swept, or whose job was canceled, changes nothing and learns so from the row count.
Locks are taken in the order `locks` states.

Blocking a bad worker (issue 5): every internal error a worker's render of a job raises is
counted per (worker, job) in ``worker_failures``; when the count reaches the worker's
`block_after`, the row is stamped ``blocked_at`` in the same transaction, and from then on
that worker's claims skip the job's frames (``NOT EXISTS`` in the claim query; the row locks,
lease and attempt fencing are unchanged). Other workers still take them. Scene errors do not
count: they fail their frame at once, and would fail the same way on any worker. A block
lasts as long as the worker (its id is one process's): a fixed machine restarts its worker.
When every live worker is blocked from a job, `Sweeps.fail_unclaimable` fails the job's
queued frames with an error naming the blocked workers, instead of leaving them queued for
nobody.
"""
from __future__ import annotations

import dataclasses
import logging
import time

import sqlalchemy as sa

from .database import Database
from .locks import finish_job_if_done, lock_job
from .schema import (FAILED, QUEUED, RUNNING, SUCCEEDED, attempts, frames, jobs, renders,
                     worker_failures, workers)
from .sweeps import Swept, sweep_expired

log = logging.getLogger("warpshade.service")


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


class Leases(Database):
    """Claim, renew, publish, fail and release a frame's lease (see the module)."""

    # The retry policy (set by JobStore): leases lost in a row that fail a frame, internal
    # errors retried per frame, internal errors of one worker on one job that block it.
    max_lost: int
    max_retries: int
    block_after: int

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
            expired = sweep_expired(conn, now, self.max_lost)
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
        `rays` traced in `trace_seconds` are recorded for the metrics.

        A publish may be tried again after the database went away (`Worker` does, keeping
        its whole file, `size` and `sha256` known). So it is True again when this attempt's
        publish of these bytes committed already (the first try's answer was lost with the
        connection); and it also commits when the attempt's lease was swept meanwhile (no
        heartbeat could renew it) but no other attempt has claimed the frame since: the
        frame is queued under this attempt's number, its attempt record "lost", and the file
        need not be rendered again. A frame canceled or claimed again is superseded."""
        with self._write() as conn:
            lock_job(conn, claim.job_id)
            now = self._now(conn)
            row = conn.execute(sa.select(frames.c.state, frames.c.attempt, frames.c.size,
                                         frames.c.sha256)
                               .where(frames.c.id == claim.frame_id)).one()
            if (row.attempt, row.state, row.size, row.sha256) == (claim.attempt, SUCCEEDED,
                                                                  size, sha256):
                return True  # an earlier try of this publish committed
            takes = [RUNNING]
            if row.state == QUEUED and self._attempt_state(conn, claim) == "lost":
                takes.append(QUEUED)  # swept while the database was away, not claimed since
            ok = conn.execute(frames.update().where(
                frames.c.id == claim.frame_id, frames.c.attempt == claim.attempt,
                frames.c.state.in_(takes)).values(
                state=SUCCEEDED, size=size, sha256=sha256, seconds=seconds, error=None,
                lost=0, worker_id=None, lease_expires=None, progress=1.0,
                finished_at=now)).rowcount == 1
            conn.execute(self._attempt(claim).values(
                state="succeeded" if ok else self._superseded_state(conn, claim),
                finished_at=now, log=log, **({"error": None} if ok else {})))
            if ok:
                finish_job_if_done(conn, claim.job_id, now)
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
            lock_job(conn, claim.job_id)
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
                finish_job_if_done(conn, claim.job_id, now)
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

    def release(self, claim: Claim, log: str, error: str | None = None) -> bool:
        """Hand the frame back to the queue at no cost to its retry budget or its worker's
        record: a worker that stops (SIGTERM), or, with `error`, one whose environment failed
        (the output volume full or failing: not the job's fault). The error stays on the
        frame until an attempt succeeds."""
        with self._write() as conn:
            now = self._now(conn)
            values = dict(state=QUEUED, worker_id=None, lease_expires=None)
            if error is not None:
                values["error"] = error
            ok = conn.execute(frames.update().where(
                frames.c.id == claim.frame_id, frames.c.attempt == claim.attempt,
                frames.c.state == RUNNING).values(**values)).rowcount == 1
            conn.execute(self._attempt(claim).values(
                state="released" if ok else self._superseded_state(conn, claim),
                finished_at=now, error=error, log=log))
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
    def _attempt_state(conn, claim: Claim) -> str | None:
        return conn.execute(sa.select(attempts.c.state).where(
            attempts.c.frame_id == claim.frame_id, attempts.c.attempt == claim.attempt)).scalar()

    @classmethod
    def _superseded_state(cls, conn, claim: Claim) -> str:
        """Why an attempt lost its frame: swept (lost) or canceled under it (stopped)."""
        return "lost" if cls._attempt_state(conn, claim) == "lost" else "stopped"
