"""Lights: UsdLux prims mapped onto the model's point, distant and ambient lights.

- SphereLight → a point light at its world position (radius ignored).
- DistantLight → L is the light's world +Z axis (it shines along its local −Z).
- DomeLight → adds to the ambient intensity Ia.
- Is = color · intensity · 2^exposure, no distance falloff. Other light types: warned, ignored.
Shadows: ShadowAPI applied with inputs:shadow:enable true, or every light when asked.
"""
from __future__ import annotations

import numpy as np
from pxr import UsdLux

from ..errors import SceneError
from ..scene import LIGHT_DISTANT, LIGHT_POINT, Lights
from .diagnostics import Diagnostics

DOME_TYPES = {"DomeLight", "DomeLight_1"}


def is_light(prim) -> bool:
    return prim.HasAPI(UsdLux.LightAPI)


# Largest finite float32: an intensity above it is clamped so that products with 0 stay 0 (an
# infinite Is would turn a zero diffuse factor into NaN).
FLOAT32_MAX = float(np.finfo(np.float32).max)


def light_intensity(light: UsdLux.LightAPI, time, diag: Diagnostics) -> np.ndarray:
    """Is = color · intensity · 2^exposure (RGB, float64), clamped to float32's range.
    Raises SceneError naming the attribute when a value is not finite."""
    prim = light.GetPrim()
    values = {}
    for name, attr in (("inputs:color", light.GetColorAttr()),
                       ("inputs:intensity", light.GetIntensityAttr()),
                       ("inputs:exposure", light.GetExposureAttr())):
        value = np.asarray(attr.Get(time), np.float64)
        if not np.all(np.isfinite(value)):
            raise SceneError(f"{value.tolist()!r} is not finite", prim=str(prim.GetPath()),
                             attribute=name)
        values[name] = value
    with np.errstate(over="ignore"):
        is_ = (values["inputs:color"] * values["inputs:intensity"]
               * 2.0 ** values["inputs:exposure"])
    if np.any(np.abs(is_) > FLOAT32_MAX):
        diag.warn("light intensities beyond float32 range are clamped to ±3.4e38",
                  str(prim.GetPath()))
        is_ = np.clip(is_, -FLOAT32_MAX, FLOAT32_MAX)
    return is_


class LightCollector:
    def __init__(self, time, shadows_all: bool, diagnostics: Diagnostics):
        self._time = time
        self._shadows_all = shadows_all
        self._diag = diagnostics
        self.kind, self.vector, self.intensity, self.shadowed, self.paths = [], [], [], [], []
        self.ambient = np.zeros(3, np.float64)

    def add(self, prim, world_from_light: np.ndarray) -> None:
        """Add one light prim; `world_from_light` is its 4×4 column-convention transform."""
        light = UsdLux.LightAPI(prim)
        type_name = prim.GetTypeName()
        is_ = light_intensity(light, self._time, self._diag)
        if type_name in DOME_TYPES:
            texture = prim.GetAttribute("inputs:texture:file")
            if texture and texture.Get(self._time):
                self._diag.warn("dome light textures are ignored (uniform ambient)",
                                str(prim.GetPath()))
            self.ambient += is_
            return
        if type_name == "SphereLight":
            kind, vector = LIGHT_POINT, world_from_light[:3, 3]
        elif type_name == "DistantLight":
            axis = world_from_light[:3, 2]
            norm = np.linalg.norm(axis)
            if not norm > 0:
                self._diag.warn("distant light with a degenerate transform is ignored",
                                str(prim.GetPath()))
                return
            kind, vector = LIGHT_DISTANT, axis / norm
        else:
            self._diag.warn(f"light type {type_name or 'unknown'} is not in the model, ignored",
                            str(prim.GetPath()))
            return
        self.kind.append(kind)
        self.vector.append(vector)
        self.intensity.append(is_)
        self.shadowed.append(int(self._shadows_all or self._casts_shadows(prim)))
        self.paths.append(str(prim.GetPath()))

    def add_headlight(self, camera_z_axis) -> None:
        """A distant light shining along the view (L = the camera's +Z axis), intensity 1,
        casting shadows only with --shadows."""
        axis = np.asarray(camera_z_axis, np.float64)
        self.kind.append(LIGHT_DISTANT)
        self.vector.append(axis / np.linalg.norm(axis))
        self.intensity.append(np.ones(3))
        self.shadowed.append(int(self._shadows_all))
        self.paths.append("(headlight)")

    def _casts_shadows(self, prim) -> bool:
        if not prim.HasAPI(UsdLux.ShadowAPI):
            return False
        return bool(UsdLux.ShadowAPI(prim).GetShadowEnableAttr().Get(self._time))

    def build(self, origin) -> Lights:
        ambient = np.clip(self.ambient, -FLOAT32_MAX, FLOAT32_MAX)
        """The lights, point positions relative to `origin` (see `warpshade.scene`)."""
        kind = np.asarray(self.kind, np.int32)
        vector = np.asarray(self.vector, np.float64).reshape(-1, 3)
        vector[kind == LIGHT_POINT] -= origin
        return Lights(
            kind=kind,
            vector=vector.astype(np.float32),
            intensity=np.asarray(self.intensity, np.float32).reshape(-1, 3),
            shadowed=np.asarray(self.shadowed, np.int32),
            ambient=ambient.astype(np.float32),
            prim_paths=self.paths,
        )

