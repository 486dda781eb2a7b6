"""Analytic gprims, intersected exactly in object space: one file per shape, behind one
interface that the kernels dispatch on by `scene.Shapes.kind`.

A shape file defines
- `KIND`, its `scene.SHAPE_*` value;
- `intersect(o, d, size, t_min, t_max) -> float`: the nearest t in (t_min, t_max) where the
  object-space ray o + t·d meets the surface, else t_max;
- `normal(p, size) -> wp.vec3`: the outward object-space normal at the surface point p (any
  length: it is normalized in world space).
`size` is the shape's one parameter (`scene.Shapes.size`); its other dimensions fold into
object_from_world. Adding a shape adds its file and its line in `SHAPES`.

The world ray is taken into object space by the shape's object_from_world matrix without
normalizing the direction, so the ray parameter t is the same world distance in both spaces.
"""
from __future__ import annotations

import warp as wp

from . import cube, sphere
from .base import outward_world_normal

# The registered shapes, each tested against its kind.
SHAPES = (
    sphere,
    cube,
)


@wp.func
def intersect_shape(kind: int, object_from_world: wp.mat44, size: float, o_world: wp.vec3,
                    d_world: wp.vec3, t_min: float, t_max: float) -> float:
    """Nearest t in (t_min, t_max) where the world ray meets one shape, else t_max."""
    o = wp.transform_point(object_from_world, o_world)
    d = wp.transform_vector(object_from_world, d_world)
    t = t_max
    for i in range(wp.static(len(SHAPES))):
        if kind == wp.static(SHAPES[i].KIND):
            t = wp.static(SHAPES[i].intersect)(o, d, size, t_min, t_max)
    return t


@wp.func
def shape_normal(kind: int, object_from_world: wp.mat44, size: float, o_world: wp.vec3,
                 d_world: wp.vec3, t: float) -> wp.vec3:
    """Unit outward world normal where the world ray meets the shape at t."""
    o = wp.transform_point(object_from_world, o_world)
    d = wp.transform_vector(object_from_world, d_world)
    p = o + t * d
    n = wp.vec3(0.0)
    for i in range(wp.static(len(SHAPES))):
        if kind == wp.static(SHAPES[i].KIND):
            n = wp.static(SHAPES[i].normal)(p, size)
    return outward_world_normal(object_from_world, n)
