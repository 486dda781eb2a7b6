"""What the API and GET /metrics read: scenes, jobs with their frame counts and states,
frames, attempts, the runnable frames in claim order, and the numbers the metrics serve.
Reads take no locks."""
from __future__ import annotations

import sqlalchemy as sa

from ..errors import NotFound
from .database import Database
from .schema import FAILED, QUEUED, RUNNING, SUCCEEDED, attempts, frames, jobs, renders, scenes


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


class Queries(Database):
    """The reads of jobs, frames and attempts, and the metrics' numbers (see the module)."""

    def scene(self, scene_id: str):
        with self._read() as conn:
            return conn.execute(sa.select(scenes).where(scenes.c.id == scene_id)).first()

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
