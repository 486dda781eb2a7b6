"""Analytic gprims intersected exactly in object space: UsdGeom.Sphere and UsdGeom.Cube.

The world ray is taken into object space by the shape's object_from_world matrix without
normalizing the direction, so the ray parameter t is the same world distance in both spaces.
Normals go back to world space by the inverse transpose of world_from_object, which is the
transpose of object_from_world's linear part.
"""
from __future__ import annotations

import warp as wp

from .scene import SHAPE_SPHERE


@wp.struct
class ShapeHit:
    t: float
    normal: wp.vec3  # unit, outward, world space


@wp.func
def _outward_world_normal(object_from_world: wp.mat44, n_object: wp.vec3) -> wp.vec3:
    linear = wp.mat33(object_from_world[0, 0], object_from_world[0, 1], object_from_world[0, 2],
                      object_from_world[1, 0], object_from_world[1, 1], object_from_world[1, 2],
                      object_from_world[2, 0], object_from_world[2, 1], object_from_world[2, 2])
    return wp.normalize(wp.transpose(linear) * n_object)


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
def intersect_sphere(o: wp.vec3, d: wp.vec3, radius: float, t_min: float, t_max: float) -> float:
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
def intersect_cube(o: wp.vec3, d: wp.vec3, half: float, t_min: float, t_max: float) -> float:
    """Nearest t in (t_min, t_max) where o + t·d meets the surface of [−half, half]³ (slabs)."""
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
def cube_normal(p: wp.vec3) -> wp.vec3:
    """Outward object-space normal of the cube face that p lies on (the dominant axis)."""
    ax = wp.abs(p[0])
    ay = wp.abs(p[1])
    az = wp.abs(p[2])
    n = wp.vec3(0.0, 0.0, wp.sign(p[2]))
    if ax >= ay and ax >= az:
        n = wp.vec3(wp.sign(p[0]), 0.0, 0.0)
    elif ay >= az:
        n = wp.vec3(0.0, wp.sign(p[1]), 0.0)
    return n


@wp.func
def intersect_shape(kind: int, object_from_world: wp.mat44, size: float, o_world: wp.vec3,
                    d_world: wp.vec3, t_min: float, t_max: float) -> ShapeHit:
    """Closest hit of a world ray with one shape in (t_min, t_max); hit.t = t_max if none."""
    o = wp.transform_point(object_from_world, o_world)
    d = wp.transform_vector(object_from_world, d_world)
    hit = ShapeHit()
    if kind == SHAPE_SPHERE:
        hit.t = intersect_sphere(o, d, size, t_min, t_max)
    else:
        hit.t = intersect_cube(o, d, size, t_min, t_max)
    if hit.t < t_max:
        p = o + hit.t * d
        n_object = p
        if kind != SHAPE_SPHERE:
            n_object = cube_normal(p)
        hit.normal = _outward_world_normal(object_from_world, n_object)
    return hit
