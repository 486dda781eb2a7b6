"""procrastinate (a PostgreSQL task queue) carrying "try to advance frame task X" to worker
processes on any number of machines: `warpshade serve --db postgresql://... --queue
procrastinate` and `warpshade worker --db postgresql://... --queue procrastinate`.

The job store stays the truth; procrastinate only says which frame to try next, and wakes
idle workers at once (LISTEN/NOTIFY) instead of having them poll:

- Task ``warpshade.advance_frame(frame_id)``: claim that frame under a lease (the store's
  fenced claim), render it, publish it fenced, exactly as a polling worker does. A claim that
  fails (the frame is running elsewhere, done, canceled, or its job paused) is a no-op, so a
  task that runs twice, late, or after its frame was re-run elsewhere changes nothing.
- Submit, retry and resume defer one task per runnable frame (priority = the job's).
- `serve`'s sweeper, every `lease_ttl / 2`, after sweeping expired leases:
  1. retries procrastinate's stalled jobs (its documented pattern:
     ``job_manager.get_stalled_jobs()`` then ``retry_job()`` for each), the jobs of a
     procrastinate worker that was SIGKILLed or lost its machine, which procrastinate would
     otherwise leave in ``doing`` forever; a worker is stalled once its procrastinate heartbeat
     (every heartbeat interval) is older than the lease TTL;
  2. defers a task for every runnable frame that has no task waiting or running (a frame
     re-queued by a swept lease, a SIGTERM hand-back, an internal-error retry, an output
     check), so no queued frame is ever left without one.

procrastinate's tables live beside the store's, in the same database and schema; they are
created on first use (under an advisory lock, as the store's are). Finished tasks are
deleted, so its table only holds work waiting or running.
"""
from __future__ import annotations

import asyncio
import logging
import threading
import time

import procrastinate
import psycopg
from procrastinate.schema import SchemaManager

log = logging.getLogger("warpshade.service")

QUEUE = "warpshade-frames"
TASK = "warpshade.advance_frame"
_SCHEMA_LOCK = 0x77617271  # "warq": any number, the same in every process
# A procrastinate worker that ran this long before its connection was lost reconnects at
# once; sooner, after a back-off that grows (a database that keeps going away).
HEALTHY_RUN = 60.0


def conninfo(db_url: str) -> str:
    """The libpq URL of a SQLAlchemy PostgreSQL URL (``postgresql+psycopg://`` → ``postgresql://``)."""
    scheme, rest = db_url.split("://", 1)
    if not scheme.startswith(("postgresql", "postgres")):
        raise ValueError(f"procrastinate needs PostgreSQL, not {scheme}")
    return "postgresql://" + rest


def ensure_schema(db_url: str) -> None:
    """Create procrastinate's tables in the database's current schema unless they exist."""
    with psycopg.connect(conninfo(db_url)) as conn:
        with conn.transaction():
            conn.execute("SELECT pg_advisory_xact_lock(%s)", (_SCHEMA_LOCK,))
            exists = conn.execute("SELECT to_regclass('procrastinate_jobs')").fetchone()[0]
            if exists is None:
                conn.execute(SchemaManager.get_schema())


def make_app(db_url: str) -> procrastinate.App:
    """The procrastinate app over the store's database, with the one task. The task finds
    its `Worker` in the worker's additional context (``warpshade_worker``)."""
    app = procrastinate.App(connector=procrastinate.PsycopgConnector(
        conninfo=conninfo(db_url), min_size=1, max_size=4))

    @app.task(name=TASK, queue=QUEUE, pass_context=True)
    def advance_frame(context: procrastinate.JobContext, frame_id: int) -> str:
        worker = context.additional_context["warpshade_worker"]
        outcome = worker.run_one(frame_id=frame_id)
        if outcome is None:
            return "no-op"  # not queued any more (or its job paused): nothing to do
        log.info("job %s frame %s attempt %s: %s%s", outcome.job_id, outcome.frame,
                 outcome.attempt, outcome.state,
                 f" ({outcome.error})" if outcome.error else "")
        worker.wait_after(outcome)
        return outcome.state

    return app


class Dispatcher:
    """`serve`'s side: defers tasks and sweeps procrastinate's stalled jobs, from any thread
    (an event loop of its own on a thread runs procrastinate's async API)."""

    def __init__(self, db_url: str, stalled_after: float):
        ensure_schema(db_url)
        self.app = make_app(db_url)
        self.stalled_after = stalled_after
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="procrastinate",
                                        daemon=True)
        self._thread.start()
        async def opened():
            await self.app.open_async()
        self._call(opened())
        self._task = self.app.tasks[TASK]

    def _call(self, coroutine, timeout: float = 60.0):
        return asyncio.run_coroutine_threadsafe(coroutine, self._loop).result(timeout)

    def close(self) -> None:
        try:
            self._call(self.app.close_async(), timeout=10)
        finally:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=10)

    # -- deferring ----------------------------------------------------------------------

    def pending(self) -> set[int]:
        """Frames that have a task waiting or running."""
        async def listed():
            found = set()
            for status in ("todo", "doing"):
                for job in await self.app.job_manager.list_jobs_async(task=TASK, queue=QUEUE,
                                                                      status=status):
                    found.add(int(job.task_kwargs["frame_id"]))
            return found
        return self._call(listed())

    def defer(self, frames: list[tuple[int, int]]) -> int:
        """Defer a task for each (frame id, priority); returns how many."""
        async def deferred():
            for frame_id, priority in frames:
                await self._task.configure(priority=priority).defer_async(frame_id=frame_id)
        if frames:
            self._call(deferred())
        return len(frames)

    def reconcile(self, store, job_id: int | None = None) -> int:
        """Defer a task for every runnable frame (of `job_id`, or all) that has none."""
        runnable = store.runnable_frames(job_id)
        if not runnable:
            return 0
        pending = self.pending()
        return self.defer([(f, p) for f, p in runnable if f not in pending])

    # -- the stalled-jobs sweep ---------------------------------------------------------

    def retry_stalled(self) -> list[int]:
        """procrastinate's documented sweep: every job of a worker whose heartbeat is older
        than `stalled_after` goes back to ``todo``. Returns their procrastinate job ids."""
        async def sweep():
            retried = []
            stalled = await self.app.job_manager.get_stalled_jobs(
                queue=QUEUE, seconds_since_heartbeat=self.stalled_after)
            for job in stalled:
                await self.app.job_manager.retry_job(job)
                retried.append(job.id)
            return retried
        return self._call(sweep())


def run_worker(worker) -> None:
    """Run `worker` (a `service.worker.Worker`) as a procrastinate worker until its `stop()`:
    one task at a time; a frame being rendered then stops and goes back to the queue
    (released, as a polling worker's does). A lost database connection ends procrastinate's
    worker: it is started again, after a back-off while the database stays away
    (`worker.Backoff`), so the process never exits for it."""
    from .worker import Backoff

    settings = worker.settings
    db_url = settings.db_url
    heartbeat_interval, stalled_after = settings.heartbeat_interval, settings.lease_ttl
    poll_interval, stop_requested = settings.poll_interval, worker._stopping
    running: dict = {}  # "now": (loop, task) of the procrastinate worker running now

    def watch():
        stop_requested.wait()
        if (now := running.get("now")) is not None:
            now[0].call_soon_threadsafe(now[1].cancel)
    threading.Thread(target=watch, name="stop-watch", daemon=True).start()

    def beat():  # the store's worker row stays fresh while idle, too
        while not stop_requested.wait(heartbeat_interval):
            worker._advise(worker.store.worker_heartbeat)
    threading.Thread(target=beat, name="worker-beat", daemon=True).start()

    async def main():
        running["now"] = (asyncio.get_running_loop(), asyncio.current_task())
        if stop_requested.is_set():
            return
        try:
            ensure_schema(db_url)
            app = make_app(db_url)
            async with app.open_async():
                await app.run_worker_async(
                    queues=[QUEUE], concurrency=1, name=worker.id, wait=True,
                    additional_context={"warpshade_worker": worker},
                    install_signal_handlers=False, delete_jobs="successful",
                    update_heartbeat_interval=heartbeat_interval,
                    stalled_worker_timeout=max(stalled_after, 3 * heartbeat_interval),
                    fetch_job_polling_interval=max(poll_interval, 1.0), listen_notify=True)
        except asyncio.CancelledError:
            pass  # stop() was called
        finally:
            running.clear()

    backoff = Backoff(1.0)
    try:
        while not stop_requested.is_set():
            started = time.monotonic()
            try:
                asyncio.run(main())
                error = None
            except Exception as raised:  # noqa: BLE001 - the database went away: reconnect
                error = raised
            if stop_requested.is_set():
                break
            # procrastinate's worker ends by itself when one of its side tasks (its heartbeat,
            # its listener) fails: that too is a lost connection.
            if time.monotonic() - started > HEALTHY_RUN:
                backoff.reset()
            backoff.wait(stop_requested, f"procrastinate worker {worker.id}", error or
                         ConnectionError("procrastinate's worker stopped (see its log)"))
    finally:
        worker.close()
