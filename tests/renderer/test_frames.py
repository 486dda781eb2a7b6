"""Frame ranges: FRAMESPEC, output tokens, one process per range, BVH kept / refit / rebuilt."""
from __future__ import annotations

import gc
import os
import re
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, UsdGeom, Vt

import warpshade
from stages import distant_light, mesh, new_stage, ortho_camera, ortho_pixel_points, quad
from warpshade.cli import main
from warpshade.film import read_exr
from warpshade.frames import frame_path, parse_framespec

W, H = 40, 30
SHARED = Path(os.environ.get("WARPSHADE_SHARED_SCENES",
                             Path(__file__).resolve().parents[3] / "shared" / "scenes"))


@pytest.mark.parametrize("spec,times", [
    ("101:105", [101, 102, 103, 104, 105]), ("101:109x2", [101, 103, 105, 107, 109]),
    ("1,5,10:12", [1, 5, 10, 11, 12]), ("1:2x0.5", [1, 1.5, 2]), ("7", [7]), ("3,3,2", [3, 2]),
    # '-' between the ends reads as ':' (the service's first spelling); times may be negative.
    ("1-3", [1, 2, 3]), ("1-9x4", [1, 5, 9]), (" 3, 1-2 ,3", [3, 1, 2]), ("-3", [-3]),
    ("-2--1", [-2, -1]), ("-1:1", [-1, 0, 1])])
def test_framespec(spec, times):
    assert parse_framespec(spec) == times


@pytest.mark.parametrize("spec, message", [
    ("abc", "'abc' is not N, A-B or A-BxSTEP"), ("5:1", "'5:1' is an empty range"),
    ("1:5x0", "'1:5x0' is an empty range (step 0"), ("1:5x-1", "'1:5x-1' is not N"),
    ("1:", "'1:' is not N"), ("1,,2", "'' is not N"), ("", "'' is not a frame list"),
    ("1:99999999", "'1:99999999' is more than 100000 frames"),
    # Numbers past float64's whole numbers (before: 400 digits overflowed into an internal
    # error), never converted when they have more than 20 digits.
    ("0:" + "9" * 400, f"'0:{'9' * 400}': a time or step is at most 9007199254740992"),
    ("1:2x" + "9" * 17, f"'1:2x{'9' * 17}': a time or step is at most 9007199254740992")])
def test_bad_framespec_names_the_field_and_the_item(spec, message):
    """A library error: it names the field (`frames`), never a flag."""
    with pytest.raises(warpshade.SettingsError) as error:
        parse_framespec(spec)
    assert (error.value.field, error.value.reason[:len(message)]) == ("frames", message)
    assert str(error.value) == f"frames: {error.value.reason}"


@pytest.mark.parametrize("spec, frames", [("1:3", [1, 2, 3]), ("0-4x2", [0, 2, 4]),
                                          ("10,2", [10, 2])])
def test_whole_frames(spec, frames):
    assert parse_framespec(spec, whole=True) == frames


@pytest.mark.parametrize("spec, message", [
    ("-3", "'-3' is not N, A-B or A-BxSTEP in whole frames from 0"),
    ("1.5", "'1.5' is not N, A-B or A-BxSTEP in whole frames from 0"),
    ("1:2x0.5", "'1:2x0.5' is not N"), ("1:20", "'1:20' is more than 10 frames"),
    ("1:1000000000x1", "'1:1000000000x1': a frame or step is at most 999999999"),
    ("9" * 40, f"'{'9' * 40}': a frame or step is at most 999999999")])
def test_whole_frames_refuse_times_and_keep_their_limit(spec, message):
    with pytest.raises(warpshade.SettingsError, match="^frames: " + re.escape(message)):
        parse_framespec(spec, whole=True, limit=10)


@pytest.mark.parametrize("template,time,path", [
    ("out.####.exr", 7, "out.0007.exr"), ("out.$F4.exr", 12, "out.0012.exr"),
    ("o.$F.exr", 3, "o.3.exr"), ("a.##.exr", 1.5, "a.01.500.exr"), ("b.####.exr", -2, "b.-0002.exr")])
def test_frame_tokens(template, time, path):
    assert frame_path(template, time) == path


def moving_ball_stage():
    stage = new_stage()
    ortho_camera(stage)
    ball = UsdGeom.Sphere.Define(stage, "/Ball")
    ball.CreateRadiusAttr(0.3)
    op = ball.AddTranslateOp()
    for t, x in ((1, -1.5), (2, 0.0), (3, 1.5)):
        op.Set(Gf.Vec3d(x, 0, 0), t)
    ball.CreateVisibilityAttr().Set("inherited", 1)
    ball.GetVisibilityAttr().Set("inherited", 2)
    quad(stage, "/Floor", half=3.0, z=-1.0)
    distant_light(stage, "/Sun", (0, 0, 1))
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(3)
    return stage


def test_cli_renders_the_stage_range_with_frame_tokens(tmp_path):
    stage = moving_ball_stage()
    path = tmp_path / "ball.usda"
    stage.GetRootLayer().Export(str(path))
    assert main(["render", str(path), "-o", str(tmp_path / "ball.####.exr"), "--res",
                 f"{W}x{H}", "--camera", "/Cam", "-q"]) == 0
    frames = sorted(p.name for p in tmp_path.glob("ball.*.exr"))
    assert frames == ["ball.0001.exr", "ball.0002.exr", "ball.0003.exr"]
    x, _ = ortho_pixel_points(W, H)
    centres = []
    for name in frames:
        image = read_exr(str(tmp_path / name))
        # The ball (z up to 0.3) hides the floor (z = −1): its pixels are where depth differs;
        # both are lit with N·L = 1 at their tops, so find the ball by its shading falloff.
        ball = (image[..., 0] < 0.1799) & (image[..., 3] > 0)
        centres.append(float(x[ball].mean()))
    np.testing.assert_allclose(centres, [-1.5, 0.0, 1.5], atol=0.06)


def test_cli_holds_the_collector_while_it_renders_and_collects_between_frames(tmp_path,
                                                                              monkeypatch):
    """The render command keeps Python's cyclic collector off, the imports' objects frozen out
    of its view, while it renders; collects cycles between frames (not after the last: the
    process ends); and gives the collector back as the caller had it."""
    stage = moving_ball_stage()
    path = tmp_path / "ball.usda"
    stage.GetRootLayer().Export(str(path))
    seen, collected = [], []
    render, collect = warpshade.api.StageRenderer.render, gc.collect

    def watched_render(self, *args, **kwargs):
        seen.append((gc.isenabled(), gc.get_freeze_count() > 0))
        return render(self, *args, **kwargs)

    monkeypatch.setattr(warpshade.api.StageRenderer, "render", watched_render)
    monkeypatch.setattr(gc, "collect", lambda *args: collected.append(len(seen)) or
                        collect(*args))
    enabled, frozen = gc.isenabled(), gc.get_freeze_count()
    assert main(["render", str(path), "-o", str(tmp_path / "ball.####.exr"), "--res",
                 f"{W}x{H}", "--camera", "/Cam", "-q"]) == 0
    assert seen == [(False, True)] * 3
    assert collected == [1, 2]  # before the second frame and before the third
    assert (gc.isenabled(), gc.get_freeze_count()) == (enabled, frozen)


def test_frames_flag_and_its_errors(tmp_path):
    stage = moving_ball_stage()
    path = tmp_path / "ball.usda"
    stage.GetRootLayer().Export(str(path))
    out = tmp_path / "f.$F4.exr"
    assert main(["render", str(path), "-o", str(out), "--frames", "1:3x2", "--res", "8x6",
                 "--camera", "/Cam", "-q"]) == 0
    assert sorted(p.name for p in tmp_path.glob("f.*.exr")) == ["f.0001.exr", "f.0003.exr"]
    assert main(["render", str(path), "-o", str(tmp_path / "plain.exr"), "--frames", "1:3",
                 "-q"]) == 1  # several frames need a token
    assert not (tmp_path / "plain.exr").exists()


def test_a_bad_frames_flag_is_named_by_the_cli(tmp_path, capsys):
    stage = moving_ball_stage()
    path = tmp_path / "ball.usda"
    stage.GetRootLayer().Export(str(path))
    assert main(["render", str(path), "-o", str(tmp_path / "f.####.exr"), "--frames", "3:1",
                 "-q"]) == 1
    assert capsys.readouterr().err.splitlines() == [
        "warpshade: error: --frames: '3:1' is an empty range (it ends before it starts)"]
    assert list(tmp_path.glob("f.*.exr")) == []


def test_bvh_is_kept_for_static_geometry_and_refit_when_points_move():
    stage = new_stage()
    cam = ortho_camera(stage)
    cam.GetPrim().GetAttribute("xformOp:translate").Set(Gf.Vec3d(0, 0, 10), 1)
    cam.GetPrim().GetAttribute("xformOp:translate").Set(Gf.Vec3d(0.5, 0, 10), 2)
    wave = mesh(stage, "/Wave", [(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], [4],
                [0, 1, 2, 3])
    distant_light(stage, "/Sun", (0, 0.6, 0.8))
    settings = warpshade.RenderSettings(resolution=(W, H), camera="/Cam")
    renderer = warpshade.StageRenderer(stage, settings)
    renderer.render(1)
    assert renderer.last_update == "built"
    moved = renderer.render(2)  # only the camera moved
    assert renderer.last_update == "kept"
    fresh = warpshade.render_stage(stage, settings.replace(time=2.0))
    np.testing.assert_allclose(moved.image, fresh.image, atol=1e-6)

    points = wave.GetPointsAttr()
    points.Set(Vt.Vec3fArray([(-1, -1, 0), (1, -1, 0), (1, 1, 0.5), (-1, 1, 0.5)]), 3)
    points.Set(Vt.Vec3fArray([(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)]), 1)
    bent = renderer.render(3)
    assert renderer.last_update == "refit"
    fresh = warpshade.render_stage(stage, settings.replace(time=3.0))
    np.testing.assert_allclose(bent.image, fresh.image, atol=1e-5)

    wave.GetFaceVertexCountsAttr().Set([3, 3], 4)
    wave.GetFaceVertexIndicesAttr().Set([0, 1, 3, 1, 2, 3], 4)  # the other diagonal
    renderer.render(4)
    assert renderer.last_update == "rebuilt"


def test_time_varying_visibility():
    stage = moving_ball_stage()
    ball = UsdGeom.Imageable(stage.GetPrimAtPath("/Ball"))
    ball.GetVisibilityAttr().Set("invisible", 2)
    settings = warpshade.RenderSettings(resolution=(W, H), camera="/Cam")
    renderer = warpshade.StageRenderer(stage, settings)
    shown = renderer.render(1).image
    hidden = renderer.render(2).image
    assert np.any(shown[..., 0] < 0.1799) and not np.any((hidden[..., 0] < 0.1799)
                                                        & (hidden[..., 3] > 0))


@pytest.mark.skipif(not (SHARED / "openusd_usdrecord_tests").exists(), reason="no shared scenes")
def test_anim_cube_deforms_across_frames_like_single_frame_renders(tmp_path):
    # AnimCube's points are animated: frame 10 stretches one corner down by half a unit.
    stage = SHARED / "openusd_usdrecord_tests/RecordTest/AnimCube.usda"
    assert main(["render", str(stage), "-o", str(tmp_path / "c.####.exr"), "--frames", "1:10x9",
                 "--res", "64x48", "-q"]) == 0
    first, last = (read_exr(str(tmp_path / f"c.{f:04d}.exr")) for f in (1, 10))
    assert np.sum(first[..., 3] != last[..., 3]) > 20  # the silhouette changed
    single = warpshade.render_file(str(stage), warpshade.RenderSettings(resolution=(64, 48),
                                                                        time=10.0))
    np.testing.assert_allclose(last, single.image, atol=1e-5)
