"""Acceleration structures and ray queries: one `wp.Mesh` (a BVH over every triangle) and a
`wp.Bvh` over the world bounds of the analytic shapes.

Two queries, two names (pbrt's Intersect / IntersectP): `closest_hit` for camera rays and
`occluded` (any hit, stops at the first occluder) for shadow rays. Both are generated per scene
feature set, so a scene without triangles or without shapes never tests them.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import warp as wp

from .runtime import DEVICE
from .scene import Scene
from .shapes import intersect_shape

BVH_CONSTRUCTOR = "sah"


@wp.struct
class GeometryData:
    mesh: wp.uint64
    normals: wp.array(dtype=wp.vec3)          # shading normals
    normal_index: wp.array(dtype=wp.int32)    # 3 per triangle, into normals
    tri_material: wp.array(dtype=wp.int32)
    tri_double_sided: wp.array(dtype=wp.int32)
    tri_prim: wp.array(dtype=wp.int32)
    tri_instance: wp.array(dtype=wp.int32)
    uvs: wp.array(dtype=wp.vec2)              # texture coordinates
    uv_index: wp.array(dtype=wp.int32)        # 3 per triangle, into uvs
    colors: wp.array(dtype=wp.vec3)           # displayColor values
    color_index: wp.array(dtype=wp.int32)     # 3 per triangle, into colors
    shape_bvh: wp.uint64
    shape_kind: wp.array(dtype=wp.int32)
    shape_object_from_world: wp.array(dtype=wp.mat44)
    shape_size: wp.array(dtype=wp.float32)
    shape_material: wp.array(dtype=wp.int32)
    shape_double_sided: wp.array(dtype=wp.int32)
    shape_prim: wp.array(dtype=wp.int32)
    shape_instance: wp.array(dtype=wp.int32)


@wp.struct
class Hit:
    found: int
    t: float
    ng: wp.vec3        # unit geometric normal, front side
    n: wp.vec3         # unit shading normal
    material: int
    double_sided: int
    prim: int          # index into Scene.prim_paths
    instance: int      # PointInstancer instance index, -1 outside instancers
    face: int          # triangle index, −1 for analytic shapes
    u: float           # barycentrics (wp.mesh_eval_position's): p = u·p0 + v·p1 + (1−u−v)·p2
    v: float


@dataclasses.dataclass(frozen=True)
class TraceFeatures:
    """What the tracer must test; each flag is a compile-time constant of the kernels."""

    triangles: bool
    shapes: bool
    smooth: bool  # some triangles carry interpolated normals


class Geometry:
    """Owns the Warp arrays and BVHs for a scene's geometry (keep it alive while tracing)."""

    def __init__(self, scene: Scene, bvh_constructor: str = BVH_CONSTRUCTOR):
        self.bvh_constructor = bvh_constructor
        self.data = GeometryData()
        self.mesh = None
        self._indices_host = None
        self._points_host = None
        self.update(scene)

    def update(self, scene: Scene) -> str:
        """Take the geometry of `scene` (the next frame of the same stage, say). The triangle
        BVH is kept when the triangles are the same, refitted when only points moved, and
        rebuilt when the topology changed. Returns "built", "kept", "refit" or "rebuilt"."""
        tris, shapes = scene.triangles, scene.shapes
        features = TraceFeatures(triangles=tris.count > 0, shapes=shapes.count > 0,
                                 smooth=tris.count > 0 and not tris.flat)
        data = self.data
        arr = lambda a, dtype: wp.array(a, dtype=dtype, device=DEVICE)  # noqa: E731
        same_topology = (self.mesh is not None and tris.count > 0
                         and np.array_equal(self._indices_host, tris.indices))
        if same_topology and np.array_equal(self._points_host, tris.points):
            action = "kept"
        elif same_topology:
            self._points.assign(tris.points)
            self.mesh.refit()
            action = "refit"
        else:
            action = "rebuilt" if self._indices_host is not None else "built"
            self.mesh = None
            if tris.count:
                self._points = arr(tris.points, wp.vec3)
                self._indices = arr(tris.indices.ravel(), wp.int32)
                self.mesh = wp.Mesh(points=self._points, indices=self._indices,
                                    bvh_constructor=self.bvh_constructor)
                data.mesh = self.mesh.id
        self._indices_host, self._points_host = tris.indices, tris.points
        data.normals = arr(tris.normals, wp.vec3)
        data.normal_index = arr(tris.normal_index.ravel(), wp.int32)
        data.tri_material = arr(tris.material, wp.int32)
        data.tri_double_sided = arr(tris.double_sided, wp.int32)
        data.uvs = arr(tris.uvs, wp.vec2)
        data.uv_index = arr(tris.uv_index.ravel(), wp.int32)
        data.colors = arr(tris.colors, wp.vec3)
        data.color_index = arr(tris.color_index.ravel(), wp.int32)
        data.tri_prim = arr(tris.prim, wp.int32)
        data.tri_instance = arr(tris.instance, wp.int32)
        if shapes.count:  # a BVH over a few boxes: rebuilt every time, it costs microseconds
            self._lower = arr(shapes.lower, wp.vec3)
            self._upper = arr(shapes.upper, wp.vec3)
            self.shape_bvh = wp.Bvh(self._lower, self._upper)
            data.shape_bvh = self.shape_bvh.id
        data.shape_kind = arr(shapes.kind, wp.int32)
        data.shape_object_from_world = arr(shapes.object_from_world, wp.mat44)
        data.shape_size = arr(shapes.size, wp.float32)
        data.shape_material = arr(shapes.material, wp.int32)
        data.shape_double_sided = arr(shapes.double_sided, wp.int32)
        data.shape_prim = arr(shapes.prim, wp.int32)
        data.shape_instance = arr(shapes.instance, wp.int32)
        self.features = features
        return action


def make_queries(features: TraceFeatures):
    """Build (closest_hit, occluded) Warp functions specialised for `features`."""
    TRIANGLES, SHAPES, SMOOTH = features.triangles, features.shapes, features.smooth

    @wp.func
    def closest_hit(g: GeometryData, origin: wp.vec3, direction: wp.vec3, t_max: float) -> Hit:
        """Closest surface along the ray in (0, t_max); hit.found = 0 if none."""
        hit = Hit()
        hit.found = 0
        hit.t = t_max
        hit.face = -1
        if wp.static(TRIANGLES):
            q = wp.mesh_query_ray(g.mesh, origin, direction, t_max)
            if q.result:
                hit.found = 1
                hit.t = q.t
                hit.ng = q.normal
                hit.n = q.normal
                if wp.static(SMOOTH):
                    # Barycentrics as wp.mesh_eval_position: p = u·p0 + v·p1 + (1−u−v)·p2.
                    base = q.face * 3
                    n = (q.u * g.normals[g.normal_index[base]]
                         + q.v * g.normals[g.normal_index[base + 1]]
                         + (1.0 - q.u - q.v) * g.normals[g.normal_index[base + 2]])
                    hit.n = wp.normalize(n)
                hit.material = g.tri_material[q.face]
                hit.double_sided = g.tri_double_sided[q.face]
                hit.prim = g.tri_prim[q.face]
                hit.instance = g.tri_instance[q.face]
                hit.face = q.face
                hit.u = q.u
                hit.v = q.v
        if wp.static(SHAPES):
            query = wp.bvh_query_ray(g.shape_bvh, origin, direction)
            index = int(0)
            while wp.bvh_query_next(query, index, hit.t):
                s = intersect_shape(g.shape_kind[index], g.shape_object_from_world[index],
                                    g.shape_size[index], origin, direction, 0.0, hit.t)
                if s.t < hit.t:
                    hit.found = 1
                    hit.t = s.t
                    hit.ng = s.normal
                    hit.n = s.normal
                    hit.material = g.shape_material[index]
                    hit.double_sided = g.shape_double_sided[index]
                    hit.prim = g.shape_prim[index]
                    hit.instance = g.shape_instance[index]
                    hit.face = -1
        return hit

    @wp.func
    def occluded(g: GeometryData, origin: wp.vec3, direction: wp.vec3, t_max: float) -> bool:
        """Whether any surface lies along the ray in (0, t_max)."""
        if wp.static(TRIANGLES):
            if wp.mesh_query_ray_anyhit(g.mesh, origin, direction, t_max):
                return True
        if wp.static(SHAPES):
            query = wp.bvh_query_ray(g.shape_bvh, origin, direction)
            index = int(0)
            while wp.bvh_query_next(query, index, t_max):
                s = intersect_shape(g.shape_kind[index], g.shape_object_from_world[index],
                                    g.shape_size[index], origin, direction, 0.0, t_max)
                if s.t < t_max:
                    return True
        return False

    return closest_hit, occluded
