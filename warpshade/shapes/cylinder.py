"""UsdGeom.Cylinder, Cone and Cylinder_1: the truncated cone about the object Z axis whose
radius goes linearly from `bottom` at z = −half_height to `top` at z = +half_height, closed by
flat caps (params: bottom, top, half_height). A cylinder has bottom = top, a cone top = 0 (its
apex at +half_height).

The side is the quadric x² + y² = r(z)², r(z) = a + b·z (a the mean radius, b the slope),
cut to |z| ≤ half_height; a cap is the disk of its radius in the plane z = ±half_height.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from ..scene import SHAPE_CYLINDER
from .base import nearer, quadratic_roots

KIND = SHAPE_CYLINDER


def bounds(params) -> tuple[np.ndarray, np.ndarray]:
    """Object-space box (lower, upper): the wider end's square over the height."""
    r = max(params[0], params[1])
    return np.array([-r, -r, -params[2]]), np.array([r, r, params[2]])


@wp.func
def side(o: wp.vec3, d: wp.vec3, a: float, b: float, z_lo: float, z_hi: float, t_min: float,
         t_hit: float) -> float:
    """Nearest t in (t_min, t_hit) where o + t·d meets x² + y² = (a + b·z)² with z in
    [z_lo, z_hi] and a + b·z ≥ 0 (not the mirrored nappe past a cone's apex), else t_hit."""
    # r along the ray is k0 + t·k1; the quadratic is |xy(o + t·d)|² − (k0 + t·k1)² = 0.
    k0 = a + b * o[2]
    k1 = b * d[2]
    roots = quadratic_roots(d[0] * d[0] + d[1] * d[1] - k1 * k1,
                            o[0] * d[0] + o[1] * d[1] - k0 * k1,
                            o[0] * o[0] + o[1] * o[1] - k0 * k0)
    if roots[0] != 0.0:
        for i in range(2):
            t = roots[1 + i]
            z = o[2] + t * d[2]
            if z >= z_lo and z <= z_hi and k0 + t * k1 >= 0.0:
                t_hit = nearer(t_hit, t, t_min)
    return t_hit


@wp.func
def cap(o: wp.vec3, d: wp.vec3, z: float, radius: float, t_min: float, t_hit: float) -> float:
    """Nearest t in (t_min, t_hit) where o + t·d meets the disk of `radius` in the plane z,
    else t_hit."""
    t = (z - o[2]) / d[2]
    x = o[0] + t * d[0]
    y = o[1] + t * d[1]
    if x * x + y * y <= radius * radius:
        t_hit = nearer(t_hit, t, t_min)
    return t_hit


@wp.func
def intersect(o: wp.vec3, d: wp.vec3, params: wp.vec4, t_min: float, t_max: float) -> float:
    """Nearest t in (t_min, t_max) where o + t·d meets the side or a cap, else t_max."""
    bottom = params[0]
    top = params[1]
    h = params[2]
    t_hit = side(o, d, 0.5 * (bottom + top), (top - bottom) / (2.0 * h), -h, h, t_min, t_max)
    if bottom > 0.0:
        t_hit = cap(o, d, -h, bottom, t_min, t_hit)
    if top > 0.0:
        t_hit = cap(o, d, h, top, t_min, t_hit)
    return t_hit


@wp.func
def normal(p: wp.vec3, params: wp.vec4) -> wp.vec3:
    """Outward object-space normal at the surface point p: a cap's ±Z where p is nearer that
    cap's plane than the side, else the side's gradient (x, y, −b·r(z))."""
    bottom = params[0]
    top = params[1]
    h = params[2]
    b = (top - bottom) / (2.0 * h)
    r = 0.5 * (bottom + top) + b * p[2]
    rho = wp.sqrt(p[0] * p[0] + p[1] * p[1])
    # Distances to the cap's plane and, along the side's normal, to the side.
    to_cap = h - wp.abs(p[2])
    to_side = wp.abs(rho - r) / wp.sqrt(1.0 + b * b)
    cap_radius = wp.where(p[2] > 0.0, top, bottom)
    n = wp.vec3(p[0], p[1], -b * r)
    if (to_cap < to_side and cap_radius > 0.0) or wp.length_sq(n) == 0.0:
        n = wp.vec3(0.0, 0.0, wp.sign(p[2]))  # a cap (or a cone's apex itself)
    return n
