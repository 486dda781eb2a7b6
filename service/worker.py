"""A worker: claims one frame at a time under a lease, renders it, and publishes it fenced.

One frame, `Worker.run_one()`:
1. Claim the next queued frame (the store sweeps expired leases first): a lease of
   `lease_ttl` seconds and the frame's next attempt number.
2. Heartbeat on a thread every `lease_ttl / 3`: each renewal is fenced by the attempt number,
   so when it changes nothing (the job was canceled, or the lease was swept while this process
   was stopped) the render's cancel flag is set and it stops before its next tile (tiles in
   flight finish): cancel takes effect within one heartbeat.
3. Render through the scene cache's `warpshade.StageRenderer`, the frame pipeline of
   `warpshade render` (the stage and BVHs are kept between frames of one scene).
4. Fenced publish: write the EXR to a temporary file beside the final path, fsync it, read it
   back, hash it; commit "succeeded" with its size and sha256 `WHERE attempt = this attempt`;
   only if that commit changed the row rename the file into place and fsync the folder.
   A stale worker's commit changes nothing, and it deletes its file: it never replaces the
   current attempt's frame.

If the process dies between the commit and the rename, the record names a file that is not
there; the service's output check (`JobStore.check_outputs`) re-queues such frames.
"""
from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import platform
import secrets
import socket
import threading
import time
import traceback
from pathlib import Path

import numpy as np

from warpshade import __version__, film, runtime
from warpshade.errors import WarpshadeError
from warpshade.render import RenderCanceled

from .assets import Confinement
from .jobs import check_frame, render_settings
from .scene_cache import SceneCache
from .settings import ServiceSettings
from .outputs import attempt_temp, fsync_dir, remove_partial_outputs, sha256_file
from .store import Claim, JobStore, log_stamp, open_store

log = logging.getLogger("warpshade.service")


@dataclasses.dataclass(frozen=True)
class Outcome:
    """What became of one claimed frame: succeeded, failed, queued (retry), released,
    superseded (lease lost or job canceled: nothing published)."""

    job_id: int
    frame: int
    attempt: int
    state: str
    output: Path | None = None
    error: str | None = None
    geometry: str | None = None   # kept, refit, built, rebuilt


class AttemptLog:
    """The per-attempt log: timestamped lines, stored with the attempt and served by the API.
    Also collects warpshade's warnings while installed as a logging handler."""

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

    @contextlib.contextmanager
    def capturing_warnings(self):
        handler = _LogHandler(self)
        logger = logging.getLogger("warpshade")
        logger.addHandler(handler)
        try:
            yield
        finally:
            logger.removeHandler(handler)


class _LogHandler(logging.Handler):
    def __init__(self, attempt_log: AttemptLog):
        super().__init__(logging.WARNING)
        self.attempt_log = attempt_log

    def emit(self, record):
        if record.name.startswith("warpshade.service"):
            return  # the worker's own messages are written to the attempt log directly
        self.attempt_log(f"warning: {record.getMessage()}")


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
    between tiles (tests use it to act at a known point of a render)."""

    def __init__(self, settings: ServiceSettings, store: JobStore | None = None, *,
                 worker_id: str | None = None, on_progress=None):
        self.settings = settings
        self.store = store or open_store(settings)
        self.host = socket.gethostname()
        self.pid = os.getpid()
        self.id = worker_id or f"{self.host}-{self.pid}-{secrets.token_hex(3)}"
        self.scenes = SceneCache()
        self.on_progress = on_progress
        self._stopping = threading.Event()
        self._current: _Current | None = None
        self._last_beat = 0.0
        self.capabilities = capabilities(settings)
        self.store.register_worker(self.id, self.host, self.pid, self.capabilities)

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
        start = time.perf_counter()

        def progress(done: int, total: int) -> None:
            current.progress = done / total
            if self.on_progress is not None:
                self.on_progress(claim, done, total)

        how = None
        try:
            settings = render_settings(claim.render, claim.frame, self.settings.render_threads)
            with attempt_log.capturing_warnings():
                prepared = self.scenes.prepare(claim.scene_path, settings,
                                               float(claim.render.get("origin_time",
                                                                      claim.frame)),
                                               Confinement.of_job(claim.render, self.settings))
                frame = prepared.frame
                how, scene = frame.geometry, frame.scene
                check_frame(scene.resolution, settings.spp, claim.render)
                s = prepared.seconds
                attempt_log(f"scene {claim.scene_path} at time {claim.frame}: stage "
                            f"{'opened' if prepared.opened else 'kept'}, geometry {how} "
                            f"(open {s['open']:.3f}s, read {s['read']:.3f}s, "
                            f"bvh {s['bvh']:.3f}s)")
                result = prepared.renderer.trace(frame, progress=progress, cancel=current)
            image, rays, trace_seconds = result.image, result.rays, result.seconds["trace"]
            width, height = scene.resolution
            attempt_log(f"rendered {width}x{height} at {settings.spp} spp, camera "
                        f"{scene.camera.path}, trace {trace_seconds:.3f}s")
            final.parent.mkdir(parents=True, exist_ok=True)
            # Temporary file beside the final path, written as `warpshade render` writes the
            # frame (atomically, fsynced).
            result.write_exr(str(tmp))
            check = film.read_exr(str(tmp))
            if check.shape != image.shape or not np.array_equal(check, image, equal_nan=True):
                raise OSError(f"{tmp}: the EXR read back differs from the rendered image")
            size, digest = sha256_file(tmp)
        except RenderCanceled:
            _remove(tmp)
            if self._stopping.is_set() and not lost.is_set():
                attempt_log("worker stopping: frame handed back to the queue")
                self.store.release(claim, attempt_log.text())
                return outcome("released", geometry=how)
            attempt_log("render stopped: nothing published")
            self.store.end_superseded(claim, attempt_log.text())
            return outcome("superseded", geometry=how)
        except WarpshadeError as error:  # the scene or its settings: the same every time
            _remove(tmp)
            attempt_log(f"error: {error}")
            state = self.store.fail(claim, str(error), attempt_log.text(), retryable=False)
            return outcome(state or "superseded", error=str(error), geometry=how)
        except Exception as error:  # noqa: BLE001 - an internal error: retried within budget
            _remove(tmp)
            message = f"internal error: {type(error).__name__}: {error}"
            attempt_log(message)
            attempt_log(traceback.format_exc().rstrip())
            state = self.store.fail(claim, message, attempt_log.text(), retryable=True)
            return outcome(state or "superseded", error=message, geometry=how)

        heartbeat.stop()
        seconds = time.perf_counter() - start
        attempt_log(f"wrote {tmp.name} ({size} bytes, sha256 {digest})")
        attempt_log(f"publishing {final} if attempt {claim.attempt} still holds the frame")
        try:
            committed = self.store.publish(claim, size, digest, seconds, attempt_log.text(),
                                           rays=rays, trace_seconds=trace_seconds)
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

    # -- the loop -----------------------------------------------------------------------

    def run(self) -> None:
        """Render frames until `stop()`; when idle, look for work every `poll_interval` and
        keep the worker row's heartbeat fresh."""
        log.info("worker %s started (data %s)", self.id, self.settings.data_dir)
        try:
            while not self._stopping.is_set():
                try:
                    outcome = self.run_one()
                except Exception as error:  # noqa: BLE001 - the database was busy or gone
                    log.warning("worker %s: %s: %s; retrying", self.id,
                                type(error).__name__, error)
                    outcome = None
                if outcome is not None:
                    log.info("job %s frame %s attempt %s: %s%s", outcome.job_id, outcome.frame,
                             outcome.attempt, outcome.state,
                             f" ({outcome.error})" if outcome.error else "")
                    continue
                now = time.monotonic()
                if now - self._last_beat >= self.settings.heartbeat_interval:
                    self._last_beat = now
                    self._advise(self.store.worker_idle)
                self._stopping.wait(self.settings.poll_interval)
        finally:
            self._advise(self.store.worker_stopped)
            log.info("worker %s stopped", self.id)

    def _advise(self, update) -> None:
        """Update the worker's own row (advisory: what GET /v1/workers shows); a failure is
        logged, and the next update tries again."""
        try:
            update(self.id)
        except Exception as error:  # noqa: BLE001
            log.warning("worker %s: could not update its worker record: %s", self.id, error)

    def stop(self) -> None:
        """Ask the loop to end; a frame being rendered stops at its next tile and goes back
        to the queue without using up its retries."""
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


def _remove(path: Path) -> None:
    """Delete a file if it is there (a path through a missing or non-folder parent is not)."""
    with contextlib.suppress(FileNotFoundError, NotADirectoryError):
        os.unlink(path)
