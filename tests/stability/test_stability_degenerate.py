"""Degenerate input: each case renders with a warning or fails with a SceneError naming the prim
and attribute (docs/stability.md, "Degenerate input")."""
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


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_points_are_a_scene_error(bad):
    stage = lit_stage()
    mesh(stage, "/Tri", [(0, 0, 0), (1, 0, 0), (0, bad, 0)], [3], [0, 1, 2])
    with pytest.raises(warpshade.SceneError, match="/Tri.points: has NaN or infinite"):
        render(stage, (W, H))


def test_non_finite_normals_are_a_scene_error():
    stage = lit_stage()
    q = quad(stage, "/Q")
    q.CreateNormalsAttr([Gf.Vec3f(0, 0, float("nan"))] * 4)
    with pytest.raises(warpshade.SceneError, match="/Q.normals: has NaN or infinite"):
        render(stage, (W, H))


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


def test_empty_stage_and_stage_without_geometry():
    stage = new_stage()
    with pytest.raises(warpshade.SceneError, match="no renderable geometry"):
        warpshade.render_stage(stage, warpshade.RenderSettings(resolution=(4, 4)))
    stage = lit_stage()
    UsdGeom.Xform.Define(stage, "/Empty")
    with pytest.raises(warpshade.SceneError, match="no renderable geometry"):
        render(stage, (4, 4))


def test_bad_topology_is_a_scene_error_naming_the_attribute():
    stage = lit_stage()
    m = UsdGeom.Mesh.Define(stage, "/M")
    m.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (0, 1, 0)])
    m.CreateFaceVertexCountsAttr([3, 3])
    m.CreateFaceVertexIndicesAttr([0, 1, 2])
    with pytest.raises(warpshade.SceneError, match="/M.faceVertexCounts: counts sum to 6"):
        render(stage, (W, H))
    m.CreateFaceVertexCountsAttr([3])
    m.CreateFaceVertexIndicesAttr([0, 1, -1])
    with pytest.raises(warpshade.SceneError, match="/M.faceVertexIndices: index -1 out of range"):
        render(stage, (W, H))


def test_bad_camera_values_are_scene_errors():
    stage = lit_stage()
    quad(stage, "/Q")
    UsdGeom.Camera(stage.GetPrimAtPath("/Cam")).GetHorizontalApertureAttr().Set(float("nan"))
    with pytest.raises(warpshade.SceneError, match="/Cam.horizontalAperture"):
        render(stage, (W, H))

