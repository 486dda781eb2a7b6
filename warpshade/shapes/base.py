"""What every shape file shares: the choice between a ray's entry and exit, the roots of the
ray's quadratic, and the way a normal goes from object to world space."""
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
def nearer(t_hit: float, t: float, t_min: float) -> float:
    """t if it lies in (t_min, t_hit), else t_hit: one candidate of a shape made of parts."""
    if t > t_min and t < t_hit:
        return t
    return t_hit


@wp.func
def quadratic_roots(a: float, b: float, c: float) -> wp.vec3:
    """The roots of a·t² + 2b·t + c = 0 as (found, smaller, larger), found 1.0 or 0.0. Stable
    form: q = −(b + sign(b)·√disc), t = q/a and c/q, so a = 0 (a ray along a cone's side line)
    leaves the one root c/q = −c/2b and an infinite one."""
    disc = b * b - a * c
    roots = wp.vec3(0.0)
    if disc >= 0.0:
        q = -(b + wp.sign(b) * wp.sqrt(disc))
        if b == 0.0:
            q = -wp.sqrt(disc)
        if q != 0.0:
            t0 = q / a
            t1 = c / q
            roots = wp.vec3(1.0, wp.min(t0, t1), wp.max(t0, t1))
    return roots


@wp.func
def outward_world_normal(object_from_world: wp.mat44, n_object: wp.vec3) -> wp.vec3:
    """The unit world normal of object-space normal `n_object`: the inverse transpose of
    world_from_object, which is the transpose of object_from_world's linear part."""
    linear = wp.mat33(object_from_world[0, 0], object_from_world[0, 1], object_from_world[0, 2],
                      object_from_world[1, 0], object_from_world[1, 1], object_from_world[1, 2],
                      object_from_world[2, 0], object_from_world[2, 1], object_from_world[2, 2])
    return wp.normalize(wp.transpose(linear) * n_object)
