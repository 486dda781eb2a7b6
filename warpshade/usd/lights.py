"""Lights: UsdLux prims mapped onto the model's lights (docs/contract.md, "Lights" and
"Physical light units").

Classic mode (the default):
- SphereLight, CylinderLight → a point light at its world position (sizes ignored).
- RectLight, DiskLight → a point light at its centre lighting only the half-space its local −Z
  axis points into (the side it emits to).
- DistantLight → L is the light's world +Z axis (it shines along its local −Z).
- DomeLight → adds to the ambient intensity Ia (times its texture's mean, `dome`).
- Is = color · intensity · 2^exposure, no distance falloff. Other light types: warned, ignored.

Physical mode: the emitted radiance L = color · intensity · 2^exposure (· the blackbody colour of
colorTemperature when enabled), divided by the light's world area when `normalize` is on, and
- SphereLight → a sphere of world radius r (point light of intensity I = L·π·r² with
  treatAsPoint, or radius 0);
- RectLight, DiskLight → one-sided emitters along their local −Z (world edges / semi-axes);
- CylinderLight → its side surface (local X axis, no caps), emitting outwards;
- DistantLight → a cone of half-angle angle/2 around its +Z axis, of radiance L, or of
  irradiance L on a facing surface when normalized;
- DomeLight → Ia as in classic mode.
Shadows: ShadowAPI applied with inputs:shadow:enable true, or every light when asked.
UsdLux.ShapingAPI (cone, softness, focus) gates any light in both units (`shaping`).

USD matrices are row-vector; the `world_from_light` handed to `LightCollector.add` is already the
column-convention 4×4 (``p_world = M @ [p, 1]``).

Each UsdLux type has one reader (`READERS`, at the end) that maps it onto the model in either
units; adding a light type adds its reader there and its sampling in `warpshade.lights`. (Over
400 lines for that reason: every light type reads in one place, in both units; what applies to
any light, ShapingAPI, and the dome's texture are in `shaping` and `dome`.)
"""
from __future__ import annotations

import numpy as np
from pxr import Sdf, UsdLux

from ..errors import SceneError
from ..scene import (GATE_SHAPING, GATE_SIDE, LIGHT_CYLINDER, LIGHT_DISK, LIGHT_DISTANT,
                     LIGHT_POINT, LIGHT_RECT, LIGHT_SPHERE, Lights)
from ..settings import DEFAULT_LIGHT_SAMPLES
from .diagnostics import Diagnostics
from .dome import dome_texture_mean
from .shaping import NO_SHAPING, read_shaping

DOME_TYPES = {"DomeLight", "DomeLight_1"}


def is_light(prim) -> bool:
    return prim.HasAPI(UsdLux.LightAPI)


# Largest finite float32: an intensity above it is clamped so that products with 0 stay 0 (an
# infinite Is would turn a zero diffuse factor into NaN).
FLOAT32_MAX = float(np.finfo(np.float32).max)


# The headlight's irradiance on a surface facing it in physical mode: π, so that a Lambertian
# surface facing the view shows md·E/π = md, as under the classic headlight (Is = 1).
PHYSICAL_HEADLIGHT_IRRADIANCE = np.pi
# Relative difference of a sphere light's three world axis scales above which the sphere is
# said to be stretched (it is rendered as a sphere of their geometric mean).
SCALE_TOLERANCE = 1e-6
# Points over a cylinder light's circumference at which its world area is summed (the integrand
# is smooth and periodic: the sum converges exponentially, exact for a round cross-section).
CYLINDER_AREA_POINTS = 1024


def light_intensity(light: UsdLux.LightAPI, time, diag: Diagnostics,
                    color_temperature: bool = False) -> np.ndarray:
    """Is = color · intensity · 2^exposure (RGB, float64), clamped to float32's range; with
    `color_temperature` (physical mode) also times UsdLux.BlackbodyTemperatureAsRgb of
    inputs:colorTemperature where inputs:enableColorTemperature is on.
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
    if color_temperature and light.GetEnableColorTemperatureAttr().Get(time):
        kelvin = _finite(prim, light.GetColorTemperatureAttr(), time)
        is_ = is_ * np.asarray(UsdLux.BlackbodyTemperatureAsRgb(kelvin), np.float64)
    if np.any(np.abs(is_) > FLOAT32_MAX):
        diag.warn("light intensities beyond float32 range are clamped to ±3.4e38",
                  str(prim.GetPath()))
        is_ = np.clip(is_, -FLOAT32_MAX, FLOAT32_MAX)
    return is_


def _finite(prim, attr, time, minimum: float | None = None, below: float | None = None) -> float:
    """A scalar light attribute at `time`, checked: finite, ≥ minimum, < below (SceneError
    naming the prim and attribute otherwise)."""
    value = attr.Get(time)
    name = attr.GetName()
    if value is None or not np.isfinite(value):
        raise SceneError(f"{value!r} is not a finite number", prim=str(prim.GetPath()),
                         attribute=name)
    value = float(value)
    if minimum is not None and value < minimum:
        raise SceneError(f"{value:g} is negative", prim=str(prim.GetPath()), attribute=name)
    if below is not None and value >= below:
        raise SceneError(f"{value:g} is not below {below:g}", prim=str(prim.GetPath()),
                         attribute=name)
    return value


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _tangents(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing the unit `axis` to an orthonormal basis."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = _unit(np.cross(helper, axis))
    return u, np.cross(axis, u)


class LightCollector:
    """Gathers the light prims of a traversal; `resolve(units, samples)` then maps them onto
    the classic or the physical model (the units are known only once the stage's render
    settings are found, after the traversal)."""

    def __init__(self, time, shadows_all: bool, diagnostics: Diagnostics):
        self._time = time
        self._shadows_all = shadows_all
        self._diag = diagnostics
        self._pending: list = []  # (prim, world_from_light) in traversal order
        self.physical = False
        self.light_samples = 1
        self.kind, self.vector, self.intensity, self.shadowed, self.paths = [], [], [], [], []
        self.axis_u, self.axis_v, self.normal, self.size, self.samples = [], [], [], [], []
        self.axis_w, self.gate, self.axis, self.shaping, self.focus_tint = [], [], [], [], []
        self.ambient = np.zeros(3, np.float64)

    def add(self, prim, world_from_light: np.ndarray) -> None:
        """Add one light prim; `world_from_light` is its 4×4 column-convention transform."""
        self._pending.append((prim, world_from_light))

    def resolve(self, units: str = "classic", samples: int = DEFAULT_LIGHT_SAMPLES) -> None:
        """Map the gathered prims onto `units` ("classic" or "physical"), `samples` light
        samples per area light and shaded point (physical mode). Raises SceneError naming the
        prim and attribute of a value that cannot be honoured."""
        self.physical = units == "physical"
        self.light_samples = samples if self.physical else 1
        for prim, world_from_light in self._pending:
            self._add(prim, world_from_light, samples)
        self._pending = []

    def _append(self, prim, kind, vector, intensity, axis_u=(0, 0, 0), axis_v=(0, 0, 0),
                normal=(0, 0, 0), size=0.0, samples=1, path=None, axis_w=(0, 0, 0), gate=0,
                axis=(0, 0, 0)) -> None:
        self.axis_w.append(np.asarray(axis_w, np.float64))
        self.gate.append(int(gate))
        self.axis.append(np.asarray(axis, np.float64))
        self.shaping.append(np.asarray(NO_SHAPING, np.float64))
        self.focus_tint.append(np.zeros(3, np.float64))
        self.kind.append(kind)
        self.vector.append(np.asarray(vector, np.float64))
        self.intensity.append(np.asarray(intensity, np.float64))
        self.axis_u.append(np.asarray(axis_u, np.float64))
        self.axis_v.append(np.asarray(axis_v, np.float64))
        self.normal.append(np.asarray(normal, np.float64))
        self.size.append(float(size))
        self.samples.append(int(samples))
        if prim is None:
            self.shadowed.append(int(self._shadows_all))
        else:
            self.shadowed.append(int(self._shadows_all or self._casts_shadows(prim)))
        self.paths.append(path or str(prim.GetPath()))

    def _dome(self, prim, is_) -> None:
        """Ia += Is, times the solid-angle mean of the dome's texture when it has one."""
        mean = dome_texture_mean(prim, self._time, self._diag)
        self.ambient += is_ if mean is None else is_ * mean

    def _add(self, prim, world_from_light: np.ndarray, samples: int) -> None:
        """One light prim in the units in effect: its type's reader in `READERS`."""
        light = UsdLux.LightAPI(prim)
        type_name = prim.GetTypeName()
        path = str(prim.GetPath())
        value = light_intensity(light, self._time, self._diag, color_temperature=self.physical)
        if type_name in DOME_TYPES:
            self._dome(prim, value)
            return
        reader, units = READERS.get(type_name, (None, ()))
        if ("physical" if self.physical else "classic") not in units:
            self._diag.warn(f"light type {type_name or 'unknown'} is not in the model, ignored",
                            path)
            return
        if self.physical:
            # Physical mode (docs/contract.md, "Physical light units").
            self._warn_unmodelled(prim, light)
            if not abs(np.linalg.det(world_from_light[:3, :3])) > 0:
                self._diag.warn("lights with a degenerate (zero-scale) transform are ignored",
                                path)
                return
        count = len(self.kind)
        reader(self, prim, light, value, world_from_light, samples)
        if len(self.kind) > count:
            self._shape(prim, world_from_light)

    def _shape(self, prim, world_from_light) -> None:
        """ShapingAPI on the light just appended: the gate's cone and focus about its emission
        axis (`warpshade.usd.shaping`)."""
        shaping = read_shaping(prim, self._time, self._diag)
        if shaping is None:
            return
        (cutoff, start, focus), tint = shaping
        if not self.axis[-1].any():
            axis = world_from_light[:3, :3] @ [0.0, 0.0, -1.0]
            if not np.linalg.norm(axis) > 0:
                return  # a degenerate transform: no axis (the light is warned about)
            self.axis[-1] = _unit(axis)
        self.gate[-1] |= GATE_SHAPING
        self.shaping[-1] = np.array([cutoff, start, focus])
        self.focus_tint[-1] = tint

    def _sphere(self, prim, light, value, world_from_light, samples) -> None:
        """Classic: a point light at the sphere's centre, Is = `value` (the radius ignored).
        Physical: a sphere of world radius r of radiance L = `value`, or a point light of
        intensity I with treatAsPoint or radius 0."""
        centre = world_from_light[:3, 3]
        if not self.physical:
            self._append(prim, LIGHT_POINT, centre, value)
            return
        radiance = value
        normalize, linear = self._normalize(light), world_from_light[:3, :3]
        sphere = UsdLux.SphereLight(prim)
        radius = _finite(prim, sphere.GetRadiusAttr(), self._time, minimum=0.0)
        scales = np.linalg.norm(linear, axis=0)
        if np.ptp(scales) > SCALE_TOLERANCE * scales.max():
            self._diag.warn("sphere lights under a non-uniform scale are spheres of the "
                            "scales' geometric mean", str(prim.GetPath()))
        world_radius = radius * abs(np.linalg.det(linear)) ** (1.0 / 3.0)
        point = bool(sphere.GetTreatAsPointAttr().Get(self._time)) or world_radius == 0.0
        area = 4.0 * np.pi * world_radius**2
        if point:
            # The sphere's far field: radiant intensity I = L·π·r² (L/(4π r²) · π r² = L/4
            # when normalized, the limit of a normalized sphere as r → 0).
            intensity = radiance / 4.0 if normalize else radiance * np.pi * world_radius**2
            if not intensity.any():
                self._diag.warn("sphere lights of radius 0 without normalize deliver no light",
                                str(prim.GetPath()))
            self._append(prim, LIGHT_POINT, centre, self._clamp(prim, intensity))
            return
        if normalize:
            radiance = radiance / area
        self._append(prim, LIGHT_SPHERE, centre, self._clamp(prim, radiance), size=world_radius,
                     samples=samples)

    def _rect(self, prim, light, value, world_from_light, samples) -> None:
        """Classic: a point light at its centre lighting its −Z side (`_one_sided_point`).
        Physical: a one-sided rectangle of radiance `value` (see `_area`)."""
        if not self.physical:
            self._one_sided_point(prim, value, world_from_light)
            return
        self._area(prim, "RectLight", light, value, world_from_light, samples)

    def _disk(self, prim, light, value, world_from_light, samples) -> None:
        """Classic: as a rect. Physical: a one-sided disk of radiance `value` (see `_area`)."""
        if not self.physical:
            self._one_sided_point(prim, value, world_from_light)
            return
        self._area(prim, "DiskLight", light, value, world_from_light, samples)

    def _one_sided_point(self, prim, value, world_from_light) -> None:
        """Classic rect and disk lights: a point light of Is = `value` at the centre, lighting
        only the half-space the light's local −Z axis points into (bounded by its XY plane)."""
        linear = world_from_light[:3, :3]
        normal = np.cross(linear[:, 0], linear[:, 1])
        down = linear @ [0.0, 0.0, -1.0]
        if not np.linalg.norm(normal) > 0:
            self._diag.warn("rect and disk lights with a degenerate transform are ignored",
                            str(prim.GetPath()))
            return
        normal = _unit(normal if np.dot(normal, down) >= 0 else -normal)
        self._append(prim, LIGHT_POINT, world_from_light[:3, 3], value, gate=GATE_SIDE,
                     axis=normal)

    def _cylinder(self, prim, light, value, world_from_light, samples) -> None:
        """Classic: a point light at its centre, Is = `value`. Physical: the side surface of
        radiance `value` around its local X axis (length, radius), emitting outwards; the
        area that `normalize` divides by is summed over the circumference."""
        centre = world_from_light[:3, 3]
        if not self.physical:
            self._append(prim, LIGHT_POINT, centre, value)
            return
        cylinder = UsdLux.CylinderLight(prim)
        length = _finite(prim, cylinder.GetLengthAttr(), self._time, minimum=0.0)
        radius = _finite(prim, cylinder.GetRadiusAttr(), self._time, minimum=0.0)
        linear = world_from_light[:3, :3]
        axis = linear @ [length, 0.0, 0.0]
        radial_v, radial_w = linear @ [0.0, radius, 0.0], linear @ [0.0, 0.0, radius]
        phi = 2.0 * np.pi * (np.arange(CYLINDER_AREA_POINTS) + 0.5) / CYLINDER_AREA_POINTS
        tangents = 2.0 * np.pi * (np.cos(phi)[:, None] * radial_w
                                  - np.sin(phi)[:, None] * radial_v)
        area = float(np.linalg.norm(np.cross(tangents, axis), axis=1).mean())
        if not area > 0:
            self._diag.warn("cylinder lights of zero area deliver no light, ignored",
                            str(prim.GetPath()))
            return
        radiance = value / area if self._normalize(light) else value
        self._append(prim, LIGHT_CYLINDER, centre, self._clamp(prim, radiance), axis_u=axis,
                     axis_v=radial_v, axis_w=radial_w, size=area, samples=samples)

    def _area(self, prim, type_name, light, radiance, world_from_light, samples) -> None:
        """A rect or disk light: world edge vectors or semi-axes, emitting along local −Z."""
        normalize, linear = self._normalize(light), world_from_light[:3, :3]
        centre = world_from_light[:3, 3]
        if type_name == "RectLight":
            rect = UsdLux.RectLight(prim)
            width = _finite(prim, rect.GetWidthAttr(), self._time, minimum=0.0)
            height = _finite(prim, rect.GetHeightAttr(), self._time, minimum=0.0)
            axis_u, axis_v = linear @ [width, 0.0, 0.0], linear @ [0.0, height, 0.0]
            area = np.linalg.norm(np.cross(axis_u, axis_v))
            kind = LIGHT_RECT
            texture = rect.GetTextureFileAttr().Get(self._time)
            if texture is not None and (getattr(texture, "path", None)
                                        or not isinstance(texture, Sdf.AssetPath)):
                self._diag.warn("rect light textures are ignored (uniform radiance)",
                                str(prim.GetPath()))
        else:
            radius = _finite(prim, UsdLux.DiskLight(prim).GetRadiusAttr(), self._time,
                             minimum=0.0)
            axis_u, axis_v = linear @ [radius, 0.0, 0.0], linear @ [0.0, radius, 0.0]
            area = np.pi * np.linalg.norm(np.cross(axis_u, axis_v))
            kind = LIGHT_DISK
        if not area > 0:
            self._diag.warn("rect and disk lights of zero area deliver no light, ignored",
                            str(prim.GetPath()))
            return
        # One-sided: the light emits from the side its local −Z axis points to.
        normal = _unit(np.cross(axis_u, axis_v))
        if np.dot(normal, linear @ [0.0, 0.0, -1.0]) < 0:
            normal = -normal
        if normalize:
            radiance = radiance / area
        self._append(prim, kind, centre, self._clamp(prim, radiance), axis_u=axis_u,
                     axis_v=axis_v, normal=normal, size=area, samples=samples)

    def _distant(self, prim, light, value, world_from_light, samples) -> None:
        """Classic: a distant light along the world +Z axis, Is = `value`. Physical: a cone of
        half-angle angle/2 of radiance `value` (a delta light of irradiance E⊥ at angle 0)."""
        if not self.physical:
            axis = world_from_light[:3, 2]
            norm = np.linalg.norm(axis)
            if not norm > 0:
                self._diag.warn("distant light with a degenerate transform is ignored",
                                str(prim.GetPath()))
                return
            self._append(prim, LIGHT_DISTANT, axis / norm, value)
            return
        radiance = value
        normalize, linear = self._normalize(light), world_from_light[:3, :3]
        angle = _finite(prim, UsdLux.DistantLight(prim).GetAngleAttr(), self._time,
                        minimum=0.0, below=360.0)
        axis = _unit(linear[:, 2])  # towards the light: it shines along its local −Z
        half = np.radians(angle) / 2.0
        one_minus_cos = 2.0 * np.sin(half / 2.0) ** 2  # 1 − cos(half), without cancellation
        # ∫ cosθ dω over the cone, seen from a surface facing the light (the part beyond 90°
        # is below its horizon).
        facing = np.pi * np.sin(min(half, np.pi / 2.0)) ** 2
        u, v = _tangents(axis)
        if np.float32(one_minus_cos) == 0.0:
            # A delta light (or a cone too narrow for float32): irradiance E⊥ on a facing
            # surface, L·∫cosθ dω over the cone (L when normalized).
            irradiance = radiance if normalize else radiance * facing
            if not irradiance.any():
                self._diag.warn("distant lights of angle 0 without normalize deliver no light",
                                str(prim.GetPath()))
            self._append(prim, LIGHT_DISTANT, axis, self._clamp(prim, irradiance),
                         axis_u=u, axis_v=v)
            return
        if normalize:
            radiance = radiance / facing
        self._append(prim, LIGHT_DISTANT, axis, self._clamp(prim, radiance), axis_u=u,
                     axis_v=v, size=one_minus_cos, samples=samples)

    def _normalize(self, light: UsdLux.LightAPI) -> bool:
        return bool(light.GetNormalizeAttr().Get(self._time))

    def _warn_unmodelled(self, prim, light: UsdLux.LightAPI) -> None:
        """What physical mode does not model, once per kind."""
        path = str(prim.GetPath())
        for attr in (light.GetDiffuseAttr(), light.GetSpecularAttr()):
            value = attr.Get(self._time)
            if value is not None and value != 1.0:
                self._diag.warn("light diffuse and specular multipliers are ignored", path)
        if light.GetFiltersRel().GetTargets():
            self._diag.warn("light filters are ignored", path)

    def _clamp(self, prim, value: np.ndarray) -> np.ndarray:
        if np.any(np.abs(value) > FLOAT32_MAX):
            self._diag.warn("light intensities beyond float32 range are clamped to ±3.4e38",
                            str(prim.GetPath()))
            value = np.clip(value, -FLOAT32_MAX, FLOAT32_MAX)
        return value

    def add_headlight(self, camera_z_axis) -> None:
        """A distant light shining along the view (L = the camera's +Z axis), intensity 1 (in
        physical mode irradiance π: a facing Lambertian shows md), casting shadows only with
        --shadows."""
        axis = _unit(np.asarray(camera_z_axis, np.float64))
        u, v = _tangents(axis)
        irradiance = PHYSICAL_HEADLIGHT_IRRADIANCE if self.physical else 1.0
        self._append(None, LIGHT_DISTANT, axis, np.full(3, irradiance), axis_u=u, axis_v=v,
                     path="(headlight)")

    def _casts_shadows(self, prim) -> bool:
        if not prim.HasAPI(UsdLux.ShadowAPI):
            return False
        return bool(UsdLux.ShadowAPI(prim).GetShadowEnableAttr().Get(self._time))

    def build(self, origin) -> Lights:
        """The lights, positions relative to `origin` (see `warpshade.scene`)."""
        ambient = np.clip(self.ambient, -FLOAT32_MAX, FLOAT32_MAX)
        kind = np.asarray(self.kind, np.int32)
        vector = np.asarray(self.vector, np.float64).reshape(-1, 3)
        vector[kind != LIGHT_DISTANT] -= origin

        def rows(values):
            return np.asarray(values, np.float64).reshape(-1, 3).astype(np.float32)

        return Lights(
            kind=kind,
            vector=vector.astype(np.float32),
            intensity=rows(self.intensity),
            shadowed=np.asarray(self.shadowed, np.int32),
            ambient=ambient.astype(np.float32),
            prim_paths=self.paths,
            physical=self.physical,
            axis_u=rows(self.axis_u),
            axis_v=rows(self.axis_v),
            normal=rows(self.normal),
            size=np.asarray(self.size, np.float32),
            samples=np.asarray(self.samples, np.int32),
            light_samples=self.light_samples,
            axis_w=rows(self.axis_w),
            gate=np.asarray(self.gate, np.int32),
            axis=rows(self.axis),
            shaping=rows(self.shaping),
            focus_tint=rows(self.focus_tint),
        )


# The UsdLux types in the model (DomeLights add to Ia in both units): each one's reader and the
# units that read it. Adding a light type adds its reader and its line here, and its sampling
# in `warpshade.lights`.
READERS = {
    "SphereLight": (LightCollector._sphere, ("classic", "physical")),
    "DistantLight": (LightCollector._distant, ("classic", "physical")),
    "RectLight": (LightCollector._rect, ("classic", "physical")),
    "DiskLight": (LightCollector._disk, ("classic", "physical")),
    "CylinderLight": (LightCollector._cylinder, ("classic", "physical")),
}
