"""What every shape file shares: the choice between a ray's entry and exit, and the way a
normal goes from object to world space."""
from __future__ import annotations

import warp as wp


@wp.func
def first_in_range(near: float, far: float, t_min: float, t_max: float) -> float:
    """The entry `near` if it lies in (t_min, t_max), else the exit `far` if it does (the ray
    starts inside the shape), else t_max (no hit)."""
    t_hit = t_max
    if near > t_min and near < t_max:
        t_hit = near
    elif far > t_min and far < t_max:
        t_hit = far
    return t_hit


@wp.func
def outward_world_normal(object_from_world: wp.mat44, n_object: wp.vec3) -> wp.vec3:
    """The unit world normal of object-space normal `n_object`: the inverse transpose of
    world_from_object, which is the transpose of object_from_world's linear part."""
    linear = wp.mat33(object_from_world[0, 0], object_from_world[0, 1], object_from_world[0, 2],
                      object_from_world[1, 0], object_from_world[1, 1], object_from_world[1, 2],
                      object_from_world[2, 0], object_from_world[2, 1], object_from_world[2, 2])
    return wp.normalize(wp.transpose(linear) * n_object)
