"""The service's trust boundary (issue 14), against a real `warpshade serve` on SQLite and on
PostgreSQL: a scene reads only files inside the scene root or the upload store (checked at
submit and again when a worker opens the stage; missing and forbidden alike), the output
template takes only its documented fields and bounded paths, two jobs never share a frame file
or a worker's temporary name, and `serve`'s limits bound the work a request asks for."""
from __future__ import annotations

import hashlib
import io
import os
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

from service import testing
from test_service_process import Serve

FORBIDDEN = "is missing or outside the scene root and the upload store"
SPHERE = '#usda 1.0\n(defaultPrim = "Ball")\ndef Sphere "Ball" {\n    double radius = 1\n}\n'
RES = [16, 12]


def textured(file: str) -> str:
    """A quad whose diffuseColor is a UsdUVTexture reading `file`."""
    return f'''#usda 1.0
def Mesh "Quad" (prepend apiSchemas = ["MaterialBindingAPI"]) {{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)]
    texCoord2f[] primvars:st = [(0, 0), (1, 0), (1, 1), (0, 1)] (interpolation = "vertex")
    rel material:binding = </M>
}}
def Material "M" {{
    token outputs:surface.connect = </M/S.outputs:surface>
    def Shader "S" {{
        uniform token info:id = "UsdPreviewSurface"
        color3f inputs:diffuseColor.connect = </M/T.outputs:rgb>
        token outputs:surface
    }}
    def Shader "T" {{
        uniform token info:id = "UsdUVTexture"
        asset inputs:file = @{file}@
        float3 outputs:rgb
    }}
}}
'''


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """A scene root and, beside it, a folder of files a job may not read."""
    base = tmp_path_factory.mktemp("boundary")
    root, outside = base / "root", base / "outside"
    root.mkdir()
    outside.mkdir()
    for folder, colour in ((root, (0, 255, 0)), (outside, (255, 0, 0))):
        (folder / "ball.usda").write_text(SPHERE)
        Image.new("RGB", (4, 4), colour).save(folder / "tex.png")
    (outside / "not_an_image.png").write_text("secret\n")
    scenes = {
        "sublayer_abs": f'#usda 1.0\n(subLayers = [@{outside}/ball.usda@])\n',
        "sublayer_dotdot": '#usda 1.0\n(subLayers = [@../outside/ball.usda@])\n',
        "reference": f'#usda 1.0\ndef Xform "A" (references = @{outside}/ball.usda@) {{}}\n',
        "payload": '#usda 1.0\ndef Xform "A" (payload = @../outside/ball.usda@</Ball>) {}\n',
        "clip": ('#usda 1.0\ndef Xform "A" (\n    clips = {\n        dictionary default = {\n'
                 '            asset[] assetPaths = [@../outside/ball.usda@]\n'
                 '            string primPath = "/Ball"\n'
                 '            double2[] active = [(0, 0)]\n        }\n    }\n) {}\n'
                 'def Sphere "Ball" {\n}\n'),
        "texture": textured("../outside/tex.png"),
        "texture_unreadable": textured(f"{outside}/not_an_image.png"),
        "texture_missing": textured("../outside/no_such.png"),
        "sublayer_missing": '#usda 1.0\n(subLayers = [@./no_such.usda@])\n',
    }
    for name, text in scenes.items():
        (root / f"{name}.usda").write_text(text)
    (root / "inside.usda").write_text(textured("./tex.png"))
    (root / "link.usda").write_text(textured("./link.png"))
    (root / "link.png").symlink_to(outside / "tex.png")
    return root, outside, scenes


@pytest.fixture(scope="module", params=testing.DATABASES)
def serve(request, tmp_path_factory, folders):
    root, _, _ = folders
    url_of = testing.database_url(request.param)
    url = next(url_of)
    server = Serve(tmp_path_factory.mktemp("data") / "data", workers=1, database_url=url,
                   extra=("--scene-root", str(root), "--max-scene-prims", "60",
                          "--max-json-bytes", "4096", "--preview-max-side", "16",
                          "--max-pixels", str(4096 * 4096)))
    yield server
    server.stop()
    next(url_of, None)


def post(serve, path, **kwargs) -> httpx.Response:
    # Without a token a state-changing request says JSON or octet-stream (same_origin.py).
    kind = "application/octet-stream" if "content" in kwargs else "application/json"
    headers = {"Content-Type": kind, **kwargs.pop("headers", {})}
    return httpx.post(serve.url + path, timeout=60, headers=headers, **kwargs)


def submit(serve, **job) -> httpx.Response:
    job.setdefault("resolution", RES)
    return post(serve, "/v1/jobs", json=job)


def upload(serve, text: str, name="scene.usda") -> str:
    response = post(serve, "/v1/scenes", params={"filename": name}, content=text.encode())
    assert response.status_code == 201, response.text
    return response.json()["scene"]


# -- scenes read only inside the scene root and the upload store ----------------------------

@pytest.mark.parametrize("name, asset", [
    ("sublayer_abs", "{outside}/ball.usda"), ("sublayer_dotdot", "../outside/ball.usda"),
    ("reference", "{outside}/ball.usda"), ("payload", "../outside/ball.usda"),
    ("clip", "../outside/ball.usda"), ("texture", "../outside/tex.png"),
    ("texture_unreadable", "{outside}/not_an_image.png"),
    ("texture_missing", "../outside/no_such.png"), ("sublayer_missing", "./no_such.usda")])
def test_an_asset_outside_the_roots_or_missing_is_refused_at_submit(serve, folders, name, asset):
    _, outside, _ = folders
    response = submit(serve, scene=f"{name}.usda")
    assert response.status_code == 422, response.text
    assert response.json()["detail"] == (
        f"scene: {name}.usda: asset @{asset.format(outside=outside)}@ {FORBIDDEN}")
    assert "cannot identify" not in response.text and "secret" not in response.text


def test_a_scene_inside_the_root_renders_its_texture(serve):
    job = submit(serve, scene="inside.usda").json()
    done = serve.wait_job(job["id"])
    png = httpx.get(f"{serve.url}/v1/jobs/{job['id']}/frames/1/preview.png").content
    centre = np.asarray(Image.open(io.BytesIO(png)))[6, 8]
    assert centre[1] > 2 * max(centre[0], centre[2]), centre  # green: the root's texture
    assert done["frames"]["succeeded"] == 1


def test_a_texture_file_that_is_no_asset_path_is_a_broken_part(serve, folders, tmp_path):
    """`string inputs:file = "/outside/tex.png"` is no asset (the dependency walk does not
    see it, nothing resolves or reads it): the frame renders the texture's fallback with one
    warning, as `warpshade render` does. Before: an internal error that failed the frame."""
    import warpshade
    from warpshade.film import read_exr

    root, outside, _ = folders
    file_input = "asset inputs:file = @./tex.png@"
    (root / "string_file.usda").write_text(textured("./tex.png").replace(
        file_input, f'string inputs:file = "{outside}/tex.png"'))
    job = submit(serve, scene="string_file.usda").json()
    done = serve.wait_job(job["id"])
    log = httpx.get(f"{serve.url}/v1/jobs/{job['id']}/frames/1/log").text
    assert ("warning: textures whose file is not an asset path use the texture's fallback or "
            "the input's value: /M diffuseColor (inputs:file is str)") in log
    (tmp_path / "no_file.usda").write_text(textured("./tex.png").replace(file_input, ""))
    expected = warpshade.render_file(str(tmp_path / "no_file.usda"),
                                     warpshade.RenderSettings(resolution=tuple(RES)))
    np.testing.assert_array_equal(read_exr(done["outputs"][0]["path"]), expected.image)


def test_a_symlink_out_of_the_root_is_outside(serve, folders):
    response = submit(serve, scene="link.usda")
    assert response.status_code == 422
    assert response.json()["detail"] == f"scene: link.usda: asset @./link.png@ {FORBIDDEN}"


def test_usd_messages_of_the_submit_check_are_one_line_warnings_not_raw_stderr(serve, folders):
    """USD's "Failed to resolve reference" (a refused scene: dropped, as a forbidden file gets
    no such message) and composition errors (an accepted scene: one warning line naming the
    stage) never reach serve's stderr as Tf's multi-line text."""
    root = folders[0]
    (root / "reference_missing.usda").write_text(
        '#usda 1.0\ndef Xform "W" (references = @./no_such_ref.usda@) {}\n')
    (root / "unresolved_prim.usda").write_text(
        '#usda 1.0\ndef Xform "V" (references = @./ball.usda@</Nope>) {}\n'
        'def Sphere "S" {}\n')
    refused = submit(serve, scene="reference_missing.usda")
    assert refused.status_code == 422
    assert refused.json()["detail"] == (
        f"scene: reference_missing.usda: asset @./no_such_ref.usda@ {FORBIDDEN}")
    accepted = submit(serve, scene="unresolved_prim.usda", paused=True)
    assert accepted.status_code == 201, accepted.text
    log = serve.log()
    assert "Failed to resolve" not in log and "no_such_ref" not in log
    assert "Warning: in " not in log and "instantiating stage" not in log  # Tf's own text
    assert [line for line in log.splitlines() if "Unresolved reference" in line] == [
        f"warpshade: warning: unresolved_prim.usda: USD: In </V>: Unresolved reference prim "
        f"path @{root}/ball.usda@</Nope> introduced by @{root}/unresolved_prim.usda@</V>"]
    assert post(serve, f"/v1/jobs/{accepted.json()['id']}/cancel").status_code == 200


def test_the_worker_checks_again_when_it_opens_the_stage(serve, folders):
    """A layer that was fine at submit and then changed to reach outside fails its frame with
    the same message, and nothing of the outside file is rendered."""
    root, outside, _ = folders
    stage = root / "changes.usda"
    stage.write_text(textured("./tex.png"))
    job = submit(serve, scene="changes.usda", paused=True).json()
    stage.write_text(textured(f"{outside}/tex.png"))
    os.utime(stage, ns=(time.time_ns(), time.time_ns() + 10**9))
    assert post(serve, f"/v1/jobs/{job['id']}/resume").status_code == 200
    done = serve.wait_job(job["id"], states=("failed",))
    assert done["errors"][0]["error"] == (
        f"changes.usda: asset @{outside}/tex.png@ {FORBIDDEN}")
    assert done["outputs"] == []


def test_a_standalone_worker_confines_jobs_without_roots_to_its_own(folders, tmp_path):
    """Jobs queued before the roots travelled with jobs carry none (their `render` has no
    `limits`): a standalone `warpshade worker --scene-root ROOT` confines them to its own
    roots (the upload store and ROOT), never to none. One renders what `warpshade render`
    renders; one whose layer changed after submit to sublayer a file outside the root, added
    after the submit, fails naming it, as does a job that carries its roots."""
    import sqlalchemy as sa
    import subprocess
    import sys

    import warpshade
    from service.store import jobs
    from test_service_process import LEASE_TTL, wait_until

    root, outside, _ = folders
    for name in ("legacy_changes", "recorded_changes"):
        (root / f"{name}.usda").write_text(SPHERE)
    server = Serve(tmp_path / "data", workers=0, extra=("--scene-root", str(root)))
    worker = None
    try:
        ids = {scene: submit(server, scene=f"{scene}.usda").json()["id"]
               for scene in ("ball", "legacy_changes", "recorded_changes")}
        engine = sa.create_engine(server.db_url)
        with engine.begin() as conn:  # as a job queued before the roots were recorded
            for scene in ("ball", "legacy_changes"):
                render = conn.execute(sa.select(jobs.c.render).where(
                    jobs.c.id == ids[scene])).scalar()
                assert render.pop("limits")["asset_roots"][1] == str(root)
                conn.execute(jobs.update().where(jobs.c.id == ids[scene]).values(render=render))
        engine.dispose()
        later = outside / f"added_later_{tmp_path.name}.usda"
        later.write_text(SPHERE.replace("radius = 1", "radius = 3"))
        for name in ("legacy_changes", "recorded_changes"):
            stage = root / f"{name}.usda"
            stage.write_text(f"#usda 1.0\n(subLayers = [@{later}@])\n")
            os.utime(stage, ns=(time.time_ns(), time.time_ns() + 10**9))

        log_path = tmp_path / "worker.log"
        worker = subprocess.Popen(
            [sys.executable, "-m", "warpshade.cli", "worker", "--data", str(server.data),
             "--lease-ttl", str(LEASE_TTL), "--scene-root", str(root)],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=open(log_path, "w"),
            env=server.env, start_new_session=True)
        done = server.wait_job(ids["ball"], timeout=120)
        direct = tmp_path / "direct.exr"
        warpshade.render_file(str(root / "ball.usda"), warpshade.RenderSettings(
            resolution=tuple(RES), time=1.0), exr_path=str(direct))
        assert Path(done["outputs"][0]["path"]).read_bytes() == direct.read_bytes()
        for name in ("legacy_changes", "recorded_changes"):
            failed = server.wait_job(ids[name], states=("failed",), timeout=120)
            assert failed["errors"][0]["error"] == (
                f"{name}.usda: asset @{later}@ {FORBIDDEN}"), (failed, log_path.read_text())
            assert failed["outputs"] == []
        assert worker.poll() is None, log_path.read_text()
    finally:
        if worker is not None and worker.poll() is None:
            worker.terminate()
            worker.wait(timeout=30)
        server.stop()


def test_serve_gives_its_workers_its_scene_root(tmp_path, folders):
    from service.server import Service
    from service.settings import ServiceSettings

    root = folders[0]
    service = Service(ServiceSettings(data_dir=tmp_path / "data", scene_root=root))
    try:
        command = service.worker_command()
    finally:
        service.store.close()
        os.close(service._lock)  # the data folder's lock (serve.lock)
    assert command[command.index("--scene-root") + 1] == str(root)


def test_uploads_that_reference_each_other_by_id_render(serve):
    ball = upload(serve, SPHERE, "ball.usda")
    two = upload(serve, f'#usda 1.0\ndef "A" (references = @./{ball}.usda@) {{}}\n'
                        f'def "B" (references = @./{ball}.usda@) {{}}\n', "two.usda")
    job = submit(serve, scene=two).json()
    assert serve.wait_job(job["id"])["frames"]["succeeded"] == 1


def test_an_upload_may_not_reach_outside_the_store(serve, folders):
    _, outside, _ = folders
    bad = upload(serve, f'#usda 1.0\n(subLayers = [@{outside}/ball.usda@])\n', "bad.usda")
    response = submit(serve, scene=bad)
    assert response.status_code == 422
    assert response.json()["detail"] == (
        f"scene: {bad}.usda: asset @{outside}/ball.usda@ {FORBIDDEN}")


def test_chained_uploads_are_bounded_by_the_prim_limit(serve):
    """Each upload references the previous one eight times: 1 prim, then 1 + 8, then
    1 + 8 · 9 composed prims from a few hundred bytes; --max-scene-prims 60 refuses the
    third, and accepts the second."""
    scene = upload(serve, SPHERE, "ball.usda")
    for level in range(2):
        assert submit(serve, scene=scene, paused=True).status_code == 201
        scene = upload(serve, '#usda 1.0\n(defaultPrim = "G")\ndef Xform "G" {\n' + "".join(
            f'    def "R{k}" (references = @./{scene}.usda@) {{}}\n' for k in range(8)) + "}\n")
    response = submit(serve, scene=scene)
    assert response.status_code == 422
    assert response.json()["detail"] == (
        f"scene: {scene}.usda: composes more than this service's limit of 60 prims "
        "(max_scene_prims)")
    # Seven more levels name 8^9 ≈ 1.3e8 prims in 2 KB: refused at the limit, never composed
    # whole (the request's 60 s timeout would fail the test).
    for level in range(7):
        scene = upload(serve, '#usda 1.0\n(defaultPrim = "G")\ndef Xform "G" {\n' + "".join(
            f'    def "R{k}" (references = @./{scene}.usda@) {{}}\n' for k in range(8)) + "}\n")
    response = submit(serve, scene=scene)
    assert response.status_code == 422
    assert response.json()["detail"].endswith("limit of 60 prims (max_scene_prims)")


# -- output templates: documented fields, bounded paths, no shared files ----------------------

@pytest.mark.parametrize("output, detail", [
    ("{job:{frame}}/{frame}.exr", "output: {job:{frame}} is not allowed"),
    ("{name:>999}/{frame}.exr", "output: {name:>999} is not allowed"),
    ("{frame:0999d}.exr", "output: {frame:0999d} is not allowed"),
    ("{frame!r}.exr", "output: {frame!r} is not allowed"),
    ("{name.__class__}{frame}.exr", "output: unknown field {name.__class__}"),
    ("a\x00b/{frame}.exr", "output: 'a\\x00b/{frame}.exr' holds a control character"),
    ("x" * 300 + "/{frame}.exr", "output: a frame's path is 306 bytes; at most 1024 in all "
                                 "and 255 a name"),
    ("/".join(["{name}{name}"] * 6) + "/{frame}.exr", "output: a frame's path is 1211 bytes"),
    ("#" * 64 + ".exr", "output: '" + "#" * 64 + ".exr': a frame token pads to at most 9"),
    ("coll/.x.{frame}.exr", "output: 'coll/.x.{frame}.exr': a name starting with '.' is "
                            "reserved for the workers' temporary files"),
    # Names some file systems take as another: trailing dots and spaces, other Unicode forms.
    ("coll./{frame}.exr", "output: 'coll./{frame}.exr': a name ending in '.' or ' ' is refused"),
    ("coll /{frame}.exr", "output: 'coll /{frame}.exr': a name ending in '.' or ' ' is refused"),
    ("cafe\u0301/{frame}.exr", "output: 'cafe\u0301/{frame}.exr' is not in Unicode normal "
                               "form C (NFC)"),
    ("{frame:>1000}.exr", "output: {frame:>1000} is not allowed"),
    ("{frame.__class__}.exr", "output: unknown field {frame.__class__}"),
    ("{0}.exr", "output: unknown field {0}"), ("{}/{frame}.exr", "output: unknown field {}"),
    ("{{frame}}.exr", "output: must contain {frame}, #### or $F4"),
])
def test_output_templates_take_only_their_fields_and_bounded_paths(serve, output, detail):
    response = submit(serve, scene="ball.usda", output=output, name="n" * 100)
    assert response.status_code == 422, response.text
    assert response.json()["detail"].startswith(detail), response.json()


def test_two_templates_naming_one_file_collide(serve):
    first = submit(serve, scene="ball.usda", frames="1-2", output="coll/{frame}.exr")
    assert first.status_code == 201, first.text
    assert first.json()["render"]["resolution"] == RES
    for same in ("./coll//{frame}.exr", "coll/./$F1.exr", "coll/{frame:01d}.exr"):
        response = submit(serve, scene="ball.usda", frames="2", output=same)
        assert response.status_code == 409, (same, response.text)
        assert response.json()["detail"] == (
            f"output: coll/2.exr already belongs to job {first.json()['id']}")
    serve.wait_job(first.json()["id"])


# -- limits on work ----------------------------------------------------------------------------

@pytest.mark.parametrize("job, detail", [
    ({"resolution": [16384, 16384]},
     "resolution: 16384x16384 is 268435456 pixels, more than this service's limit of 16777216 "
     "(max_pixels_per_frame)"),
    ({"resolution": [640, 480], "spp": 4, "light_units": "physical", "light_samples": 4096},
     "spp: 640x480 at 4 spp with up to 4096 shadow rays per camera ray is up to 5.03e+09 rays "
     "for a frame, more than this service's limit of 4e+09 (max_rays_per_frame)"),
    ({"resolution": [1920, 1080], "spp": 64, "frames": "1:1000"},
     "frames: 1920x1080 at 64 spp with up to 1 shadow rays per camera ray is up to 2.65e+11 "
     "rays for 1000 frames, more than this service's limit of 2e+11 (max_rays_per_job)"),
    # Numbers far past any bound: refused by the request model or the FRAMESPEC, unconverted.
    ({"frames": "1:1000000000x1"}, "frames: '1:1000000000x1': a frame or step is at most "
                                   "999999999"),
    ({"resolution": [10 ** 30, 10 ** 30]},
     "resolution.0: Input should be less than or equal to 16384"),
    ({"spp": -1}, "spp: Input should be greater than or equal to 1"),
])
def test_work_over_a_limit_is_refused_at_submit_naming_it(serve, job, detail):
    response = submit(serve, scene="ball.usda", **job)
    assert response.status_code == 422, response.text
    assert response.json()["detail"] == detail


def test_a_json_body_over_the_limit_is_413(serve):
    response = post(serve, "/v1/jobs", json={"scene": "ball.usda", "name": "n" * 5000})
    assert response.status_code == 413
    assert response.json()["detail"] == ("body: more than this service's limit of 4096 bytes "
                                         "(max_json_bytes)")


def test_previews_are_bounded(serve):
    job = submit(serve, scene="inside.usda", resolution=[64, 48], output="big/{frame}.exr")
    job_id = job.json()["id"]
    serve.wait_job(job_id)
    png = httpx.get(f"{serve.url}/v1/jobs/{job_id}/frames/1/preview.png")
    assert Image.open(io.BytesIO(png.content)).size == (16, 12)  # --preview-max-side 16
    exr = httpx.get(f"{serve.url}/v1/jobs/{job_id}/frames/1/image.exr").content
    assert len(exr) == serve.client.job(job_id)["outputs"][0]["size"]
    assert hashlib.sha256(exr).hexdigest() == serve.client.job(job_id)["outputs"][0]["sha256"]


# -- the renderer's own texture filter (what a worker's frame reads) --------------------------

def test_a_texture_the_filter_refuses_is_never_read_and_warns_as_missing(tmp_path, folders):
    """Under `textures.confined_to`, a texture outside renders exactly as a missing one: the
    input's value, with the one "cannot be found" warning (a symlink swapped in after the
    worker's check reads nothing either)."""
    import warpshade
    from service.assets import Confinement
    from warpshade.usd import textures

    root, outside, _ = folders
    confinement = Confinement((root,), 100, 100)
    settings = warpshade.RenderSettings(resolution=(16, 12))
    renders = {}
    for name, file in (("outside", f"{outside}/tex.png"), ("missing", "./no_such.png")):
        stage = tmp_path / f"{name}.usda"
        stage.write_text(textured(file))
        with textures.confined_to(confinement.allows):
            renders[name] = warpshade.render_file(str(stage), settings)
    np.testing.assert_array_equal(renders["outside"].image, renders["missing"].image)
    assert [w.split(":")[0] for w in renders["outside"].warnings] == [
        w.split(":")[0] for w in renders["missing"].warnings]
    unconfined = warpshade.render_file(str(tmp_path / "outside.usda"), settings)
    assert not np.array_equal(unconfined.image, renders["outside"].image)  # red when allowed


def test_a_usdz_member_is_inside_its_package_and_may_not_reach_out(serve, folders, tmp_path):
    from pxr import Sdf

    root, outside, _ = folders
    for name, inner in (("packed_ok", textured("tex.png")),
                        ("packed_out", textured(f"{outside}/tex.png"))):
        (tmp_path / "scene.usda").write_text(inner)
        writer = Sdf.ZipFileWriter.CreateNew(str(root / f"{name}.usdz"))
        writer.AddFile(str(tmp_path / "scene.usda"), "scene.usda")
        writer.AddFile(str(root / "tex.png"), "tex.png")
        writer.Save()
    ok = submit(serve, scene="packed_ok.usdz")
    assert ok.status_code == 201, ok.text
    refused = submit(serve, scene="packed_out.usdz")
    assert refused.status_code == 422
    assert refused.json()["detail"] == (
        f"scene: packed_out.usdz: asset @{outside}/tex.png@ {FORBIDDEN}")
    assert serve.wait_job(ok.json()["id"])["frames"]["succeeded"] == 1


def test_a_frame_file_is_never_another_jobs_folder(serve):
    first = submit(serve, scene="ball.usda", output="nest/{frame}.exr").json()
    response = submit(serve, scene="ball.usda", output="nest/1.exr/{frame}.exr")
    assert response.status_code == 409
    assert response.json()["detail"] == (
        f"output: nest/1.exr is a frame of job {first['id']}, not a folder")
    second = submit(serve, scene="ball.usda", output="deep/1.exr/{frame}.exr").json()
    response = submit(serve, scene="ball.usda", output="deep/{frame}.exr", frames="1")
    assert response.status_code == 409
    assert response.json()["detail"] == (
        f"output: deep/1.exr is a folder of job {second['id']}'s frames")
    assert submit(serve, scene="ball.usda", output="deep/{frame}.exr",
                  frames="2").status_code == 201  # deep/2.exr: a file of its own
    for job in (first, second):
        serve.wait_job(job["id"])


def test_udim_tiles_are_checked_as_the_files_they_name(serve, folders):
    root, outside, _ = folders
    for folder in (root, outside):
        for tile in (1001, 1002):
            Image.new("RGB", (4, 4), (0, 0, 255)).save(folder / f"udim.{tile}.png")
    (root / "udim_in.usda").write_text(textured("./udim.<UDIM>.png"))
    (root / "udim_out.usda").write_text(textured("../outside/udim.<UDIM>.png"))
    (root / "udim_none.usda").write_text(textured("./nothing.<UDIM>.png"))
    accepted = submit(serve, scene="udim_in.usda")
    assert accepted.status_code == 201, accepted.text
    refused = submit(serve, scene="udim_out.usda")
    assert refused.status_code == 422
    assert refused.json()["detail"] == (
        f"scene: udim_out.usda: asset @../outside/udim.1001.png@ {FORBIDDEN}")
    none = submit(serve, scene="udim_none.usda")
    assert none.json()["detail"] == (
        f"scene: udim_none.usda: asset @./nothing.<UDIM>.png@ {FORBIDDEN}")
    assert serve.wait_job(accepted.json()["id"])["frames"]["succeeded"] == 1


def test_a_scene_root_holding_the_data_folder_never_reads_outputs(tmp_path):
    """--scene-root above --data: other jobs' frames and the database stay unreadable, the
    upload store readable."""
    from service.assets import Confinement
    from service.settings import ServiceSettings

    settings = ServiceSettings(data_dir=tmp_path / "data", scene_root=tmp_path)
    for folder in (settings.scenes_dir, settings.outputs_dir / "1"):
        folder.mkdir(parents=True)
    (settings.outputs_dir / "1" / "frame.0001.exr").write_bytes(b"frame")
    (tmp_path / "scene.usda").write_text(textured("./data/outputs/1/frame.0001.exr"))
    confinement = Confinement.of(settings)
    with pytest.raises(Exception) as refused:
        confinement.check_dependencies(str(tmp_path / "scene.usda"))
    assert str(refused.value) == (
        f"scene.usda: asset @./data/outputs/1/frame.0001.exr@ {FORBIDDEN}")
    assert not confinement.allows(str(settings.data_dir / "jobs.sqlite"))
    assert confinement.allows(str(settings.scenes_dir / "x.usda"))
    assert confinement.allows(str(tmp_path / "scene.usda"))
