"""Faults a real `warpshade serve` survives (issue 14), on SQLite and PostgreSQL: a cancel takes
effect within two heartbeats in every phase of a render, reading a heavy stage and inside a
heavy physical tile included (the worker kills its render process); a full output volume
defers frames at no cost (no retry used, no worker blocked) until space is back, and a full
scene store answers uploads with 507; a standalone `warpshade worker` outlives a PostgreSQL
outage (a server of the test's own, stopped and started) and renders after it, with either
queue. Lease TTL 2 s (heartbeat 0.67 s).

The disk is made full for real: a small tmpfs mounted on DIR/outputs and DIR/scenes, filled
(root only; elsewhere these tests skip, and test_service_core's steppable test injects the
error instead). The latencies are printed (`pytest -s`)."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from service import testing
from service.client import ServiceUnavailable
from service.outputs import sha256_file
from test_service_process import (HEARTBEAT, LEASE_TTL, MARGIN, SCENES, DirectRenders, Serve,
                                  cancel_when, check_outputs, wait_until)
from test_service_process import database_url, serve  # noqa: F401 - the fixtures

pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGSTOP"), reason="POSIX signals")


def heavy_stage(path: Path, spheres: int) -> Path:
    """A stage of `spheres` small spheres on a grid, a camera and a distant light: reading it
    takes about 0.5 ms a sphere on one core."""
    lines = ['#usda 1.0', '(', '    defaultPrim = "World"', '    upAxis = "Y"', ')',
             'def Xform "World"', '{', '    def Camera "Camera"', '    {',
             '        double3 xformOp:translate = (0, 0, 40)',
             '        uniform token[] xformOpOrder = ["xformOp:translate"]', '    }',
             '    def DistantLight "Sun"', '    {', '        float inputs:intensity = 1', '    }']
    for i in range(spheres):
        lines += [f'    def Sphere "S{i}"', '    {', '        double radius = 0.2',
                  f'        double3 xformOp:translate = ({i % 100 - 50}, {i // 100 % 100 - 50}, '
                  f'{-(i // 10000)})',
                  '        uniform token[] xformOpOrder = ["xformOp:translate"]', '    }']
    path.write_text("\n".join(lines + ["}"]) + "\n")
    return path


@pytest.mark.slow
def test_cancel_takes_effect_within_two_heartbeats_while_reading_and_inside_a_tile(
        serve, tmp_path):
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    heavy_stage(scenes / "heavy.usda", 19_000)  # about 10 s of reading (under max_scene_prims)
    (scenes / "cornell_box.usda").write_bytes((SCENES / "cornell_box.usda").read_bytes())
    server = serve(workers=1, extra=("--scene-root", str(scenes)))

    # 1. Reading a heavy stage: the log says the read began, and nothing after it.
    job = server.client.submit(scene="heavy.usda", frames="1", resolution=[32, 24])["id"]
    reading, log = cancel_when(server, job, lambda f, log: "reading " in log,
                               "the worker to read the stage")
    assert "reading " in log and "stage opened" not in log, log
    assert "nothing published" in log

    # 2. Inside a heavy physical tile: 2048 x 16 rows at 32 spp and 256 light samples (about
    #    10 s a tile on one core); traced rows stay 0 until the first tile ends.
    job = server.client.submit(scene="cornell_box.usda", frames="1", resolution=[2048, 32],
                               spp=32, light_units="physical", light_samples=256)["id"]
    in_tile, log = cancel_when(
        server, job, lambda f, log: "stage opened" in log and not f["progress"],
        "the first tile to start")
    assert server.frame(job, 1)["progress"] in (0, None), log
    print(f"\ncancel took effect {reading:.2f}s after the request while reading a stage of "
          f"19000 spheres, {in_tile:.2f}s inside a physical tile (heartbeat {HEARTBEAT:.2f}s)")
    for delay in (reading, in_tile):
        assert delay <= 2 * HEARTBEAT + MARGIN
    assert not list((server.data / "outputs").rglob("*.exr"))  # nothing published, no temps
    # The worker goes on: its next frame starts a fresh render process. (The header names
    # the copy of the stage, so the pixels are compared.)
    job = server.client.submit(scene="cornell_box.usda", frames="1", resolution=[32, 24])
    check_outputs(server, server.wait_job(job["id"]), DirectRenders(tmp_path / "direct"),
                  "cornell_box.usda", [1], same_bytes=False, resolution=[32, 24])


# Without a token an upload says what it is (service/same_origin.py).
OCTETS = {"Content-Type": "application/octet-stream"}


@pytest.mark.slow
def test_a_full_disk_defers_frames_until_space_is_back_and_uploads_get_507(serve, tmp_path):
    data = tmp_path / "data"
    with testing.full_volume(data / "outputs") as free_outputs, \
            testing.full_volume(data / "scenes") as free_scenes:
        if free_outputs is None or free_scenes is None:
            pytest.skip("mounting a tmpfs needs root (test_service_core injects the error)")
        server = serve(workers=1)
        upload = b"#usda 1.0\n" + b"\n" * 200_000
        response = server.client.http.request("POST", "/v1/scenes", params={"filename": "a.usda"},
                                              content=upload, headers=OCTETS)
        assert response.status_code == 507, response.text
        assert response.json()["detail"].startswith("body: the service's scene store is out "
                                                    "of space (No space left on device)")
        assert not [p for p in (data / "scenes").iterdir() if p.name != "filler"]

        job = server.client.submit(scene="cornell_box.usda", frames="1",
                                   resolution=[32, 24])["id"]

        def deferred_twice():
            frame = server.frame(job, 1)
            done = [a for a in frame["attempts"] if a["finished_at"]]
            return len(done) >= 2 and frame["state"] == "queued" and frame
        frame = wait_until(deferred_twice, 60, "two attempts deferred by the full disk")
        assert "No space left on device" in frame["error"], frame
        assert {a["state"] for a in frame["attempts"] if a["finished_at"]} == {"released"}
        assert all(w["blocked_jobs"] == [] for w in server.client.workers())

        free_outputs()
        free_scenes()
        finished = server.wait_job(job, timeout=60)  # the worker's wait is at most 30 s
        check_outputs(server, finished, DirectRenders(tmp_path / "direct"), "cornell_box.usda",
                      [1], same_bytes=True, resolution=[32, 24])
        assert server.frame(job, 1)["error"] is None
        assert server.client.http.request("POST", "/v1/scenes", params={"filename": "a.usda"},
                                          content=upload, headers=OCTETS).status_code == 201
        server.stop()


# -- the database goes away ------------------------------------------------------------------

# How long the database stays away once the worker noticed: past psycopg's pool timeout
# (30 s), after which procrastinate's own worker gives up, for the procrastinate queue.
OUTAGE = {"procrastinate": 40.0, "poll": 5.0}


@pytest.fixture
def private_pg():
    server = testing.PrivatePostgres()
    yield server
    server.close()


@pytest.mark.slow
def test_a_standalone_worker_started_before_its_database_waits_for_it_and_renders(
        private_pg, tmp_path):
    """`warpshade worker` started while its PostgreSQL is down: it does not exit, it logs one
    line a try naming the database without its password, the waits growing, and once the
    database is up it registers and renders the job submitted then."""
    private_pg.stop()
    # The private server trusts every connection: the password is never asked for.
    url = private_pg.url.replace("postgres@", "postgres:not-this-password@")
    shown = private_pg.url.replace("postgres@", "postgres:***@")
    log_path = tmp_path / "worker.log"
    worker = subprocess.Popen(
        [sys.executable, "-m", "warpshade.cli", "worker", "--data", str(tmp_path / "data"),
         "--db", url, "--lease-ttl", str(LEASE_TTL)],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=open(log_path, "w"),
        start_new_session=True)
    server = None
    try:
        def tries():
            assert worker.poll() is None, log_path.read_text()
            found = [line for line in log_path.read_text().splitlines() if "unreachable" in line]
            return found if len(found) >= 4 else None
        lines = wait_until(tries, 60, "four tries of the worker")
        for line in lines:
            assert line.startswith(f"warpshade: warning: worker: job store {shown}: "
                                   "unreachable (connection failed: "), line
            assert "not-this-password" not in line
        waits = [float(line.rsplit("retrying in ", 1)[1].rstrip("s")) for line in lines]
        assert waits[:4] == [0.5, 1.0, 2.0, 4.0]
        assert worker.poll() is None

        private_pg.start()
        direct = DirectRenders(tmp_path / "direct")
        server = Serve(tmp_path / "data", workers=0, database_url=private_pg.url)
        [worker_id] = wait_until(lambda: [w["id"] for w in server.live_workers()], 90,
                                 "the worker to register")
        job = server.client.submit(scene="cornell_box.usda", frames="1-2", resolution=[32, 24])
        check_outputs(server, server.wait_job(job["id"], timeout=90), direct,
                      "cornell_box.usda", [1, 2], same_bytes=True, resolution=[32, 24])
        assert {server.frame(job["id"], f)["attempts"][-1]["worker"] for f in (1, 2)} == {
            worker_id}
        assert worker.poll() is None, log_path.read_text()
    finally:
        testing.stop_process(worker)
        if server is not None:
            server.stop()
    assert worker.returncode == 0, log_path.read_text()


@pytest.mark.slow
def test_a_frame_rendered_during_a_database_outage_is_published_after_it_not_rendered_again(
        private_pg, tmp_path):
    """The database goes away while a standalone worker renders a frame (a heavy stage,
    seconds of reading) and stays away past the lease: the worker keeps the whole file and
    publishes it when the database is back, by its first attempt (swept or not meanwhile)."""
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    heavy_stage(scenes / "heavy.usda", 10_000)  # about 5 s of reading
    server = Serve(tmp_path / "data", workers=0, database_url=private_pg.url,
                   extra=("--scene-root", str(scenes)))
    log_path = tmp_path / "worker.log"
    worker = subprocess.Popen(
        [sys.executable, "-m", "warpshade.cli", "worker", "--data", str(server.data),
         "--db", private_pg.url, "--lease-ttl", str(LEASE_TTL)],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=open(log_path, "w"),
        env=server.env, start_new_session=True)
    try:
        wait_until(lambda: server.live_workers(), 90, "the worker to register")
        job = server.client.submit(scene="heavy.usda", frames="1", resolution=[32, 24])["id"]
        wait_until(lambda: server.frame(job, 1)["state"] == "running", 60, "the claim")
        private_pg.stop()
        wait_until(lambda: f"publishing job {job} frame 1: OperationalError" in
                   log_path.read_text(), 120, "the render to end and its publish to fail")
        time.sleep(2 * LEASE_TTL)  # the lease expires meanwhile
        private_pg.start()
        done = server.wait_job(job, timeout=90)
        [attempt] = server.frame(job, 1)["attempts"]
        assert (attempt["attempt"], attempt["state"]) == (1, "succeeded"), attempt
        [output] = done["outputs"]
        assert (output["size"], output["sha256"]) == sha256_file(Path(output["path"]))
        folder = Path(output["path"]).parent
        assert [p.name for p in folder.iterdir()] == [Path(output["path"]).name]
        assert "the job store is unreachable" in server.client.log(job, 1)
        assert worker.poll() is None, log_path.read_text()
    finally:
        testing.stop_process(worker)
        server.stop()


@pytest.mark.slow
@pytest.mark.parametrize("queue", ["procrastinate", "poll"])
def test_a_standalone_worker_outlives_a_database_outage_and_renders_after_it(
        private_pg, tmp_path, queue):
    """`warpshade worker` (the README's second machine) against a PostgreSQL server of the
    test's own that is stopped (connections cut) and started again: the worker waits and
    reconnects, never exits, and renders the job submitted after the outage."""
    extra = ("--queue", queue)
    server = Serve(tmp_path / "data", workers=0, database_url=private_pg.url, extra=extra)
    log_path = tmp_path / "worker.log"
    worker = subprocess.Popen(
        [sys.executable, "-m", "warpshade.cli", "worker", "--data", str(tmp_path / "data"),
         "--db", private_pg.url, "--lease-ttl", str(LEASE_TTL), *extra],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=open(log_path, "w"),
        env=server.env, start_new_session=True)
    direct = DirectRenders(tmp_path / "direct")
    try:
        [worker_id] = wait_until(lambda: [w["id"] for w in server.live_workers()], 90,
                                 "the worker to register")
        job = server.client.submit(scene="cornell_box.usda", frames="1", resolution=[32, 24])
        server.wait_job(job["id"])

        private_pg.stop()
        # The outage lasts OUTAGE seconds from when the worker first notices it (a claim or
        # its idle heartbeat fails).
        wait_until(lambda: "OperationalError" in log_path.read_text(), 30,
                   "the worker to notice the outage")
        deadline = time.monotonic() + OUTAGE[queue]
        while time.monotonic() < deadline:
            assert worker.poll() is None, log_path.read_text()
            time.sleep(0.1)
        private_pg.start()

        def submitted():  # the API's first request after the outage may find a dead connection
            try:
                return server.client.submit(scene="cornell_box.usda", frames="1-2",
                                            resolution=[32, 24])
            except ServiceUnavailable:
                return None
        after = wait_until(submitted, 60, "the API to answer again")
        check_outputs(server, server.wait_job(after["id"], timeout=90), direct,
                      "cornell_box.usda", [1, 2], same_bytes=True, resolution=[32, 24])
        assert {server.frame(after["id"], f)["attempts"][-1]["worker"] for f in (1, 2)} == {
            worker_id}
        assert worker.poll() is None, log_path.read_text()
    finally:
        testing.stop_process(worker)
        server.stop()
    assert worker.returncode == 0, log_path.read_text()
