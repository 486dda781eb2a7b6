"""Aperture offsets (horizontalApertureOffset, verticalApertureOffset) move the camera's window
off its axis (docs/contract.md, "Pixels and camera rays"): a lens shift, not a rotation."""
from __future__ import annotations

import numpy as np
import pytest
from pxr import UsdGeom

import warpshade
from reference import render_reference
from stages import bind, new_stage, perspective_camera, phong_material, quad, sphere_light
from warpshade import usd
from warpshade.api import camera_matrices

W, H = 24, 18
H_AP, V_AP, FOCAL = 24.0, 18.0, 20.0


def lit_stage(offset=(0.0, 0.0), aperture=(H_AP, V_AP), orthographic=False):
    """A lit, shaded plane (the light off-centre, so that every pixel differs) seen by a
    camera at z = 4, looking down −Z."""
    stage = new_stage()
    world_from_camera = np.eye(4)
    world_from_camera[:3, 3] = (0.3, -0.2, 4.0)
    cam = perspective_camera(stage, world_from_camera=world_from_camera, focal=FOCAL,
                             aperture=aperture)
    cam.CreateHorizontalApertureOffsetAttr(offset[0])
    cam.CreateVerticalApertureOffsetAttr(offset[1])
    if orthographic:
        cam.CreateProjectionAttr(UsdGeom.Tokens.orthographic)
    plane = quad(stage, "/Plane", half=40.0)
    bind(plane, phong_material(stage, "/Looks/Paper", diffuse=(0.6, 0.5, 0.4),
                               specular=(0.3, 0.3, 0.3), shininess=20.0))
    sphere_light(stage, "/Bulb", (1.3, 0.7, 1.5), intensity=2.0)
    return stage


def render(stage, resolution):
    settings = warpshade.RenderSettings(resolution=resolution, camera="/Cam")
    return warpshade.render_stage(stage, settings).image.astype(np.float64)


@pytest.mark.parametrize("orthographic", [False, True])
def test_an_offset_of_half_the_aperture_shows_one_half_of_a_window_twice_as_wide(orthographic):
    """Offset by hAperture/2, a camera sees exactly the right half of what a camera with twice
    the aperture and no offset sees (and likewise upwards for the vertical offset)."""
    right = render(lit_stage((H_AP / 2, 0.0), orthographic=orthographic), (W, H))
    wide = render(lit_stage(aperture=(2 * H_AP, V_AP), orthographic=orthographic), (2 * W, H))
    np.testing.assert_allclose(right, wide[:, W:], atol=2e-5, rtol=2e-5)
    top = render(lit_stage((0.0, V_AP / 2), orthographic=orthographic), (W, H))
    tall = render(lit_stage(aperture=(H_AP, 2 * V_AP), orthographic=orthographic), (W, 2 * H))
    np.testing.assert_allclose(top, tall[:H], atol=2e-5, rtol=2e-5)
    assert not np.allclose(right, render(lit_stage(orthographic=orthographic), (W, H)))


@pytest.mark.parametrize("orthographic", [False, True])
def test_offset_renders_match_the_reference(orthographic):
    stage = lit_stage((3.5, -2.25), orthographic=orthographic)
    image = render(stage, (W, H))
    np.testing.assert_allclose(image, render_reference(stage, W, H, "/Cam"), atol=2e-5,
                               rtol=2e-5)


def test_conforming_keeps_the_offsets():
    """The window keeps its centre when its size is conformed (CameraUtilConformWindow)."""
    camera = usd.load_scene(lit_stage((3.5, -2.25)),
                            warpshade.RenderSettings(resolution=(36, 18), camera="/Cam")).camera
    assert (camera.horizontal_aperture, camera.vertical_aperture) == (36.0, 18.0)
    assert (camera.horizontal_aperture_offset, camera.vertical_aperture_offset) == (3.5, -2.25)


@pytest.mark.parametrize("orthographic", [False, True])
def test_world_to_ndc_includes_the_offsets(orthographic):
    """worldToNDC takes the point each pixel centre's ray hits to that pixel's NDC."""
    stage = lit_stage((3.5, -2.25), orthographic=orthographic)
    scene = usd.load_scene(stage, warpshade.RenderSettings(resolution=(W, H), camera="/Cam"))
    _, world_to_ndc = camera_matrices(scene)
    i, j = 17, 4
    x, y = 2.0 * (i + 0.5) / W - 1.0, 1.0 - 2.0 * (j + 0.5) / H
    cam = scene.camera
    # The ray through the pixel centre in camera space, as docs/contract.md gives it.
    scale = 0.1 if orthographic else 1.0 / FOCAL
    window = np.array([x * cam.horizontal_aperture / 2 + cam.horizontal_aperture_offset,
                       y * cam.vertical_aperture / 2 + cam.vertical_aperture_offset]) * scale
    origin, direction = ((np.array([*window, 0.0]), np.array([0.0, 0.0, -1.0])) if orthographic
                         else (np.zeros(3), np.array([*window, -1.0])))
    world_from_camera = cam.world_from_camera.copy()
    world_from_camera[:3, 3] += scene.origin
    o = world_from_camera[:3, :3] @ origin + world_from_camera[:3, 3]
    d = world_from_camera[:3, :3] @ direction
    hit = o + (-o[2] / d[2]) * d  # the plane z = 0
    ndc = np.array([*hit, 1.0]) @ world_to_ndc.astype(np.float64)
    np.testing.assert_allclose(ndc[:2] / ndc[3], (x, y), atol=1e-5)


def test_a_non_finite_offset_is_named():
    stage = lit_stage()
    UsdGeom.Camera(stage.GetPrimAtPath("/Cam")).GetHorizontalApertureOffsetAttr().Set(
        float("nan"))
    with pytest.raises(warpshade.SceneError, match="horizontalApertureOffset"):
        usd.load_scene(stage, warpshade.RenderSettings(camera="/Cam"))


def test_an_unauthored_offset_is_zero():
    stage = lit_stage()
    cam = UsdGeom.Camera(stage.GetPrimAtPath("/Cam"))
    cam.GetHorizontalApertureOffsetAttr().Clear()
    cam.GetVerticalApertureOffsetAttr().Clear()
    camera = usd.load_scene(stage, warpshade.RenderSettings(camera="/Cam")).camera
    assert (camera.horizontal_aperture_offset, camera.vertical_aperture_offset) == (0.0, 0.0)
