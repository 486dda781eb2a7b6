"""The HTTP API against a real uvicorn server on a free loopback port (in a thread), with the
frames rendered by `Worker.run_one()` steps in the test process: every route, every bad input
answered with a 4xx naming the field, the bearer token, uploads."""
from __future__ import annotations

import hashlib
import json
import socket
import struct
import threading
import time
from pathlib import Path

import httpx
import pytest
import uvicorn

from service import testing
from service.api import create_app
from service.settings import ServiceSettings
from service.store import sha256_file
from service.worker import Worker

ROOT = Path(__file__).resolve().parents[2]
SCENES = ROOT / "scenes" / "usd"
CORNELL = SCENES / "cornell_box.usda"
STARTUP_TIMEOUT = 20.0


class LiveServer:
    """`create_app(settings)` served by uvicorn on 127.0.0.1:<free port> in a thread."""

    def __init__(self, settings: ServiceSettings):
        self.settings = settings
        self.app = create_app(settings)
        self.store = self.app.state.store
        sock = socket.socket()
        sock.bind(("127.0.0.1", 0))
        sock.listen(64)
        self.url = f"http://127.0.0.1:{sock.getsockname()[1]}"
        self.server = uvicorn.Server(uvicorn.Config(self.app, log_level="warning"))
        self.thread = threading.Thread(target=self.server.run, kwargs={"sockets": [sock]},
                                       daemon=True)
        self.thread.start()
        deadline = time.monotonic() + STARTUP_TIMEOUT
        while not self.server.started:  # bounded: the server's own start-up, not work
            assert self.thread.is_alive() and time.monotonic() < deadline, "server did not start"
            time.sleep(0.01)
        token = settings.token
        # Without a token, a state-changing request must be JSON or octet-stream (a body-less
        # POST such as a cancel says JSON).
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=self.url, timeout=30,
                                 headers={"Content-Type": "application/json", **headers})

    def close(self):
        self.http.close()
        self.server.should_exit = True
        self.thread.join(timeout=10)
        self.store.close()

    def worker(self) -> Worker:
        return Worker(self.settings, self.store)

    def drain(self) -> list:
        worker, outcomes = self.worker(), []
        while (outcome := worker.run_one()) is not None:
            outcomes.append(outcome)
        return outcomes

    def upload(self, data: bytes, filename="scene.usda") -> httpx.Response:
        return self.http.post("/v1/scenes", params={"filename": filename}, content=data,
                              headers={"Content-Type": "application/octet-stream"})

    def submit(self, **job) -> httpx.Response:
        job.setdefault("resolution", [32, 24])
        return self.http.post("/v1/jobs", json=job)


@pytest.fixture(params=testing.DATABASES)
def database_url(request):
    """Every API test runs on SQLite and on PostgreSQL (a fresh schema)."""
    yield from testing.database_url(request.param)


@pytest.fixture
def live(tmp_path, database_url):
    server = LiveServer(ServiceSettings(data_dir=tmp_path / "data", scene_root=SCENES,
                                        max_upload_bytes=1 << 20, database_url=database_url,
                                        max_samples_per_frame=1 << 24, max_frames=500))
    yield server
    server.close()


def png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


# -- the whole path of a job ----------------------------------------------------------------

def test_upload_submit_render_and_fetch_every_output(live):
    data = CORNELL.read_bytes()
    uploaded = live.upload(data, "cornell_box.usda")
    assert uploaded.status_code == 201, uploaded.text
    scene = uploaded.json()["scene"]
    assert scene == hashlib.sha256(data).hexdigest()
    assert (live.settings.data_dir / "scenes" / f"{scene}.usda").read_bytes() == data
    assert live.upload(data, "again.usda").json()["scene"] == scene  # content-addressed

    created = live.submit(scene=scene, frames="1-2")
    assert created.status_code == 201, created.text
    job = created.json()
    assert (job["state"], job["name"], job["frames"]["total"]) == ("queued", "cornell_box", 2)
    assert [(o.frame, o.state) for o in live.drain()] == [(1, "succeeded"), (2, "succeeded")]

    job = live.http.get(f"/v1/jobs/{job['id']}").json()
    assert job["state"] == "succeeded" and job["frames"]["succeeded"] == 2
    for output in job["outputs"]:
        path = Path(output["path"])
        assert path == live.settings.data_dir / "outputs" / str(job["id"]) / \
            f"cornell_box.{output['frame']:04d}.exr"
        assert (output["size"], output["sha256"]) == sha256_file(path)
        image = live.http.get(output["url"])
        assert image.status_code == 200 and image.content == path.read_bytes()
    preview = live.http.get(f"/v1/jobs/{job['id']}/frames/1/preview.png")
    assert preview.headers["content-type"] == "image/png"
    assert png_size(preview.content) == (32, 24)
    log = live.http.get(f"/v1/jobs/{job['id']}/frames/2/log").text
    assert f"job {job['id']} frame 2 attempt 1: succeeded" in log
    assert "rendered 32x24 at 1 spp" in log and "publishing" in log
    frame = live.http.get(f"/v1/jobs/{job['id']}/frames/2").json()
    assert [(a["attempt"], a["state"]) for a in frame["attempts"]] == [(1, "succeeded")]
    frames = live.http.get(f"/v1/jobs/{job['id']}/frames").json()["frames"]
    assert [(f["frame"], f["state"]) for f in frames] == [(1, "succeeded"), (2, "succeeded")]
    listed = live.http.get("/v1/jobs").json()["jobs"]
    assert [(j["id"], j["state"]) for j in listed] == [(job["id"], "succeeded")]
    assert live.http.get("/v1/jobs", params={"state": "failed"}).json()["jobs"] == []


def test_a_path_under_the_scene_root_and_a_usdz_upload(live, tmp_path):
    from pxr import UsdUtils

    by_path = live.submit(scene="showcase.usda", frames="1").json()
    package = tmp_path / "shadows.usdz"
    assert UsdUtils.CreateNewUsdzPackage(str(SCENES / "shadows.usda"), str(package))
    scene = live.upload(package.read_bytes(), "shadows.usdz").json()["scene"]
    by_upload = live.submit(scene=scene, frames="1").json()
    assert {o.state for o in live.drain()} == {"succeeded"}
    for job, name in ((by_path, "showcase"), (by_upload, "shadows")):
        got = live.http.get(f"/v1/jobs/{job['id']}").json()
        assert got["state"] == "succeeded" and Path(got["outputs"][0]["path"]).name == \
            f"{name}.0001.exr"


def test_a_framespec_and_a_render_style_output_template(live):
    """`frames` is `warpshade render`'s FRAMESPEC, and the output takes its frame tokens."""
    job = live.submit(scene="cornell_box.usda", frames="3:5x2", output="{job}/shot.$F4.exr")
    assert job.status_code == 201, job.text
    job_id = job.json()["id"]
    assert [(o.frame, o.state) for o in live.drain()] == [(3, "succeeded"), (5, "succeeded")]
    outputs = live.http.get(f"/v1/jobs/{job_id}").json()["outputs"]
    assert [Path(o["path"]).relative_to(live.settings.outputs_dir).as_posix()
            for o in outputs] == [f"{job_id}/shot.0003.exr", f"{job_id}/shot.0005.exr"]


def test_pause_resume_cancel_retry(live):
    job = live.submit(scene="cornell_box.usda", frames="1-3").json()["id"]
    post = lambda verb: live.http.post(f"/v1/jobs/{job}/{verb}")  # noqa: E731
    assert post("pause").json()["state"] == "paused"
    assert live.drain() == []
    assert post("resume").json()["state"] == "queued"
    assert live.worker().run_one().frame == 1
    canceled = post("cancel").json()
    assert canceled["state"] == "canceled"
    assert (canceled["frames"]["succeeded"], canceled["frames"]["canceled"]) == (1, 2)
    assert post("pause").status_code == 409
    assert live.drain() == []
    retried = post("retry").json()
    assert (retried["state"], retried["frames"]["queued"]) == ("queued", 2)
    assert len(live.drain()) == 2
    assert live.http.get(f"/v1/jobs/{job}").json()["state"] == "succeeded"
    # A finished job stays as it is: its outputs are there, nothing is left to cancel.
    done = live.http.get(f"/v1/jobs/{job}").json()
    assert post("cancel").json() == done
    assert live.http.get(f"/v1/jobs/{job}").json()["state"] == "succeeded"


def test_a_job_submitted_on_hold_runs_nothing_until_resumed(live):
    held = live.submit(scene="cornell_box.usda", frames="1-2", paused=True).json()
    assert (held["state"], held["paused"], held["frames"]["queued"]) == ("paused", True, 2)
    assert live.submit(scene="cornell_box.usda", frames="1", paused="yes",
                       name="other").status_code == 422
    assert live.drain() == []
    assert live.http.post(f"/v1/jobs/{held['id']}/resume").json()["state"] == "queued"
    assert [o.frame for o in live.drain()] == [1, 2]
    assert live.http.get(f"/v1/jobs/{held['id']}").json()["state"] == "succeeded"


def test_workers_are_listed_with_their_frame(live):
    worker = live.worker()
    seen = []
    worker.on_progress = lambda claim, done, total: seen.append(
        live.http.get("/v1/workers").json()["workers"]) if not seen else None
    job = live.submit(scene="cornell_box.usda", frames="4").json()["id"]
    worker.run_one()
    [listed] = [w for w in seen[0] if w["id"] == worker.id]
    assert (listed["state"], listed["job"], listed["frame"]) == ("rendering", job, 4)
    [after] = [w for w in live.http.get("/v1/workers").json()["workers"] if w["id"] == worker.id]
    assert (after["state"], after["job"], after["pid"]) == ("idle", None, worker.pid)
    assert after["blocked_jobs"] == []


def test_workers_register_their_capabilities(live):
    import os
    import platform

    import warp
    from pxr import Usd

    worker = live.worker()
    [listed] = [w for w in live.http.get("/v1/workers").json()["workers"] if w["id"] == worker.id]
    assert listed["host"] == socket.gethostname()
    assert listed["capabilities"] == {
        "device": "cpu", "threads": 1, "cores": len(os.sched_getaffinity(0)),
        "memory_bytes": os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"),
        "warpshade": "0.1.0", "warp": warp.__version__,
        "usd": ".".join(map(str, Usd.GetVersion())), "python": platform.python_version()}
    threaded = Worker(live.settings.replace(render_threads=2), live.store)
    [listed] = [w for w in live.http.get("/v1/workers").json()["workers"]
                if w["id"] == threaded.id]
    assert listed["capabilities"]["threads"] == 2


def test_a_corrupt_upload_fails_its_frames_clearly_while_other_jobs_go_on(live):
    corrupt = b"#usda 1.0\n(\n    upAxis = \"Y\"\n)\ndef Mesh \"Broken\" {\n  point3f[] points = [(0, 0\n"
    scene = live.upload(corrupt, "broken.usda").json()["scene"]
    bad = live.submit(scene=scene, frames="1-2").json()["id"]
    good = live.submit(scene="cornell_box.usda", frames="1-2").json()["id"]
    outcomes = live.drain()
    assert sorted((o.job_id, o.state) for o in outcomes) == sorted(
        [(bad, "failed"), (bad, "failed"), (good, "succeeded"), (good, "succeeded")])
    job = live.http.get(f"/v1/jobs/{bad}").json()
    assert job["state"] == "failed"
    assert [e["frame"] for e in job["errors"]] == [1, 2]
    for error in job["errors"]:
        assert f"{scene}.usda: cannot be opened as USD" in error["error"]
    log = live.http.get(f"/v1/jobs/{bad}/frames/1/log").text
    assert "error: " in log and "cannot be opened as USD" in log
    assert live.http.get(f"/v1/jobs/{good}").json()["state"] == "succeeded"


# -- bad input: 4xx, and the message names the field ----------------------------------------

BAD_JOBS = [
    ({"scene": "cornell_box.usda", "colour": "red"}, 422, "colour: unknown field"),
    ({"scene": "/etc/passwd"}, 422, "scene: '/etc/passwd' is outside the scene root"),
    ({"scene": "../scenes/usd/cornell_box.usda"}, 422, "scene: '../scenes/usd/cornell_box.usda' "
                                                       "may not contain '..'"),
    ({"scene": "nope.usda"}, 422, "scene: 'nope.usda' is not a file under the scene root"),
    ({"scene": "0" * 64}, 422, f"scene: no uploaded scene {'0' * 64}"),
    ({}, 422, "scene: Field required"),
    ({"scene": "cornell_box.usda", "resolution": [100000, 100000]}, 422,
     "resolution.0: Input should be less than or equal to 16384"),
    ({"scene": "cornell_box.usda", "resolution": [16384, 16384], "spp": 64}, 422,
     "resolution: 16384x16384 at 64 spp is 17179869184 samples a frame, more than this "
     "service's limit of 16777216"),
    ({"scene": "cornell_box.usda", "resolution": [32]}, 422,
     "resolution: List should have at least 2 items"),
    ({"scene": "cornell_box.usda", "resolution": "32x24"}, 422,
     "resolution: Input should be a valid list"),
    ({"scene": "cornell_box.usda", "frames": "abc"}, 422,
     "frames: 'abc' is not N, A-B or A-BxSTEP"),
    ({"scene": "cornell_box.usda", "frames": "1-1000"}, 422, "frames: '1-1000' is more than 500"),
    ({"scene": "cornell_box.usda", "frames": "1:2x0.5"}, 422, "frames: '1:2x0.5' is not N"),
    ({"scene": "cornell_box.usda", "output": "{job}/{name}.exr"}, 422,
     "output: must contain {frame}, #### or $F4"),
    ({"scene": "cornell_box.usda", "frames": 12}, 422, "frames: Input should be a valid string"),
    ({"scene": "cornell_box.usda", "spp": 0}, 422, "spp: Input should be greater than or equal to 1"),
    ({"scene": "cornell_box.usda", "spp": "4"}, 422, "spp: Input should be a valid integer"),
    ({"scene": "cornell_box.usda", "shadows": "yes"}, 422, "shadows: Input should be a valid boolean"),
    ({"scene": "cornell_box.usda", "camera": ""}, 422,
     "camera: String should have at least 1 character"),
    ({"scene": "cornell_box.usda", "priority": 5000}, 422,
     "priority: Input should be less than or equal to 1000"),
    ({"scene": "cornell_box.usda", "output": "../{frame}.exr"}, 422,
     "output: '../{frame}.exr' must stay inside the output root"),
    ({"scene": "cornell_box.usda", "name": "///"}, 422, "name: '///' has no usable characters"),
]


@pytest.mark.parametrize("body, status, detail", BAD_JOBS,
                         ids=[d.split(":")[0] + "-" + str(i) for i, (_, _, d) in enumerate(BAD_JOBS)])
def test_bad_jobs_get_a_4xx_naming_the_field(live, body, status, detail):
    response = live.http.post("/v1/jobs", json=body)
    assert response.status_code == status, response.text
    assert response.json()["detail"].startswith(detail), response.json()
    assert live.http.get("/v1/jobs").json()["jobs"] == []  # nothing was queued


@pytest.mark.parametrize("raw, detail", [
    (b'{"scene": "cornell_box.usda", ', "body: malformed JSON"),
    (b"scene=cornell_box.usda", "body: malformed JSON"),
    (b'["cornell_box.usda"]', "body: must be a JSON object"),
])
def test_malformed_bodies_get_a_4xx(live, raw, detail):
    response = live.http.post("/v1/jobs", content=raw, headers={"Content-Type": "application/json"})
    assert 400 <= response.status_code < 500
    assert response.json()["detail"].startswith(detail), response.json()


def test_an_output_another_job_owns_is_a_conflict(live):
    template = {"output": "shared/{frame}.exr"}
    assert live.submit(scene="cornell_box.usda", frames="1-2", **template).status_code == 201
    response = live.submit(scene="showcase.usda", frames="2-3", **template)
    assert response.status_code == 409
    assert response.json()["detail"] == "output: shared/2.exr already belongs to job 1"


@pytest.mark.parametrize("data, filename, status, detail", [
    (b"#usda 1.0\n", "scene.txt", 422, "filename: 'scene.txt' is not a USD file name"),
    (b"#usda 1.0\n", "../x.usda", 422, "filename: '../x.usda' is not a USD file name"),
    (b"hello", "scene.usdc", 422, "body: is not a .usdc file (it does not start with 'PXR-USDC')"),
    (b"PXR-USDC", "scene.usda", 422, "body: is not a .usda file"),
    (b"", "scene.usda", 422, "body: is empty"),
    (b"#usda 1.0\n" + b" " * (1 << 20), "big.usda", 413, "body: 1048586 bytes is more than the "
                                                          "upload limit of 1048576 bytes"),
])
def test_bad_uploads_get_a_4xx_naming_the_field(live, data, filename, status, detail):
    response = live.upload(data, filename)
    assert response.status_code == status, response.text
    assert response.json()["detail"].startswith(detail), response.json()
    assert [p.name for p in (live.settings.data_dir / "scenes").iterdir()] == []


def test_an_upload_without_a_file_name(live):
    response = live.http.post("/v1/scenes", content=b"#usda 1.0\n")
    assert response.status_code == 422
    assert response.json()["detail"] == "filename: Field required"


def test_unknown_jobs_and_frames_are_404(live):
    assert live.http.get("/v1/jobs/999").json() == {"detail": "job 999: no such job"}
    assert live.http.get("/v1/jobs/999").status_code == 404
    assert live.http.post("/v1/jobs/999/cancel").status_code == 404
    job = live.submit(scene="cornell_box.usda", frames="1").json()["id"]
    missing = live.http.get(f"/v1/jobs/{job}/frames/7/log")
    assert (missing.status_code, missing.json()["detail"]) == (404, f"job {job}: no frame 7")
    queued = live.http.get(f"/v1/jobs/{job}/frames/1/image.exr")
    assert (queued.status_code, queued.json()["detail"]) == (
        404, f"job {job}: frame 1 has no image (queued)")


ID_ROUTES = [("GET", "/v1/jobs/{job}"), ("POST", "/v1/jobs/{job}/cancel"),
             ("POST", "/v1/jobs/{job}/pause"), ("POST", "/v1/jobs/{job}/resume"),
             ("POST", "/v1/jobs/{job}/retry"), ("GET", "/v1/jobs/{job}/frames"),
             ("GET", "/v1/jobs/{job}/frames/{frame}"),
             ("GET", "/v1/jobs/{job}/frames/{frame}/image.exr"),
             ("GET", "/v1/jobs/{job}/frames/{frame}/preview.png"),
             ("GET", "/v1/jobs/{job}/frames/{frame}/log")]


@pytest.mark.parametrize("job, frame, field", [
    (2 ** 63, 1, "job_id"), (2 ** 31, 1, "job_id"), (0, 1, "job_id"),
    (1, 2 ** 64, "frame"), (1, -1, "frame")])
def test_ids_out_of_what_the_database_holds_are_a_422_on_every_route(live, job, frame, field):
    live.submit(scene="cornell_box.usda", frames="1")
    for method, route in ID_ROUTES:
        if field == "frame" and "{frame}" not in route:
            continue
        answer = live.http.request(method, route.format(job=job, frame=frame), json={})
        assert answer.status_code == 422, (route, answer.text)
        assert answer.json()["detail"].startswith(f"{field}: Input should be "), answer.json()


def test_names_the_file_system_or_the_database_cannot_hold_are_a_422(live):
    nul = live.upload(CORNELL.read_bytes(), "a\x00b.usda")
    assert (nul.status_code, nul.json()["detail"]) == (422, "filename: holds a control character")
    assert list((live.settings.data_dir / "scenes").iterdir()) == []  # no file without its row
    for field, value in (("scene", "x" * 256 + ".usda"), ("scene", "a\x00.usda"),
                         ("name", "a\x00b"), ("camera", "/Cam\x00")):
        answer = live.submit(**{"scene": "cornell_box.usda", field: value})
        assert answer.status_code == 422, answer.text
        assert answer.json()["detail"].startswith(f"{field}: "), answer.json()
    assert live.http.get("/v1/jobs").json()["jobs"] == []


def test_every_error_the_api_answers_is_declared_as_the_body_it_is(live):
    schema = live.http.get("/openapi.json").json()
    assert "HTTPValidationError" not in schema["components"]["schemas"]
    error = schema["components"]["schemas"]["Error"]
    assert set(error["properties"]) == {"detail", "errors"} and error["required"] == ["detail"]
    for path, operations in schema["paths"].items():
        for method, operation in operations.items():
            declared = operation["responses"]
            if path.startswith("/v1/"):
                assert {"401", "403", "422", "503"} <= set(declared), (method, path)
            if "{job_id}" in path:
                assert "404" in declared, (method, path)
            if method == "post" and path.startswith("/v1/"):
                assert "415" in declared, (method, path)
            for status, response in declared.items():
                if status[0] in "45":
                    body = response["content"]["application/json"]["schema"]
                    assert body["$ref"] in ("#/components/schemas/Error",
                                            "#/components/schemas/Health"), (method, path)
    upload = schema["paths"]["/v1/scenes"]["post"]["responses"]
    assert {"413", "507"} <= set(upload)
    assert {"400", "409"} <= set(schema["paths"]["/v1/jobs"]["post"]["responses"])
    # What a 422 is, as served.
    answer = live.submit(scene="cornell_box.usda", spp=0, priority="high")
    assert answer.status_code == 422
    assert answer.json() == {"detail": "spp: Input should be greater than or equal to 1",
                             "errors": [
                                 {"field": "spp",
                                  "message": "Input should be greater than or equal to 1"},
                                 {"field": "priority",
                                  "message": "Input should be a valid integer"}]}


# -- token, OpenAPI, health -----------------------------------------------------------------

def test_a_token_is_required_when_set(tmp_path):
    server = LiveServer(ServiceSettings(data_dir=tmp_path / "d", scene_root=SCENES,
                                        token="s3cret-s3cret-s3cret"))
    try:
        anonymous = httpx.get(f"{server.url}/v1/jobs")
        assert anonymous.status_code == 401
        assert anonymous.json()["detail"].startswith("Authorization: a bearer token is required")
        assert anonymous.headers["www-authenticate"] == "Bearer"
        wrong = httpx.post(f"{server.url}/v1/jobs", json={"scene": "cornell_box.usda"},
                           headers={"Authorization": "Bearer guess"})
        assert (wrong.status_code, wrong.json()["detail"]) == (401, "Authorization: wrong bearer token")
        upload = httpx.post(f"{server.url}/v1/scenes", params={"filename": "a.usda"},
                            content=b"#usda 1.0\n")
        assert upload.status_code == 401
        assert server.http.get("/v1/jobs").status_code == 200
        assert httpx.get(f"{server.url}/healthz").json() == {"ok": True, "version": "0.1.0"}
    finally:
        server.close()


def test_openapi_is_served_and_requests_reject_unknown_fields(live):
    schema = live.http.get("/openapi.json").json()
    for path in ("/v1/scenes", "/v1/jobs", "/v1/jobs/{job_id}", "/v1/jobs/{job_id}/frames",
                 "/v1/jobs/{job_id}/frames/{frame}/image.exr",
                 "/v1/jobs/{job_id}/frames/{frame}/preview.png",
                 "/v1/jobs/{job_id}/frames/{frame}/log", "/v1/jobs/{job_id}/cancel",
                 "/v1/jobs/{job_id}/pause", "/v1/jobs/{job_id}/resume", "/v1/jobs/{job_id}/retry",
                 "/v1/workers", "/healthz"):
        assert path in schema["paths"], path
    request = schema["components"]["schemas"]["JobRequest"]
    assert request["additionalProperties"] is False
    assert set(request["properties"]) == {"scene", "frames", "resolution", "spp", "adaptive",
                                          "camera", "shadows", "priority", "seed", "name",
                                          "output", "aovs", "half_aovs", "semantic_taxonomy",
                                          "light_units", "light_samples", "paused"}
    assert live.http.get("/docs").status_code == 404  # no page of scripts from a CDN
    assert json.loads(live.http.get("/healthz").text)["ok"] is True


# -- Prometheus metrics ---------------------------------------------------------------------

def scrape(live) -> dict[str, float]:
    """GET /metrics parsed: {"name{labels}": value}, every sample line checked."""
    response = live.http.get("/metrics")
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/plain; version=0.0.4")
    samples = {}
    for line in response.text.splitlines():
        if line.startswith("# "):
            assert line.split()[1] in ("HELP", "TYPE"), line
            continue
        name, value = line.rsplit(" ", 1)
        samples[name] = float(value)
    return samples


def test_metrics_queue_frames_render_seconds_rays_and_workers(live):
    worker = live.worker()
    job = live.submit(scene="cornell_box.usda", frames="1-3").json()["id"]
    paused = live.submit(scene="showcase.usda", frames="1").json()["id"]
    live.http.post(f"/v1/jobs/{paused}/pause")
    before = scrape(live)
    assert before["warpshade_queue_depth"] == 3  # the paused job's frame does not count
    assert before['warpshade_frames{state="queued"}'] == 4
    assert before["warpshade_render_seconds_count"] == 0
    assert before["warpshade_rays_per_second"] == 0
    assert before["warpshade_workers_alive"] == 1
    assert before['warpshade_workers{state="idle"}'] == 1
    while worker.run_one() is not None:
        pass
    after = scrape(live)
    assert after["warpshade_queue_depth"] == 0
    assert after['warpshade_frames{state="succeeded"}'] == 3
    assert after['warpshade_frames{state="queued"}'] == 1
    seconds = [f.seconds for f in live.store.frames_of(job)]
    assert after["warpshade_render_seconds_count"] == 3
    assert after["warpshade_render_seconds_sum"] == pytest.approx(sum(seconds))
    assert after['warpshade_render_seconds_bucket{le="+Inf"}'] == 3
    bounds = [k for k in after if k.startswith("warpshade_render_seconds_bucket")]
    counts = [after[k] for k in bounds]
    assert counts == sorted(counts)  # cumulative
    for key in bounds[:-1]:
        le = float(key.split('"')[1])
        assert after[key] == sum(s <= le for s in seconds)
    # Camera rays and one shadow ray each: the box's one light casts shadows (ShadowAPI).
    assert after["warpshade_rays_total"] == 3 * 32 * 24 * 2
    assert after["warpshade_rays_per_second"] > 0
    assert after["warpshade_workers_alive"] == 1


def test_metrics_need_the_token_when_one_is_set(tmp_path):
    server = LiveServer(ServiceSettings(data_dir=tmp_path / "d", scene_root=SCENES,
                                        token="s3cret-s3cret-s3cret"))
    try:
        assert httpx.get(f"{server.url}/metrics").status_code == 401
        assert server.http.get("/metrics").status_code == 200
    finally:
        server.close()
