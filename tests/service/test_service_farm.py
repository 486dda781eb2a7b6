"""Many workers (issue 5), with real processes: `warpshade worker` processes started beside a
`warpshade serve` on the same store, as on other machines. A worker whose renders of a job
keep failing is blocked from it; when it is the only live worker the job's frames fail
naming it; a healthy worker renders them after a retry. Two workers share a job's frames and
each is busy most of the time (bench/service_throughput.py measures the same on 200
frames). Every test runs on SQLite and PostgreSQL."""
from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest

from service import testing
from service.store import JobStore
from test_service_process import LEASE_TTL, DirectRenders, Serve, check_outputs, wait_until

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))

import service_throughput  # noqa: E402  (bench/service_throughput.py)

pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGSTOP"), reason="POSIX signals")


@pytest.fixture(params=testing.DATABASES)
def database_url(request):
    yield from testing.database_url(request.param)


@pytest.fixture
def farm(tmp_path, database_url):
    """Start a `serve`, then `warpshade worker` processes on its store; all stopped after."""
    started: list = []

    class Farm:
        server: Serve

        def serve(self, **kw) -> Serve:
            self.server = Serve(tmp_path / "data", database_url=database_url, **kw)
            started.append(self.server)
            return self.server

        def worker(self, data: Path, *extra) -> subprocess.Popen:
            """`warpshade worker --data DATA --db <serve's store>`: a worker of another
            machine, whose own --data holds its view of the outputs."""
            log = open(tmp_path / f"worker-{len(started)}.log", "w")
            proc = subprocess.Popen(
                [sys.executable, "-m", "warpshade.cli", "worker", "--data", str(data), "--db",
                 self.server.db_url, "--lease-ttl", str(LEASE_TTL), *extra],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log,
                env=self.server.env, start_new_session=True)
            started.append(proc)
            return proc

    yield Farm()
    for item in reversed(started):
        if isinstance(item, Serve):
            if item.proc.poll() is None:
                item.stop()
        else:
            testing.stop_process(item)


def live_ids(server: Serve) -> list[str]:
    return [w["id"] for w in server.live_workers()]


def test_a_worker_that_keeps_failing_is_blocked_and_a_healthy_worker_renders_the_job(
        farm, tmp_path):
    server = farm.serve(workers=0, extra=("--block-after", "2", "--max-retries", "5"))
    # Worker A's machine has no usable output folder (its mount is a file): every frame it
    # renders fails to be written, an internal error.
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "outputs").write_text("not a folder")
    farm.worker(broken, "--block-after", "2", "--max-retries", "5")
    [a] = wait_until(lambda: live_ids(server), 60, "worker A")
    settings = {"resolution": [32, 24]}
    job = server.client.submit(scene="cornell_box.usda", frames="1", **settings)["id"]
    # A fails twice and is blocked; it is the only live worker, so the sweeper fails the
    # frame instead of leaving it queued for nobody.
    failed = server.wait_job(job, states=("failed",))
    [error] = failed["errors"]
    assert error["error"].startswith(
        f"not rendered: every live worker is blocked from job {job}: {a} (2 failed attempts, "
        "last: internal error: NotADirectoryError: [Errno 20] Not a directory: ")
    attempts = server.frame(job, 1)["attempts"]
    assert [(x["worker"], x["state"]) for x in attempts] == [(a, "failed"), (a, "failed")]
    log = server.client.log(job, 1)
    assert (f"worker {a} is now blocked from job {job}: 2 of its attempts failed (block "
            "after 2); other workers take the job's frames") in log
    assert log.rstrip().endswith("start a worker that can render it, then retry the job")
    listing = server.cli("workers")
    assert listing.returncode == 0, listing.stderr
    header, row = listing.stdout.splitlines()
    assert header.split() == ["ID", "STATE", "HOST", "PID", "DEVICE", "THREADS", "CORES",
                              "WARP", "FRAME", "BLOCKED"]
    fields = row.split()
    assert (fields[0], fields[1], fields[4], fields[5], fields[-2], fields[-1]) == (
        a, "idle", "cpu", "1", "-", str(job))
    assert f"job {job} frame 1: not rendered: every live worker is blocked" in server.log()

    # A healthy worker joins; the retry queues the frame; A stays blocked, B renders it.
    farm.worker(server.data)
    [b] = wait_until(lambda: [w for w in live_ids(server) if w != a], 60, "worker B")
    retried = server.cli("retry", job)
    assert retried.returncode == 0, retried.stderr
    done = server.wait_job(job)
    attempts = server.frame(job, 1)["attempts"]
    assert [(x["worker"], x["state"]) for x in attempts] == [
        (a, "failed"), (a, "failed"), (b, "succeeded")]
    check_outputs(server, done, DirectRenders(tmp_path / "direct"), "cornell_box.usda", [1],
                  same_bytes=True, **settings)
    workers = {w["id"]: w for w in server.client.workers()}
    assert (workers[a]["blocked_jobs"], workers[b]["blocked_jobs"]) == ([job], [])
    assert workers[b]["capabilities"]["device"] == "cpu"


@pytest.mark.slow
def test_two_workers_share_forty_frames_and_each_is_busy_most_of_the_time(farm, tmp_path):
    """Each worker renders with one thread; once both have frames they never wait for work
    (the next claim follows the publish), so each is busy for most of the window from the
    first claim to the last publish: the start of its first claim (up to one poll) and the
    end of the other's last frame are all it waits. Utilisation as the benchmark computes
    it."""
    frames = 40
    stage = service_throughput.write_stage(tmp_path / "turntable.usda", frames)
    server = farm.serve(workers=2, extra=("--threads", "1"))
    scene = server.client.upload(stage)
    job = server.client.submit(scene=scene, frames=f"1-{frames}", resolution=[320, 180],
                               spp=4)["id"]
    server.wait_job(job)
    store = JobStore(server.db_url)
    try:
        measured = service_throughput.utilisation(store, job)
    finally:
        store.close()
    shares = {w: m["frames"] for w, m in measured["workers"].items()}
    busy = {w: round(m["utilisation"], 3) for w, m in measured["workers"].items()}
    print(f"\n{frames} frames, 2 workers: {measured['frames_per_minute']:.0f} frames/min, "
          f"frames {shares}, busy {busy}")
    assert measured["frames"] == frames
    assert len(shares) == 2 and sum(shares.values()) == frames
    assert all(n > 0 for n in shares.values()), shares
    assert all(m["utilisation"] > 0.5 for m in measured["workers"].values()), busy
