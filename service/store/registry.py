"""The worker registry: each worker process registers (host, pid, what it renders with),
heartbeats, goes idle or stops; `list_workers` shows them with their current frame and the
jobs they are blocked from. A worker is "lost" once it has been silent for over a lease."""
from __future__ import annotations

import sqlalchemy as sa

from .database import Database
from .schema import frames, worker_failures, workers


class WorkerRegistry(Database):
    """The rows of worker processes (see the module)."""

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

    def worker_idle(self, worker_id: str) -> None:
        with self._write() as conn:
            conn.execute(workers.update().where(workers.c.id == worker_id).values(
                state="idle", frame_id=None, last_heartbeat=self._now(conn)))

    def worker_stopped(self, worker_id: str) -> None:
        with self._write() as conn:
            conn.execute(workers.update().where(workers.c.id == worker_id).values(
                state="stopped", frame_id=None, last_heartbeat=self._now(conn)))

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
