"""UsdGeom.Sphere: the sphere |p| = radius about the object origin (`size` is the radius)."""
from __future__ import annotations

import warp as wp

from ..scene import SHAPE_SPHERE
from .base import first_in_range

KIND = SHAPE_SPHERE


@wp.func
def intersect(o: wp.vec3, d: wp.vec3, radius: float, t_min: float, t_max: float) -> float:
    """Nearest t in (t_min, t_max) where o + t·d meets the sphere |p| = radius, else t_max."""
    a = wp.dot(d, d)
    b = wp.dot(o, d)
    c = wp.dot(o, o) - radius * radius
    disc = b * b - a * c
    t_hit = t_max
    if disc >= 0.0 and a > 0.0:
        # Numerically stable roots: q = −(b + sign(b)·√disc), t = q/a and c/q.
        q = -(b + wp.sign(b) * wp.sqrt(disc))
        if b == 0.0:
            q = -wp.sqrt(disc)
        t0 = q / a
        t1 = t0
        if q != 0.0:
            t1 = c / q
        t_hit = first_in_range(wp.min(t0, t1), wp.max(t0, t1), t_min, t_max)
    return t_hit


@wp.func
def normal(p: wp.vec3, radius: float) -> wp.vec3:
    """Outward object-space normal at the surface point p (of length radius)."""
    return p
