"""Analytic gprims, intersected exactly in object space: one file per shape, behind one
interface that the kernels dispatch on by `scene.Shapes.kind`.

A shape file defines
- `KIND`, its `scene.SHAPE_*` value;
- `bounds(params) -> (lower, upper)`: its object-space box (NumPy, for the shape BVH);
- `intersect(o, d, params, t_min, t_max) -> float`: the nearest t in (t_min, t_max) where the
  object-space ray o + t·d meets the surface, else t_max;
- `normal(p, params) -> wp.vec3`: the outward object-space normal at the surface point p (any
  length: it is normalized in world space).
`params` (a vec4, `scene.Shapes.params`) holds the shape's dimensions; its axis, placement and
any scale fold into object_from_world. Adding a shape adds its file, its line in `SHAPES` and
its branch in `intersect_shape` and in `shape_normal`.

The two dispatches name each shape's functions rather than looping over `SHAPES` with
`wp.static(SHAPES[i]...)`: Warp hashes the functions such a loop calls only once some module
has generated code through it, so every kernel with shapes took another hash, a second entry in
Warp's kernel cache and a compile, after a process had compiled one kernel with shapes (as
`warpshade warmup` does), and an edit to a shape's functions left the hash of a fresh process
unchanged (tests/renderer/test_kernel_cache.py).

The world ray is taken into object space by the shape's object_from_world matrix without
normalizing the direction, so the ray parameter t is the same world distance in both spaces.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from . import capsule, cube, cylinder, plane, sphere
from .base import outward_world_normal

# The registered shapes, each tested against its kind.
SHAPES = (
    sphere,
    cube,
    cylinder,
    capsule,
    plane,
)
_BY_KIND = {shape.KIND: shape for shape in SHAPES}


def object_bounds(kind: int, params) -> tuple[np.ndarray, np.ndarray]:
    """Object-space box (lower, upper) of a shape of `kind` with `params`."""
    return _BY_KIND[kind].bounds(params)


@wp.func
def intersect_shape(kind: int, object_from_world: wp.mat44, params: wp.vec4, o_world: wp.vec3,
                    d_world: wp.vec3, t_min: float, t_max: float) -> float:
    """Nearest t in (t_min, t_max) where the world ray meets one shape, else t_max."""
    o = wp.transform_point(object_from_world, o_world)
    d = wp.transform_vector(object_from_world, d_world)
    t = t_max
    if kind == sphere.KIND:
        t = sphere.intersect(o, d, params, t_min, t_max)
    if kind == cube.KIND:
        t = cube.intersect(o, d, params, t_min, t_max)
    if kind == cylinder.KIND:
        t = cylinder.intersect(o, d, params, t_min, t_max)
    if kind == capsule.KIND:
        t = capsule.intersect(o, d, params, t_min, t_max)
    if kind == plane.KIND:
        t = plane.intersect(o, d, params, t_min, t_max)
    return t


@wp.func
def shape_normal(kind: int, object_from_world: wp.mat44, params: wp.vec4, o_world: wp.vec3,
                 d_world: wp.vec3, t: float) -> wp.vec3:
    """Unit outward world normal where the world ray meets the shape at t."""
    o = wp.transform_point(object_from_world, o_world)
    d = wp.transform_vector(object_from_world, d_world)
    p = o + t * d
    n = wp.vec3(0.0)
    if kind == sphere.KIND:
        n = sphere.normal(p, params)
    if kind == cube.KIND:
        n = cube.normal(p, params)
    if kind == cylinder.KIND:
        n = cylinder.normal(p, params)
    if kind == capsule.KIND:
        n = capsule.normal(p, params)
    if kind == plane.KIND:
        n = plane.normal(p, params)
    return outward_world_normal(object_from_world, n)
