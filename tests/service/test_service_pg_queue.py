"""Acceptance on PostgreSQL with procrastinate carrying the work: a real `warpshade serve --db
postgresql://... --queue procrastinate` with two separate procrastinate worker processes
(lease TTL 2 s). Tasks are "try to advance frame X": a task for a frame that is not queued is
a no-op; a SIGKILLed worker's frame is re-run by the other within lease TTL + sweep, and its
procrastinate job, left in ``doing``, is swept by get_stalled_jobs + retry; a SIGSTOPped
worker that wakes late publishes nothing."""
from __future__ import annotations

import signal
import time

import psycopg
import pytest

from service import testing
from service.queue import QUEUE, TASK, Dispatcher, conninfo
from test_service_process import (LEASE_TTL, DirectRenders, Serve,
                                  check_a_killed_worker_loses_nothing,
                                  check_a_woken_stale_worker_publishes_nothing, check_outputs,
                                  wait_until)

pytestmark = pytest.mark.skipif(not hasattr(signal, "SIGSTOP"), reason="POSIX signals")


@pytest.fixture
def pg_url():
    yield from testing.database_url("postgresql")


@pytest.fixture
def serve(tmp_path, pg_url):
    started = []

    def start(**kw) -> Serve:
        server = Serve(tmp_path / "data", database_url=pg_url,
                       extra=("--queue", "procrastinate"), **kw)
        started.append(server)
        return server

    yield start
    for server in started:
        if server.proc.poll() is None:
            server.stop()


def tasks(url: str, *statuses: str) -> list[tuple]:
    """(procrastinate job id, frame id, status) of the frame tasks in these states."""
    with psycopg.connect(conninfo(url)) as conn:
        return conn.execute(
            "SELECT id, (args->>'frame_id')::int, status::text FROM procrastinate_jobs "
            "WHERE task_name = %s AND status::text = ANY(%s) ORDER BY id",
            (TASK, list(statuses))).fetchall()


def test_frames_run_as_procrastinate_tasks_and_a_task_for_a_held_or_done_frame_is_a_no_op(
        serve, pg_url, tmp_path):
    from service.store import JobStore

    server = serve(workers=2)
    settings = {"resolution": [32, 24]}
    jobs = [server.client.submit(scene="cornell_box.usda", frames="1-3", **settings)["id"]
            for _ in range(3)]
    held = server.client.submit(scene="showcase.usda", frames="1-2", paused=True, **settings)
    assert (held["state"], held["paused"]) == ("paused", True)
    held = held["id"]
    store = JobStore(pg_url)
    dispatcher = Dispatcher(pg_url, stalled_after=LEASE_TTL)
    try:
        # Submitting on hold deferred no task; tasks for its frames (late, or from elsewhere)
        # run and change nothing.
        assert {frame for _, frame, _ in tasks(pg_url, "todo", "doing", "succeeded")}.isdisjoint(
            f.id for f in store.frames_of(held))
        dispatcher.defer([(f.id, 0) for f in store.frames_of(held)])
        direct = DirectRenders(tmp_path / "direct")
        for job_id in jobs:
            check_outputs(server, server.wait_job(job_id), direct, "cornell_box.usda",
                          range(1, 4), same_bytes=True, **settings)
        wait_until(lambda: tasks(pg_url, "todo", "doing") == [], 30, "the held job's tasks ran")
        assert server.client.job(held)["state"] == "paused"
        assert [(f["state"], f["attempt"]) for f in server.client.frames(held)] == [
            ("queued", 0)] * 2
        assert server.client.action(held, "resume")["state"] in ("queued", "running")
        check_outputs(server, server.wait_job(held), direct, "showcase.usda", range(1, 3),
                      same_bytes=True, **settings)
        wait_until(lambda: tasks(pg_url, "todo", "doing") == [], 30, "every task finished")
        # A late or duplicate task for a published frame changes nothing.
        frame = server.frame(jobs[0], 2)
        [frame_id] = [f.id for f in store.frames_of(jobs[0]) if f.frame == 2]
        dispatcher.defer([(frame_id, 0)])
        wait_until(lambda: tasks(pg_url, "todo", "doing") == [], 30, "the duplicate task ran")
    finally:
        dispatcher.close()
        store.close()
    again = server.frame(jobs[0], 2)
    assert (again["attempt"], again["state"], again["sha256"]) == (
        frame["attempt"], "succeeded", frame["sha256"])
    assert len(again["attempts"]) == 1
    assert all(w["state"] in ("idle", "rendering") for w in server.live_workers())
    assert len(server.live_workers()) == 2


def test_a_procrastinate_worker_killed_mid_frame_is_swept_and_its_frame_rerun(
        serve, pg_url, tmp_path):
    server = serve(workers=2)
    check_a_killed_worker_loses_nothing(server, tmp_path, label="procrastinate: ")
    # The dead worker's procrastinate job did not stay in `doing`: the sweep retried it.
    wait_until(lambda: "its worker stopped heartbeating; retried" in server.log(), 30,
               "the stalled-jobs sweep")
    wait_until(lambda: tasks(pg_url, "todo", "doing") == [], 30, "no task left behind")
    wait_until(lambda: len(server.live_workers()) == 2, 60, "a replacement worker")


def test_a_stopped_procrastinate_worker_that_wakes_late_publishes_nothing(serve, tmp_path):
    check_a_woken_stale_worker_publishes_nothing(serve(workers=2), tmp_path)


def test_procrastinate_needs_postgresql(tmp_path):
    from service.settings import ServiceSettings
    from warpshade.errors import SettingsError

    with pytest.raises(SettingsError, match="queue: procrastinate needs a PostgreSQL job store"):
        ServiceSettings(data_dir=tmp_path, queue="procrastinate")
    assert QUEUE == "warpshade-frames"


LONG = {"resolution": [640, 640], "spp": 64}    # about 10 s a frame on one core


def test_stopping_the_service_hands_a_procrastinate_workers_frame_back(serve, pg_url):
    from service.store import JobStore

    server = serve(workers=1)
    job_id = server.client.submit(scene="cornell_box.usda", frames="1", **LONG)["id"]
    wait_until(lambda: (server.frame(job_id, 1)["progress"] or 0) > 0, 60, "the render")
    stopping = time.monotonic()
    server.stop()  # SIGTERM: the worker stops before its next tile and hands the frame back
    stopped_in = time.monotonic() - stopping
    store = JobStore(pg_url)
    frame = store.frame(job_id, 1)
    assert (frame.state, frame.lost, frame.failures) == ("queued", 0, 0)
    [attempt] = store.attempts_of(frame.id)
    assert attempt.state == "released" and "handed back to the queue" in attempt.log
    assert [w["state"] for w in store.list_workers(LEASE_TTL, include_stopped=True)] == ["stopped"]
    store.close()
    assert tasks(pg_url, "doing") == []  # its task ended (as a released frame), not stalled
    print(f"\nprocrastinate, SIGTERM: service and worker stopped in {stopped_in:.2f}s, frame "
          "handed back")
