"""Cameras and render settings: which camera, which resolution, and framing when there is none.

Precedence: flags (RenderSettings) over the stage's UsdRender.Settings (the layer's
``renderSettingsPrimPath`` metadata, else the only RenderSettings prim) over defaults.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from pxr import Sdf, UsdGeom, UsdRender

from ..errors import SceneError, SettingsError
from ..scene import Camera
from ..settings import CONFORM_POLICIES, LIGHT_UNITS, check_light_samples, check_resolution

DEFAULT_RESOLUTION = (640, 480)
# The framing camera: a 35 mm lens on USD's default 20.955 mm aperture, with a margin so the
# box's corners sit just inside the frame.
FRAMING_FOCAL_LENGTH = 35.0
FRAMING_APERTURE = 20.955
FRAMING_MARGIN = 1.05


def find_render_settings(stage, prims=None):
    """The stage's UsdRender.Settings prim, or None. `prims` is an optional pre-traversal."""
    path = stage.GetMetadata("renderSettingsPrimPath")
    if path:
        prim = stage.GetPrimAtPath(path)
        if not prim or not prim.IsA(UsdRender.Settings):
            raise SceneError(f"renderSettingsPrimPath {path!r} is not a RenderSettings prim",
                             layer=stage.GetRootLayer().identifier)
        return UsdRender.Settings(prim)
    found = [p for p in (prims if prims is not None else stage.Traverse())
             if p.IsA(UsdRender.Settings)]
    return UsdRender.Settings(found[0]) if len(found) == 1 else None


def settings_resolution(render_settings, time):
    if render_settings is None:
        return None
    attr = render_settings.GetResolutionAttr()
    if not attr.HasAuthoredValue():
        return None
    value = attr.Get(time)
    return check_resolution(tuple(value), source=f"{render_settings.GetPath()}.resolution")


def settings_conform(render_settings, time) -> tuple[float, str]:
    """(pixelAspectRatio, aspectRatioConformPolicy) of the render settings, or the schema's
    fallbacks (1, expandAperture) without a settings prim. Raises SceneError naming the
    attribute for a pixel aspect that is not a positive finite number or an unknown policy."""
    if render_settings is None:
        return 1.0, CONFORM_POLICIES[0]
    aspect, policy = conform_attributes(render_settings, time, authored_only=False)
    return (1.0 if aspect is None else aspect), (policy or CONFORM_POLICIES[0])


def conform_attributes(prim, time, authored_only: bool = True):
    """(pixelAspectRatio, aspectRatioConformPolicy) of a UsdRender.SettingsBase prim (the
    Settings, or a Product, whose authored values override the Settings' for its output);
    None for those not authored when `authored_only`. Raises SceneError naming the attribute
    for a pixel aspect that is not a positive finite number or an unknown policy."""
    base = UsdRender.SettingsBase(prim)
    values = []
    for attr in (base.GetPixelAspectRatioAttr(), base.GetAspectRatioConformPolicyAttr()):
        values.append(attr.Get(time) if attr.HasAuthoredValue() or not authored_only else None)
    aspect, policy = values
    if aspect is not None:
        aspect = float(aspect)
        if not math.isfinite(aspect) or aspect <= 0:
            raise SceneError(f"{aspect!r} is not a positive finite number",
                             prim=str(prim.GetPath()), attribute="pixelAspectRatio")
    if policy is not None and policy not in CONFORM_POLICIES:
        raise SceneError(f"{policy!r} is not one of {', '.join(CONFORM_POLICIES)}",
                         prim=str(prim.GetPath()), attribute="aspectRatioConformPolicy")
    return aspect, (None if policy is None else str(policy))


def conform(camera: Camera, resolution, pixel_aspect: float, policy: str) -> Camera:
    """The camera with its apertures fitted to the image, as UsdRender's
    aspectRatioConformPolicy says: the image's aspect is width · pixelAspectRatio / height, and
    the apertures then span the whole image (docs/contract.md, "Pixels and camera rays"). The
    aperture offsets stay: the window keeps its centre, as CameraUtilConformWindow keeps it."""
    width, height = resolution
    image = width * pixel_aspect / height
    h, v = camera.horizontal_aperture, camera.vertical_aperture
    if policy == "adjustPixelAspectRatio" or math.isclose(h / v, image, rel_tol=1e-9):
        return camera
    wider = image > h / v
    if policy == "adjustApertureWidth" or (policy == "expandAperture" and wider) \
            or (policy == "cropAperture" and not wider):
        h = v * image
    else:
        v = h / image
    return dataclasses.replace(camera, horizontal_aperture=h, vertical_aperture=v)


# warpshade's own attributes on a UsdRender.Settings prim (custom, namespaced).
LIGHT_UNITS_ATTR = "warpshade:lightUnits"
LIGHT_SAMPLES_ATTR = "warpshade:lightSamples"


def settings_light_units(render_settings, time) -> str | None:
    """The render settings' ``warpshade:lightUnits`` ("classic" or "physical"; a token or a
    string), or None when not authored. Raises SceneError naming the prim and attribute."""
    value = _authored(render_settings, LIGHT_UNITS_ATTR, time)
    if value is None:
        return None
    if str(value) not in LIGHT_UNITS:
        raise SceneError(f"{value!r} is not one of {', '.join(LIGHT_UNITS)}",
                         prim=str(render_settings.GetPath()), attribute=LIGHT_UNITS_ATTR)
    return str(value)


def settings_light_samples(render_settings, time) -> int | None:
    """The render settings' ``warpshade:lightSamples`` (an int), or None when not authored.
    Raises SceneError naming the prim and attribute when it is not 1..MAX_LIGHT_SAMPLES."""
    value = _authored(render_settings, LIGHT_SAMPLES_ATTR, time)
    if value is None:
        return None
    try:
        return check_light_samples(value, "light samples")
    except SettingsError as error:
        raise SceneError(str(error).removeprefix("light samples: "),
                         prim=str(render_settings.GetPath()),
                         attribute=LIGHT_SAMPLES_ATTR) from None


def _authored(render_settings, name: str, time):
    if render_settings is None:
        return None
    attr = render_settings.GetPrim().GetAttribute(name)
    if not attr or not attr.HasAuthoredValue():
        return None
    return attr.Get(time)


def settings_camera_path(render_settings) -> str | None:
    if render_settings is None:
        return None
    targets = render_settings.GetCameraRel().GetForwardedTargets()
    return str(targets[0]) if targets else None


def read_camera(stage, path: str, time, world_from_camera: np.ndarray, source: str) -> Camera:
    """Read the UsdGeom.Camera at `path`; `source` says where the path came from (for errors)."""
    layer = stage.GetRootLayer().identifier
    if not Sdf.Path.IsValidPathString(path):
        raise SceneError(f"{source}: {path!r} is not a valid prim path", layer=layer)
    prim = stage.GetPrimAtPath(path)
    if not prim:
        raise SceneError(f"{source}: no prim at {path}", layer=layer)
    if not prim.IsA(UsdGeom.Camera):
        raise SceneError(f"{source}: {path} is a {prim.GetTypeName() or 'typeless prim'}, "
                         "not a Camera", layer=layer)
    cam = UsdGeom.Camera(prim)
    values = {}
    for name, attr in (("horizontalAperture", cam.GetHorizontalApertureAttr()),
                       ("verticalAperture", cam.GetVerticalApertureAttr()),
                       ("focalLength", cam.GetFocalLengthAttr())):
        value = attr.Get(time)
        if value is None or not math.isfinite(value) or value <= 0:
            raise SceneError(f"{value!r} is not a positive finite number", layer=layer,
                             prim=path, attribute=name)
        values[name] = float(value)
    for name, attr in (("horizontalApertureOffset", cam.GetHorizontalApertureOffsetAttr()),
                       ("verticalApertureOffset", cam.GetVerticalApertureOffsetAttr())):
        value = attr.Get(time)
        if value is None or not math.isfinite(value):
            raise SceneError(f"{value!r} is not a finite number", layer=layer, prim=path,
                             attribute=name)
        values[name] = float(value)
    return Camera(path=path, world_from_camera=world_from_camera,
                  horizontal_aperture=values["horizontalAperture"],
                  vertical_aperture=values["verticalAperture"],
                  focal_length=values["focalLength"],
                  orthographic=cam.GetProjectionAttr().Get(time) == UsdGeom.Tokens.orthographic,
                  horizontal_aperture_offset=values["horizontalApertureOffset"],
                  vertical_aperture_offset=values["verticalApertureOffset"],
                  clipping_range=_clipping_range(cam, time, layer, path),
                  clipping_planes=_clipping_planes(cam, time, layer, path))


def _clipping_range(cam, time, layer, path) -> tuple[float, float]:
    """clippingRange (near, far) as it resolves (USD's fallback (1, 1000000) included).
    Raises SceneError naming the attribute unless 0 ≤ near < far (far may be infinite)."""
    value = cam.GetClippingRangeAttr().Get(time)
    near, far = (float(v) for v in value) if value is not None else (1.0, 1.0e6)
    if not (math.isfinite(near) and 0.0 <= near < far) or math.isnan(far):
        raise SceneError(f"({near:g}, {far:g}) is not a range 0 ≤ near < far", layer=layer,
                         prim=path, attribute="clippingRange")
    return near, far


def _clipping_planes(cam, time, layer, path) -> np.ndarray:
    """clippingPlanes as (K, 4) float32 camera-space planes (a, b, c, d), keeping the points
    with a·x + b·y + c·z + d ≥ 0. Raises SceneError naming the attribute for a non-finite
    value."""
    value = cam.GetClippingPlanesAttr().Get(time)
    planes = np.asarray(value if value is not None else [], np.float64).reshape(-1, 4)
    if not np.isfinite(planes).all():
        raise SceneError("has NaN or infinite values", layer=layer, prim=path,
                         attribute="clippingPlanes")
    return planes.astype(np.float32)


def framing_camera(lower, upper, resolution, up_axis: str) -> Camera:
    """A perspective camera that frames the world box [lower, upper] from the +Z side (Y-up
    stages) or the −Y side (Z-up stages), looking at its centre, with the apertures matching
    the image aspect: the nearest distance at which all eight corners are in the frame, plus
    a 5% margin."""
    width, height = resolution
    h_ap = FRAMING_APERTURE
    v_ap = FRAMING_APERTURE * height / width
    lower, upper = np.asarray(lower, np.float64), np.asarray(upper, np.float64)
    center = 0.5 * (lower + upper)
    if up_axis == UsdGeom.Tokens.z:
        # Camera axes in world: x = +X, y (up) = +Z, z (backwards) = −Y.
        axes = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], np.float64).T
    else:
        axes = np.eye(3)
    corners = np.array(np.meshgrid(*zip(lower, upper))).reshape(3, -1).T - center
    local = corners @ axes  # corner offsets in camera axes (x right, y up, z backwards)
    tan_h = h_ap / 2.0 / FRAMING_FOCAL_LENGTH
    tan_v = v_ap / 2.0 / FRAMING_FOCAL_LENGTH
    # A corner at depth (distance − z) is in frame when |x| ≤ tan_h·depth and |y| ≤ tan_v·depth.
    needed = local[:, 2] + np.maximum(np.abs(local[:, 0]) / tan_h, np.abs(local[:, 1]) / tan_v)
    extent = float(np.linalg.norm(upper - lower)) or 1.0
    distance = FRAMING_MARGIN * max(float(needed.max()), 1e-3 * extent)
    distance = max(distance, float(local[:, 2].max()) + 1e-3 * extent)  # in front of the box
    eye = center + axes[:, 2] * distance
    world_from_camera = np.eye(4)
    world_from_camera[:3, :3] = axes
    world_from_camera[:3, 3] = eye
    return Camera(path="(framing camera)", world_from_camera=world_from_camera,
                  horizontal_aperture=h_ap, vertical_aperture=v_ap,
                  focal_length=FRAMING_FOCAL_LENGTH)
