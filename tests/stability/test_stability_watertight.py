"""Watertightness: rays aimed exactly at the shared edges and vertices of a closed mesh never
pass through it (docs/stability.md, "Watertightness"). The renderer's triangle query (its
8-wide BVH with `wp.mesh_query_ray`'s watertight test, Woop et al.'s) loses none; a naive Möller–Trumbore test
on the same rays does, which shows the rays really are the hard ones."""
from __future__ import annotations

import numpy as np
import warp as wp

from warpshade import runtime
from warpshade.accel import Geometry, GeometryData, make_queries
from warpshade.scene import Scene, Triangles, Shapes, SHAPE_CUBE

RAYS_PER_EDGE = 400
SEED = 7


def icosphere(subdivisions: int):
    t = (1 + 5**0.5) / 2
    points = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t),
              (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4),
             (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8),
             (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    points = [np.array(p, float) / np.linalg.norm(p) for p in points]
    for _ in range(subdivisions):
        cache, new_faces = {}, []

        def mid(a, b):
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = points[a] + points[b]
                points.append(m / np.linalg.norm(m))
                cache[key] = len(points) - 1
            return cache[key]
        for a, b, c in faces:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            new_faces += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = new_faces
    return np.array(points, np.float32), np.array(faces, np.int32)


def edge_rays(points, faces, rng):
    """Rays from random outside origins aimed exactly at points on every edge and at every
    vertex (aim points in float32, as the mesh stores them). Each ray crosses the surface
    there: it comes from the side that every face at the aim point faces (rays grazing a
    convex edge may legitimately touch or miss it, so they are not asked)."""
    tri = points[faces].astype(np.float64)
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    face_n /= np.linalg.norm(face_n, axis=1, keepdims=True)
    pairs = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    owner = np.tile(np.arange(len(faces)), 3)
    key = np.sort(pairs, axis=1)
    order = np.lexsort((key[:, 1], key[:, 0]))
    key, owner = key[order], owner[order]
    edges, first = key[0::2], owner[0::2]  # a closed mesh: every edge has exactly two faces
    second = owner[1::2]
    assert np.array_equal(edges, key[1::2])
    a = points[edges[:, 0]]
    b = points[edges[:, 1]]
    s = rng.random((len(edges), RAYS_PER_EDGE, 1)).astype(np.float32)
    aims = (a[:, None] + s * (b - a)[:, None]).reshape(-1, 3)
    n1 = np.repeat(face_n[first], RAYS_PER_EDGE, axis=0)
    n2 = np.repeat(face_n[second], RAYS_PER_EDGE, axis=0)
    vertex_n = np.zeros((len(points), 3))
    for k in range(3):
        np.add.at(vertex_n, faces[:, k], face_n)
    vertex_n /= np.linalg.norm(vertex_n, axis=1, keepdims=True)
    aims = np.concatenate([aims, np.repeat(points, 20, axis=0)])
    base = np.concatenate([n1 + n2, np.repeat(vertex_n, 20, axis=0)])
    base /= np.linalg.norm(base, axis=1, keepdims=True)
    outward = base + 0.3 * rng.normal(size=base.shape)
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    # Keep the directions in front of both faces of the edge (within ~60° of their bisector);
    # the others are redrawn as the bisector itself.
    ok = np.concatenate([np.minimum(np.sum(outward[:len(n1)] * n1, 1),
                                    np.sum(outward[:len(n1)] * n2, 1)) > 0.05,
                         np.sum(outward[len(n1):] * base[len(n1):], 1) > 0.9])
    outward[~ok] = base[~ok]
    origins = (aims + 3.0 * outward).astype(np.float32)
    directions = aims - origins
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return origins, directions.astype(np.float32)


def trace_closest(geometry, origins, directions):
    closest_hit, _ = make_queries(geometry.features)

    @wp.kernel(module="unique", enable_backward=False)
    def kernel(g: GeometryData, o: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3),
               found: wp.array(dtype=wp.int32)):
        i = wp.tid()
        found[i] = closest_hit(g, o[i], d[i], 1.0e30).found

    found = wp.zeros(len(origins), dtype=wp.int32)
    wp.launch(kernel, dim=len(origins), inputs=[geometry.data, wp.array(origins, dtype=wp.vec3),
                                                wp.array(directions, dtype=wp.vec3), found])
    return found.numpy()


@wp.kernel
def naive_moller_trumbore(points: wp.array(dtype=wp.vec3), faces: wp.array(dtype=wp.int32),
                          count: int, o: wp.array(dtype=wp.vec3), d: wp.array(dtype=wp.vec3),
                          found: wp.array(dtype=wp.int32)):
    # The textbook test, with strict inequalities on the barycentrics (u > 0, v > 0, u + v < 1)
    # as often written: a ray through a shared edge can miss both triangles.
    i = wp.tid()
    hit = int(0)
    for f in range(count):
        p0 = points[faces[3 * f]]
        e1 = points[faces[3 * f + 1]] - p0
        e2 = points[faces[3 * f + 2]] - p0
        pv = wp.cross(d[i], e2)
        det = wp.dot(e1, pv)
        if det != 0.0:
            tv = o[i] - p0
            u = wp.dot(tv, pv) / det
            qv = wp.cross(tv, e1)
            v = wp.dot(d[i], qv) / det
            if u > 0.0 and v > 0.0 and u + v < 1.0 and wp.dot(e2, qv) / det > 0.0:
                hit = 1
    found[i] = hit


def mesh_scene(points, faces):
    n = len(faces)
    empty = Shapes(kind=np.zeros(0, np.int32), object_from_world=np.zeros((0, 4, 4), np.float32),
                   params=np.zeros((0, 4), np.float32), material=np.zeros(0, np.int32),
                   double_sided=np.zeros(0, np.int32), prim=np.zeros(0, np.int32),
                   instance=np.zeros(0, np.int32), lower=np.zeros((0, 3), np.float32),
                   upper=np.zeros((0, 3), np.float32))
    tris = Triangles(points=points, indices=faces, normals=np.zeros((n, 3), np.float32),
                     normal_index=np.repeat(np.arange(n, dtype=np.int32)[:, None], 3, 1),
                     material=np.zeros(n, np.int32), double_sided=np.zeros(n, np.int32),
                     prim=np.zeros(n, np.int32), instance=np.full(n, -1, np.int32), flat=True)
    return Scene(triangles=tris, shapes=empty, materials=None, lights=None, camera=None,
                 resolution=(1, 1), prim_paths=["/Mesh"], bounds=(points.min(0), points.max(0)),
                 origin=np.zeros(3), time=None)


def test_no_ray_through_shared_edges_or_vertices_is_lost():
    runtime.init()
    rng = np.random.default_rng(SEED)
    points, faces = icosphere(3)
    origins, directions = edge_rays(points, faces, rng)
    assert len(origins) > 700_000
    found = trace_closest(Geometry(mesh_scene(points, faces)), origins, directions)
    assert int((found == 0).sum()) == 0, f"{(found == 0).sum()} holes in {len(found)} rays"

    # The naive test on a sample of the same rays does leak (so the rays are the hard ones).
    sample = slice(0, 100_000)
    naive = wp.zeros(100_000, dtype=wp.int32)
    wp.launch(naive_moller_trumbore, dim=100_000,
              inputs=[wp.array(points, dtype=wp.vec3), wp.array(faces.ravel(), dtype=wp.int32),
                      len(faces), wp.array(origins[sample], dtype=wp.vec3),
                      wp.array(directions[sample], dtype=wp.vec3), naive])
    assert int((naive.numpy() == 0).sum()) > 0


def test_rays_at_analytic_cube_edges_and_corners_hit():
    runtime.init()
    rng = np.random.default_rng(SEED)
    # Aim points on the 12 edges of the cube [−1, 1]³, and its 8 corners.
    corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T.astype(np.float32)
    edges = [(a, b) for a in range(8) for b in range(a + 1, 8)
             if np.sum(corners[a] != corners[b]) == 1]
    s = rng.random((len(edges), 20000, 1)).astype(np.float32)
    aims = np.concatenate([(corners[a] + s[k] * (corners[b] - corners[a]))
                           for k, (a, b) in enumerate(edges)] + [np.repeat(corners, 1000, 0)])
    # From outside both (or all three) faces at the aim point: each outward component along a
    # face normal the point lies on is positive, the others free.
    on_face = np.abs(np.abs(aims) - 1.0) < 1e-6
    outward = rng.normal(size=aims.shape)
    outward = np.where(on_face, np.sign(aims) * (0.2 + np.abs(outward)), 0.5 * outward)
    origins = (aims + 4.0 * outward).astype(np.float32)
    directions = (aims - origins) / np.linalg.norm(aims - origins, axis=1, keepdims=True)
    shapes = Shapes(kind=np.array([SHAPE_CUBE], np.int32),
                    object_from_world=np.eye(4, dtype=np.float32)[None],
                    params=np.array([[1.0, 0, 0, 0]], np.float32), material=np.zeros(1, np.int32),
                    double_sided=np.zeros(1, np.int32), prim=np.zeros(1, np.int32),
                    instance=np.full(1, -1, np.int32), lower=np.full((1, 3), -1.0, np.float32), upper=np.full((1, 3), 1.0, np.float32))
    scene = mesh_scene(*icosphere(0))
    scene.shapes = shapes
    scene.triangles = Triangles(points=np.zeros((0, 3), np.float32),
                                indices=np.zeros((0, 3), np.int32),
                                normals=np.zeros((0, 3), np.float32),
                                normal_index=np.zeros((0, 3), np.int32),
                                material=np.zeros(0, np.int32), double_sided=np.zeros(0, np.int32),
                                prim=np.zeros(0, np.int32), instance=np.zeros(0, np.int32),
                                flat=True)
    found = trace_closest(Geometry(scene), origins, directions.astype(np.float32))
    assert int((found == 0).sum()) == 0, f"{(found == 0).sum()} holes in {len(found)} rays"
