"""Lights as the kernels see them (how UsdLux prims become these is `warpshade.usd.lights`).

Classic mode: point and distant lights with intensity Is, and the ambient Ia; no light falls off
with distance (docs/contract.md, "Lights").

Physical mode (docs/contract.md, "Physical light units"): each light sample carries the
irradiance E it delivers to the shaded point, with inverse-square falloff and the cosines at both
ends; area lights are sampled on an nx × ny stratified grid:
- point (treatAsPoint): E = I·max(0, N·L)/d²;
- sphere: uniform in the solid angle Ω of the cap seen from the point, E_i = L·max(0, N·ω)·Ω;
- rect, disk: uniform in area A, E_i = L·max(0, N·ω)·max(0, −ω·n_light)·A/r²;
- distant: uniform in the cone's solid angle Ω, E_i = L·max(0, N·ω)·Ω (angle 0: E = E⊥·N·L).
The caller averages the samples of a light (each E_i counts 1/samples).
"""
from __future__ import annotations

import math

import warp as wp

from .runtime import DEVICE
from .scene import LIGHT_DISTANT, LIGHT_POINT, LIGHT_RECT, LIGHT_SPHERE, Lights

# Shadow rays towards a distant light are unbounded.
UNBOUNDED = 1.0e30
TWO_PI = 2.0 * math.pi


@wp.struct
class LightData:
    count: int
    kind: wp.array(dtype=wp.int32)
    vector: wp.array(dtype=wp.vec3)      # point: world position; distant: unit vector to light
    intensity: wp.array(dtype=wp.vec3)   # Is per channel (physical: I, E⊥ or L, see scene.Lights)
    shadowed: wp.array(dtype=wp.int32)
    ambient: wp.vec3                     # Ia per channel
    # Physical mode only (see scene.Lights):
    axis_u: wp.array(dtype=wp.vec3)      # rect edge / disk semi-axis / distant tangent
    axis_v: wp.array(dtype=wp.vec3)
    normal: wp.array(dtype=wp.vec3)      # rect, disk: unit emission direction
    size: wp.array(dtype=wp.float32)     # sphere radius; distant 1 − cos(angle/2); rect, disk area
    samples: wp.array(dtype=wp.int32)    # light samples per shaded point
    strata: wp.array(dtype=wp.int32)     # nx of the samples' nx × ny grid


@wp.struct
class LightSample:
    direction: wp.vec3  # unit L, from the point towards the light
    distance: float     # to the light; UNBOUNDED for distant lights


@wp.func
def sample_light(lights: LightData, k: int, p: wp.vec3) -> LightSample:
    """L and the distance to light `k` as seen from world point `p`."""
    s = LightSample()
    if lights.kind[k] == LIGHT_POINT:
        to_light = lights.vector[k] - p
        s.distance = wp.length(to_light)
        s.direction = to_light / s.distance
    else:
        s.direction = lights.vector[k]
        s.distance = UNBOUNDED
    return s


@wp.struct
class IrradianceSample:
    direction: wp.vec3   # unit ω, from the point towards the sampled point of the light
    position: wp.vec3    # the sampled point on the light (distant: unused)
    bounded: int         # 1: the shadow ray ends at `position`; 0: unbounded (distant)
    irradiance: wp.vec3  # E_i, before the 1/samples average


@wp.func
def _cone_direction(axis: wp.vec3, u: wp.vec3, v: wp.vec3, one_minus_cos: float, u1: float,
                    u2: float) -> wp.vec3:
    """A direction uniform in solid angle over the cone of half-angle θ₀ around the unit `axis`
    (u, v, axis orthonormal), 1 − cos θ₀ given: cos θ = 1 − u1·(1 − cos θ₀), φ = 2π·u2."""
    a = u1 * one_minus_cos                           # 1 − cos θ, without cancellation
    sin_theta = wp.sqrt(wp.max(0.0, a * (2.0 - a)))  # sin²θ = (1 − cos θ)(1 + cos θ)
    phi = float(TWO_PI) * u2
    return (1.0 - a) * axis + sin_theta * (wp.cos(phi) * u + wp.sin(phi) * v)


@wp.func
def _basis_u(axis: wp.vec3) -> wp.vec3:
    """A unit vector perpendicular to the unit `axis`."""
    helper = wp.vec3(1.0, 0.0, 0.0)
    if wp.abs(axis[0]) >= 0.9:
        helper = wp.vec3(0.0, 1.0, 0.0)
    return wp.normalize(wp.cross(helper, axis))


@wp.func
def sample_irradiance(lights: LightData, k: int, p: wp.vec3, n: wp.vec3, u1: float,
                      u2: float) -> IrradianceSample:
    """One sample of the irradiance light `k` delivers to the point `p` of unit normal `n`
    (physical mode), at (u1, u2) in [0, 1)²."""
    s = IrradianceSample()
    s.bounded = 1
    s.irradiance = wp.vec3(0.0)
    kind = lights.kind[k]
    centre = lights.vector[k]
    if kind == LIGHT_POINT:
        # Inverse square: E = I·cosθ/d².
        to_light = centre - p
        d2 = wp.dot(to_light, to_light)
        s.direction = to_light / wp.sqrt(d2)
        s.position = centre
        s.irradiance = lights.intensity[k] * (wp.max(0.0, wp.dot(n, s.direction)) / d2)
    elif kind == LIGHT_DISTANT:
        s.bounded = 0
        s.position = p
        one_minus_cos = lights.size[k]
        if one_minus_cos == 0.0:
            # A delta light of irradiance E⊥ on a facing surface.
            s.direction = centre
            s.irradiance = lights.intensity[k] * wp.max(0.0, wp.dot(n, centre))
        else:
            # Uniform over the cone of solid angle Ω = 2π(1 − cos θ₀): E_i = L·cosθ·Ω.
            s.direction = _cone_direction(centre, lights.axis_u[k], lights.axis_v[k],
                                          one_minus_cos, u1, u2)
            omega = float(TWO_PI) * one_minus_cos
            s.irradiance = lights.intensity[k] * (wp.max(0.0, wp.dot(n, s.direction)) * omega)
    elif kind == LIGHT_SPHERE:
        to_centre = centre - p
        d2 = wp.dot(to_centre, to_centre)
        radius = lights.size[k]
        r2 = radius * radius
        s.direction = n
        s.position = centre
        if d2 > r2:  # one-sided: nothing reaches a point inside the sphere
            # Uniform over the visible cap's cone, sin θmax = r/d:
            # 1 − cos θmax = sin²θmax / (1 + cos θmax), without cancellation for far lights.
            d = wp.sqrt(d2)
            axis = to_centre / d
            sin2_max = r2 / d2
            one_minus_cos = sin2_max / (1.0 + wp.sqrt(1.0 - sin2_max))
            u = _basis_u(axis)
            s.direction = _cone_direction(axis, u, wp.cross(axis, u), one_minus_cos, u1, u2)
            omega = float(TWO_PI) * one_minus_cos
            s.irradiance = lights.intensity[k] * (wp.max(0.0, wp.dot(n, s.direction)) * omega)
            # The shadow ray ends where the direction first meets the sphere.
            b = wp.dot(s.direction, to_centre)
            t = b - wp.sqrt(wp.max(0.0, r2 - (d2 - b * b)))
            s.position = p + t * s.direction
    else:
        # Rect (u1, u2 across the edges) or disk (radius √u1, angle 2π·u2), uniform in area.
        if kind == LIGHT_RECT:
            q = centre + (u1 - 0.5) * lights.axis_u[k] + (u2 - 0.5) * lights.axis_v[k]
        else:
            rho = wp.sqrt(u1)
            phi = float(TWO_PI) * u2
            q = centre + (rho * wp.cos(phi)) * lights.axis_u[k] \
                + (rho * wp.sin(phi)) * lights.axis_v[k]
        w = q - p
        r2 = wp.dot(w, w)
        s.direction = w / wp.sqrt(r2)
        s.position = q
        # E_i = L·cosθ·cosθ'·A/r², cosθ' at the light (it emits along `normal` only).
        cos_light = wp.max(0.0, -wp.dot(s.direction, lights.normal[k]))
        s.irradiance = lights.intensity[k] * (wp.max(0.0, wp.dot(n, s.direction)) * cos_light
                                              * lights.size[k] / r2)
    return s


def stratification(count: int) -> tuple[int, int]:
    """Grid (nx, ny), nx·ny = count, nx the largest divisor of count not above √count (pixel
    samples and light samples alike)."""
    nx = max(d for d in range(1, math.isqrt(count) + 1) if count % d == 0)
    return nx, count // nx


def light_data(lights: Lights) -> LightData:
    data = LightData()
    data.count = lights.count
    data.kind = wp.array(lights.kind, dtype=wp.int32, device=DEVICE)
    data.vector = wp.array(lights.vector, dtype=wp.vec3, device=DEVICE)
    data.intensity = wp.array(lights.intensity, dtype=wp.vec3, device=DEVICE)
    data.shadowed = wp.array(lights.shadowed, dtype=wp.int32, device=DEVICE)
    data.ambient = wp.vec3(*[float(c) for c in lights.ambient])
    data.axis_u = wp.array(lights.axis_u, dtype=wp.vec3, device=DEVICE)
    data.axis_v = wp.array(lights.axis_v, dtype=wp.vec3, device=DEVICE)
    data.normal = wp.array(lights.normal, dtype=wp.vec3, device=DEVICE)
    data.size = wp.array(lights.size, dtype=wp.float32, device=DEVICE)
    data.samples = wp.array(lights.samples, dtype=wp.int32, device=DEVICE)
    data.strata = wp.array([stratification(int(c))[0] for c in lights.samples],
                           dtype=wp.int32, device=DEVICE)
    return data
