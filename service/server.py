"""`warpshade serve`: the HTTP API, a sweeper, and N local worker processes, supervised.

- The API runs in this process (uvicorn on a socket bound here, so `--port 0` works and the
  address is known before the first request).
- The sweeper sends expired leases back to the queue every `lease_ttl / 2` (workers also sweep
  before each claim), fails the queued frames of jobs every live worker is blocked from,
  forgets Idempotency-Keys older than `idempotency_ttl`, and checks published outputs once at
  start and every `check_interval`.
- Each worker is its own process (`warpshade worker --parent-pid ...`): a crash of one render
  costs one lease, never the service. A worker that exits is started again. Workers get
  SIGTERM when this process ends, even when it is SIGKILLed (Linux: PR_SET_PDEATHSIG; else
  they notice their parent is gone), and hand their frames back.

- One `serve` per data folder: it holds ``DIR/serve.lock`` (an flock, released when the
  process ends however it ends); a second is refused naming the first's pid.
- When the job store's SQLite file is deleted or replaced under it, the API answers 503
  naming the file (the store checks its file at every transaction), and the sweeper stops
  the local workers and starts none until `serve` is restarted: nothing accepted after that
  moment would survive it.
- The listening socket has TCP_NODELAY, which the connections it accepts inherit: an answer
  written in two parts (headers, body) goes out at once, not after the client's delayed ACK.

On start, `DIR/serve.json` records the URL and pid, for scripts and tests.
"""
from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import uvicorn

from warpshade.errors import WarpshadeError

from . import connection
from .api import create_app
from .same_origin import is_loopback
from .settings import ServiceSettings, redact_url
from .store import StoreGone, open_store, store_unavailable
from .outputs import remove_partial_outputs

log = logging.getLogger("warpshade.service")
# A worker that exits is started again after RESTART_DELAY, doubling (up to RESTART_MAX)
# while workers keep exiting within RESTART_MAX of their start.
RESTART_DELAY = 1.0
RESTART_MAX = 30.0
# How long stopping workers may take to hand their frames back before they are killed.
STOP_GRACE = 10.0


class Service:
    def __init__(self, settings: ServiceSettings):
        if not is_loopback(settings.host) and not settings.token:
            raise WarpshadeError(f"--host {settings.host}: refusing to serve a non-loopback "
                                 "address without a token (set WARPSHADE_TOKEN)")
        self.settings = settings
        self._lock = lock_data_dir(settings.data_dir)
        self.store = open_store(settings)
        try:  # a damaged database is refused here, not found by the first request
            self.store.check_health()
        except Exception as error:  # noqa: BLE001 - classified; anything else is raised
            reason = store_unavailable(error)
            if reason is None:
                raise
            raise WarpshadeError(f"--db {redact_url(settings.db_url)}: the job store cannot "
                                 f"serve: {reason}") from None
        self._store_gone = False
        self.dispatcher = None
        if settings.queue == "procrastinate":
            from .queue import Dispatcher

            self.dispatcher = Dispatcher(settings.db_url, stalled_after=settings.lease_ttl)
        self._stop = threading.Event()
        self._workers: list[subprocess.Popen | None] = [None] * settings.workers
        self._workers_lock = threading.Lock()

    def run(self) -> int:
        settings = self.settings
        sock = self._bind()
        host, port = sock.getsockname()[:2]
        url = f"http://{host if ':' not in host else f'[{host}]'}:{port}"
        requeued = self.store.check_outputs(settings.outputs_dir, grace=settings.lease_ttl)
        for job_id, frame, reason in requeued:
            log.warning("job %s frame %s: %s; re-queued", job_id, frame, reason)
        threads = [threading.Thread(target=self._sweep_loop, name="sweeper", daemon=True),
                   threading.Thread(target=self._supervise, name="supervisor", daemon=True)]
        for t in threads:
            t.start()
        app = create_app(settings, self.store, on_queued=self._queued)
        server = uvicorn.Server(uvicorn.Config(
            app, log_level="warning", access_log=False, timeout_graceful_shutdown=5,
            http=connection.Protocol, h11_max_incomplete_event_size=connection.MAX_HEAD_BYTES))
        (settings.data_dir / "serve.json").write_text(json.dumps(
            {"url": url, "pid": os.getpid(), "workers": settings.workers}))
        print(f"warpshade: serving {url} (data {settings.data_dir}, database "
              f"{redact_url(settings.db_url)}, {settings.workers} workers, lease "
              f"{settings.lease_ttl:g}s)", file=sys.stderr, flush=True)
        # uvicorn handles SIGTERM/SIGINT while it serves, then raises the signal again for the
        # handler it found: that handler must let `finally` stop the workers (their default
        # would end this process first). Before uvicorn starts, a signal still ends it.
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: setattr(server, "should_exit", True))
        try:
            server.run(sockets=[sock])
        finally:
            self._stop.set()
            for t in threads:
                t.join(timeout=STOP_GRACE)
            self._stop_workers()
            if self.dispatcher is not None:
                self.dispatcher.close()
        return 0

    def _queued(self, job_id: int) -> None:
        """Frames of a job were queued (submit, retry, resume): with procrastinate, defer
        their tasks now (the sweeper would within `sweep_interval` anyway)."""
        if self.dispatcher is not None:
            try:
                self.dispatcher.reconcile(self.store, job_id)
            except Exception as error:  # noqa: BLE001 - the sweeper's reconcile catches up
                log.warning("job %s: could not defer its frames: %s: %s", job_id,
                            type(error).__name__, error)

    def _bind(self) -> socket.socket:
        host, port = self.settings.host, self.settings.port
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            sock.bind((host, port))
        except OSError as error:
            sock.close()
            raise WarpshadeError(f"--host {host} --port {port}: cannot bind: "
                                 f"{error.strerror}") from None
        sock.listen(256)
        sock.set_inheritable(False)
        return sock

    # -- the sweeper ---------------------------------------------------------------------

    def _sweep_loop(self) -> None:
        settings = self.settings
        last_check = time.monotonic()
        while not self._stop.wait(settings.sweep_interval):
            try:
                for swept in self.store.sweep():
                    log.warning("job %s frame %s attempt %s: lease expired (worker %s); %s",
                                swept.job_id, swept.frame, swept.attempt, swept.worker_id,
                                "failed" if swept.failed else "re-queued")
                    remove_partial_outputs(settings.outputs_dir / swept.output, swept.attempt)
                # Frames every live worker is blocked from fail (the store logs each), so no
                # frame waits for nobody and no task is deferred for it again.
                self.store.fail_unclaimable(settings.lease_ttl)
                self.store.expire_idempotency_keys()
                if self.dispatcher is not None:
                    for job in self.dispatcher.retry_stalled():
                        log.warning("procrastinate job %s: its worker stopped heartbeating; "
                                    "retried", job)
                    self.dispatcher.reconcile(self.store)
                if time.monotonic() - last_check >= settings.check_interval:
                    last_check = time.monotonic()
                    for job_id, frame, reason in self.store.check_outputs(
                            settings.outputs_dir, grace=settings.lease_ttl):
                        log.warning("job %s frame %s: %s; re-queued", job_id, frame, reason)
            except StoreGone as error:
                if not self._store_gone:
                    log.error("%s; stopping the workers", error)
                    self._store_gone = True
                    threading.Thread(target=self._stop_workers, name="stop-workers",
                                     daemon=True).start()
            except Exception as error:  # noqa: BLE001 - a busy database: the next sweep retries
                log.warning("sweep failed: %s: %s", type(error).__name__, error)

    # -- local workers -------------------------------------------------------------------

    def worker_command(self) -> list[str]:
        s = self.settings
        command = [sys.executable, "-m", "warpshade.cli", "worker", "--data", str(s.data_dir),
                   "--lease-ttl", repr(s.lease_ttl), "--threads", str(s.render_threads),
                   "--max-lost", str(s.max_lost), "--max-retries", str(s.max_retries),
                   "--block-after", str(s.block_after),
                   "--poll", repr(s.poll_interval), "--queue", s.queue,
                   "--parent-pid", str(os.getpid())]
        if s.scene_root is not None:  # for jobs that carry no roots of their own
            command += ["--scene-root", str(s.scene_root)]
        return command

    def worker_env(self) -> dict:
        """The workers' environment: the database URL travels in WARPSHADE_DB, not on the
        command line (where `ps` would show its password)."""
        env = dict(os.environ)
        if self.settings.database_url:
            env["WARPSHADE_DB"] = self.settings.database_url
        return env

    def _supervise(self) -> None:
        delay = RESTART_DELAY
        started = [0.0] * len(self._workers)
        while not self._stop.is_set():
            with self._workers_lock:
                for i, proc in enumerate(self._workers):
                    if self._stop.is_set() or self._store_gone or (
                            proc is not None and proc.poll() is None):
                        continue
                    if proc is not None:
                        quick = time.monotonic() - started[i] < RESTART_MAX
                        delay = min(delay * 2, RESTART_MAX) if quick else RESTART_DELAY
                        log.warning("worker process %s exited with %s; starting another",
                                    proc.pid, proc.returncode)
                    self._workers[i] = subprocess.Popen(self.worker_command(),
                                                        stdin=subprocess.DEVNULL,
                                                        env=self.worker_env())
                    started[i] = time.monotonic()
            self._stop.wait(delay)

    def _stop_workers(self) -> None:
        with self._workers_lock:
            procs = [p for p in self._workers if p is not None and p.poll() is None]
            for proc in procs:
                proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + STOP_GRACE
            for proc in procs:
                try:
                    proc.wait(timeout=max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    log.warning("worker process %s did not stop; killing it", proc.pid)
                    proc.kill()
                    proc.wait()


def lock_data_dir(data_dir):
    """Hold DIR/serve.lock for as long as this process lives (an flock, released by the
    kernel however the process ends). Raises WarpshadeError naming the holder's pid when
    another `serve` holds it."""
    import fcntl

    data_dir.mkdir(parents=True, exist_ok=True)
    path = data_dir / "serve.lock"
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)  # not inherited (O_CLOEXEC)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.read(fd, 32).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise WarpshadeError(f"--data {data_dir}: another `warpshade serve` (pid {holder}) is "
                             "using it; stop it first, or give this one another --data") from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    return fd


def stop_on_signals(stop, signals=(signal.SIGTERM, signal.SIGINT)) -> None:
    """Call `stop()` on a thread of its own when one of `signals` arrives. A Python signal
    handler runs on the main thread between two bytecodes, possibly while that thread holds
    the lock `stop()` needs (`threading.Event.set` inside the main loop's `Event.wait`), so
    the handler only writes a byte to a pipe (the self-pipe trick)."""
    readable, writable = os.pipe()
    os.set_blocking(writable, False)

    def handler(signum, frame):
        try:
            os.write(writable, b"s")
        except BlockingIOError:  # the pipe is full: a stop is on its way already
            pass

    def watch():
        os.read(readable, 1)
        stop()

    threading.Thread(target=watch, name="signal-watch", daemon=True).start()
    for sig in signals:
        signal.signal(sig, handler)


def exit_with_parent(parent_pid: int, on_exit) -> None:
    """Have this worker process get SIGTERM when `parent_pid` ends (Linux), and watch for it
    on a thread elsewhere: `on_exit()` is called once the parent is gone."""
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        on_exit()

    if os.getppid() != parent_pid:
        on_exit()
        return
    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
