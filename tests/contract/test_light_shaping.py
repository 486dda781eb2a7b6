"""The lights production stages use (docs/contract.md, "Lights", "Light shaping", "Physical light
units"), each against a closed form written here:

- classic RectLight, DiskLight, CylinderLight: point lights at their centre with the same Is
  (the same image as a SphereLight there), rect and disk lights dark behind their XY plane;
- UsdLux.ShapingAPI in both units: the cone's edge at the pixel where atan(ρ/h) passes the
  angle, softness as 1 − smoothstep(θ_smoothStart, θ_cutoff, θ), focus as
  lerp(|cos θ|^focus, focusTint, 1);
- a physical CylinderLight against the irradiance integral over its side surface, summed
  numerically here;
- a textured DomeLight: Ia times the texture's solid-angle mean, integrated here over latitude.

A white floor (md = 1) at z = 0 under an orthographic camera, as in test_physical_lights.
"""
from __future__ import annotations

import dataclasses
import logging

import numpy as np
import pytest
from pxr import Gf, UsdGeom, UsdLux

import warpshade
from stages import bind, new_stage, ortho_camera, ortho_pixel_points, phong_material, quad, render
from warpshade import usd
from warpshade.film import write_exr
from warpshade.render import Renderer

W, H = 41, 31
X, Y = ortho_pixel_points(W, H)
RHO = np.hypot(X, Y)
HEIGHT, IS = 1.0, 2.0
PROBES = [(15, 20), (15, 25), (15, 30), (10, 20), (5, 30)]


def floor_stage(ambient=(0, 0, 0), diffuse=(1, 1, 1)):
    stage = new_stage()
    ortho_camera(stage)
    bind(quad(stage, "/Floor", half=6.0),
         phong_material(stage, "/White", ambient=ambient, diffuse=diffuse))
    return stage


def light(stage, schema, h=HEIGHT, intensity=IS, **attrs):
    prim = schema.Define(stage, "/Light")
    prim.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, h))
    prim.CreateIntensityAttr(float(intensity))
    for name, value in attrs.items():
        prim.GetPrim().GetAttribute(name).Set(value)
    return prim


def shaped(stage, schema=UsdLux.SphereLight, angle=30.0, softness=None, focus=None, tint=None,
           **attrs):
    prim = light(stage, schema, **attrs).GetPrim()
    api = UsdLux.ShapingAPI.Apply(prim)
    api.CreateShapingConeAngleAttr(float(angle))
    if softness is not None:
        api.CreateShapingConeSoftnessAttr(float(softness))
    if focus is not None:
        api.CreateShapingFocusAttr(float(focus))
    if tint is not None:
        api.CreateShapingFocusTintAttr(Gf.Vec3f(*tint))
    return stage


def smoothstep(a, b, x):
    t = np.clip((x - a) / (b - a), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


# Off-axis angle of each floor pixel seen from a light at HEIGHT above the origin (its −Z axis
# points down), and the classic point light's unshaped floor value md·Is·cos θ.
THETA = np.arctan2(RHO, HEIGHT)
CLASSIC = IS * np.cos(THETA)


# --- classic rect, disk and cylinder lights ----------------------------------------------------

@pytest.mark.parametrize("schema", [UsdLux.RectLight, UsdLux.DiskLight, UsdLux.CylinderLight])
def test_classic_area_lights_are_point_lights_at_their_centre(schema):
    stage = floor_stage()
    light(stage, schema, **{"inputs:exposure": 1.0})
    point = floor_stage()
    light(point, UsdLux.SphereLight, **{"inputs:exposure": 1.0})
    image = render(stage, (W, H))
    np.testing.assert_array_equal(image, render(point, (W, H)))
    np.testing.assert_allclose(image[..., 0], 2.0 * CLASSIC, rtol=1e-5)


@pytest.mark.parametrize("schema", [UsdLux.RectLight, UsdLux.DiskLight])
def test_classic_rect_and_disk_lights_leave_their_back_half_space_dark(schema):
    # Facing up, the floor is behind the light: dark.
    stage = floor_stage()
    UsdGeom.Xformable(light(stage, schema).GetPrim()).AddRotateXOp().Set(180.0)
    assert not render(stage, (W, H))[..., :3].any()
    # Tilted by a = −60° about X, its −Z axis Rx(a)·(0, 0, −1) = (0, sin a, −cos a): lit
    # where (P − c)·axis > 0, the floor's y < 0 side beyond the line y = −h·cot 60°.
    stage = floor_stage()
    UsdGeom.Xformable(light(stage, schema).GetPrim()).AddRotateXOp().Set(-60.0)
    a = np.radians(-60.0)
    axis = np.array([0.0, np.sin(a), -np.cos(a)])
    front = X * axis[0] + Y * axis[1] - HEIGHT * axis[2] > 0
    edge = np.abs(Y * axis[1] - HEIGHT * axis[2]) < 1e-3  # pixels on the plane itself
    assert front.sum() > 100 and (~front).sum() > 100 and not edge.any()
    image = render(stage, (W, H))[..., 0]
    np.testing.assert_allclose(image, np.where(front, CLASSIC, 0.0), rtol=1e-5, atol=0)


def test_a_rect_lit_stage_no_longer_falls_back_to_the_headlight():
    stage = floor_stage()
    light(stage, UsdLux.RectLight)
    notes = usd.load_scene(stage, warpshade.RenderSettings(camera="/Cam")).notes
    assert not any("headlight" in n or "not in the model" in n for n in notes), notes


# --- ShapingAPI ----------------------------------------------------------------------------------

def test_a_hard_spot_cone_ends_at_the_pixel_its_angle_gives():
    image = render(shaped(floor_stage(), angle=30.0), (W, H))[..., 0]
    inside = THETA <= np.radians(30.0)
    near_edge = np.abs(THETA - np.radians(30.0)) < 1e-4
    assert not near_edge.any()
    np.testing.assert_allclose(image, np.where(inside, CLASSIC, 0.0), rtol=1e-5, atol=0)
    # Along the centre row (pixels 4/41 wide, column 20 on the axis): ρ ≤ h·tan 30° = 0.577
    # is 5.9 pixel widths, so columns 15 to 25 are lit.
    lit = np.flatnonzero(image[15] > 0)
    assert (lit.min(), lit.max()) == (15, 25)


@pytest.mark.parametrize("units", ["classic", "physical"])
def test_cone_softness_is_one_minus_smoothstep_from_the_smooth_start(units):
    angle, softness = 35.0, 0.6
    stage = shaped(floor_stage(), angle=angle, softness=softness,
                   **{"inputs:radius": 0.3, "treatAsPoint": True})
    cutoff = np.radians(angle)
    factor = 1.0 - smoothstep((1.0 - softness) * cutoff, cutoff, THETA)
    image = render(stage, (W, H), light_units=units)[..., 0]
    if units == "classic":
        expected = CLASSIC * factor
    else:  # a point of intensity I = π r² L: E = I·h/d³, shown as E/π
        expected = np.pi * 0.3**2 * IS * HEIGHT / (RHO**2 + HEIGHT**2) ** 1.5 / np.pi * factor
    np.testing.assert_allclose(image, expected, rtol=1e-4, atol=1e-6)
    assert (factor > 0.05).sum() > 50 and (factor < 0.95).sum() > 50  # the ramp is on the floor


def test_focus_is_the_tinted_cosine_power_of_the_off_axis_angle():
    tint = (0.2, 0.5, 1.0)
    stage = shaped(floor_stage(), angle=180.0, focus=3.0, tint=tint)
    image = render(stage, (W, H))[..., :3]
    ff = np.abs(np.cos(THETA))[..., None] ** 3.0
    expected = CLASSIC[..., None] * (np.asarray(tint) + ff * (1.0 - np.asarray(tint)))
    np.testing.assert_allclose(image, expected, rtol=1e-5, atol=1e-7)


def test_shaping_gates_area_light_samples_in_physical_units():
    # A small disk (radius 0.02) straight down: each sample's θ is within 0.02 rad of the
    # centre's, so a cone of 20° cuts the floor where θ passes it.
    stage = shaped(floor_stage(), schema=UsdLux.DiskLight, angle=20.0,
                   **{"inputs:radius": 0.02})
    e = np.pi * render(stage, (W, H), light_units="physical", light_samples=16)[..., 0]
    inside = THETA < np.radians(20.0) - 0.03
    outside = THETA > np.radians(20.0) + 0.03
    assert inside.sum() > 10 and outside.sum() > 100
    assert not e[outside].any() and e[inside].min() > 0


def test_ies_profiles_are_warned_about_and_a_sphere_keeps_to_its_hemisphere_by_default(tmp_path):
    stage = floor_stage()
    prim = light(stage, UsdLux.SphereLight, h=0.5).GetPrim()
    UsdLux.ShapingAPI.Apply(prim).CreateShapingIesFileAttr("profile.ies")
    UsdGeom.Xformable(prim).AddRotateXOp().Set(180.0)  # −Z up: the floor is outside 90°
    scene = usd.load_scene(stage, warpshade.RenderSettings(camera="/Cam"))
    assert "light IES profiles (ShapingAPI ies:file) are ignored: /Light" in scene.notes
    assert not render(stage, (W, H))[..., :3].any()


def test_bad_shaping_values_name_the_attribute():
    stage = shaped(floor_stage(), angle=-5.0)
    with pytest.raises(warpshade.SceneError, match="/Light.inputs:shaping:cone:angle: -5 is"):
        render(stage, (W, H))


def test_stages_without_gated_lights_do_not_compile_the_gate_and_it_changes_nothing():
    stage = floor_stage()
    light(stage, UsdLux.SphereLight)
    settings = warpshade.RenderSettings(resolution=(W, H), camera="/Cam")
    renderer = Renderer(usd.load_scene(stage, settings))
    features = renderer.features(1)
    assert not features.shade.gated
    gated = dataclasses.replace(features, shade=dataclasses.replace(features.shade, gated=True))
    np.testing.assert_array_equal(renderer.render(settings),
                                  renderer.render(settings, features=gated))


# --- CylinderLight in physical units -------------------------------------------------------------

def cylinder_irradiance(points, radius, length, h=HEIGHT, radiance=IS, n=(1200, 2400)):
    """E at floor points (K, 2) from a cylinder along X at height h: the midpoint sum of
    ∫ L·max(0, N·ω)·max(0, −ω·n_q)/r² dA over its side (dA = R dφ dx), float64."""
    x = (np.arange(n[0]) + 0.5) / n[0] * length - length / 2.0
    phi = (np.arange(n[1]) + 0.5) / n[1] * 2.0 * np.pi
    xx, pp = np.meshgrid(x, phi, indexing="ij")
    q = np.stack([xx, radius * np.cos(pp), h + radius * np.sin(pp)], axis=-1)
    nq = np.stack([np.zeros_like(pp), np.cos(pp), np.sin(pp)], axis=-1)
    da = radius * (length / n[0]) * (2.0 * np.pi / n[1])
    result = []
    for px, py in points:
        w = q - np.array([px, py, 0.0])
        r2 = np.sum(w * w, axis=-1)
        omega = w / np.sqrt(r2)[..., None]
        cos_floor = np.maximum(0.0, omega[..., 2])
        cos_light = np.maximum(0.0, -np.sum(omega * nq, axis=-1))
        result.append(radiance * np.sum(cos_floor * cos_light / r2) * da)
    return np.array(result)


def test_physical_cylinder_light_matches_the_integral_over_its_surface():
    radius, length = 0.3, 1.5
    stage = floor_stage()
    light(stage, UsdLux.CylinderLight, **{"inputs:radius": radius, "inputs:length": length})
    # Uniform in (length, angle), half the samples on the side facing away: at 1024 samples the
    # probes are within 1.2%, at 4096 within 0.4% (seeds 0 and 1; docs/contract.md).
    e = np.pi * render(stage, (W, H), light_units="physical", light_samples=4096)[..., 0]
    probes = [(X[p], Y[p]) for p in PROBES]
    expected = cylinder_irradiance(probes, radius, length)
    measured = np.array([e[p] for p in PROBES])
    np.testing.assert_allclose(measured, expected, rtol=0.005)
    # normalize divides the radiance by the side's area 2πRℓ.
    stage.GetPrimAtPath("/Light").GetAttribute("inputs:normalize").Set(True)
    normalized = np.pi * render(stage, (W, H), light_units="physical",
                                light_samples=4096)[..., 0]
    np.testing.assert_allclose(normalized, e / (2.0 * np.pi * radius * length), rtol=1e-5)


# --- textured DomeLight ------------------------------------------------------------------------

def latlong_mean_by_quadrature(texels, steps=400):
    """The texture's mean over the sphere: ∫ texel(lat, lon) cos(lat) dlat dlon / 4π, by the
    midpoint rule on `steps` sub-rows per texel row (the texel is constant within a row)."""
    height = texels.shape[0]
    lat = np.pi / 2.0 - (np.arange(height * steps) + 0.5) * np.pi / (height * steps)
    rows = np.floor((np.pi / 2.0 - lat) / np.pi * height).astype(int)
    weight = np.cos(lat) * (np.pi / (height * steps)) * 2.0 * np.pi
    return (weight[:, None] * texels.mean(axis=1)[rows]).sum(axis=0) / (4.0 * np.pi)


def test_a_textured_dome_adds_its_solid_angle_mean_to_the_ambient(tmp_path):
    texels = np.random.default_rng(5).random((16, 32, 3)).astype(np.float32)
    texels[:4] *= 8.0  # a bright sky: the poles weigh less than the equator
    path = tmp_path / "sky.exr"
    write_exr(str(path), np.concatenate([texels, np.ones((16, 32, 1), np.float32)], axis=-1))
    stage = floor_stage(ambient=(1, 1, 1), diffuse=(0, 0, 0))
    dome = UsdLux.DomeLight.Define(stage, "/Dome")
    dome.CreateIntensityAttr(0.5)
    dome.CreateColorAttr(Gf.Vec3f(1.0, 0.5, 0.25))
    dome.CreateTextureFileAttr(str(path))
    dome.CreateTextureFormatAttr("latlong")
    expected = 0.5 * np.array([1.0, 0.5, 0.25]) * latlong_mean_by_quadrature(texels)
    assert not np.allclose(expected, 0.5 * np.array([1.0, 0.5, 0.25]) * texels.mean((0, 1)),
                           rtol=1e-2)
    for units in ("classic", "physical"):
        image = render(stage, (W, H), light_units=units)
        np.testing.assert_allclose(image[..., :3], np.broadcast_to(expected, image[..., :3].shape),
                                   rtol=1e-5)


def test_dome_textures_of_other_formats_or_missing_are_warned_and_uniform(tmp_path, caplog):
    stage = floor_stage(ambient=(1, 1, 1), diffuse=(0, 0, 0))
    dome = UsdLux.DomeLight.Define(stage, "/Dome")
    dome.CreateTextureFileAttr(str(tmp_path / "missing.exr"))
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        image = render(stage, (W, H))
    np.testing.assert_array_equal(image[..., :3], 1.0)
    assert "dome light textures that cannot be found are ignored" in caplog.text
    dome.CreateTextureFormatAttr("angular")
    notes = usd.load_scene(stage, warpshade.RenderSettings(camera="/Cam")).notes
    assert notes == ["dome light textures of format angular are ignored (uniform ambient): /Dome"]
