"""A job's settings come from the settings table: POST /v1/jobs' render fields are generated
from its rows (same defaults, same bounds), a job carries a RenderSettings, its frames are a
FRAMESPEC (101:109x2, 1-9) and its output template takes #### and $F4 besides {frame}."""
from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError, create_model

from service import jobs
from service.errors import InvalidRequest
from service.routes_jobs import JobRequest, setting_field
from service.settings import ServiceSettings
from warpshade.settings import JOB_SETTINGS, SETTINGS, RenderSettings

SCENES = Path(__file__).resolve().parents[2] / "scenes" / "usd"
# A value each kind of setting takes (JSON), and one the request model refuses.
GOOD = {"int": 3, "float": 1.5, "bool": True, "text": "/Cam", "resolution": [32, 24]}
BAD = {"int": "3", "float": "1.5", "bool": 1, "text": "", "choice": "nope",
       "names": ["nope"], "resolution": [32]}


@pytest.fixture
def service(tmp_path):
    return ServiceSettings(data_dir=tmp_path / "data", scene_root=SCENES, max_frames=50,
                           max_samples_per_frame=1 << 20)


def test_the_request_takes_the_job_settings_with_the_librarys_defaults():
    own = {"scene", "frames", "priority", "name", "output", "paused"}
    assert set(JobRequest.model_fields) == own | set(JOB_SETTINGS)
    request = JobRequest(scene="cornell_box.usda")
    assert RenderSettings(**{n: getattr(request, n) for n in JOB_SETTINGS}) == RenderSettings()
    for name in JOB_SETTINGS:
        assert JobRequest.model_fields[name].description == SETTINGS[name].help


@pytest.mark.parametrize("name", list(SETTINGS))
def test_every_row_can_be_a_request_field(name):
    """Each kind of setting maps to a field that takes its default and a good value and
    refuses a bad one, naming the field: marking a row `job=True` is all a new job setting
    needs."""
    row = SETTINGS[name]
    model = create_model("One", **{name: setting_field(row)})
    default = model()
    assert getattr(default, name) == (list(row.default) if isinstance(row.default, tuple)
                                      else row.default)
    good = (GOOD[row.kind] if row.kind in GOOD
            else [row.choices[0]] if row.kind == "names" else row.choices[0])
    assert getattr(model.model_validate({name: good}), name) == good
    with pytest.raises(ValidationError) as error:
        model.model_validate({name: BAD[row.kind]})
    assert error.value.errors()[0]["loc"][0] == name


def test_a_job_carries_render_settings_and_stores_their_json(service):
    spec = jobs.make_spec(service, scene="cornell_box.usda", frames="101:105x2",
                          resolution=[32, 24], spp=4, camera="/Cam", light_units="physical")
    assert spec.frames == (101, 103, 105)
    assert spec.settings == RenderSettings(resolution=(32, 24), spp=4, camera="/Cam",
                                           light_units="physical")
    limits = {"pixels_per_frame": service.max_pixels_per_frame,
              "rays_per_frame": service.max_rays_per_frame,
              "asset_roots": [str(service.scenes_dir), str(service.scene_root)],
              "asset_excluded": [str(service.data_dir)],
              "scene_dependencies": service.max_scene_dependencies,
              "scene_prims": service.max_scene_prims}
    assert spec.render == {"resolution": [32, 24], "camera": "/Cam", "spp": 4,
                           "shadows": False, "seed": 0, "aovs": [], "half_aovs": [],
                           "semantic_taxonomy": "class", "light_units": "physical",
                           "max_samples": 1 << 20, "limits": limits, "origin_time": 101}
    # The job's ray limit a frame is the render's ray budget at the worker.
    assert jobs.render_settings(spec.render, 103, threads=2) == spec.settings.replace(
        time=103.0, threads=2, max_rays=service.max_rays_per_frame)


def test_an_adaptive_job_carries_its_target_and_its_rays_count_its_most_samples(service):
    request = dict(scene="cornell_box.usda", frames="1", resolution=[32, 24], spp=64,
                   adaptive=0.01)
    spec = jobs.make_spec(service, **request)
    assert spec.settings == RenderSettings(resolution=(32, 24), spp=64, adaptive=0.01)
    assert spec.render["adaptive"] == 0.01
    assert jobs.render_settings(spec.render, 1).adaptive == 0.01
    # An adaptive frame traces at most spp samples a pixel: the ray limit counts all of them
    # (a first pass of 4 samples would be 32x24x4x2 = 6144 rays, within this limit).
    limited = service.replace(max_rays_per_frame=32 * 24 * 64)
    with pytest.raises(InvalidRequest) as refused:
        jobs.make_spec(limited, **request)
    assert refused.value.field == "spp"
    assert "32x24 at 64 spp" in refused.value.reason
    with pytest.raises(InvalidRequest) as bad:
        jobs.make_spec(service, **{**request, "adaptive": 0})
    assert bad.value.field == "adaptive"


@pytest.mark.parametrize("frames, expected", [
    ("1-3", (1, 2, 3)), ("1:3", (1, 2, 3)), ("101:109x4", (101, 105, 109)),
    ("1-9x4", (1, 5, 9)), ("10,1:2", (1, 2, 10)), ("0", (0,))])
def test_job_frames_are_a_framespec(service, frames, expected):
    assert jobs.make_spec(service, scene="cornell_box.usda", frames=frames).frames == expected


@pytest.mark.parametrize("request_, detail", [
    ({"frames": "1.5"}, "frames: '1.5' is not N, A-B or A-BxSTEP in whole frames from 0"),
    ({"frames": "-2:2"}, "frames: '-2:2' is not N"),
    ({"frames": "1:60"}, "frames: '1:60' is more than 50 frames"),
    ({"camera": " "}, "camera: ' ' is empty or not text"),
    ({"resolution": [2048, 1024]}, "resolution: 2048x1024 at 1 spp is 2097152 samples a "
                                   "frame, more than this service's limit of 1048576"),
    ({"sampler": "random"}, "sampler: unknown field"),
])
def test_bad_job_settings_name_the_request_field(service, request_, detail):
    with pytest.raises(InvalidRequest) as error:
        jobs.make_spec(service, scene="cornell_box.usda", **request_)
    assert str(error.value).startswith(detail), str(error.value)
    assert "--" not in str(error.value)


def test_aovs_count_against_the_pixel_limit(service):
    """A frame with AOVs holds about four times the memory a pixel (jobs.AOV_PIXEL_WEIGHT):
    the pixel limit counts it so, whether the job or the stage gives the resolution."""
    tight = service.replace(max_pixels_per_frame=64 * 64 * 3)
    assert jobs.make_spec(tight, scene="cornell_box.usda", resolution=[64, 64]).settings.aovs == ()
    spec = jobs.make_spec(tight, scene="cornell_box.usda", resolution=[32, 32],
                          aovs=["depth", "semantic", "depth"], half_aovs=["depth"])
    assert (spec.settings.aovs, spec.render["aovs"]) == (("depth", "semantic"),
                                                         ["depth", "semantic"])
    with pytest.raises(InvalidRequest) as error:
        jobs.make_spec(tight, scene="cornell_box.usda", resolution=[64, 64], aovs=["depth"])
    assert str(error.value) == (
        "resolution: 64x64 is 4096 pixels, counted 4 times with AOVs (depth), more than "
        "this service's limit of 12288 (max_pixels_per_frame)")
    stage_sized = service.replace(max_pixels_per_frame=640 * 640 * 3)  # the stage: 640x640
    jobs.make_spec(stage_sized, scene="cornell_box.usda")
    with pytest.raises(InvalidRequest, match=r"^resolution: 640x640 \(from the stage\) is "
                                             r"409600 pixels, counted 4 times with AOVs"):
        jobs.make_spec(stage_sized, scene="cornell_box.usda", aovs=["normal"])


@pytest.mark.parametrize("template, path", [
    ("{job}/{name}.{frame:04d}.exr", "7/cornell_box.0012.exr"),
    ("{job}/{name}.####.exr", "7/cornell_box.0012.exr"),
    ("shots/{name}.$F4.exr", "shots/cornell_box.0012.exr"),
    ("f$F.exr", "f12.exr"), ("{frame}/##.exr", "12/12.exr")])
def test_output_templates_take_render_tokens_and_format_fields(service, template, path):
    spec = jobs.make_spec(service, scene="cornell_box.usda", frames="12", output=template)
    assert spec.output_path(7, 12) == path


def test_an_output_template_needs_a_frame_token_of_either_kind():
    with pytest.raises(InvalidRequest, match=r"^output: must contain \{frame\}, #### or \$F4"):
        jobs.check_output_template("{job}/{name}.exr")
    with pytest.raises(InvalidRequest, match="^output: .* must end in .exr"):
        jobs.check_output_template("{name}.####.png")
