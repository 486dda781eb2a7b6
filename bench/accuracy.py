"""Speed against accuracy: what each quality knob costs in render time and buys in error.

    python bench/accuracy.py --out bench/results [--seed 0] [--threads N] [--repeats 3]

Writes OUT/accuracy.csv (one row per measured configuration) and OUT/accuracy.png (six panels,
time on a log axis), and prints a summary table. About ten minutes on a 2-core machine;
``--plot-only`` draws the PNG again from the CSV.

Series
------
1. **Samples per pixel** on ``scenes/usd/showcase.usda`` at 320x180, N = 1, 4, 16, 64, for
   warpshade's stratified jitter, ``RenderSettings(spp=N)``, and plain random sampling (N
   independent uniform points in the pixel), ``RenderSettings(spp=N, sampler="random")``,
   against a 1024-spp stratified reference of the same scene (reference seed = seed + 1000,
   independent of the measured renders). At N = 1 both samplers take the pixel centre (the
   renderer's rule), so their first points coincide. Also a *regular grid* of N = n x n
   samples per pixel, emulated exactly through the public API: render at (n*W, n*H) with spp=1 (every ray through a sub-pixel
   centre) and box-average each n x n block. The reference's own error is estimated by a second
   1024-spp render with another seed: the "reference noise" line is the error between the two,
   i.e. about sqrt(2) times the reference's own error, a floor below which measured errors say
   nothing.
   **Adaptive sampling** on the same scene and reference: ``RenderSettings(spp=ADAPTIVE_SPP,
   adaptive=t)`` for the targets t of ``ADAPTIVE_TARGETS`` (a first pass of 4 samples, more
   only where a pixel is uncertain; docs/contract.md, "Adaptive sampling"), labelled by t, with
   its mean samples per pixel. The **time ratio** is the adaptive curve's time to reach the
   error of uniform 64 spp (log-log interpolation between its two points either side of that
   error) over uniform 64 spp's time, both from the same round-robin batch.
1b. **The bench stage** (``bench/scenes.py``'s 1.3 M displaced triangles, five shadowed lights
   and a dome, ``--bench-stage``), at ``BENCH_RES``: stratified N = 1, 4, 16, 64 and the adaptive
   curve against a ``BENCH_REFERENCE_SPP`` reference (seed + 1000), with its own time ratio.
2. **Analytic against tessellated spheres**: three ``UsdGeom.Sphere`` prims under a
   ``DistantLight`` (plus a dome ambient), 400x300, 1 spp, against the same spheres as
   ``UsdGeom.Mesh`` UV spheres of S x R segments (S around, R pole to pole; vertices on the
   sphere, so the mesh is inscribed), with authored vertex normals equal to the analytic normals
   ("smooth"), and without normals and ``subdivisionScheme = "none"`` ("flat", N = face normal).
3. **BVH builders** for the triangle ``wp.Mesh`` (``bvh_constructor`` = "sah", "median",
   "cubql") on the 300k-triangle blob of ``bench/scenes.py`` (six shadowed lights), 640x360,
   1 spp. The scene is read once; ``warpshade.render.Renderer(scene, bvh_constructor=b)`` is
   timed (build), then its ``render`` (trace).
   All builders must give the same image: the script asserts max |difference| <= 1e-5 and
   records it.

Times
-----
``time_s = build_s + trace_s`` from ``RenderResult.seconds`` (series 1 and 2) or measured around
``Geometry(...)`` / ``Renderer.render`` (series 3): everything after the USD stage is read,
with ``--threads`` worker threads (default: all cores). Every configuration is run once to
warm Warp's kernel cache (not counted), then ``--repeats`` rounds run every configuration of
a series in turn (round-robin, so a burst of load from another process spoils one round of
many configurations, which the median discards); the CSV holds the medians.

Errors
------
- ``rmse``: root mean square over all pixels and the R, G, B channels of (image - reference).
  For the stratified and random series it is the mean over the ``--repeats`` runs, which use seeds
  seed, seed+1, ... (spp=1 samples pixel centres, so it has no noise).
- ``edge_frac``: the fraction of *edge pixels* whose value is off by more than 1e-2, i.e.
  max over R, G, B, A of |image - reference| > 1e-2. A pixel is an edge pixel when the
  reference alpha is strictly between 0 and 1 (a silhouette crosses it), or when the reference
  has a high local gradient there: max over R, G, B and over the 4 neighbours of
  |ref(p) - ref(q)| > 0.05 (shading and shadow boundaries). Mean over repeats, as rmse.
- ``silhouette_frac`` (series 2): fraction of all image pixels whose alpha differs from the
  analytic render's (1 spp, so alpha is 0 or 1).
- ``rmse`` (series 2): over R, G, B of the pixels both renders cover (alpha = 1 in both).
- ``pixels_off`` (series 2): how many of those pixels are off by more than 1e-2 in some of R, G, B.
  A handful of pixels right at the silhouette can be off by ~0.5 with authored normals: where a
  triangle straddles the silhouette, the interpolated normal can face away from the camera
  (V.N < 0), and the contract then shades only the ambient term. Those few pixels dominate
  the RMSE of fine tessellations, which is therefore not monotone in the segment count.
- ``max_abs_diff`` (series 3): max |image - sah image| over all pixels and channels.

Reproducibility: every sample position comes from warpshade's counter-based RNG seeded by
``--seed`` (default 0), and the blob is generated from bench/scenes.py's fixed seed, so the
same command gives the same errors on any machine and thread count; only times vary.
"""
from __future__ import annotations

import argparse
import csv
import importlib.util
import math
import os
import statistics
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, ROOT)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade, Vt  # noqa: E402

import warpshade  # noqa: E402
from warpshade import usd  # noqa: E402
from warpshade.render import Renderer  # noqa: E402

SHOWCASE = os.path.join(ROOT, "scenes", "usd", "showcase.usda")
SAMPLING_RES = (320, 180)
SAMPLING_SPP = (1, 4, 16, 64)
REFERENCE_SPP = 1024
ADAPTIVE_SPP = 256
ADAPTIVE_TARGETS = (0.016, 0.008, 0.004, 0.003, 0.002)
BENCH_RES = (480, 270)
BENCH_REFERENCE_SPP = 512
EDGE_TOLERANCE = 1e-2
GRADIENT_THRESHOLD = 0.05
SPHERE_RES = (400, 300)
SEGMENTS = ((8, 4), (16, 8), (32, 16), (64, 32), (128, 64), (256, 128))
BLOB_TRIANGLES = 300_000
BLOB_RES = (640, 360)
BUILDERS = ("sah", "median", "cubql")
BUILDER_TOLERANCE = 1e-5

SECONDS = FuncFormatter(lambda v, _: f"{v:g}")  # 0.02 rather than 2×10⁻²
SECONDS_MINOR = FuncFormatter(lambda v, _: f"{v:g}" if f"{v:.0e}"[0] in "25" else "")

COLUMNS = ("series", "variant", "label", "spp", "segments", "triangles", "resolution",
           "repeats", "read_s", "build_s", "trace_s", "time_s", "rmse", "edge_frac",
           "edge_pixels", "silhouette_frac", "pixels_off", "max_abs_diff", "target",
           "mean_spp", "time_ratio")


# ----------------------------------------------------------------------------- errors

def rmse_rgb(image: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None) -> float:
    d = image[..., :3].astype(np.float64) - ref[..., :3]
    if mask is not None:
        d = d[mask]
    return float(np.sqrt(np.mean(d * d))) if d.size else float("nan")


def edge_mask(ref: np.ndarray) -> np.ndarray:
    """Reference alpha strictly in (0, 1), or max RGB step to a 4-neighbour > threshold."""
    alpha = ref[..., 3]
    rgb = ref[..., :3].astype(np.float64)
    step = np.zeros(alpha.shape)
    dy = np.abs(rgb[1:] - rgb[:-1]).max(axis=-1)
    dx = np.abs(rgb[:, 1:] - rgb[:, :-1]).max(axis=-1)
    step[1:] = np.maximum(step[1:], dy)
    step[:-1] = np.maximum(step[:-1], dy)
    step[:, 1:] = np.maximum(step[:, 1:], dx)
    step[:, :-1] = np.maximum(step[:, :-1], dx)
    return ((alpha > 0.0) & (alpha < 1.0)) | (step > GRADIENT_THRESHOLD)


def edge_fraction(image: np.ndarray, ref: np.ndarray, mask: np.ndarray) -> float:
    off = np.abs(image.astype(np.float64) - ref).max(axis=-1) > EDGE_TOLERANCE
    return float(off[mask].mean())


# ----------------------------------------------------------------------------- timing

def timed_batch(jobs, repeats: int):
    """jobs: [(stage, settings_for_run, reduce)]. Every job renders once to warm the kernel
    cache (not counted), then `repeats` rounds render every job in turn (round-robin, so a
    burst of load from elsewhere spoils one round of many jobs, which the median discards,
    rather than every run of one job). settings_for_run(k) gives run k's settings;
    reduce(result) keeps what the caller needs. Returns [(reduced per run, median seconds)]."""
    for stage, settings_for_run, _ in jobs:
        warpshade.render_stage(stage, settings_for_run(0))
    kept = [[] for _ in jobs]
    seconds = [[] for _ in jobs]
    for k in range(repeats):
        for n, (stage, settings_for_run, reduce) in enumerate(jobs):
            result = warpshade.render_stage(stage, settings_for_run(k))
            kept[n].append(reduce(result))
            seconds[n].append(result.seconds)
    out = []
    for runs, secs in zip(kept, seconds):
        med = {key: statistics.median(s[key] for s in secs) for key in secs[0]}
        med["time"] = statistics.median(s["build"] + s["trace"] for s in secs)
        out.append((runs, med))
    return out


def row(**values) -> dict:
    out = dict.fromkeys(COLUMNS, "")
    out.update(values)
    return out


# ----------------------------------------------------------------------------- series 1

def sampling_series(args, stage, series: str, resolution, reference_spp: int,
                    samplers=("stratified", "random"), grid: bool = True):
    """Uniform N spp for each of `samplers`, the regular grid, and the adaptive curve, against
    a `reference_spp` stratified reference: (rows, floor)."""
    W, H = resolution
    base = warpshade.RenderSettings(resolution=resolution, threads=args.threads)
    t0 = time.perf_counter()
    ref_result = warpshade.render_stage(stage, base.replace(spp=reference_spp,
                                                            seed=args.seed + 1000))
    ref_seconds = time.perf_counter() - t0
    ref = ref_result.image.astype(np.float64)
    ref2 = warpshade.render_stage(stage, base.replace(spp=reference_spp,
                                                      seed=args.seed + 2000)).image
    mask = edge_mask(ref)
    floor = {"rmse": rmse_rgb(ref2, ref), "edge_frac": edge_fraction(ref2, ref, mask),
             "ref_seconds": ref_seconds, "edge_pixels": int(mask.sum()),
             "ref_time": ref_result.seconds["build"] + ref_result.seconds["trace"],
             "reference_spp": reference_spp, "resolution": resolution}
    rows = [row(series=series, variant="reference", label=f"{reference_spp} spp",
                spp=reference_spp, resolution=f"{W}x{H}", repeats=1,
                read_s=ref_result.seconds["read"], build_s=ref_result.seconds["build"],
                trace_s=ref_result.seconds["trace"], time_s=floor["ref_time"],
                rmse=floor["rmse"], edge_frac=floor["edge_frac"], edge_pixels=floor["edge_pixels"])]

    def errors(result):
        return rmse_rgb(result.image, ref), edge_fraction(result.image, ref, mask), \
            float(result.samples.mean())

    def grid_errors(n):  # box-average each n x n block of sub-pixel centres
        def reduce(result):
            image = result.image.astype(np.float64).reshape(H, n, W, n, 4).mean(axis=(1, 3))
            return rmse_rgb(image, ref), edge_fraction(image, ref, mask), float(n * n)
        return reduce

    configs, jobs = [], []
    for sampler in samplers:
        for spp in SAMPLING_SPP:
            configs.append((sampler, spp, f"{spp} spp", f"{W}x{H}", ""))
            jobs.append((stage, lambda k, spp=spp, sampler=sampler: base.replace(
                spp=spp, sampler=sampler, seed=args.seed + k), errors))
    if grid:
        for spp in SAMPLING_SPP:
            n = math.isqrt(spp)
            configs.append(("grid", spp, f"{n}x{n} grid", f"{n * W}x{n * H}->{W}x{H}", ""))
            jobs.append((stage, lambda k, n=n: base.replace(resolution=(n * W, n * H), spp=1),
                         grid_errors(n)))
    for target in ADAPTIVE_TARGETS:
        configs.append(("adaptive", ADAPTIVE_SPP, f"{target:g}", f"{W}x{H}", target))
        jobs.append((stage, lambda k, target=target: base.replace(
            spp=ADAPTIVE_SPP, adaptive=target, seed=args.seed + k), errors))
    for (variant, spp, label, res, target), (errs, sec) in zip(
            configs, timed_batch(jobs, args.repeats)):
        rows.append(row(series=series, variant=variant, label=label, spp=spp,
                        resolution=res, repeats=args.repeats, read_s=sec["read"],
                        build_s=sec["build"], trace_s=sec["trace"], time_s=sec["time"],
                        rmse=float(np.mean([e[0] for e in errs])),
                        edge_frac=float(np.mean([e[1] for e in errs])),
                        edge_pixels=int(mask.sum()), target=target,
                        mean_spp=float(np.mean([e[2] for e in errs]))))
    ratio = time_ratio(rows, series)
    floor["time_ratio"] = ratio
    for r in rows:
        if r["variant"] == "adaptive":
            r["time_ratio"] = "" if ratio is None else ratio
    return rows, floor


def time_ratio(rows: list[dict], series: str, spp: int = 64) -> float | None:
    """The adaptive curve's time to reach the RMSE of uniform stratified `spp`, over that
    render's time: log-log interpolation between the adaptive points either side of the
    error (None when no adaptive point reaches it)."""
    uniform = next(r for r in rows if r["series"] == series and r["variant"] == "stratified"
                   and r["spp"] == spp)
    goal = uniform["rmse"]
    curve = sorted((r["time_s"], r["rmse"]) for r in rows
                   if r["series"] == series and r["variant"] == "adaptive")
    for (t0, e0), (t1, e1) in zip([(None, math.inf)] + curve, curve):
        if e1 <= goal:
            if t0 is None or e0 == e1:
                return t1 / uniform["time_s"]
            f = math.log(e0 / goal) / math.log(e0 / e1)
            return math.exp(math.log(t0) + f * math.log(t1 / t0)) / uniform["time_s"]
    return None


def showcase_series(args):
    W, H = SAMPLING_RES
    print(f"[1/4] sampling: showcase.usda {W}x{H}, {REFERENCE_SPP}-spp reference ...",
          flush=True)
    return sampling_series(args, Usd.Stage.Open(SHOWCASE), "sampling", SAMPLING_RES,
                           REFERENCE_SPP)


def bench_stage_series(args):
    spec = importlib.util.spec_from_file_location("bench_scenes", os.path.join(HERE, "scenes.py"))
    bench_scenes = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_scenes)
    path = args.bench_stage
    if not os.path.exists(path):
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        bench_scenes.write_stage(path)  # seeded: the same stage every time
    W, H = BENCH_RES
    print(f"[2/4] sampling: the bench stage {os.path.relpath(path, ROOT)} {W}x{H}, "
          f"{BENCH_REFERENCE_SPP}-spp reference ...", flush=True)
    return sampling_series(args, usd.open_stage(path), "bench-stage", BENCH_RES,
                           BENCH_REFERENCE_SPP, samplers=("stratified",), grid=False)


# ----------------------------------------------------------------------------- series 2

SPHERES = (  # centre, radius, diffuse, specular, shininess
    ((-2.35, 0.0, 0.0), 1.0, (0.75, 0.2, 0.15), (0.5, 0.5, 0.5), 32.0),
    ((0.0, 0.0, 0.0), 1.0, (0.2, 0.55, 0.75), (0.4, 0.4, 0.4), 8.0),
    ((2.35, 0.0, 0.0), 1.0, (0.65, 0.6, 0.2), (0.6, 0.6, 0.6), 128.0),
)


def uv_sphere(segments: int, rings: int):
    """Unit UV sphere, Y-up: points, face counts, indices (counter-clockwise seen from
    outside), and the analytic normals (= points)."""
    theta = np.linspace(0.0, math.pi, rings + 1)[1:-1]
    phi = np.linspace(0.0, 2.0 * math.pi, segments, endpoint=False)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    ring = np.stack([np.sin(th) * np.cos(ph), np.cos(th), np.sin(th) * np.sin(ph)],
                    axis=-1).reshape(-1, 3)
    points = np.concatenate([[[0.0, 1.0, 0.0]], ring, [[0.0, -1.0, 0.0]]])
    grid = 1 + np.arange(len(ring)).reshape(rings - 1, segments)
    right = np.roll(grid, -1, axis=1)
    quads = np.stack([grid[:-1], right[:-1], right[1:], grid[1:]], axis=-1).reshape(-1, 4)
    top = np.stack([np.zeros(segments, int), right[0], grid[0]], axis=-1)
    bottom = np.stack([np.full(segments, len(points) - 1), grid[-1], right[-1]], axis=-1)
    counts = np.concatenate([np.full(segments, 3), np.full(len(quads), 4), np.full(segments, 3)])
    indices = np.concatenate([top.ravel(), quads.ravel(), bottom.ravel()])
    return points, counts, indices


def sphere_stage(kind: str, segments: int = 0, rings: int = 0) -> Usd.Stage:
    """kind: "analytic" (UsdGeom.Sphere), "smooth" (mesh + analytic vertex normals), "flat"."""
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    cam = UsdGeom.Camera.Define(stage, "/Cam")
    cam.CreateFocalLengthAttr(35.0)
    cam.CreateHorizontalApertureAttr(24.0)
    cam.CreateVerticalApertureAttr(18.0)
    cam.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, 10.5))
    sun = UsdLux.DistantLight.Define(stage, "/Sun")
    sun.AddRotateXYZOp().Set(Gf.Vec3f(-35.0, -30.0, 0.0))
    sun.CreateIntensityAttr(1.0)
    UsdLux.DomeLight.Define(stage, "/Dome").CreateIntensityAttr(0.12)
    if kind != "analytic":
        points, counts, indices = uv_sphere(segments, rings)
    for k, (centre, radius, diffuse, specular, shininess) in enumerate(SPHERES):
        path = f"/World/Ball{k}"
        if kind == "analytic":
            gprim = UsdGeom.Sphere.Define(stage, path)
            gprim.CreateRadiusAttr(radius)
        else:
            gprim = UsdGeom.Mesh.Define(stage, path)
            gprim.CreatePointsAttr(Vt.Vec3fArray.FromNumpy((points * radius).astype(np.float32)))
            gprim.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts.astype(np.int32)))
            gprim.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(indices.astype(np.int32)))
            gprim.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
            if kind == "smooth":
                gprim.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
                gprim.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        gprim.AddTranslateOp().Set(Gf.Vec3d(*centre))
        material = UsdShade.Material.Define(stage, f"/Looks/M{k}")
        shader = UsdShade.Shader.Define(stage, f"/Looks/M{k}/Phong")
        shader.CreateIdAttr("WarpshadePhong")
        for name, value in (("ambient", diffuse), ("diffuse", diffuse), ("specular", specular)):
            shader.CreateInput(name, Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*value))
        shader.CreateInput("shininess", Sdf.ValueTypeNames.Float).Set(shininess)
        material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
        UsdShade.MaterialBindingAPI.Apply(gprim.GetPrim()).Bind(material)
    return stage


def tessellation_series(args) -> list[dict]:
    W, H = SPHERE_RES
    print(f"[3/4] spheres: analytic vs UV-sphere meshes, {W}x{H} ...", flush=True)
    settings = warpshade.RenderSettings(resolution=SPHERE_RES, camera="/Cam", spp=1,
                                        seed=args.seed, threads=args.threads)
    keep = lambda result: result.image  # noqa: E731  (small: 400x300, deterministic at 1 spp)
    configs = [("analytic", 0, 0)] + [(kind, segments, rings) for kind in ("smooth", "flat")
                                      for segments, rings in SEGMENTS]
    jobs = [(sphere_stage(*config), lambda k: settings, keep) for config in configs]
    results = timed_batch(jobs, args.repeats)
    ref = results[0][0][0].astype(np.float64)
    sec = results[0][1]
    rows = [row(series="spheres", variant="analytic", label="Sphere", triangles=0,
                resolution=f"{W}x{H}", repeats=args.repeats, read_s=sec["read"],
                build_s=sec["build"], trace_s=sec["trace"], time_s=sec["time"], rmse=0.0,
                silhouette_frac=0.0, pixels_off=0)]
    for (kind, segments, rings), (images, sec) in zip(configs[1:], results[1:]):
        image = images[0].astype(np.float64)
        both = (image[..., 3] == 1.0) & (ref[..., 3] == 1.0)
        off = np.abs(image - ref)[..., :3].max(axis=-1) > EDGE_TOLERANCE
        rows.append(row(series="spheres", variant=kind, label=f"{segments}x{rings}",
                        segments=f"{segments}x{rings}",
                        triangles=len(SPHERES) * 2 * segments * (rings - 1),
                        resolution=f"{W}x{H}", repeats=args.repeats, read_s=sec["read"],
                        build_s=sec["build"], trace_s=sec["trace"], time_s=sec["time"],
                        rmse=rmse_rgb(image, ref, both),
                        silhouette_frac=float((image[..., 3] != ref[..., 3]).mean()),
                        pixels_off=int((off & both).sum())))
    return rows


# ----------------------------------------------------------------------------- series 3

def builder_series(args) -> list[dict]:
    spec = importlib.util.spec_from_file_location("bench_scenes", os.path.join(HERE, "scenes.py"))
    bench_scenes = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench_scenes)

    W, H = BLOB_RES
    path = args.blob
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    bench_scenes.write_stage(path, BLOB_TRIANGLES)  # seeded: same file every time
    print(f"[4/4] BVH builders: {os.path.relpath(path, ROOT)}, {W}x{H} ...", flush=True)
    settings = warpshade.RenderSettings(resolution=BLOB_RES, spp=1, seed=args.seed,
                                        threads=args.threads)
    t0 = time.perf_counter()
    scene = usd.load_scene(usd.open_stage(path), settings)
    read_s = time.perf_counter() - t0
    build, trace, image = {b: [] for b in BUILDERS}, {b: [] for b in BUILDERS}, {}
    for attempt in range(args.repeats + 1):  # attempt 0 warms the kernel cache
        for b in BUILDERS:  # interleaved, so slow drifts hit every builder alike
            t0 = time.perf_counter()
            renderer = Renderer(scene, bvh_constructor=b)
            t1 = time.perf_counter()
            img = renderer.render(settings)
            t2 = time.perf_counter()
            del renderer
            if attempt:
                build[b].append(t1 - t0)
                trace[b].append(t2 - t1)
                image.setdefault(b, img)
    rows = []
    for b in BUILDERS:
        diff = float(np.abs(image[b].astype(np.float64) - image["sah"]).max())
        assert diff <= BUILDER_TOLERANCE, f"{b} image differs from sah by {diff}"
        bs, ts = statistics.median(build[b]), statistics.median(trace[b])
        rows.append(row(series="bvh", variant=b, label=b, triangles=scene.triangles.count,
                        resolution=f"{W}x{H}", repeats=args.repeats, read_s=read_s,
                        build_s=bs, trace_s=ts, time_s=bs + ts, max_abs_diff=diff))
    return rows


# ----------------------------------------------------------------------------- output

def fmt(value, digits=3):
    if value == "" or value is None:
        return ""
    if isinstance(value, (int, np.integer)) or isinstance(value, str):
        return str(value)
    return f"{value:.{digits}g}"


def write_csv(path: str, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        for r in rows:
            writer.writerow({k: fmt(v, 6) for k, v in r.items()})


def read_csv(path: str) -> tuple[list[dict], dict]:
    """The rows `write_csv` wrote (numbers as numbers) and each sampling series' floor, as
    `sampling_series` returns it: what `plot` needs to draw the chart again."""
    def value(text: str):
        for kind in (int, float):
            try:
                return kind(text)
            except ValueError:
                pass
        return text

    with open(path, newline="") as f:
        rows = [{k: value(v) for k, v in r.items()} for r in csv.DictReader(f)]
    floors = {}
    for r in rows:
        if r["variant"] == "reference":
            ratios = [a["time_ratio"] for a in rows if a["series"] == r["series"]
                      and a["variant"] == "adaptive" and a["time_ratio"] != ""]
            floors[r["series"]] = {
                "rmse": r["rmse"], "edge_frac": r["edge_frac"], "edge_pixels": r["edge_pixels"],
                "reference_spp": r["spp"], "ref_seconds": r["time_s"],
                "resolution": tuple(int(v) for v in r["resolution"].split("x")),
                "time_ratio": ratios[0] if ratios else None}
    return rows, floors


def print_table(rows: list[dict]) -> None:
    cols = ("series", "variant", "label", "triangles", "build_s", "trace_s", "time_s", "rmse",
            "edge_frac", "mean_spp", "silhouette_frac", "pixels_off", "max_abs_diff")
    table = [cols] + [tuple(fmt(r[c]) for c in cols) for r in rows]
    widths = [max(len(t[i]) for t in table) for i in range(len(cols))]
    for k, t in enumerate(table):
        print("  ".join(s.rjust(w) if k else s.ljust(w) for s, w in zip(t, widths)))


def plot_sampling(axes, rows: list[dict], series: str, floor: dict, title: str, args) -> None:
    """Two panels of one sampling series: RMSE and edge pixels against time."""
    by = lambda v: [r for r in rows if r["series"] == series and r["variant"] == v]  # noqa: E731
    ref_spp = floor["reference_spp"]
    W, H = floor["resolution"]
    ratio = floor["time_ratio"]
    reached = ("does not reach uniform 64 spp's RMSE" if ratio is None else
               f"reaches uniform 64 spp's RMSE in {ratio:.2f}× its time")
    styles = {"stratified": dict(marker="o", color="tab:blue",
                                 label="stratified jitter (RenderSettings(spp=N))"),
              "random": dict(marker="D", color="tab:red", ls="-.",
                             label='plain random (RenderSettings(spp=N, sampler="random"))'),
              "grid": dict(marker="s", color="tab:orange", ls="--",
                           label="regular n×n grid (n·W×n·H at 1 spp, box-averaged)"),
              "adaptive": dict(marker="*", ms=9, color="tab:green",
                               label=f"adaptive (spp={ADAPTIVE_SPP}, adaptive=target; "
                                     "labels: target / mean spp)")}
    for ax, key, ylabel in ((axes[0], "rmse", "RMSE over R, G, B (vs reference)"),
                            (axes[1], "edge_frac",
                             f"edge pixels off by > {EDGE_TOLERANCE:g} (fraction)")):
        for variant, style in styles.items():
            pts = by(variant)
            if not pts:
                continue
            x = [r["time_s"] for r in pts]
            y = [max(r[key], 1e-6) for r in pts]
            ax.plot(x, y, **style)
            for r, xi, yi in zip(pts, x, y):
                text = (f"{r['label']} / {r['mean_spp']:.1f}" if variant == "adaptive"
                        else f"{r['spp']}")
                ax.annotate(text, (xi, yi), textcoords="offset points",
                            xytext={"stratified": (6, 4), "random": (6, 4), "grid": (6, -12),
                                    "adaptive": (-10, -14)}[variant], fontsize=7,
                            color=style["color"])
        if key == "rmse":
            goal = next(r for r in by("stratified") if r["spp"] == 64)
            ax.axhline(goal["rmse"], color="tab:blue", ls="--", lw=0.7, alpha=0.6,
                       label=f"uniform 64 spp's RMSE: adaptive {reached}")
        noise = f"reference noise ({ref_spp} vs {ref_spp} spp, other seed)"
        if floor[key] > 0:
            ax.axhline(floor[key], color="grey", ls=":", lw=1, label=f"{noise}: {floor[key]:.2g}")
        else:  # nothing to draw on a log axis
            ax.plot([], [], ls="none", label=f"{noise}: 0")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(f"render time, build + trace (s, {args.threads} threads)")
        ax.set_ylabel(ylabel)
        ax.xaxis.set_major_formatter(SECONDS)
        ax.xaxis.set_minor_formatter(SECONDS_MINOR)
        ax.tick_params(axis="x", which="minor", labelsize=7)
        ax.grid(True, which="both", alpha=0.25)
        ax.legend(fontsize=7, loc="lower left")
    axes[0].set_title(f"Samples per pixel (labels): {title} {W}×{H}\n"
                      f"error vs {ref_spp}-spp reference", fontsize=10)
    axes[1].set_title(f"Edge pixels ({floor['edge_pixels']} of {W * H}: partial alpha or "
                      f"RGB step > {GRADIENT_THRESHOLD:g})", fontsize=10)


def plot(path: str, rows: list[dict], floors: dict, args) -> None:
    by = lambda s, v: [r for r in rows if r["series"] == s and r["variant"] == v]  # noqa: E731
    fig, axes = plt.subplots(3, 2, figsize=(13, 14))
    plot_sampling(axes[0], rows, "sampling", floors["sampling"], "showcase.usda", args)
    plot_sampling(axes[2], rows, "bench-stage", floors["bench-stage"],
                  "the bench stage (1.3 M triangles)", args)

    ax = axes[1, 0]
    analytic = by("spheres", "analytic")[0]
    colors = {"smooth": "tab:green", "flat": "tab:red"}
    for variant in ("smooth", "flat"):
        pts = by("spheres", variant)
        x = [r["time_s"] for r in pts]
        name = "authored analytic normals" if variant == "smooth" else "flat (no normals)"
        ax.plot(x, [max(r["rmse"], 1e-6) for r in pts], marker="o", color=colors[variant],
                label=f"mesh, {name}: shading RMSE")
        if variant == "smooth":  # the silhouette does not depend on the normals
            ax.plot(x, [max(r["silhouette_frac"], 1e-6) for r in pts], marker="^", ls="--",
                    color="black", label="mesh: silhouette error (fraction of pixels)")
            for r, xi in zip(pts, x):
                ax.annotate(r["label"], (xi, max(r["silhouette_frac"], 1e-6)), fontsize=7,
                            textcoords="offset points", xytext=(4, 5))
    ax.axvline(analytic["time_s"], color="tab:purple", ls=":",
               label=f"UsdGeom.Sphere (analytic, error 0): {analytic['time_s'] * 1e3:.1f} ms")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(f"render time, build + trace (s, median of {args.repeats})")
    ax.set_ylabel("error vs analytic spheres")
    ax.set_title(f"Tessellated vs analytic spheres (3 spheres, {SPHERE_RES[0]}×{SPHERE_RES[1]}, "
                 "1 spp)\nlabels: segments around × pole to pole", fontsize=10)
    ax.xaxis.set_major_formatter(SECONDS)
    ax.xaxis.set_minor_formatter(SECONDS_MINOR)
    ax.tick_params(axis="x", which="minor", labelsize=7)
    smooth = by("spheres", "smooth")
    worst = smooth[-1]
    if worst["rmse"] > smooth[-2]["rmse"]:  # the finest mesh got worse: say why
        ax.annotate(f"{worst['pixels_off']} silhouette pixels where the\ninterpolated normal faces "
                    "away\n(ambient only, off by ~0.5)", (worst["time_s"], worst["rmse"]),
                    textcoords="offset points", xytext=(-150, -42), fontsize=7,
                    color="tab:green", arrowprops=dict(arrowstyle="->", color="tab:green",
                                                       lw=0.8))
    ax.grid(True, which="both", alpha=0.25)
    ax.legend(fontsize=8, loc="upper right")

    ax = axes[1, 1]
    pts = by("bvh", "sah") + by("bvh", "median") + by("bvh", "cubql")
    ypos = np.arange(len(pts))
    ax.barh(ypos - 0.2, [r["build_s"] for r in pts], height=0.38, color="tab:gray",
            label="build (wp.Mesh BVH + arrays)")
    ax.barh(ypos + 0.2, [r["trace_s"] for r in pts], height=0.38, color="tab:blue",
            label="trace (camera + 6 shadow rays/hit)")
    for y, r in zip(ypos, pts):
        ax.annotate(f"{r['build_s']:.3f} s", (r["build_s"], y - 0.2), fontsize=8, va="center",
                    textcoords="offset points", xytext=(3, 0))
        ax.annotate(f"{r['trace_s']:.3f} s   max |Δ| = {r['max_abs_diff']:.2g}",
                    (r["trace_s"], y + 0.2), fontsize=8, va="center",
                    textcoords="offset points", xytext=(3, 0))
    ax.set_yticks(ypos, [f'"{r["label"]}"' for r in pts])
    ax.invert_yaxis()
    ax.set_xscale("log")
    lo = min(min(r["build_s"], r["trace_s"]) for r in pts)
    hi = max(max(r["build_s"], r["trace_s"]) for r in pts)
    ax.set_xlim(lo / 2, hi * 12)
    ax.set_xlabel(f"seconds (log, median of {args.repeats})")
    tris = pts[0]["triangles"]
    ax.set_title(f"BVH builder (bvh_constructor): {tris / 1e3:.0f}k-triangle blob, "
                 f"{BLOB_RES[0]}×{BLOB_RES[1]}\nsame image from every builder (error 0)",
                 fontsize=10)
    ax.grid(True, which="both", axis="x", alpha=0.25)
    ax.xaxis.set_major_formatter(SECONDS)
    ax.legend(fontsize=8, loc="upper right")

    fig.suptitle(f"warpshade speed vs accuracy  (seed {args.seed}, {args.threads} threads, "
                 f"Warp CPU)", fontsize=12)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=os.path.join(HERE, "results"),
                        help="output folder for accuracy.csv and accuracy.png")
    parser.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1,
                        help="render threads (default: all cores)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per configuration")
    parser.add_argument("--bench-stage", default=os.path.join(ROOT, "build", "blob.usdc"),
                        help="the bench stage (bench/scenes.py writes it when missing)")
    parser.add_argument("--blob", default=os.path.join(ROOT, "build", "bench_blob_300k.usdc"),
                        help="where to write the generated 300k-triangle blob stage")
    parser.add_argument("--plot-only", action="store_true",
                        help="draw OUT/accuracy.png again from OUT/accuracy.csv, rendering nothing")
    args = parser.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    start = time.perf_counter()
    if args.plot_only:
        rows, floors = read_csv(os.path.join(args.out, "accuracy.csv"))
        args.repeats = rows[-1]["repeats"]
        plot(os.path.join(args.out, "accuracy.png"), rows, floors, args)
        return 0

    sampling, floor = showcase_series(args)
    bench, bench_floor = bench_stage_series(args)
    spheres = tessellation_series(args)
    builders = builder_series(args)
    rows = sampling + bench + spheres + builders

    csv_path = os.path.join(args.out, "accuracy.csv")
    png_path = os.path.join(args.out, "accuracy.png")
    write_csv(csv_path, rows)
    plot(png_path, rows, {"sampling": floor, "bench-stage": bench_floor}, args)
    print()
    print_table(rows)
    for name, f in (("showcase.usda", floor), ("the bench stage", bench_floor)):
        ratio = "not reached" if f["time_ratio"] is None else f"{f['time_ratio']:.3f}"
        print(f"{name}: edge pixels {f['edge_pixels']}; reference {f['reference_spp']} spp "
              f"in {f['ref_seconds']:.2f} s; adaptive time to uniform 64 spp's RMSE / its "
              f"time: {ratio}")
    print(f"total {time.perf_counter() - start:.1f} s")
    print(f"wrote {os.path.relpath(csv_path)} and {os.path.relpath(png_path)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
