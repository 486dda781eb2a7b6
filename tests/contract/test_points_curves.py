"""Points and BasisCurves (docs/contract.md, "Points and curves"): Points render as the same
spheres authored as Sphere prims; a linear curve is a round tube whose silhouette and shading
have a closed form in an orthographic view, and a tapered one renders as a chain of Capsule_1
prims; cubic bases are evaluated where their known formulas put them; unauthored widths are 1;
broken prims are skipped with one warning."""
from __future__ import annotations

import logging

import numpy as np
import pytest
from pxr import Gf, UsdGeom, Vt

from tests.stages import (distant_light, dome_light, new_stage, ortho_camera, ortho_pixel_points,
                          perspective_camera, quad, render, rotation_to, set_matrix)
from warpshade.usd.curves import PIECES_PER_CUBIC_SEGMENT, read_basis_curves
from warpshade.usd.diagnostics import Diagnostics

W, H = 96, 72


def _lit(stage, shadow=True):
    distant_light(stage, "/Sun", (0.4, 0.7, 0.6), intensity=0.8, shadow=shadow)
    dome_light(stage, intensity=0.15)


def _camera(stage):
    m = np.eye(4)
    m[:3, 3] = (0.3, 0.6, 7.0)
    perspective_camera(stage, world_from_camera=m)


def _spheres_stage(as_points: bool, widths_authored: bool = True):
    """30 spheres over a ground quad, under a scaled and moved parent: one Points prim, or one
    Sphere prim per point with the same centre, radius and colour."""
    rng = np.random.default_rng(7)
    n = 30
    centres = rng.uniform((-1.6, -1.0, -0.5), (1.6, 1.2, 0.8), (n, 3))
    widths = rng.uniform(0.15, 0.6, n) if widths_authored else np.ones(n)
    colors = rng.uniform(0.1, 1.0, (n, 3))
    stage = new_stage()
    parent = UsdGeom.Xform.Define(stage, "/World")
    m = np.eye(4)
    m[:3, :3] *= 0.8
    m[:3, 3] = (0.2, -0.1, 0.0)
    set_matrix(parent.GetPrim(), m)
    if as_points:
        points = UsdGeom.Points.Define(stage, "/World/Points")
        points.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(centres.astype(np.float32)))
        if widths_authored:
            points.CreateWidthsAttr(Vt.FloatArray.FromNumpy(widths.astype(np.float32)))
            points.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
        points.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(
            Vt.Vec3fArray.FromNumpy(colors.astype(np.float32)))
    else:
        for k in range(n):
            sphere = UsdGeom.Sphere.Define(stage, f"/World/S{k}")
            sphere.AddTranslateOp().Set(Gf.Vec3d(*Gf.Vec3f(*centres[k])))
            sphere.CreateRadiusAttr(0.5 * float(np.float32(widths[k])))
            sphere.CreateDisplayColorPrimvar().Set([Gf.Vec3f(*colors[k])])
    quad(stage, "/Ground", half=3.0, z=-1.2)
    _lit(stage)
    _camera(stage)
    return stage


@pytest.mark.parametrize("widths_authored", [True, False])
def test_points_render_as_the_same_sphere_prims(widths_authored):
    """Equivalence: same hits, normals, colours and shadows (on the ground and on each other)."""
    points = render(_spheres_stage(True, widths_authored), (W, H))
    spheres = render(_spheres_stage(False, widths_authored), (W, H))
    np.testing.assert_array_equal(points[..., 3], spheres[..., 3])
    # Two-part tolerance: near the silhouettes the Sphere prim's quadratic (|o|² − r² from the
    # camera's distance) loses float32 digits that the points' perpendicular form keeps (at
    # the worst pixel its depth is 1.7e-4 off the float64 root, the points' 1e-7).
    difference = np.abs(points - spheres).max(axis=-1)
    assert difference.max() < 1e-3, difference.max()
    assert np.mean(difference > 1e-4) < 0.01, np.mean(difference > 1e-4)
    assert 0.2 < points[..., 3].mean() < 1.0  # the spheres and the ground are in view


def _tube_stage(widths, colors=None, curve_type="linear"):
    """A straight curve along X from −1.5 to 1.5 at y = 0, seen by the orthographic camera with
    the light along the view (L = +Z)."""
    stage = new_stage()
    curve = UsdGeom.BasisCurves.Define(stage, "/Tube")
    curve.CreateTypeAttr(curve_type)
    curve.CreatePointsAttr([Gf.Vec3f(-1.5, 0, 0), Gf.Vec3f(1.5, 0, 0)])
    curve.CreateCurveVertexCountsAttr([2])
    if widths is not None:
        curve.CreateWidthsAttr(widths)
        curve.SetWidthsInterpolation(UsdGeom.Tokens.vertex if len(widths) == 2
                                     else UsdGeom.Tokens.constant)
    if colors is not None:
        curve.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(
            [Gf.Vec3f(*c) for c in colors])
    distant_light(stage, "/Sun", (0.0, 0.0, 1.0))
    ortho_camera(stage)
    return stage


def test_linear_tube_silhouette_and_shading_in_closed_form():
    """Constant width 0.8: hit where |y| < 0.4 (and within the caps), lit md·√(1 − (y/r)²),
    the colour linear from red to blue along the curve."""
    r = 0.4
    image = render(_tube_stage([2 * r], colors=[(1, 0, 0), (0, 0, 1)]), (W, H))
    x, y = ortho_pixel_points(W, H)
    inside = ((np.abs(y) < r) & (np.abs(x) <= 1.5)) | (np.hypot(np.abs(x) - 1.5, y) < r)
    np.testing.assert_array_equal(image[..., 3] > 0, inside)
    body = (np.abs(y) < r) & (np.abs(x) < 1.5)
    s = (x + 1.5) / 3.0
    lit = np.sqrt(np.clip(1.0 - (y / r) ** 2, 0.0, 1.0))[..., None]
    expected = lit * np.stack([1 - s, 0 * s, s], axis=-1)
    np.testing.assert_allclose(image[..., :3][body], expected[body], atol=2e-4)


def test_tapered_tube_silhouette_is_the_tangent_of_its_end_spheres():
    """Widths 1.0 → 0.4 over length 3: the body's half height at x is
    (r0 − (x + 1.5)·rr/L) / √(1 − (rr/L)²), the outline of the two end circles' tangents."""
    r0, r1, length = 0.5, 0.2, 3.0
    image = render(_tube_stage([2 * r0, 2 * r1]), (W, H))
    x, y = ortho_pixel_points(W, H)
    rr = r0 - r1
    half = (r0 - (x + 1.5) * rr / length) / np.sqrt(1.0 - (rr / length) ** 2)
    # Away from the end spheres, each column is hit exactly where |y| < half (pixel centres
    # closer than 1e-3 to the outline are left out: float32 rounding may go either way).
    body = (x > -1.2) & (x < 1.2) & (np.abs(np.abs(y) - half) > 1e-3)
    np.testing.assert_array_equal((image[..., 3] > 0)[body], (np.abs(y) < half)[body])


def test_unauthored_widths_are_one():
    image = render(_tube_stage(None), (W, H))
    x, y = ortho_pixel_points(W, H)
    column = np.argmin(np.abs(x[0]))
    np.testing.assert_array_equal(image[:, column, 3] > 0, np.abs(y[:, column]) < 0.5)


def _curve_part(kind, basis, wrap, points, counts=None):
    stage = new_stage()
    curve = UsdGeom.BasisCurves.Define(stage, "/C")
    curve.CreateTypeAttr(kind)
    curve.CreateBasisAttr(basis)
    curve.CreateWrapAttr(wrap)
    curve.CreatePointsAttr([Gf.Vec3f(*p) for p in points])
    curve.CreateCurveVertexCountsAttr(counts or [len(points)])
    curve.CreateWidthsAttr([0.1])
    curve.SetWidthsInterpolation(UsdGeom.Tokens.constant)
    diag = Diagnostics()
    part = read_basis_curves(curve.GetPrim(), 0.0, np.eye(4), 0, False, diag)
    assert diag.lines() == []
    return part


CONTROLS = np.array([(0, 0, 0), (1, 2, 0), (2, -1, 1), (3, 0, 0), (4, 1, -1), (5, 3, 0),
                     (6, 0, 0)], float)


def _joints(part):
    """The pieces' joints in order: each piece's start, then the last piece's end."""
    return np.concatenate([part.p0, part.p1[-1:]])


def test_bezier_pieces_pass_through_the_curve():
    """7 vertices = 2 segments; joints at u = k/K on each, by de Casteljau's construction."""
    part = _curve_part("cubic", "bezier", "nonperiodic", CONTROLS)
    k = PIECES_PER_CUBIC_SEGMENT
    assert part.count == 2 * k
    expected = []
    for segment in (CONTROLS[0:4], CONTROLS[3:7]):
        for u in np.arange(k) / k:
            pts = segment.copy()
            while len(pts) > 1:
                pts = (1 - u) * pts[:-1] + u * pts[1:]
            expected.append(pts[0])
    expected.append(CONTROLS[6])
    np.testing.assert_allclose(_joints(part), expected, atol=1e-12)
    np.testing.assert_allclose(part.p1[:-1], part.p0[1:])  # consecutive pieces join
    np.testing.assert_allclose(part.r0, 0.05)


def test_catmull_rom_interpolates_its_inner_vertices():
    part = _curve_part("cubic", "catmullRom", "nonperiodic", CONTROLS)
    k = PIECES_PER_CUBIC_SEGMENT
    joints = _joints(part)
    assert part.count == 4 * k  # n − 3 segments
    np.testing.assert_allclose(joints[::k], CONTROLS[1:6], atol=1e-12)
    mid = (-CONTROLS[0] + 9 * CONTROLS[1] + 9 * CONTROLS[2] - CONTROLS[3]) / 16  # u = 1/2
    np.testing.assert_allclose(joints[k // 2], mid, atol=1e-12)


def test_bspline_wraps():
    k = PIECES_PER_CUBIC_SEGMENT
    n = len(CONTROLS)
    # Nonperiodic: n − 3 segments starting at (P0 + 4·P1 + P2)/6.
    part = _curve_part("cubic", "bspline", "nonperiodic", CONTROLS)
    assert part.count == (n - 3) * k
    np.testing.assert_allclose(part.p0[0], (CONTROLS[0] + 4 * CONTROLS[1] + CONTROLS[2]) / 6)
    # Pinned: n − 1 segments, from P0 to P[n−1] (the phantom points).
    part = _curve_part("cubic", "bspline", "pinned", CONTROLS)
    assert part.count == (n - 1) * k
    np.testing.assert_allclose(part.p0[0], CONTROLS[0], atol=1e-12)
    np.testing.assert_allclose(part.p1[-1], CONTROLS[-1], atol=1e-12)
    # Periodic: n segments, closed, segment j starting at (P[j] + 4·P[j+1] + P[j+2])/6.
    part = _curve_part("cubic", "bspline", "periodic", CONTROLS)
    assert part.count == n * k
    np.testing.assert_allclose(part.p1[-1], part.p0[0], atol=1e-12)
    j = n - 1
    np.testing.assert_allclose(part.p0[j * k], (CONTROLS[j] + 4 * CONTROLS[0] + CONTROLS[1]) / 6,
                               atol=1e-12)


def test_linear_periodic_closes_and_counts_curves():
    square = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)]
    part = _curve_part("linear", "bezier", "periodic", square + square, counts=[4, 4])
    assert part.count == 8
    np.testing.assert_allclose(part.p1[3], square[0])
    np.testing.assert_allclose(part.p0[4], square[0])


def _broken_stage():
    stage = new_stage()
    points = UsdGeom.Points.Define(stage, "/BadPoints")
    points.CreatePointsAttr([Gf.Vec3f(0, 0, 0), Gf.Vec3f(1, 0, 0), Gf.Vec3f(2, 0, 0)])
    points.CreateWidthsAttr([0.5, 0.5])  # 2 widths for 3 vertex points
    curve = UsdGeom.BasisCurves.Define(stage, "/BadCurve")
    curve.CreateTypeAttr("linear")
    curve.CreatePointsAttr([Gf.Vec3f(0, 1, 0), Gf.Vec3f(1, 1, 0)])
    curve.CreateCurveVertexCountsAttr([2])
    curve.CreateWidthsAttr([0.1, 0.1, 0.1])
    quad(stage, "/Ground", half=1.0)
    distant_light(stage, "/Sun", (0.0, 0.0, 1.0))
    ortho_camera(stage)
    return stage


def test_widths_count_mismatch_skips_the_prim_with_one_warning(caplog):
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        image = render(_broken_stage(), (W, H))
    lines = [r.message for r in caplog.records if "widths do not match" in r.message]
    assert len(lines) == 2, lines
    assert any("/BadPoints" in line for line in lines)
    assert any("/BadCurve" in line for line in lines)
    # The rest renders: the quad alone, lit head-on (0.18 grey).
    x, y = ortho_pixel_points(W, H)
    np.testing.assert_array_equal(image[..., 3] > 0, (np.abs(x) < 1) & (np.abs(y) < 1))
    np.testing.assert_allclose(image[H // 2, W // 2, :3], 0.18, rtol=1e-5)


def _instanced_points_stage(instanced: bool):
    """Two coloured points placed by a PointInstancer at three positions and scales, or the
    same six points authored in one Points prim."""
    centres = np.array([(0.0, 0.0, 0.0), (0.4, 0.1, 0.0)])
    widths = np.array([0.3, 0.5])
    colors = [(1.0, 0.2, 0.2), (0.2, 0.3, 1.0)]
    offsets = np.array([(-1.2, 0.2, 0.0), (0.0, -0.4, 0.3), (1.1, 0.3, -0.2)])
    scales = np.array([1.0, 1.6, 0.6])
    stage = new_stage()

    def points(path, p, w, c):
        prim = UsdGeom.Points.Define(stage, path)
        prim.CreatePointsAttr([Gf.Vec3f(*x) for x in p])
        prim.CreateWidthsAttr([float(x) for x in w])
        prim.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set([Gf.Vec3f(*x) for x in c])

    if instanced:
        instancer = UsdGeom.PointInstancer.Define(stage, "/Instancer")
        points("/Instancer/Proto", centres, widths, colors)
        instancer.CreatePrototypesRel().SetTargets(["/Instancer/Proto"])
        instancer.CreateProtoIndicesAttr([0, 0, 0])
        instancer.CreatePositionsAttr([Gf.Vec3f(*o) for o in offsets])
        instancer.CreateScalesAttr([Gf.Vec3f(float(s)) for s in scales])
    else:
        points("/Flat", [o + s * c for o, s in zip(offsets, scales) for c in centres],
               [s * w for s in scales for w in widths], colors * 3)
    distant_light(stage, "/Sun", (0.3, 0.5, 1.0), shadow=True)
    ortho_camera(stage)
    return stage


def test_points_in_a_point_instancer_are_moved_and_scaled_per_instance():
    instanced = render(_instanced_points_stage(True), (W, H))
    flat = render(_instanced_points_stage(False), (W, H))
    # The same spheres to float32 rounding of their centres.
    np.testing.assert_allclose(instanced, flat, atol=1e-4)
    assert 0.05 < flat[..., 3].mean() < 0.5


def _chain_stage(as_curve: bool):
    """A tapered linear curve of two segments, or the same as two Capsule_1 prims (radiusBottom
    at the segment's start, radiusTop at its end, the Z axis turned along it)."""
    vertices = np.array([(-1.2, -0.3, 0.0), (0.3, 0.2, 0.1), (0.8, 1.0, -0.2)])
    radii = np.array([0.25, 0.15, 0.225])
    stage = new_stage()
    if as_curve:
        curve = UsdGeom.BasisCurves.Define(stage, "/Chain")
        curve.CreateTypeAttr("linear")
        curve.CreatePointsAttr([Gf.Vec3f(*v) for v in vertices])
        curve.CreateCurveVertexCountsAttr([3])
        curve.CreateWidthsAttr([float(2 * r) for r in radii])
        curve.CreateDisplayColorPrimvar().Set([Gf.Vec3f(0.8, 0.5, 0.2)])
    else:
        for k in range(2):
            axis = vertices[k + 1] - vertices[k]
            capsule = UsdGeom.Capsule_1.Define(stage, f"/Chain{k}")
            m = rotation_to(axis)
            m[:3, 3] = 0.5 * (vertices[k] + vertices[k + 1])
            set_matrix(capsule.GetPrim(), m)
            capsule.CreateHeightAttr(float(np.linalg.norm(axis)))
            capsule.CreateRadiusBottomAttr(float(radii[k]))
            capsule.CreateRadiusTopAttr(float(radii[k + 1]))
            capsule.CreateDisplayColorPrimvar().Set([Gf.Vec3f(0.8, 0.5, 0.2)])
    quad(stage, "/Ground", half=3.0, z=-1.0)
    _lit(stage)
    _camera(stage)
    return stage


def test_linear_curve_renders_as_a_chain_of_capsules():
    """Equivalence with Capsule_1 prims: the same tapered tube, normals and shadow."""
    curve = render(_chain_stage(True), (W, H))
    capsules = render(_chain_stage(False), (W, H))
    np.testing.assert_array_equal(curve[..., 3], capsules[..., 3])
    difference = np.abs(curve - capsules).max(axis=-1)  # two intersection codes, float32
    assert difference.max() < 1e-3, difference.max()
    assert np.mean(difference > 1e-4) < 0.01, np.mean(difference > 1e-4)
    assert 0.02 < (curve[..., 3] * (curve[..., 0] > 0.3)).mean()  # the tube is in view


def test_cut_out_points_are_not_there_for_camera_or_shadow_rays():
    """A material with opacity below its opacityThreshold removes the points: the image is the
    ground alone, unshadowed."""
    from pxr import Sdf, UsdShade

    def stage_with(points: bool):
        stage = _spheres_stage(True)
        if points:
            material = UsdShade.Material.Define(stage, "/Cut")
            shader = UsdShade.Shader.Define(stage, "/Cut/Preview")
            shader.CreateIdAttr("UsdPreviewSurface")
            shader.CreateInput("opacity", Sdf.ValueTypeNames.Float).Set(0.2)
            shader.CreateInput("opacityThreshold", Sdf.ValueTypeNames.Float).Set(0.5)
            material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
            UsdShade.MaterialBindingAPI.Apply(
                stage.GetPrimAtPath("/World/Points")).Bind(material)
        else:
            stage.RemovePrim("/World/Points")
        return stage

    np.testing.assert_array_equal(render(stage_with(True), (W, H)),
                                  render(stage_with(False), (W, H)))


def test_inconsistent_curves_are_skipped_with_one_warning_per_kind():
    stage = new_stage()
    diag = Diagnostics()
    cases = {"/Short": ("cubic", [3], 3), "/Sum": ("linear", [4], 3),
             "/Sum2": ("linear", [2, 2], 3)}
    for path, (kind, counts, n) in cases.items():
        curve = UsdGeom.BasisCurves.Define(stage, path)
        curve.CreateTypeAttr(kind)
        curve.CreatePointsAttr([Gf.Vec3f(k, 0, 0) for k in range(n)])
        curve.CreateCurveVertexCountsAttr(counts)
        assert read_basis_curves(curve.GetPrim(), 0.0, np.eye(4), 0, False, diag) is None
    assert diag.lines() == [
        "BasisCurves with curves too short for their type, basis and wrap are skipped: /Short",
        "BasisCurves whose curveVertexCounts do not sum to their finite points are skipped: "
        "/Sum, /Sum2"]
