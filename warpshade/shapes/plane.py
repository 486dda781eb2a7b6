"""UsdGeom.Plane: the rectangle |x| ≤ half_x, |y| ≤ half_y in the object plane z = 0, facing +Z
(params: half_x, half_y; the reader puts the schema's width and length on them)."""
from __future__ import annotations

import numpy as np
import warp as wp

from ..scene import SHAPE_PLANE
from .base import nearer

KIND = SHAPE_PLANE
# The box is given this thickness (a fraction of its larger half side) so that the shape BVH
# never holds a flat box, whose slab test a ray in its plane could pass or fail by rounding.
BOX_THICKNESS = 1.0e-4


def bounds(params) -> tuple[np.ndarray, np.ndarray]:
    """Object-space box (lower, upper): the rectangle, BOX_THICKNESS thick."""
    pad = BOX_THICKNESS * max(params[0], params[1])
    return np.array([-params[0], -params[1], -pad]), np.array([params[0], params[1], pad])


@wp.func
def intersect(o: wp.vec3, d: wp.vec3, params: wp.vec4, t_min: float, t_max: float) -> float:
    """Nearest t in (t_min, t_max) where o + t·d meets the rectangle, else t_max."""
    t = -o[2] / d[2]
    t_hit = t_max
    if wp.abs(o[0] + t * d[0]) <= params[0] and wp.abs(o[1] + t * d[1]) <= params[1]:
        t_hit = nearer(t_max, t, t_min)
    return t_hit


@wp.func
def normal(p: wp.vec3, params: wp.vec4) -> wp.vec3:
    """The front normal, +Z."""
    return wp.vec3(0.0, 0.0, 1.0)
