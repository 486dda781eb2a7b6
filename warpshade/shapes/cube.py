"""UsdGeom.Cube: the axis-aligned cube [−half, half]³ about the object origin (params: half
the edge)."""
from __future__ import annotations

import numpy as np
import warp as wp

from ..scene import SHAPE_CUBE
from .base import first_in_range

KIND = SHAPE_CUBE


def bounds(params) -> tuple[np.ndarray, np.ndarray]:
    """Object-space box (lower, upper): the cube itself."""
    half = params[0]
    return np.array([-half, -half, -half]), np.array([half, half, half])


@wp.func
def intersect(o: wp.vec3, d: wp.vec3, params: wp.vec4, t_min: float, t_max: float) -> float:
    """Nearest t in (t_min, t_max) where o + t·d meets the surface of [−half, half]³ (slabs),
    else t_max."""
    half = params[0]
    t_near = -1.0e38
    t_far = 1.0e38
    for axis in range(3):
        inv = 1.0 / d[axis]
        ta = (-half - o[axis]) * inv
        tb = (half - o[axis]) * inv
        t_near = wp.max(t_near, wp.min(ta, tb))
        t_far = wp.min(t_far, wp.max(ta, tb))
    t_hit = t_max
    if t_far >= t_near:
        t_hit = first_in_range(t_near, t_far, t_min, t_max)
    return t_hit


@wp.func
def normal(p: wp.vec3, params: wp.vec4) -> wp.vec3:
    """Outward object-space normal of the face that the surface point p lies on (the dominant
    axis)."""
    ax = wp.abs(p[0])
    ay = wp.abs(p[1])
    az = wp.abs(p[2])
    n = wp.vec3(0.0, 0.0, wp.sign(p[2]))
    if ax >= ay and ax >= az:
        n = wp.vec3(wp.sign(p[0]), 0.0, 0.0)
    elif ay >= az:
        n = wp.vec3(0.0, wp.sign(p[1]), 0.0)
    return n
