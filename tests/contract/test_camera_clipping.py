"""Camera clipping (docs/contract.md, "Pixels and camera rays"): clippingRange limits camera rays
to depths near ≤ depth < far along the view axis, clippingPlanes to their kept half-spaces;
shadow rays are not clipped."""
from __future__ import annotations

import numpy as np
import pytest
from pxr import Gf

import warpshade
from stages import (distant_light, new_stage, ortho_camera, ortho_pixel_points,
                    perspective_camera, quad, render)

W, H = 32, 24


def ortho_stage(clipping=None, occluder=True, shadow=None):
    """An orthographic camera at z = 10 seeing 16 × 12 units, a floor at z = 0 and an
    occluder 2 × 2 at z = 9 (depth 1) over x = 1 … 3; the sun along (0.5, 0, 1)."""
    stage = new_stage()
    cam = ortho_camera(stage, size=(16.0, 12.0))
    if clipping is not None:
        cam.CreateClippingRangeAttr(Gf.Vec2f(*clipping))
    distant_light(stage, "/Sun", (0.5, 0.0, 1.0), shadow=shadow)
    quad(stage, "/Floor", half=8.0)
    if occluder:
        quad(stage, "/Occluder", z=9.0).AddTranslateOp().Set(Gf.Vec3d(2.0, 0.0, 0.0))
    return stage


def test_objects_nearer_than_near_are_not_drawn():
    clipped = render(ortho_stage(clipping=(2.0, 100.0)), (W, H))
    np.testing.assert_array_equal(clipped, render(ortho_stage(occluder=False), (W, H)))
    assert (clipped[..., 3] == 1.0).all()  # the floor shows where the occluder was


def test_objects_beyond_far_are_not_drawn():
    image = render(ortho_stage(clipping=(0.5, 5.0)), (W, H))
    x, y = ortho_pixel_points(W, H, size=(16.0, 12.0))
    np.testing.assert_array_equal(image[..., 3], (np.abs(x - 2.0) < 1) & (np.abs(y) < 1))


def test_shadow_rays_are_not_clipped():
    """The occluder, clipped away for the camera, still shadows the floor: at floor points
    whose ray to the sun crosses z = 9 within the occluder (x + 4.5 in 1 … 3, |y| < 1) the
    pixel is black (no ambient); elsewhere it is the floor lit alone."""
    image = render(ortho_stage(clipping=(2.0, 100.0), shadow=True), (W, H))
    floor = render(ortho_stage(occluder=False, shadow=True), (W, H))
    x, y = ortho_pixel_points(W, H, size=(16.0, 12.0))
    shadowed = (np.abs(x + 4.5 - 2.0) < 1) & (np.abs(y) < 1)
    assert shadowed.sum() == 16
    np.testing.assert_array_equal(image[~shadowed], floor[~shadowed])
    np.testing.assert_array_equal(image[shadowed][:, :3], 0.0)
    assert (image[..., 3] == 1.0).all()


def perspective_stage(far=None, near=None, planes=None, tilt=0.0):
    """A camera at the origin looking down −Z at a large plane 5 units away (tilted by `tilt`
    degrees about x), lit head-on."""
    stage = new_stage()
    cam = perspective_camera(stage, world_from_camera=np.eye(4))
    if far is not None or near is not None:
        cam.CreateClippingRangeAttr(Gf.Vec2f(near or 0.1, far or 1.0e6))
    if planes is not None:
        cam.CreateClippingPlanesAttr([Gf.Vec4f(*p) for p in planes])
    distant_light(stage, "/Sun", (0.0, 0.0, 1.0))
    plane = quad(stage, "/Wall", half=20.0)
    plane.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, -5.0))
    plane.AddRotateXOp().Set(tilt)
    return stage


@pytest.mark.parametrize("limit, seen", [(4.99, False), (5.01, True)])
def test_clipping_is_by_depth_along_the_view_axis_not_distance(limit, seen):
    """A wall at depth 5 across the view: off-axis pixels are farther than 5 from the eye, yet
    a far plane at 5.01 keeps all of them and one at 4.99 none; a near plane likewise."""
    unclipped = render(perspective_stage(), (W, H))
    by_far = render(perspective_stage(far=limit), (W, H))
    by_near = render(perspective_stage(near=limit), (W, H))
    np.testing.assert_array_equal(by_far, unclipped if seen else np.zeros_like(unclipped))
    np.testing.assert_array_equal(by_near, np.zeros_like(unclipped) if seen else unclipped)


def test_a_tilted_wall_is_cut_where_its_depth_passes_far():
    stage = perspective_stage(tilt=35.0)
    result = warpshade.render_stage(stage, warpshade.RenderSettings(
        resolution=(W, H), camera="/Cam", aovs=("position",)))
    depth = -result.aovs["position"][..., 2]  # camera space is world space here
    assert depth.min() < 4.5 and depth.max() > 5.5
    clipped = render(perspective_stage(far=5.0, tilt=35.0), (W, H))
    clear = np.abs(depth - 5.0) > 1e-4
    np.testing.assert_array_equal(clipped[..., 3][clear], (depth < 5.0)[clear])
    kept = clear & (depth < 5.0)
    np.testing.assert_array_equal(clipped[kept], result.image[kept])


def test_clipping_planes_keep_their_positive_side():
    """The plane (1, 0, 0, 0) keeps camera-space x ≥ 0: the right half of the view; with
    (0, −1, 0, 0) added, its lower right quarter."""
    unclipped = render(perspective_stage(), (W, H))
    right = render(perspective_stage(planes=[(1, 0, 0, 0)]), (W, H))
    quarter = render(perspective_stage(planes=[(1, 0, 0, 0), (0, -1, 0, 0)]), (W, H))
    columns = np.arange(W) >= W // 2
    rows = np.arange(H) >= H // 2
    np.testing.assert_array_equal(right[..., 3], np.broadcast_to(columns, (H, W)))
    np.testing.assert_array_equal(quarter[..., 3], rows[:, None] & columns[None, :])
    np.testing.assert_array_equal(right[:, columns], unclipped[:, columns])


def test_a_bad_clipping_range_names_the_attribute():
    with pytest.raises(warpshade.SceneError, match="/Cam.clippingRange"):
        render(perspective_stage(near=5.0, far=2.0), (W, H))
