"""Job control, what the API writes: scenes uploaded (content-addressed), jobs submitted
with one queued frame task per frame (once per Idempotency-Key while the key is younger
than `idempotency_ttl`), canceled, paused and resumed, and retried. Each is one
transaction; cancel, pause and retry hold the job's row first (`locks`)."""
from __future__ import annotations

from pathlib import PurePosixPath

import sqlalchemy as sa

from ..errors import Conflict
from .database import Database
from .locks import locked_job
from .schema import CANCELED, FAILED, QUEUED, RUNNING, frames, idempotency_keys, jobs, scenes


class Control(Database):
    """Scenes and jobs as the API changes them (see the module)."""

    def add_scene(self, scene_id: str, filename: str, fmt: str, size: int) -> None:
        try:
            with self._write() as conn:
                if conn.execute(sa.select(scenes.c.id).where(scenes.c.id == scene_id)).first():
                    return  # content-addressed: the same bytes are the same scene
                conn.execute(scenes.insert().values(id=scene_id, filename=filename, format=fmt,
                                                    size=size, created_at=self._now(conn)))
        except sa.exc.IntegrityError:
            pass  # the same upload, committed by another request in between

    def create_job(self, spec) -> int:
        """Insert a job (a `jobs.JobSpec`) and one queued task per frame; returns the job id.
        Raises Conflict when a frame's output path belongs to another job."""
        return self.submit_job(spec)[0]

    def submit_job(self, spec, key: str | None = None,
                   request_sha256: str | None = None) -> tuple[int, bool]:
        """`create_job` once per idempotency `key`: (job id, True) when this call created
        the job; (the job the key's first submit created, False) when the key is known with
        the same `request_sha256`. Raises Conflict for a known key with another request, or
        for outputs another job owns."""
        try:
            with self._write() as conn:
                now = self._now(conn)
                known = self._job_of_key(conn, key, request_sha256, now)
                if known is not None:
                    return known, False
                job_id = conn.execute(jobs.insert().values(
                    name=spec.name, scene=spec.scene, scene_path=spec.scene_path,
                    render=spec.render, output=spec.output, priority=spec.priority,
                    paused=spec.paused, canceled=False,
                    created_at=now)).inserted_primary_key[0]
                if key is not None:  # first, so a concurrent twin waits here, then fails
                    conn.execute(idempotency_keys.insert().values(
                        key=key, job_id=job_id, request_sha256=request_sha256,
                        created_at=now))
                outputs = [spec.output_path(job_id, f) for f in spec.frames]
                taken = conn.execute(sa.select(frames.c.output, frames.c.job_id)
                                     .where(frames.c.output.in_(outputs)).limit(1)).first()
                if taken:
                    raise Conflict(f"output: {taken.output} already belongs to job "
                                   f"{taken.job_id}")
                _check_folders(conn, outputs)
                conn.execute(frames.insert(), [
                    {"job_id": job_id, "frame": f, "state": QUEUED, "attempt": 0, "lost": 0,
                     "failures": 0, "output": out} for f, out in zip(spec.frames, outputs)])
        except sa.exc.IntegrityError:
            if key is not None:  # the same key, committed by a concurrent submit (PostgreSQL)
                with self._read() as conn:
                    known = self._job_of_key(conn, key, request_sha256, self._now(conn))
                if known is not None:
                    return known, False
            # Two jobs naming the same outputs, submitted at the same moment (PostgreSQL:
            # neither saw the other's uncommitted frames): the unique index refused one.
            raise Conflict("output: another job submitted at the same time owns these "
                           "outputs") from None
        return job_id, True

    def _job_of_key(self, conn, key: str | None, request_sha256: str | None,
                    now: float) -> int | None:
        """The job `key` names, None when the key is new or older than `idempotency_ttl`
        (an expired key the sweeper has not deleted yet is deleted here, in the submit's
        transaction, so the submit takes the key afresh). Raises Conflict for a live key
        with another request."""
        if key is None:
            return None
        row = conn.execute(sa.select(idempotency_keys).where(
            idempotency_keys.c.key == key)).first()
        if row is None:
            return None
        if row.created_at <= now - self.idempotency_ttl:
            conn.execute(idempotency_keys.delete().where(idempotency_keys.c.key == key,
                                                         idempotency_keys.c.created_at
                                                         == row.created_at))
            return None
        if row.request_sha256 != request_sha256:
            raise Conflict(f"Idempotency-Key: {key!r} was used for job {row.job_id}, "
                           "submitted with another request")
        return row.job_id

    def expire_idempotency_keys(self) -> int:
        """Forget the Idempotency-Keys older than `idempotency_ttl` (`serve`'s sweeper, every
        sweep); returns how many. Their jobs stay."""
        with self._write() as conn:
            cutoff = self._now(conn) - self.idempotency_ttl
            return conn.execute(idempotency_keys.delete().where(
                idempotency_keys.c.created_at <= cutoff)).rowcount

    def cancel(self, job_id: int) -> None:
        """Cancel every queued and running frame; a running render stops at its worker's next
        heartbeat (the renewal finds the frame no longer running under its attempt). A job
        with no frame queued or running (it succeeded or failed) is left as it is."""
        with self._write() as conn:
            locked_job(conn, job_id)
            active = conn.execute(sa.select(sa.func.count()).where(
                frames.c.job_id == job_id, frames.c.state.in_([QUEUED, RUNNING]))).scalar()
            if active == 0:
                return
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
            job = locked_job(conn, job_id)
            if job.canceled:
                raise Conflict(f"job {job_id}: is canceled (retry it to run it again)")
            conn.execute(jobs.update().where(jobs.c.id == job_id).values(paused=paused))

    def retry(self, job_id: int) -> int:
        """Queue the job's failed and canceled frames again, with fresh retry budgets, and
        lift a cancel. Blocked workers stay blocked (restart a fixed worker to lift its
        blocks). Returns how many frames were queued."""
        with self._write() as conn:
            locked_job(conn, job_id)
            count = conn.execute(frames.update().where(
                frames.c.job_id == job_id, frames.c.state.in_([FAILED, CANCELED])).values(
                state=QUEUED, lost=0, failures=0, error=None, finished_at=None)).rowcount
            # Still finished when nothing was queued again (every frame had succeeded).
            conn.execute(jobs.update().where(jobs.c.id == job_id).values(
                canceled=False, **({"finished_at": None} if count else {})))
        return count


def _check_folders(conn, outputs: list[str]) -> None:
    """A new frame's folder may not be another job's frame file, nor a new frame file another
    job's folder (the render would fail at its publish). Outputs end in .exr, so a frame file
    that is a folder of another shows as ".exr/" inside that other's path."""
    folders = sorted({str(p) for out in outputs for p in PurePosixPath(out).parents} - {"."})
    taken = conn.execute(sa.select(frames.c.output, frames.c.job_id)
                         .where(frames.c.output.in_(folders)).limit(1)).first()
    if taken:
        raise Conflict(f"output: {taken.output} is a frame of job {taken.job_id}, not a folder")
    new = set(outputs)
    for row in conn.execute(sa.select(frames.c.output, frames.c.job_id)
                            .where(sa.func.lower(frames.c.output).like("%.exr/%"))):
        inside = next((str(p) for p in PurePosixPath(row.output).parents if str(p) in new), None)
        if inside is not None:
            raise Conflict(f"output: {inside} is a folder of job {row.job_id}'s frames")
