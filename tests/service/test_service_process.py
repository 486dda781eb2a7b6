"""Acceptance: a real `warpshade serve` (its own process group: the API and its worker
processes) on a free loopback port, driven over HTTP and through the `warpshade` command line,
with workers SIGKILLed, SIGSTOPped and SIGCONTed, and the whole service SIGKILLed and
restarted on the same --data. Lease TTL 2 s (heartbeat 0.67 s, sweep 1 s); small frames.

Every wait is a bounded poll of the service's state (never a sleep for work to happen); the
numbers each test measures are printed (`pytest -s`) and bounded by what the design promises,
with a margin for a loaded 2-core CI machine."""
from __future__ import annotations

import concurrent.futures
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import warpshade
from warpshade.film import read_exr
from service import testing
from service.client import Client
from service.store import sha256_file

ROOT = Path(__file__).resolve().parents[2]
SCENES = ROOT / "scenes" / "usd"
LEASE_TTL = 2.0
HEARTBEAT = LEASE_TTL / 3
SWEEP = LEASE_TTL / 2
# Slack for process scheduling on a loaded CI machine, on top of each promised bound.
MARGIN = 1.5
START_TIMEOUT = 90.0
JOB_TIMEOUT = 180.0

pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGSTOP"), reason="POSIX signals")


def wait_until(predicate, timeout: float, what: str, interval: float = 0.05):
    """Poll `predicate` until it returns something truthy; fail after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout}s waiting for {what}")
        time.sleep(interval)


class Serve:
    """`warpshade serve --data DIR --port 0 ...` in its own session (process group)."""

    def __init__(self, data: Path, *, workers: int = 2, env: dict | None = None,
                 extra: tuple = (), database_url: str | None = None):
        self.data = data
        data.mkdir(parents=True, exist_ok=True)
        info = data / "serve.json"
        if info.exists():
            info.unlink()
        self.log_path = data / f"serve-{time.monotonic_ns()}.log"
        self.env = {k: v for k, v in {**os.environ, **(env or {})}.items()
                    if k != "WARPSHADE_DB"}
        self.db_url = database_url or f"sqlite:///{data / 'jobs.sqlite'}"
        db = ("--db", database_url) if database_url else ()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "warpshade.cli", "serve", "--data", str(data), "--port", "0",
             "--workers", str(workers), "--lease-ttl", str(LEASE_TTL), "--scene-root",
             str(SCENES), *db, *extra],
            stdout=subprocess.DEVNULL, stderr=open(self.log_path, "w"), stdin=subprocess.DEVNULL,
            env=self.env, start_new_session=True)
        started = wait_until(lambda: self._started(info), START_TIMEOUT, "serve.json")
        self.url = started["url"]
        self.client = Client(self.url, self.env.get("WARPSHADE_TOKEN"))
        # At least: a standalone worker of the same store may be live already.
        wait_until(lambda: len(self.live_workers()) >= workers, START_TIMEOUT,
                   f"{workers} workers")

    def _started(self, info: Path):
        if self.proc.poll() is not None:
            raise AssertionError(f"serve exited with {self.proc.returncode}: {self.log()}")
        if info.exists():
            text = info.read_text()
            if text:
                started = json.loads(text)
                if started["pid"] == self.proc.pid:
                    return started
        return None

    def log(self) -> str:
        return self.log_path.read_text()

    def live_workers(self) -> list[dict]:
        return [w for w in self.client.workers() if w["state"] in ("idle", "rendering")]

    def worker_pid(self, worker_id: str) -> int:
        return next(w["pid"] for w in self.client.workers() if w["id"] == worker_id)

    def cli(self, *args, env: dict | None = None) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "warpshade.cli", *map(str, args),
                               "--server", self.url], capture_output=True, text=True,
                              env={**self.env, **(env or {})}, timeout=120)

    def wait_job(self, job_id: int, states=("succeeded",), timeout=JOB_TIMEOUT) -> dict:
        def finished():
            job = self.client.job(job_id)
            return job if job["state"] in ("succeeded", "failed", "canceled") else None
        job = wait_until(finished, timeout, f"job {job_id}")
        assert job["state"] in states, (job, self.log())
        return job

    def frame(self, job_id: int, frame: int) -> dict:
        return self.client.json("GET", f"/v1/jobs/{job_id}/frames/{frame}")

    def kill_all(self) -> None:
        """SIGKILL the whole service at once, API and workers (a machine crash)."""
        pids = [self.proc.pid] + [w["pid"] for w in self.live_workers()]
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=30)
        wait_until(lambda: not any(_alive(p) for p in pids), 30, "every process to end")
        self.client.close()

    def stop(self) -> None:
        """SIGTERM: `serve` stops its API, then its workers (each hands its frame back), and
        exits 0; none of its processes outlives it."""
        signalled = self.proc.poll() is None
        if signalled:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self.client.close()
        # Workers still running after `serve` (it was killed) end with it: SIGTERM via
        # PR_SET_PDEATHSIG, or their watch thread; give them a moment to finish.
        deadline = time.monotonic() + 10
        while _group_alive(self.proc.pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        survivors = _group_members(self.proc.pid) if _group_alive(self.proc.pid) else []
        if survivors:
            os.killpg(self.proc.pid, signal.SIGKILL)
        assert not survivors, (f"worker processes outlived `serve` (exit {self.proc.returncode}):"
                               f" {survivors}\n{self.log()}")
        if signalled:
            assert self.proc.returncode == 0, f"serve exited {self.proc.returncode}: {self.log()}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie (not yet reaped by its dead parent's reaper) counts as gone
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[-1][0] != "Z"
    except FileNotFoundError:
        return False


def _group_members(pgid: int) -> list[str]:
    """The live (not zombie) processes of group `pgid`: pid, state, parent, kernel wait
    channel, command line."""
    members = []
    for pid in (int(p) for p in os.listdir("/proc") if p.isdigit()):
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().split(") ")[-1].split()
            if int(fields[2]) != pgid or fields[0] == "Z":
                continue
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                command = f.read().replace(b"\0", b" ").decode(errors="replace").strip()
            with open(f"/proc/{pid}/wchan") as f:
                wchan = f.read()
        except (FileNotFoundError, ProcessLookupError):
            continue
        members.append(f"pid {pid} state {fields[0]} ppid {fields[1]} wchan {wchan}: {command}")
    return members


def _group_alive(pgid: int) -> bool:
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return False
        if not _group_members(pgid):
            return False
        time.sleep(0.1)
    return True


@pytest.fixture(params=testing.DATABASES)
def database_url(request):
    """Every acceptance test runs on SQLite and on PostgreSQL (a fresh schema), with
    separate worker processes."""
    yield from testing.database_url(request.param)


@pytest.fixture
def serve(tmp_path, database_url):
    started = []

    def start(**kw) -> Serve:
        server = Serve(tmp_path / "data", database_url=database_url, **kw)
        started.append(server)
        return server

    yield start
    for server in started:
        if server.proc.poll() is None:
            server.stop()


class DirectRenders:
    """`warpshade.render_file` of the same frames, rendered once each."""

    def __init__(self, folder: Path):
        self.folder = folder
        folder.mkdir(exist_ok=True)
        self.cache: dict = {}

    def __call__(self, scene: str, frame: int, **settings) -> Path:
        key = (scene, frame, json.dumps(settings, sort_keys=True))
        if key not in self.cache:
            out = self.folder / f"direct-{len(self.cache)}.exr"
            resolution = settings.pop("resolution", None)
            warpshade.render_file(str(SCENES / scene), warpshade.RenderSettings(
                resolution=tuple(resolution) if resolution else None, time=float(frame),
                **settings), exr_path=str(out))
            self.cache[key] = out
        return self.cache[key]


def check_outputs(server: Serve, job: dict, direct: DirectRenders, scene: str, frames,
                  same_bytes: bool, **settings) -> None:
    """Every frame published once, its file the record's, and equal to a direct render."""
    outputs = {o["frame"]: o for o in job["outputs"]}
    assert sorted(outputs) == list(frames)
    folder = server.data / "outputs" / str(job["id"])
    assert sorted(p.name for p in folder.iterdir()) == sorted(
        Path(o["path"]).name for o in outputs.values())  # nothing else: no duplicates, no temps
    for frame, output in outputs.items():
        path = Path(output["path"])
        assert (output["size"], output["sha256"]) == sha256_file(path)
        reference = direct(scene, frame, **settings)
        if same_bytes:
            # Compared as digests: pytest's diff of two differing EXRs' bytes takes minutes.
            assert sha256_file(path) == sha256_file(reference), (
                f"job {job['id']} frame {frame}: {path} differs from the direct render")
        else:  # uploaded: the header names the stored scene file; the pixels are the same
            np.testing.assert_array_equal(read_exr(str(path)), read_exr(str(reference)))


# -- 50 jobs × 3 frames from 8 clients ------------------------------------------------------

VARIANTS = [  # (scene, uploaded, settings)
    ("cornell_box.usda", False, {"resolution": [32, 24]}),
    ("showcase.usda", False, {"resolution": [32, 24], "spp": 2}),
    ("shadows.usda", False, {"resolution": [24, 16], "shadows": True}),
    ("cornell_box.usda", True, {"resolution": [24, 24], "spp": 3}),
]


def test_fifty_jobs_of_three_frames_from_eight_concurrent_clients(serve, tmp_path):
    server = serve(workers=2)
    specs = [(i, *VARIANTS[i % len(VARIANTS)], 1 + i % 3) for i in range(50)]

    def client_submits(k: int) -> list[tuple]:
        submitted = []
        with Client(server.url) as client:
            for i, scene, uploaded, settings, first in specs[k::8]:
                ref = client.upload(str(SCENES / scene)) if uploaded else scene
                job = client.submit(scene=ref, frames=f"{first}-{first + 2}", **settings)
                assert job["state"] in ("queued", "running", "succeeded")
                submitted.append((job["id"], scene, uploaded, settings, first))
        return submitted

    start = time.monotonic()
    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        submitted = [s for part in pool.map(client_submits, range(8)) for s in part]
    accepted = time.monotonic() - start
    assert len(submitted) == 50 and len({s[0] for s in submitted}) == 50
    for job_id, *_ in submitted:
        server.wait_job(job_id)
    finished = time.monotonic() - start
    direct = DirectRenders(tmp_path / "direct")
    for job_id, scene, uploaded, settings, first in submitted:
        check_outputs(server, server.client.job(job_id), direct, scene,
                      range(first, first + 3), same_bytes=not uploaded, **settings)
    exrs = list((server.data / "outputs").rglob("*.exr"))
    assert len(exrs) == 150
    print(f"\n50 jobs x 3 frames, 8 clients, 2 workers: all accepted in {accepted:.1f}s, "
          f"all 150 frames published in {finished:.1f}s")


# -- a worker SIGKILLed mid-frame -----------------------------------------------------------

SLOW = {"resolution": [400, 400], "spp": 16}    # about 1 s a frame on one core


def running_frame(server: Serve, job_id: int):
    """(frame, worker id) of a frame of the job being rendered, once there is one."""
    for f in server.client.frames(job_id):
        if f["state"] == "running" and f["worker"]:
            return f["frame"], f["worker"]
    return None


def test_a_worker_killed_mid_frame_loses_nothing(serve, tmp_path):
    server = serve(workers=2)
    check_a_killed_worker_loses_nothing(server, tmp_path)
    # The supervisor replaced the dead worker.
    wait_until(lambda: len(server.live_workers()) == 2, 60, "a replacement worker")
    assert "exited with -9; starting another" in server.log()


def check_a_killed_worker_loses_nothing(server, tmp_path, label="") -> None:
    """SIGKILL a worker mid-frame: the lease sweep marks its attempt lost and re-queues the
    frame within lease TTL + sweep, another worker re-runs it, and every published frame
    equals a direct render. (When the re-run starts depends on when a worker is free: the
    other one may be mid-frame, and the replacement must start; it is printed, not bounded.)"""
    job_id = server.client.submit(scene="cornell_box.usda", frames="1-3", **SLOW)["id"]
    frame, victim = wait_until(lambda: running_frame(server, job_id), 60, "a running frame")
    os.kill(server.worker_pid(victim), signal.SIGKILL)
    killed_at = time.time()
    job = server.wait_job(job_id)
    attempts = server.frame(job_id, frame)["attempts"]
    assert [(a["attempt"], a["state"]) for a in attempts] == [(1, "lost"), (2, "succeeded")]
    assert attempts[0]["worker"] == victim and attempts[1]["worker"] != victim
    assert "no heartbeat" in attempts[0]["error"]
    requeued_after = attempts[0]["finished_at"] - killed_at
    rerun_after = attempts[1]["started_at"] - killed_at
    print(f"\n{label}SIGKILLed worker's frame re-queued {requeued_after:.2f}s and re-claimed "
          f"{rerun_after:.2f}s after the kill (lease {LEASE_TTL}s + sweep {SWEEP}s)")
    assert requeued_after <= LEASE_TTL + SWEEP + MARGIN
    assert attempts[1]["started_at"] >= attempts[0]["finished_at"]
    check_outputs(server, job, DirectRenders(tmp_path / "direct"), "cornell_box.usda",
                  range(1, 4), same_bytes=True, **SLOW)


# -- a worker SIGSTOPped past its lease, then SIGCONTed -------------------------------------

STOPPED = {"resolution": [480, 480], "spp": 32}  # about 3 s a frame on one core


def test_a_stopped_worker_that_wakes_late_never_overwrites_the_current_attempt(serve, tmp_path):
    check_a_woken_stale_worker_publishes_nothing(serve(workers=2), tmp_path)


def check_a_woken_stale_worker_publishes_nothing(server, tmp_path):
    """SIGSTOP a worker mid-frame past its lease; the other worker re-runs the frame; after
    SIGCONT the woken one publishes nothing and the record's checksum is the file's."""
    job_id = server.client.submit(scene="cornell_box.usda", frames="1", **STOPPED)["id"]
    frame, sleeper = wait_until(lambda: running_frame(server, job_id), 60, "a running frame")
    pid = server.worker_pid(sleeper)
    os.kill(pid, signal.SIGSTOP)
    try:
        server.wait_job(job_id)  # re-run by the other worker while this one sleeps
    finally:
        os.kill(pid, signal.SIGCONT)
    first, second = server.frame(job_id, frame)["attempts"]
    assert (first["worker"], first["state"]) == (sleeper, "lost")
    assert second["worker"] != sleeper and second["state"] == "succeeded"

    def sleeper_gave_up():
        log = server.client.log(job_id, frame)
        part = log.split("attempt 2:")[0]
        return ("nothing published" in part or "publish refused" in part) and log
    log = wait_until(sleeper_gave_up, 30, "the woken worker to notice its lease is gone")
    assert "no longer this attempt's" in log or "publish refused" in log
    record = server.frame(job_id, frame)
    assert (record["attempt"], record["state"]) == (2, "succeeded")
    path = server.data / "outputs" / record["output"]
    assert (record["size"], record["sha256"]) == sha256_file(path)
    check_outputs(server, server.client.job(job_id), DirectRenders(tmp_path / "direct"),
                  "cornell_box.usda", [1], same_bytes=True, **STOPPED)
    # The woken worker is back at work and idle, not lost.
    wait_until(lambda: any(w["id"] == sleeper and w["state"] == "idle"
                           for w in server.client.workers()), 30, "the woken worker idle")


# -- the whole service SIGKILLed and restarted ----------------------------------------------

SMALL = {"resolution": [200, 200], "spp": 8}    # about 0.25 s a frame on one core


def test_the_whole_service_killed_and_restarted_completes_every_job(serve, tmp_path):
    server = serve(workers=2)
    jobs = [server.client.submit(scene="cornell_box.usda", frames="1-3", **SMALL)["id"]
            for _ in range(6)]

    def some_done_some_running():
        counts = [server.client.job(j)["frames"] for j in jobs]
        done = sum(c["succeeded"] for c in counts)
        running = sum(c["running"] for c in counts)
        return done >= 3 and running >= 1 and (done, running)
    done, running = wait_until(some_done_some_running, 90, "some frames done, some running")
    server.kill_all()
    restarted = serve(workers=2)
    finished = [restarted.wait_job(j) for j in jobs]
    direct = DirectRenders(tmp_path / "direct")
    lost = 0
    for job in finished:
        check_outputs(restarted, job, direct, "cornell_box.usda", range(1, 4), same_bytes=True,
                      **SMALL)
        for frame in range(1, 4):
            attempts = restarted.frame(job["id"], frame)["attempts"]
            assert attempts[-1]["state"] == "succeeded"
            lost += sum(a["state"] == "lost" for a in attempts)
    assert lost >= 1  # the frames running at the kill were re-run
    print(f"\nservice SIGKILLed with {done} frames done and {running} running; after the "
          f"restart all {len(jobs) * 3} frames published, {lost} lost attempts re-run")


# -- cancel of a running job ----------------------------------------------------------------

def cancel_when(server: Serve, job_id: int, ready, what: str) -> tuple[float, str]:
    """Once `ready(frame, log)` holds for frame 1 of the job (its log as stored by the last
    heartbeat), cancel the job; wait for the attempt to stop. Returns (seconds from the cancel
    request to the attempt's end, its log)."""
    def running():
        frame = server.frame(job_id, 1)
        return frame["state"] == "running" and ready(frame, server.client.log(job_id, 1))
    wait_until(running, 120, what)
    canceled_at = time.time()
    assert server.client.action(job_id, "cancel")["state"] == "canceled"

    def stopped():
        [attempt] = server.frame(job_id, 1)["attempts"]
        return attempt["finished_at"] and attempt
    attempt = wait_until(stopped, 30, "the render to stop")
    assert attempt["state"] == "stopped"
    return attempt["finished_at"] - canceled_at, server.client.log(job_id, 1)



LONG = {"resolution": [640, 640], "spp": 64}    # about 10 s a frame on one core


def test_cancel_stops_a_running_render_within_one_heartbeat(serve):
    server = serve(workers=1)
    job_id = server.client.submit(scene="cornell_box.usda", frames="1", **LONG)["id"]
    # Once a heartbeat has reported traced rows (kernels loaded, tiles running).
    delay, log = cancel_when(server, job_id, lambda frame, log: (frame["progress"] or 0) > 0,
                             "the render to start tracing")
    print(f"\ncancel took effect {delay:.2f}s after the request (heartbeat {HEARTBEAT:.2f}s; "
          f"the frame renders in about 10 s)")
    # One heartbeat, plus the tile in flight (640 x 16 rows at 64 spp, about 0.3 s).
    assert delay <= HEARTBEAT + MARGIN
    assert "no longer this attempt's" in log and "nothing published" in log
    assert not (server.data / "outputs" / str(job_id) / "cornell_box.0001.exr").exists()
    wait_until(lambda: server.live_workers()[0]["state"] == "idle", 10, "the worker idle")


# -- the command line, bad input, a corrupt upload, the token --------------------------------

def test_command_line_bad_input_and_a_corrupt_upload(serve, tmp_path):
    server = serve(workers=2)
    good = server.cli("submit", SCENES / "cornell_box.usda", "--frames", "1-2", "--res", "32x24")
    assert good.returncode == 0, good.stderr
    good_id = int(good.stdout.strip())
    broken = tmp_path / "broken.usda"
    broken.write_text('#usda 1.0\ndef Mesh "M" {\n  point3f[] points = [(0, 0\n')
    waited = server.cli("submit", broken, "--frames", "1-3", "--wait")
    assert waited.returncode == 1
    lines = waited.stderr.strip().splitlines()
    assert "failed: 0 of 3 frames succeeded" in lines[-4]
    for frame, line in zip((1, 2, 3), lines[-3:]):
        assert line.startswith(f"warpshade: error: frame {frame}: ") and \
            "cannot be opened as USD" in line, line
    assert server.wait_job(good_id)["state"] == "succeeded"  # the other job went on

    ok, bar = submit_on_a_terminal(server, "showcase.usda", "--frames", "1-2", "--res", "32x24",
                                   "--wait")
    assert ok.returncode == 0, bar
    ok_id = int(ok.stdout.strip())
    assert f"\rjob {ok_id} [" in bar and "100.0%" in bar  # the progress bar, drawn on a tty
    assert f"job {ok_id} succeeded: 2 frames in {server.data / 'outputs' / str(ok_id)}" in bar
    listing = server.cli("jobs")
    assert listing.returncode == 0
    rows = {line.split()[0]: line.split() for line in listing.stdout.splitlines()[1:]}
    assert rows[str(ok_id)][1:3] == ["succeeded", "2/2"]
    assert rows[str(good_id + 1)][1:3] == ["failed", "0/3"]
    status = server.cli("status", ok_id)
    assert status.stdout.splitlines()[0] == (f"job {ok_id} showcase: succeeded (2 succeeded); "
                                             "scene showcase.usda; priority 0")
    assert str(server.data / "outputs" / str(ok_id) / "showcase.0002.exr") in status.stdout
    logs = server.cli("logs", ok_id, 2)
    assert logs.returncode == 0 and f"job {ok_id} frame 2 attempt 1: succeeded" in logs.stdout
    canceled = server.cli("cancel", ok_id)  # a finished job stays as it is
    assert canceled.stdout.strip() == f"job {ok_id}: succeeded"
    held = server.cli("submit", "cornell_box.usda", "--frames", "3", "--res", "32x24",
                      "--name", "held", "--paused")
    assert held.returncode == 0 and "paused: 1 frames of held" in held.stderr, held.stderr
    held_id = int(held.stdout.strip())
    time.sleep(1.0)  # two idle workers poll every 0.25 s: neither claims the held frame
    assert server.client.frames(held_id)[0]["attempt"] == 0
    assert server.cli("resume", held_id).returncode == 0
    assert server.wait_job(held_id)["state"] == "succeeded"

    for args, message in [
        (("submit", "cornell_box.usda", "--frames", "abc"), "frames: 'abc' is not N, A-B"),
        (("submit", "../x.usda"), "scene: '../x.usda' may not contain '..' (HTTP 422)"),
        (("submit", "/srv/elsewhere/shot.usda"), "is outside the scene root"),
        (("submit", SCENES / "missing.usda"), "is not a file under the scene root"),
        (("submit", "cornell_box.usda", "--spp", "0"), "--spp: 0 is not a whole number from 1"),
        (("status", "9999"), "job 9999: no such job (HTTP 404)"),
    ]:
        result = server.cli(*args)
        assert result.returncode == 1, (args, result.stderr)
        assert result.stderr.startswith("warpshade: error: ") and message in result.stderr, \
            result.stderr
        assert "Traceback" not in result.stderr


def submit_on_a_terminal(server: Serve, *args):
    """`warpshade submit` with stderr on a pseudo-terminal; returns (process, stderr text)."""
    import pty

    controller, terminal = pty.openpty()
    try:
        proc = subprocess.run([sys.executable, "-m", "warpshade.cli", "submit", *map(str, args),
                               "--server", server.url], stdout=subprocess.PIPE, stderr=terminal,
                              text=True, env=server.env, timeout=120)
        os.close(terminal)
        terminal = None
        chunks = []
        while True:
            try:
                chunk = os.read(controller, 65536)
            except OSError:  # EIO: the terminal side is closed and drained
                break
            if not chunk:
                break
            chunks.append(chunk)
    finally:
        if terminal is not None:
            os.close(terminal)
        os.close(controller)
    return proc, b"".join(chunks).decode(errors="replace")


def test_stopping_the_service_hands_running_frames_back(serve):
    from service.store import JobStore

    server = serve(workers=1)
    job_id = server.client.submit(scene="cornell_box.usda", frames="1", **LONG)["id"]
    wait_until(lambda: (server.frame(job_id, 1)["progress"] or 0) > 0, 60, "the render")
    stopping = time.monotonic()
    server.stop()  # SIGTERM: the API stops, the worker stops before its next tile
    stopped_in = time.monotonic() - stopping
    store = JobStore(server.db_url)
    frame = store.frame(job_id, 1)
    assert (frame.state, frame.lost, frame.failures) == ("queued", 0, 0)
    [attempt] = store.attempts_of(frame.id)
    assert attempt.state == "released" and "handed back to the queue" in attempt.log
    assert [w["state"] for w in store.list_workers(LEASE_TTL, include_stopped=True)] == ["stopped"]
    assert "did not stop" not in server.log()
    store.close()
    print(f"\nSIGTERM: service and worker stopped in {stopped_in:.2f}s, frame handed back")


def test_the_token_and_refusing_an_open_address_without_one(serve, tmp_path):
    refused = subprocess.run([sys.executable, "-m", "warpshade.cli", "serve", "--data",
                              str(tmp_path / "open"), "--host", "0.0.0.0", "--port", "0"],
                             capture_output=True, text=True, timeout=60,
                             env={k: v for k, v in os.environ.items() if k != "WARPSHADE_TOKEN"})
    assert refused.returncode == 1
    assert refused.stderr.strip() == ("warpshade: error: --host 0.0.0.0: refusing to serve a "
                                      "non-loopback address without a token (set "
                                      "WARPSHADE_TOKEN)")
    server = serve(workers=1, env={"WARPSHADE_TOKEN": "let-me-in-let-me-in"})
    anonymous = server.cli("jobs", env={"WARPSHADE_TOKEN": ""})
    assert anonymous.returncode == 1
    assert "Authorization: a bearer token is required" in anonymous.stderr
    submitted = server.cli("submit", "cornell_box.usda", "--res", "32x24", "--wait", "-q")
    assert submitted.returncode == 0, submitted.stderr
