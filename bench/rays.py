"""Rays per second per core: warpshade's Warp queries against Embree (embreex) on the same rays.

Warp is measured twice on each ray set: with `wp.Mesh`'s own binary-BVH queries
(`wp.mesh_query_ray`, `wp.mesh_query_ray_anyhit`) and with the 8-wide BVH the renderer traces
(`warpshade/wide_bvh.py`), on the same mesh; the two must agree on every ray. The wide
shadow query is the renderer's, led by where the ray before it found its occluder. Both and
Embree's single-ray queries are alternated (A B C A B C ...) on the same arrays. The camera
rays are traced once more as the renderer's packets (`wide_closest_packet`, PACKET_COLUMNS ×
PACKET_ROWS neighbouring pixels each, the packets row by row), alternated with the rest, and
must give every ray the single-ray query's hit. The shadow rays are traced once more as the
renderer's packets (`wide_any_packet`: the same pixels a packet, the packets in the renderer's
order, light by light within a packet, the lanes those pixels whose ray to the light exists),
alternated with the single-ray shadow query, and must give every ray its answer.

The primary rays are the camera rays of the stage (pixel centres); the shadow rays are the ones
the renderer traces: from each primary hit facing the camera, towards every shadowed light that
faces the point (N·L > 0), offset as in docs/contract.md. Both engines trace the identical
arrays on one core (one Warp launch runs on one core; embreex traces on one thread), timed by
that thread's CPU time (`time.thread_time`), so that waiting for a core on a loaded machine
does not count.

    python bench/rays.py STAGE [--repeat 3] [--baseline COMMIT]

With `--baseline`, another commit's `warpshade/wide_bvh.py` is imported beside the working
tree's and traced alternated with it on the same rays (what a change to the wide BVH gained).
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import warp as wp

from warpshade import RenderSettings, runtime, usd
from warpshade.accel import BVH_CONSTRUCTOR, BVH_LEAF_SIZE
from warpshade import wide_bvh
from warpshade.render import (BLOCK_PACKETS, OFFSET_POSITION_FRACTION, OFFSET_SCENE_FRACTION,
                              PACKET_COLUMNS, PACKET_ROWS, PIXEL_BLOCK)
from warpshade.scene import LIGHT_POINT

wp.set_module_options({"enable_backward": False})  # the wide queries have no adjoints

ROOT = Path(__file__).resolve().parents[1]


@wp.kernel
def closest_kernel(mesh: wp.uint64, origins: wp.array(dtype=wp.vec3),
                   directions: wp.array(dtype=wp.vec3), t_out: wp.array(dtype=float),
                   face_out: wp.array(dtype=int), u_out: wp.array(dtype=float),
                   v_out: wp.array(dtype=float)):
    i = wp.tid()
    q = wp.mesh_query_ray(mesh, origins[i], directions[i], 1.0e30)
    face_out[i] = -1
    if q.result:
        t_out[i] = q.t
        face_out[i] = q.face
        u_out[i] = q.u
        v_out[i] = q.v


@wp.kernel
def occluded_kernel(mesh: wp.uint64, origins: wp.array(dtype=wp.vec3),
                    directions: wp.array(dtype=wp.vec3), t_max: wp.array(dtype=float),
                    out: wp.array(dtype=int)):
    i = wp.tid()
    out[i] = wp.where(wp.mesh_query_ray_anyhit(mesh, origins[i], directions[i], t_max[i]), 1, 0)


def wide_kernels(wide):
    """The closest-hit and any-hit kernels of the wide BVH module `wide` (warpshade.wide_bvh,
    or another commit's copy of it from `wide_at`), one Warp module each."""
    wide_hit, wide_any = wide.wide_hit, wide.wide_any

    @wp.kernel(module="unique", enable_backward=False)
    def closest(nodes: wp.array(dtype=wp.float32), triangles: wp.array(dtype=wp.float32),
                rows: wp.array(dtype=wp.int32), root: int, origins: wp.array(dtype=wp.vec3),
                directions: wp.array(dtype=wp.vec3), t_out: wp.array(dtype=float),
                face_out: wp.array(dtype=int), u_out: wp.array(dtype=float),
                v_out: wp.array(dtype=float)):
        i = wp.tid()
        h = wide_hit(nodes, triangles, rows, root, origins[i], directions[i], 1.0e30)
        face_out[i] = -1
        if h.found != 0:
            t_out[i] = h.t
            face_out[i] = h.row
            u_out[i] = h.u
            v_out[i] = h.v

    # The renderer's shadow query, led by the hint of the last ray of its key (the rays come
    # light by light, neighbouring pixels one after the other, so one key serves); a commit
    # from before the hints has the plain any-hit query only.
    HINTED = hasattr(wide, "wide_any_hinted")
    wide_any_hinted = getattr(wide, "wide_any_hinted", None)

    @wp.kernel(module="unique", enable_backward=False)
    def occluded(nodes: wp.array(dtype=wp.float32), triangles: wp.array(dtype=wp.float32),
                 root: int, parents: wp.array(dtype=wp.int32),
                 hints: wp.array(dtype=wp.int32), origins: wp.array(dtype=wp.vec3),
                 directions: wp.array(dtype=wp.vec3), t_max: wp.array(dtype=float),
                 out: wp.array(dtype=int)):
        i = wp.tid()
        overflow = int(0)
        if wp.static(HINTED):
            out[i] = wide_any_hinted(nodes, triangles, root, parents, hints, 0, origins[i],
                                     directions[i], t_max[i], overflow)
        else:
            out[i] = wide_any(nodes, triangles, root, origins[i], directions[i], t_max[i],
                              overflow)

    # The camera rays as packets of neighbouring pixels (a commit from before the packets
    # has none).
    PACKETS = hasattr(wide, "wide_closest_packet")
    wide_closest_packet = getattr(wide, "wide_closest_packet", None)
    PACKET = getattr(wide, "PACKET", 1)

    @wp.kernel(module="unique", enable_backward=False)
    def closest_packets(nodes: wp.array(dtype=wp.float32),
                        triangles: wp.array(dtype=wp.float32), rows: wp.array(dtype=wp.int32),
                        root: int, origins: wp.array(dtype=wp.vec3),
                        directions: wp.array(dtype=wp.vec3), t_max: wp.array(dtype=float),
                        lanes: wp.array(dtype=wp.int32), found: wp.array(dtype=wp.int32),
                        t_out: wp.array(dtype=float), u_out: wp.array(dtype=float),
                        v_out: wp.array(dtype=float), normal_out: wp.array(dtype=wp.vec3),
                        row_out: wp.array(dtype=wp.int32)):
        k = wp.tid()
        overflow = int(0)
        if wp.static(PACKETS):
            wide_closest_packet(nodes, triangles, rows, root, origins, directions, k * PACKET,
                                lanes[k], t_max, found, t_out, u_out, v_out, normal_out,
                                row_out, overflow)

    # The shadow rays as packets, each led by the hint of its key (a commit from before the
    # shadow packets has none).
    ANY_PACKETS = hasattr(wide, "wide_any_packet")
    wide_any_packet = getattr(wide, "wide_any_packet", None)

    @wp.kernel(module="unique", enable_backward=False)
    def occluded_packets(nodes: wp.array(dtype=wp.float32),
                         triangles: wp.array(dtype=wp.float32), root: int,
                         parents: wp.array(dtype=wp.int32), hints: wp.array(dtype=wp.int32),
                         origins: wp.array(dtype=wp.vec3), directions: wp.array(dtype=wp.vec3),
                         t_max: wp.array(dtype=float), lanes: wp.array(dtype=wp.int32),
                         keys: wp.array(dtype=int), out: wp.array(dtype=wp.int32)):
        k = wp.tid()
        overflow = int(0)
        if wp.static(ANY_PACKETS):
            out[k] = wide_any_packet(nodes, triangles, root, parents, hints, keys[k], origins,
                                     directions, k * PACKET, lanes[k], t_max, overflow)

    return (closest, occluded, (closest_packets if PACKETS else None),
            (occluded_packets if ANY_PACKETS else None), PACKET)


def wide_at(commit: str):
    """warpshade/wide_bvh.py as it is at `commit`, imported as a module of its own (beside
    the working tree's, so that both trace in one process)."""
    source = subprocess.run(["git", "-C", str(ROOT), "show", f"{commit}:warpshade/wide_bvh.py"],
                            check=True, capture_output=True, text=True).stdout
    name = "_wide_bvh_" + re.sub(r"\W", "_", commit)
    path = Path(tempfile.mkdtemp(prefix="warpshade-rays-")) / f"{name}.py"
    path.write_text(source)  # Warp reads a kernel's source back from its file
    spec = importlib.util.spec_from_file_location(f"warpshade.{name}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


class WideTracer:
    """A wide BVH module's tree over one mesh and its kernels, tracing a fixed ray set."""

    def __init__(self, wide, mesh: wp.Mesh, triangles: int):
        (self.closest, self.occluded, self.closest_packets, self.occluded_packets,
         self.packet) = wide_kernels(wide)
        self.tree = wide.WideBvh([mesh], [np.arange(triangles)])
        start = time.perf_counter()
        self.tree.collapse(0)
        self.tree.join()
        self.collapse_s = time.perf_counter() - start

    def primary(self, o, d, out):
        tree = self.tree
        wp.launch(self.closest, dim=len(o), inputs=[tree.nodes, tree.triangles, tree.rows,
                                                    tree.root, o, d, *out])

    def packets(self, o, d, t_max, lanes, out):
        """Rays in packets (`packet_order`), `lanes` the traced rays of each; `out`: found, t,
        u, v, normal, row, in the same order."""
        tree = self.tree
        wp.launch(self.closest_packets, dim=len(lanes),
                  inputs=[tree.nodes, tree.triangles, tree.rows, tree.root, o, d, t_max, lanes,
                          *out])

    def shadow_packets(self, o, d, t_max, lanes, keys, out):
        """Shadow rays in packets (`shadow_packets`): per packet, its occluded lanes as bits."""
        tree = self.tree
        wp.launch(self.occluded_packets, dim=len(lanes),
                  inputs=[tree.nodes, tree.triangles, tree.root, tree.parents, tree.hints, o, d,
                          t_max, lanes, keys, out])

    def shadow(self, o, d, t_max, out):
        tree = self.tree
        none = wp.zeros(1, dtype=wp.int32)  # a commit's tree from before the hints
        wp.launch(self.occluded, dim=len(o), inputs=[
            tree.nodes, tree.triangles, tree.root, getattr(tree, "parents", none),
            getattr(tree, "hints", none), o, d, t_max, out])


def camera_rays(scene):
    width, height = scene.resolution
    cam = scene.camera
    i, j = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    x = 2 * i / width - 1
    y = 1 - 2 * j / height
    d = np.stack([x * cam.horizontal_aperture / 2 / cam.focal_length,
                  y * cam.vertical_aperture / 2 / cam.focal_length, -np.ones_like(x)], -1)
    m = cam.world_from_camera
    d = d.reshape(-1, 3) @ m[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(m[:3, 3], d.shape)
    return o.astype(np.float32), d.astype(np.float32)


def packet_order(width, height):
    """The renderer's packets of camera rays: blocks of PACKET_COLUMNS × PACKET_ROWS pixels,
    row by row; per lane its pixel (row-major), −1 past the image's edge."""
    i, j = np.meshgrid(np.arange(PACKET_COLUMNS), np.arange(PACKET_ROWS))
    bi, bj = np.meshgrid(np.arange(0, width, PACKET_COLUMNS), np.arange(0, height, PACKET_ROWS))
    x = bi.reshape(-1, 1) + i.reshape(1, -1)
    y = bj.reshape(-1, 1) + j.reshape(1, -1)
    return np.where((x < width) & (y < height), y * width + x, -1).ravel()


def tile_packet_order(width, height, tile_rows):
    """The renderer's packets of a frame (render.camera_entry's order, one sample): tiles of
    `tile_rows` rows, in each the blocks of PIXEL_BLOCK columns in turn, in a block the packets
    of PACKET_COLUMNS × PACKET_ROWS pixels row by row. Returns per lane its pixel (row-major),
    −1 past the tile's or the image's edge, and per packet its tile's first row."""
    k = np.arange(PACKET_COLUMNS * PACKET_ROWS)
    order, starts = [], []
    for row0 in range(0, height, tile_rows):
        rows = min(tile_rows, height - row0)
        in_block = BLOCK_PACKETS * -(-rows // PACKET_ROWS)
        block, local = np.divmod(np.arange(-(-width // PIXEL_BLOCK) * in_block), in_block)
        i = (block * PIXEL_BLOCK + local % BLOCK_PACKETS * PACKET_COLUMNS)[:, None] \
            + k % PACKET_COLUMNS
        j = (row0 + local // BLOCK_PACKETS * PACKET_ROWS)[:, None] + k // PACKET_COLUMNS
        order.append(np.where((i < width) & (j < row0 + rows), j * width + i, -1).ravel())
        starts.append(np.full(len(block), row0))
    return np.concatenate(order), np.concatenate(starts)


def shadow_packets(order, row0, pixels, lights, light_count):
    """The shadow rays (ray r from pixel `pixels[r]` towards light `lights[r]`) as the
    renderer traces them in packets: per packet of `order` (per lane its pixel, −1 for none;
    `row0`: per packet its tile's first row), light by light, the lanes whose pixel has a ray
    towards that light. Returns per lane its ray (−1: none), and per packet its lanes as bits
    and its hint key (the renderer's: the tile's first row × `light_count` + light)."""
    shadowed = np.unique(lights)
    ray_of = np.full((light_count, max(order.max(), pixels.max()) + 1), -1)
    ray_of[lights, pixels] = np.arange(len(pixels))
    packets = order.reshape(-1, wide_bvh.PACKET)
    rays = ray_of[shadowed][:, np.maximum(packets, 0)]  # light × packet × lane
    rays = np.where(packets >= 0, rays, -1).transpose(1, 0, 2)
    keys = row0[:, None] * light_count + shadowed[None, :]
    lanes = ((rays >= 0) << np.arange(wide_bvh.PACKET)).sum(axis=2)
    return rays.reshape(-1), lanes.reshape(-1).astype(np.int32), keys.reshape(-1)


def shadow_rays(scene, o, d, t, face, u, v):
    """The renderer's shadow rays of the camera rays' hits, light by light (origins,
    directions, t_max), and each one's pixel and light."""
    tris = scene.triangles
    hit = face >= 0
    p = (o[hit] + t[hit, None] * d[hit]).astype(np.float64)
    f = face[hit]
    pts = tris.points[tris.indices[f]].astype(np.float64)
    ng = np.cross(pts[:, 1] - pts[:, 0], pts[:, 2] - pts[:, 0])
    ng /= np.linalg.norm(ng, axis=1, keepdims=True)
    nrm = tris.normals[tris.normal_index[f]].astype(np.float64)
    n = u[hit, None] * nrm[:, 0] + v[hit, None] * nrm[:, 1] + (1 - u[hit] - v[hit])[:, None] * nrm[:, 2]
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    front = np.einsum("ij,ij->i", -d[hit], n) >= 0
    lift = OFFSET_SCENE_FRACTION * scene.extent + OFFSET_POSITION_FRACTION * np.abs(p).max(1)
    origins, dirs, tmax, pixels, light = [], [], [], [], []
    lights = scene.lights
    for k in range(lights.count):
        if not lights.shadowed[k]:
            continue
        if lights.kind[k] == LIGHT_POINT:
            to_light = lights.vector[k] - p
            to_light /= np.linalg.norm(to_light, axis=1, keepdims=True)
        else:
            to_light = np.broadcast_to(lights.vector[k], p.shape)
        facing = front & (np.einsum("ij,ij->i", n, to_light) > 0)
        side = np.where(np.einsum("ij,ij->i", ng, to_light) < 0, -1.0, 1.0)
        start = p + (side * lift)[:, None] * ng
        if lights.kind[k] == LIGHT_POINT:
            delta = lights.vector[k] - start
            dist = np.linalg.norm(delta, axis=1)
            direction, limit = delta / dist[:, None], dist
        else:
            direction, limit = to_light, np.full(len(p), 1e30)
        origins.append(start[facing])
        dirs.append(direction[facing])
        tmax.append(limit[facing])
        pixels.append(np.flatnonzero(hit)[facing])
        light.append(np.full(int(facing.sum()), k))
    return (np.concatenate(origins).astype(np.float32), np.concatenate(dirs).astype(np.float32),
            np.concatenate(tmax).astype(np.float32), np.concatenate(pixels),
            np.concatenate(light))


def alternated_medians(fns, repeat):
    """Median CPU seconds of the calling thread for each of `fns`, run in turn A B A B ...
    `repeat` times. CPU time, not wall time: on a shared machine a trace that waits for the
    core is not charged for the wait, so the figures are per core."""
    times = [[] for _ in fns]
    for _ in range(repeat):
        for fn, out in zip(fns, times):
            start = time.thread_time()
            fn()
            out.append(time.thread_time() - start)
    return [statistics.median(t) for t in times]


def measure(stage_path: str, repeat: int = 3, baseline: str | None = None) -> dict:
    """Rays per second per core on the stage's primary and shadow rays. With `baseline` (a
    commit), that commit's wide BVH is traced too, alternated with the working tree's on the
    same rays (keys `baseline_*`), and must agree with it on every ray."""
    from embreex import rtcore_scene as rtcs
    from embreex.mesh_construction import TriangleMesh

    runtime.init()
    scene = usd.load_scene(usd.open_stage(stage_path), RenderSettings())
    tris = scene.triangles  # one wp.Mesh over every triangle: Warp's own traversal, measured
    mesh = wp.Mesh(points=wp.array(tris.points, dtype=wp.vec3),
                   indices=wp.array(tris.indices[:tris.mesh_count].ravel(), dtype=wp.int32),
                   bvh_constructor=BVH_CONSTRUCTOR, bvh_leaf_size=BVH_LEAF_SIZE)
    o, d = camera_rays(scene)
    n = len(o)
    arrays = {k: wp.array(v, dtype=wp.vec3) for k, v in (("o", o), ("d", d))}
    t_out, u_out, v_out = (wp.zeros(n, dtype=float) for _ in range(3))
    face_out = wp.zeros(n, dtype=int)

    embree = rtcs.EmbreeScene()
    start = time.perf_counter()
    TriangleMesh(embree, scene.triangles.points, scene.triangles.indices)
    embree_build = time.perf_counter() - start
    embree.run(o[:16], d[:16])  # commit

    tracers = {"wide": WideTracer(wide_bvh, mesh, tris.mesh_count)}
    if baseline:
        tracers["baseline"] = WideTracer(wide_at(baseline), mesh, tris.mesh_count)
    primary_out = {name: [wp.zeros(n, dtype=float), wp.zeros(n, dtype=int),
                          wp.zeros(n, dtype=float), wp.zeros(n, dtype=float)]
                   for name in tracers}

    def warp_primary():
        wp.launch(closest_kernel, dim=n, inputs=[mesh.id, arrays["o"], arrays["d"], t_out,
                                                  face_out, u_out, v_out])

    # The same rays in packets of neighbouring pixels (a lane past the edge repeats pixel 0,
    # not traced).
    order = packet_order(*scene.resolution)
    packed = np.maximum(order, 0)
    packet_in = [wp.array(o[packed], dtype=wp.vec3), wp.array(d[packed], dtype=wp.vec3),
                 wp.full(len(order), 1.0e30, dtype=float),
                 wp.array(((order.reshape(-1, wide_bvh.PACKET) >= 0)
                           << np.arange(wide_bvh.PACKET)).sum(1).astype(np.int32),
                          dtype=wp.int32)]
    m = len(order)
    packet_out = {name: [wp.zeros(m, dtype=wp.int32), wp.zeros(m, dtype=float),
                         wp.zeros(m, dtype=float), wp.zeros(m, dtype=float),
                         wp.zeros(m, dtype=wp.vec3), wp.zeros(m, dtype=wp.int32)]
                  for name, t in tracers.items() if t.closest_packets is not None}
    primary = {"warp": warp_primary, "embree": lambda: embree.run(o, d)} | {
        name: (lambda t=t, out=primary_out[name]: t.primary(arrays["o"], arrays["d"], out))
        for name, t in tracers.items()} | {
        f"{name}_packets": (lambda t=tracers[name], out=out: t.packets(*packet_in, out))
        for name, out in packet_out.items()}
    for fn in primary.values():
        fn()  # compile / load
    primary_s = dict(zip(primary, alternated_medians(list(primary.values()), repeat)))
    so, sd, st, s_pixels, s_lights = shadow_rays(scene, o, d, t_out.numpy(), face_out.numpy(),
                                                 u_out.numpy(), v_out.numpy())
    s_arrays = [wp.array(so, dtype=wp.vec3), wp.array(sd, dtype=wp.vec3),
                wp.array(st, dtype=float)]
    s_out = wp.zeros(len(so), dtype=int)
    shadow_out = {name: wp.zeros(len(so), dtype=int) for name in tracers}

    def warp_shadow():
        wp.launch(occluded_kernel, dim=len(so), inputs=[mesh.id, *s_arrays, s_out])

    # The same rays in the renderer's packets (a lane without a ray repeats ray 0, not traced).
    tile_rows = RenderSettings().tile_rows
    s_rays, s_lanes, s_keys = shadow_packets(*tile_packet_order(*scene.resolution, tile_rows),
                                             s_pixels, s_lights, scene.lights.count)
    s_packed = np.maximum(s_rays, 0)
    s_packet_in = [wp.array(so[s_packed], dtype=wp.vec3), wp.array(sd[s_packed], dtype=wp.vec3),
                   wp.array(st[s_packed], dtype=float), wp.array(s_lanes, dtype=wp.int32),
                   wp.array(s_keys, dtype=int)]
    s_packet_out = {name: wp.zeros(len(s_lanes), dtype=wp.int32)
                    for name, t in tracers.items() if t.occluded_packets is not None}
    shadow = {"warp": warp_shadow,
              "embree": lambda: embree.run(so, sd, dists=st.copy(), query="OCCLUDED")} | {
        name: (lambda t=t, out=shadow_out[name]: t.shadow(*s_arrays, out))
        for name, t in tracers.items()} | {
        f"{name}_packets": (lambda t=tracers[name], out=out: t.shadow_packets(*s_packet_in, out))
        for name, out in s_packet_out.items()}
    for fn in shadow.values():
        fn()
    shadow_s = dict(zip(shadow, alternated_medians(list(shadow.values()), repeat)))

    e_hits = embree.run(so, sd, dists=st.copy(), query="OCCLUDED")
    occluded_agree = float(np.mean((np.asarray(e_hits) >= 0) == (s_out.numpy() == 1)))
    wide = tracers["wide"]
    results = {
        "triangles": int(scene.triangles.count), "primary_rays": n, "shadow_rays": len(so),
        "warp_primary_mrays_per_s": n / primary_s["warp"] / 1e6,
        "wide_primary_mrays_per_s": n / primary_s["wide"] / 1e6,
        "wide_shadow_mrays_per_s": len(so) / shadow_s["wide"] / 1e6,
        "wide_primary_hit_agreement": float(np.mean(
            (primary_out["wide"][1].numpy() >= 0) == (face_out.numpy() >= 0))),
        "wide_primary_t_equal": float(np.mean(primary_out["wide"][0].numpy()
                                              == t_out.numpy())),
        "wide_shadow_agreement": float(np.mean(shadow_out["wide"].numpy() == s_out.numpy())),
        "wide_collapse_s": wide.collapse_s,
        "wide_nodes": wide.tree.node_count[0], "wide_depth": wide.tree.depth[0],
        "embree_primary_mrays_per_s": n / primary_s["embree"] / 1e6,
        "warp_shadow_mrays_per_s": len(so) / shadow_s["warp"] / 1e6,
        "embree_shadow_mrays_per_s": len(so) / shadow_s["embree"] / 1e6,
        "wide_primary_over_embree": primary_s["embree"] / primary_s["wide"],
        "wide_shadow_over_embree": shadow_s["embree"] / shadow_s["wide"],
        "shadow_agreement": occluded_agree, "embree_build_s": embree_build,
    }
    if "wide" in packet_out:
        inside = order >= 0
        found, t, u, v, _, row = (a.numpy()[inside][np.argsort(order[inside])]
                                  for a in packet_out["wide"])
        single = [a.numpy() for a in primary_out["wide"]]
        hit = single[1] >= 0
        results |= {
            "wide_packets_primary_mrays_per_s": n / primary_s["wide_packets"] / 1e6,
            "packets_over_single": primary_s["wide"] / primary_s["wide_packets"],
            "packets_same_hits": float(np.mean((found == 1) == hit)),
            "packets_same_t_u_v_row": float(np.mean(
                (np.where(found == 1, row, -1) == single[1])
                & (~hit | ((t == single[0]) & (u == single[2]) & (v == single[3]))))),
        }
    if "wide" in s_packet_out:
        traced = s_rays >= 0
        bits = (s_packet_out["wide"].numpy()[:, None] >> np.arange(wide_bvh.PACKET)) & 1
        packet_occluded = np.zeros(len(so), dtype=int)
        packet_occluded[s_rays[traced]] = bits.ravel()[traced]
        results |= {
            "wide_shadow_packets_mrays_per_s": len(so) / shadow_s["wide_packets"] / 1e6,
            "shadow_packets_over_single": shadow_s["wide"] / shadow_s["wide_packets"],
            "shadow_packets_rays_per_packet": float(traced.sum() / (s_lanes != 0).sum()),
            "shadow_packets_same_answers": float(np.mean(packet_occluded
                                                         == shadow_out["wide"].numpy())),
        }
    if baseline:
        base, new = primary_out["baseline"], primary_out["wide"]
        results |= {
            "baseline": baseline,
            "baseline_primary_mrays_per_s": n / primary_s["baseline"] / 1e6,
            "baseline_shadow_mrays_per_s": len(so) / shadow_s["baseline"] / 1e6,
            "primary_speedup_over_baseline": primary_s["baseline"] / primary_s["wide"],
            "shadow_speedup_over_baseline": shadow_s["baseline"] / shadow_s["wide"],
            "baseline_primary_t_equal": float(np.mean(base[0].numpy() == new[0].numpy())),
            "baseline_primary_same_face": float(np.mean(base[1].numpy() == new[1].numpy())),
            "baseline_shadow_agreement": float(np.mean(shadow_out["baseline"].numpy()
                                                       == shadow_out["wide"].numpy())),
        }
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stage")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--baseline", metavar="COMMIT",
                        help="also trace COMMIT's wide BVH, alternated with the working tree's")
    args = parser.parse_args()
    print(json.dumps(measure(args.stage, args.repeat, args.baseline), indent=1))
