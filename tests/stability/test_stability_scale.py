"""Shadow acne and light leaks under scene scale: the same scene, scaled by 1e-3 … 1e5 and moved
1e5 units from the origin, renders the same image (docs/stability.md, "Scale")."""
from __future__ import annotations

import numpy as np
import pytest
from pxr import Gf, UsdGeom

from stages import (bind, distant_light, dome_light, mesh, new_stage, phong_material,
                    perspective_camera, quad, render, rotation_to, set_matrix, sphere_light)

W, H = 64, 48
ABS_TOL = REL_TOL = 2e-3


def scaled_scene(scale: float, offset=(0.0, 0.0, 0.0)):
    """A shadowed scene (floor, ball, box, tilted mesh panel, lamp and sun with shadows), all
    under one root transform that scales by `scale` and then moves by `offset`."""
    stage = new_stage()
    root = UsdGeom.Xform.Define(stage, "/Root")
    m = np.diag([scale, scale, scale, 1.0])
    m[:3, 3] = offset
    set_matrix(root.GetPrim(), m)
    eye = np.eye(4)
    eye[:3, :3] = rotation_to((0.0, 0.55, 0.85))[:3, :3]
    eye[:3, 3] = (0.0, 3.3, 5.0)
    perspective_camera(stage, "/Root/Cam", world_from_camera=eye, focal=30.0,
                       aperture=(24.0, 18.0))
    quad(stage, "/Root/Floor", half=4.0)
    UsdGeom.Xformable(stage.GetPrimAtPath("/Root/Floor")).AddRotateXOp().Set(-90.0)
    ball = UsdGeom.Sphere.Define(stage, "/Root/Ball")
    ball.CreateRadiusAttr(0.7)
    ball.AddTranslateOp().Set(Gf.Vec3d(-0.8, 0.7, 0.0))
    box = UsdGeom.Cube.Define(stage, "/Root/Box")
    box.AddTranslateOp().Set(Gf.Vec3d(1.0, 0.5, -0.5))
    box.AddRotateYOp().Set(30.0)
    panel = mesh(stage, "/Root/Panel", [(-0.5, 0, 0), (0.5, 0, 0), (0.5, 1.2, 0.3),
                                          (-0.5, 1.2, 0.3)], [4], [0, 1, 2, 3],
                 doubleSided=True)
    panel.AddTranslateOp().Set(Gf.Vec3d(0.4, 0.01, 1.2))
    for prim in (ball, box):
        bind(prim, phong_material(stage, f"/Root/M{prim.GetPrim().GetName()}",
                                  ambient=(0.3, 0.3, 0.3), diffuse=(0.6, 0.5, 0.4),
                                  specular=(0.3, 0.3, 0.3), shininess=30.0))
    distant_light(stage, "/Root/Sun", (0.4, 0.8, 0.45), intensity=0.8, shadow=True)
    sphere_light(stage, "/Root/Lamp", (-2.0, 2.5, 2.0), intensity=0.5, shadow=True)
    dome_light(stage, "/Root/Sky", intensity=0.2)
    return stage


def off_fraction(image, reference):
    limit = ABS_TOL + REL_TOL * np.abs(reference[..., :3])
    return float(np.mean(np.any(np.abs(image[..., :3] - reference[..., :3]) > limit, axis=-1)))


@pytest.fixture(scope="module")
def unit_image():
    return render(scaled_scene(1.0), (W, H), camera="/Root/Cam")


@pytest.mark.parametrize("scale", [1e-3, 1e-2, 1e-1, 10.0, 1e2, 1e3, 1e4, 1e5])
def test_scaled_scene_renders_the_same_image(scale, unit_image):
    image = render(scaled_scene(scale), (W, H), camera="/Root/Cam")
    assert np.isfinite(image).all()
    np.testing.assert_array_equal(image[..., 3], unit_image[..., 3])
    assert off_fraction(image, unit_image) <= 0.01


@pytest.mark.parametrize("scale", [1e-3, 1e-2, 1e-1, 1.0, 10.0, 1e2, 1e3, 1e4, 1e5])
def test_scene_far_from_the_origin_renders_the_same_image(scale, unit_image):
    image = render(scaled_scene(scale, offset=(1e5, -1e5, 1e5)), (W, H), camera="/Root/Cam")
    assert np.isfinite(image).all()
    assert np.mean(image[..., 3] != unit_image[..., 3]) <= 0.005
    assert off_fraction(image, unit_image) <= 0.01
