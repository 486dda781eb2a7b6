"""A hit becomes a surface record once (pbrt's `SurfaceInteraction`, Mitsuba's
`compute_surface_interaction`): the point, its geometric and shading normals on the side that
is shaded, its texture coordinates and the material inputs there. Only the closest hit of a
camera ray gets one; the BVH queries (`accel`) stop at (t, kind, primitive, barycentrics).

Triangle attributes are interpolated over the hit's barycentrics as `wp.mesh_eval_position`
weighs the corners: a = u·a0 + v·a1 + (1−u−v)·a2. Normals and sides: docs/contract.md,
"Normals and sides".

Adding a way of reading a surface's colour (a texture, vertex colours, a primvar reader): its
arrays in `SurfaceData` (or `MaterialData`) and its branch in `material inputs` below. The
UsdPreviewSurface inputs that come from textures and primvar readers are evaluated by
`materials.preview_inputs` (the cut-out test of `cutouts` reads the same sources).
"""
from __future__ import annotations

from typing import Any

import numpy as np
import warp as wp

from .accel import (HIT_ROUND_CONE, HIT_SHAPE, HIT_TRIANGLE, GeometryData, Hit, TraceFeatures,
                    device_array)
from .materials import Corners, MaterialData, Primvars, preview_inputs
from .round_cones import piece_color, piece_normal, piece_parameter
from .scene import Scene
from .textures import TextureData


@wp.struct
class SurfaceData:
    """Per-primitive attributes: triangles (world rows first, then the prototypes'), shapes,
    two-level instances."""

    points: wp.array(dtype=wp.vec3)           # world triangles' corners (geometric normals)
    indices: wp.array(dtype=wp.int32)         # 3 per world triangle, into points
    normals: wp.array(dtype=wp.vec3)          # shading normals
    normal_index: wp.array(dtype=wp.int32)    # 3 per triangle, into normals
    primvars: Primvars                        # what material sources read (materials.py)
    colors: wp.array(dtype=wp.vec3)           # displayColor values
    color_index: wp.array(dtype=wp.int32)     # 3 per triangle, into colors
    tri_material: wp.array(dtype=wp.int32)
    tri_double_sided: wp.array(dtype=wp.int32)
    tri_prim: wp.array(dtype=wp.int32)
    tri_instance: wp.array(dtype=wp.int32)
    shape_material: wp.array(dtype=wp.int32)
    shape_double_sided: wp.array(dtype=wp.int32)
    shape_prim: wp.array(dtype=wp.int32)
    shape_instance: wp.array(dtype=wp.int32)
    instance_id: wp.array(dtype=wp.int32)     # per two-level instance, its PointInstancer index


@wp.struct
class Surface:
    p: wp.vec3         # world hit point (camera-relative)
    wo: wp.vec3        # unit direction towards the viewer (V)
    ng: wp.vec3        # unit geometric normal, on the side that is shaded
    n: wp.vec3         # unit shading normal, on the same side
    material: int
    ma: wp.vec3        # ambient coefficient at p (the material's, its texture's or colour's)
    md: wp.vec3        # diffuse coefficient at p
    ms: wp.vec3        # specular coefficient at p
    mh: float          # shininess at p
    prim: int          # index into Scene.prim_paths
    instance: int      # PointInstancer instance index, −1 outside instancers


def surface_data(scene: Scene) -> SurfaceData:
    tris, shapes, instances = scene.triangles, scene.shapes, scene.instances
    arr = device_array
    data = SurfaceData()
    data.points = arr(tris.points, wp.vec3)
    data.indices = arr(tris.indices[:tris.mesh_count], wp.int32)
    data.normals = arr(tris.normals, wp.vec3)
    data.normal_index = arr(tris.normal_index, wp.int32)
    data.primvars = primvars_data(tris)
    data.colors = arr(tris.colors, wp.vec3)
    data.color_index = arr(tris.color_index, wp.int32)
    data.tri_material = arr(tris.material, wp.int32)
    data.tri_double_sided = arr(tris.double_sided, wp.int32)
    data.tri_prim = arr(tris.prim, wp.int32)
    data.tri_instance = arr(tris.instance, wp.int32)
    data.shape_material = arr(shapes.material, wp.int32)
    data.shape_double_sided = arr(shapes.double_sided, wp.int32)
    data.shape_prim = arr(shapes.prim, wp.int32)
    data.shape_instance = arr(shapes.instance, wp.int32)
    has_instances = instances is not None and instances.count > 0
    data.instance_id = arr(instances.instance if has_instances else np.zeros(0, np.int32),
                           wp.int32)
    return data


def primvars_data(tris) -> Primvars:
    pv = Primvars()
    pv.values = device_array(tris.primvars, wp.vec4)
    pv.slots = int(tris.primvar_index.shape[1])
    pv.index = device_array(tris.primvar_index.reshape(-1) if pv.slots
                            else np.zeros(0, np.int32), wp.int32)
    return pv


@wp.func
def interpolate(u: float, v: float, a0: Any, a1: Any, a2: Any):
    """u·a0 + v·a1 + (1−u−v)·a2: a corner attribute at barycentrics (u, v)."""
    return u * a0 + v * a1 + (1.0 - u - v) * a2


@wp.func
def normal_to_world(object_from_world: wp.mat44, n: wp.vec3) -> wp.vec3:
    """Unit world normal of object normal n: the inverse transpose of world_from_object is the
    transpose of object_from_world's linear part."""
    m = object_from_world
    return wp.normalize(wp.vec3(m[0, 0] * n[0] + m[1, 0] * n[1] + m[2, 0] * n[2],
                                m[0, 1] * n[0] + m[1, 1] * n[1] + m[2, 1] * n[2],
                                m[0, 2] * n[0] + m[1, 2] * n[1] + m[2, 2] * n[2]))


@wp.func
def hit_corners(hit: Hit) -> Corners:
    """Where a hit reads primvars: a triangle's row and barycentrics, row −1 on a shape or a
    round cone."""
    at = Corners()
    at.row = hit.primitive
    if hit.kind != HIT_TRIANGLE:
        at.row = -1
    at.u = hit.u
    at.v = hit.v
    return at


def make_surface(trace: TraceFeatures, textures: bool):
    """The Warp function turning a closest hit into its `Surface`, for the kernel's features."""
    TRIANGLES, SHAPES, SMOOTH = trace.triangles, trace.shapes, trace.smooth
    INSTANCES, TEXTURES, ROUND_CONES = trace.instances, textures, trace.round_cones
    if SHAPES:  # else unbound, as in `accel.make_queries`: only shapes load `shapes`
        from .shapes import shape_normal

    @wp.func
    def world_triangle(a: SurfaceData, row: int, u: float, v: float, s: Surface) -> Surface:
        """Normals of world triangle `row`: its face normal (as the ray test's), and the
        corners' normals interpolated where some triangles carry them."""
        b = row * 3
        p0 = a.points[a.indices[b]]
        s.ng = wp.normalize(wp.cross(a.points[a.indices[b + 1]] - p0,
                                     a.points[a.indices[b + 2]] - p0))
        s.n = s.ng
        if wp.static(SMOOTH):
            s.n = wp.normalize(interpolate(u, v, a.normals[a.normal_index[b]],
                                           a.normals[a.normal_index[b + 1]],
                                           a.normals[a.normal_index[b + 2]]))
        s.instance = a.tri_instance[row]
        return s

    @wp.func
    def instanced_triangle(g: GeometryData, a: SurfaceData, row: int, inst: int, u: float,
                           v: float, s: Surface) -> Surface:
        """Normals of a prototype's triangle `row` under two-level instance `inst`: object
        space to world, the corners' before they are interpolated."""
        m = g.instance_object_from_world[inst]
        s.ng = normal_to_world(m, wp.mesh_eval_face_normal(g.instance_mesh[inst],
                                                           row - g.instance_tri_base[inst]))
        s.n = s.ng
        if wp.static(SMOOTH):
            b = row * 3
            s.n = wp.normalize(interpolate(u, v, normal_to_world(m, a.normals[a.normal_index[b]]),
                                           normal_to_world(m, a.normals[a.normal_index[b + 1]]),
                                           normal_to_world(m, a.normals[a.normal_index[b + 2]])))
        s.instance = a.instance_id[inst]
        return s

    @wp.func
    def surface_at(g: GeometryData, a: SurfaceData, materials: MaterialData,
                   textures: TextureData, hit: Hit, origin: wp.vec3,
                   direction: wp.vec3) -> Surface:
        """The surface where the ray (origin, unit direction) has its closest hit `hit`."""
        s = Surface()
        s.p = origin + hit.t * direction
        s.wo = -direction
        row = hit.primitive
        double_sided = int(0)
        along = float(0.0)  # where a round cone's hit lies between its ends
        if hit.kind == HIT_SHAPE:
            if wp.static(SHAPES):
                s.ng = shape_normal(g.shape_kind[row], g.shape_object_from_world[row],
                                    g.shape_params[row], origin, direction, hit.t)
                s.n = s.ng
                s.material = a.shape_material[row]
                double_sided = a.shape_double_sided[row]
                s.prim = a.shape_prim[row]
                s.instance = a.shape_instance[row]
        elif hit.kind == HIT_ROUND_CONE:
            if wp.static(ROUND_CONES):
                cones = g.round_cones
                along = piece_parameter(cones, row, s.p)
                s.ng = piece_normal(cones, row, s.p, along)
                s.n = s.ng
                s.material = cones.material[row]
                s.prim = cones.prim[row]
                s.instance = cones.instance[row]
        else:
            if wp.static(INSTANCES):
                if hit.instance >= 0:
                    s = instanced_triangle(g, a, row, hit.instance, hit.u, hit.v, s)
            if wp.static(TRIANGLES):
                if hit.instance < 0:
                    s = world_triangle(a, row, hit.u, hit.v, s)
            s.material = a.tri_material[row]
            double_sided = a.tri_double_sided[row]
            s.prim = a.tri_prim[row]
        # Sides: a double-sided surface hit from behind is shaded as its front.
        if double_sided != 0 and wp.dot(direction, s.ng) > 0.0:
            s.ng = -s.ng
            s.n = -s.n
        # Material inputs: the material's coefficients, or what its textures and primvar
        # readers or the mesh's displayColor give at the point.
        m = s.material
        s.ma = materials.ambient[m]
        s.md = materials.diffuse[m]
        s.ms = materials.specular[m]
        s.mh = materials.shininess[m]
        if wp.static(TEXTURES):
            if materials.varying[m] != 0:
                at = hit_corners(hit)
                c = preview_inputs(materials, textures, a.primvars, m, at)
                s.ma = c.ma
                s.md = c.md
                s.ms = c.ms
                s.mh = c.mh
            elif hit.kind == HIT_TRIANGLE:
                if materials.vertex_color[m] != 0:
                    b = row * 3
                    s.ma = interpolate(hit.u, hit.v, a.colors[a.color_index[b]],
                                       a.colors[a.color_index[b + 1]],
                                       a.colors[a.color_index[b + 2]])
                    s.md = s.ma
        if wp.static(ROUND_CONES):
            if hit.kind == HIT_ROUND_CONE and materials.vertex_color[m] != 0:
                s.ma = piece_color(g.round_cones, row, along)
                s.md = s.ma
        return s

    return surface_at
