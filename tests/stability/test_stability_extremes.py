"""Extreme parameters: no Inf or NaN from finite input, and the closed form still holds
(docs/stability.md, "Extreme parameters")."""
from __future__ import annotations

import logging

import numpy as np
import pytest
from pxr import Gf, UsdGeom

import warpshade
from stages import (bind, distant_light, dome_light, new_stage, ortho_camera, perspective_camera,
                    phong_material, quad, render, sphere_light)

TO_LIGHT = (0.0, 0.6, 0.8)  # N·L = 0.8 and R·V = 0.8 on a +Z quad seen from +Z


def quad_value(shininess=10.0, intensity=1.0, exposure=0.0, specular=0.5, resolution=(8, 6)):
    stage = new_stage()
    ortho_camera(stage)
    q = quad(stage, "/Quad", half=300.0)  # fills even a 50:1 view of the 4 × 3 camera
    bind(q, phong_material(stage, "/M", ambient=(0.1, 0.1, 0.1), diffuse=(0.5, 0.5, 0.5),
                           specular=(specular,) * 3, shininess=shininess))
    distant_light(stage, "/Sun", TO_LIGHT, intensity=intensity, exposure=exposure)
    dome_light(stage, "/Dome", intensity=0.5)
    return render(stage, resolution)


@pytest.mark.parametrize("shininess", [0.0, 1e-6, 1.0, 1e6])
def test_shininess_extremes_follow_the_formula(shininess):
    image = quad_value(shininess=shininess)
    assert np.isfinite(image).all()
    expected = 0.1 * 0.5 + 0.5 * 0.8 + 0.5 * 0.8**shininess  # 0.8^1e6 underflows to 0
    np.testing.assert_allclose(image[..., 0], expected, rtol=1e-5)


@pytest.mark.parametrize("intensity,exposure", [(0.0, 0.0), (1e30, 0.0), (1.0, 60.0),
                                                (1.0, -60.0), (1e30, -60.0)])
def test_intensity_and_exposure_extremes_stay_finite(intensity, exposure):
    image = quad_value(intensity=intensity, exposure=exposure)
    assert np.isfinite(image).all()
    is_ = intensity * 2.0**exposure
    expected = 0.05 + (0.5 * 0.8 + 0.5 * 0.8**10) * is_
    np.testing.assert_allclose(image[..., 0], expected, rtol=1e-5)


def test_intensity_beyond_float32_is_clamped_not_nan(caplog):
    # 1e30 · 2^60 ≈ 1.2e48 is not a float32: Is is clamped to 3.4e38 (with a warning) so that
    # zero factors stay zero: the light is below the quad here (N·L < 0), so the pixel is
    # ambient only — an infinite Is would make it 0·inf = NaN.
    stage = new_stage()
    ortho_camera(stage)
    bind(quad(stage, "/Quad", half=3.0), phong_material(stage, "/M", ambient=(0.1, 0.1, 0.1)))
    distant_light(stage, "/Under", (0.0, 0.6, -0.8), intensity=1e30, exposure=60.0)
    dome_light(stage, "/Dome", intensity=0.5)
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        image = render(stage, (8, 6))
    np.testing.assert_allclose(image[..., 0], 0.05, rtol=1e-6)
    assert any("clamped" in r.message and "/Under" in r.message for r in caplog.records)


def test_non_finite_light_input_is_an_error_naming_the_attribute():
    stage = new_stage()
    ortho_camera(stage)
    quad(stage, "/Quad")
    distant_light(stage, "/Sun", TO_LIGHT, intensity=float("nan"))
    with pytest.raises(warpshade.SceneError, match="/Sun.inputs:intensity"):
        render(stage, (8, 6))


def test_negative_shininess_is_clamped_with_a_warning(caplog):
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        image = quad_value(shininess=-2.0)
    np.testing.assert_allclose(image[..., 0], 0.05 + 0.4 + 0.5, rtol=1e-5)  # as mh = 0
    assert any("negative shininess" in r.message for r in caplog.records)


@pytest.mark.parametrize("resolution", [(1, 1), (7, 3), (1, 50), (50, 1)])
def test_tiny_and_non_square_resolutions(resolution):
    image = quad_value(resolution=resolution)
    assert image.shape == (resolution[1], resolution[0], 4)
    np.testing.assert_allclose(image[..., 0], 0.05 + 0.4 + 0.5 * 0.8**10, rtol=1e-5)


@pytest.mark.parametrize("focal", [1.0, 35.0, 10000.0])
def test_focal_lengths_from_1_to_10000(focal):
    # A unit sphere 20 units in front of the camera, lit from the camera: the centre pixel sees
    # N = L = V, so it is md·Is = 0.18 at any focal length; the sphere's image radius scales with
    # the focal length (clamped by the frame).
    stage = new_stage()
    perspective_camera(stage, focal=focal, aperture=(36.0, 36.0))
    ball = UsdGeom.Sphere.Define(stage, "/Ball")
    ball.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, -20.0))
    distant_light(stage, "/Sun", (0.0, 0.0, 1.0))
    image = render(stage, (33, 33))
    assert np.isfinite(image).all()
    np.testing.assert_allclose(image[16, 16, 0], 0.18, rtol=1e-4)
    covered = image[..., 3].mean()
    # Angular radius asin(1/20); the half-frame angle is atan(18/focal).
    fraction = np.pi * (np.tan(np.arcsin(1 / 20)) * focal / 36.0) ** 2
    assert abs(covered - min(fraction, 1.0)) < 0.05 + 0.1 * min(fraction, 1.0)


def test_light_inside_geometry_and_camera_inside_an_object():
    # A shadowed point light inside a closed sphere lights nothing outside it; a camera inside
    # the sphere sees its inside (back faces): ambient only.
    stage = new_stage()
    perspective_camera(stage, focal=20.0)
    shell = UsdGeom.Sphere.Define(stage, "/Shell")
    shell.CreateRadiusAttr(3.0)
    bind(shell, phong_material(stage, "/M", ambient=(0.2, 0.2, 0.2)))
    sphere_light(stage, "/Lamp", (0.0, 0.0, 0.0), shadow=True)
    dome_light(stage, "/Dome")
    image = render(stage, (16, 12))
    np.testing.assert_allclose(image[..., 0], 0.2, rtol=1e-6)
    assert np.all(image[..., 3] == 1.0)
