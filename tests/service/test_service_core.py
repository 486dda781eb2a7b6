"""The job service's core, stepped by hand: `Worker.run_one()` against a `JobStore` with a
fake clock, no server and no waiting. Leases expire by moving the clock; heartbeats happen
when a test calls `worker.heartbeat()` (the lease TTL is 600 s, so the heartbeat thread never
beats during a test)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

import warpshade
from warpshade.film import read_exr
from service import jobs, testing
from service.settings import ServiceSettings
from service.errors import Conflict, InvalidRequest
from service.outputs import sha256_file
from service.store import JobStore, job_state
from service.worker import Worker

ROOT = Path(__file__).resolve().parents[2]
SCENES = ROOT / "scenes" / "usd"
TTL = 600.0


class Clock:
    def __init__(self):
        self.now = 1_000_000.0

    def __call__(self):
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += seconds


@pytest.fixture(params=testing.DATABASES)
def database_url(request):
    """Each test that uses the store runs on SQLite and on PostgreSQL (a fresh schema)."""
    yield from testing.database_url(request.param)


@pytest.fixture
def service(tmp_path, database_url):
    server = Service(tmp_path, SCENES, database_url=database_url)
    yield server
    server.store.close()


class Service:
    """Settings, a store on a fake clock, and helpers to submit and run jobs."""

    def __init__(self, tmp_path, scene_root, **overrides):
        self.clock = Clock()
        self.settings = ServiceSettings(data_dir=tmp_path / "data", scene_root=scene_root,
                                        lease_ttl=TTL, **overrides)
        self.store = JobStore(self.settings.db_url, clock=self.clock,
                              max_lost=self.settings.max_lost,
                              max_retries=self.settings.max_retries,
                              block_after=self.settings.block_after,
                              idempotency_ttl=self.settings.idempotency_ttl)
        self.tmp_path = tmp_path

    def submit(self, scene="cornell_box.usda", **request) -> int:
        request.setdefault("resolution", [32, 24])
        return self.store.create_job(jobs.make_spec(self.settings, scene=scene, **request))

    def worker(self, **kw) -> Worker:
        return Worker(self.settings, self.store, **kw)

    def drain(self, worker: Worker | None = None) -> list:
        worker = worker or self.worker()
        outcomes = []
        while (outcome := worker.run_one()) is not None:
            outcomes.append(outcome)
        return outcomes

    def frame(self, job_id: int, frame: int):
        return self.store.frame(job_id, frame)

    def output(self, job_id: int, frame: int) -> Path:
        return self.settings.outputs_dir / self.frame(job_id, frame).output

    def attempts(self, job_id: int, frame: int):
        return self.store.attempts_of(self.frame(job_id, frame).id)

    def job_state(self, job_id: int) -> str:
        job = self.store.job(job_id)
        return job_state(job, self.store.frame_counts([job_id]).get(job_id, {}))


def direct_render(tmp_path, scene: Path, frame: int, resolution=(32, 24), **settings) -> Path:
    """What `warpshade render --frame F` writes for the same frame."""
    out = tmp_path / f"direct-{scene.stem}-{frame}-{len(list(tmp_path.iterdir()))}.exr"
    warpshade.render_file(str(scene), warpshade.RenderSettings(
        resolution=resolution, time=float(frame), threads=1, **settings), exr_path=str(out))
    return out


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


# -- rendering and publishing ---------------------------------------------------------------

def test_frames_are_rendered_published_and_equal_a_direct_render(service, tmp_path):
    job = service.submit(frames="1-3")
    outcomes = service.drain()
    assert [(o.frame, o.state, o.attempt) for o in outcomes] == [
        (1, "succeeded", 1), (2, "succeeded", 1), (3, "succeeded", 1)]
    assert service.job_state(job) == "succeeded"
    for frame in (1, 2, 3):
        path = service.output(job, frame)
        assert path == service.settings.data_dir / "outputs" / str(job) / f"cornell_box.{frame:04d}.exr"
        assert path.read_bytes() == direct_render(tmp_path, SCENES / "cornell_box.usda",
                                                  frame).read_bytes()
        row = service.frame(job, frame)
        assert (row.size, row.sha256) == sha256_file(path)
    assert leftovers(path.parent) == []


def test_scene_and_bvh_are_kept_between_frames_of_static_geometry(service):
    service.submit(frames="1-3")
    assert [o.geometry for o in service.drain()] == ["built", "kept", "kept"]


def test_priority_first_then_first_come_first_served_and_pause(service):
    low = service.submit(frames="1", priority=0)
    high = service.submit(frames="1-2", priority=5)
    also_high = service.submit(frames="1", priority=5)
    paused = service.submit(frames="1", priority=9)
    service.store.set_paused(paused, True)
    order = [(o.job_id, o.frame) for o in service.drain()]
    assert order == [(high, 1), (high, 2), (also_high, 1), (low, 1)]
    assert service.job_state(paused) == "paused"
    service.store.set_paused(paused, False)
    assert [(o.job_id, o.frame) for o in service.drain()] == [(paused, 1)]
    assert service.job_state(paused) == "succeeded"


def test_canceled_queued_frames_are_never_rendered(service):
    job = service.submit(frames="1-3")
    service.store.cancel(job)
    assert service.drain() == []
    assert service.job_state(job) == "canceled"
    assert service.store.retry(job) == 3
    assert service.job_state(job) == "queued"
    assert len(service.drain()) == 3
    assert service.job_state(job) == "succeeded"


# -- cancel, stop, leases and fencing --------------------------------------------------------

def test_cancel_stops_a_running_render_at_the_next_heartbeat(service):
    # 32x48: three tiles of 16 rows; the cancel and one heartbeat happen after the first.
    job = service.submit(frames="1", resolution=[32, 48])
    tiles = []

    def on_progress(claim, done, total):
        tiles.append(done)
        if len(tiles) == 1:
            service.store.cancel(job)
            assert worker.heartbeat() is False  # this beat finds the frame canceled

    worker = service.worker(on_progress=on_progress)
    outcome = worker.run_one()
    assert outcome.state == "superseded"
    assert tiles == [16 * 32]  # pixels: nothing rendered after the beat that saw the cancel
    assert service.job_state(job) == "canceled"
    [attempt] = service.attempts(job, 1)
    assert attempt.state == "stopped"
    assert "canceled" in attempt.log and "nothing published" in attempt.log
    output = service.output(job, 1)
    assert not output.exists()
    assert not output.parent.exists() or leftovers(output.parent) == []


def test_a_stale_worker_cannot_overwrite_the_current_attempts_frame(service):
    job = service.submit(frames="1", resolution=[32, 48])
    b = service.worker(worker_id="worker-b")
    seen = []

    def stalls_past_its_lease(claim, done, total):
        if not seen:
            seen.append(claim.attempt)
            service.clock.advance(TTL + 1)  # A stops heartbeating (SIGSTOP) past its lease
            taken = b.run_one()             # B sweeps A's lease, renders attempt 2, publishes
            assert (taken.attempt, taken.state) == (2, "succeeded")

    a = service.worker(worker_id="worker-a", on_progress=stalls_past_its_lease)
    outcome = a.run_one()  # A wakes, finishes its render, and tries to publish attempt 1
    assert (outcome.attempt, outcome.state) == (1, "superseded")
    row = service.frame(job, 1)
    assert (row.state, row.attempt, row.lost) == ("succeeded", 2, 0)
    path = service.output(job, 1)
    assert (row.size, row.sha256) == sha256_file(path)
    first, second = service.attempts(job, 1)
    assert (first.worker_id, first.state) == ("worker-a", "lost")
    assert "publish refused" in first.log
    assert (second.worker_id, second.state) == ("worker-b", "succeeded")
    assert leftovers(path.parent) == []


def test_lost_leases_do_not_use_retries_but_a_frame_that_keeps_killing_workers_fails(service):
    job = service.submit(frames="1")
    for attempt in (1, 2, 3):
        claim = service.store.claim(f"doomed-{attempt}", TTL)
        assert claim.attempt == attempt
        service.clock.advance(TTL + 1)  # the worker died: no heartbeat
    assert service.store.claim("next", TTL) is None  # the third loss failed the frame
    row = service.frame(job, 1)
    assert (row.state, row.lost, row.failures) == ("failed", 3, 0)
    assert "lost its worker 3 times" in row.error and "doomed-3" in row.error
    assert [a.state for a in service.attempts(job, 1)] == ["lost", "lost", "lost"]
    assert service.job_state(job) == "failed"


def test_one_lost_lease_is_rerun_and_succeeds(service):
    job = service.submit(frames="1")
    service.store.claim("died", TTL)
    service.clock.advance(TTL + 1)
    [outcome] = service.drain()
    assert (outcome.attempt, outcome.state) == (2, "succeeded")
    assert [a.state for a in service.attempts(job, 1)] == ["lost", "succeeded"]
    assert service.frame(job, 1).lost == 0


def test_a_renewed_lease_is_not_swept(service):
    job = service.submit(frames="1")
    claim = service.store.claim("alive", TTL)
    service.clock.advance(TTL * 0.9)
    assert service.store.renew(claim, "alive", TTL)
    service.clock.advance(TTL * 0.9)
    assert service.store.sweep() == []
    assert service.frame(job, 1).state == "running"


def test_a_stopping_worker_hands_its_frame_back_without_cost(service):
    job = service.submit(frames="1", resolution=[32, 48])
    worker = service.worker(on_progress=lambda claim, done, total: worker.stop())
    assert worker.run_one().state == "released"
    row = service.frame(job, 1)
    assert (row.state, row.lost, row.failures) == ("queued", 0, 0)
    [outcome] = service.drain()
    assert (outcome.attempt, outcome.state) == (2, "succeeded")
    assert [a.state for a in service.attempts(job, 1)] == ["released", "succeeded"]


# -- errors ---------------------------------------------------------------------------------

def test_a_scene_error_fails_the_frame_at_once_and_names_the_prim(service):
    bad = service.submit(frames="1-2", camera="/World/NoSuchCamera")
    good = service.submit(frames="1")
    outcomes = {(o.job_id, o.frame): o for o in service.drain()}
    assert outcomes[(good, 1)].state == "succeeded"
    for frame in (1, 2):
        row = service.frame(bad, frame)
        assert row.state == "failed"
        assert "/World/NoSuchCamera" in row.error
        assert len(service.attempts(bad, frame)) == 1  # not retried: it would fail again
    assert service.job_state(bad) == "failed"


def test_an_internal_error_is_retried_within_its_budget(service, monkeypatch):
    job = service.submit(frames="1-2")
    worker = service.worker()
    real_prepare = worker.scenes.prepare
    calls = []

    def flaky(path, settings, origin_time, *confinement):
        calls.append(settings.time)
        if settings.time == 1.0 or len(calls) <= 1:
            raise RuntimeError("disk hiccup")
        return real_prepare(path, settings, origin_time, *confinement)

    monkeypatch.setattr(worker.scenes, "prepare", flaky)
    outcomes = service.drain(worker)
    assert [(o.frame, o.state) for o in outcomes] == [(1, "queued"), (1, "failed"),
                                                      (2, "succeeded")]
    row = service.frame(job, 1)
    assert row.failures == 2 and row.error == "internal error: RuntimeError: disk hiccup"
    assert "Traceback" in service.attempts(job, 1)[0].log


def test_missing_or_changed_outputs_are_requeued_and_rendered_again(service):
    job = service.submit(frames="1-3")
    service.drain()
    originals = {f: service.output(job, f).read_bytes() for f in (1, 2, 3)}
    assert service.store.check_outputs(service.settings.outputs_dir, grace=10) == []
    service.output(job, 1).unlink()
    service.output(job, 2).write_bytes(b"not the frame")
    # Just published (inside the grace period): a worker may be between commit and rename.
    assert service.store.check_outputs(service.settings.outputs_dir, grace=10) == []
    service.clock.advance(11)
    requeued = service.store.check_outputs(service.settings.outputs_dir, grace=10)
    assert [(j, f) for j, f, _ in requeued] == [(job, 1), (job, 2)]
    assert "missing" in requeued[0][2] and "changed" in requeued[1][2]
    assert service.job_state(job) == "queued"
    assert [(o.frame, o.attempt) for o in service.drain()] == [(1, 2), (2, 2)]
    assert {f: service.output(job, f).read_bytes() for f in (1, 2, 3)} == originals
    assert service.job_state(job) == "succeeded"


def test_a_worker_dead_between_publish_and_rename_leaves_a_file_the_check_renames(service):
    from service.outputs import attempt_temp

    job = service.submit(frames="1-2")
    service.drain()
    originals = {f: service.output(job, f).read_bytes() for f in (1, 2)}
    # Frame 1's worker died after its publish committed, before its rename; frame 2's left
    # bytes that are not the published ones (and the EXR writer's own temporary file).
    kept = attempt_temp(service.output(job, 1), 1, "w-dead")
    service.output(job, 1).rename(kept)
    stray = attempt_temp(service.output(job, 2), 1, "w-dead")
    service.output(job, 2).rename(stray)
    stray.write_bytes(b"half a frame")
    writer_tmp = stray.parent / f".{stray.name}.tmp"
    writer_tmp.write_bytes(b"")
    service.clock.advance(11)
    requeued = service.store.check_outputs(service.settings.outputs_dir, grace=10)
    assert [(j, f) for j, f, _ in requeued] == [(job, 2)]
    assert service.output(job, 1).read_bytes() == originals[1] and not kept.exists()
    assert not stray.exists() and not writer_tmp.exists()
    assert [(o.frame, o.attempt) for o in service.drain()] == [(2, 2)]
    assert {f: service.output(job, f).read_bytes() for f in (1, 2)} == originals
    folder = service.output(job, 1).parent
    assert sorted(p.name for p in folder.iterdir()) == sorted(
        service.output(job, f).name for f in (1, 2))


# -- a publish interrupted by a database outage ---------------------------------------------

def outage(store, monkeypatch, tries: int, during=None, committed_first: bool = False):
    """Make the store's next `tries` publishes fail as a lost connection does, calling
    `during(try number)` at each; with `committed_first`, the first one commits before its
    answer is lost. Returns the list of tries made (each: the frame's state then)."""
    import sqlalchemy as sa

    real, made = store.publish, []

    def publish(claim, *args, **kwargs):
        made.append(store.frame(claim.job_id, claim.frame).state)
        if len(made) <= tries:
            if during is not None:
                during(len(made))
            if committed_first and len(made) == 1:
                assert real(claim, *args, **kwargs)
            raise sa.exc.OperationalError("UPDATE frames ...", {}, Exception(
                "server closed the connection unexpectedly"))
        return real(claim, *args, **kwargs)
    monkeypatch.setattr(store, "publish", publish)
    return made


@pytest.fixture
def fast_retries(tmp_path, database_url):
    server = Service(tmp_path, SCENES, database_url=database_url, poll_interval=0.01)
    yield server
    server.store.close()


def published_once(service, job: int, tmp_path) -> None:
    """Frame 1 succeeded by its first attempt, its file a direct render's, nothing left."""
    [attempt] = service.attempts(job, 1)
    assert (attempt.attempt, attempt.state, attempt.error) == (1, "succeeded", None)
    assert service.frame(job, 1).state == "succeeded" and service.job_state(job) == "succeeded"
    path = service.output(job, 1)
    assert path.read_bytes() == direct_render(tmp_path, SCENES / "cornell_box.usda",
                                              1).read_bytes()
    assert (service.frame(job, 1).size, service.frame(job, 1).sha256) == sha256_file(path)
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]


def test_a_publish_during_a_database_outage_is_tried_again_not_rendered_again(
        fast_retries, monkeypatch, tmp_path):
    service = fast_retries
    job = service.submit(frames="1")
    made = outage(service.store, monkeypatch, tries=3)
    [outcome] = service.drain()
    assert (outcome.state, outcome.attempt) == ("succeeded", 1)
    assert made == ["running"] * 4
    published_once(service, job, tmp_path)
    assert "the job store is unreachable (OperationalError" in service.attempts(job, 1)[0].log


def test_a_publish_whose_lease_was_swept_in_the_outage_commits_if_nobody_claimed_the_frame(
        fast_retries, monkeypatch, tmp_path):
    from service.outputs import remove_partial_outputs

    service = fast_retries

    def swept(attempt):  # the database is back for serve's sweeper first
        if attempt == 2:
            service.clock.advance(TTL + 1)
            for lost in service.store.sweep():
                remove_partial_outputs(service.settings.outputs_dir / lost.output,
                                       lost.attempt)
    job = service.submit(frames="1")
    made = outage(service.store, monkeypatch, tries=2, during=swept)
    [outcome] = service.drain()
    assert (outcome.state, outcome.attempt) == ("succeeded", 1)
    assert made == ["running", "running", "queued"]
    published_once(service, job, tmp_path)
    assert service.frame(job, 1).lost == 0


def test_a_publish_whose_answer_was_lost_is_not_published_twice(fast_retries, monkeypatch,
                                                                 tmp_path):
    service = fast_retries
    job = service.submit(frames="1")
    made = outage(service.store, monkeypatch, tries=1, committed_first=True)
    [outcome] = service.drain()
    assert outcome.state == "succeeded"
    assert made == ["running", "succeeded"]
    published_once(service, job, tmp_path)


def test_a_publish_after_the_frame_was_claimed_again_in_the_outage_is_superseded(
        fast_retries, monkeypatch, tmp_path):
    service = fast_retries
    job = service.submit(frames="1")
    other = service.worker(worker_id="worker-b")
    outcomes = []

    def claimed_again(attempt):  # swept and claimed by another worker, which publishes
        if attempt == 2:
            service.clock.advance(TTL + 1)
            monkeypatch.undo()
            outcomes.append(other.run_one())
            monkeypatch.setattr(service.store, "publish", flaky)
    made = outage(service.store, monkeypatch, tries=2, during=claimed_again)
    flaky = service.store.publish
    [outcome] = service.drain(service.worker(worker_id="worker-a"))
    assert [(o.state, o.attempt) for o in outcomes] == [("succeeded", 2)]
    assert (outcome.state, outcome.attempt) == ("superseded", 1)
    assert made == ["running", "running", "succeeded"]
    assert [a.state for a in service.attempts(job, 1)] == ["lost", "succeeded"]
    path = service.output(job, 1)
    assert path.read_bytes() == direct_render(tmp_path, SCENES / "cornell_box.usda",
                                              1).read_bytes()
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]


# -- geometry kept, refit or rebuilt between frames -----------------------------------------

ANIMATED = """#usda 1.0
(
    startTimeCode = 1
    endTimeCode = 3
    upAxis = "Y"
)
def Camera "Cam"
{{
    float focalLength = 35
    float horizontalAperture = 24
    float verticalAperture = 18
    double3 xformOp:translate{camera}
    uniform token[] xformOpOrder = ["xformOp:translate"]
}}
def DistantLight "Sun"
{{
    float inputs:intensity = 1
    float3 xformOp:rotateXYZ.timeSamples = {{ 1: (-30, 20, 0), 3: (-60, -20, 0) }}
    uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]
}}
def Mesh "Quad"
{{
    int[] faceVertexCounts = [4, 3]
    int[] faceVertexIndices = [0, 1, 2, 3, 0, 2, 4]
    point3f[] points{points}
    color3f[] primvars:displayColor = [(0.8, 0.5, 0.3)]
}}
def Mesh "Tri"
{{
    int[] faceVertexCounts = [3]
    int[] faceVertexIndices = [0, 1, 2]
    point3f[] points = [(-1.5, 0.5, 0.5), (-0.5, 0.5, 0.5), (-1, 1.2, 0.5)]
    token visibility{visibility}
}}
def Sphere "Ball"
{{
    double radius = 0.6
    double3 xformOp:translate{ball}
    uniform token[] xformOpOrder = ["xformOp:translate"]
}}
"""
STILL_POINTS = " = [(-2, -1, 0), (2, -1, 0), (2, 1, -1), (-2, 1, 0), (0, -2, 0)]"
MOVING_POINTS = (".timeSamples = { 1: [(-2, -1, 0), (2, -1, 0), (2, 1, -1), (-2, 1, 0), (0, -2, 0)],"
                 " 3: [(-2, -1, 1), (2, -1, 0), (2, 1, -2), (-2, 1.5, 0), (0, -2, 0.5)] }")
STILL_CAMERA = " = (0, 0, 6)"
MOVING_CAMERA = ".timeSamples = { 1: (0, 0, 6), 2: (0.3, 0.1, 6), 3: (-0.2, 0, 5) }"
STILL_BALL = " = (0.5, 0, 1)"
MOVING_BALL = ".timeSamples = { 1: (0.5, 0, 1), 3: (-0.5, 0.4, 1) }"
SHOWN = ' = "inherited"'
HIDDEN_AT_2 = '.timeSamples = { 1: "inherited", 2: "invisible" }'


@pytest.mark.parametrize("camera, points, ball, visibility, expected", [
    (STILL_CAMERA, STILL_POINTS, STILL_BALL, SHOWN, ["built", "kept", "kept"]),
    (MOVING_CAMERA, STILL_POINTS, STILL_BALL, SHOWN, ["built", "kept", "kept"]),
    (STILL_CAMERA, MOVING_POINTS, STILL_BALL, SHOWN, ["built", "refit", "refit"]),
    (STILL_CAMERA, STILL_POINTS, MOVING_BALL, SHOWN, ["built", "kept", "kept"]),
    (STILL_CAMERA, STILL_POINTS, STILL_BALL, HIDDEN_AT_2, ["built", "rebuilt", "kept"]),
], ids=["light-moves", "camera-moves", "points-move", "sphere-moves", "mesh-hides"])
def test_frames_equal_warpshade_render_frames_whatever_the_bvh_did(
        tmp_path, database_url, camera, points, ball, visibility, expected):
    """The triangle BVH is kept while only the camera, lights or analytic shapes move (shapes
    have their own small BVH, rebuilt every frame), refit when points move, rebuilt when the
    topology changes; every frame's EXR is byte for byte what `warpshade render --frames`
    writes, also from a worker that starts in the middle of the job."""
    from warpshade.cli import main

    scenes = tmp_path / "scenes"
    scenes.mkdir()
    stage = scenes / "animated.usda"
    stage.write_text(ANIMATED.format(camera=camera, points=points, ball=ball,
                                     visibility=visibility))
    service = Service(tmp_path, scenes, database_url=database_url)
    job = service.submit("animated.usda", frames="1-3", resolution=[48, 36], spp=4)
    first, second = service.worker(), service.worker()
    outcomes = [first.run_one(), first.run_one()]
    outcomes.append(second.run_one())  # starts at frame 3: its origin is still frame 1's
    assert [o.geometry for o in outcomes] == expected[:2] + ["built"]
    assert main(["render", str(stage), "--frames", "1:3", "--res", "48x36", "--spp", "4",
                 "-o", str(tmp_path / "cli.####.exr"), "-q"]) == 0
    for frame in (1, 2, 3):
        served = service.output(job, frame).read_bytes()
        assert served == (tmp_path / f"cli.{frame:04d}.exr").read_bytes(), frame
    assert not np.array_equal(read_exr(str(service.output(job, 1))),
                              read_exr(str(service.output(job, 3))))  # the frames do differ
    # One worker through the whole job reports what it did with the BVH at every frame.
    service.store.close()
    again = Service(tmp_path / "again", scenes, database_url=database_url)
    again.submit("animated.usda", frames="1-3", resolution=[48, 36], spp=4)
    assert [o.geometry for o in again.drain()] == expected
    again.store.close()


# -- job requests ---------------------------------------------------------------------------

@pytest.mark.parametrize("text, frames", [
    ("1-3", (1, 2, 3)), ("7", (7,)), ("1-9x4", (1, 5, 9)), ("3, 1-2 ,3", (1, 2, 3)),
    ("0", (0,)),
])
def test_frame_lists(text, frames):
    assert jobs.parse_frames(text, limit=100) == frames


@pytest.mark.parametrize("text, message", [
    ("abc", "'abc' is not N, A-B or A-BxSTEP"), ("", "is not a frame list"),
    ("5-1", "empty range"), ("1-1000", "more than 100 frames"), ("-3", "is not N"),
    ("1-5x0", "empty range"),
])
def test_bad_frame_lists_name_the_field(text, message):
    with pytest.raises(jobs.InvalidRequest, match="frames") as error:
        jobs.parse_frames(text, limit=100)
    assert message in str(error.value)


@pytest.mark.parametrize("template, message", [
    ("/etc/{frame}.exr", "inside the output root"), ("../{frame}.exr", "inside the output root"),
    ("a/../../{frame}.exr", "inside the output root"), ("{job}.exr", "must contain {frame}"),
    ("{frame}.png", "must end in .exr"), ("{user}{frame}.exr", "unknown field {user}"),
    ("{frame", "not a valid template"),
])
def test_output_templates_may_not_leave_the_output_root(template, message):
    with pytest.raises(jobs.InvalidRequest) as error:
        jobs.check_output_template(template)
    assert str(error.value).startswith("output: ") and message in str(error.value)


def test_a_custom_output_template_and_output_conflicts(service):
    job = service.submit(frames="1-2", output="shots/{name}_v1/{frame:03d}.exr", name="hero")
    service.drain()
    assert service.output(job, 2) == service.settings.outputs_dir / "shots" / "hero_v1" / "002.exr"
    assert service.output(job, 2).is_file()
    with pytest.raises(Conflict, match=r"output: shots/hero_v1/002.exr already belongs to job"):
        service.submit(frames="2-3", output="shots/{name}_v1/{frame:03d}.exr", name="hero")


def test_an_idempotency_key_returns_its_job_within_its_ttl_and_is_forgotten_after(
        tmp_path, database_url):
    service = Service(tmp_path, SCENES, database_url=database_url, idempotency_ttl=3600.0)
    store = service.store

    def submit(key, frames="1"):
        spec = jobs.make_spec(service.settings, scene="cornell_box.usda", frames=frames,
                              resolution=[32, 24], output=f"{key}-{{job}}/{{frame}}.exr")
        return store.submit_job(spec, key, f"request {frames}")
    try:
        first, created = submit("nightly")
        assert created
        service.clock.advance(3599)  # a retry within the TTL: the same job
        assert submit("nightly") == (first, False)
        with pytest.raises(Conflict, match="'nightly' was used for job"):
            submit("nightly", frames="2")
        assert store.expire_idempotency_keys() == 0
        service.clock.advance(1)  # the TTL has passed: the key names no job any more
        again, created = submit("nightly")
        assert created and again != first
        assert submit("nightly") == (again, False)  # ... and names the new one from now on
        other, _ = submit("weekly")
        service.clock.advance(3600)
        assert store.expire_idempotency_keys() == 2  # the sweep forgets both keys
        assert store.expire_idempotency_keys() == 0
        assert submit("weekly", frames="2")[1]  # a new job, not a 409
        assert [store.job(j).id for j in (first, again, other)] == [first, again, other]
    finally:
        store.close()


def test_scene_paths_stay_inside_the_scene_root(tmp_path):
    root = tmp_path / "root"
    (root / "sub").mkdir(parents=True)
    (root / "sub" / "ok.usda").write_text("#usda 1.0\n")
    (tmp_path / "outside.usda").write_text("#usda 1.0\n")
    (root / "escape.usda").symlink_to(tmp_path / "outside.usda")
    settings = ServiceSettings(data_dir=tmp_path / "d", scene_root=root)
    assert jobs.resolve_scene("sub/ok.usda", settings, lambda i: None) == str(root / "sub" / "ok.usda")
    for ref, message in [("../outside.usda", "may not contain '..'"),
                         ("sub/../sub/ok.usda", "may not contain '..'"),
                         (str(tmp_path / "outside.usda"), "outside the scene root"),
                         ("escape.usda", "outside the scene root"),
                         ("sub/missing.usda", "is not a file"),
                         ("sub", "is not a file"),
                         ("a" * 64, "no uploaded scene")]:
        with pytest.raises(jobs.InvalidRequest, match="^scene: ") as error:
            jobs.resolve_scene(ref, settings, lambda i: None)
        assert message in str(error.value), ref
    no_root = ServiceSettings(data_dir=tmp_path / "d")
    with pytest.raises(jobs.InvalidRequest, match="no --scene-root"):
        jobs.resolve_scene("sub/ok.usda", no_root, lambda i: None)


def test_a_lost_attempts_partial_files_are_removed_when_its_lease_is_swept(service):
    job = service.submit(frames="1")
    claim = service.store.claim("died-writing", TTL)
    folder = service.output(job, 1).parent
    folder.mkdir(parents=True)
    partial = [folder / ".cornell_box.0001.exr.attempt1.died-writing.tmp.exr",
               folder / "..cornell_box.0001.exr.attempt1.died-writing.tmp.exr.x1y2.tmp.exr"]
    for path in partial:
        path.write_bytes(b"half an EXR")
    unrelated = folder / ".cornell_box.0001.exr.attempt10.other.tmp.exr"
    unrelated.write_bytes(b"another attempt's")
    service.clock.advance(TTL + 1)
    [outcome] = service.drain()
    assert (claim.attempt, outcome.attempt, outcome.state) == (1, 2, "succeeded")
    assert leftovers(folder) == [unrelated.name]


def test_a_stage_resolution_over_the_service_limit_fails_the_frame(tmp_path, database_url):
    """Refused at submit (the stage's render settings say 640x640); a job submitted under a
    larger limit is failed by the worker with the limit the job carries."""
    service = Service(tmp_path, SCENES, max_samples_per_frame=100_000,
                      database_url=database_url)
    with pytest.raises(InvalidRequest) as refused:
        jobs.make_spec(service.settings, scene="cornell_box.usda")
    assert str(refused.value) == (
        "resolution: 640x640 (from the stage) at 1 spp is 409600 samples a frame, more than "
        "this service's limit of 100000")
    spec = jobs.make_spec(service.settings.replace(max_samples_per_frame=1 << 20),
                          scene="cornell_box.usda")
    job = service.store.create_job(dataclasses.replace(spec, max_samples=100_000))
    [outcome] = service.drain()
    assert outcome.state == "failed"
    assert service.frame(job, 1).error == (
        "resolution: 640x640 (from the stage) at 1 spp is 409600 samples a frame, more than "
        "this service's limit of 100000")
    service.store.close()


def test_claims_lock_rows_on_postgresql():
    """The PostgreSQL store (issue 5) claims with row locks: concurrent claimers skip each
    other's rows instead of queueing on one lock. SQLite ignores the clause."""
    from sqlalchemy.dialects import postgresql, sqlite

    from service.store import next_frame_query

    on_postgres = str(next_frame_query().compile(dialect=postgresql.dialect()))
    assert on_postgres.rstrip().endswith("FOR UPDATE OF frames SKIP LOCKED")
    assert "FOR UPDATE" not in str(next_frame_query().compile(dialect=sqlite.dialect()))
    # A worker's claim also skips the jobs it is blocked from, under the same row locks.
    for_worker = str(next_frame_query(worker_id="w").compile(dialect=postgresql.dialect()))
    assert "NOT (EXISTS (SELECT * \nFROM worker_failures" in for_worker
    assert for_worker.rstrip().endswith("FOR UPDATE OF frames SKIP LOCKED")


def test_heartbeats_record_the_renders_progress(service):
    job = service.submit(frames="1", resolution=[32, 48])  # three tiles of 16 rows
    seen = []

    def beat_after_the_first_tile(claim, done, total):
        if not seen:
            assert worker.heartbeat() is True
            seen.append(service.frame(job, 1).progress)

    worker = service.worker(on_progress=beat_after_the_first_tile)
    assert worker.run_one().state == "succeeded"
    assert seen == [pytest.approx(16 / 48)]
    assert service.frame(job, 1).progress == 1.0


# -- a worker that keeps failing a job is blocked from it ------------------------------------

def broken_worker(service: Service, worker_id: str) -> Worker:
    """A worker on the same store whose output folder is unusable (its `outputs` is a file,
    as when a machine's shared mount is missing): each frame it renders fails to be
    written, an internal error, wherever the scene is fine."""
    data = service.tmp_path / f"data-{worker_id}"
    data.mkdir(parents=True)
    (data / "outputs").write_text("not a folder")
    return Worker(service.settings.replace(data_dir=data), service.store, worker_id=worker_id)


NOT_A_FOLDER = "internal error: NotADirectoryError: [Errno 20] Not a directory: "


def test_a_worker_that_keeps_failing_a_job_is_blocked_and_another_does_its_frames(
        tmp_path, database_url):
    service = Service(tmp_path, SCENES, database_url=database_url, max_retries=3,
                      block_after=2)
    job = service.submit(frames="1-2")
    other = service.submit(frames="1")
    a = broken_worker(service, "worker-a")
    first, second = a.run_one(), a.run_one()
    assert [(o.job_id, o.frame, o.attempt, o.state) for o in (first, second)] == [
        (job, 1, 1, "queued"), (job, 1, 2, "queued")]  # retried: its budget is 3
    assert first.error.startswith(NOT_A_FOLDER)
    blocked_log = service.attempts(job, 1)[1].log
    assert blocked_log.rstrip().endswith(
        f"worker worker-a is now blocked from job {job}: 2 of its attempts failed (block "
        "after 2); other workers take the job's frames")
    assert "worker-a is now blocked" not in service.attempts(job, 1)[0].log
    # Blocked from that job only: its next claim skips both of its frames for the other job.
    third = a.run_one()
    assert (third.job_id, third.frame, third.state) == (other, 1, "queued")
    b = service.worker(worker_id="worker-b")
    done = service.drain(b)
    assert sorted((o.job_id, o.frame, o.state) for o in done) == [
        (job, 1, "succeeded"), (job, 2, "succeeded"), (other, 1, "succeeded")]
    assert [(x.worker_id, x.state) for x in service.attempts(job, 1)] == [
        ("worker-a", "failed"), ("worker-a", "failed"), ("worker-b", "succeeded")]
    assert [x.worker_id for x in service.attempts(job, 2)] == ["worker-b"]
    assert service.output(job, 1).read_bytes() == direct_render(
        tmp_path, SCENES / "cornell_box.usda", 1).read_bytes()
    assert service.job_state(job) == "succeeded"
    listed = {w["id"]: w["blocked_jobs"] for w in service.store.list_workers(TTL)}
    assert listed == {"worker-a": [job], "worker-b": []}


def test_frames_every_live_worker_is_blocked_from_fail_naming_the_workers(
        tmp_path, database_url):
    service = Service(tmp_path, SCENES, database_url=database_url, max_retries=5,
                      block_after=2)
    job = service.submit(frames="1-2")
    a = broken_worker(service, "worker-a")
    b = service.worker(worker_id="worker-b")  # healthy, registered, but not claiming yet
    assert [o.state for o in (a.run_one(), a.run_one())] == ["queued", "queued"]
    assert a.run_one() is None  # blocked: nothing else to claim
    assert service.store.fail_unclaimable(TTL) == []  # worker-b is live and not blocked
    assert service.frame(job, 1).state == "queued"
    # worker-b goes silent for longer than a lease; worker-a keeps heartbeating.
    service.clock.advance(TTL + 1)
    service.store.worker_heartbeat("worker-a")
    failed = service.store.fail_unclaimable(TTL)
    assert [(j, f) for j, f, _ in failed] == [(job, 1), (job, 2)]
    error = failed[0][2]
    assert error.startswith(f"not rendered: every live worker is blocked from job {job}: "
                            f"worker-a (2 failed attempts, last: {NOT_A_FOLDER}")
    assert error.endswith("; start a worker that can render it, then retry the job")
    assert service.job_state(job) == "failed"
    assert service.frame(job, 2).error == error
    from service.api import format_log

    frame = service.frame(job, 2)
    assert format_log(frame, service.attempts(job, 2)) == (
        f"== job {job} frame 2: failed, no attempt yet ==\n{error}\n")
    assert service.store.fail_unclaimable(TTL) == []  # nothing left queued
    # Retry keeps the block (restart a fixed worker to lift it); a healthy worker does it.
    assert service.store.retry(job) == 2
    assert a.run_one() is None
    assert [(o.frame, o.state) for o in service.drain(b)] == [(1, "succeeded"),
                                                              (2, "succeeded")]


def test_block_after_zero_never_blocks_and_scene_errors_do_not_count(tmp_path, database_url):
    never = Service(tmp_path / "never", SCENES, database_url=database_url, max_retries=3,
                    block_after=0)
    job = never.submit(frames="1")
    a = broken_worker(never, "worker-a")
    assert [o.state for o in never.drain(a)] == ["queued", "queued", "queued", "failed"]
    assert never.frame(job, 1).failures == 4
    assert [w["blocked_jobs"] for w in never.store.list_workers(TTL)] == [[]]
    assert never.store.fail_unclaimable(TTL) == []
    never.store.close()
    # A scene error fails its frame at once, on any worker: it says nothing of the worker.
    scene = Service(tmp_path / "scene", SCENES, database_url=database_url, block_after=2)
    bad = scene.submit(frames="1-3", camera="/World/NoSuchCamera")
    worker = scene.worker(worker_id="worker-c")
    assert [(o.frame, o.state) for o in scene.drain(worker)] == [
        (1, "failed"), (2, "failed"), (3, "failed")]
    [listed] = [w for w in scene.store.list_workers(TTL) if w["id"] == "worker-c"]
    assert listed["blocked_jobs"] == []
    assert scene.job_state(bad) == "failed"
    scene.store.close()


def test_block_after_is_checked(tmp_path):
    from warpshade.errors import SettingsError

    with pytest.raises(SettingsError, match=r"^block_after: -1 is outside 0\.\.1000$"):
        ServiceSettings(data_dir=tmp_path, block_after=-1)


def test_a_stage_with_nothing_to_draw_publishes_an_empty_frame(tmp_path, database_url):
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    (scenes / "lights_only.usda").write_text(
        '#usda 1.0\ndef DistantLight "Sun" {}\ndef Camera "Cam" {}\n')
    service = Service(tmp_path, scenes, database_url=database_url)
    job = service.submit(scene="lights_only.usda", resolution=[16, 12])
    [outcome] = service.drain()
    assert (outcome.state, service.job_state(job)) == ("succeeded", "succeeded")
    np.testing.assert_array_equal(read_exr(str(service.output(job, 1))),
                                  np.zeros((12, 16, 4), np.float32))
    service.store.close()


# -- the machine's errors: a full output volume -----------------------------------------------

@pytest.fixture
def full_outputs(service, monkeypatch):
    """DIR/outputs full (a filled tmpfs where mounting is allowed, else the EXR write failing
    as OpenEXR fails on a full disk); yields a function that makes room."""
    with testing.full_volume(service.settings.outputs_dir) as free:
        if free is None:
            def full(path, *args, **kwargs):
                raise RuntimeError(f'Failed to write pixel data to image file "{path}". No '
                                   'space left on device.')
            monkeypatch.setattr(warpshade.film, "write_exr", full)
            free = monkeypatch.undo
        yield free


def test_a_full_output_volume_defers_the_frame_without_blocking_until_space_is_back(
        service, full_outputs, tmp_path):
    job = service.submit(frames="1")
    worker = service.worker(worker_id="worker-a")
    settings = service.settings
    for attempt in range(1, settings.block_after + settings.max_retries + 2):
        outcome = worker.run_one()
        assert (outcome.attempt, outcome.state) == (attempt, "deferred"), outcome
        assert "No space left on device" in outcome.error
        row = service.frame(job, 1)
        assert (row.state, row.failures, row.lost) == ("queued", 0, 0)
        assert row.error.startswith("environment error: ")
    assert [w["blocked_jobs"] for w in service.store.list_workers(TTL)] == [[]]
    assert service.store.fail_unclaimable(TTL) == []
    assert {a.state for a in service.attempts(job, 1)} == {"released"}
    assert "at no cost to its retries" in service.attempts(job, 1)[0].log
    full_outputs()  # space is back: the same worker renders the frame
    outcome = worker.run_one()
    assert outcome.state == "succeeded"
    assert service.output(job, 1).read_bytes() == direct_render(
        tmp_path, SCENES / "cornell_box.usda", 1).read_bytes()
    assert service.frame(job, 1).error is None
    assert leftovers(service.output(job, 1).parent) == []
