"""The 8-wide BVH the renderer traces (warpshade/wide_bvh.py), against `wp.Mesh`'s own
queries, the reference: the same hits (t bit for bit) on random soups, on a grid hit exactly
through its vertices and edges, on the smallest trees, with each BVH builder; a tree too deep
for the stack falls back to `wp.Mesh` and renders the same image; the any-hit query led by a
hint answers as the plain one whatever node the hint names; packets of rays get each ray's
single-ray answer (closest hits bit for bit, any-hit answers ray by ray)."""
from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from pxr import Vt

from warpshade import runtime, wide_bvh
from warpshade.wide_bvh import (HINTS, NODE_SLOTS, PACKET, WIDTH, WideBvh, wide_any,
                                wide_any_hinted, wide_any_packet, wide_closest_packet, wide_hit)

import test_accel_split

runtime.init()
wp.set_module_options({"enable_backward": False})  # the wide queries have no adjoints


@wp.kernel
def _both(mesh: wp.uint64, nodes: wp.array(dtype=wp.float32),
          triangles: wp.array(dtype=wp.float32), rows: wp.array(dtype=wp.int32), root: int,
          origins: wp.array(dtype=wp.vec3),
          directions: wp.array(dtype=wp.vec3), t_max: wp.array(dtype=float),
          out_f: wp.array2d(dtype=float), out_i: wp.array2d(dtype=int)):
    """Per ray: wide then reference closest hit (found, face, t, u, v, normal) and any hit."""
    i = wp.tid()
    h = wide_hit(nodes, triangles, rows, root, origins[i], directions[i], t_max[i])
    found = h.found != 0
    out_i[i, 0] = h.found
    out_i[i, 1] = wp.where(found, h.row, -1)
    out_f[i, 0] = wp.where(found, h.t, -1.0)
    out_f[i, 1] = wp.where(found, h.u, -1.0)
    out_f[i, 2] = wp.where(found, h.v, -1.0)
    out_f[i, 3] = wp.where(found, h.normal[2], -2.0)
    overflow = int(0)
    out_i[i, 2] = wide_any(nodes, triangles, root, origins[i], directions[i], t_max[i],
                           overflow)
    out_i[i, 3] = h.overflow + overflow
    q = wp.mesh_query_ray(mesh, origins[i], directions[i], t_max[i])
    out_i[i, 4] = wp.where(q.result, 1, 0)
    out_i[i, 5] = wp.where(q.result, q.face, -1)
    out_f[i, 4] = wp.where(q.result, q.t, -1.0)
    out_f[i, 5] = wp.where(q.result, q.u, -1.0)
    out_f[i, 6] = wp.where(q.result, q.v, -1.0)
    out_f[i, 7] = wp.where(q.result, q.normal[2], -2.0)
    out_i[i, 6] = wp.where(wp.mesh_query_ray_anyhit(mesh, origins[i], directions[i], t_max[i]),
                           1, 0)


def trace_both(points, indices, origins, directions, t_max, constructor="sah", leaf_size=None):
    mesh = wp.Mesh(points=wp.array(np.asarray(points, np.float32), dtype=wp.vec3),
                   indices=wp.array(np.asarray(indices, np.int32).ravel(), dtype=wp.int32),
                   bvh_constructor=constructor, bvh_leaf_size=leaf_size)
    wide = WideBvh([mesh], [np.arange(len(indices))])
    wide.collapse(0)
    wide.join()
    n = len(origins)
    out_f = wp.zeros((n, 8), dtype=float)
    out_i = wp.zeros((n, 7), dtype=int)
    wp.launch(_both, n, inputs=[mesh.id, wide.nodes, wide.triangles, wide.rows, wide.root,
                                wp.array(np.asarray(origins, np.float32), dtype=wp.vec3),
                                wp.array(np.asarray(directions, np.float32), dtype=wp.vec3),
                                wp.array(np.asarray(t_max, np.float32), dtype=float),
                                out_f, out_i])
    return wide, out_f.numpy(), out_i.numpy()


def assert_same_hits(f, i, ties_allowed=False):
    assert not i[:, 3].any(), "the stack never runs out on these trees"
    np.testing.assert_array_equal(i[:, 0], i[:, 4])     # found
    np.testing.assert_array_equal(f[:, 0], f[:, 4])     # t, bit for bit
    np.testing.assert_array_equal(i[:, 2], i[:, 6])     # any hit
    same_face = i[:, 1] == i[:, 5]
    if not ties_allowed:
        assert same_face.all()
    # Where two triangles are hit at exactly the same t, either may be reported; the rest
    # of the hit is then that triangle's own.
    np.testing.assert_array_equal(f[same_face, 1:4], f[same_face, 5:8])


def unit_rays(rng, n, spread=3.0):
    origins = rng.normal(size=(n, 3)) * spread
    directions = rng.normal(size=(n, 3))
    return origins, directions / np.linalg.norm(directions, axis=1, keepdims=True)


@pytest.mark.parametrize("constructor", ["sah", "median", "cubql"])
def test_a_triangle_soup_gives_the_reference_hits(constructor):
    rng = np.random.default_rng(7)
    points = rng.normal(size=(6000, 3))
    indices = rng.integers(0, len(points), size=(20000, 3))
    origins, directions = unit_rays(rng, 20000)
    t_max = rng.uniform(0.5, 8.0, size=len(origins))  # some rays end before their hit
    wide, f, i = trace_both(points, indices, origins, directions, t_max, constructor)
    assert 0.2 < i[:, 4].mean() < 0.95
    assert_same_hits(f, i)
    np.testing.assert_array_equal(i[:, 2], i[:, 0])  # a hit before t_max iff a closest one
    assert wide.usable and wide.node_count[0] <= wide_bvh.capacity(len(indices))


def leaf_blocks(wide):
    """The number of blocks of each leaf of a one-part tree (read from its nodes' links)."""
    nodes = wide.nodes.numpy()[NODE_SLOTS:(wide.node_count[0] + 1) * NODE_SLOTS]
    links = nodes.reshape(-1, NODE_SLOTS)[:, 6 * WIDTH:].view(np.int32)
    link, size = links[:, :WIDTH], links[:, WIDTH:]
    return size[(link < 0) & (size > 0)]  # an empty slot links to -1 with no blocks


@pytest.mark.parametrize("leaf_size", [1, 3, wide_bvh.BLOCK, wide_bvh.BLOCK + 1, 11])
def test_leaves_of_every_size_give_the_reference_hits(leaf_size):
    """A leaf's triangles are tested BLOCK at a time: leaves that fill part of a block, one
    block, and several (the last one partly) give wp.Mesh's hits, t bit for bit, and the
    repeated triangles that fill a last block never take a hit from their original."""
    rng = np.random.default_rng(leaf_size)
    points = rng.normal(size=(3000, 3))
    indices = rng.integers(0, len(points), size=(8000, 3))
    origins, directions = unit_rays(rng, 8000)
    t_max = rng.uniform(0.5, 8.0, size=len(origins))
    wide, f, i = trace_both(points, indices, origins, directions, t_max, "sah", leaf_size)
    assert 0.2 < i[:, 4].mean() < 0.95
    assert_same_hits(f, i)
    blocks = leaf_blocks(wide)
    assert blocks.sum() == wide.block_count[0]
    assert blocks.max() == -(-leaf_size // wide_bvh.BLOCK)  # the fullest leaves' blocks


@pytest.mark.parametrize("constructor", ["sah", "median", "cubql"])
def test_the_sah_collapse_fills_the_wide_nodes(constructor):
    """A displaced sphere (bench/'s blob, 20 000 triangles): L leaves need at least
    ceil((L − 1) / (WIDTH − 1)) wide nodes; the SAH collapse, which opens a subtree wherever
    that costs less, stays within 1.5 times that (opening the largest child first, as it did
    before, made 2.3–2.6 times on every builder), and the hits stay wp.Mesh's."""
    points, indices = blob_triangles(20000)
    wide, f, i = trace_both(points, indices, *sphere_rays(np.random.default_rng(3), 4000),
                            np.full(4000, 1e30), constructor, 4)
    assert i[:, 4].mean() > 0.5
    assert_same_hits(f, i)
    leaves = len(leaf_blocks(wide))
    fewest = -(-(leaves - 1) // (WIDTH - 1))
    assert wide.node_count[0] <= 1.5 * fewest, (wide.node_count[0], fewest)


def blob_triangles(triangles):
    """bench/scenes.py's blob, its polygons fanned into triangles."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "bench" / "scenes.py"
    spec = importlib.util.spec_from_file_location("bench_scenes", path)
    scenes = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(scenes)
    points, counts, face_indices, _ = scenes.blob(triangles)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    fans = [np.stack([face_indices[first], face_indices[first + k],
                      face_indices[first + k + 1]], axis=1)
            for k in range(1, counts.max() - 1) for first in [starts[counts > k + 1]]]
    return points, np.concatenate(fans)


def sphere_rays(rng, n):
    """Rays from a sphere of radius 4 towards points near the origin."""
    origins = rng.normal(size=(n, 3))
    origins *= 4.0 / np.linalg.norm(origins, axis=1, keepdims=True)
    directions = rng.normal(size=(n, 3)) * 0.3 - origins
    return origins, directions / np.linalg.norm(directions, axis=1, keepdims=True)


def unit_grid(k: int):
    """A flat k × k grid of unit squares in z = 0, two triangles each: (points, indices)."""
    x, y = np.meshgrid(np.arange(k + 1, dtype=float), np.arange(k + 1, dtype=float))
    points = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    v = np.arange((k + 1) * (k + 1)).reshape(k + 1, k + 1)
    a, b, c, d = v[:-1, :-1].ravel(), v[:-1, 1:].ravel(), v[1:, 1:].ravel(), v[1:, :-1].ravel()
    return points, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])


def grid_targets(k: int):
    """`unit_grid(k)`'s vertices, edge midpoints and cell centres (whole packets of them), the
    direction straight down, an eye above the grid and the unit directions from it to each:
    (targets, down, eye, slanted)."""
    sx, sy = np.meshgrid(np.arange(1, 2 * k) / 2, np.arange(1, 2 * k, dtype=float) / 2)
    targets = np.stack([sx.ravel(), sy.ravel(), np.zeros(sx.size)], axis=1)
    targets = targets[:len(targets) // PACKET * PACKET]
    down = np.tile([0.0, 0.0, -1.0], (len(targets), 1))
    eye = np.array([k / 2 + 0.25, k / 2 - 0.5, 40.0])
    slanted = targets - eye
    slanted /= np.linalg.norm(slanted, axis=1, keepdims=True)
    return targets, down, eye, slanted


def test_a_grid_hit_through_its_vertices_and_edges_leaves_no_gap():
    """Rays straight down (two zero direction components) exactly through the vertices and
    edge midpoints of a flat grid: watertight in both, with the same t."""
    k = 64
    points, indices = unit_grid(k)
    sx, sy = np.meshgrid(np.arange(0.5, 2 * k - 0.5) / 2, np.arange(0.5, 2 * k - 0.5) / 2)
    origins = np.stack([sx.ravel(), sy.ravel(), np.full(sx.size, 5.0)], axis=1)
    directions = np.tile([0.0, 0.0, -1.0], (len(origins), 1))
    _, f, i = trace_both(points, indices, origins, directions, np.full(len(origins), 1e30))
    assert i[:, 0].all(), "every ray hits the grid"
    np.testing.assert_array_equal(f[:, 0], 5.0)
    assert_same_hits(f, i, ties_allowed=True)


@pytest.mark.parametrize("count", [1, 2, wide_bvh.WIDTH + 1])
def test_the_smallest_trees_have_empty_slots_that_nothing_hits(count):
    rng = np.random.default_rng(count)
    points = rng.normal(size=(3 * count, 3))
    indices = np.arange(3 * count).reshape(count, 3)
    centroids = points.reshape(count, 3, 3).mean(axis=1)
    targets = np.repeat(centroids, 50, axis=0) + rng.normal(size=(50 * count, 3)) * 0.3
    origins = targets + rng.normal(size=targets.shape) * 4.0
    directions = targets - origins
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    wide, f, i = trace_both(points, indices, origins, directions, np.full(len(origins), 1e30),
                            leaf_size=1)
    assert i[:, 4].any()
    assert_same_hits(f, i)
    assert wide.node_count[0] == (1 if count <= wide_bvh.WIDTH else 2)  # a leaf per triangle


def test_a_tree_too_deep_for_the_stack_falls_back_to_the_mesh_queries(monkeypatch):
    stage, _, _ = test_accel_split.scene()
    renderer, (wide,) = test_accel_split.render_all(stage, [None])
    assert renderer._renderer.geometry.data.wide == 1
    monkeypatch.setattr(wide_bvh, "MAX_DEPTH", 1)
    renderer, (reference,) = test_accel_split.render_all(stage, [None])
    assert renderer._renderer.geometry.data.wide == 0
    assert (reference[..., 3] > 0).mean() > 0.4
    np.testing.assert_array_equal(wide, reference)


def test_a_refit_recollapses_the_wide_nodes():
    """After the points move, the wide boxes are the refit binary tree's: the refit frame
    renders as a fresh build of the moved mesh does (one BVH; test_accel_split.py has two)."""
    stage, ball, points = test_accel_split.scene()
    moved = points * 1.1 + (0.2, 0.0, 0.0)
    ball.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)), 1)
    ball.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(moved.astype(np.float32)), 2)
    renderer, (before, refit) = test_accel_split.render_all(stage, [1, 2])
    assert renderer.last_update == "refit"
    assert len(renderer._renderer.geometry.meshes) == 1
    _, (fresh,) = test_accel_split.render_all(stage, [2])
    assert np.mean(np.any(before != fresh, axis=-1)) > 0.05  # the ball did move
    np.testing.assert_array_equal(refit, fresh)


def test_two_parts_joined_under_a_top_node_give_the_hits_of_one_mesh():
    """The halves of accel.py's split, each its own wp.Mesh, traced as one tree from the top
    node: the reference is one wp.Mesh over all the triangles; rows are the caller's."""
    from warpshade import accel

    rng = np.random.default_rng(11)
    points = rng.normal(size=(6000, 3)) * (3.0, 1.0, 1.0)
    indices = rng.integers(0, len(points), size=(20000, 3))
    (below, above), _, _ = accel._halves(points, indices)
    pts = wp.array(points.astype(np.float32), dtype=wp.vec3)
    halves = [wp.Mesh(points=pts, indices=wp.array(indices[r].astype(np.int32).ravel(),
                                                    dtype=wp.int32)) for r in (below, above)]
    wide = WideBvh(halves, [below, above])
    wide.collapse(0)
    wide.collapse(1)
    wide.join()
    assert wide.root == 0 and wide.usable
    origins, directions = unit_rays(rng, 20000)
    t_max = np.full(len(origins), 1e30)
    _, f, i = trace_both(points, indices, origins, directions, t_max)  # one mesh: reference
    joined = wp.zeros((len(origins), 2), dtype=float)
    joined_i = wp.zeros((len(origins), 2), dtype=int)
    wp.launch(_joined, len(origins), inputs=[wide.nodes, wide.triangles, wide.rows, wide.root,
                                              wp.array(origins.astype(np.float32), dtype=wp.vec3),
                                              wp.array(directions.astype(np.float32),
                                                       dtype=wp.vec3), joined, joined_i])
    jf, ji = joined.numpy(), joined_i.numpy()
    assert 0.3 < i[:, 4].mean() < 0.99
    np.testing.assert_array_equal(jf[:, 0], f[:, 4])        # t, bit for bit
    np.testing.assert_array_equal(ji[:, 0] >= 0, i[:, 4] == 1)
    assert np.mean(ji[:, 0] == i[:, 5]) > 0.999              # rows (ties aside)
    np.testing.assert_array_equal(ji[:, 1], i[:, 6])         # any hit


@wp.kernel
def _joined(nodes: wp.array(dtype=wp.float32), triangles: wp.array(dtype=wp.float32),
            rows: wp.array(dtype=wp.int32), root: int, origins: wp.array(dtype=wp.vec3),
            directions: wp.array(dtype=wp.vec3), out_f: wp.array2d(dtype=float),
            out_i: wp.array2d(dtype=int)):
    i = wp.tid()
    h = wide_hit(nodes, triangles, rows, root, origins[i], directions[i], 1.0e30)
    out_f[i, 0] = wp.where(h.found != 0, h.t, -1.0)
    out_i[i, 0] = wp.where(h.found != 0, h.row, -1)
    overflow = int(0)
    out_i[i, 1] = wide_any(nodes, triangles, root, origins[i], directions[i], 1.0e30, overflow)


@pytest.mark.parametrize("constructor", ["sah", "cubql"])
def test_degenerate_trees_coincident_and_exponentially_spaced_layers(constructor):
    """Thousands of coincident triangles (no split separates them) and layers at spacings
    2^-k (the deepest trees a builder makes): the same t as wp.Mesh, and the stack holds."""
    rng = np.random.default_rng(5)
    tri = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    coincident = np.tile(tri, (4000, 1))
    layers = np.concatenate([tri + (0.0, 0.0, 2.0 ** -k) for k in range(40)])
    jitter = rng.uniform(-0.01, 0.01, size=(2000, 3, 3))
    cloud = (np.tile(tri, (2000, 1, 1)) + jitter).reshape(-1, 3) + (0.0, 0.0, -1.0)
    points = np.concatenate([coincident, layers, cloud])
    indices = np.arange(len(points)).reshape(-1, 3)
    targets = rng.uniform(0.0, 0.5, size=(5000, 3)) * (1.0, 1.0, 0.0)
    origins = targets + (0.0, 0.0, 5.0)
    directions = np.tile([0.0, 0.0, -1.0], (len(origins), 1)) \
        + rng.normal(size=(len(origins), 3)) * 1e-3
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    wide, f, i = trace_both(points, indices, origins, directions,
                            rng.uniform(1.0, 10.0, size=len(origins)), constructor)
    assert wide.usable and i[:, 4].mean() > 0.5
    assert_same_hits(f, i, ties_allowed=True)


@wp.kernel
def _hinted(nodes: wp.array(dtype=wp.float32), triangles: wp.array(dtype=wp.float32),
            root: int, parents: wp.array(dtype=wp.int32), hints: wp.array(dtype=wp.int32),
            keys: wp.array(dtype=int),
            origins: wp.array(dtype=wp.vec3), directions: wp.array(dtype=wp.vec3),
            t_max: wp.array(dtype=float), out: wp.array2d(dtype=int)):
    """Per ray: the hinted any hit (hint `keys[i]`; a key < 0: its own entry, set to node
    −key first), the plain one, the overflow and the hint after the ray."""
    i = wp.tid()
    key = keys[i]
    if key < 0:
        key = i
        hints[i] = -keys[i]
    overflow = int(0)
    out[i, 0] = wide_any_hinted(nodes, triangles, root, parents, hints, key, origins[i],
                                directions[i], t_max[i], overflow)
    out[i, 1] = wide_any(nodes, triangles, root, origins[i], directions[i], t_max[i],
                         overflow)
    out[i, 2] = overflow
    out[i, 3] = hints[key & (hints.shape[0] - 1)]


def trace_hinted(wide, keys, origins, directions, t_max, hints=None):
    n = len(origins)
    out = wp.zeros((n, 4), dtype=int)
    hints = wide.hints if hints is None else hints
    wp.launch(_hinted, n, inputs=[wide.nodes, wide.triangles, wide.root, wide.parents, hints,
                                  wp.array(np.asarray(keys, np.int64), dtype=int),
                                  wp.array(np.asarray(origins, np.float32), dtype=wp.vec3),
                                  wp.array(np.asarray(directions, np.float32), dtype=wp.vec3),
                                  wp.array(np.asarray(t_max, np.float32), dtype=float), out])
    return out.numpy()


def tree_of(points, indices, parts=1):
    """The wide tree over the triangles, in one part, or two (accel.py's halves) joined
    under a top node."""
    from warpshade import accel

    pts = wp.array(np.asarray(points, np.float32), dtype=wp.vec3)
    rows = accel._halves(points, indices)[0] if parts == 2 else [np.arange(len(indices))]
    meshes = [wp.Mesh(points=pts, indices=wp.array(indices[r].astype(np.int32).ravel(),
                                                   dtype=wp.int32)) for r in rows]
    wide = WideBvh(meshes, rows)
    for part in range(parts):
        wide.collapse(part)
    wide.join()
    return wide


def tree_nodes(wide):
    """Every node of the tree (the top node among them when there are several parts)."""
    return np.concatenate([np.arange(b, b + c) for b, c in zip(wide.base, wide.node_count)]
                          + ([[0]] if len(wide.meshes) > 1 else []))


@pytest.mark.parametrize("parts", [1, 2])
def test_an_any_hit_led_by_a_hint_answers_as_the_plain_one(parts):
    """Shadow rays toward a point from a patch of a surface (the renderer's case: each led by
    the node where the one before it found its occluder), and rays each led by a node of the
    tree chosen at random (one that holds no occluder of the ray, or does): the same answer
    as without the hint, ray for ray."""
    rng = np.random.default_rng(13)
    points, indices = blob_triangles(20000)
    wide = tree_of(points, indices, parts)
    nodes = tree_nodes(wide)
    links = wide.nodes.numpy().reshape(-1, NODE_SLOTS)[nodes, 6 * WIDTH:7 * WIDTH].view(np.int32)
    inner = links >= 0
    parents = wide.parents.numpy()
    np.testing.assert_array_equal(parents[links[inner]],  # each inner child's, but the roots'
                                  np.where(nodes[np.nonzero(inner)[0]] == 0,
                                           wide.base[np.searchsorted(wide.base, links[inner],
                                                                     side="right") - 1],
                                           nodes[np.nonzero(inner)[0]]))
    # Coherent: from a grid below the blob, row by row, toward a light above it.
    lo, hi = points.min(axis=0), points.max(axis=0)
    size = hi - lo
    x, y = np.meshgrid(np.linspace(lo[0] - size[0], hi[0] + size[0], 100),
                       np.linspace(lo[1] - size[1], hi[1] + size[1], 100))
    origins = np.stack([x.ravel(), y.ravel(), np.full(x.size, lo[2] - size[2])], -1)
    to_light = (lo + hi) / 2 + (0.1, 0.05, 2.0) * size - origins
    t_max = np.linalg.norm(to_light, axis=1)
    out = trace_hinted(wide, np.zeros(len(origins)), origins, to_light / t_max[:, None], t_max)
    assert not out[:, 2].any()
    assert 0.1 < out[:, 1].mean() < 0.9
    np.testing.assert_array_equal(out[:, 0], out[:, 1])
    blocked = np.flatnonzero(out[:, 1])[-1]  # an occluded ray leaves a node as the hint
    ray = slice(blocked, blocked + 1)
    again = trace_hinted(wide, [0], origins[ray], to_light[ray] / t_max[ray, None], t_max[ray])
    assert again[0, 0] == 1 and wide.hints.numpy()[0] in nodes[nodes > 0]
    # Random: every ray led by a node of its own, over every node of the tree.
    origins, directions = sphere_rays(rng, 20000)
    t_max = rng.uniform(2.0, 6.0, size=len(origins))
    hints = wp.zeros(32768, dtype=wp.int32)
    out = trace_hinted(wide, -rng.choice(nodes, size=len(origins)), origins, directions, t_max,
                       hints)
    assert not out[:, 2].any()
    assert 0.2 < out[:, 1].mean() < 0.9
    np.testing.assert_array_equal(out[:, 0], out[:, 1])


@wp.kernel
def _packets(nodes: wp.array(dtype=wp.float32), triangles: wp.array(dtype=wp.float32),
             rows: wp.array(dtype=wp.int32), root: int, origins: wp.array(dtype=wp.vec3),
             directions: wp.array(dtype=wp.vec3), t_max: wp.array(dtype=float),
             lanes: wp.array(dtype=wp.int32), found: wp.array(dtype=wp.int32),
             t: wp.array(dtype=float), u: wp.array(dtype=float), v: wp.array(dtype=float),
             normal: wp.array(dtype=wp.vec3), row: wp.array(dtype=wp.int32),
             bits: wp.array(dtype=wp.int32), overflow: wp.array(dtype=wp.int32)):
    k = wp.tid()
    full = int(0)
    bits[k] = wide_closest_packet(nodes, triangles, rows, root, origins, directions,
                                  k * PACKET, lanes[k], t_max, found, t, u, v, normal, row,
                                  full)
    overflow[k] = full


@wp.kernel
def _singles(nodes: wp.array(dtype=wp.float32), triangles: wp.array(dtype=wp.float32),
             rows: wp.array(dtype=wp.int32), root: int, origins: wp.array(dtype=wp.vec3),
             directions: wp.array(dtype=wp.vec3), t_max: wp.array(dtype=float),
             found: wp.array(dtype=wp.int32), t: wp.array(dtype=float),
             u: wp.array(dtype=float), v: wp.array(dtype=float),
             normal: wp.array(dtype=wp.vec3), row: wp.array(dtype=wp.int32)):
    i = wp.tid()
    h = wide_hit(nodes, triangles, rows, root, origins[i], directions[i], t_max[i])
    found[i] = h.found
    t[i] = h.t
    if h.found != 0:
        u[i] = h.u
        v[i] = h.v
        normal[i] = h.normal
        row[i] = h.row


def assert_packets_match_single_rays(points, indices, origins, directions, t_max, lanes):
    """`wide_closest_packet` on packets of PACKET consecutive rays (`lanes`: the traced ones
    of each) gives each traced ray `wide_closest`'s found, t, u, v, normal and row, bit for
    bit, leaves the lanes not traced as they were, and returns the found lanes as bits.
    Returns the tree and the single-ray answers (found, t, row)."""
    mesh = wp.Mesh(points=wp.array(np.asarray(points, np.float32), dtype=wp.vec3),
                   indices=wp.array(np.asarray(indices, np.int32).ravel(), dtype=wp.int32))
    wide = WideBvh([mesh], [np.arange(len(indices))])
    wide.collapse(0)
    wide.join()
    n = len(origins)
    assert n % PACKET == 0 and len(lanes) == n // PACKET
    rays = [wp.array(np.asarray(origins, np.float32), dtype=wp.vec3),
            wp.array(np.asarray(directions, np.float32), dtype=wp.vec3),
            wp.array(np.asarray(t_max, np.float32), dtype=float)]

    def outputs():  # found, t, u, v, normal, row; -7 where nothing is written
        return [wp.full(n, -7, dtype=wp.int32), wp.full(n, -7.0, dtype=float),
                wp.full(n, -7.0, dtype=float), wp.full(n, -7.0, dtype=float),
                wp.full(n, wp.vec3(-7.0), dtype=wp.vec3), wp.full(n, -7, dtype=wp.int32)]

    tree = [wide.nodes, wide.triangles, wide.rows, wide.root]
    single, packed = outputs(), outputs()
    bits = wp.zeros(len(lanes), dtype=wp.int32)
    overflow = wp.zeros(len(lanes), dtype=wp.int32)
    wp.launch(_singles, n, inputs=tree + rays + single)
    wp.launch(_packets, len(lanes), inputs=tree + rays
              + [wp.array(np.asarray(lanes, np.int32), dtype=wp.int32)] + packed
              + [bits, overflow])
    single = [a.numpy() for a in single]
    packed = [a.numpy() for a in packed]
    assert not overflow.numpy().any()
    traced = ((np.asarray(lanes)[:, None] >> np.arange(PACKET)) & 1).astype(bool).ravel()
    for name, a, b in zip(["found", "t", "u", "v", "normal", "row"], single, packed):
        np.testing.assert_array_equal(b[traced], a[traced], err_msg=name)
        assert (b[~traced] == -7).all(), name
    np.testing.assert_array_equal(
        bits.numpy(), ((single[0].reshape(-1, PACKET) == 1) & traced.reshape(-1, PACKET))
        @ (1 << np.arange(PACKET)))
    return wide, single[0], single[1], single[5]


def coherent_packets(rng, packets, target, spread, lanes_spread):
    """Packets of PACKET rays from one eye, each packet towards a point near `target` (within
    `spread`), its rays fanned within `lanes_spread` of that direction."""
    eye = np.asarray(target) + rng.normal(size=3) * 0.1 + (0.3, -0.2, 6.0)
    aims = np.asarray(target) + rng.uniform(-spread, spread, size=(packets, 3)) * (1, 1, 0)
    aims = np.repeat(aims, PACKET, axis=0) + rng.normal(size=(packets * PACKET, 3)) \
        * lanes_spread
    directions = aims - eye
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    return np.broadcast_to(eye, directions.shape), directions


def test_packets_give_the_single_ray_hits_on_a_soup():
    """Coherent packets (one eye, neighbouring directions), diverging ones (rays that share
    nothing, shear axes that differ within a packet), per-lane t_max (some end before their
    hit), rays that miss, and packets with lanes not traced (none, some, all)."""
    rng = np.random.default_rng(17)
    points = rng.normal(size=(6000, 3))
    indices = rng.integers(0, len(points), size=(20000, 3))
    o1, d1 = coherent_packets(rng, 1500, (0.0, 0.0, 0.0), 3.0, 0.002)
    o2, d2 = unit_rays(rng, 1500 * PACKET)
    origins, directions = np.concatenate([o1, o2]), np.concatenate([d1, d2])
    t_max = np.where(rng.uniform(size=len(origins)) < 0.2, rng.uniform(0.5, 8.0,
                                                                         len(origins)), 1e30)
    lanes = np.full(len(origins) // PACKET, (1 << PACKET) - 1)
    lanes[::3] = rng.integers(0, 1 << PACKET, size=len(lanes[::3]))
    lanes[1::7] = 0
    _, found, _, _ = assert_packets_match_single_rays(points, indices, origins, directions, t_max,
                                                   lanes)
    assert 0.2 < found[:len(o1)].mean() < 0.9 and 0.2 < found[len(o1):].mean() < 0.9


def test_packets_break_ties_as_single_rays_through_a_grid_s_edges_and_vertices():
    """A flat grid hit through its vertices and edge midpoints (two or more triangles at
    exactly the same t): packets straight down and packets from an eye above (lanes half a
    cell apart), and the same rays in packets of other rays, each give the single-ray
    query's triangle (both take the lowest slot among those hit at that t)."""
    k = 64
    points, indices = unit_grid(k)
    targets, down, eye, slanted = grid_targets(k)
    origins = np.concatenate([targets + (0.0, 0.0, 5.0), np.broadcast_to(eye, targets.shape)])
    directions = np.concatenate([down, slanted])
    lanes = np.full(len(origins) // PACKET, (1 << PACKET) - 1)
    wide, found, t, row = assert_packets_match_single_rays(points, indices, origins,
                                                           directions,
                                                           np.full(len(origins), 1e30), lanes)
    # Every ray straight down hits; slanted rays exactly through a vertex may slip through
    # (132 of 16 129 here: as many in wp.Mesh's query).
    assert found[:len(targets)].all() and found.mean() > 0.99
    np.testing.assert_array_equal(t[:len(targets)], 5.0)
    # The same rays in other packets (other neighbours, so other visiting orders): the same
    # triangles.
    order = np.random.default_rng(3).permutation(len(origins))
    _, found_again, t_again, row_again = assert_packets_match_single_rays(
        points, indices, origins[order], directions[order], np.full(len(origins), 1e30), lanes)
    np.testing.assert_array_equal(row_again, row[order])
    # Straight down, the reported triangle's closed area holds the point (x, y) (exact: the
    # corners and points are halves), and every point has two or more such triangles.
    q = targets[:, :2]
    corners = points[indices[row[:len(targets)]]][..., :2]

    def cross(p, a, b):
        return (a[..., 0] - p[..., 0]) * (b[..., 1] - p[..., 1]) \
            - (a[..., 1] - p[..., 1]) * (b[..., 0] - p[..., 0])

    w = np.stack([cross(corners[:, 1], corners[:, 2], q), cross(corners[:, 2], corners[:, 0], q),
                  cross(corners[:, 0], corners[:, 1], q)], -1)
    assert ((w >= 0).all(-1) | (w <= 0).all(-1)).all()
    assert (w == 0).any(-1).all()  # on an edge of the triangle: shared with another


@wp.kernel
def _any_packets(nodes: wp.array(dtype=wp.float32), triangles: wp.array(dtype=wp.float32),
                 root: int, parents: wp.array(dtype=wp.int32), hints: wp.array(dtype=wp.int32),
                 keys: wp.array(dtype=int), origins: wp.array(dtype=wp.vec3),
                 directions: wp.array(dtype=wp.vec3), t_max: wp.array(dtype=float),
                 lanes: wp.array(dtype=wp.int32), bits: wp.array(dtype=wp.int32),
                 after: wp.array(dtype=wp.int32), overflow: wp.array(dtype=wp.int32)):
    """Per packet k (rays k·PACKET + lane): wide_any_packet led by hint `keys[k]` (a key < 0:
    the packet's own entry k, set to node −key first), and that hint after it."""
    k = wp.tid()
    key = keys[k]
    if key < 0:
        key = k
        hints[k] = -keys[k]
    full = int(0)
    bits[k] = wide_any_packet(nodes, triangles, root, parents, hints, key, origins, directions,
                              k * PACKET, lanes[k], t_max, full)
    after[k] = hints[key & (hints.shape[0] - 1)]
    overflow[k] = full


def trace_any_packets(wide, origins, directions, t_max, lanes, keys=None, hints=None):
    """`_any_packets` over packets of PACKET consecutive rays (keys 0 and the tree's own
    hints by default): each ray's bit (traced lanes only) and each packet's hint after it."""
    packets = len(lanes)
    keys = np.zeros(packets) if keys is None else keys
    hints = wide.hints if hints is None else hints
    bits, after, overflow = (wp.zeros(packets, dtype=wp.int32) for _ in range(3))
    wp.launch(_any_packets, packets, inputs=[
        wide.nodes, wide.triangles, wide.root, wide.parents, hints,
        wp.array(np.asarray(keys, np.int64), dtype=int),
        wp.array(np.asarray(origins, np.float32), dtype=wp.vec3),
        wp.array(np.asarray(directions, np.float32), dtype=wp.vec3),
        wp.array(np.asarray(t_max, np.float32), dtype=float),
        wp.array(np.asarray(lanes, np.int32), dtype=wp.int32), bits, after, overflow])
    assert not overflow.numpy().any()
    return ((bits.numpy()[:, None] >> np.arange(PACKET)) & 1).ravel(), after.numpy()


def lane_bits(lanes):
    """Per ray of packets with traced `lanes`, whether it is traced."""
    return ((np.asarray(lanes)[:, None] >> np.arange(PACKET)) & 1).astype(bool).ravel()


def assert_any_packets_match_single_rays(wide, origins, directions, t_max, lanes, keys=None,
                                         hints=None):
    """`wide_any_packet` on packets of PACKET consecutive rays (`lanes`: the traced ones of
    each; `keys` and `hints` as `trace_any_packets` takes them) answers `wide_any` for every
    traced ray (its bit), and sets no bit of a lane not traced. Returns `wide_any`'s answers."""
    assert len(origins) == len(lanes) * PACKET
    single = trace_hinted(wide, np.zeros(len(origins)), origins, directions, t_max,
                          wp.zeros(HINTS, dtype=wp.int32))
    assert not single[:, 2].any()
    plain = single[:, 1]
    bits, _ = trace_any_packets(wide, origins, directions, t_max, lanes, keys, hints)
    np.testing.assert_array_equal(bits, plain * lane_bits(lanes))
    return plain


def patch_packets(lo, hi, z, columns, rows):
    """Points of a columns × rows grid over [lo, hi] in x, y at height z, in packets of 4 × 2
    neighbours (the renderer's pixels of a packet), packet after packet."""
    x, y = np.meshgrid(np.linspace(lo[0], hi[0], columns), np.linspace(lo[1], hi[1], rows))
    grid = np.stack([x, y, np.full(x.shape, z)], -1)  # rows × columns
    blocks = grid.reshape(rows // 2, 2, columns // 4, 4, 3).transpose(0, 2, 1, 3, 4)
    return blocks.reshape(-1, 3)


@pytest.mark.parametrize("parts", [1, 2])
def test_shadow_packets_towards_a_light_answer_as_single_rays(parts):
    """The renderer's shadow packets: 4 × 2 neighbouring points of a patch through the blob
    (some inside it, some outside) towards a point light (each ray up to the light, some
    ending early) and towards a distant light (unbounded), some lanes not traced; led by the
    hint of the packet before (as the renderer traces them) and by hints naming every node of
    the tree at random: the occluded rays are `wide_any`'s, ray by ray."""
    rng = np.random.default_rng(19)
    points, indices = blob_triangles(20000)
    wide = tree_of(points, indices, parts)
    lo, hi = points.min(axis=0), points.max(axis=0)
    size = hi - lo
    origins = patch_packets(lo - 0.3 * size, hi + 0.3 * size, (lo[2] + hi[2]) / 2, 128, 64)
    light = (lo + hi) / 2 + (0.1, 0.05, 2.0) * size
    to_light = light - origins
    distance = np.linalg.norm(to_light, axis=1)
    early = rng.uniform(size=len(origins)) < 0.2
    t_point = np.where(early, distance * rng.uniform(0.2, 1.0, len(origins)), distance)
    sun = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    lanes = np.full(len(origins) // PACKET, (1 << PACKET) - 1)
    lanes[::3] = rng.integers(0, 1 << PACKET, size=len(lanes[::3]))
    lanes[1::7] = 0
    nodes = tree_nodes(wide)
    for directions, t_max in [(to_light / distance[:, None], t_point),
                              (np.broadcast_to(sun, origins.shape), np.full(len(origins), 1e30))]:
        occluded = assert_any_packets_match_single_rays(wide, origins, directions, t_max, lanes)
        assert 0.2 < occluded.mean() < 0.8
        assert_any_packets_match_single_rays(
            wide, origins, directions, t_max, lanes, keys=-rng.choice(nodes, size=len(lanes)),
            hints=wp.zeros(1 << 15, dtype=wp.int32))


def test_diverging_packets_answer_as_single_rays():
    """Packets of rays that share nothing (shear axes and near planes that differ within a
    packet) and coherent packets from one eye, on a soup, each ray up to its own t_max (some
    end before their hit), some lanes not traced."""
    rng = np.random.default_rng(23)
    points = rng.normal(size=(6000, 3))
    indices = rng.integers(0, len(points), size=(20000, 3))
    wide = tree_of(points, indices)
    o1, d1 = coherent_packets(rng, 1500, (0.0, 0.0, 0.0), 3.0, 0.002)
    o2, d2 = unit_rays(rng, 1500 * PACKET)
    origins, directions = np.concatenate([o1, o2]), np.concatenate([d1, d2])
    t_max = np.where(rng.uniform(size=len(origins)) < 0.5,
                     rng.uniform(0.5, 8.0, len(origins)), 1e30)
    lanes = np.full(len(origins) // PACKET, (1 << PACKET) - 1)
    lanes[::3] = rng.integers(0, 1 << PACKET, size=len(lanes[::3]))
    lanes[1::7] = 0
    occluded = assert_any_packets_match_single_rays(wide, origins, directions, t_max, lanes)
    assert 0.2 < occluded[:len(o1)].mean() < 0.9 and 0.2 < occluded[len(o1):].mean() < 0.9


def test_shadow_packets_through_a_grid_s_edges_and_vertices():
    """A flat grid's vertices, edge midpoints and cell centres (where two or more triangles
    meet: watertight or not): packets straight down onto them, slanted from an eye above,
    and leaving from them upwards (a hit at t = 0 counts): `wide_any`'s answers, and every
    ray straight down or from the grid occluded."""
    k = 64
    points, indices = unit_grid(k)
    wide = tree_of(points, indices)
    targets, down, eye, slanted = grid_targets(k)
    up = np.tile([0.1, 0.2, 1.0] / np.linalg.norm([0.1, 0.2, 1.0]), (len(targets), 1))
    origins = np.concatenate([targets + (0.0, 0.0, 5.0), np.broadcast_to(eye, targets.shape),
                              targets])
    directions = np.concatenate([down, slanted, up])
    lanes = np.full(len(origins) // PACKET, (1 << PACKET) - 1)
    occluded = assert_any_packets_match_single_rays(wide, origins, directions,
                                                    np.full(len(origins), 10.0 * k), lanes)
    n = len(targets)
    assert occluded[:n].all() and occluded[2 * n:].all()
    assert occluded[n:2 * n].mean() > 0.99  # slanted rays exactly through a vertex may slip


def test_shadow_packets_end_before_a_triangle_at_t_max():
    """Packets of rays from nearby origins towards nearby points inside one of a grid's
    triangles (so that a leaf meets many rays of a packet, and every ray one triangle), each
    ending at its hit's t (as `wide_hit` finds it) exactly, one float before it, one float
    after it, or a millionth beyond: [0, t_max) excludes t_max, so the first two are not
    occluded, the last is; one float after, the box test (its entry rounded past the
    triangle's t) may cull the hit, in both queries alike."""
    rng = np.random.default_rng(29)
    k = 16
    points, indices = unit_grid(k)
    packets = 512
    n = packets * PACKET
    cells = rng.integers(0, k, size=(packets, 2)).astype(float)
    # Inside triangle (a, b, c) or (a, c, d) of the cell, a tenth of a cell from its edges.
    inside = np.where(rng.uniform(size=(packets, 1)) < 0.5, (0.7, 0.2), (0.2, 0.7))
    targets = np.repeat(cells + inside, PACKET, axis=0) \
        + rng.uniform(-0.05, 0.05, size=(n, 2))
    targets = np.concatenate([targets, np.zeros((n, 1))], axis=1)
    eyes = np.repeat(np.concatenate([rng.uniform(-2.0, 2.0, (packets, 2)),
                                     rng.uniform(1.0, 3.0, (packets, 1))], axis=1), PACKET, 0)
    origins = np.repeat(cells + inside, PACKET, axis=0) @ np.eye(2, 3) + eyes \
        + rng.normal(size=(n, 3)) * 0.01
    directions = targets - origins
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    wide, f, i = trace_both(points, indices, origins, directions, np.full(n, 1e30))
    assert i[:, 0].all()
    t = f[:, 0].astype(np.float32)
    case = rng.integers(0, 4, size=n)
    t_max = np.select([case == 0, case == 1, case == 2],
                      [t, np.nextafter(t, np.float32(0)), np.nextafter(t, np.float32(np.inf))],
                      t + t * np.float32(1e-6)).astype(np.float32)
    lanes = np.full(n // PACKET, (1 << PACKET) - 1)
    occluded = assert_any_packets_match_single_rays(wide, origins, directions, t_max, lanes)
    np.testing.assert_array_equal(occluded[case != 2], case[case != 2] == 3)
    assert occluded[case == 2].mean() > 0.9


def test_one_ray_packets_lead_the_hint_as_single_rays_do():
    """Packets of one ray, traced in turn under one key, walk the tree as `wide_any_hinted`
    walks it alone: the same hint after every ray (and the same answers)."""
    points, indices = blob_triangles(20000)
    wide = tree_of(points, indices)
    lo, hi = points.min(axis=0), points.max(axis=0)
    size = hi - lo
    origins = patch_packets(lo - 0.3 * size, hi + 0.3 * size, (lo[2] + hi[2]) / 2, 64, 32)
    to_light = (lo + hi) / 2 + (0.1, 0.05, 2.0) * size - origins
    t_max = np.linalg.norm(to_light, axis=1)
    directions = to_light / t_max[:, None]
    single = trace_hinted(wide, np.zeros(len(origins)), origins, directions, t_max,
                          wp.zeros(HINTS, dtype=wp.int32))
    lone = np.arange(len(origins)) * PACKET + np.arange(len(origins)) % PACKET
    spread = [np.zeros((len(origins) * PACKET,) + a.shape[1:]) for a in (origins, t_max)]
    spread[0][lone], spread[1][lone] = origins, t_max
    spread_directions = np.zeros_like(spread[0])
    spread_directions[lone] = directions
    bits, after = trace_any_packets(wide, spread[0], spread_directions, spread[1],
                                    1 << (np.arange(len(origins)) % PACKET),
                                    hints=wp.zeros(HINTS, dtype=wp.int32))
    np.testing.assert_array_equal(bits[lone], single[:, 1])
    np.testing.assert_array_equal(after, single[:, 3])
    assert 0.2 < single[:, 1].mean() < 0.8 and len(np.unique(single[:, 3])) > 10
