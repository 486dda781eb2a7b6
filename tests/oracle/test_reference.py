"""Tests of the reference renderer (tests/reference.py) against closed forms.

The reference is the oracle the renderer is held to, so it is checked here on its own, against
answers worked out by hand or in closed form from docs/contract.md. Scenes are built in memory
and images are tiny. Unless said otherwise, cameras sit on +Z looking down -Z, so ``V = +Z``.

Tolerances: the reference computes in float64 and the closed forms below are float64
expressions of the same quantities, so agreement is to rounding: ``rtol = 1e-12`` and
``atol = 1e-12`` (TIGHT) unless a test says why it needs more. USD stores colors, points,
normals and float inputs as float32, so closed forms use those values as stored (``_stored``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade

from reference import ReferenceSceneError, render_reference
import tessellation

TIGHT = {"rtol": 1e-12, "atol": 1e-12}
CAMERA = "/Camera"


# --- Scene building helpers ----------------------------------------------------------------------


def _stored(value) -> np.ndarray:
    """A value as USD keeps a float32 attribute (color3f, point3f, normal3f, float), in float64."""
    return np.asarray(value, dtype=np.float32).astype(np.float64)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _ortho_camera(stage, half_width, half_height, z=10.0, path=CAMERA):
    """Orthographic camera on +Z looking down -Z, seeing |x| < half_width, |y| < half_height."""
    camera = UsdGeom.Camera.Define(stage, path)
    camera.CreateProjectionAttr(UsdGeom.Tokens.orthographic)
    # USD orthographic apertures are in tenths of a scene unit: half width = aperture / 20.
    camera.CreateHorizontalApertureAttr(20.0 * half_width)
    camera.CreateVerticalApertureAttr(20.0 * half_height)
    camera.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, z))
    return camera


def _perspective_camera(stage, position=(0.0, 0.0, 5.0), h_aperture=20.0, v_aperture=20.0, focal=40.0, path=CAMERA):
    camera = UsdGeom.Camera.Define(stage, path)
    camera.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    camera.CreateHorizontalApertureAttr(h_aperture)
    camera.CreateVerticalApertureAttr(v_aperture)
    camera.CreateFocalLengthAttr(focal)
    camera.AddTranslateOp().Set(Gf.Vec3d(*position))
    return camera


def _phong(stage, path, ambient=None, diffuse=None, specular=None, shininess=None):
    """A WarpshadePhong material; inputs left None stay unauthored."""
    material = UsdShade.Material.Define(stage, path)
    shader = UsdShade.Shader.Define(stage, f"{path}/Phong")
    shader.CreateIdAttr("WarpshadePhong")
    for name, value in (("ambient", ambient), ("diffuse", diffuse), ("specular", specular)):
        if value is not None:
            shader.CreateInput(name, Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*value))
    if shininess is not None:
        shader.CreateInput("shininess", Sdf.ValueTypeNames.Float).Set(shininess)
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    return material, shader


def _preview(stage, path, **inputs):
    material = UsdShade.Material.Define(stage, path)
    shader = UsdShade.Shader.Define(stage, f"{path}/Preview")
    shader.CreateIdAttr("UsdPreviewSurface")
    types = {
        "diffuseColor": Sdf.ValueTypeNames.Color3f,
        "specularColor": Sdf.ValueTypeNames.Color3f,
        "roughness": Sdf.ValueTypeNames.Float,
        "metallic": Sdf.ValueTypeNames.Float,
        "useSpecularWorkflow": Sdf.ValueTypeNames.Int,
    }
    for name, value in inputs.items():
        value = Gf.Vec3f(*value) if types[name] == Sdf.ValueTypeNames.Color3f else value
        shader.CreateInput(name, types[name]).Set(value)
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    return material


def _bind(prim_or_schema, material):
    prim = prim_or_schema.GetPrim()
    UsdShade.MaterialBindingAPI.Apply(prim).Bind(material)


def _frame_with_z(z_axis) -> Gf.Matrix4d:
    """A rotation whose local +Z axis is ``z_axis`` (row-vector: row 2 of the matrix)."""
    z = _unit(z_axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = _unit(np.cross(helper, z))
    y = np.cross(z, x)
    rows = [list(x) + [0.0], list(y) + [0.0], list(z) + [0.0], [0.0, 0.0, 0.0, 1.0]]
    return Gf.Matrix4d(*[value for row in rows for value in row])


def _distant(stage, path, toward, color=(1.0, 1.0, 1.0), intensity=1.0, exposure=0.0, shadow=None):
    """Distant light with L = unit(toward); ``shadow`` None: no ShadowAPI, else its enable value."""
    light = UsdLux.DistantLight.Define(stage, path)
    light.AddTransformOp().Set(_frame_with_z(toward))
    light.CreateColorAttr(Gf.Vec3f(*color))
    light.CreateIntensityAttr(intensity)
    light.CreateExposureAttr(exposure)
    if shadow is not None:
        UsdLux.ShadowAPI.Apply(light.GetPrim()).CreateShadowEnableAttr(shadow)
    return light


def _point(stage, path, position, color=(1.0, 1.0, 1.0), intensity=1.0, shadow=None):
    light = UsdLux.SphereLight.Define(stage, path)
    light.AddTranslateOp().Set(Gf.Vec3d(*position))
    light.CreateColorAttr(Gf.Vec3f(*color))
    light.CreateIntensityAttr(intensity)
    if shadow is not None:
        UsdLux.ShadowAPI.Apply(light.GetPrim()).CreateShadowEnableAttr(shadow)
    return light


def _dome(stage, path, color=(1.0, 1.0, 1.0), intensity=1.0, exposure=0.0):
    light = UsdLux.DomeLight.Define(stage, path)
    light.CreateColorAttr(Gf.Vec3f(*color))
    light.CreateIntensityAttr(intensity)
    light.CreateExposureAttr(exposure)
    return light


def _mesh(stage, path, points, counts, indices, **attributes):
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr([Gf.Vec3f(*p) for p in points])
    mesh.CreateFaceVertexCountsAttr(counts)
    mesh.CreateFaceVertexIndicesAttr(indices)
    for name, value in attributes.items():
        mesh.GetPrim().GetAttribute(name).Set(value)
    return mesh


def _quad(stage, path, half=5.0, **attributes):
    """Square in z = 0, counter-clockwise seen from +Z (so it faces +Z when right-handed)."""
    points = [(-half, -half, 0.0), (half, -half, 0.0), (half, half, 0.0), (-half, half, 0.0)]
    return _mesh(stage, path, points, [4], [0, 1, 2, 3], **attributes)


def _ortho_pixel_positions(width, height, half_width, half_height):
    """World (X, Y) of each orthographic pixel-centre ray, shape (height, width), row 0 on top."""
    x = 2.0 * (np.arange(width) + 0.5) / width - 1.0
    y = 1.0 - 2.0 * (np.arange(height) + 0.5) / height
    return np.meshgrid(x * half_width, y * half_height)


def _lighting_sum(n, v, lights, ma, md, ms, mh, ia):
    """The contract's sum at unit normals n (..., 3) seen along v, for [(Is, L), ...], unshadowed."""
    color = np.asarray(ma) * np.asarray(ia) * np.ones(n.shape[:-1] + (3,))
    for radiance, l in lights:
        n_dot_l = np.einsum("...k,...k->...", n, l)
        r = 2.0 * n_dot_l[..., None] * n - l
        r_dot_v = np.maximum(0.0, np.einsum("...k,...k->...", r, v))
        diffuse = np.asarray(md) * radiance * np.maximum(0.0, n_dot_l)[..., None]
        specular = np.asarray(ms) * radiance * np.where(n_dot_l < 0, 0.0, r_dot_v**mh)[..., None]
        facing = np.einsum("...k,...k->...", n, v) >= 0
        color = color + np.where(facing[..., None], diffuse + specular, 0.0)
    return color


# --- Spheres, camera, the sum --------------------------------------------------------------------


def test_orthographic_sphere_matches_closed_form_everywhere():
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.5, 1.5)
    sphere = UsdGeom.Sphere.Define(stage, "/Sphere")
    ma, md, ms, mh = (0.1, 0.2, 0.3), (0.5, 0.4, 0.3), (0.2, 0.2, 0.2), 8.0
    material, _ = _phong(stage, "/Looks/Phong", ambient=ma, diffuse=md, specular=ms, shininess=mh)
    _bind(sphere, material)
    l = _unit((1.0, 1.0, 2.0))
    _distant(stage, "/Sun", l, color=(1.0, 0.5, 0.25), intensity=2.0, exposure=1.0)
    _dome(stage, "/Sky", intensity=0.5)

    image = render_reference(stage, 24, 24, CAMERA)

    x, y = _ortho_pixel_positions(24, 24, 1.5, 1.5)
    inside = x**2 + y**2 < 1.0
    n = np.stack([x, y, np.sqrt(np.maximum(0.0, 1.0 - x**2 - y**2))], axis=-1)
    radiance = np.array([1.0, 0.5, 0.25]) * 2.0 * 2.0**1.0  # color * intensity * 2^exposure
    view = np.array([0.0, 0.0, 1.0])
    expected = _lighting_sum(n, view, [(radiance, l)], _stored(ma), _stored(md), _stored(ms), mh, [0.5] * 3)
    expected[~inside] = 0.0
    np.testing.assert_allclose(image[..., :3], expected, **TIGHT)
    np.testing.assert_array_equal(image[..., 3], inside.astype(float))


def test_perspective_centre_pixel_hand_computed():
    # Centre pixel of an odd-sized image looks straight down -Z and hits the unit sphere at
    # (0, 0, 1): N = V = +Z. The light is 60 degrees off N: N.L = 0.5 and R.V = 0.5.
    # I = md*Is*0.5 + ms*Is*0.5^3 = 0.5*2*0.5 + 0.25*2*0.125 = 0.5625.
    stage = Usd.Stage.CreateInMemory()
    _perspective_camera(stage)
    sphere = UsdGeom.Sphere.Define(stage, "/Sphere")
    material, _ = _phong(stage, "/Looks/Phong", diffuse=(0.5,) * 3, specular=(0.25,) * 3, shininess=3.0)
    _bind(sphere, material)
    _distant(stage, "/Sun", (math.sin(math.radians(60)), 0.0, math.cos(math.radians(60))), intensity=2.0)

    image = render_reference(stage, 15, 15, CAMERA)

    np.testing.assert_allclose(image[7, 7], [0.5625, 0.5625, 0.5625, 1.0], **TIGHT)


def test_perspective_rays_on_plane_lit_by_point_light_without_falloff():
    # A plane z = 0 seen by a perspective camera at height 4: pixel (i, j) sees
    # P = 4 * (x*hAp/2/f, y*vAp/2/f, 0). The apertures' aspect (24:14) differs from the image's
    # (9:7) on purpose: expandAperture (UsdRender's fallback) grows the vertical aperture to
    # 24 * 7/9, so the image shows more of the plane than the authored 14.
    stage = Usd.Stage.CreateInMemory()
    h_ap, v_ap, focal, height_above = 24.0, 14.0, 10.0, 4.0
    _perspective_camera(stage, (0.0, 0.0, height_above), h_ap, v_ap, focal)
    plane = _quad(stage, "/Plane", half=20.0)
    material, _ = _phong(stage, "/Looks/Phong", diffuse=(0.5, 0.25, 1.0))
    _bind(plane, material)
    light_position = np.array([1.0, -0.5, 2.0])
    _point(stage, "/Bulb", light_position, intensity=3.0)

    image = render_reference(stage, 9, 7, CAMERA)

    x = 2.0 * (np.arange(9) + 0.5) / 9 - 1.0
    y = 1.0 - 2.0 * (np.arange(7) + 0.5) / 7
    v_ap = h_ap * 7 / 9
    px, py = np.meshgrid(x * h_ap / 2 / focal * height_above, y * v_ap / 2 / focal * height_above)
    p = np.stack([px, py, np.zeros_like(px)], axis=-1)
    l = light_position - p
    n_dot_l = l[..., 2] / np.linalg.norm(l, axis=-1)
    expected = np.array([0.5, 0.25, 1.0]) * 3.0 * n_dot_l[..., None]
    np.testing.assert_allclose(image[..., :3], expected, **TIGHT)
    np.testing.assert_array_equal(image[..., 3], 1.0)


@pytest.mark.parametrize("light_height", [0.5, 3.0, 300.0])
def test_point_light_delivers_same_intensity_at_any_distance(light_height):
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.0, 1.0, z=1000.0)
    _quad(stage, "/Plane")
    _point(stage, "/Bulb", (0.0, 0.0, light_height), intensity=2.0)
    image = render_reference(stage, 2, 2, CAMERA)
    # Every pixel sees (+-0.5, +-0.5, 0): N.L = h / sqrt(0.5 + h^2); md = 0.18 grey default.
    n_dot_l = light_height / math.sqrt(0.5 + light_height**2)
    np.testing.assert_allclose(image[..., :3], 0.18 * 2.0 * n_dot_l, **TIGHT)


def test_tilted_quad_lit_at_known_angle():
    # The quad is rotated 40 degrees about X; the light shines straight down: N.L = cos 40.
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.0, 1.0)
    plane = _quad(stage, "/Plane", half=3.0)
    plane.AddRotateXOp().Set(40.0)
    material, _ = _phong(stage, "/Looks/Phong", diffuse=(0.6, 0.6, 0.6))
    _bind(plane, material)
    _distant(stage, "/Sun", (0.0, 0.0, 1.0), intensity=1.5)
    image = render_reference(stage, 8, 6, CAMERA)
    np.testing.assert_allclose(image[..., :3], _stored(0.6) * 1.5 * math.cos(math.radians(40.0)), **TIGHT)
    np.testing.assert_array_equal(image[..., 3], 1.0)


def test_camera_transform_moves_and_turns_the_view():
    # Camera at (5, 0, 0) turned 90 degrees about Y looks down -X: the centre pixel hits the
    # unit sphere at (1, 0, 0) with N = +X; a light along +X gives md*Is exactly.
    stage = Usd.Stage.CreateInMemory()
    camera = UsdGeom.Camera.Define(stage, CAMERA)
    camera.CreateFocalLengthAttr(40.0)
    camera.AddTranslateOp().Set(Gf.Vec3d(5.0, 0.0, 0.0))
    camera.AddRotateYOp().Set(90.0)
    UsdGeom.Sphere.Define(stage, "/Sphere")
    _distant(stage, "/Sun", (1.0, 0.0, 0.0), intensity=2.0)
    _distant(stage, "/Behind", (-1.0, 0.0, 0.0), intensity=7.0)  # N.L = -1: contributes 0
    image = render_reference(stage, 5, 5, CAMERA)
    np.testing.assert_allclose(image[2, 2], [0.36, 0.36, 0.36, 1.0], **TIGHT)


def test_row_zero_is_the_top_of_the_image():
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 2.0, 2.0)
    sphere = UsdGeom.Sphere.Define(stage, "/High")
    sphere.CreateRadiusAttr(0.5)
    sphere.AddTranslateOp().Set(Gf.Vec3d(1.0, 1.0, 0.0))  # up and to the right
    alpha = render_reference(stage, 8, 8, CAMERA)[..., 3]
    x, y = _ortho_pixel_positions(8, 8, 2.0, 2.0)
    expected = ((x - 1.0) ** 2 + (y - 1.0) ** 2 < 0.25).astype(float)
    np.testing.assert_array_equal(alpha, expected)
    assert expected[:4, 4:].sum() == expected.sum() > 0  # all of it in the top-right quadrant


def test_miss_is_transparent_black():
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.0, 1.0)
    _dome(stage, "/Sky", intensity=3.0)
    np.testing.assert_array_equal(render_reference(stage, 4, 3, CAMERA), np.zeros((3, 4, 4)))


# --- Lights ------------------------------------------------------------------------------------


def test_dome_ambient_sums_visible_domes_with_exposure():
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.5, 1.5)
    sphere = UsdGeom.Sphere.Define(stage, "/Sphere")
    material, _ = _phong(stage, "/Looks/Phong", ambient=(0.2, 0.4, 0.6), diffuse=(0.0, 0.0, 0.0))
    _bind(sphere, material)
    _dome(stage, "/SkyA", color=(1.0, 0.5, 0.25), intensity=2.0, exposure=1.0)
    _dome(stage, "/SkyB", color=(0.5, 0.5, 0.5), intensity=1.0, exposure=-1.0)
    _dome(stage, "/Hidden", intensity=100.0).MakeInvisible()

    image = render_reference(stage, 8, 8, CAMERA)

    ia = np.array([1.0, 0.5, 0.25]) * 4.0 + np.array([0.5, 0.5, 0.5]) * 0.5
    x, y = _ortho_pixel_positions(8, 8, 1.5, 1.5)
    inside = x**2 + y**2 < 1.0
    expected = np.where(inside[..., None], _stored([0.2, 0.4, 0.6]) * ia, 0.0)
    np.testing.assert_allclose(image[..., :3], expected, **TIGHT)


def test_sum_over_lights_equals_sum_of_single_light_renders():
    def scene(keep):
        stage = Usd.Stage.CreateInMemory()
        _perspective_camera(stage, (0.0, -1.0, 6.0))
        sphere = UsdGeom.Sphere.Define(stage, "/Sphere")
        sphere.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, 1.0))
        material, _ = _phong(stage, "/Looks/Phong", (0.1, 0.2, 0.3), (0.5, 0.4, 0.3), (0.3, 0.3, 0.3), 12.0)
        _bind(sphere, material)
        _bind(_quad(stage, "/Floor"), material)
        lights = {
            "sun": _distant(stage, "/Sun", (1.0, -1.0, 2.0), color=(1.0, 0.9, 0.8), intensity=1.2, shadow=True),
            "bulb": _point(stage, "/Bulb", (-2.0, 1.0, 3.0), color=(0.3, 0.6, 0.9), intensity=2.0, shadow=True),
            "sky": _dome(stage, "/Sky", color=(0.2, 0.3, 0.4)),
        }
        for name, light in lights.items():
            if name not in keep:
                light.MakeInvisible()
        return stage

    everything = render_reference(scene({"sun", "bulb", "sky"}), 20, 16, CAMERA)
    singles = [render_reference(scene({name}), 20, 16, CAMERA) for name in ("sun", "bulb", "sky")]
    np.testing.assert_allclose(everything[..., :3], sum(s[..., :3] for s in singles), **TIGHT)
    assert all(np.any(s[..., :3] > 0) for s in singles)


def test_unsupported_light_warns_and_adds_nothing():
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.0, 1.0)
    _quad(stage, "/Plane")
    rect = UsdLux.PortalLight.Define(stage, "/Panel")
    rect.CreateIntensityAttr(10.0)
    rect.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, 2.0))
    with pytest.warns(UserWarning, match="/Panel"):
        image = render_reference(stage, 2, 2, CAMERA)
    np.testing.assert_array_equal(image[..., :3], 0.0)
    np.testing.assert_array_equal(image[..., 3], 1.0)


# --- Shadows -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("shadow_api", "shadows_all", "shadowed"),
    [
        (True, False, True),  # ShadowAPI applied and enabled
        (None, False, False),  # opt-in: no ShadowAPI, no shadow
        (None, True, True),  # --shadows: every light
        (False, False, False),  # ShadowAPI applied but disabled
    ],
)
def test_sphere_shadow_on_plane(shadow_api, shadows_all, shadowed):
    # Sphere radius 0.5 at (0, 0, 1) over the plane z = 0, light along (1, 0, 1)/sqrt2. A plane
    # point P is in shadow when the line P + s L passes within 0.5 of the sphere's centre.
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 2.0, 1.0)
    sphere = UsdGeom.Sphere.Define(stage, "/Sphere")
    sphere.CreateRadiusAttr(0.5)
    sphere.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, 1.0))
    material, _ = _phong(stage, "/Looks/Phong", ambient=(0.3, 0.3, 0.3), diffuse=(0.5, 0.5, 0.5))
    _bind(sphere, material)
    _bind(_quad(stage, "/Plane", half=3.0), material)
    l = _unit((1.0, 0.0, 1.0))
    _distant(stage, "/Sun", l, intensity=2.0, shadow=shadow_api)
    _dome(stage, "/Sky", intensity=0.5)

    image = render_reference(stage, 32, 16, CAMERA, shadows_all=shadows_all)

    x, y = _ortho_pixel_positions(32, 16, 2.0, 1.0)
    sees_plane = x**2 + y**2 >= 0.25
    to_centre = np.stack([-x, -y, np.ones_like(x)], axis=-1)
    along = np.einsum("...k,k->...", to_centre, l)
    miss_distance = np.linalg.norm(to_centre - along[..., None] * l, axis=-1)
    in_shadow = (miss_distance < 0.5) & sees_plane
    assert in_shadow.sum() >= 10  # the scene really has a shadow on the visible plane
    ambient = _stored(0.3) * 0.5
    lit = ambient + 0.5 * 2.0 * l[2]
    expected = np.where(in_shadow & shadowed, ambient, lit)
    np.testing.assert_allclose(image[..., 0][sees_plane], expected[sees_plane], **TIGHT)


@pytest.mark.parametrize(("light_height", "lit"), [(2.0, True), (4.0, False)])
def test_point_light_shadow_ray_ends_at_the_light(light_height, lit):
    # Floor z = 0, ceiling z = 3 (above the camera origin at z = 2.5, so camera rays never meet
    # it). A point light below the ceiling lights the floor; above the ceiling it is blocked.
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.0, 1.0, z=2.5)
    _quad(stage, "/Floor", half=4.0)
    ceiling = _quad(stage, "/Ceiling", half=50.0)
    ceiling.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, 3.0))
    _point(stage, "/Bulb", (0.0, 0.0, light_height), intensity=1.0, shadow=True)

    image = render_reference(stage, 4, 4, CAMERA)

    x, y = _ortho_pixel_positions(4, 4, 1.0, 1.0)
    n_dot_l = light_height / np.sqrt(x**2 + y**2 + light_height**2)
    expected = 0.18 * n_dot_l if lit else np.zeros_like(x)
    np.testing.assert_allclose(image[..., 0], expected, **TIGHT)


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (1000.0, -2000.0, 500.0)])
def test_shadowed_convex_sphere_does_not_shadow_itself(offset):
    # Near the origin and far from it (where the 1e-5*|P| part of the offset matters), shadow
    # rays from the lit side of a lone sphere must escape it: the image equals the unshadowed one.
    def scene(shadow):
        stage = Usd.Stage.CreateInMemory()
        camera = _ortho_camera(stage, 1.2, 1.2)
        camera.GetPrim().GetAttribute("xformOp:translate").Set(Gf.Vec3d(*offset) + Gf.Vec3d(0, 0, 10))
        sphere = UsdGeom.Sphere.Define(stage, "/Sphere")
        sphere.AddTranslateOp().Set(Gf.Vec3d(*offset))
        _distant(stage, "/Sun", (0.3, 0.5, 1.0), shadow=shadow)
        return stage

    with_shadows = render_reference(scene(True), 16, 16, CAMERA)
    without = render_reference(scene(None), 16, 16, CAMERA)
    np.testing.assert_array_equal(with_shadows, without)
    # And against the closed form of a lit sphere (unshadowed): 0.18 * max(0, N.L).
    x, y = _ortho_pixel_positions(16, 16, 1.2, 1.2)
    inside = x**2 + y**2 < 1.0
    n = np.stack([x, y, np.sqrt(np.maximum(0.0, 1.0 - x**2 - y**2))], axis=-1)
    expected = np.where(inside, 0.18 * np.maximum(0.0, n @ _unit((0.3, 0.5, 1.0))), 0.0)
    # Far from the origin the hit points carry ~1e-13 absolute rounding from |P| ~ 2000.
    np.testing.assert_allclose(without[..., 0], expected, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("shift", [0.0, 2000.0])
@pytest.mark.parametrize("height_over_offset", [0.9, 1.1])
def test_shadow_offset_is_scene_and_position_scaled(shift, height_over_offset):
    # Floor z = 0 (|x|, |y| < 50) and a thin "film" quad over x in [0, 1] at height h just below or
    # just above the contract's offset 1e-4 * diagonal + 1e-5 * max|P|. Floor points at x0 < 0 near
    # the film's edge send shadow rays along L = (1, 0, 1)/sqrt2 from height `offset`: a film
    # below that height cannot block them; one above it blocks those that cross z = h at x >= 0,
    # i.e. x0 + (h - offset) >= 0. |P| is measured from the camera (the contract): shifting the
    # scene by 2000 in x moves the camera too, and raising the camera by 2000 adds 0.02.
    stage = Usd.Stage.CreateInMemory()
    world = UsdGeom.Xform.Define(stage, "/World")
    world.AddTranslateOp().Set(Gf.Vec3d(shift, 0.0, 0.0))
    camera_z = 10.0 + shift
    camera = _ortho_camera(stage, 0.004, 0.001, z=camera_z, path="/World/Camera")
    half = 50.0
    diagonal_estimate = math.sqrt(2.0) * 2.0 * half
    offset_estimate = 1e-4 * diagonal_estimate + 1e-5 * camera_z
    h = float(_stored(height_over_offset * offset_estimate))
    _quad(stage, "/World/Floor", half=half)
    _mesh(stage, "/World/Film", [(0, -1, h), (1, -1, h), (1, 1, h), (0, 1, h)], [4], [0, 1, 2, 3])
    l = _unit((1.0, 0.0, 1.0))
    _distant(stage, "/Sun", l, shadow=True)

    image = render_reference(stage, 8, 2, "/World/Camera")

    x, _y = _ortho_pixel_positions(8, 2, 0.004, 0.001)
    floor = x < 0
    diagonal = math.sqrt((2 * half) ** 2 + (2 * half) ** 2 + h**2)
    offset = 1e-4 * diagonal + 1e-5 * camera_z  # |P.z − C.z| is the largest coordinate
    blocked = (h > offset) & (x + (h - offset) >= 0)
    assert blocked[floor].any() == (height_over_offset > 1.0)
    assert not blocked[floor].all()
    expected = np.where(blocked, 0.0, 0.18 * l[2])
    np.testing.assert_allclose(image[..., 0][floor], expected[floor], **TIGHT)


def test_shadow_ray_leaves_on_the_side_of_the_light():
    # Authored normals lean far over (N = normalize(1, 0, 0.1)) on a quad whose Ng is +Z. A light
    # just below the horizon (L = normalize(1, 0, -0.05)) has N.L > 0 but Ng.L < 0: its shadow ray
    # must start below the quad, and then nothing blocks it.
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.0, 1.0)
    plane = _quad(stage, "/Plane", half=2.0, subdivisionScheme="none")
    primvar = UsdGeom.PrimvarsAPI(plane).CreatePrimvar("normals", Sdf.ValueTypeNames.Normal3fArray, "constant")
    primvar.Set([Gf.Vec3f(1.0, 0.0, 0.1)])
    l = _unit((1.0, 0.0, -0.05))
    _distant(stage, "/Sun", l, shadow=True)
    image = render_reference(stage, 4, 4, CAMERA)
    n = _unit(_stored((1.0, 0.0, 0.1)))
    np.testing.assert_allclose(image[..., 0], 0.18 * (n @ l), **TIGHT)


def test_closest_hit_across_triangles_spheres_and_cubes():
    # Front to back: a quad at z = 2 over x < 0 (red), a sphere at the origin (green), a cube
    # behind it at z = -3 (blue). Each pixel shows the nearest; shading is ambient only.
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 2.0, 1.0)
    cube = UsdGeom.Cube.Define(stage, "/Back")
    cube.CreateSizeAttr(4.0)
    cube.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, -3.0))
    sphere = UsdGeom.Sphere.Define(stage, "/Ball")
    front = _mesh(stage, "/Front", [(-3, -2, 2), (0, -2, 2), (0, 2, 2), (-3, 2, 2)], [4], [0, 1, 2, 3])
    for prim, (name, color) in zip((front, sphere, cube), (("R", (1, 0, 0)), ("G", (0, 1, 0)), ("B", (0, 0, 1)))):
        material, _ = _phong(stage, f"/{name}", ambient=color, diffuse=(0.0, 0.0, 0.0))
        _bind(prim, material)
    _dome(stage, "/Sky")

    image = render_reference(stage, 16, 8, CAMERA)

    x, y = _ortho_pixel_positions(16, 8, 2.0, 1.0)
    expected = np.zeros((8, 16, 3))
    expected[..., 2] = 1.0  # the cube covers the whole frame
    on_ball = x**2 + y**2 < 1.0
    expected[on_ball] = (0.0, 1.0, 0.0)
    expected[x < 0] = (1.0, 0.0, 0.0)
    assert on_ball[x > 0].any()
    np.testing.assert_allclose(image[..., :3], expected, **TIGHT)


# --- Sides and orientation ---------------------------------------------------------------------


@pytest.mark.parametrize(("double_sided", "diffuse_term"), [(False, 0.0), (True, 0.5 * 2.0)])
def test_quad_seen_from_behind(double_sided, diffuse_term):
    # The quad faces +Z; the camera looks at it from -Z, lit from the camera side (L = -Z).
    # Single-sided: V.N < 0, ambient only. doubleSided: N flips to -Z and N.L = 1.
    stage = Usd.Stage.CreateInMemory()
    camera = _ortho_camera(stage, 1.0, 1.0, z=-10.0)
    camera.AddRotateYOp().Set(180.0)  # now looking down +Z
    plane = _quad(stage, "/Plane", doubleSided=double_sided)
    material, _ = _phong(stage, "/Looks/Phong", ambient=(0.4, 0.4, 0.4), diffuse=(0.5, 0.5, 0.5),
                         specular=(0.25, 0.25, 0.25), shininess=0.0)
    _bind(plane, material)
    _distant(stage, "/Sun", (0.0, 0.0, -1.0), intensity=2.0)
    # A light on the quad's front side: single-sided, N.L = 1 but V.N < 0, so it adds nothing;
    # doubleSided, the flipped N has N.L = -1, so it adds nothing either.
    _distant(stage, "/FrontSun", (0.0, 0.0, 1.0), intensity=100.0)
    _dome(stage, "/Sky", intensity=0.5)

    image = render_reference(stage, 4, 4, CAMERA)

    specular_term = 0.25 * 2.0 * 1.0 if double_sided else 0.0  # R.V = 1 when it is shaded
    np.testing.assert_allclose(image[..., :3], _stored(0.4) * 0.5 + diffuse_term + specular_term, **TIGHT)
    np.testing.assert_array_equal(image[..., 3], 1.0)


@pytest.mark.parametrize(("orientation", "front_lit"), [("rightHanded", True), ("leftHanded", False)])
def test_left_handed_orientation_flips_the_front(orientation, front_lit):
    # Counter-clockwise seen from +Z: rightHanded faces the camera, leftHanded faces away
    # (single-sided, so only ambient remains; with flat normals N = Ng).
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.0, 1.0)
    plane = _quad(stage, "/Plane", orientation=orientation, subdivisionScheme="none")
    material, _ = _phong(stage, "/Looks/Phong", ambient=(0.1, 0.1, 0.1), diffuse=(0.5, 0.5, 0.5))
    _bind(plane, material)
    _distant(stage, "/Sun", (0.0, 0.0, 1.0))
    _dome(stage, "/Sky")
    image = render_reference(stage, 4, 4, CAMERA)
    np.testing.assert_allclose(image[..., 0], _stored(0.1) + (0.5 if front_lit else 0.0), **TIGHT)


@pytest.mark.parametrize("orientation", ["rightHanded", "leftHanded"])
def test_smooth_normals_follow_the_orientation(orientation):
    # Default catmullClark without authored normals: a flat cage gives smooth normals equal to
    # the front-facing face normal, so leftHanded again leaves ambient only.
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.0, 1.0)
    _quad(stage, "/Plane", orientation=orientation)
    _distant(stage, "/Sun", (0.0, 0.0, 1.0))
    image = render_reference(stage, 4, 4, CAMERA)
    np.testing.assert_allclose(image[..., 0], 0.18 if orientation == "rightHanded" else 0.0, **TIGHT)


def test_doubleSided_sphere_seen_from_inside():
    # Camera at the centre of a radius-3 sphere: every ray hits the back of the surface. Single
    # sided gives 0 with no ambient; doubleSided flips N inward to face the camera (N = V).
    for double_sided, expected in ((False, 0.0), (True, 0.18)):
        stage = Usd.Stage.CreateInMemory()
        _perspective_camera(stage, (0.0, 0.0, 0.0))
        sphere = UsdGeom.Sphere.Define(stage, "/Room")
        sphere.CreateRadiusAttr(3.0)
        sphere.CreateDoubleSidedAttr(double_sided)
        _distant(stage, "/Sun", (0.0, 0.0, 1.0))  # toward the camera from the far wall
        image = render_reference(stage, 5, 5, CAMERA)
        np.testing.assert_allclose(image[2, 2], [expected, expected, expected, 1.0], **TIGHT)


# --- Transforms and normals ----------------------------------------------------------------------


def test_non_uniformly_scaled_sphere_uses_inverse_transpose_normals():
    # A unit sphere scaled (2, 1, 0.5) is the ellipsoid x^2/4 + y^2 + z^2/0.25 = 1; its normal is
    # the gradient (x/4, y, 4z). Orthographic rays along -Z meet it at z = 0.5 sqrt(1 - x^2/4 - y^2).
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 2.5, 1.25)
    sphere = UsdGeom.Sphere.Define(stage, "/Egg")
    sphere.AddScaleOp().Set(Gf.Vec3f(2.0, 1.0, 0.5))
    l = _unit((1.0, 1.0, 1.0))
    _distant(stage, "/Sun", l)

    image = render_reference(stage, 32, 16, CAMERA)

    x, y = _ortho_pixel_positions(32, 16, 2.5, 1.25)
    inside = x**2 / 4.0 + y**2 < 1.0
    z = 0.5 * np.sqrt(np.maximum(0.0, 1.0 - x**2 / 4.0 - y**2))
    n = np.stack([x / 4.0, y, 4.0 * z], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    expected = np.where(inside, 0.18 * np.maximum(0.0, n @ l), 0.0)
    np.testing.assert_allclose(image[..., 0], expected, **TIGHT)
    np.testing.assert_array_equal(image[..., 3], inside.astype(float))


def test_rotated_cube_faces():
    # Cube size 2 turned 45 degrees about Y: seen from +Z its +Z face (normal (1, 0, 1)/sqrt2)
    # fills x > 0 and its -X face (normal (-1, 0, 1)/sqrt2) fills x < 0, out to |x| = sqrt2.
    # With L = (1, 0, 1)/sqrt2 the first has N.L = 1, the second N.L = 0.
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.6, 1.2)
    cube = UsdGeom.Cube.Define(stage, "/Box")
    cube.CreateSizeAttr(2.0)
    cube.AddRotateYOp().Set(45.0)
    material, _ = _phong(stage, "/Looks/Phong", ambient=(1.0, 1.0, 1.0), diffuse=(0.5, 0.5, 0.5))
    _bind(cube, material)
    _distant(stage, "/Sun", (1.0, 0.0, 1.0), intensity=2.0)
    _dome(stage, "/Sky", intensity=0.25)

    image = render_reference(stage, 16, 12, CAMERA)

    x, y = _ortho_pixel_positions(16, 12, 1.6, 1.2)
    inside = (np.abs(x) < math.sqrt(2.0)) & (np.abs(y) < 1.0)
    expected = np.where(inside, 0.25 + np.where(x > 0, 0.5 * 2.0, 0.0), 0.0)
    # The -X face's N.L is 0 only up to the rounding of cos 45 vs sin 45 (~1e-16).
    np.testing.assert_allclose(image[..., 0], expected, rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(image[..., 3], inside.astype(float))


@pytest.mark.parametrize("interpolation", ["vertex", "varying", "faceVarying"])
@pytest.mark.parametrize("attribute", ["primvars:normals", "normals"])
def test_authored_normals_interpolate_barycentrically(interpolation, attribute):
    # One triangle in z = 0 with unnormalised corner normals; each is normalised first (the
    # contract), then N = normalize(sum b_k n_k), and with
    # L = +Z, md = 0.18, the pixel is 0.18 * N.z. The faceVarying case lists the face's vertices
    # rotated, so face-vertex order and point order differ.
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.0, 1.0)
    corners = _stored([(-0.9, -0.8, 0.0), (0.95, -0.7, 0.0), (0.1, 0.9, 0.0)])
    corner_normals = _stored([(0.4, 0.1, 1.0), (-0.2, 0.5, 2.0), (0.1, -0.6, 0.7)])
    if interpolation == "faceVarying":
        mesh = _mesh(stage, "/Tri", corners, [3], [1, 2, 0], subdivisionScheme="none")
        authored = corner_normals[[1, 2, 0]]
    else:
        mesh = _mesh(stage, "/Tri", corners, [3], [0, 1, 2], subdivisionScheme="none")
        authored = corner_normals
    values = [Gf.Vec3f(*n) for n in authored]
    if attribute == "primvars:normals":
        primvar = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("normals", Sdf.ValueTypeNames.Normal3fArray, interpolation)
        primvar.Set(values)
        # primvars:normals wins over normals: author misleading plain normals as well.
        mesh.CreateNormalsAttr([Gf.Vec3f(1.0, 0.0, 0.0)] * 3)
        mesh.SetNormalsInterpolation(interpolation)
    else:
        mesh.CreateNormalsAttr(values)
        mesh.SetNormalsInterpolation(interpolation)
    _distant(stage, "/Sun", (0.0, 0.0, 1.0))

    image = render_reference(stage, 16, 16, CAMERA)

    # Barycentrics of every pixel's hit point (x, y, 0).
    x, y = _ortho_pixel_positions(16, 16, 1.0, 1.0)
    a, b, c = corners[:, :2]
    basis = np.array([b - a, c - a]).T
    uv = np.linalg.solve(basis, np.stack([x - a[0], y - a[1]], axis=-1)[..., None])[..., 0]
    weights = np.stack([1.0 - uv[..., 0] - uv[..., 1], uv[..., 0], uv[..., 1]], axis=-1)
    inside = np.all(weights > 0, axis=-1)
    assert 30 < inside.sum() < 256
    unit_corners = corner_normals / np.linalg.norm(corner_normals, axis=-1, keepdims=True)
    n = weights @ unit_corners
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    expected = np.where(inside, 0.18 * n[..., 2], 0.0)
    np.testing.assert_allclose(image[..., 0], expected, **TIGHT)
    np.testing.assert_array_equal(image[..., 3], inside.astype(float))


@pytest.mark.parametrize("interpolation", ["uniform", "constant"])
def test_per_face_and_constant_normals_use_inverse_transpose(interpolation):
    # Object normal (1, 0, 1) under scale (2, 1, 4) becomes (1/2, 0, 1/4) in world space.
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.0, 1.0)
    mesh = _quad(stage, "/Plane", half=1.0, subdivisionScheme="none")
    mesh.AddScaleOp().Set(Gf.Vec3f(2.0, 1.0, 4.0))
    primvar = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("normals", Sdf.ValueTypeNames.Normal3fArray, interpolation)
    primvar.Set([Gf.Vec3f(1.0, 0.0, 1.0)])
    _distant(stage, "/Sun", (0.0, 0.0, 1.0))
    image = render_reference(stage, 4, 4, CAMERA)
    np.testing.assert_allclose(image[..., 0], 0.18 * 0.25 / math.hypot(0.5, 0.25), **TIGHT)


def test_indexed_normals_primvar_is_flattened():
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.0, 1.0)
    mesh = _quad(stage, "/Plane", half=2.0, subdivisionScheme="none")
    primvar = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("normals", Sdf.ValueTypeNames.Normal3fArray, "vertex")
    primvar.Set([Gf.Vec3f(1.0, 0.0, 0.0), Gf.Vec3f(0.0, 1.0, 1.0)])
    primvar.SetIndices([1, 1, 1, 1])
    _distant(stage, "/Sun", (0.0, 0.0, 1.0))
    image = render_reference(stage, 4, 4, CAMERA)
    np.testing.assert_allclose(image[..., 0], 0.18 / math.sqrt(2.0), **TIGHT)


def _fold(stage, scheme):
    """Two quads sharing the edge x = 0: flat for x in [-1, 0], rising at 45 degrees for x in [0, 1]."""
    points = [(-1, -1, 0), (0, -1, 0), (0, 1, 0), (-1, 1, 0), (1, -1, 1), (1, 1, 1)]
    return _mesh(stage, "/Fold", points, [4, 4], [0, 1, 2, 3, 1, 4, 5, 2], subdivisionScheme=scheme)


@pytest.mark.parametrize("scheme", ["catmullClark", "loop"])
def test_smooth_cage_normals_are_area_weighted(scheme):
    # Face normals (0, 0, 1) with area 2 and (-1, 0, 1)/sqrt2 with area 2*sqrt2: the shared edge's
    # points get normalize((0, 0, 2) + (-2, 0, 2)) = (-1, 0, 2)/sqrt5. The middle column of an
    # odd-width image looks at x = 0 exactly, on that edge: 0.18 * N.z = 0.18 * 2/sqrt5.
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.5, 0.9)
    _fold(stage, scheme)
    _distant(stage, "/Sun", (0.0, 0.0, 1.0))
    image = render_reference(stage, 15, 9, CAMERA)
    np.testing.assert_allclose(image[:, 7, 0], 0.18 * 2.0 / math.sqrt(5.0), **TIGHT)


@pytest.mark.parametrize("scheme", ["none", "bilinear"])
def test_flat_normals_without_subdivision(scheme):
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.5, 0.9)
    _fold(stage, scheme)
    _distant(stage, "/Sun", (0.0, 0.0, 1.0))
    image = render_reference(stage, 15, 9, CAMERA)
    x, _y = _ortho_pixel_positions(15, 9, 1.5, 0.9)
    inside = (np.abs(x) < 1.0) & (x != 0.0)
    expected = np.where(x < 0, 0.18, 0.18 / math.sqrt(2.0))
    np.testing.assert_allclose(image[..., 0][inside], expected[inside], **TIGHT)


def test_holes_and_short_faces_are_not_rendered():
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 2.0, 1.0)
    points = [(-2, -1, 0), (0, -1, 0), (0, 1, 0), (-2, 1, 0), (2, -1, 0), (2, 1, 0)]
    # Face 0: left quad; face 1: a 2-vertex face (skipped, warned); face 2: right quad (a hole).
    _mesh(stage, "/Holey", points, [4, 2, 4], [0, 1, 2, 3, 0, 1, 1, 4, 5, 2], holeIndices=[2])
    with pytest.warns(UserWarning, match="fewer than 3"):
        image = render_reference(stage, 8, 4, CAMERA)
    expected_alpha = np.zeros((4, 8))
    expected_alpha[:, :4] = 1.0
    np.testing.assert_array_equal(image[..., 3], expected_alpha)


def test_mirrored_mesh_keeps_its_front_outward():
    # scale (-1, 1, 1) mirrors the quad: its world winding turns clockwise seen from +Z, but the
    # object-space front normal +Z, taken by the inverse transpose, still points at the camera.
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.0, 1.0)
    plane = _quad(stage, "/Plane", subdivisionScheme="none")
    plane.AddScaleOp().Set(Gf.Vec3f(-1.0, 1.0, 1.0))
    _distant(stage, "/Sun", (0.0, 0.0, 1.0))
    image = render_reference(stage, 2, 2, CAMERA)
    np.testing.assert_allclose(image[..., 0], 0.18, **TIGHT)


# --- Materials ---------------------------------------------------------------------------------


def _centre_pixel_scene(material=None, display_color=None, sun_angle_deg=60.0):
    """Unit sphere, perspective centre pixel at N = V = +Z, a unit light sun_angle off N and a
    dome of 0.5: N.L = R.V = cos(sun_angle)."""
    stage = Usd.Stage.CreateInMemory()
    _perspective_camera(stage)
    sphere = UsdGeom.Sphere.Define(stage, "/Sphere")
    if display_color is not None:
        sphere.CreateDisplayColorAttr([Gf.Vec3f(*display_color)])
    if material is not None:
        _bind(sphere, material(stage))
    angle = math.radians(sun_angle_deg)
    _distant(stage, "/Sun", (math.sin(angle), 0.0, math.cos(angle)))
    _dome(stage, "/Sky", intensity=0.5)
    return stage


def _centre(stage):
    return render_reference(stage, 15, 15, CAMERA)[7, 7]


def _expected_centre(ma, md, ms, mh, cos_angle=0.5):
    return np.append(np.asarray(ma) * 0.5 + np.asarray(md) * cos_angle + np.asarray(ms) * cos_angle**mh, 1.0)


def test_preview_surface_metallic_workflow():
    dc, metallic, roughness = _stored([0.8, 0.4, 0.2]), 0.25, _stored(0.6)
    stage = _centre_pixel_scene(
        lambda s: _preview(s, "/M", diffuseColor=dc, metallic=metallic, roughness=float(roughness))
    )
    ms = 0.04 * (1 - metallic) + dc * metallic
    expected = _expected_centre(dc, dc * (1 - metallic), ms, 2 / roughness**4 - 2)
    np.testing.assert_allclose(_centre(stage), expected, **TIGHT)


def test_preview_surface_specular_workflow_and_roughness_clamp():
    # roughness 1.5 clamps to 1, so mh = 2/1 - 2 = 0 and the specular term is ms * Is * 1.
    dc, sc = _stored([0.3, 0.5, 0.7]), _stored([0.6, 0.2, 0.1])
    stage = _centre_pixel_scene(
        lambda s: _preview(
            s, "/M", diffuseColor=dc, specularColor=sc, roughness=1.5, metallic=0.9, useSpecularWorkflow=1
        )
    )
    np.testing.assert_allclose(_centre(stage), _expected_centre(dc, dc, sc, 0.0), **TIGHT)
    # Below the clamp: roughness 0.01 renders as 0.05 does.
    low = _centre_pixel_scene(lambda s: _preview(s, "/M", roughness=0.01, useSpecularWorkflow=1, specularColor=sc))
    floor = _centre_pixel_scene(lambda s: _preview(s, "/M", roughness=0.05, useSpecularWorkflow=1, specularColor=sc))
    np.testing.assert_array_equal(_centre(low), _centre(floor))


def test_preview_surface_defaults():
    # diffuseColor 0.18, metallic 0: md = 0.18, ms = 0.04, mh = 2/0.5^4 - 2 = 30.
    stage = _centre_pixel_scene(lambda s: _preview(s, "/M"))
    np.testing.assert_allclose(_centre(stage), _expected_centre([0.18] * 3, [0.18] * 3, [0.04] * 3, 30.0), **TIGHT)


def test_phong_defaults():
    # ambient 0, diffuse 0.18, specular 0, shininess 1.
    stage = _centre_pixel_scene(lambda s: _phong(s, "/M")[0])
    np.testing.assert_allclose(_centre(stage), _expected_centre([0.0] * 3, [0.18] * 3, [0.0] * 3, 1.0), **TIGHT)


def test_no_material_uses_display_color():
    color = _stored([0.2, 0.6, 0.9])
    stage = _centre_pixel_scene(display_color=color)
    np.testing.assert_allclose(_centre(stage), _expected_centre(color, color, [0.0] * 3, 0.0), **TIGHT)
    grey = _centre_pixel_scene()
    np.testing.assert_allclose(_centre(grey), _expected_centre([0.18] * 3, [0.18] * 3, [0.0] * 3, 0.0), **TIGHT)


def test_other_shader_falls_back_to_display_color_with_warning():
    def other(stage):
        material = UsdShade.Material.Define(stage, "/Other")
        shader = UsdShade.Shader.Define(stage, "/Other/Std")
        shader.CreateIdAttr("ND_standard_surface_surfaceshader")
        material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
        return material

    stage = _centre_pixel_scene(other, display_color=(0.5, 0.25, 0.125))
    with pytest.warns(UserWarning, match="/Other"):
        pixel = _centre(stage)
    np.testing.assert_allclose(pixel, _expected_centre([0.5, 0.25, 0.125], [0.5, 0.25, 0.125], [0.0] * 3, 0.0), **TIGHT)


def test_interface_connections_and_texture_driven_inputs():
    # diffuse: connected to the material interface (value 0.1, 0.7, 0.3) -> that value, not the
    #   input's own (0.9, 0.9, 0.9).
    # specular: driven by a texture, own value 0.2 -> 0.2. ambient: texture-driven, no own value
    #   -> default 0. shininess: interface input without a value -> default 1.
    def material(stage):
        mat, shader = _phong(stage, "/M", diffuse=(0.9, 0.9, 0.9), specular=(0.2, 0.2, 0.2))
        interface = mat.CreateInput("tint", Sdf.ValueTypeNames.Color3f)
        interface.Set(Gf.Vec3f(0.1, 0.7, 0.3))
        shader.GetInput("diffuse").ConnectToSource(interface)
        texture = UsdShade.Shader.Define(stage, "/M/Texture")
        texture.CreateIdAttr("UsdUVTexture")
        rgb = texture.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
        shader.GetInput("specular").ConnectToSource(rgb)
        shader.CreateInput("ambient", Sdf.ValueTypeNames.Color3f).ConnectToSource(rgb)
        empty = mat.CreateInput("gloss", Sdf.ValueTypeNames.Float)
        shader.CreateInput("shininess", Sdf.ValueTypeNames.Float).ConnectToSource(empty)
        return mat

    stage = _centre_pixel_scene(material)
    with pytest.warns(UserWarning, match="/M"):
        pixel = _centre(stage)
    expected = _expected_centre([0.0] * 3, _stored([0.1, 0.7, 0.3]), _stored([0.2] * 3), 1.0)
    np.testing.assert_allclose(pixel, expected, **TIGHT)


def test_geom_subsets_bind_materials_per_face():
    # Three unit quads side by side: face 0 has the mesh's material, face 1 a subset bound to
    # another material, face 2 a materialBind subset without a binding of its own (it inherits
    # the mesh's material, as ComputeBoundMaterial resolves it).
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.5, 0.5)
    points = [(x, y, 0.0) for x in (-1.5, -0.5, 0.5, 1.5) for y in (-0.5, 0.5)]
    # point 2k is (x_k, -0.5), point 2k+1 is (x_k, 0.5); each face counter-clockwise from +Z.
    indices = [i for k in range(3) for i in (2 * k, 2 * k + 2, 2 * k + 3, 2 * k + 1)]
    mesh = _mesh(stage, "/Strip", points, [4, 4, 4], indices, subdivisionScheme="none")
    red, _ = _phong(stage, "/Red", ambient=(1.0, 0.0, 0.0), diffuse=(0.0, 0.0, 0.0))
    blue, _ = _phong(stage, "/Blue", ambient=(0.0, 0.0, 1.0), diffuse=(0.0, 0.0, 0.0))
    _bind(mesh, red)
    binding = UsdShade.MaterialBindingAPI(mesh.GetPrim())
    blue_faces = binding.CreateMaterialBindSubset("BlueFaces", [1])
    _bind(blue_faces, blue)
    binding.CreateMaterialBindSubset("Unbound", [2])
    _dome(stage, "/Sky")

    image = render_reference(stage, 6, 2, CAMERA)

    expected = np.zeros((2, 6, 3))
    expected[:, [0, 1, 4, 5], 0] = 1.0
    expected[:, [2, 3], 2] = 1.0
    np.testing.assert_allclose(image[..., :3], expected, **TIGHT)


def test_specular_zero_to_the_zero_is_one_and_vanishes_behind_the_surface():
    # Quad tilted 50 degrees about X (N = (0, -sin50, cos50)), V = +Z, L = (0, sin20, cos20):
    # N.L = cos70 > 0 but R.V = 2 cos70 cos50 - cos20 < 0, so max(0, R.V)^0 = 0^0 = 1.
    def image(shininess, toward):
        stage = Usd.Stage.CreateInMemory()
        _ortho_camera(stage, 0.5, 0.5)
        plane = _quad(stage, "/Plane", half=2.0)
        plane.AddRotateXOp().Set(50.0)
        material, _ = _phong(stage, "/M", diffuse=(0.0, 0.0, 0.0), specular=(0.5, 0.5, 0.5), shininess=shininess)
        _bind(plane, material)
        _distant(stage, "/Sun", toward, intensity=2.0)
        return render_reference(stage, 2, 2, CAMERA)[..., 0]

    a20, a50 = math.radians(20.0), math.radians(50.0)
    toward = (0.0, math.sin(a20), math.cos(a20))
    assert 2 * math.cos(math.radians(70)) * math.cos(a50) - math.cos(a20) < 0
    np.testing.assert_allclose(image(0.0, toward), 0.5 * 2.0, **TIGHT)
    np.testing.assert_allclose(image(2.0, toward), 0.0, **TIGHT)
    # Light behind the surface (L.N < 0): no specular even with mh = 0.
    np.testing.assert_allclose(image(0.0, (0.0, 1.0, -1.0)), 0.0, **TIGHT)


# --- Prims, time and inputs ----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("configure", "rendered"),
    [
        (lambda sphere, parent: None, True),
        (lambda sphere, parent: sphere.MakeInvisible(), False),
        (lambda sphere, parent: UsdGeom.Imageable(parent).MakeInvisible(), False),
        (lambda sphere, parent: sphere.CreatePurposeAttr(UsdGeom.Tokens.guide), False),
        (lambda sphere, parent: sphere.CreatePurposeAttr(UsdGeom.Tokens.proxy), False),
        (lambda sphere, parent: UsdGeom.Imageable(parent).CreatePurposeAttr(UsdGeom.Tokens.guide), False),
        (lambda sphere, parent: sphere.CreatePurposeAttr(UsdGeom.Tokens.render), True),
    ],
    ids=["plain", "invisible", "invisible-parent", "guide", "proxy", "guide-parent", "render"],
)
def test_visibility_and_purpose(configure, rendered):
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 1.0, 1.0)
    parent = UsdGeom.Xform.Define(stage, "/Group").GetPrim()
    sphere = UsdGeom.Sphere.Define(stage, "/Group/Sphere")
    configure(sphere, parent)
    image = render_reference(stage, 2, 2, CAMERA)
    np.testing.assert_array_equal(image[..., 3], 1.0 if rendered else 0.0)


def test_instance_proxies_are_rendered():
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 2.0, 1.0)
    prototype = UsdGeom.Xform.Define(stage, "/Prototype")
    UsdGeom.Sphere.Define(stage, "/Prototype/Ball").CreateRadiusAttr(0.8)
    prototype.GetPrim().SetSpecifier(Sdf.SpecifierClass)
    for name, x in (("Left", -1.0), ("Right", 1.0)):
        instance = UsdGeom.Xform.Define(stage, f"/{name}")
        instance.AddTranslateOp().Set(Gf.Vec3d(x, 0.0, 0.0))
        instance.GetPrim().GetInherits().AddInherit("/Prototype")
        instance.GetPrim().SetInstanceable(True)
    assert stage.GetPrimAtPath("/Left/Ball").IsInstanceProxy()
    alpha = render_reference(stage, 4, 2, CAMERA)[..., 3]
    x, y = _ortho_pixel_positions(4, 2, 2.0, 1.0)
    expected = (((np.abs(x) - 1.0) ** 2 + y**2) < 0.64).astype(float)
    assert expected[:, :2].sum() > 0 and expected[:, 2:].sum() > 0
    np.testing.assert_array_equal(alpha, expected)


def test_time_defaults_to_earliest_and_is_honoured():
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 2.0, 1.0)
    sphere = UsdGeom.Sphere.Define(stage, "/Ball")
    sphere.CreateRadiusAttr(0.8)
    translate = sphere.AddTranslateOp()
    translate.Set(Gf.Vec3d(0.0, 0.0, 0.0))  # a default value, which time samples override
    translate.Set(Gf.Vec3d(-1.0, 0.0, 0.0), 2.0)
    translate.Set(Gf.Vec3d(1.0, 0.0, 0.0), 10.0)
    x, y = _ortho_pixel_positions(4, 2, 2.0, 1.0)
    at = {c: (((x - c) ** 2 + y**2) < 0.64).astype(float) for c in (-1.0, 0.0, 1.0)}
    assert len({a.tobytes() for a in at.values()}) == 3  # three distinct, non-empty masks
    assert all(a.any() for a in at.values())
    np.testing.assert_array_equal(render_reference(stage, 4, 2, CAMERA)[..., 3], at[-1.0])
    np.testing.assert_array_equal(render_reference(stage, 4, 2, CAMERA, time=Usd.TimeCode.Default())[..., 3], at[0.0])
    np.testing.assert_array_equal(render_reference(stage, 4, 2, CAMERA, time=6.0)[..., 3], at[0.0])
    np.testing.assert_array_equal(render_reference(stage, 4, 2, CAMERA, time=10.0)[..., 3], at[1.0])


def test_stage_from_file_path(tmp_path):
    stage = _centre_pixel_scene(lambda s: _preview(s, "/M", diffuseColor=(0.4, 0.5, 0.6)))
    path = tmp_path / "scene.usda"
    stage.GetRootLayer().Export(str(path))
    np.testing.assert_array_equal(render_reference(path, 15, 15, CAMERA), render_reference(stage, 15, 15, CAMERA))


def test_samples_average_sub_pixel_offsets():
    stage = _centre_pixel_scene(display_color=(0.3, 0.6, 0.9))
    width, height = 10, 8
    centre = np.full((height, width, 1, 2), 0.5)
    np.testing.assert_array_equal(render_reference(stage, width, height, CAMERA, samples=centre),
                                  render_reference(stage, width, height, CAMERA))
    rng = np.random.default_rng(1234)
    offsets = rng.random((height, width, 3, 2))
    averaged = render_reference(stage, width, height, CAMERA, samples=offsets)
    singles = [render_reference(stage, width, height, CAMERA, samples=offsets[:, :, [s]]) for s in range(3)]
    np.testing.assert_allclose(averaged, sum(singles) / 3.0, **TIGHT)
    with pytest.raises(ValueError, match="shape"):
        render_reference(stage, width, height, CAMERA, samples=np.full((height, width, 2), 0.5))
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        render_reference(stage, width, height, CAMERA, samples=np.full((height, width, 1, 2), 1.0))


def test_scene_errors_name_the_prim():
    stage = Usd.Stage.CreateInMemory()
    with pytest.raises(ReferenceSceneError, match="/Nowhere"):
        render_reference(stage, 2, 2, "/Nowhere")
    _ortho_camera(stage, 1.0, 1.0)
    _mesh(stage, "/Broken", [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [4], [0, 1, 2])
    with pytest.raises(ReferenceSceneError, match="/Broken.faceVertexCounts"):
        render_reference(stage, 2, 2, CAMERA)


# Coarse enough for brute force (a 96-gon, 24 rings a sphere): the chords lie up to 5·10⁻⁴
# radii inside the circle, so more edge pixels differ than in tests/contract/test_gprims.py
# (measured: cone 1.6 %, frustum 0.9 %, capsules ≤ 0.04 %; a cone upside down: 22 %).
COARSE_EDGE_FRACTION = 0.025


@pytest.mark.parametrize("name, profile, caps", [
    ("cone-X", lambda: tessellation.frustum_profile(0.6, 0.0, 1.4), True),
    ("cylinder_1-Y", lambda: tessellation.frustum_profile(0.25, 0.7, 1.4), True),
    ("capsule_1-Y", lambda: tessellation.capsule_profile(0.7, 0.3, 1.0, rings=24), False),
    ("capsule-X", lambda: tessellation.capsule_profile(0.4, 0.4, 1.2, rings=24), False),
    ("plane-Y-back", None, None),
])
def test_analytic_gprims_match_their_tessellation_in_the_reference(name, profile, caps):
    """The reference's own Cylinder, Cone, Capsule, _1 forms and Plane (reference_gprims.py)
    against its rendering of their tessellations (tests/tessellation.py)."""
    from contract.test_gprims import CASES, PIXEL_LIMIT, framed_stage, placement
    analytic, mesh, *tilt = CASES[name]
    if profile is not None:
        axis = name.split("-")[1]
        mesh = lambda stage, path: tessellation.revolution(stage, path, profile(), axis,  # noqa: E731
                                                           segments=96, caps=caps)
    images = [render_reference(framed_stage(build, placement(*tilt)), 80, 60, "/Cam")
              for build in (analytic, mesh)]
    assert images[0][..., 3].mean() > 0.3
    differs = np.abs(images[0] - images[1]).max(axis=2) > PIXEL_LIMIT
    assert differs.mean() <= COARSE_EDGE_FRACTION, f"{differs.mean():.2%}"


# --- Points and linear BasisCurves: round cones --------------------------------------------------


def _round_cone_stage(build):
    """A lit, framed stage (orthographic, 4 x 3 units) with what `build(stage)` adds under a
    uniformly scaled, rotated /Group."""
    stage = Usd.Stage.CreateInMemory()
    _ortho_camera(stage, 2.0, 1.5)
    _distant(stage, "/Sun", (0.3, 0.5, 1.0))
    _point(stage, "/Lamp", (1.0, 1.5, 3.0), intensity=0.4)
    group = UsdGeom.Xform.Define(stage, "/Group")
    group.AddRotateXYZOp().Set(Gf.Vec3f(20.0, -35.0, 10.0))
    group.AddScaleOp().Set(Gf.Vec3f(1.3))
    build(stage)
    return stage


POINTS = [(-1.0, 0.2, 0.0), (-0.3, -0.4, 0.3), (0.4, 0.3, -0.2), (1.0, -0.2, 0.1)]
WIDTHS = [0.5, 0.3, 0.6, 0.4]
COLORS = [(0.9, 0.2, 0.1), (0.2, 0.8, 0.3), (0.1, 0.3, 0.9), (0.7, 0.7, 0.2)]


def test_points_are_spheres_of_half_their_width_in_the_reference():
    """Each point a sphere of diameter `widths` (scaled by |det M|^(1/3)) with its vertex
    displayColor: the same image as Sphere prims so placed."""
    def points(stage):
        prim = UsdGeom.Points.Define(stage, "/Group/Points")
        prim.CreatePointsAttr([Gf.Vec3f(*p) for p in POINTS])
        prim.CreateWidthsAttr(WIDTHS)
        prim.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
        prim.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set([Gf.Vec3f(*c) for c in COLORS])

    def spheres(stage):
        for k, (p, w, c) in enumerate(zip(POINTS, WIDTHS, COLORS)):
            sphere = UsdGeom.Sphere.Define(stage, f"/Group/Ball{k}")
            sphere.AddTranslateOp().Set(Gf.Vec3d(*_stored(p)))
            sphere.CreateRadiusAttr(0.5 * float(_stored(w)))
            sphere.CreateDisplayColorPrimvar().Set([Gf.Vec3f(*c)])

    drawn, reference = (render_reference(_round_cone_stage(b), 64, 48, CAMERA)
                        for b in (points, spheres))
    assert drawn[..., 3].mean() > 0.05
    np.testing.assert_array_equal(drawn[..., 3], reference[..., 3])
    np.testing.assert_allclose(drawn, reference, rtol=0, atol=1e-9)


@pytest.mark.parametrize("wrap", ["nonperiodic", "periodic"])
def test_linear_curves_are_round_cones_between_consecutive_vertices_in_the_reference(wrap):
    """A linear curve of `widths` per vertex: one Capsule_1 per segment (radii the halved
    widths at its ends, height its length, on its line), the closing one when periodic."""
    def curve(stage):
        prim = UsdGeom.BasisCurves.Define(stage, "/Group/Curve")
        prim.CreateTypeAttr(UsdGeom.Tokens.linear)
        prim.CreateWrapAttr(wrap)
        prim.CreatePointsAttr([Gf.Vec3f(*p) for p in POINTS])
        prim.CreateCurveVertexCountsAttr([len(POINTS)])
        prim.CreateWidthsAttr(WIDTHS)
        prim.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
        prim.CreateDisplayColorPrimvar().Set([Gf.Vec3f(*COLORS[0])])

    def capsules(stage):
        ends = list(zip(range(len(POINTS) - 1), range(1, len(POINTS))))
        if wrap == "periodic":
            ends.append((len(POINTS) - 1, 0))
        for k, (a, b) in enumerate(ends):
            p0, p1 = _stored(POINTS[a]), _stored(POINTS[b])
            capsule = stage.DefinePrim(f"/Group/Piece{k}", "Capsule_1")
            frame = _frame_with_z(p1 - p0)
            frame.SetTranslateOnly(Gf.Vec3d(*(0.5 * (p0 + p1))))
            UsdGeom.Xformable(capsule).AddTransformOp().Set(frame)
            capsule.GetAttribute("axis").Set("Z")
            capsule.GetAttribute("radiusBottom").Set(0.5 * float(_stored(WIDTHS[a])))
            capsule.GetAttribute("radiusTop").Set(0.5 * float(_stored(WIDTHS[b])))
            capsule.GetAttribute("height").Set(float(np.linalg.norm(p1 - p0)))
            UsdGeom.Gprim(capsule).CreateDisplayColorPrimvar().Set([Gf.Vec3f(*COLORS[0])])

    drawn, reference = (render_reference(_round_cone_stage(b), 64, 48, CAMERA)
                        for b in (curve, capsules))
    assert drawn[..., 3].mean() > 0.1
    differs = np.abs(drawn - reference).max(axis=2) > 1e-9
    assert differs.mean() <= 2 / (64 * 48), f"{differs.sum()} pixels"  # grazing silhouettes
