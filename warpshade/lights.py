"""Lights as the kernels see them (how UsdLux prims become these is `warpshade.usd.lights`).

Every light answers the shading loop the same question (pbrt's `SampleLi`, Mitsuba's
`sample_direction`): for a shaded point and a point u of the unit square, a `LightSample` — the
direction to the light, where a shadow ray towards it ends, and the weight the material's
coefficients multiply. What a light returns depends on the units (a compile-time choice,
`light_sampler`); the loop that uses it does not.

Classic mode (docs/contract.md, "Lights"): point and distant lights are delta lights with one
sample of weight Is, no falloff with distance; the receiver's cosine max(0, N·L) is left to the
diffuse term.

Physical mode (docs/contract.md, "Physical light units"): each sample carries the irradiance E
it delivers to the shaded point, with inverse-square falloff and the cosines at both ends; area
lights are sampled on an nx × ny stratified grid (`Lights.samples` per point):
- point (treatAsPoint): E = I·max(0, N·L)/d²;
- sphere: uniform in the solid angle Ω of the cap seen from the point, E_i = L·max(0, N·ω)·Ω;
- rect, disk: uniform in area A, E_i = L·max(0, N·ω)·max(0, −ω·n_light)·A/r²;
- cylinder: uniform in its (length, angle) parameters, E_i = L·max(0, N·ω)·max(0, −ω·n_q)·J/r²,
  J the area the parameter square maps to at the sample (exact under any affine transform);
- distant: uniform in the cone's solid angle Ω, E_i = L·max(0, N·ω)·Ω (angle 0: E = E⊥·N·L).
The sample's weight is then E_i/(π·samples): its share of the light's average, as the radiance
a white Lambertian surface reflects (the cosine is in E_i already).

Gated lights, in both units (docs/contract.md, "Light shaping"): a light's `gate` says what
multiplies its samples' weight besides: the half-space its emitter faces (classic rect and disk
lights, point lights at their centre) and UsdLux.ShapingAPI's cone and focus
(`emission_gate`, which the shading loop applies; a scene without gated lights compiles
without it).

Adding a light type: its sampling here (a branch of the sampler of each units it is read in)
and its reading in `warpshade.usd.lights`.
"""
from __future__ import annotations

import math

import numpy as np
import warp as wp

from .runtime import DEVICE
from .sampling import stratification
from .scene import (GATE_SHAPING, GATE_SIDE, LIGHT_CYLINDER, LIGHT_DISTANT, LIGHT_POINT,
                    LIGHT_RECT, LIGHT_SPHERE, Lights)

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
    axis_u: wp.array(dtype=wp.vec3)      # rect edge / disk semi-axis / distant tangent /
                                         # cylinder length vector
    axis_v: wp.array(dtype=wp.vec3)      # (cylinder: radial semi-axis along local Y)
    axis_w: wp.array(dtype=wp.vec3)      # cylinder: radial semi-axis along local Z
    normal: wp.array(dtype=wp.vec3)      # rect, disk: unit emission direction
    size: wp.array(dtype=wp.float32)     # sphere radius; distant 1 − cos(angle/2); rect, disk area
    samples: wp.array(dtype=wp.int32)    # light samples per shaded point (classic: 1)
    strata: wp.array(dtype=wp.int32)     # nx of the samples' nx × ny grid
    gate: wp.array(dtype=wp.int32)       # GATE_SIDE | GATE_SHAPING bits, 0 for none
    axis: wp.array(dtype=wp.vec3)        # the unit emission axis (world −Z) the gate measures
    shaping: wp.array(dtype=wp.vec3)     # (θ_cutoff, θ_smoothStart, focus), radians
    focus_tint: wp.array(dtype=wp.vec3)


@wp.struct
class LightSample:
    direction: wp.vec3  # unit L (ω), from the shaded point towards the light (its sampled point)
    end: wp.vec3        # where the shadow ray ends when `bounded`: the light or its sampled point
    bounded: int        # 1: the shadow ray ends at `end`; 0: it is unbounded (distant lights)
    weight: wp.vec3     # what md and ms multiply: classic Is; physical E_i/(π·samples)
    cosine: float       # the receiver's cosine the diffuse term applies: classic max(0, N·L);
                        # physical 1 (E_i holds it)


@wp.func
def sample_classic(lights: LightData, k: int, p: wp.vec3, n: wp.vec3, u: wp.vec2) -> LightSample:
    """Light `k` as a delta light seen from world point `p` of unit normal `n` (`u` unused)."""
    s = LightSample()
    s.bounded = 0
    if lights.kind[k] == LIGHT_POINT:
        to_light = lights.vector[k] - p
        distance = wp.length(to_light)
        s.direction = to_light / distance
        s.end = lights.vector[k]
        if distance < UNBOUNDED:
            s.bounded = 1
    else:
        s.direction = lights.vector[k]
    s.weight = lights.intensity[k]
    s.cosine = wp.max(0.0, wp.dot(n, s.direction))
    return s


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
def sample_physical(lights: LightData, k: int, p: wp.vec3, n: wp.vec3,
                    u: wp.vec2) -> LightSample:
    """One sample of the irradiance light `k` delivers to world point `p` of unit normal `n`, at
    u in [0, 1)² (physical mode)."""
    s = LightSample()
    s.bounded = 1
    s.cosine = 1.0
    e = wp.vec3(0.0)  # E_i
    u1 = u[0]
    u2 = u[1]
    kind = lights.kind[k]
    centre = lights.vector[k]
    if kind == LIGHT_POINT:
        # Inverse square: E = I·cosθ/d².
        to_light = centre - p
        d2 = wp.dot(to_light, to_light)
        s.direction = to_light / wp.sqrt(d2)
        s.end = centre
        e = lights.intensity[k] * (wp.max(0.0, wp.dot(n, s.direction)) / d2)
    elif kind == LIGHT_DISTANT:
        s.bounded = 0
        s.end = p
        one_minus_cos = lights.size[k]
        if one_minus_cos == 0.0:
            # A delta light of irradiance E⊥ on a facing surface.
            s.direction = centre
            e = lights.intensity[k] * wp.max(0.0, wp.dot(n, centre))
        else:
            # Uniform over the cone of solid angle Ω = 2π(1 − cos θ₀): E_i = L·cosθ·Ω.
            s.direction = _cone_direction(centre, lights.axis_u[k], lights.axis_v[k],
                                          one_minus_cos, u1, u2)
            omega = float(TWO_PI) * one_minus_cos
            e = lights.intensity[k] * (wp.max(0.0, wp.dot(n, s.direction)) * omega)
    elif kind == LIGHT_SPHERE:
        to_centre = centre - p
        d2 = wp.dot(to_centre, to_centre)
        radius = lights.size[k]
        r2 = radius * radius
        s.direction = n
        s.end = centre
        if d2 > r2:  # one-sided: nothing reaches a point inside the sphere
            # Uniform over the visible cap's cone, sin θmax = r/d:
            # 1 − cos θmax = sin²θmax / (1 + cos θmax), without cancellation for far lights.
            d = wp.sqrt(d2)
            axis = to_centre / d
            sin2_max = r2 / d2
            one_minus_cos = sin2_max / (1.0 + wp.sqrt(1.0 - sin2_max))
            basis = _basis_u(axis)
            s.direction = _cone_direction(axis, basis, wp.cross(axis, basis), one_minus_cos,
                                          u1, u2)
            omega = float(TWO_PI) * one_minus_cos
            e = lights.intensity[k] * (wp.max(0.0, wp.dot(n, s.direction)) * omega)
            # The shadow ray ends where the direction first meets the sphere.
            b = wp.dot(s.direction, to_centre)
            t = b - wp.sqrt(wp.max(0.0, r2 - (d2 - b * b)))
            s.end = p + t * s.direction
    elif kind == LIGHT_CYLINDER:
        # The side surface q = c + (u1 − ½)·a + cos φ·b + sin φ·w, φ = 2π·u2 (world length
        # vector a, radial semi-axes b, w), weighted by the area J = |∂q/∂u1 × ∂q/∂u2| the unit
        # square maps to there: E_i = L·cosθ·cosθ'·J/r², cosθ' at the light (outward only).
        phi = float(TWO_PI) * u2
        radial = wp.cos(phi) * lights.axis_v[k] + wp.sin(phi) * lights.axis_w[k]
        tangent = float(TWO_PI) * (wp.cos(phi) * lights.axis_w[k]
                                   - wp.sin(phi) * lights.axis_v[k])
        q = centre + (u1 - 0.5) * lights.axis_u[k] + radial
        outward = wp.cross(tangent, lights.axis_u[k])
        if wp.dot(outward, radial) < 0.0:
            outward = -outward  # a mirroring transform
        w = q - p
        r2 = wp.dot(w, w)
        s.direction = w / wp.sqrt(r2)
        s.end = q
        # |outward| = J; −ω·outward = cosθ'·J.
        cos_light_area = wp.max(0.0, -wp.dot(s.direction, outward))
        e = lights.intensity[k] * (wp.max(0.0, wp.dot(n, s.direction)) * cos_light_area / r2)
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
        s.end = q
        # E_i = L·cosθ·cosθ'·A/r², cosθ' at the light (it emits along `normal` only).
        cos_light = wp.max(0.0, -wp.dot(s.direction, lights.normal[k]))
        e = lights.intensity[k] * (wp.max(0.0, wp.dot(n, s.direction)) * cos_light
                                   * lights.size[k] / r2)
    # The sample's share of the light's average, then the Lambertian 1/π.
    s.weight = (e * (1.0 / float(lights.samples[k]))) * float(1.0 / math.pi)
    return s


@wp.func
def _smoothstep(edge0: float, edge1: float, x: float) -> float:
    """GLSL's smoothstep; a step at edge1 (0 up to it, 1 beyond) when the edges meet."""
    if edge1 <= edge0:
        if x > edge1:
            return 1.0
        return 0.0
    t = wp.clamp((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@wp.func
def emission_gate(lights: LightData, k: int, p: wp.vec3, s: LightSample) -> wp.vec3:
    """What multiplies light k's sample `s` at world point p (docs/contract.md, "Light
    shaping"), per channel: 0 behind a one-sided emitter's plane (GATE_SIDE); UsdLux.ShapingAPI's
    focus tint and cone (GATE_SHAPING), of the emission direction −ω's angle θ off the axis:
    lerp(focusTint, 1, |cos θ|^focus) · (1 − smoothstep(θ_smoothStart, θ_cutoff, θ))."""
    gate = lights.gate[k]
    axis = lights.axis[k]
    factor = wp.vec3(1.0)
    if (gate & GATE_SIDE) != 0:
        if wp.dot(p - lights.vector[k], axis) <= 0.0:
            return wp.vec3(0.0)
    if (gate & GATE_SHAPING) != 0:
        shaping = lights.shaping[k]
        cos_off = wp.clamp(-wp.dot(s.direction, axis), -1.0, 1.0)
        focus = shaping[2]
        if focus > 0.0:
            ff = wp.pow(wp.abs(cos_off), focus)
            tint = lights.focus_tint[k]
            factor = tint + ff * (wp.vec3(1.0) - tint)
        factor = factor * (1.0 - _smoothstep(shaping[1], shaping[0], wp.acos(cos_off)))
    return factor


def light_sampler(physical: bool):
    """The sampler of the units in effect (classic delta lights, or physical samples), one
    signature: (lights, k, p, n, u) -> LightSample. The shading loop applies `emission_gate`
    to the samples of gated lights."""
    return sample_physical if physical else sample_classic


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
    data.axis_w = wp.array(lights.axis_w, dtype=wp.vec3, device=DEVICE)
    data.normal = wp.array(lights.normal, dtype=wp.vec3, device=DEVICE)
    data.size = wp.array(lights.size, dtype=wp.float32, device=DEVICE)
    # Classic lights are delta lights: one sample each, whatever `samples` holds.
    samples = lights.samples if lights.physical else np.ones(lights.count, np.int32)
    data.samples = wp.array(samples, dtype=wp.int32, device=DEVICE)
    data.gate = wp.array(lights.gate, dtype=wp.int32, device=DEVICE)
    data.axis = wp.array(lights.axis, dtype=wp.vec3, device=DEVICE)
    data.shaping = wp.array(lights.shaping, dtype=wp.vec3, device=DEVICE)
    data.focus_tint = wp.array(lights.focus_tint, dtype=wp.vec3, device=DEVICE)
    data.strata = wp.array([stratification(int(c))[0] for c in samples], dtype=wp.int32,
                           device=DEVICE)
    return data
