"""One test (at least) per rule of docs/contract.md, each against a closed form computed here.

Tolerances: the renderer computes in float32, so values agree to ~1e-5 relative; pixels whose
centre lies within a float32 rounding of a silhouette or shadow edge may flip, so edge tests
allow a handful of pixels.
"""
from __future__ import annotations

import logging

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade

import warpshade
from stages import (bind, distant_light, dome_light, mesh, new_stage, ortho_camera,
                    ortho_pixel_points, perspective_camera, phong, phong_material,
                    preview_material, quad, render, rotation_to, set_matrix, sphere_light)

RTOL, ATOL = 1e-4, 1e-5
W, H = 40, 30  # matches ortho_camera's default 4 × 3 units


def lit_sphere_stage(to_light=(0.3, 0.5, 0.8), material=None):
    stage = new_stage()
    ortho_camera(stage)
    sphere = UsdGeom.Sphere.Define(stage, "/Ball")
    sphere.CreateRadiusAttr(1.2)
    bind(sphere, material or phong_material(stage, "/M", ambient=(0.2, 0.3, 0.4),
                                            diffuse=(0.6, 0.5, 0.4), specular=(0.3, 0.3, 0.3),
                                            shininess=20.0))
    distant_light(stage, "/Sun", to_light, color=(1.0, 0.9, 0.8), intensity=0.7, exposure=0.5)
    dome_light(stage, "/Dome", color=(0.5, 0.6, 0.7), intensity=0.4)
    return stage


def sphere_closed_form(to_light, radius=1.2):
    x, y = ortho_pixel_points(W, H)
    r2 = radius**2 - x**2 - y**2
    hit = r2 > 0
    n = np.stack([x, y, np.sqrt(np.maximum(r2, 0))], axis=-1) / radius
    l = np.broadcast_to(np.asarray(to_light) / np.linalg.norm(to_light), n.shape)
    v = np.broadcast_to([0.0, 0.0, 1.0], n.shape)
    is_ = np.array([1.0, 0.9, 0.8]) * 0.7 * 2**0.5
    ia = np.array([0.5, 0.6, 0.7]) * 0.4
    rgb = phong(n, l, v, (0.2, 0.3, 0.4), (0.6, 0.5, 0.4), (0.3, 0.3, 0.3), 20.0, ia, is_)
    return np.where(hit[..., None], rgb, 0.0), hit


def test_lit_sphere_matches_the_closed_form():
    image = render(lit_sphere_stage(), (W, H))
    expected, hit = sphere_closed_form((0.3, 0.5, 0.8))
    np.testing.assert_array_equal(image[..., 3], hit.astype(float))
    np.testing.assert_allclose(image[..., :3], expected, rtol=RTOL, atol=ATOL)


def test_row_zero_is_the_top_of_the_image():
    stage = new_stage()
    ortho_camera(stage)
    ball = UsdGeom.Sphere.Define(stage, "/Ball")
    ball.CreateRadiusAttr(0.3)
    ball.AddTranslateOp().Set(Gf.Vec3d(-1.0, 1.0, 0.0))  # up and left
    alpha = render(stage, (W, H))[..., 3]
    rows, cols = np.nonzero(alpha)
    assert rows.max() < H // 2 and cols.max() < W // 2


def test_perspective_rays_go_through_pixel_centres():
    # A camera at the origin looking down −Z sees a plane z = −5; the hit of pixel (i, j) is at
    # 5 · (x·hAp/2/f, y·vAp/2/f). A point light on the plane's normal through that point makes
    # that one pixel the brightest (N·L largest), which pins the mapping to the pixel centre.
    stage = new_stage()
    perspective_camera(stage, focal=20.0, aperture=(16.0, 12.0))
    quad(stage, "/Wall", half=50.0, z=-5.0)
    i, j = 29, 7
    x = 2 * (i + 0.5) / W - 1
    y = 1 - 2 * (j + 0.5) / H
    target = (5 * x * 16.0 / 2 / 20.0, 5 * y * 12.0 / 2 / 20.0)
    sphere_light(stage, "/Lamp", (target[0], target[1], -4.0))
    image = render(stage, (W, H))
    assert np.unravel_index(np.argmax(image[..., 0]), (H, W)) == (j, i)
    np.testing.assert_allclose(image[j, i, 0], 0.18, rtol=1e-5)  # md · Is · 1 (displayColor grey)


def test_sum_over_lights_equals_sum_of_single_light_renders():
    def stage_with(lights):
        stage = new_stage()
        ortho_camera(stage)
        ball = UsdGeom.Sphere.Define(stage, "/Ball")
        ball.CreateRadiusAttr(1.0)
        bind(ball, phong_material(stage, "/M", ambient=(0.5, 0.5, 0.5), diffuse=(0.7, 0.6, 0.5),
                                  specular=(0.4, 0.4, 0.4), shininess=8.0))
        quad(stage, "/Floor", half=3.0, z=-1.0)
        dome_light(stage, "/Dome", intensity=0.2)
        if "a" in lights:
            distant_light(stage, "/A", (1, 1, 1), color=(1, 0.5, 0.2), intensity=0.6)
        if "b" in lights:
            sphere_light(stage, "/B", (-2, 1, 3), color=(0.2, 0.5, 1), intensity=0.9,
                         exposure=-0.5)
        if "c" in lights:
            distant_light(stage, "/C", (-0.2, -1, 0.5), intensity=0.3)
        return stage

    both = render(stage_with("abc"), (W, H))
    ambient = render(stage_with(""), (W, H))
    singles = [render(stage_with(k), (W, H)) for k in "abc"]
    expected = sum(s[..., :3] - ambient[..., :3] for s in singles) + ambient[..., :3]
    np.testing.assert_allclose(both[..., :3], expected, rtol=RTOL, atol=1e-5)


def flat_quad_value(stage_setup, to_light=(0.0, 0.6, 0.8), **light):
    """Render a +Z-facing quad filling the view, lit by one distant light; return pixel RGB."""
    stage = new_stage()
    ortho_camera(stage)
    q = quad(stage, "/Quad", half=3.0)
    stage_setup(stage, q)
    distant_light(stage, "/Sun", to_light, **light)
    image = render(stage, (8, 6))
    assert np.all(image[..., 3] == 1.0)
    np.testing.assert_allclose(image[..., :3], np.broadcast_to(image[0, 0, :3], (6, 8, 3)),
                               rtol=1e-6)
    return image[0, 0, :3]


def test_light_intensity_is_color_times_intensity_times_two_to_the_exposure():
    value = flat_quad_value(lambda s, q: None, color=(0.5, 1.0, 0.25), intensity=3.0,
                            exposure=-1.5)
    np.testing.assert_allclose(value, 0.18 * np.array([0.5, 1.0, 0.25]) * 3.0 * 2**-1.5 * 0.8,
                               rtol=1e-5)


def test_point_light_has_no_distance_falloff():
    def plane_with_lamp(height):
        stage = new_stage()
        ortho_camera(stage)
        quad(stage, "/Floor", half=3.0)
        sphere_light(stage, "/Lamp", (0.5, 0.25, height), intensity=0.8)
        return render(stage, (W, H))

    near, far = plane_with_lamp(1.0), plane_with_lamp(100.0)
    x, y = ortho_pixel_points(W, H)
    for image, height in ((near, 1.0), (far, 100.0)):
        to_light = np.stack([0.5 - x, 0.25 - y, np.full_like(x, height)], axis=-1)
        cos = to_light[..., 2] / np.linalg.norm(to_light, axis=-1)
        np.testing.assert_allclose(image[..., 0], 0.18 * 0.8 * cos, rtol=1e-5)
    # The pixel right under the lamp sees N·L = 1 from both heights.
    assert abs(near[..., 0].max() - far[..., 0].max()) < 1e-3


def test_distant_light_shines_along_its_local_minus_z():
    # A light rotated so that its +Z is (0, 0.6, 0.8) gives N·L = 0.8 on a +Z-facing quad.
    value = flat_quad_value(lambda s, q: None, to_light=(0.0, 0.6, 0.8))
    np.testing.assert_allclose(value, 0.18 * 0.8, rtol=1e-5)
    # Shining from below the quad (+Z pointing down): no diffuse.
    value = flat_quad_value(lambda s, q: None, to_light=(0.0, 0.6, -0.8))
    np.testing.assert_allclose(value, 0.0, atol=1e-7)


def test_dome_lights_sum_into_the_ambient_term():
    def setup(stage, q):
        bind(q, phong_material(stage, "/M", ambient=(0.5, 0.25, 1.0), diffuse=(0, 0, 0)))
        dome_light(stage, "/Dome1", color=(1, 0.5, 0.5), intensity=0.4, exposure=1.0)
        dome_light(stage, "/Dome2", color=(0.2, 0.2, 0.2), intensity=1.0)
    ia = np.array([1, 0.5, 0.5]) * 0.8 + 0.2
    np.testing.assert_allclose(flat_quad_value(setup), np.array([0.5, 0.25, 1.0]) * ia,
                               rtol=1e-5)


def test_no_dome_means_no_ambient():
    def setup(stage, q):
        bind(q, phong_material(stage, "/M", ambient=(1, 1, 1), diffuse=(0, 0, 0)))
    np.testing.assert_allclose(flat_quad_value(setup), 0.0, atol=0)


def test_other_light_types_are_warned_about_and_ignored(caplog):
    from pxr import UsdLux

    def setup(stage, q):
        UsdLux.PortalLight.Define(stage, "/Portal").CreateIntensityAttr(100.0)
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        value = flat_quad_value(setup)
    np.testing.assert_allclose(value, 0.18 * 0.8, rtol=1e-5)
    assert any("PortalLight" in r.message and "/Portal" in r.message for r in caplog.records)


def test_invisible_lights_contribute_nothing():
    def setup(stage, q):
        sphere_light(stage, "/Hidden", (0, 0, 5), intensity=5.0).GetPrim() \
            .GetAttribute("visibility").Set("invisible")
    np.testing.assert_allclose(flat_quad_value(setup), 0.18 * 0.8, rtol=1e-5)


# --- Shadows --------------------------------------------------------------------------------

TO_SUN = np.array([1.0, 0.0, 1.0]) / np.sqrt(2.0)


def shadow_stage(shadow=None, occluder="sphere"):
    """A floor at z = 0, a ball of radius 0.5 at (−0.5, 0, 1) (or a cube), sun from +X+Z."""
    stage = new_stage()
    ortho_camera(stage)
    quad(stage, "/Floor", half=3.0)
    if occluder == "sphere":
        ball = UsdGeom.Sphere.Define(stage, "/Ball")
        ball.CreateRadiusAttr(0.5)
    else:
        ball = UsdGeom.Cube.Define(stage, "/Ball")
        ball.CreateSizeAttr(1.0)
    ball.AddTranslateOp().Set(Gf.Vec3d(-0.5, 0.0, 1.0))
    distant_light(stage, "/Sun", TO_SUN, shadow=shadow)
    return stage


def analytic_floor_shadow():
    """Pixels that see the floor (not the ball) and whose floor point is occluded from the sun."""
    x, y = ortho_pixel_points(W, H)
    p = np.stack([x, y, np.zeros_like(x)], axis=-1)
    center = np.array([-0.5, 0.0, 1.0])
    covered = (x + 0.5) ** 2 + y**2 < 0.25
    oc = p - center
    b = np.sum(oc * TO_SUN, axis=-1)
    c = np.sum(oc * oc, axis=-1) - 0.25
    occluded = (b * b - c > 0) & (-b > 0)
    return occluded & ~covered, covered


def test_shadows_are_opt_in_per_light_with_shadow_api():
    shadowed, covered = analytic_floor_shadow()
    assert shadowed.sum() > 40  # the setup does cast a visible shadow
    lit_floor = 0.18 * TO_SUN[2]
    for shadow, expect_dark in ((None, False), (False, False), (True, True)):
        image = render(shadow_stage(shadow), (W, H))
        floor = image[..., 0][shadowed]
        expected = 0.0 if expect_dark else lit_floor
        mismatched = np.abs(floor - expected) > 1e-4
        assert mismatched.sum() <= 3, (shadow, mismatched.sum())
        # Outside the shadow the floor is lit in every case.
        free = ~shadowed & ~covered
        assert np.mean(np.abs(image[..., 0][free] - lit_floor) < 1e-4) > 0.97


def test_shadows_flag_makes_every_light_cast_shadows():
    shadowed, _ = analytic_floor_shadow()
    image = render(shadow_stage(None), (W, H), shadows=True)
    assert np.sum(image[..., 0][shadowed] > 1e-4) <= 3


def test_analytic_cube_casts_shadows_too():
    image = render(shadow_stage(True, occluder="cube"), (W, H))
    # The cube [−1, 0]×[−0.5, 0.5]×[0.5, 1.5] shadows floor points (x, y) with |y| < 0.5 whose
    # ray (x + t, y, t) towards the sun passes through it: x in (−2.5, −0.5); seen beside the
    # cube at x < −1. So (−1.55, 0) is in shadow, (1.55, 0) is not.
    x, y = ortho_pixel_points(W, H)
    col_in = np.argmin(np.abs(x[0] + 1.55))
    col_out = np.argmin(np.abs(x[0] - 1.55))
    row = np.argmin(np.abs(y[:, 0] - 0.05))
    assert image[row, col_in, 0] == 0.0
    np.testing.assert_allclose(image[row, col_out, 0], 0.18 * TO_SUN[2], rtol=1e-5)


def test_point_light_shadow_ray_stops_at_the_light():
    # A big occluder above the lamp does not shadow the floor; one between does.
    def floor_value(occluder_z):
        stage = new_stage()
        ortho_camera(stage, size=(4.0, 3.0))
        quad(stage, "/Floor", half=3.0)
        # The floor point (1.5, 1, 0) sees the lamp at (0.5, 0, 1) along (−1, −1, 1); a small
        # roof sits on that line at height z, off the camera's view of that floor point.
        roof = quad(stage, "/Roof", half=0.2, z=occluder_z, doubleSided=True)
        roof.AddTranslateOp().Set(Gf.Vec3d(1.5 - occluder_z, 1.0 - occluder_z, 0.0))
        sphere_light(stage, "/Lamp", (0.5, 0.0, 1.0), shadow=True)
        image = render(stage, (W, H))
        x, y = ortho_pixel_points(W, H)
        row, col = np.argmin(np.abs(y[:, 0] - 1.0)), np.argmin(np.abs(x[0] - 1.5))
        to_lamp = np.array([0.5 - x[row, col], 0.0 - y[row, col], 1.0])
        return image[row, col, 0], 0.18 * to_lamp[2] / np.linalg.norm(to_lamp)
    value, lit = floor_value(1.5)
    np.testing.assert_allclose(value, lit, rtol=1e-5)  # roof beyond the lamp: lit
    assert floor_value(0.5)[0] == 0.0                  # roof between floor and lamp: shadowed


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e3])
def test_shadow_offset_scales_with_the_scene(scale):
    stage = shadow_stage(True)
    root = stage.GetPrimAtPath("/")
    for path in ("/Floor", "/Ball", "/Cam"):
        prim = stage.GetPrimAtPath(path)
        xf = UsdGeom.Xformable(prim)
        m = np.array(xf.ComputeLocalToWorldTransform(0)).T
        xf.ClearXformOpOrder()
        s = np.diag([scale, scale, scale, 1.0])
        set_matrix(prim, s @ m)
    # The camera's scaled transform scales its orthographic window too.
    image = render(stage, (W, H))
    reference = render(shadow_stage(True), (W, H))
    assert root
    assert np.mean(np.abs(image - reference) > 1e-4) < 0.01


# --- Normals and sides ----------------------------------------------------------------------


def test_single_sided_back_face_is_shaded_ambient_only_and_double_sided_is_flipped():
    def quad_seen_from_behind(double_sided):
        def setup(stage, q):
            q.GetOrientationAttr().Set(UsdGeom.Tokens.leftHanded)  # front now faces −Z
            q.GetDoubleSidedAttr().Set(double_sided)
            bind(q, phong_material(stage, "/M", ambient=(0.5, 0.5, 0.5), diffuse=(0.8, 0.8, 0.8),
                                   specular=(0.5, 0.5, 0.5), shininess=4.0))
            dome_light(stage, "/Dome", intensity=0.2)
        return flat_quad_value(setup, to_light=(0.0, 0.6, 0.8))
    np.testing.assert_allclose(quad_seen_from_behind(False), 0.5 * 0.2, rtol=1e-5)
    # Flipped: N = +Z, V = +Z, L·N = 0.8, R·V = 2·0.8·1 − 0.8 = 0.8.
    np.testing.assert_allclose(quad_seen_from_behind(True),
                               0.1 + 0.8 * 0.8 + 0.5 * 0.8**4.0, rtol=1e-5)


def test_right_handed_counter_clockwise_faces_are_front():
    value = flat_quad_value(lambda s, q: None)
    np.testing.assert_allclose(value, 0.18 * 0.8, rtol=1e-5)


def polygon_alpha(points2d, width=W, height=H):
    """Pixel centres strictly inside a convex counter-clockwise polygon."""
    x, y = ortho_pixel_points(width, height)
    inside = np.ones_like(x, dtype=bool)
    for (ax, ay), (bx, by) in zip(points2d, points2d[1:] + points2d[:1]):
        inside &= (bx - ax) * (y - ay) - (by - ay) * (x - ax) > 0
    return inside


def test_ngons_are_fan_triangulated_and_cover_their_polygon():
    stage = new_stage()
    ortho_camera(stage)
    pentagon = [(0.01, 1.31), (-1.33, 0.27), (-0.83, -1.23), (0.77, -1.19), (1.29, 0.33)]
    hexagon = [(1.6 + 0.33 * np.cos(a), 0.9 + 0.33 * np.sin(a))
               for a in np.linspace(0, 2 * np.pi, 7)[:-1]]
    points = [(x, y, 0.0) for x, y in pentagon + hexagon]
    mesh(stage, "/Ngons", points, [5, 6], list(range(11)))
    alpha = render(stage, (W, H))[..., 3] > 0
    expected = polygon_alpha(pentagon) | polygon_alpha(hexagon)
    assert expected.sum() > 300
    assert np.sum(alpha != expected) <= 2  # pixel centres within rounding of an edge only


def test_smooth_and_flat_normals_follow_the_subdivision_scheme():
    # A "tent" of two quads meeting at a ridge along y; seen from above, lit from straight above.
    points = [(-1.5, -1, 0), (0, -1, 0.5), (0, 1, 0.5), (-1.5, 1, 0), (1.5, -1, 0), (1.5, 1, 0)]
    counts, indices = [4, 4], [0, 1, 2, 3, 1, 4, 5, 2]

    def tent(scheme):
        stage = new_stage()
        ortho_camera(stage)
        mesh(stage, "/Tent", points, counts, indices, subdivisionScheme=scheme)
        distant_light(stage, "/Sun", (0, 0, 1))
        return render(stage, (W, H))[..., 0]
    flat, smooth = tent("none"), tent("catmullClark")
    cos_face = 1.5 / np.hypot(1.5, 0.5)
    x, _ = ortho_pixel_points(W, H)
    inside = np.abs(x) < 1.4
    np.testing.assert_allclose(flat[7:-7][:, inside[0]], 0.18 * cos_face, rtol=1e-5)
    # Smooth: ridge vertex normals point straight up (area-weighted, symmetric), outer edge
    # vertex normals are the face normal; interpolation gives cos rising towards the ridge.
    ridge_col = np.argmin(np.abs(x[0]))
    assert smooth[15, ridge_col] > flat[15, ridge_col] + 0.005
    np.testing.assert_allclose(smooth[15, ridge_col], 0.18, rtol=2e-3)


def test_authored_normals_interpolations_and_primvars_win():
    def quad_with_normals(interpolation, values, use_primvar=True, decoy=None):
        def setup(stage, q):
            if use_primvar:
                pv = UsdGeom.PrimvarsAPI(q).CreatePrimvar(
                    "normals", Sdf.ValueTypeNames.Normal3fArray, interpolation)
                pv.Set([Gf.Vec3f(*v) for v in values])
            else:
                q.CreateNormalsAttr([Gf.Vec3f(*v) for v in values])
                q.SetNormalsInterpolation(interpolation)
            if decoy is not None:
                q.CreateNormalsAttr([Gf.Vec3f(*decoy)] * 4)
                q.SetNormalsInterpolation("vertex")
        return flat_quad_value(setup, to_light=(0, 0, 1))
    tilted = (0.0, 0.6, 0.8)
    for interpolation, count in (("vertex", 4), ("varying", 4), ("faceVarying", 4),
                                 ("uniform", 1), ("constant", 1)):
        np.testing.assert_allclose(quad_with_normals(interpolation, [tilted] * count),
                                   0.18 * 0.8, rtol=1e-5, err_msg=interpolation)
    np.testing.assert_allclose(quad_with_normals("vertex", [tilted] * 4, use_primvar=False),
                               0.18 * 0.8, rtol=1e-5)
    np.testing.assert_allclose(quad_with_normals("constant", [tilted], decoy=(0, 0, 1)),
                               0.18 * 0.8, rtol=1e-5)


def test_non_uniformly_scaled_sphere_uses_inverse_transpose_normals():
    stage = new_stage()
    ortho_camera(stage)
    ball = UsdGeom.Sphere.Define(stage, "/Ball")
    ball.CreateRadiusAttr(1.0)
    ball.AddScaleOp().Set(Gf.Vec3f(1.6, 0.8, 1.0))
    distant_light(stage, "/Sun", (0, 0, 1))
    image = render(stage, (W, H))
    # Ellipsoid (x/a)² + (y/b)² + z² = 1: normal ∝ (x/a², y/b², z).
    a, b = 1.6, 0.8
    x, y = ortho_pixel_points(W, H)
    z2 = 1 - (x / a) ** 2 - (y / b) ** 2
    hit = z2 > 0
    n = np.stack([x / a**2, y / b**2, np.sqrt(np.maximum(z2, 0))], axis=-1)
    expected = 0.18 * n[..., 2] / np.linalg.norm(n, axis=-1)
    np.testing.assert_array_equal(image[..., 3] > 0, hit)
    np.testing.assert_allclose(image[..., 0][hit], expected[hit], rtol=2e-4, atol=2e-6)


def test_cube_size_and_face_normals():
    stage = new_stage()
    ortho_camera(stage)
    cube = UsdGeom.Cube.Define(stage, "/Box")
    cube.CreateSizeAttr(1.6)
    set_matrix(cube.GetPrim(), rotation_to((0.0, 0.6, 0.8)))  # top face tilted towards +Y
    distant_light(stage, "/Sun", (0, 0, 1))
    image = render(stage, (W, H))
    # The centre pixel sees the face whose normal is the rotated +Z: N·L = 0.8.
    np.testing.assert_allclose(image[H // 2, W // 2, 0], 0.18 * 0.8, rtol=1e-5)
    # Its silhouette height: the rotated cube spans 0.8·(0.6 + 0.8)·2 = 2.24 units in y.
    rows = np.nonzero(image[:, W // 2, 3])[0]
    assert abs((rows.max() - rows.min() + 1) * 0.1 - 2.24) <= 0.2


def test_invisible_and_guide_or_proxy_prims_are_not_rendered():
    stage = new_stage()
    ortho_camera(stage)
    for k, (purpose, visibility) in enumerate((("guide", "inherited"), ("proxy", "inherited"),
                                               ("default", "invisible"), ("render", "inherited"))):
        group = UsdGeom.Xform.Define(stage, f"/G{k}")
        group.CreatePurposeAttr(purpose)
        group.CreateVisibilityAttr(visibility)
        ball = UsdGeom.Sphere.Define(stage, f"/G{k}/Ball")
        ball.CreateRadiusAttr(0.3)
        ball.AddTranslateOp().Set(Gf.Vec3d(-1.5 + k, 0, 0))
    alpha = render(stage, (W, H))[..., 3]
    x, _ = ortho_pixel_points(W, H)
    columns = alpha.max(axis=0)
    assert columns[np.abs(x[0] - 1.5) < 0.25].min() == 1.0  # render purpose: drawn
    assert columns[x[0] < 1.0].max() == 0.0                   # the other three: not drawn


# --- Materials -------------------------------------------------------------------------------

# The flat-quad setup: N = V = +Z, L = (0, 0.6, 0.8): N·L = 0.8, R·V = 0.8, Ia = 0.25.
NL = RV = 0.8
IA = 0.25


def material_value(make_material):
    def setup(stage, q):
        material = make_material(stage)
        if material is not None:
            bind(q, material)
        dome_light(stage, "/Dome", intensity=IA)
    return flat_quad_value(setup)


def test_warpshade_phong_inputs():
    value = material_value(lambda s: phong_material(s, "/M", ambient=(0.1, 0.2, 0.3),
                                                    diffuse=(0.4, 0.5, 0.6),
                                                    specular=(0.3, 0.2, 0.1), shininess=7.0))
    expected = (np.array([0.1, 0.2, 0.3]) * IA + np.array([0.4, 0.5, 0.6]) * NL
                + np.array([0.3, 0.2, 0.1]) * RV**7.0)
    np.testing.assert_allclose(value, expected, rtol=1e-5)


@pytest.mark.parametrize("roughness", [0.0, 0.3, 1.0])
def test_preview_surface_specular_workflow(roughness):
    value = material_value(lambda s: preview_material(
        s, "/M", diffuseColor=(0.5, 0.4, 0.3), specularColor=(0.2, 0.3, 0.4),
        roughness=roughness, useSpecularWorkflow=1))
    r = min(max(roughness, 0.05), 1.0)
    mh = 2 / r**4 - 2
    dc = np.array([0.5, 0.4, 0.3])
    expected = dc * IA + dc * NL + np.array([0.2, 0.3, 0.4]) * RV**mh
    np.testing.assert_allclose(value, expected, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("metallic", [0.0, 0.4, 1.0])
def test_preview_surface_metallic_workflow(metallic):
    value = material_value(lambda s: preview_material(
        s, "/M", diffuseColor=(0.9, 0.5, 0.1), roughness=0.6, metallic=metallic))
    dc = np.array([0.9, 0.5, 0.1])
    mh = 2 / 0.6**4 - 2
    md = dc * (1 - metallic)
    ms = 0.04 * (1 - metallic) + dc * metallic
    np.testing.assert_allclose(value, dc * IA + md * NL + ms * RV**mh, rtol=1e-5)


def test_preview_surface_defaults():
    value = material_value(lambda s: preview_material(s, "/M"))
    mh = 2 / 0.5**4 - 2
    np.testing.assert_allclose(value, 0.18 * IA + 0.18 * NL + 0.04 * RV**mh, rtol=1e-5)


def test_no_material_uses_display_color_and_then_grey():
    def with_display_color(stage):
        UsdGeom.Gprim(stage.GetPrimAtPath("/Quad")).CreateDisplayColorAttr(
            [Gf.Vec3f(0.2, 0.4, 0.8), Gf.Vec3f(1, 1, 1)])
        return None
    np.testing.assert_allclose(material_value(with_display_color),
                               np.array([0.2, 0.4, 0.8]) * (IA + NL), rtol=1e-5)
    np.testing.assert_allclose(material_value(lambda s: None), 0.18 * (IA + NL), rtol=1e-5)


def test_texture_driven_input_uses_its_authored_value_and_warns(caplog):
    def textured(stage):
        material = preview_material(stage, "/M", roughness=1.0)
        shader = UsdShade.Shader(stage.GetPrimAtPath("/M/Preview"))
        texture = UsdShade.Shader.Define(stage, "/M/Tex")
        texture.CreateIdAttr("UsdUVTexture")
        rgb = texture.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
        diffuse = shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f)
        diffuse.Set(Gf.Vec3f(0.3, 0.6, 0.9))
        diffuse.ConnectToSource(rgb)
        return material
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        value = material_value(textured)
    dc = np.array([0.3, 0.6, 0.9])
    np.testing.assert_allclose(value, dc * IA + dc * NL + 0.04 * 1.0, rtol=1e-5)
    assert any("/M" in r.message and "diffuseColor" in r.message for r in caplog.records)


def test_interface_connected_input_takes_the_material_input_value():
    def interfaced(stage):
        material = preview_material(stage, "/M", roughness=1.0)
        shader = UsdShade.Shader(stage.GetPrimAtPath("/M/Preview"))
        public = material.CreateInput("tint", Sdf.ValueTypeNames.Color3f)
        public.Set(Gf.Vec3f(0.7, 0.1, 0.2))
        shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(public)
        return material
    dc = np.array([0.7, 0.1, 0.2])
    np.testing.assert_allclose(material_value(interfaced), dc * IA + dc * NL + 0.04, rtol=1e-5)


def test_geom_subset_materials_apply_per_face():
    stage = new_stage()
    ortho_camera(stage)
    points = [(-2, -1.5, 0), (0, -1.5, 0), (0, 1.5, 0), (-2, 1.5, 0), (2, -1.5, 0), (2, 1.5, 0)]
    m = mesh(stage, "/Two", points, [4, 4], [0, 1, 2, 3, 1, 4, 5, 2])
    bind(m, phong_material(stage, "/Grey", diffuse=(0.5, 0.5, 0.5)))
    subset = UsdShade.MaterialBindingAPI(m.GetPrim()).CreateMaterialBindSubset(
        "right", [1], UsdGeom.Tokens.face)
    bind(subset, phong_material(stage, "/Red", diffuse=(1.0, 0.0, 0.0)))
    distant_light(stage, "/Sun", (0, 0, 1))
    image = render(stage, (W, H))
    np.testing.assert_allclose(image[10, 5, :3], [0.5, 0.5, 0.5], rtol=1e-6)
    np.testing.assert_allclose(image[10, 35, :3], [1.0, 0.0, 0.0], rtol=1e-6)


def test_zero_to_the_zero_is_one_for_shininess_zero():
    # mh = 0: the specular lobe is ms·Is wherever V·N ≥ 0 and L·N ≥ 0, even where R·V < 0.
    def setup(stage, q):
        bind(q, phong_material(stage, "/M", diffuse=(0, 0, 0), specular=(0.5, 0.5, 0.5),
                               shininess=0.0))
    # L nearly grazing: R·V = 2·0.05·1 − 0.05 = 0.05 ≥ 0 → 0.05^0; test L·N ≥ 0 branch.
    np.testing.assert_allclose(flat_quad_value(setup, to_light=(0.0, 0.9987, 0.05)), 0.5,
                               rtol=1e-5)
    # Light below the surface: L·N < 0, no specular.
    np.testing.assert_allclose(flat_quad_value(setup, to_light=(0.0, 0.6, -0.8)), 0.0, atol=0)


# --- Output ----------------------------------------------------------------------------------


def test_misses_are_zero_and_hits_have_alpha_one():
    image = render(lit_sphere_stage(), (W, H))
    miss = image[..., 3] == 0
    assert miss.any() and (~miss).any()
    assert np.all(image[miss] == 0.0)
    assert set(np.unique(image[..., 3])) == {0.0, 1.0}


def test_api_renders_an_open_stage_without_a_file(tmp_path):
    stage = lit_sphere_stage()
    out = tmp_path / "ball.exr"
    result = warpshade.render_stage(stage, warpshade.RenderSettings(resolution=(W, H),
                                                                    camera="/Cam"),
                                    exr_path=str(out))
    from warpshade.film import read_exr
    np.testing.assert_array_equal(read_exr(str(out)), result.image)
    assert result.image.dtype == np.float32 and result.image.shape == (H, W, 4)


def test_material_binding_full_rules_collection_strength_and_full_purpose():
    stage = new_stage()
    ortho_camera(stage)
    root = UsdGeom.Xform.Define(stage, "/Root")
    left = quad(stage, "/Root/Left", half=0.9)
    left.AddTranslateOp().Set(Gf.Vec3d(-1.0, 0, 0))
    right = quad(stage, "/Root/Right", half=0.9)
    right.AddTranslateOp().Set(Gf.Vec3d(1.0, 0, 0))
    red = phong_material(stage, "/Red", diffuse=(1, 0, 0))
    green = phong_material(stage, "/Green", diffuse=(0, 1, 0))
    blue = phong_material(stage, "/Blue", diffuse=(0, 0, 1))
    # A direct all-purpose binding on Left, a "full" purpose binding on Right that must win
    # over its all-purpose one, and a strongerThanDescendants collection binding on /Root that
    # wins over Left's own binding.
    UsdShade.MaterialBindingAPI.Apply(left.GetPrim()).Bind(red)
    right_api = UsdShade.MaterialBindingAPI.Apply(right.GetPrim())
    right_api.Bind(red)
    right_api.Bind(blue, materialPurpose=UsdShade.Tokens.full)
    collection = Usd.CollectionAPI.Apply(root.GetPrim(), "greens")
    collection.CreateIncludesRel().AddTarget("/Root/Left")
    UsdShade.MaterialBindingAPI.Apply(root.GetPrim()).Bind(
        collection, green, bindingName="greens",
        bindingStrength=UsdShade.Tokens.strongerThanDescendants)
    distant_light(stage, "/Sun", (0, 0, 1))
    image = render(stage, (W, H))
    np.testing.assert_allclose(image[15, 10, :3], [0, 1, 0], atol=1e-6)  # collection, stronger
    np.testing.assert_allclose(image[15, 30, :3], [0, 0, 1], atol=1e-6)  # full purpose


def test_a_stage_without_lights_gets_a_headlight_unless_asked_not_to(caplog):
    stage = new_stage()
    eye = rotation_to((0.0, 0.6, 0.8))
    eye[:3, 3] = (0.0, 6.0, 8.0)
    perspective_camera(stage, world_from_camera=eye)
    quad(stage, "/Wall", half=50.0)  # +Z facing: N·L = 0.8 for L = the camera's +Z axis
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        lit = render(stage, (8, 6))
    np.testing.assert_allclose(lit[..., 0], 0.18 * 0.8, rtol=1e-5)
    assert any("headlight" in r.message for r in caplog.records)
    dark = render(stage, (8, 6), default_light=False)
    assert np.all(dark[..., :3] == 0.0) and np.all(dark[..., 3] == 1.0)


@pytest.mark.parametrize("interpolation", ["constant", "uniform", "vertex", "faceVarying"])
def test_display_color_interpolations_without_a_material(interpolation):
    # Two quads side by side (6 points); displayColor per interpolation, lit from the camera.
    stage = new_stage()
    ortho_camera(stage)
    pts = [(-2, -1.5, 0), (0, -1.5, 0), (0, 1.5, 0), (-2, 1.5, 0), (2, -1.5, 0), (2, 1.5, 0)]
    m = mesh(stage, "/Two", pts, [4, 4], [0, 1, 2, 3, 1, 4, 5, 2])
    red, green, blue = (1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)
    values = {"constant": [red], "uniform": [red, blue],
              "vertex": [red, green, green, red, blue, blue],
              "faceVarying": [red, green, green, red, green, blue, blue, green]}[interpolation]
    pv = UsdGeom.PrimvarsAPI(m).CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray,
                                              interpolation)
    pv.Set([Gf.Vec3f(*c) for c in values])
    distant_light(stage, "/Sun", (0, 0, 1))
    image = render(stage, (W, H))[..., :3]
    x, _ = ortho_pixel_points(W, H)
    col = lambda xv: int(np.argmin(np.abs(x[0] - xv)))  # noqa: E731
    if interpolation == "constant":
        np.testing.assert_allclose(image[15, col(1.05)], red, atol=1e-6)
    elif interpolation == "uniform":
        np.testing.assert_allclose(image[15, col(-1.05)], red, atol=1e-6)
        np.testing.assert_allclose(image[15, col(1.05)], blue, atol=1e-6)
    else:
        # Linear along x: left quad red → green over x in (−2, 0), right green → blue (0, 2).
        for xv in (-1.55, -0.45, 0.45, 1.55):
            t = (xv + 2) / 2 if xv < 0 else xv / 2
            a, b = (np.array(red), np.array(green)) if xv < 0 else (np.array(green),
                                                                   np.array(blue))
            np.testing.assert_allclose(image[15, col(xv)], (1 - t) * a + t * b, atol=0.03)


@pytest.mark.parametrize("interpolation", ["constant", "uniform", "vertex", "faceVarying", None])
def test_only_interpolated_display_colors_compile_the_textured_kernel(interpolation):
    # A mesh pays for per-hit colour lookups only where its displayColor interpolates: asking
    # whether a mesh's row is the interpolated one must not add that row to the scene.
    from warpshade import usd
    from warpshade.render import Renderer

    stage = new_stage()
    ortho_camera(stage)
    m = mesh(stage, "/Quad", [(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], [4],
             [0, 1, 2, 3])
    if interpolation is not None:
        count = {"constant": 1, "uniform": 1, "vertex": 4, "faceVarying": 4}[interpolation]
        UsdGeom.PrimvarsAPI(m).CreatePrimvar("displayColor", Sdf.ValueTypeNames.Color3fArray,
                                             interpolation).Set([Gf.Vec3f(0.5, 0.2, 0.1)] * count)
    distant_light(stage, "/Sun", (0, 0, 1))
    scene = usd.load_scene(stage, warpshade.RenderSettings(camera="/Cam"))
    textured = Renderer(scene).features(spp=1).shade.textures
    assert textured == (interpolation in ("vertex", "faceVarying"))
    assert scene.materials.vertex_color.any() == textured
