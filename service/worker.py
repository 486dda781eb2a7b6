"""A worker: claims one frame at a time under a lease, renders it, and publishes it fenced.

One frame, `Worker.run_one()`:
1. Claim the next queued frame (the store sweeps expired leases first): a lease of
   `lease_ttl` seconds and the frame's next attempt number.
2. Heartbeat on a thread every `lease_ttl / 3`: each renewal is fenced by the attempt number,
   so when it changes nothing (the job was canceled, or the lease was swept while this process
   was stopped) the render's stop flag is set: an isolated worker kills its render process at
   once, in any phase (reading the stage, inside a tile), so cancel takes effect within one
   heartbeat; an in-process render stops before its next tile.
3. Render (`render_process.render_frame`) through the scene cache's `warpshade.StageRenderer`,
   the frame pipeline of `warpshade render` (the stage and BVHs are kept between frames of one
   scene), into a temporary file beside the final path: fsynced, read back, hashed.
4. Fenced publish: commit "succeeded" with its size and sha256 `WHERE attempt = this attempt`;
   only if that commit changed the row rename the file into place and fsync the folder.
   A stale worker's commit changes nothing, and it deletes its file: it never replaces the
   current attempt's frame. When the database is away at the publish, the whole file is kept
   and the publish tried again until it answers (`_publish_when_back`), so an outage there
   costs no second render.

If the process dies between the commit and the rename, the record names a file that is not
there; the service's output check (`JobStore.check_outputs`) re-queues such frames.
"""
from __future__ import annotations

import contextlib
import dataclasses
import errno
import logging
import os
import platform
import secrets
import socket
import threading
import time
import traceback
from pathlib import Path

from warpshade import __version__, runtime
from warpshade.errors import WarpshadeError
from warpshade.render import RenderCanceled

from .assets import Confinement
from .render_process import ChildError, FrameTask, InlineRender, RenderProcess
from .settings import ServiceSettings, redact_url
from .outputs import (attempt_temp, fsync_dir, remove_partial_outputs, remove_stale_written,
                      written_temp)
from .store import Claim, JobStore, log_stamp, open_store, unreachable

log = logging.getLogger("warpshade.service")


@dataclasses.dataclass(frozen=True)
class Outcome:
    """What became of one claimed frame: succeeded, failed, queued (retry), released,
    deferred (an environment error: handed back at no cost), superseded (lease lost or job
    canceled: nothing published), abandoned (the worker stopped while its publish waited for
    the database: nothing recorded; the frame renders again once its lease is swept)."""

    job_id: int
    frame: int
    attempt: int
    state: str
    output: Path | None = None
    error: str | None = None
    geometry: str | None = None   # kept, refit, built, rebuilt


class AttemptLog:
    """The per-attempt log: timestamped lines, stored with the attempt and served by the API
    (the render adds warpshade's warnings to it)."""

    def __init__(self):
        self.lines: list[str] = []
        self._lock = threading.Lock()

    def __call__(self, message: str) -> None:
        stamp = log_stamp(time.time())
        with self._lock:
            self.lines.append(f"{stamp} {message}")

    def text(self) -> str:
        with self._lock:
            return "\n".join(self.lines) + ("\n" if self.lines else "")


class _Current:
    """The frame a worker holds: its claim, its log, and whether the lease was taken away."""

    def __init__(self, claim: Claim, attempt_log: AttemptLog, stopping: threading.Event):
        self.claim, self.log = claim, attempt_log
        self.progress = 0.0   # rows traced / rows of the frame
        self.lost = threading.Event()
        self._stopping = stopping

    def is_set(self) -> bool:
        """The render's cancel flag (checked before each tile): lease lost or worker stopping."""
        return self.lost.is_set() or self._stopping.is_set()


class _Heartbeat(threading.Thread):
    """Calls `worker.heartbeat()` every heartbeat interval until stopped or the lease is lost."""

    def __init__(self, worker: "Worker", current: _Current):
        super().__init__(name=f"heartbeat-{current.claim.frame_id}", daemon=True)
        self.worker, self.current = worker, current
        self.done = threading.Event()

    def run(self):
        interval = self.worker.settings.heartbeat_interval
        while not self.done.wait(interval):
            if not self.worker.heartbeat():
                return

    def stop(self):
        self.done.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join()


class Worker:
    """Renders frames from the store. `run_one()` does one frame (or nothing) and returns;
    `run()` loops until `stop()`. `on_progress(claim, done_rows, total_rows)` is called
    between tiles (tests use it to act at a known point of a render).

    `isolated` (what `warpshade worker` and `serve` run): each frame renders in a render
    process of this worker's, killed at once when the frame is taken away or the worker stops
    (`render_process`). Otherwise frames render in this process (the steppable tests), and
    stop before their next tile."""

    def __init__(self, settings: ServiceSettings, store: JobStore | None = None, *,
                 worker_id: str | None = None, on_progress=None, isolated: bool = False,
                 stopping: threading.Event | None = None):
        self.settings = settings
        self.host = socket.gethostname()
        self.pid = os.getpid()
        self.id = worker_id or f"{self.host}-{self.pid}-{secrets.token_hex(3)}"
        self.on_progress = on_progress
        self._backoff = 0.0  # seconds to wait after an environment error (0: none)
        self._stopping = stopping or threading.Event()  # `stop()` sets it
        self._current: _Current | None = None
        self._last_beat = 0.0
        self.capabilities = capabilities(settings)
        self.store = store or open_store(settings)
        try:
            self.store.register_worker(self.id, self.host, self.pid, self.capabilities)
        except BaseException:
            if store is None:
                self.store.close()
            raise
        self.renderer = RenderProcess() if isolated else InlineRender()

    @property
    def scenes(self):
        """The scene cache of a worker that renders in its own process (not `isolated`)."""
        return self.renderer.scenes

    # -- one frame ----------------------------------------------------------------------

    def run_one(self, frame_id: int | None = None) -> Outcome | None:
        """Claim, render and publish one frame (the next, or only `frame_id`). None when
        there is nothing to claim: a frame that is not queued is left as it is."""
        swept: list = []
        claim = self.store.claim(self.id, self.settings.lease_ttl, swept, frame_id=frame_id)
        for lost in swept:
            remove_partial_outputs(self.settings.outputs_dir / lost.output, lost.attempt)
        if claim is None:
            return None
        attempt_log = AttemptLog()
        attempt_log(f"attempt {claim.attempt} of job {claim.job_id} frame {claim.frame} on "
                    f"worker {self.id} (pid {self.pid}, host {self.host})")
        current = self._current = _Current(claim, attempt_log, self._stopping)
        heartbeat = _Heartbeat(self, current)
        heartbeat.start()
        try:
            return self._render_and_publish(current, heartbeat)
        finally:
            heartbeat.stop()
            self._current = None
            self._advise(self.store.worker_idle)

    def heartbeat(self) -> bool:
        """Renew the lease of the frame being rendered (and store its log so far). False when
        the frame was taken away (canceled, or re-queued after the lease expired): the render
        then stops at its next tile. The heartbeat thread calls this every
        `heartbeat_interval`; tests call it to make one beat happen at a known point."""
        current = self._current
        if current is None:
            return False
        claim, attempt_log = current.claim, current.log
        try:
            ok = self.store.renew(claim, self.id, self.settings.lease_ttl, attempt_log.text(),
                                  current.progress)
        except Exception as error:  # noqa: BLE001 - a busy database: try at the next beat
            attempt_log(f"heartbeat failed ({type(error).__name__}: {error}); retrying")
            log.warning("heartbeat failed for job %s frame %s: %s", claim.job_id, claim.frame,
                        error)
            return True
        if not ok:
            attempt_log("heartbeat: the frame is no longer this attempt's (canceled, or its "
                        "lease expired); stopping")
            current.lost.set()
        return ok

    def _render_and_publish(self, current: _Current, heartbeat: _Heartbeat) -> Outcome:
        claim, attempt_log, lost = current.claim, current.log, current.lost
        outcome = lambda state, **kw: Outcome(claim.job_id, claim.frame, claim.attempt,  # noqa
                                              state, **kw)
        final = self.settings.outputs_dir / claim.output
        tmp = attempt_temp(final, claim.attempt, self.id)
        remove_stale_written(final, claim.attempt)
        start = time.perf_counter()

        def progress(done: int, total: int) -> None:
            current.progress = done / total
            if self.on_progress is not None:
                self.on_progress(claim, done, total)

        try:
            task = FrameTask(claim.scene_path, claim.render, claim.frame,
                             float(claim.render.get("origin_time", claim.frame)),
                             self.settings.render_threads, str(tmp),
                             Confinement.of_job(claim.render, self.settings))
            rendered = self.renderer.render(task, attempt_log, progress, current)
        except RenderCanceled:
            remove_partial_outputs(final, claim.attempt)
            if self._stopping.is_set() and not lost.is_set():
                attempt_log("worker stopping: frame handed back to the queue")
                self.store.release(claim, attempt_log.text())
                return outcome("released")
            attempt_log("render stopped: nothing published")
            self.store.end_superseded(claim, attempt_log.text())
            return outcome("superseded")
        except WarpshadeError as error:  # the scene or its settings: the same every time
            _remove(tmp)
            attempt_log(f"error: {error}")
            state = self.store.fail(claim, str(error), attempt_log.text(), retryable=False)
            return outcome(state or "superseded", error=str(error))
        except Exception as error:  # noqa: BLE001 - internal or environmental: see below
            remove_partial_outputs(final, claim.attempt)
            kind, text, trace = _describe(error)
            if environmental(error):
                # The output volume is full or failing: not the job's fault. The frame goes
                # back to the queue at no cost and this worker waits before its next claim.
                message = f"environment error: {kind}: {text}"
                attempt_log(f"{message}; the frame goes back to the queue, at no cost to "
                            "its retries, until the output volume recovers")
                state = "deferred" if self.store.release(
                    claim, attempt_log.text(), error=message) else "superseded"
                return outcome(state, error=message)
            message = f"internal error: {kind}: {text}"
            attempt_log(message)
            attempt_log(trace)
            state = self.store.fail(claim, message, attempt_log.text(), retryable=True)
            return outcome(state or "superseded", error=message)
        how, size, digest = rendered.geometry, rendered.size, rendered.sha256
        rays, trace_seconds = rendered.rays, rendered.trace_seconds

        heartbeat.stop()
        seconds = time.perf_counter() - start
        attempt_log(f"wrote {tmp.name} ({size} bytes, sha256 {digest})")
        attempt_log(f"publishing {final} if attempt {claim.attempt} still holds the frame")

        def publish() -> bool:
            return self.store.publish(claim, size, digest, seconds, attempt_log.text(),
                                      rays=rays, trace_seconds=trace_seconds)
        try:
            committed = publish()
        except Exception as error:  # noqa: BLE001 - the database away: keep the file, retry
            if not unreachable(error):
                _remove(tmp)
                raise
            tmp, committed = self._publish_when_back(claim, tmp, final, attempt_log, publish,
                                                     error)
            if committed is None:
                return outcome("abandoned", geometry=how)
        except BaseException:
            _remove(tmp)
            raise
        if not committed:
            _remove(tmp)
            attempt_log(f"publish refused: attempt {claim.attempt} was superseded; "
                        f"{tmp.name} discarded, {final.name} left as it is")
            self.store.end_superseded(claim, attempt_log.text())
            return outcome("superseded", geometry=how)
        os.replace(tmp, final)
        fsync_dir(final.parent)
        return outcome("succeeded", output=final, geometry=how)

    def _publish_when_back(self, claim: Claim, tmp: Path, final: Path, attempt_log,
                           publish, error: Exception) -> tuple[Path, bool | None]:
        """The database went away at the publish. The frame's file is whole and its sha256
        known, so it is kept, under a name the lease's sweep leaves alone
        (`outputs.written_temp`), and the publish is tried again, the waits doubling from
        `poll_interval` to `DB_BACKOFF_MAX`, until the database answers: it then commits
        (also if the lease was swept meanwhile but nobody claimed the frame since,
        `Leases.publish`) or says the attempt was superseded. Returns (the file, publish's
        answer); the answer is None when the worker stops first: the file is removed and the
        frame renders again once its lease is swept."""
        kept = written_temp(final, claim.attempt, self.id)
        try:
            os.replace(tmp, kept)
        except FileNotFoundError:  # a sweep of this attempt's lease removed it just now
            return kept, False
        backoff = Backoff(self.settings.poll_interval)
        while True:
            attempt_log(f"publish: the job store is unreachable ({type(error).__name__}: "
                        f"{_first_line(getattr(error, 'orig', None) or error)}); {kept.name} "
                        "kept, trying again")
            backoff.wait(self._stopping, f"worker {self.id}: publishing job {claim.job_id} "
                         f"frame {claim.frame}", error)
            if self._stopping.is_set():
                _remove(kept)
                return kept, None
            try:
                return kept, publish()
            except Exception as again:  # noqa: BLE001
                if not unreachable(again):
                    _remove(kept)
                    raise
                error = again

    # -- the loop -----------------------------------------------------------------------

    def run(self) -> None:
        """Render frames until `stop()`; when idle, look for work every `poll_interval` and
        keep the worker row's heartbeat fresh."""
        log.info("worker %s started (data %s)", self.id, self.settings.data_dir)
        backoff = Backoff(self.settings.poll_interval)
        try:
            while not self._stopping.is_set():
                try:
                    outcome = self.run_one()
                except Exception as error:  # noqa: BLE001 - the database was busy or gone
                    backoff.wait(self._stopping, f"worker {self.id}", error)
                    continue
                backoff.reset()
                if outcome is not None:
                    log.info("job %s frame %s attempt %s: %s%s", outcome.job_id, outcome.frame,
                             outcome.attempt, outcome.state,
                             f" ({outcome.error})" if outcome.error else "")
                    self.wait_after(outcome)
                    continue
                now = time.monotonic()
                if now - self._last_beat >= self.settings.heartbeat_interval:
                    self._last_beat = now
                    self._advise(self.store.worker_idle)
                self._stopping.wait(self.settings.poll_interval)
        finally:
            self.close()
            log.info("worker %s stopped", self.id)

    def wait_after(self, outcome: Outcome) -> None:
        """After a frame deferred for an environment error (the output volume full or
        failing), wait before the next claim: `ENV_BACKOFF` seconds, doubling up to
        `ENV_BACKOFF_MAX` while the errors go on; any other outcome resets the wait."""
        if outcome.state != "deferred":
            self._backoff = 0.0
            return
        self._backoff = min(max(self._backoff * 2, ENV_BACKOFF), ENV_BACKOFF_MAX)
        log.warning("worker %s: %s; next claim in %.0fs", self.id, outcome.error,
                    self._backoff)
        self._stopping.wait(self._backoff)

    def close(self) -> None:
        """End the render process (if any) and mark the worker stopped."""
        self.renderer.close()
        self._advise(self.store.worker_stopped)

    def _advise(self, update) -> None:
        """Update the worker's own row (advisory: what GET /v1/workers shows); a failure is
        logged, and the next update tries again."""
        try:
            update(self.id)
        except Exception as error:  # noqa: BLE001
            log.warning("worker %s: could not update its worker record: %s", self.id, error)

    def stop(self) -> None:
        """Ask the loop to end; a frame being rendered stops (isolated: at once; else at its
        next tile) and goes back to the queue without using up its retries."""
        self._stopping.set()


def capabilities(settings: ServiceSettings) -> dict:
    """What this worker renders with, registered with it and shown by GET /v1/workers:
    `device` (warpshade's kernels run on Warp's CPU device), `threads` per render, `cores`
    this process may run on (its CPU affinity), `memory_bytes` of the machine (None where the
    OS does not say), and the versions that decide a frame's bytes (warpshade, Warp, USD)
    plus Python's."""
    import warp
    from pxr import Usd

    cores = (len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
             else os.cpu_count())
    try:
        memory = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        memory = None
    return {"device": runtime.DEVICE, "threads": settings.render_threads, "cores": cores,
            "memory_bytes": memory, "warpshade": __version__, "warp": warp.__version__,
            "usd": ".".join(str(v) for v in Usd.GetVersion()),
            "python": platform.python_version()}


def connect(settings: ServiceSettings, stop: threading.Event, **options) -> Worker | None:
    """A `Worker(settings, **options)` once its job store can be reached: while the database
    is away (not up yet, restarting, the network down) the worker waits and tries again, the
    waits doubling from `CONNECT_BACKOFF` up to `DB_BACKOFF_MAX`, one log line a try naming
    the database (its password hidden). None when `stop` is set first. A store that cannot
    serve for another reason (a damaged SQLite file, a schema newer than this code) raises
    WarpshadeError at once."""
    backoff = Backoff(CONNECT_BACKOFF)
    where = f"worker: job store {redact_url(settings.db_url)}"
    while not stop.is_set():
        try:
            return Worker(settings, stopping=stop, **options)
        except Exception as error:  # noqa: BLE001 - classified: what is not passing is raised
            if not unreachable(error):
                raise
            reason = getattr(error, "reason", None) or _first_line(getattr(error, "orig", None)
                                                                   or error)
            backoff.wait(stop, where, error, f"unreachable ({reason})")
    return None


class Backoff:
    """Waits after a failure (the database busy or gone) that double from `first` up to
    `DB_BACKOFF_MAX` while the failures go on: a worker never exits for one, and reconnects
    when the database is back (`reset()` after a success)."""

    def __init__(self, first: float):
        self.first, self.seconds = first, 0.0

    def wait(self, stop: threading.Event, who: str, error: BaseException,
             what: str | None = None) -> None:
        """Log one line (`who`: `what`, by default the error's type and first line) and wait
        the next back-off, or until `stop` is set."""
        self.seconds = min(max(self.seconds * 2, self.first), DB_BACKOFF_MAX)
        what = what or f"{type(error).__name__}: {_first_line(error)}"
        log.warning("%s: %s; retrying in %.1fs", who, what, self.seconds)
        stop.wait(self.seconds)

    def reset(self) -> None:
        self.seconds = 0.0


# The longest wait between two tries of a worker whose database is gone.
DB_BACKOFF_MAX = 10.0
# A starting worker's first wait for a database it cannot reach (then doubling).
CONNECT_BACKOFF = 0.5
# Errors of the machine, not of the job: the output volume full, over quota, read-only or
# failing. OpenEXR reports them as a RuntimeError whose text ends with the C library's message.
ENVIRONMENT_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EROFS)
# A worker whose frame hit one waits this long before its next claim, doubling up to the max.
ENV_BACKOFF = 1.0
ENV_BACKOFF_MAX = 30.0


def environmental(error: BaseException) -> bool:
    """Whether `error` is the machine's (ENVIRONMENT_ERRNOS), by errno or by its message."""
    if isinstance(error, OSError) and error.errno is not None:
        return error.errno in ENVIRONMENT_ERRNOS
    text = str(error)
    return any(os.strerror(code) in text for code in ENVIRONMENT_ERRNOS)


def _describe(error: BaseException) -> tuple[str, str, str]:
    """(type name, message, traceback) of an error raised here or in the render process."""
    if isinstance(error, ChildError):
        return error.type_name, str(error), error.trace
    return type(error).__name__, str(error), traceback.format_exc().rstrip()


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else ""


def _remove(path: Path) -> None:
    """Delete a file if it is there (a path through a missing or non-folder parent is not)."""
    with contextlib.suppress(FileNotFoundError, NotADirectoryError):
        os.unlink(path)
