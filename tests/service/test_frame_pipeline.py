"""One frame pipeline: a worker's published frame is what `warpshade.StageRenderer` writes for
the same settings (and what `warpshade render --frames` writes), and a frame the renderer
refuses is refused with the same message by the CLI, the Python API and a worker."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import warpshade
from service import jobs, testing
from service.errors import InvalidRequest
from service.settings import ServiceSettings
from service.store import JobStore
from service.worker import Worker
from warpshade.cli import main
from warpshade.film import read_exr_channels, read_exr_header
from warpshade.settings import DEFAULT_MAX_RAYS

# Two cameras far apart, a moving one and a still one, over a quad, a sphere and a rect light.
STAGE = """#usda 1.0
(
    startTimeCode = 1
    endTimeCode = 3
    upAxis = "Y"
)
def Camera "Near"
{
    float focalLength = 35
    float horizontalAperture = 24
    float verticalAperture = 18
    double3 xformOp:translate.timeSamples = { 1: (0, 0, 6), 2: (0.3, 0.1, 6), 3: (-0.2, 0, 5) }
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
def Camera "Far"
{
    float focalLength = 50
    float horizontalAperture = 24
    float verticalAperture = 18
    double3 xformOp:translate = (1.3, 0.7, 14)
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
def RectLight "Panel"
{
    float inputs:intensity = 4
    float inputs:width = 2
    float inputs:height = 2
    double3 xformOp:translate = (0, 3, 3)
    float3 xformOp:rotateXYZ = (-45, 0, 0)
    uniform token[] xformOpOrder = ["xformOp:translate", "xformOp:rotateXYZ"]
}
def Mesh "Quad" (
    prepend apiSchemas = ["SemanticsLabelsAPI:class"]
)
{
    token[] semantics:labels:class = ["wall"]
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-3, -1, -2), (3, -1, -2), (3, 2, -2.5), (-3, 2, -2)]
    color3f[] primvars:displayColor = [(0.8, 0.5, 0.3)]
}
def Sphere "Ball" (
    prepend apiSchemas = ["SemanticsLabelsAPI:class", "SemanticsLabelsAPI:material"]
)
{
    token[] semantics:labels:class = ["ball"]
    token[] semantics:labels:material = ["metal"]
    double radius = 0.7
    double3 xformOp:translate = (0.4, 0, 0)
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
"""
RESOLUTION = (40, 30)


@pytest.fixture(params=testing.DATABASES)
def service(request, tmp_path):
    """Settings over a scene folder holding STAGE, and a store (SQLite, then PostgreSQL)."""
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    (scenes / "two_cameras.usda").write_text(STAGE)
    for url in testing.database_url(request.param):
        settings = ServiceSettings(data_dir=tmp_path / "data", scene_root=scenes,
                                   database_url=url, lease_ttl=600.0)
        store = JobStore(settings.db_url, max_lost=settings.max_lost,
                         max_retries=settings.max_retries, block_after=settings.block_after)
        yield settings, store
        store.close()


def submit(service, **request) -> int:
    settings, store = service
    return store.create_job(jobs.make_spec(settings, scene="two_cameras.usda", **request))


def drain(service, worker: Worker) -> list:
    outcomes = []
    while (outcome := worker.run_one()) is not None:
        outcomes.append(outcome)
    return outcomes


def output(service, job: int, frame: int) -> Path:
    settings, store = service
    return settings.outputs_dir / store.frame(job, frame).output


def test_published_frames_are_stage_renderer_frames_for_each_job_sharing_a_worker(
        service, tmp_path):
    """Two jobs of one scene on one worker (one kept stage and BVH), each with its own camera,
    in physical units: every published frame is byte for byte what a StageRenderer over the
    job's frames writes with the job's settings, so the second job's frames are relative to its
    own camera, not to the first job's."""
    settings, store = service
    request = dict(frames="1-3", resolution=list(RESOLUTION), spp=2, shadows=True,
                   light_units="physical", light_samples=4)
    near = submit(service, camera="/Near", **request)
    far = submit(service, camera="/Far", **request)
    outcomes = drain(service, Worker(settings, store))
    assert [(o.job_id, o.frame, o.state) for o in outcomes] == [
        (job, frame, "succeeded") for job in (near, far) for frame in (1, 2, 3)]
    assert [o.geometry for o in outcomes] == ["built", "kept", "kept", "refit", "kept", "kept"]
    stage = warpshade.usd.open_stage(str(settings.scene_root / "two_cameras.usda"))
    for job, camera in ((near, "/Near"), (far, "/Far")):
        renderer = warpshade.StageRenderer(stage, warpshade.RenderSettings(
            resolution=RESOLUTION, camera=camera, spp=2, shadows=True, light_units="physical",
            light_samples=4))
        for frame in (1, 2, 3):
            direct = tmp_path / f"direct{job}.{frame}.exr"
            renderer.render(float(frame), exr_path=str(direct))
            assert output(service, job, frame).read_bytes() == direct.read_bytes(), (job, frame)


def test_origin_time_fixes_the_camera_relative_origin_at_that_frame_per_settings(
        service, monkeypatch):
    """The origin-time option the scene cache uses: a renderer whose first frame is a job's
    third reads the first frame once for its camera position; another job on the same renderer
    (another camera) gets its own first frame's; without it, a frame is relative to its own
    camera position."""
    settings, _ = service
    stage = warpshade.usd.open_stage(str(settings.scene_root / "two_cameras.usda"))
    near = warpshade.RenderSettings(resolution=RESOLUTION, camera="/Near")
    renderer = warpshade.StageRenderer(stage, near, warn_once=False)
    third = renderer.prepare(3.0, origin_time=1.0)
    np.testing.assert_array_equal(third.scene.origin, [0.0, 0.0, 6.0])
    np.testing.assert_array_equal(third.scene.camera.world_from_camera[:3, 3], [-0.2, 0.0, -1.0])
    far = renderer.prepare(2.0, settings=near.replace(camera="/Far"), origin_time=1.0)
    np.testing.assert_array_equal(far.scene.origin, [1.3, 0.7, 14.0])
    assert (third.geometry, far.geometry) == ("built", "refit")
    monkeypatch.setattr(warpshade.api, "ORIGINS_KEPT", 1)  # the far job's origin only
    again = renderer.prepare(2.0, origin_time=1.0)  # the near job's first frame, read again
    np.testing.assert_array_equal(again.scene.origin, [0.0, 0.0, 6.0])
    assert list(renderer._origins) == [near.replace(time=1.0)]
    alone = warpshade.StageRenderer(stage, near).prepare(3.0)
    np.testing.assert_array_equal(alone.scene.origin, [-0.2, 0.0, 5.0])
    with pytest.raises(RuntimeError, match="not the one prepared last"):
        renderer.trace(third)  # the BVH is another frame's now


@pytest.mark.parametrize("aovs, flags, taxonomy", [
    (["depth", "semantic"], ["--aov", "depth:half,semantic"], "class"),
    (["semantic", "normal", "primId"], ["--aov", "semantic,normal", "--aov", "primId",
                                        "--semantic-taxonomy", "material"], "material")])
def test_a_jobs_aovs_are_the_clis_channels_bit_for_bit(service, tmp_path, aovs, flags,
                                                      taxonomy):
    """A job asking for AOVs (half floats and a taxonomy too) publishes each frame's EXR with
    exactly the channels, bytes and label table `warpshade render --frames` writes."""
    settings, store = service
    half = ["depth"] if "depth:half" in flags[1] else []
    job = submit(service, frames="1-2", resolution=list(RESOLUTION), camera="/Near",
                 aovs=aovs, half_aovs=half, semantic_taxonomy=taxonomy)
    outcomes = drain(service, Worker(settings, store))
    assert [(o.frame, o.state) for o in outcomes] == [(1, "succeeded"), (2, "succeeded")]
    cli = tmp_path / "cli.####.exr"
    assert main(["render", str(settings.scene_root / "two_cameras.usda"), "--frames", "1:2",
                 "--res", "40x30", "--camera", "/Near", *flags, "-q", "-o", str(cli)]) == 0
    for frame in (1, 2):
        published, direct = output(service, job, frame), tmp_path / f"cli.{frame:04d}.exr"
        channels = read_exr_channels(str(published))
        assert set(channels) == set(read_exr_channels(str(direct))) > {"R", "G", "B", "A"}
        for name, pixels in read_exr_channels(str(direct)).items():
            assert channels[name].dtype == pixels.dtype, name
            np.testing.assert_array_equal(channels[name], pixels, err_msg=name)
        assert published.read_bytes() == direct.read_bytes()
    header = read_exr_header(str(published))
    labels = {"class": ["ball", "wall"], "material": ["metal"]}[taxonomy]
    assert (header["warpshade:semanticTaxonomy"], header["warpshade:semanticLabels"]) == (
        taxonomy, json.dumps(labels))
    assert set(np.unique(channels["semantic"])) == set(range(len(labels))) | {-1}


# 2500 × 2000 pixels at 1 spp, each with one camera ray and 4096 shadow rays (the rect light's
# samples): 2.05e10 rays, over the default budget of 2e10, refused before any BVH is built.
OVER_BUDGET = ("2500x2000 at 1 spp with 4096 shadow rays per camera ray is 2.05e+10 rays, "
               "over the budget of 2e+10 (max_rays)")


def test_a_frame_over_the_ray_budget_is_refused_alike_by_cli_api_and_worker(
        service, tmp_path, capsys):
    settings, store = service
    stage = settings.scene_root / "two_cameras.usda"
    assert main(["render", str(stage), "--res", "2500x2000", "--camera", "/Near",
                 "--shadows", "--light-units", "physical", "--light-samples", "4096",
                 "-o", str(tmp_path / "cli.exr")]) == 1
    assert capsys.readouterr().err.splitlines()[-1] == f"warpshade: error: {OVER_BUDGET}"
    assert not (tmp_path / "cli.exr").exists()

    with pytest.raises(warpshade.SettingsError) as refused:
        warpshade.render_file(str(stage), warpshade.RenderSettings(
            resolution=(2500, 2000), camera="/Near", shadows=True, light_units="physical",
            light_samples=4096), exr_path=str(tmp_path / "api.exr"))
    assert str(refused.value) == OVER_BUDGET
    assert not (tmp_path / "api.exr").exists()

    request = dict(frames="1", resolution=[2500, 2000], camera="/Near", shadows=True,
                   light_units="physical", light_samples=4096)
    # The API refuses it at submit, naming its own limit ...
    with pytest.raises(InvalidRequest) as at_submit:
        jobs.make_spec(settings.replace(max_rays_per_frame=DEFAULT_MAX_RAYS),
                       scene="two_cameras.usda", **request)
    assert str(at_submit.value) == (
        "spp: 2500x2000 at 1 spp with up to 4096 shadow rays per camera ray is up to 2.05e+10 "
        "rays for a frame, more than this service's limit of 2e+10 (max_rays_per_frame)")
    # ... and a worker refuses a job whose frame outgrew the ray limit it carries.
    spec = jobs.make_spec(settings.replace(max_rays_per_frame=10 ** 12,
                                           max_rays_per_job=10 ** 12),
                          scene="two_cameras.usda", **request)
    job = store.create_job(dataclasses.replace(
        spec, limits={**spec.limits, "rays_per_frame": DEFAULT_MAX_RAYS}))
    outcome = Worker(settings, store).run_one()
    assert (outcome.state, outcome.error, outcome.geometry) == ("failed", OVER_BUDGET, None)
    row = store.frame(job, 1)
    assert (row.state, row.error) == ("failed", OVER_BUDGET)
    assert len(store.attempts_of(row.id)) == 1  # not retried: it would be refused again
    assert not output(service, job, 1).exists()
