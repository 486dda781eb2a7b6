"""The Mitsuba 3 peer: the same stage rendered by Mitsuba 3 (`llvm_ad_rgb`), whole process.

The stage is read with pxr by bench/peer_io.py, as the Embree peer reads it (the same
triangles in world space, vertex normals, lights and camera); Mitsuba then builds its scene
(Embree's BVH inside) and renders 1 spp at pixel centres (a `stratified` sampler without
jitter, a box filter) with a direct-lighting integrator that samples every light at every hit:
sphere lights are `point` emitters, distant lights `directional` ones, each with one shadow ray
where it faces the shading normal (the rays warpshade traces); the dome is a `constant`
environment, added unshadowed as warpshade's ambient term. Mitsuba's shading model (BSDFs,
falloff) is not warpshade's, so only alpha (coverage) compares with warpshade's image.

Mitsuba's own `direct` plugin picks one emitter at random per emitter sample, so it samples a
light twice or not at all at 1 spp and traces a shadow ray towards the dome; the integrator
here (`every_light`, about twenty lines) keeps its structure and traces each light once.

    python bench/peer_mitsuba.py STAGE -o OUT.exr [--threads N] [--repeat K] [--rays]

Dr.Jit's LLVM back end needs libLLVM ≥ 16 (Debian 12's 15 aborts in instruction selection):
scripts/bench.sh installs Debian's libllvm19, and DRJIT_LIBLLVM_PATH is pointed at it unless
it is set. One line of phases goes to stderr (import, read, load + BVH, render, write, the rays
traced and the render's CPU seconds, all threads'); `--rays` adds a JSON line to stdout: the
trace rates of the same camera rays and of their shadow rays, each traced alone
(`ray_intersect_preliminary`, `ray_test`), per thread with `--threads 1`.
"""
from __future__ import annotations

import time

START = time.perf_counter()

import argparse  # noqa: E402  (the import phase is timed from START)
import json  # noqa: E402
import os  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402

import numpy as np  # noqa: E402

LIBLLVM = "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1"  # Debian 12's libllvm19
os.environ.setdefault("DRJIT_LIBLLVM_PATH", LIBLLVM)
if not os.path.exists(os.environ["DRJIT_LIBLLVM_PATH"]):  # else Dr.Jit falls back to LLVM 15
    sys.exit(f"peer_mitsuba: error: {os.environ['DRJIT_LIBLLVM_PATH']} is missing: run "
             "scripts/bench.sh (it installs Debian's libllvm19) or set DRJIT_LIBLLVM_PATH to a "
             "libLLVM of version 16 or later")

import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402

mi.set_variant("llvm_ad_rgb")

from peer_io import PeerError, camera_rays, find_camera, read_stage, write_exr  # noqa: E402

IMPORTED = time.perf_counter()


class EveryLight(mi.SamplingIntegrator):
    """Direct lighting from every emitter at the first hit: one sample (and one shadow ray
    where the emitter faces the shading normal) per delta emitter, the constant environment
    added unshadowed. AOV `shadow_rays`: how many shadow rays the pixel traced."""

    def aov_names(self):
        return ["shadow_rays"]

    def sample(self, scene, sampler, ray, medium=None, active=True):
        si = scene.ray_intersect(ray, active)
        hit = active & si.is_valid()
        bsdf = si.bsdf(ray)
        ctx = mi.BSDFContext()
        environment = scene.environment()
        color = mi.Color3f(0.0)
        if environment is not None:  # the dome: warpshade's ambient, no shadow ray
            color = dr.select(hit, bsdf.eval_diffuse_reflectance(si, hit)
                              * environment.eval(si, hit), environment.eval(si, ~hit))
        shadow_rays = mi.Float(0.0)
        for emitter in scene.emitters():
            if emitter is environment:
                continue
            ds, weight = emitter.sample_direction(si, sampler.next_2d(), hit)
            facing = hit & (ds.pdf != 0) & (dr.dot(si.sh_frame.n, ds.d) > 0) \
                & (dr.dot(si.sh_frame.n, -ray.d) >= 0)
            occluded = scene.ray_test(si.spawn_ray_to(ds.p), facing)
            shadow_rays += dr.select(facing, 1.0, 0.0)
            lit = facing & ~occluded
            value = bsdf.eval(ctx, si, si.to_local(ds.d), lit) * weight
            color += dr.select(lit, value, 0.0)
        return color, hit, [shadow_rays]


mi.register_integrator("every_light", lambda props: EveryLight(props))


def split_vertices(points, tris, corners):
    """Vertex positions, triangles and per-vertex normals for a Mitsuba mesh: the points the
    triangles use (renumbered); where a vertex's corners disagree on its normal, one vertex
    per corner."""
    used = np.zeros(len(points), bool)
    used[tris.ravel()] = True
    renumber = np.cumsum(used) - 1
    tris, points = renumber[tris], points[used]
    normals = np.zeros_like(points)
    normals[tris] = corners
    if np.array_equal(normals[tris], corners):
        return points, tris, normals
    return (points[tris].reshape(-1, 3), np.arange(3 * len(tris)).reshape(-1, 3),
            corners.reshape(-1, 3))


def mitsuba_mesh(name, points, tris, normals, diffuse, double_sided):
    bsdf = {"type": "diffuse", "reflectance": {"type": "rgb", "value": [float(c) for c in diffuse]}}
    props = mi.Properties()
    props["bsdf"] = mi.load_dict({"type": "twosided", "bsdf": bsdf} if double_sided else bsdf)
    mesh = mi.Mesh(name, len(points), len(tris), props, has_vertex_normals=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(np.ravel(points.astype(np.float32)))
    params["faces"] = mi.UInt32(np.ravel(tris.astype(np.uint32)))
    params["vertex_normals"] = mi.Float(np.ravel(normals.astype(np.float32)))
    params.update()
    return mesh


def sensor_dict(camera, t, width, height):
    """A perspective sensor with the USD camera's view: Mitsuba's camera looks down its +Z
    with +X to the left, USD's down -Z with +X to the right (a half turn about Y)."""
    h_ap, v_ap, focal = (float(a.Get(t)) for a in (camera.GetHorizontalApertureAttr(),
                                                   camera.GetVerticalApertureAttr(),
                                                   camera.GetFocalLengthAttr()))
    if abs(v_ap / h_ap - height / width) > 1e-6 * height / width:
        raise PeerError(f"{camera.GetPath()}: aperture aspect {h_ap / v_ap:.6g} is not the "
                        f"image's {width / height:.6g} (not supported by the peer)")
    world_from_camera = np.array(camera.ComputeLocalToWorldTransform(t), float).T  # USD: rows
    to_world = world_from_camera @ np.diag([-1.0, 1.0, -1.0, 1.0])
    return {"type": "perspective", "fov_axis": "x",
            "fov": float(np.degrees(2.0 * np.arctan(h_ap / 2.0 / focal))),
            "to_world": mi.ScalarTransform4f(to_world.tolist()),
            "sampler": {"type": "stratified", "sample_count": 1, "jitter": False},
            "film": {"type": "hdrfilm", "width": width, "height": height,
                     "pixel_format": "rgba", "rfilter": {"type": "box"}}}


def build_scene(scene, sensor):
    """The Mitsuba scene: one mesh per (surface, sidedness), point / directional emitters, the
    dome as a constant environment. Loading it builds the BVH."""
    objects = {"type": "scene", "integrator": {"type": "every_light"}, "sensor": sensor}
    key = scene["surface"] * 2 + scene["double_sided"]
    for k in np.unique(key):
        rows = np.flatnonzero(key == k)
        points, tris, normals = split_vertices(scene["points"], scene["tris"][rows],
                                               scene["normals"][rows])
        surface, double_sided = divmod(int(k), 2)
        objects[f"mesh{k}"] = mitsuba_mesh(f"mesh{k}", points, tris, normals,
                                           scene["md"][surface], bool(double_sided))
    for k, (radiance, shadowed, position, direction) in enumerate(scene["lights"]):
        value = {"type": "rgb", "value": [float(c) for c in radiance]}
        if position is not None:
            objects[f"light{k}"] = {"type": "point", "position": [float(c) for c in position],
                                    "intensity": value}
        else:
            objects[f"light{k}"] = {"type": "directional", "irradiance": value,
                                    "direction": [float(-c) for c in direction]}
    if np.any(scene["ambient"] > 0):
        objects["dome"] = {"type": "constant",
                           "radiance": {"type": "rgb",
                                        "value": [float(c) for c in scene["ambient"]]}}
    return mi.load_dict(objects)


def render(mi_scene):
    """(RGBA image (H, W, 4), shadow rays traced), evaluated."""
    image = mi.render(mi_scene, spp=1)
    dr.eval(image)
    image = np.asarray(image)
    return image[..., :4], int(image[..., 4].sum())


def trace_rates(mi_scene, scene, origins, directions, repeat) -> dict:
    """Rates (M rays per CPU second, and per wall second) of the camera rays alone
    (`ray_intersect_preliminary`) and of their shadow rays alone (`ray_test`): from each hit
    that faces the camera, towards every light facing its shading normal. Per thread with
    `--threads 1`."""
    o = mi.Point3f(*(np.ascontiguousarray(origins[:, k], np.float32) for k in range(3)))
    d = mi.Vector3f(*(np.ascontiguousarray(directions[:, k], np.float32) for k in range(3)))
    primary = mi.Ray3f(o, d)
    si = mi_scene.ray_intersect(primary)
    hit = si.is_valid() & (dr.dot(si.sh_frame.n, -d) >= 0)
    shadow_o, shadow_d, shadow_t = [], [], []
    for emitter in mi_scene.emitters():
        if emitter is mi_scene.environment():
            continue
        ds, _ = emitter.sample_direction(si, mi.Point2f(0.5), hit)
        facing = hit & (ds.pdf != 0) & (dr.dot(si.sh_frame.n, ds.d) > 0)
        ray = si.spawn_ray_to(ds.p)
        keep = np.asarray(facing)
        shadow_o.append(np.asarray(ray.o).T[keep])  # Dr.Jit's arrays are (3, N)
        shadow_d.append(np.asarray(ray.d).T[keep])
        shadow_t.append(np.asarray(ray.maxt)[keep])
    so, sd, st = (np.concatenate(a).astype(np.float32) for a in (shadow_o, shadow_d, shadow_t))
    shadow = mi.Ray3f(mi.Point3f(*(np.ascontiguousarray(so[:, k]) for k in range(3))),
                      mi.Vector3f(*(np.ascontiguousarray(sd[:, k]) for k in range(3))),
                      mi.Float(st))

    def primary_pass():
        pi = mi_scene.ray_intersect_preliminary(primary)
        dr.eval(pi.t, pi.prim_index)

    def shadow_pass():
        dr.eval(mi_scene.ray_test(shadow))

    primary_pass()  # compile (or load from Dr.Jit's kernel cache)
    shadow_pass()
    # CPU time of the process (bench/rays.py counts its tracing thread's): on a loaded machine
    # waiting for a core is not charged. The kernels run on Dr.Jit's pool, not this thread.
    cpu, wall = ([], []), ([], [])
    for _ in range(repeat):
        for k, call in enumerate((primary_pass, shadow_pass)):
            dr.sync_thread()
            start, start_cpu = time.perf_counter(), time.process_time()
            call()
            dr.sync_thread()  # kernels run asynchronously: wait for this one
            cpu[k].append(time.process_time() - start_cpu)
            wall[k].append(time.perf_counter() - start)
    counts = (len(origins), len(so))
    figures = {"threads": dr.thread_count(), "primary_rays": counts[0], "shadow_rays": counts[1]}
    for k, kind in enumerate(("primary", "shadow")):
        figures[f"{kind}_mrays_per_s"] = counts[k] / statistics.median(cpu[k]) / 1e6
        figures[f"{kind}_mrays_per_wall_s"] = counts[k] / statistics.median(wall[k]) / 1e6
    return figures


def main(argv=None):
    parser = argparse.ArgumentParser(description="Mitsuba 3 peer of warpshade render")
    parser.add_argument("stage")
    parser.add_argument("-o", "--output", required=True)
    parser.add_argument("--threads", type=int, help="Dr.Jit's threads (default: every core)")
    parser.add_argument("--repeat", type=int, default=1,
                        help="render this many times and report the median (default 1)")
    parser.add_argument("--rays", action="store_true",
                        help="also print the per-thread trace rates of camera and shadow rays")
    args = parser.parse_args(argv)
    if args.threads is not None:
        if args.threads < 1:
            parser.error(f"--threads {args.threads}: expected at least 1")
        dr.set_thread_count(args.threads)
    if args.repeat < 1:
        parser.error(f"--repeat {args.repeat}: expected at least 1")

    timings = {"import": IMPORTED - START}
    start = time.perf_counter()
    try:
        stage, t, scene, cameras = read_stage(args.stage, False)
        camera, (width, height) = find_camera(stage, t, cameras, None, None)
        sensor = sensor_dict(camera, t, width, height)
    except PeerError as error:
        print(f"peer_mitsuba: error: {error}", file=sys.stderr)
        return 2
    timings["read"] = time.perf_counter() - start

    start = time.perf_counter()
    mi_scene = build_scene(scene, sensor)
    timings["load"] = time.perf_counter() - start

    renders, cpu = [], []
    for _ in range(args.repeat):
        start, start_cpu = time.perf_counter(), time.process_time()
        rgba, shadow_rays = render(mi_scene)
        renders.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    timings["render"] = statistics.median(renders)

    start = time.perf_counter()
    write_exr(args.output, rgba)  # the Embree peer's writer (mi.Bitmap.write hangs on 1 thread)
    timings["write"] = time.perf_counter() - start
    primary_rays = width * height
    print(f"peer_mitsuba: {width}x{height}, {len(scene['tris'])} triangles, "
          + ", ".join(f"{k} {timings[k]:.3f}s" for k in timings)
          + f", primary {primary_rays} rays, shadow {shadow_rays} rays, threads "
          f"{dr.thread_count()}, render cpu {statistics.median(cpu):.3f}s, renders "
          + " ".join(f"{s:.3f}" for s in renders),
          file=sys.stderr)
    if args.rays:
        origins, directions = camera_rays(camera, t, width, height)
        print(json.dumps(trace_rates(mi_scene, scene, origins, directions, max(3, args.repeat))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
