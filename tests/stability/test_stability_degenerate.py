"""Degenerate input: each case renders with a warning (a broken gprim is skipped, naming the prim
and attribute) or fails with a SceneError naming them (docs/stability.md, "Degenerate input")."""
from __future__ import annotations

import logging

import numpy as np
import pytest
from pxr import Gf, UsdGeom

import warpshade
from stages import distant_light, mesh, new_stage, ortho_camera, ortho_pixel_points, quad, render

W, H = 40, 30


def lit_stage():
    stage = new_stage()
    ortho_camera(stage)
    distant_light(stage, "/Sun", (0, 0, 1))
    return stage


def test_zero_area_and_needle_triangles(caplog):
    stage = lit_stage()
    # A unit quad, plus a zero-area triangle (collinear points), a repeated-vertex triangle and
    # a needle 1e-6 wide: the degenerate ones are dropped with a warning, the needle is kept.
    points = [(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0), (-1.5, 1.2, 0), (0, 1.2, 0),
              (1.5, 1.2, 0), (-1.9, -1.4, 0), (1.9, -1.4, 0), (1.9, -1.4 + 1e-6, 0)]
    mesh(stage, "/Bad", points, [4, 3, 3, 3], [0, 1, 2, 3, 4, 5, 6, 4, 4, 5, 7, 8, 9])
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        image = render(stage, (W, H))
    assert any("zero-area" in r.message and "/Bad" in r.message for r in caplog.records)
    x, y = ortho_pixel_points(W, H)
    inside = (np.abs(x) < 1) & (np.abs(y) < 1)
    np.testing.assert_array_equal(image[..., 3] > 0, inside)
    np.testing.assert_allclose(image[..., 0][inside], 0.18, rtol=1e-6)
    assert np.isfinite(image).all()


def test_duplicate_vertices_render_like_shared_ones():
    shared, split = lit_stage(), lit_stage()
    pts = [(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)]
    mesh(shared, "/Q", pts, [3, 3], [0, 1, 2, 0, 2, 3], subdivisionScheme="catmullClark")
    mesh(split, "/Q", pts + pts, [3, 3], [0, 1, 2, 4, 6, 7], subdivisionScheme="catmullClark")
    np.testing.assert_allclose(render(split, (W, H)), render(shared, (W, H)), atol=1e-6)


def skipped(stage, caplog, expect: str) -> np.ndarray:
    """Render `stage` with a quad /Visible beside the broken gprim: the broken one is skipped
    with the one warning `expect`, the quad renders as alone."""
    quad(stage, "/Visible", half=0.5)
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        image = render(stage, (W, H))
    lines = [r.message for r in caplog.records if "inconsistent data" in r.message]
    assert lines == [f"gprims with inconsistent data are skipped: {expect}"]
    alone = lit_stage()
    quad(alone, "/Visible", half=0.5)
    np.testing.assert_array_equal(image, render(alone, (W, H)))
    return image


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_points_skip_the_gprim(bad, caplog):
    stage = lit_stage()
    mesh(stage, "/Tri", [(0, 0, 0), (1, 0, 0), (0, bad, 0)], [3], [0, 1, 2])
    skipped(stage, caplog, "/Tri.points (has NaN or infinite coordinates)")


def test_non_finite_normals_skip_the_gprim(caplog):
    stage = lit_stage()
    q = quad(stage, "/Q", z=-1.0)
    q.CreateNormalsAttr([Gf.Vec3f(0, 0, float("nan"))] * 4)
    skipped(stage, caplog, "/Q.normals (has NaN or infinite values)")


def test_zero_length_normals_fall_back_to_the_face_normal(caplog):
    stage = lit_stage()
    q = quad(stage, "/Q", half=3.0)
    q.CreateNormalsAttr([Gf.Vec3f(0, 0, 0), Gf.Vec3f(0, 0, 1), Gf.Vec3f(0, 0, 1),
                         Gf.Vec3f(0, 0, 1)])
    q.SetNormalsInterpolation("vertex")
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        image = render(stage, (W, H))
    np.testing.assert_allclose(image[..., 0], 0.18, rtol=1e-5)
    assert any("zero-length normals" in r.message for r in caplog.records)


def test_non_invertible_transform_skips_the_gprim_with_a_warning(caplog):
    stage = lit_stage()
    flat = UsdGeom.Sphere.Define(stage, "/Flat")
    flat.AddScaleOp().Set(Gf.Vec3f(1, 0, 1))
    squashed = quad(stage, "/Squashed")
    squashed.CreateNormalsAttr([Gf.Vec3f(0, 0, 1)] * 4)
    squashed.AddScaleOp().Set(Gf.Vec3f(0, 0, 0))
    quad(stage, "/Visible", half=0.5)
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        image = render(stage, (W, H))
    messages = " ".join(r.message for r in caplog.records)
    assert "non-invertible" in messages and "/Flat" in messages and "/Squashed" in messages
    assert 0 < image[..., 3].sum() < W * H / 4


def test_empty_stage_and_stage_without_geometry_render_an_empty_frame(caplog):
    empty = np.zeros((4, 4, 4), np.float32)
    stage = new_stage()
    result = warpshade.render_stage(stage, warpshade.RenderSettings(resolution=(4, 4)))
    np.testing.assert_array_equal(result.image, empty)
    assert "nothing to draw at time earliest: the frame is empty" in result.warnings
    stage = lit_stage()
    UsdGeom.Xform.Define(stage, "/Empty")
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        np.testing.assert_array_equal(render(stage, (4, 4)), empty)
    assert [r.message for r in caplog.records if "nothing to draw" in r.message] == [
        "nothing to draw at time earliest: the frame is empty"]


@pytest.mark.parametrize("counts, indices, expect", [
    ([3, 3], [0, 1, 2], "/M.faceVertexCounts (counts sum to 6 but faceVertexIndices has 3 "
                        "entries)"),
    ([3], [0, 1, -1], "/M.faceVertexIndices (index -1 out of range (3 points))")])
def test_bad_topology_skips_the_gprim_naming_the_attribute(counts, indices, expect, caplog):
    stage = lit_stage()
    m = UsdGeom.Mesh.Define(stage, "/M")
    m.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (0, 1, 0)])
    m.CreateFaceVertexCountsAttr(counts)
    m.CreateFaceVertexIndicesAttr(indices)
    skipped(stage, caplog, expect)


def test_bad_sphere_radius_skips_the_sphere(caplog):
    stage = lit_stage()
    UsdGeom.Sphere.Define(stage, "/Ball").CreateRadiusAttr(-1.0)
    skipped(stage, caplog, "/Ball.radius (-1.0 is not a positive finite number)")


def test_bad_camera_values_are_scene_errors():
    stage = lit_stage()
    quad(stage, "/Q")
    UsdGeom.Camera(stage.GetPrimAtPath("/Cam")).GetHorizontalApertureAttr().Set(float("nan"))
    with pytest.raises(warpshade.SceneError, match="/Cam.horizontalAperture"):
        render(stage, (W, H))

