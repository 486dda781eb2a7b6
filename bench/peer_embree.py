"""The peer: what a competent Python user would write instead of warpshade.

Reads a USD stage with pxr (bench/peer_io.py, which says what it supports), traces rays with
Embree (``embreex``, single-threaded) and shades with vectorised NumPy by the same lighting
contract (docs/contract.md), then writes a float32 RGBA OpenEXR. It exists as the benchmark's
honest baseline.

    python bench/peer_embree.py STAGE -o OUT.exr [--res WxH] [--camera PATH] [--shadows]

A one-line timing breakdown goes to stderr.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh

from peer_io import PeerError, camera_rays, dot, find_camera, normalize, read_stage, write_exr


# --- Render ----------------------------------------------------------------------------------------

def f32(a):
    return np.ascontiguousarray(a, dtype=np.float32)


def render(scene, embree, origins, directions, timings):
    count = len(directions)
    start = time.perf_counter()
    hit = embree.run(f32(origins), f32(directions), output=1)
    timings["primary"] = time.perf_counter() - start

    start = time.perf_counter()
    rgba = np.zeros((count, 4))
    rows = np.flatnonzero(hit["primID"] >= 0)
    tri = hit["primID"][rows]
    u, v = hit["u"][rows, None].astype(float), hit["v"][rows, None].astype(float)
    d = directions[rows]
    p = origins[rows] + hit["tfar"][rows, None].astype(float) * d
    ng = scene["ng"][tri]
    corner = scene["normals"][tri]
    n = normalize((1 - u - v) * corner[:, 0] + u * corner[:, 1] + v * corner[:, 2])
    flip = scene["double_sided"][tri] & (dot(d, ng) > 0)
    ng[flip], n[flip] = -ng[flip], -n[flip]
    s = scene["surface"][tri]
    md, ms, mh = scene["md"][s], scene["ms"][s], scene["mh"][s][:, None]
    view = -d
    facing = dot(view, n) >= 0
    color = scene["ma"][s] * scene["ambient"]
    offset = 1e-4 * scene["diagonal"] + 1e-5 * np.abs(p).max(axis=1)
    shadow_time = 0.0
    for radiance, shadowed, position, direction in scene["lights"]:
        L = normalize(position - p) if position is not None else np.broadcast_to(direction, p.shape)
        n_dot_l = dot(n, L)
        lit = facing & (n_dot_l >= 0)  # elsewhere diffuse and specular are both 0
        if shadowed:
            t0 = time.perf_counter()
            idx = np.flatnonzero(lit)
            side = np.where(dot(ng[idx], L[idx]) >= 0, 1.0, -1.0)
            o = p[idx] + (side * offset[idx])[:, None] * ng[idx]
            if position is not None:
                to_light = position - o
                dist = np.linalg.norm(to_light, axis=1)
                occluded = embree.run(f32(o), f32(to_light / dist[:, None]), dists=f32(dist),
                                      query="OCCLUDED")
            else:
                occluded = embree.run(f32(o), f32(L[idx]), query="OCCLUDED")
            lit[idx[occluded != -1]] = False
            shadow_time += time.perf_counter() - t0
        i = np.flatnonzero(lit)
        r_dot_v = np.maximum(0.0, dot(2.0 * n_dot_l[i, None] * n[i] - L[i], view[i]))
        color[i] += radiance * (md[i] * n_dot_l[i, None] + ms[i] * r_dot_v[:, None] ** mh[i])
    rgba[rows, :3], rgba[rows, 3] = color, 1.0
    timings["shadows"] = shadow_time
    timings["shade"] = time.perf_counter() - start - shadow_time
    return rgba


def main(argv=None):
    parser = argparse.ArgumentParser(description="Embree + NumPy peer of warpshade render")
    parser.add_argument("stage")
    parser.add_argument("-o", "--output", required=True)
    parser.add_argument("--res", help="WxH (default: the stage's render settings, else 640x480)")
    parser.add_argument("--camera", help="camera prim path (default: the render settings')")
    parser.add_argument("--shadows", action="store_true", help="every light casts shadows")
    args = parser.parse_args(argv)
    res = None
    if args.res:
        try:
            res = tuple(int(x) for x in args.res.lower().split("x"))
            assert len(res) == 2 and min(res) > 0
        except (ValueError, AssertionError):
            parser.error(f"--res {args.res!r}: expected WxH, e.g. 1280x720")

    timings, start = {}, time.perf_counter()
    try:
        stage, t, scene, cameras = read_stage(args.stage, args.shadows)
        camera, (width, height) = find_camera(stage, t, cameras, args.camera, res)
        origins, directions = camera_rays(camera, t, width, height)
    except PeerError as error:
        print(f"peer_embree: error: {error}", file=sys.stderr)
        return 2
    timings["read"] = time.perf_counter() - start

    start = time.perf_counter()
    embree = rtcs.EmbreeScene()
    TriangleMesh(embree, f32(scene["points"]), np.ascontiguousarray(scene["tris"], np.int32))
    embree.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32))  # commits the BVH
    timings["build"] = time.perf_counter() - start

    rgba = render(scene, embree, origins, directions, timings)

    start = time.perf_counter()
    write_exr(args.output, rgba.reshape(height, width, 4))
    timings["write"] = time.perf_counter() - start
    print(f"peer_embree: {width}x{height}, {len(scene['tris'])} triangles, "
          + ", ".join(f"{k} {timings[k]:.3f}s" for k in ("read", "build", "primary", "shadows",
                                                         "shade", "write"))
          + f", total {sum(timings.values()):.3f}s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
