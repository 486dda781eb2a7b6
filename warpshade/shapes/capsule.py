"""UsdGeom.Capsule and Capsule_1: the convex hull of two spheres on the object Z axis, radius
`bottom` about z = −half_height and `top` about z = +half_height (params: bottom, top,
half_height), as USD's capsule mesh generator draws it: each sphere clipped where the line
tangent to both touches it, the two joined by the tangent cone (a cylinder when the radii are
equal). The reader keeps |bottom − top| < 2·half_height (else the hull is the larger sphere).

In the (ρ, z) half-plane the tangent line's outward normal is (cos α, sin α) with
sin α = (bottom − top) / (2·half_height); it touches a sphere of centre z_c and radius r at
z = z_c + r·sin α, and there the side is ρ = r(z) = a + b·z, a = (bottom − half_height·sin α)
/ cos α, b = −tan α.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from ..scene import SHAPE_CAPSULE
from .base import nearer, quadratic_roots
from .cylinder import side

KIND = SHAPE_CAPSULE


def bounds(params) -> tuple[np.ndarray, np.ndarray]:
    """Object-space box (lower, upper): the larger radius across, sphere tip to sphere tip."""
    r = max(params[0], params[1])
    return np.array([-r, -r, -params[2] - params[0]]), np.array([r, r, params[2] + params[1]])


@wp.func
def sphere_part(o: wp.vec3, d: wp.vec3, z_centre: float, radius: float, below: float,
                z_cut: float, t_min: float, t_hit: float) -> float:
    """Nearest t in (t_min, t_hit) where o + t·d meets the sphere about (0, 0, z_centre) on
    its side of the cut (z ≤ z_cut when `below` is 1, z ≥ z_cut when 0), else t_hit."""
    oc = o - wp.vec3(0.0, 0.0, z_centre)
    roots = quadratic_roots(wp.dot(d, d), wp.dot(oc, d), wp.dot(oc, oc) - radius * radius)
    if roots[0] != 0.0:
        for i in range(2):
            t = roots[1 + i]
            z = o[2] + t * d[2]
            if (below != 0.0 and z <= z_cut) or (below == 0.0 and z >= z_cut):
                t_hit = nearer(t_hit, t, t_min)
    return t_hit


@wp.func
def tangent(params: wp.vec4) -> wp.vec4:
    """The tangent cone (a, b, z_lo, z_hi): its radius a + b·z between the tangent circles."""
    bottom = params[0]
    top = params[1]
    h = params[2]
    sin_a = (bottom - top) / (2.0 * h)
    cos_a = wp.sqrt(1.0 - sin_a * sin_a)
    return wp.vec4((bottom - h * sin_a) / cos_a, -sin_a / cos_a, -h + bottom * sin_a,
                   h + top * sin_a)


@wp.func
def intersect(o: wp.vec3, d: wp.vec3, params: wp.vec4, t_min: float, t_max: float) -> float:
    """Nearest t in (t_min, t_max) where o + t·d meets the cone or a sphere cap, else t_max."""
    cone = tangent(params)
    h = params[2]
    t_hit = side(o, d, cone[0], cone[1], cone[2], cone[3], t_min, t_max)
    t_hit = sphere_part(o, d, -h, params[0], 1.0, cone[2], t_min, t_hit)
    t_hit = sphere_part(o, d, h, params[1], 0.0, cone[3], t_min, t_hit)
    return t_hit


@wp.func
def normal(p: wp.vec3, params: wp.vec4) -> wp.vec3:
    """Outward object-space normal at the surface point p: from the sphere's centre below or
    above the tangent circles, the cone's gradient (x, y, −b·r(z)) between them."""
    cone = tangent(params)
    h = params[2]
    n = wp.vec3(p[0], p[1], -cone[1] * (cone[0] + cone[1] * p[2]))
    if p[2] <= cone[2]:
        n = p - wp.vec3(0.0, 0.0, -h)
    elif p[2] >= cone[3]:
        n = p - wp.vec3(0.0, 0.0, h)
    return n
