"""A hit becomes a surface record once (warpshade/surface.py): the point, its geometric and
shading normals on the side shaded, material inputs (vertex colours, a primvar source) and
ids, for world triangles, two-level instances of a prototype and analytic shapes, against
closed forms."""
from __future__ import annotations

import math

import numpy as np
import warp as wp

from warpshade import runtime
from warpshade.accel import Geometry, GeometryData, make_queries
from warpshade.materials import MaterialData, material_data
from warpshade.scene import (INPUT_COUNT, INPUT_DIFFUSE, INPUT_SPECULAR, SHAPE_SPHERE, Instances,
                             Materials, Scene, Shapes, Triangles)
from warpshade.surface import Surface, SurfaceData, make_surface, surface_data
from warpshade.textures import TextureData, texture_data

# World triangle (row 0, prim 0, double-sided, vertex colours): in the plane z = 0.
TRIANGLE = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0]], np.float32)
CORNER_NORMALS = np.array([[0, 0, 1], [0.6, 0, 0.8], [0, 0.6, 0.8]], np.float32)
# A primvar (slot 0) on the prototype's corners, read by the specularColor of materials 1 and 2.
UVS = np.array([[0, 0, 0, 0], [1, 0, 0, 0], [0, 1, 0, 0]], np.float32)
FALLBACK = np.array([0.25, 0.5, 0.75, 1.0], np.float32)
COLORS = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
# Prototype triangle (row 1, prim 1) in object space, and its instance (PointInstancer index 7).
PROTOTYPE = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
# A shear (x += z) and a scale of z: the prototype's plane z = 0 stays the world's plane z = 0
# (shifted to x ≥ 3), so its normal stays +z, where world_from_instance · n would tilt it.
WORLD_FROM_INSTANCE = np.array([[1, 0, 1, 3],
                                [0, 1, 0, 0],
                                [0, 0, 2, 0],
                                [0, 0, 0, 1]], np.float64)
# Sphere (prim 2, instance 3) of radius 0.5 at (0, 0, −5).
SPHERE_CENTRE = np.array([0.0, 0.0, -5.0])


def scene() -> Scene:
    tris = Triangles(
        points=TRIANGLE, indices=np.array([[0, 1, 2], [0, 1, 2]], np.int32),
        normals=np.concatenate([CORNER_NORMALS, [[0, 0, 1]]]).astype(np.float32),
        normal_index=np.array([[0, 1, 2], [3, 3, 3]], np.int32),
        material=np.array([0, 1], np.int32), double_sided=np.array([1, 0], np.int32),
        prim=np.array([0, 1], np.int32), instance=np.array([-1, -1], np.int32), flat=False,
        primvars=UVS, primvar_index=np.array([[[-1, -1, -1]], [[0, 1, 2]]], np.int32),
        colors=COLORS, color_index=np.array([[0, 1, 2], [0, 0, 0]], np.int32), mesh_count=1)
    object_from_world = np.linalg.inv(WORLD_FROM_INSTANCE).astype(np.float32)
    instances = Instances(points=[PROTOTYPE], indices=[np.array([[0, 1, 2]], np.int32)],
                          tri_base=np.array([1], np.int32), proto=np.array([0], np.int32),
                          object_from_world=object_from_world[None],
                          instance=np.array([7], np.int32),
                          lower=np.array([[2.9, -0.1, -0.1]], np.float32),
                          upper=np.array([[4.1, 1.1, 0.1]], np.float32))
    sphere_from_world = np.eye(4, dtype=np.float32)
    sphere_from_world[:3, 3] = -SPHERE_CENTRE
    shapes = Shapes(kind=np.array([SHAPE_SPHERE], np.int32),
                    object_from_world=sphere_from_world[None], params=np.array([[0.5, 0, 0, 0]], np.float32),
                    material=np.array([2], np.int32), double_sided=np.zeros(1, np.int32),
                    prim=np.array([2], np.int32), instance=np.array([3], np.int32),
                    lower=(SPHERE_CENTRE - 0.5)[None].astype(np.float32),
                    upper=(SPHERE_CENTRE + 0.5)[None].astype(np.float32))
    # Materials 1 and 2: specular workflow, specularColor from source 0 (slot 0, else FALLBACK).
    values = np.zeros((3, INPUT_COUNT, 4), np.float32)
    values[:, INPUT_DIFFUSE] = [[0.2] * 4, [0.3] * 4, [0.4] * 4]
    sources = np.full((3, INPUT_COUNT), -1, np.int32)
    sources[1:, INPUT_SPECULAR] = 0
    materials = Materials(ambient=np.full((3, 3), 0.1, np.float32),
                          diffuse=np.array([[0.2] * 3, [0.3] * 3, [0.4] * 3], np.float32),
                          specular=np.zeros((3, 3), np.float32),
                          shininess=np.ones(3, np.float32),
                          vertex_color=np.array([1, 0, 0], np.int32),
                          input_value=values, input_source=sources,
                          specular_workflow=np.array([0, 1, 1], np.int32),
                          source_texture=np.array([-1], np.int32),
                          source_slot=np.array([0], np.int32),
                          source_channel=np.array([-1], np.int32), source_fallback=FALLBACK[None],
                          source_st=np.array([[[1, 0, 0], [0, 1, 0]]], np.float32))
    return Scene(triangles=tris, shapes=shapes, materials=materials, lights=None, camera=None,
                 resolution=(1, 1), prim_paths=["/Tri", "/Proto", "/Ball"],
                 bounds=(np.array([-1, -1, -6.0]), np.array([5, 2, 2.0])), origin=np.zeros(3),
                 time=None, instances=instances)


def surfaces(s: Scene, origins, directions) -> dict:
    """The surface record of each ray's closest hit, as NumPy arrays."""
    runtime.init()
    geometry = Geometry(s)
    closest_hit, _ = make_queries(geometry.features)
    surface_at = make_surface(geometry.features, textures=True)

    @wp.kernel(module="unique", enable_backward=False)
    def record(g: GeometryData, a: SurfaceData, materials: MaterialData, textures: TextureData,
               o: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3),
               p: wp.array(dtype=wp.vec3), ng: wp.array(dtype=wp.vec3),
               n: wp.array(dtype=wp.vec3), ms: wp.array(dtype=wp.vec3),
               md: wp.array(dtype=wp.vec3), ids: wp.array(dtype=wp.vec3i)):
        i = wp.tid()
        hit = closest_hit(g, o[i], d[i], 1.0e30)
        s = surface_at(g, a, materials, textures, hit, o[i], d[i])
        p[i] = s.p
        ng[i] = s.ng
        n[i] = s.n
        ms[i] = s.ms
        md[i] = s.md
        ids[i] = wp.vec3i(s.material, s.prim, s.instance)

    count = len(origins)
    directions = np.asarray(directions, np.float64)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    out = {"p": wp.zeros(count, dtype=wp.vec3), "ng": wp.zeros(count, dtype=wp.vec3),
           "n": wp.zeros(count, dtype=wp.vec3), "ms": wp.zeros(count, dtype=wp.vec3),
           "md": wp.zeros(count, dtype=wp.vec3), "ids": wp.zeros(count, dtype=wp.vec3i)}
    wp.launch(record, dim=count, inputs=[
        geometry.data, surface_data(s), material_data(s.materials), texture_data(None),
        wp.array(np.asarray(origins, np.float32), dtype=wp.vec3),
        wp.array(directions.astype(np.float32), dtype=wp.vec3)] + list(out.values()))
    return {name: a.numpy() for name, a in out.items()}


def unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_world_triangle_record_interpolates_its_corners_at_the_barycentrics():
    u, v = 0.2, 0.3  # p = u·p0 + v·p1 + (1 − u − v)·p2
    w = 1.0 - u - v
    point = u * TRIANGLE[0] + v * TRIANGLE[1] + w * TRIANGLE[2]
    r = surfaces(scene(), [point + [0, 0, 3]], [[0, 0, -1]])
    np.testing.assert_allclose(r["p"][0], point, atol=1e-6)
    np.testing.assert_allclose(r["ng"][0], [0, 0, 1], atol=1e-7)
    np.testing.assert_allclose(
        r["n"][0], unit(u * CORNER_NORMALS[0] + v * CORNER_NORMALS[1] + w * CORNER_NORMALS[2]),
        atol=1e-6)
    np.testing.assert_array_equal(r["ms"][0], [0, 0, 0])  # the material's own ms
    # Vertex colours: md = ma = the interpolated displayColor.
    np.testing.assert_allclose(r["md"][0], u * COLORS[0] + v * COLORS[1] + w * COLORS[2],
                               atol=1e-6)
    assert r["ids"][0].tolist() == [0, 0, -1]


def test_a_double_sided_triangle_seen_from_behind_is_shaded_as_its_front():
    point = np.array([0.5, 0.5, 0.0])
    front, back = (surfaces(scene(), [point + [0, 0, z]], [[0, 0, -z]]) for z in (3.0, -3.0))
    np.testing.assert_allclose(back["ng"][0], -front["ng"][0], atol=0)
    np.testing.assert_allclose(back["n"][0], -front["n"][0], atol=0)
    np.testing.assert_allclose(back["ng"][0], [0, 0, -1], atol=1e-7)


def test_instanced_triangle_normals_go_to_world_by_the_inverse_transpose():
    # The prototype's point (0.25, 0.25, 0) and its world image, seen from its +z side.
    local = np.array([0.25, 0.25, 0.0, 1.0])
    world = (WORLD_FROM_INSTANCE @ local)[:3]
    r = surfaces(scene(), [world + [0, 0, 3]], [[0, 0, -1]])
    np.testing.assert_allclose(r["p"][0], world, atol=1e-6)
    # Object normal (0, 0, 1) → world: (world_from_object⁻¹)ᵀ · n, normalized: +z (the
    # transform itself would give (1, 0, 2)/√5).
    expected = unit(np.linalg.inv(WORLD_FROM_INSTANCE)[:3, :3].T @ [0, 0, 1])
    np.testing.assert_allclose(expected, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(r["ng"][0], expected, atol=1e-6)
    np.testing.assert_allclose(r["n"][0], expected, atol=1e-6)  # its corners' normals: +z
    assert r["ids"][0].tolist() == [1, 1, 7]  # material, prim, PointInstancer index
    np.testing.assert_allclose(r["md"][0], [0.3] * 3)  # no vertex colours: the material's
    # specularColor from the primvar at barycentrics (0.5, 0.25): st (0.25, 0.25).
    np.testing.assert_allclose(r["ms"][0], [0.25, 0.25, 0.0], atol=1e-6)


def test_sphere_record_has_its_outward_normal_and_ids():
    direction = unit([0.05, 0.03, -1.0])
    origin = np.array([0.0, 0.0, -1.0])  # below the triangle's plane
    r = surfaces(scene(), [origin], [direction])
    # |o + t·d − c| = 0.5: the nearer root.
    c = SPHERE_CENTRE - origin
    b = direction @ c
    t = b - math.sqrt(b * b - c @ c + 0.25)
    point = origin + t * direction
    np.testing.assert_allclose(r["p"][0], point, atol=1e-5)
    np.testing.assert_allclose(r["ng"][0], unit(point - SPHERE_CENTRE), atol=1e-5)
    np.testing.assert_array_equal(r["n"][0], r["ng"][0])
    np.testing.assert_array_equal(r["ms"][0], FALLBACK[:3])  # a shape has no primvars
    assert r["ids"][0].tolist() == [2, 2, 3]
    np.testing.assert_allclose(r["md"][0], [0.4] * 3)
