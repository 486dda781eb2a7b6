"""Rendering one claimed frame to its attempt's temporary file, in the worker's own process
(`InlineRender`) or in a render process of its own that the worker can stop (`RenderProcess`).

`render_frame` is the frame pipeline both run: the scene cache's `warpshade.StageRenderer`
(open or keep the stage, read the frame, update the BVH, check the samples, trace), then the
EXR written to the temporary file as `warpshade render` writes it, fsynced, read back and
hashed. A frame's bytes are the same whichever of the two rendered it.

Cancel in every phase: a render process (`python -m service.render_process FD PARENT_PID`)
keeps its scene cache between frames and tells the worker what it does over a socket (log
lines, progress after each tile, the result or the error). The worker's thread waits on that
socket and checks its stop flag (lease lost, job canceled, worker stopping) every `WAKE`
seconds: when it is set, the child is killed (SIGKILL) wherever it is, reading a stage or
inside a tile, and its partial files are left for the worker to remove. The next frame
starts a fresh child, which opens its stage again. A child whose worker died exits.
`InlineRender` (the steppable tests') stops only before the next tile.
"""
from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

from warpshade import film
from warpshade.errors import WarpshadeError
from warpshade.render import RenderCanceled

from .assets import Confinement
from .jobs import check_frame, render_settings
from .outputs import sha256_file
from .scene_cache import SceneCache

# How often a worker waiting for its render process checks its stop flag (seconds): far
# below a heartbeat, so a cancel seen by a heartbeat takes effect at once.
WAKE = 0.05
# How long a render process asked to exit may take before it is killed.
EXIT_GRACE = 5.0


@dataclasses.dataclass(frozen=True)
class FrameTask:
    """One frame to render (picklable: it travels to the render process)."""

    scene_path: str
    render: dict          # the job's stored render settings
    frame: int            # the USD time code
    origin_time: float    # the job's camera-relative origin (see SceneCache)
    threads: int
    tmp: str              # the attempt's temporary EXR
    confinement: Confinement  # the folders its stage may read from, and its size limits


@dataclasses.dataclass(frozen=True)
class Rendered:
    """A frame written to its temporary file: what the worker logs and publishes."""

    geometry: str                  # kept, refit, built, rebuilt
    size: int
    sha256: str
    rays: int
    trace_seconds: float


class ChildError(Exception):
    """An internal error raised in the render process (or the process died): its type name,
    message and traceback as the child saw them."""

    def __init__(self, type_name: str, message: str, trace: str = ""):
        super().__init__(message)
        self.type_name, self.trace = type_name, trace


def render_frame(scenes: SceneCache, task: FrameTask, log, progress=None,
                 cancel=None) -> Rendered:
    """Render `task` into `task.tmp` (see the module). `log(line)` receives the attempt-log
    lines, `progress(done_rows, total_rows)` is called between tiles, and `cancel.is_set()`
    is checked before each tile. Raises WarpshadeError (SceneError, SettingsError) for the
    scene or its settings, RenderCanceled, OSError or RuntimeError for the file system."""
    settings = render_settings(task.render, task.frame, task.threads)
    log(f"reading {task.scene_path} at time {task.frame}")
    prepared = scenes.prepare(task.scene_path, settings, task.origin_time, task.confinement)
    frame = prepared.frame
    how, scene = frame.geometry, frame.scene
    check_frame(scene.resolution, settings.spp, task.render)
    s = prepared.seconds
    log(f"scene {task.scene_path} at time {task.frame}: stage "
        f"{'opened' if prepared.opened else 'kept'}, geometry {how} (open {s['open']:.3f}s, "
        f"read {s['read']:.3f}s, bvh {s['bvh']:.3f}s)")
    result = prepared.renderer.trace(frame, progress=progress, cancel=cancel)
    image, trace_seconds = result.image, result.seconds["trace"]
    width, height = scene.resolution
    log(f"rendered {width}x{height} at {settings.spp} spp, camera {scene.camera.path}, trace "
        f"{trace_seconds:.3f}s")
    tmp = Path(task.tmp)
    tmp.parent.mkdir(parents=True, exist_ok=True)
    # Beside the final path, written as `warpshade render` writes the frame (atomically,
    # fsynced), then read back.
    result.write_exr(str(tmp))
    check = film.read_exr(str(tmp))
    if check.shape != image.shape or not np.array_equal(check, image, equal_nan=True):
        raise OSError(f"{tmp}: the EXR read back differs from the rendered image")
    size, digest = sha256_file(tmp)
    return Rendered(how, size, digest, result.rays, trace_seconds)


@contextlib.contextmanager
def capturing_warnings(log):
    """Send warpshade's warnings (not the service's own messages) to `log` as
    ``warning: ...`` lines while in the block."""
    handler = _LogHandler(log)
    logger = logging.getLogger("warpshade")
    logger.addHandler(handler)
    try:
        yield
    finally:
        logger.removeHandler(handler)


class _LogHandler(logging.Handler):
    def __init__(self, log):
        super().__init__(logging.WARNING)
        self.log = log

    def emit(self, record):
        if record.name.startswith("warpshade.service"):
            return  # the worker's own messages are written to the attempt log directly
        self.log(f"warning: {record.getMessage()}")


class InlineRender:
    """`render_frame` in this process; `stop.is_set()` is checked before each tile."""

    def __init__(self):
        self.scenes = SceneCache()

    def render(self, task: FrameTask, log, progress, stop) -> Rendered:
        with capturing_warnings(log):
            return render_frame(self.scenes, task, log, progress, cancel=stop)

    def close(self) -> None:
        pass


class RenderProcess:
    """`render_frame` in a child process the worker kills when `stop` is set (see the
    module). The child is started at once (its imports overlap the worker's first claim)."""

    def __init__(self):
        self._proc: subprocess.Popen | None = None
        self._conn: Connection | None = None
        self._start()

    def _start(self) -> None:
        ours, theirs = socket.socketpair()
        with theirs:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "service.render_process", str(theirs.fileno()),
                 str(os.getpid())], pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL)
        self._conn = Connection(ours.detach())

    def render(self, task: FrameTask, log, progress, stop) -> Rendered:
        """Render `task` in the child. Raises RenderCanceled when `stop` was set (the child
        is killed), WarpshadeError for the scene, ChildError for anything else."""
        if self._proc is None or self._proc.poll() is not None:
            self.kill()
            self._start()
        try:
            self._conn.send(task)
        except OSError:
            pass  # the child is gone: its exit is reported below
        while True:
            if stop.is_set():
                self.kill()
                raise RenderCanceled("render stopped: its render process was killed")
            if not self._conn.poll(WAKE):
                continue
            try:
                kind, *values = self._conn.recv()
            except (EOFError, OSError):
                code = self._proc.wait()
                self.kill()
                raise ChildError("RenderProcessDied", "the render process exited with "
                                 f"{_describe_exit(code)}") from None
            if kind == "log":
                log(values[0])
            elif kind == "progress":
                progress(*values)
            elif kind == "done":
                return values[0]
            elif kind == "scene":
                raise WarpshadeError(values[0])
            else:
                raise ChildError(*values)

    def kill(self) -> None:
        """End the child now (the next frame starts another)."""
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
        if self._proc is not None:
            self._proc.wait()
        if self._conn is not None:
            self._conn.close()
        self._proc = self._conn = None

    def close(self) -> None:
        """Ask the child to exit; kill it after `EXIT_GRACE`."""
        if self._proc is not None and self._proc.poll() is None:
            with contextlib.suppress(OSError):
                self._conn.send(None)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._proc.wait(timeout=EXIT_GRACE)
        self.kill()


def _describe_exit(code: int) -> str:
    if code < 0:
        with contextlib.suppress(ValueError):
            import signal

            return f"signal {signal.Signals(-code).name}"
    return f"status {code}"


# -- the render process ----------------------------------------------------------------------

def _exit_with_parent(parent_pid: int) -> None:
    """A render process whose worker is gone (SIGKILLed) ends too, even mid-frame: at once on
    Linux (PR_SET_PDEATHSIG), so it never writes a temporary file after the restarted service
    has cleaned up; elsewhere within half a second."""
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent_pid:  # the worker ended before the line above
        os._exit(0)

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(0)
    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def main(argv: list[str]) -> int:
    """The render process: frame tasks in, messages out, until None or the socket closes."""
    fd, parent_pid = int(argv[0]), int(argv[1])
    _exit_with_parent(parent_pid)
    conn = Connection(fd)
    scenes = SceneCache()
    log = lambda line: conn.send(("log", line))  # noqa: E731
    progress = lambda done, total: conn.send(("progress", done, total))  # noqa: E731
    while True:
        try:
            task = conn.recv()
        except EOFError:
            return 0
        if task is None:
            return 0
        try:
            with capturing_warnings(log):
                rendered = render_frame(scenes, task, log, progress)
        except WarpshadeError as error:
            conn.send(("scene", str(error)))
        except Exception as error:  # noqa: BLE001 - the worker classifies and records it
            conn.send(("error", type(error).__name__, str(error),
                       traceback.format_exc().rstrip()))
        else:
            conn.send(("done", rendered))


if __name__ == "__main__":
    # Run the module's own copy (not __main__'s), so that what the child pickles names
    # `service.render_process`, where the worker finds it.
    from service import render_process

    sys.exit(render_process.main(sys.argv[1:]))
