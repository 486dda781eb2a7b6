"""Physical light units (docs/contract.md, "Physical light units") against closed forms.

A white Lambertian floor (md = 1, z = 0, facing +Z) seen from above by an orthographic camera
shows E/π per pixel, E the irradiance there; each light type is checked against its closed form
written here, independently of the renderer:

- point light of intensity I at height h: E = I·h/d³;
- sphere of radius R and radiance L, whole cap above the horizon: E = π·L·R²·h/d³;
- disk of radius R facing the floor from height h, at ρ off its axis:
  E = (πL/2)·(1 − (h² + ρ² − R²)/√((h² + ρ² + R²)² − 4R²ρ²))  (on the axis πLR²/(h² + R²));
- rect facing the floor: the corner formula, summed over the four corners with signs;
- distant cone of half-angle θ₀ straight down: E = π·L·sin²θ₀ (L when normalized);
- any polygon (tilted rects and disks of the luxtest scenes): Lambert's formula
  E = (L/2)·|Σ_i θ_i · N·unit(v_i × v_i+1)|.

Tolerances: the acceptance bound is 1% at probe pixels (seeded, so deterministic); the
measured errors are in docs/contract.md. Float32 closed forms (point lights, exposure, normalize
ratios) hold to 1e-5.
"""
from __future__ import annotations

import json
import logging
import os
import random
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdRender

import warpshade
from reference import render_reference
from scenegen import random_scene
from stages import (bind, new_stage, ortho_camera, ortho_pixel_points, phong_material, quad,
                    render, rotation_to, set_matrix)
from warpshade import cli
from warpshade import usd
from warpshade.film import read_exr, read_exr_header
from warpshade.render import Renderer, all_features

W, H = 41, 31  # ortho_camera's 4 × 3 units; pixel (20, 15) is centred on the origin
CENTRE = (15, 20)
# Probe pixels: under the light, and 0.5, 1.0 and 1.4 units off its axis.
PROBES = [(15, 20), (15, 25), (15, 30), (10, 20), (5, 30)]
L, HEIGHT = 2.0, 1.0
X, Y = ortho_pixel_points(W, H)
RHO2 = X**2 + Y**2
SCENES = Path(os.environ.get("WARPSHADE_SHARED_SCENES",
                             Path(__file__).resolve().parents[3] / "shared" / "scenes"))
LUXTEST = SCENES / "luxtest_usdlux" / "usd"


# --- closed forms ------------------------------------------------------------------------------

def point_irradiance(intensity, h=HEIGHT):
    return intensity * h / (RHO2 + h * h) ** 1.5


def disk_irradiance(radius, h=HEIGHT, radiance=L):
    r2 = radius * radius
    return np.pi * radiance / 2.0 * (1.0 - (h * h + RHO2 - r2)
                                     / np.sqrt((h * h + RHO2 + r2) ** 2 - 4.0 * r2 * RHO2))


def rect_irradiance(width, height, h=HEIGHT, radiance=L):
    def corner(a, b):  # a rect [0, a] × [0, b] (signed) seen from under its corner
        return radiance / 2.0 * (a / np.hypot(h, a) * np.arctan(b / np.hypot(h, a))
                                 + b / np.hypot(h, b) * np.arctan(a / np.hypot(h, b)))
    x1, x2 = -width / 2 - X, width / 2 - X
    y1, y2 = -height / 2 - Y, height / 2 - Y
    return corner(x2, y2) - corner(x1, y2) - corner(x2, y1) + corner(x1, y1)


def polygon_irradiance(vertices, point, normal, radiance):
    """Lambert's formula for a uniform polygonal emitter wholly above the point's horizon."""
    v = np.asarray(vertices, np.float64) - point
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    w = np.roll(v, -1, axis=0)
    cross = np.cross(v, w)
    theta = np.arccos(np.clip(np.sum(v * w, axis=1), -1.0, 1.0))
    gamma = cross / np.linalg.norm(cross, axis=1, keepdims=True)
    return radiance / 2.0 * abs(np.sum(theta * (gamma @ normal)))


# --- stages ------------------------------------------------------------------------------------

def floor_stage():
    stage = new_stage()
    ortho_camera(stage)
    bind(quad(stage, "/Floor", half=6.0), phong_material(stage, "/White", diffuse=(1, 1, 1)))
    return stage


def light_over_floor(kind, h=HEIGHT, intensity=L, **attrs):
    stage = floor_stage()
    schema = {"sphere": UsdLux.SphereLight, "rect": UsdLux.RectLight, "disk": UsdLux.DiskLight,
              "distant": UsdLux.DistantLight}[kind]
    light = schema.Define(stage, "/Light")
    if kind != "distant":
        light.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, h))  # identity: emits along −Z, down
    light.CreateIntensityAttr(float(intensity))
    for name, value in attrs.items():
        light.GetPrim().GetAttribute(name).Set(value)
    return stage


def irradiance(stage, samples=16, **settings):
    """E = π · the floor's pixel value (md = 1, no ambient), red channel."""
    image = render(stage, (W, H), light_units="physical", light_samples=samples, **settings)
    return np.pi * image[..., 0]


def relative_error(e, expected):
    return np.abs(e / expected - 1.0)


# --- closed forms per light type -----------------------------------------------------------------

def test_point_light_falls_off_with_the_inverse_square_and_the_cosine():
    radius = 0.3
    stage = light_over_floor("sphere", **{"inputs:radius": radius, "treatAsPoint": True})
    np.testing.assert_allclose(irradiance(stage), point_irradiance(np.pi * radius**2 * L),
                               rtol=1e-5)


@pytest.mark.parametrize("radius", [0.0, 0.3, 2.0])
def test_normalized_point_light_has_intensity_a_quarter_of_l_whatever_its_radius(radius):
    stage = light_over_floor("sphere", h=2.5, **{"inputs:radius": radius, "treatAsPoint": True,
                                                 "inputs:normalize": True})
    np.testing.assert_allclose(irradiance(stage), point_irradiance(L / 4.0, h=2.5), rtol=1e-5)


def test_sphere_of_radius_zero_without_normalize_delivers_nothing_and_says_so(caplog):
    stage = light_over_floor("sphere", **{"inputs:radius": 0.0})
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        e = irradiance(stage)
    assert not e.any()
    assert "radius 0 without normalize deliver no light: /Light" in caplog.text


CASES = {
    "sphere": (dict(kind="sphere", **{"inputs:radius": 0.5}),
               np.pi * L * 0.25 * HEIGHT / (RHO2 + HEIGHT**2) ** 1.5),
    "disk": (dict(kind="disk", **{"inputs:radius": 0.7}), disk_irradiance(0.7)),
    "rect": (dict(kind="rect", **{"inputs:width": 1.2, "inputs:height": 0.6}),
             rect_irradiance(1.2, 0.6)),
    "distant cone": (dict(kind="distant", **{"inputs:angle": 30.0}),
                     np.full_like(X, np.pi * L * np.sin(np.radians(15.0)) ** 2)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_area_light_matches_its_closed_form_within_one_percent(case):
    attrs, expected = CASES[case]
    stage = light_over_floor(**attrs)
    # Probe pixels within 1% at 256 samples, every floor pixel within 1% at 1024.
    probes = relative_error(irradiance(stage, samples=256), expected)
    assert max(probes[p] for p in PROBES) < 0.01, [round(probes[p], 5) for p in PROBES]
    everywhere = relative_error(irradiance(stage, samples=1024), expected)
    assert everywhere.max() < 0.01, everywhere.max()


@pytest.mark.parametrize("case", ["sphere", "disk", "rect"])
def test_the_error_falls_with_the_light_samples(case):
    attrs, expected = CASES[case]
    stage = light_over_floor(**attrs)
    errors = [relative_error(irradiance(stage, samples=n), expected).mean()
              for n in (4, 16, 64, 256)]
    # Jittered stratified sampling of a smooth integrand: about N^-1 (measured 3.4-4.3x per 4x).
    ratios = [a / b for a, b in zip(errors, errors[1:])]
    assert min(ratios) > 2.5, (errors, ratios)


def test_a_sphere_light_lights_like_its_point_light_where_the_cap_is_above_the_horizon():
    sphere = light_over_floor("sphere", **{"inputs:radius": 0.5})
    point = light_over_floor("sphere", **{"inputs:radius": 0.5, "treatAsPoint": True})
    np.testing.assert_allclose(irradiance(sphere, samples=1024), irradiance(point), rtol=0.01)


def test_one_sided_emitters_leave_their_back_side_dark():
    # A rect and a disk turned to face up, and a sphere light the floor cuts through.
    for kind, attrs in (("rect", {"inputs:width": 1.0, "inputs:height": 1.0}),
                        ("disk", {"inputs:radius": 0.5})):
        stage = light_over_floor(kind, **attrs)
        UsdGeom.Xformable(stage.GetPrimAtPath("/Light")).AddRotateXOp().Set(180.0)
        assert not irradiance(stage).any()
    stage = light_over_floor("sphere", h=0.2, **{"inputs:radius": 0.5})
    e = irradiance(stage)
    inside = RHO2 < 0.5**2 - 0.2**2
    assert inside.sum() > 10 and not e[inside].any() and e[~inside].min() > 0.0


# --- normalize, exposure, colour temperature, transforms -----------------------------------------

@pytest.mark.parametrize("kind,attrs,area", [
    ("rect", {"inputs:width": 1.2, "inputs:height": 0.6}, 1.2 * 0.6 * 1.5 * 0.8),
    ("disk", {"inputs:radius": 0.4}, np.pi * 0.4**2 * 1.5 * 0.8),
    ("sphere", {"inputs:radius": 0.3}, 4.0 * np.pi * (0.3 * (1.5 * 0.8 * 1.2) ** (1 / 3)) ** 2),
])
def test_normalize_divides_the_radiance_by_the_world_area(kind, attrs, area):
    images = []
    for normalize in (False, True):
        stage = light_over_floor(kind, **attrs, **{"inputs:normalize": normalize})
        UsdGeom.Xformable(stage.GetPrimAtPath("/Light")).AddScaleOp().Set(Gf.Vec3f(1.5, 0.8,
                                                                                  1.2))
        images.append(irradiance(stage))
    # The same samples, so the ratio is exact to float32 rounding.
    np.testing.assert_allclose(images[1] * area, images[0], rtol=2e-5)


def test_a_scaled_rect_is_the_parallelogram_of_its_world_edges():
    stage = light_over_floor("rect", **{"inputs:width": 0.6, "inputs:height": 0.6})
    UsdGeom.Xformable(stage.GetPrimAtPath("/Light")).AddScaleOp().Set(Gf.Vec3f(2.0, 1.0, 3.0))
    relative = relative_error(irradiance(stage, samples=1024), rect_irradiance(1.2, 0.6))
    assert relative.max() < 0.01


def test_normalized_size_changes_keep_the_far_field():
    # The power of a normalized light does not change with its size: far from it (h = 4) a
    # disk of radius 0.1 and one of radius 0.5 light the floor alike.
    far = [irradiance(light_over_floor("disk", h=4.0, **{"inputs:radius": r,
                                                         "inputs:normalize": True}), samples=256)
           for r in (0.1, 0.5)]
    np.testing.assert_allclose(far[1], far[0], rtol=0.02)
    # E = L·(1/(πR²))·πR²/(h² + R²) on the axis.
    for r, e in zip((0.1, 0.5), far):
        np.testing.assert_allclose(e[CENTRE], L / (16.0 + r * r), rtol=0.01)


def test_exposure_doubles_the_irradiance_exactly():
    base = light_over_floor("disk", **{"inputs:radius": 0.5})
    brighter = light_over_floor("disk", **{"inputs:radius": 0.5, "inputs:exposure": 1.0})
    np.testing.assert_array_equal(irradiance(brighter), 2.0 * irradiance(base))


def test_color_temperature_multiplies_the_blackbody_colour():
    warm = light_over_floor("disk", **{"inputs:radius": 0.5, "inputs:enableColorTemperature": True,
                                       "inputs:colorTemperature": 3000.0})
    tint = tuple(UsdLux.BlackbodyTemperatureAsRgb(3000.0))
    painted = light_over_floor("disk", **{"inputs:radius": 0.5,
                                          "inputs:color": Gf.Vec3f(*tint)})
    a = render(warm, (W, H), light_units="physical")
    b = render(painted, (W, H), light_units="physical")
    np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    assert a[CENTRE][0] > 2.0 * a[CENTRE][2]  # 3000 K is red


def test_distant_light_normalized_is_illuminance_and_angle_zero_unnormalized_is_dark(caplog):
    for angle in (0.0, 10.0, 60.0):
        stage = light_over_floor("distant", **{"inputs:angle": angle, "inputs:normalize": True})
        np.testing.assert_allclose(irradiance(stage, samples=256), L, rtol=2e-3)
    # Tilted 40° off the floor's normal: E = E⊥·cos 40°.
    stage = light_over_floor("distant", **{"inputs:angle": 0.0, "inputs:normalize": True})
    UsdGeom.Xformable(stage.GetPrimAtPath("/Light")).AddRotateXOp().Set(40.0)
    np.testing.assert_allclose(irradiance(stage), L * np.cos(np.radians(40.0)), rtol=1e-5)
    stage = light_over_floor("distant", **{"inputs:angle": 0.0})
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        assert not irradiance(stage).any()
    assert "angle 0 without normalize deliver no light: /Light" in caplog.text


def test_physical_headlight_shows_md_on_a_surface_facing_the_view():
    stage = floor_stage()
    image = render(stage, (W, H), light_units="physical")
    np.testing.assert_allclose(image[..., :3], 1.0, rtol=1e-6)


def test_specular_uses_the_same_irradiance_over_pi():
    # A distant delta light straight down on a floor with ms only, seen along the mirror
    # direction: (E/π)·ms·1.
    stage = new_stage()
    ortho_camera(stage)
    bind(quad(stage, "/Floor", half=6.0), phong_material(stage, "/Shiny", diffuse=(0, 0, 0),
                                                         specular=(0.5, 0.5, 0.5),
                                                         shininess=50.0))
    light = UsdLux.DistantLight.Define(stage, "/Sun")
    light.CreateAngleAttr(0.0)
    light.CreateNormalizeAttr(True)
    light.CreateIntensityAttr(3.0)
    image = render(stage, (W, H), light_units="physical")
    np.testing.assert_allclose(image[..., :3], 3.0 / np.pi * 0.5, rtol=1e-5)


# --- soft shadows -------------------------------------------------------------------------------

def strip_shadow_stage(shadow):
    """A distant cone (angle 20°) straight down, an opaque strip |x| < 0.4 at height 0.6."""
    stage = light_over_floor("distant", **{"inputs:angle": 20.0})
    if shadow:
        UsdLux.ShadowAPI.Apply(stage.GetPrimAtPath("/Light")).CreateShadowEnableAttr(True)
    strip = UsdGeom.Mesh.Define(stage, "/Strip")
    strip.CreatePointsAttr([(-0.4, -6, 0.6), (0.4, -6, 0.6), (0.4, 6, 0.6), (-0.4, 6, 0.6)])
    strip.CreateFaceVertexCountsAttr([4])
    strip.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    return stage


def strip_visible_fraction(x, half_width=0.4, height=0.6, half_angle=np.radians(10.0)):
    """The cone's cos-weighted fraction seen past the strip from floor point x (float64
    midpoint quadrature in θ and φ)."""
    theta = (np.arange(2000) + 0.5) / 2000 * half_angle
    phi = (np.arange(2000) + 0.5) / 2000 * 2 * np.pi
    t, p = np.meshgrid(theta, phi, indexing="ij")
    weight = np.cos(t) * np.sin(t)
    crossing = x + height * np.tan(t) * np.cos(p)  # where the ray meets the strip's plane
    return (weight * (np.abs(crossing) >= half_width)).sum() / weight.sum()


def test_soft_shadow_penumbra_matches_the_visible_fraction_of_the_cone():
    # Visibility is a step across the cone: stratified samples resolve it as N^-3/4, so 1024.
    lit = irradiance(strip_shadow_stage(False), samples=1024)
    shadowed = irradiance(strip_shadow_stage(True), samples=1024)
    e_facing = np.pi * L * np.sin(np.radians(10.0)) ** 2
    columns = np.abs(X[0]) > 0.45  # the strip hides |x| < 0.4 from the camera
    penumbra = 0.6 * np.tan(np.radians(10.0))
    for i in np.nonzero(columns)[0]:
        expected = e_facing * strip_visible_fraction(X[0, i])
        np.testing.assert_allclose(shadowed[:, i], expected, atol=0.01 * e_facing)
        if abs(X[0, i]) > 0.4 + penumbra:  # fully lit: the very same samples, unoccluded
            np.testing.assert_array_equal(shadowed[:, i], lit[:, i])
    partial = [i for i in np.nonzero(columns)[0] if abs(X[0, i]) < 0.4 + penumbra]
    assert partial and all(0.0 < shadowed[0, i] < lit[0, i] for i in partial)


def test_every_sample_of_a_shadowed_light_counts_in_the_ray_budget():
    stage = strip_shadow_stage(True)
    rays = W * H * (1 + 64)
    render(stage, (W, H), light_units="physical", light_samples=64, max_rays=rays)
    with pytest.raises(warpshade.SettingsError, match="64 shadow rays per camera ray"):
        render(stage, (W, H), light_units="physical", light_samples=64, max_rays=rays - 1)


# --- settings: flags, the stage's render settings, errors ----------------------------------------

def with_render_settings(stage, **attrs):
    settings = UsdRender.Settings.Define(stage, "/Render/Settings")
    types = {"warpshade:lightUnits": Sdf.ValueTypeNames.String,
             "warpshade:lightSamples": Sdf.ValueTypeNames.Int}
    for name, value in attrs.items():
        settings.GetPrim().CreateAttribute(name, types.get(name, Sdf.ValueTypeNames.Token),
                                           custom=True).Set(value)
    return stage


def test_stage_render_settings_choose_physical_units_and_flags_override_them():
    stage = with_render_settings(light_over_floor("disk", **{"inputs:radius": 0.5}),
                                 **{"warpshade:lightUnits": "physical",
                                    "warpshade:lightSamples": 64})
    from_stage = render(stage, (W, H))
    np.testing.assert_array_equal(from_stage, render(stage, (W, H), light_units="physical",
                                                     light_samples=64))
    assert not np.array_equal(from_stage, render(stage, (W, H), light_units="physical",
                                                 light_samples=16))
    # In classic units the DiskLight is a point light at its centre (Is = L, no falloff).
    np.testing.assert_array_equal(render(stage, (W, H), light_units="classic"),
                                  render(light_over_floor("sphere"), (W, H)))


def test_classic_is_the_default_and_unchanged_by_the_new_settings():
    stage = light_over_floor("sphere", **{"inputs:radius": 0.5})
    default = render(stage, (W, H))
    # Classic: Is·N·L, no falloff.
    np.testing.assert_allclose(default[..., 0], L * HEIGHT / np.sqrt(RHO2 + HEIGHT**2),
                               rtol=1e-5)
    np.testing.assert_array_equal(default, render(stage, (W, H), light_units="classic",
                                                  light_samples=64))
    np.testing.assert_array_equal(default, render(with_render_settings(
        stage, **{"warpshade:lightUnits": "classic"}), (W, H)))


@pytest.mark.parametrize("field,value,message", [
    ("light_units", "lux", "light_units: 'lux' is not one of classic, physical"),
    ("light_samples", 0, "light_samples: 0 is not a whole number from 1 to 4096"),
    ("light_samples", 4097, "light_samples: 4097 is not"),
    ("light_samples", 2.0, "light_samples: 2.0 is not"),
    ("light_samples", True, "light_samples: True is not"),
])
def test_bad_settings_name_the_setting(field, value, message):
    with pytest.raises(warpshade.SettingsError, match=message):
        warpshade.RenderSettings(**{field: value})


@pytest.mark.parametrize("attrs,message", [
    ({"warpshade:lightUnits": "photometric"},
     "/Render/Settings.warpshade:lightUnits: 'photometric' is not one of classic, physical"),
    ({"warpshade:lightSamples": 0},
     "/Render/Settings.warpshade:lightSamples: 0 is not a whole number from 1 to 4096"),
])
def test_bad_stage_settings_name_the_prim_and_attribute(attrs, message):
    stage = with_render_settings(light_over_floor("disk"), **attrs)
    with pytest.raises(warpshade.SceneError, match=message):
        render(stage, (W, H))


@pytest.mark.parametrize("kind,attrs,message", [
    ("sphere", {"inputs:radius": -0.5}, "/Light.inputs:radius: -0.5 is negative"),
    ("disk", {"inputs:radius": -1.0}, "/Light.inputs:radius: -1 is negative"),
    ("rect", {"inputs:width": -1.0}, "/Light.inputs:width: -1 is negative"),
    ("distant", {"inputs:angle": 400.0}, "/Light.inputs:angle: 400 is not below 360"),
    ("distant", {"inputs:angle": -2.0}, "/Light.inputs:angle: -2 is negative"),
])
def test_bad_light_attributes_name_the_prim_and_attribute(kind, attrs, message):
    stage = light_over_floor(kind, **attrs)
    with pytest.raises(warpshade.SceneError, match=message):
        render(stage, (W, H), light_units="physical")


def test_what_physical_units_do_not_model_is_warned_once_per_kind():
    stage = light_over_floor("disk", **{"inputs:radius": 0.5, "inputs:diffuse": 0.5})
    prim = stage.GetPrimAtPath("/Light")
    UsdLux.ShapingAPI.Apply(prim).CreateShapingIesFileAttr("profile.ies")
    UsdLux.LightAPI(prim).GetFiltersRel().AddTarget("/Filter")
    UsdLux.PortalLight.Define(stage, "/Portal")
    notes = usd.load_scene(stage, warpshade.RenderSettings(camera="/Cam",
                                                           light_units="physical")).notes
    assert set(notes) == {
        "light IES profiles (ShapingAPI ies:file) are ignored: /Light",
        "light diffuse and specular multipliers are ignored: /Light",
        "light filters are ignored: /Light",
        "light type PortalLight is not in the model, ignored: /Portal"}


def test_cli_flags_and_header(tmp_path, capsys):
    stage_path = str(tmp_path / "disk.usda")
    stage = light_over_floor("disk", **{"inputs:radius": 0.5})
    stage.GetRootLayer().Export(stage_path)
    out = tmp_path / "out.exr"
    args = ["render", stage_path, "-o", str(out), "--camera", "/Cam", "--res", f"{W}x{H}", "-q"]
    assert cli.main(args + ["--light-units", "physical", "--light-samples", "64"]) == 0
    header = read_exr_header(str(out))
    assert header["warpshade:lightUnits"] == "physical"
    assert header["warpshade:lightSamples"] == "64"
    np.testing.assert_allclose(np.pi * read_exr(str(out))[CENTRE][0],
                               disk_irradiance(0.5)[CENTRE], rtol=0.01)
    assert cli.main(args) == 0
    assert "warpshade:lightUnits" not in read_exr_header(str(out))
    capsys.readouterr()
    assert cli.main(args + ["--light-units", "physical", "--light-samples", "0"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["warpshade: error: --light-samples: 0 is not a whole number from 1 to 4096"]
    with pytest.raises(SystemExit) as exit_:
        cli.main(args + ["--light-units", "lux"])
    assert exit_.value.code == 2
    assert "--light-units: invalid choice: 'lux'" in capsys.readouterr().err


def test_physical_kernels_are_bounded_and_warmed():
    features = all_features()
    physical = [f for f in features if f.physical]
    traces = {f.trace for f in features if not f.physical}
    # Geometry × jitter × textures (on triangles): specular and shadows are runtime branches
    # in physical mode, so they make no variants.
    assert len(physical) == len(set(physical)) == 2 * (len(traces)
                                                      + sum(t.triangles for t in traces))
    assert all(f.shade.specular and f.shadows and not f.aovs for f in physical)
    stage = light_over_floor("disk")
    scene = usd.load_scene(stage, warpshade.RenderSettings(
        camera="/Cam", light_units="physical"))
    assert Renderer(scene).features(spp=1) in physical


def test_physical_units_with_aovs_compile_on_first_use_and_match_the_colour():
    stage = light_over_floor("disk", **{"inputs:radius": 0.5})
    result = warpshade.render_stage(stage, warpshade.RenderSettings(
        resolution=(W, H), camera="/Cam", light_units="physical", aovs=("albedo", "depth")))
    np.testing.assert_array_equal(result.image, render(stage, (W, H), light_units="physical"))
    np.testing.assert_allclose(result.aovs["albedo"], 1.0)
    np.testing.assert_allclose(result.aovs["depth"], 10.0, rtol=1e-6)


# --- the luxtest_usdlux scenes ------------------------------------------------------------------

luxtest = pytest.mark.skipif(not LUXTEST.exists(), reason=f"{LUXTEST} not present")
RES = (65, 65)  # odd: the centre pixel's ray goes through the floor's origin, under the lights


def luxtest_centre(name, frame, samples=256, **settings):
    result = warpshade.render_file(str(LUXTEST / f"{name}.usda"), warpshade.RenderSettings(
        resolution=RES, time=float(frame), light_units="physical", light_samples=samples,
        **settings))
    return result.image[RES[1] // 2, RES[0] // 2, :3].astype(np.float64)


@luxtest
@pytest.mark.parametrize("frame", range(6, 16))
def test_luxtest_sphere_light_centre_pixel(frame):
    # A sphere of intensity 5 one unit above the white floor: pixel = E/π = 5·R² (frames 6-10,
    # R = 0.1 … 0.5); normalized (11-15): 5/(4π) whatever R.
    radius = 0.1 * ((frame - 6) % 5 + 1)
    expected = 5.0 * radius**2 if frame <= 10 else 5.0 / (4.0 * np.pi)
    np.testing.assert_allclose(luxtest_centre("sphere", frame), expected, rtol=0.01)


def luxtest_polygon(name, frame):
    stage = Usd.Stage.Open(str(LUXTEST / f"{name}.usda"))
    prim = stage.GetPrimAtPath(f"/lights/{name}_light")
    m = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(frame))  # row-vector
    light = UsdLux.LightAPI(prim)
    radiance = light.GetIntensityAttr().Get(frame)
    if name == "rect":
        w, h = prim.GetAttribute("inputs:width").Get(frame), prim.GetAttribute(
            "inputs:height").Get(frame)
        local = [(-w / 2, -h / 2), (w / 2, -h / 2), (w / 2, h / 2), (-w / 2, h / 2)]
        area = w * h
    else:
        r = prim.GetAttribute("inputs:radius").Get(frame)
        angles = np.arange(2048) * 2 * np.pi / 2048
        local = list(zip(r * np.cos(angles), r * np.sin(angles)))
        area = np.pi * r * r
    if light.GetNormalizeAttr().Get(frame):
        radiance /= area
    vertices = [np.array([x, y, 0.0, 1.0]) @ m for x, y in local]
    return polygon_irradiance([v[:3] for v in vertices], np.zeros(3), np.array([0.0, 1.0, 0.0]),
                              radiance) / np.pi


@luxtest
@pytest.mark.parametrize("name", ["rect", "disk"])
@pytest.mark.parametrize("frame", [6, 8, 10, 11, 13, 15])
def test_luxtest_tilted_area_light_centre_pixel_matches_lamberts_formula(name, frame):
    np.testing.assert_allclose(luxtest_centre(name, frame), luxtest_polygon(name, frame),
                               rtol=0.01)


@luxtest
def test_luxtest_area_lights_grow_with_size_unless_normalized():
    for name in ("rect", "disk", "sphere"):
        grow = [luxtest_centre(name, f, samples=64)[0] for f in range(6, 11)]
        assert all(a < b for a, b in zip(grow, grow[1:])), (name, grow)
        if name == "sphere":
            continue  # normalized: exactly 5/(4π) (test_luxtest_sphere_light_centre_pixel)
        # Normalized, the same power spreads over a larger, tilted light: dimmer under it.
        same = [luxtest_centre(name, f, samples=64)[0] for f in range(11, 16)]
        assert all(a > b for a, b in zip(same, same[1:])), (name, same)


@luxtest
@pytest.mark.parametrize("frame", [6, 11, 13, 16, 20, 21, 25, 30])
def test_luxtest_distant_light_centre_pixel(frame):
    # Straight down. Frames 6-10: intensity 3720 over the sun's 0.53°; 11-20: intensity 0.3,
    # angle 0°, 20°, … 180°, not normalized (E⊥ = πL·sin²(angle/2)); 21-30 the same, normalized
    # (E⊥ = L).
    if frame <= 10:
        expected = 3720.0 * np.sin(np.radians(0.53 / 2)) ** 2
    elif frame <= 20:
        expected = 0.3 * np.sin(np.radians(20.0 * (frame - 11) / 2)) ** 2
    else:
        expected = 0.3 / np.pi
    centre = luxtest_centre("distant", frame)
    np.testing.assert_allclose(centre, expected, rtol=0.01, atol=1e-7)


def luxtest_roots():
    manifest = SCENES / "manifest.json"
    if not manifest.exists():
        return []
    return [root for entry in json.loads(manifest.read_text())
            if entry["name"] == "luxtest_usdlux" for root in entry["roots"]]


@luxtest
@pytest.mark.slow
@pytest.mark.parametrize("root", luxtest_roots())
def test_every_luxtest_root_renders_in_physical_units_with_soft_shadows(root, tmp_path):
    out = tmp_path / "frame.exr"
    code = cli.main(["render", str(SCENES / "luxtest_usdlux" / root), "-o", str(out),
                     "--res", "64x48", "--light-units", "physical", "--shadows", "-q"])
    assert code == 0
    image = read_exr(str(out))
    if root in ("usd/dome.usda", "usd/visibleRect.usda"):
        # Nothing to draw (lights only): an empty frame, as in classic units.
        assert not image.any()
        return
    assert np.isfinite(image).all() and image[..., 3].any()
    assert image[..., :3].max() > 0.01


# --- against the float64 reference ----------------------------------------------------------------

REF_W, REF_H = 48, 36


def physical_scene(seed, path, shadows):
    """A scenegen scene with its lights made physical: normalized sphere and distant lights of
    a few degrees, and a rect and a disk light aimed at the content (the rect casting shadows
    when `shadows`), intensities giving E ≈ 1 on the content."""
    random_scene(seed, path, shadows=shadows, width=REF_W, height=REF_H)
    rng = random.Random(seed)
    stage = Usd.Stage.Open(path)
    for prim in stage.Traverse():
        if prim.IsA(UsdLux.SphereLight):
            position = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(0)
                                .ExtractTranslation())
            light = UsdLux.LightAPI(prim)
            light.CreateNormalizeAttr(True)
            light.GetIntensityAttr().Set(float(4.0 * position @ position * rng.uniform(0.4, 0.8)))
        elif prim.IsA(UsdLux.DistantLight):
            UsdLux.LightAPI(prim).CreateNormalizeAttr(True)
            UsdLux.DistantLight(prim).GetAngleAttr().Set(rng.uniform(4.0, 30.0))
    for name, schema in (("Rect", UsdLux.RectLight), ("Disk", UsdLux.DiskLight)):
        heading = rng.uniform(0, 2 * np.pi)
        position = np.array([2.5 * np.cos(heading), rng.uniform(2.5, 3.5), 2.5 * np.sin(heading)])
        light = schema.Define(stage, f"/World/Lights/{name}")
        world = rotation_to(position - np.array([0.0, 0.5, 0.0]))  # local −Z at the content
        world[:3, 3] = position
        set_matrix(light.GetPrim(), world)
        if name == "Rect":
            light.CreateWidthAttr(rng.uniform(0.5, 1.5))
            light.CreateHeightAttr(rng.uniform(0.5, 1.5))
            light.CreateIntensityAttr(float(position @ position / 1.5))
            if shadows:
                UsdLux.ShadowAPI.Apply(light.GetPrim()).CreateShadowEnableAttr(True)
        else:
            light.CreateRadiusAttr(rng.uniform(0.3, 0.7))
            light.CreateNormalizeAttr(True)
            light.CreateIntensityAttr(float(position @ position))
    stage.Save()
    return path


@pytest.mark.slow
@pytest.mark.parametrize("shadows", [False, True], ids=["no-shadows", "shadows"])
@pytest.mark.parametrize("seed", range(3))
def test_random_physical_scene_matches_the_float64_reference(seed, shadows, tmp_path):
    path = physical_scene(seed, str(tmp_path / f"scene{seed}.usda"), shadows)
    image = warpshade.render_file(path, warpshade.RenderSettings(
        camera="/Camera", resolution=(REF_W, REF_H), light_units="physical",
        light_samples=256)).image.astype(np.float64)
    reference = render_reference(path, REF_W, REF_H, "/Camera", light_units="physical")
    np.testing.assert_array_equal(image[..., 3], reference[..., 3])
    lit = reference[..., :3]
    assert lit.max() > 0.3, "the lights should light the content"
    off = np.any(np.abs(image[..., :3] - lit) > 2e-3 + 1e-2 * np.abs(lit), axis=-1)
    # 256 light samples against a 32 × 32 midpoint rule: measured 0% of pixels off without
    # shadows; with shadows up to 3.6% (penumbrae: the reference's visibility is 8 × 8).
    allowed = 0.05 if shadows else 0.005
    assert off.mean() <= allowed, f"{off.mean():.2%} of pixels off (allowed {allowed:.0%})"


# --- the job service carries the light settings ---------------------------------------------------

def test_service_jobs_carry_light_units_and_reject_bad_values(tmp_path):
    import warnings

    with warnings.catch_warnings():  # starlette's notice about its httpx client
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient

    from service.api import create_app
    from service.settings import ServiceSettings
    from service.worker import Worker

    root = tmp_path / "scenes"
    root.mkdir()
    stage = light_over_floor("disk", **{"inputs:radius": 0.5})
    stage.GetRootLayer().Export(str(root / "disk.usda"))
    settings = ServiceSettings(data_dir=tmp_path / "data", scene_root=root)
    app = create_app(settings)
    try:
        http = TestClient(app, base_url="http://127.0.0.1")  # a loopback Host, as no-token mode requires
        job = {"scene": "disk.usda", "camera": "/Cam", "resolution": [W, H]}
        for bad, detail in (({"light_units": "lux"},
                             "light_units: Input should be 'classic' or 'physical'"),
                            ({"light_samples": 0},
                             "light_samples: Input should be greater than or equal to 1"),
                            ({"light_samples": 5000},
                             "light_samples: Input should be less than or equal to 4096")):
            answer = http.post("/v1/jobs", json={**job, **bad})
            assert (answer.status_code, answer.json()["detail"]) == (422, detail)
        created = http.post("/v1/jobs", json={**job, "light_units": "physical",
                                              "light_samples": 64})
        assert created.status_code == 201, created.text
        assert (created.json()["render"]["light_units"],
                created.json()["render"]["light_samples"]) == ("physical", 64)
        assert Worker(settings, app.state.store).run_one().state == "succeeded"
        output = http.get(f"/v1/jobs/{created.json()['id']}").json()["outputs"][0]["path"]
        assert read_exr_header(output)["warpshade:lightSamples"] == "64"
        np.testing.assert_allclose(np.pi * read_exr(output)[CENTRE][0],
                                   disk_irradiance(0.5)[CENTRE], rtol=0.01)
    finally:
        app.state.store.close()
