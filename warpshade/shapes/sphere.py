"""UsdGeom.Sphere: the sphere |p| = radius about the object origin (params: radius)."""
from __future__ import annotations

import numpy as np
import warp as wp

from ..scene import SHAPE_SPHERE
from .base import first_in_range, quadratic_roots

KIND = SHAPE_SPHERE


def bounds(params) -> tuple[np.ndarray, np.ndarray]:
    """Object-space box (lower, upper) of the sphere."""
    r = params[0]
    return np.array([-r, -r, -r]), np.array([r, r, r])


@wp.func
def intersect(o: wp.vec3, d: wp.vec3, params: wp.vec4, t_min: float, t_max: float) -> float:
    """Nearest t in (t_min, t_max) where o + t·d meets the sphere |p| = radius, else t_max."""
    radius = params[0]
    roots = quadratic_roots(wp.dot(d, d), wp.dot(o, d), wp.dot(o, o) - radius * radius)
    t_hit = t_max
    if roots[0] != 0.0:
        t_hit = first_in_range(roots[1], roots[2], t_min, t_max)
    return t_hit


@wp.func
def normal(p: wp.vec3, params: wp.vec4) -> wp.vec3:
    """Outward object-space normal at the surface point p (of length radius)."""
    return p
