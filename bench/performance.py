"""warpshade's speed, measured: against the Embree + NumPy peer and the Mitsuba 3 peer (whole
processes, alternated), start-up (process start to the first phase), rays per second per core
against Embree and Mitsuba, BVH build, the first render after install (empty kernel cache)
against a warm one, 1 vs 2 threads, memory, and what kernel specialisation saves. Writes
bench/results/performance.json and performance.csv.

    python bench/performance.py [--stage build/blob_cards.usdc] [--variant cards] [--runs 5]

The stage is generated (bench/scenes.py, issue 15's `cards` variant by default) when missing.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
PYTHON = sys.executable
FIRST_RENDER_STAGE = ROOT / "scenes" / "usd" / "cornell_box.usda"  # the README's scene

# What each process says of its phases on stderr (seconds, and the Mitsuba peer's ray counts).
# warpshade's start-up (process start to the first phase) and stage open are read where the
# CLI reports them.
WARPSHADE_PHASES = re.compile(
    r"(?:start-up (?P<startup>[\d.]+)s, )?(?:open (?P<open>[\d.]+)s, )?"
    r"read (?P<read>[\d.]+)s, \w+ BVH (?P<build>[\d.]+)s, trace (?P<trace>[\d.]+)s, "
    r"write (?P<write>[\d.]+)s")
EMBREE_PHASES = re.compile(
    r"read (?P<read>[\d.]+)s, build (?P<build>[\d.]+)s, primary (?P<primary>[\d.]+)s, "
    r"shadows (?P<shadows>[\d.]+)s, shade (?P<shade>[\d.]+)s, write (?P<write>[\d.]+)s")
MITSUBA_PHASES = re.compile(
    r"import (?P<import>[\d.]+)s, read (?P<read>[\d.]+)s, load (?P<load>[\d.]+)s, "
    r"render (?P<render>[\d.]+)s, write (?P<write>[\d.]+)s, primary (?P<primary_rays>\d+) "
    r"rays, shadow (?P<shadow_rays>\d+) rays")


def run_process(argv, env=None, phases=None, pattern=WARPSHADE_PHASES) -> tuple[float, float]:
    """Run a whole process; (wall seconds, peak RSS MiB). Fails loudly on a non-zero exit.
    With `phases` (a list), the figures `pattern` reads from its stderr (and "whole", the
    wall time) are appended to it as a dict."""
    start = time.perf_counter()
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    stderr = proc.stderr.read().decode()
    proc.stderr.close()
    if status != 0:
        raise SystemExit(f"{' '.join(map(str, argv))} failed:\n{stderr}")
    if phases is not None:
        found = pattern.search(stderr)
        if found is None:
            raise SystemExit(f"{' '.join(map(str, argv))}: no phases in its stderr:\n{stderr}")
        phases.append({k: float(v) for k, v in found.groupdict().items() if v is not None}
                      | {"whole": wall})
    return wall, usage.ru_maxrss / 1024.0


def images_agree(a_path, b_path) -> dict:
    """Where the peer's image `a_path` and warpshade's `b_path` differ: the share of pixels
    whose colour is off, the share and the count of pixels whose alpha differs."""
    from warpshade.film import read_exr
    a, b = read_exr(str(a_path)).astype(np.float64), read_exr(str(b_path)).astype(np.float64)
    limit = 2e-3 + 2e-3 * np.abs(a[..., :3])
    off = np.any(np.abs(a[..., :3] - b[..., :3]) > limit, axis=-1).mean()
    alpha = a[..., 3] != b[..., 3]
    return {"pixels_off": float(off), "alpha_mismatch": float(alpha.mean()),
            "alpha_pixels_differing": int(alpha.sum())}


def peer_comparison(stage: Path, runs: int, out: Path) -> dict:
    """Whole-process time of `warpshade render`, of the Embree peer and of the Mitsuba peer,
    alternated (warpshade, Embree, Mitsuba, warpshade, ...), with each one's phases."""
    sides = {
        "warpshade": ([PYTHON, "-m", "warpshade.cli", "render", str(stage), "-o",
                       str(out / "ws.exr")], WARPSHADE_PHASES),
        "peer": ([PYTHON, str(ROOT / "bench" / "peer_embree.py"), str(stage), "-o",
                  str(out / "peer.exr")], EMBREE_PHASES),
        "mitsuba": ([PYTHON, str(ROOT / "bench" / "peer_mitsuba.py"), str(stage), "-o",
                     str(out / "mitsuba.exr")], MITSUBA_PHASES),
    }
    for argv, _ in sides.values():  # kernel caches warm, files in the page cache, for all
        run_process(argv)
    times, rss, phases = ({name: [] for name in sides} for _ in range(3))
    for _ in range(runs):
        for name, (argv, pattern) in sides.items():
            wall, peak = run_process(argv, phases=phases[name], pattern=pattern)
            times[name].append(wall)
            rss[name].append(peak)
    median = {k: statistics.median(v) for k, v in times.items()}
    mitsuba_phases = _medians(phases["mitsuba"])
    # Against warpshade's image: colour and alpha for the Embree peer (the same model), alpha
    # alone for Mitsuba (another shading model).
    mitsuba_alpha = images_agree(out / "mitsuba.exr", out / "ws.exr")
    return {"warpshade_s": median["warpshade"], "peer_s": median["peer"],
            "ratio": median["warpshade"] / median["peer"],
            "warpshade_runs_s": times["warpshade"], "peer_runs_s": times["peer"],
            "warpshade_peak_rss_mib": max(rss["warpshade"]), "peer_peak_rss_mib": max(rss["peer"]),
            # Median seconds of each phase; "other" is the rest of the whole process
            # (interpreter, imports, Warp, opening the stage, exit).
            "warpshade_phases_s": _phase_medians(phases["warpshade"]),
            "peer_phases_s": _medians(phases["peer"]),
            **images_agree(out / "peer.exr", out / "ws.exr"),
            "mitsuba_s": median["mitsuba"], "mitsuba_runs_s": times["mitsuba"],
            "mitsuba_ratio": median["warpshade"] / median["mitsuba"],
            "mitsuba_peak_rss_mib": max(rss["mitsuba"]),
            "mitsuba_phases_s": {k: v for k, v in mitsuba_phases.items()
                                 if not k.endswith("_rays")},
            "mitsuba_primary_rays": int(mitsuba_phases["primary_rays"]),
            "mitsuba_shadow_rays": int(mitsuba_phases["shadow_rays"]),
            "mitsuba_alpha_mismatch": mitsuba_alpha["alpha_mismatch"],
            "mitsuba_alpha_pixels_differing": mitsuba_alpha["alpha_pixels_differing"]}


def _medians(phases: list[dict]) -> dict:
    return {k: statistics.median(p[k] for p in phases) for k in phases[0]}


def _phase_medians(phases: list[dict]) -> dict:
    medians = _medians(phases)
    medians["other"] = statistics.median(
        p["whole"] - p["read"] - p["build"] - p["trace"] - p["write"] for p in phases)
    return medians


def startup(peer: dict) -> dict:
    """Start-up, process start to the read of the stage less its open (every import, Warp's
    start): warpshade's own start-up figure where the CLI reports it, else the part of the
    whole process outside its phases (an upper bound: it holds opening the stage and the exit
    too); the Mitsuba peer's import phase beside it. Before 2026-12-21 the CLI reported its
    start-up before the open, without the imports that follow it (about 0.45 s on bench/'s
    stage): the "measured as" line of such a run says "warpshade's start-up"."""
    phases = peer["warpshade_phases_s"]
    reported = "startup" in phases
    return {"warpshade_s": phases["startup"] if reported else phases["other"],
            "source": ("the CLI's start-up, imports included" if reported
                       else "whole process minus phases"),
            "mitsuba_import_s": peer["mitsuba_phases_s"]["import"]}


def mitsuba_rays(stage: Path, out: Path, repeat: int = 3) -> dict:
    """The Mitsuba peer on one thread: its render's rays (primary + shadow) per CPU second
    (and per wall second), and the camera rays and their shadow rays traced alone
    (`peer_mitsuba.py --rays`)."""
    argv = [PYTHON, str(ROOT / "bench" / "peer_mitsuba.py"), str(stage), "-o",
            str(out / "mitsuba-1.exr"), "--threads", "1", "--repeat", str(repeat), "--rays"]
    proc = subprocess.run(argv, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} failed:\n{proc.stderr}")
    found = MITSUBA_PHASES.search(proc.stderr)
    if found is None:
        raise SystemExit(f"{' '.join(argv)}: no phases in its stderr:\n{proc.stderr}")
    rays = int(found["primary_rays"]) + int(found["shadow_rays"])
    render = float(found["render"])
    cpu = float(re.search(r"render cpu ([\d.]+)s", proc.stderr)[1])
    return {"render_1_thread_s": render, "render_1_thread_cpu_s": cpu, "render_rays": rays,
            "render_mrays_per_s": rays / cpu / 1e6, "render_mrays_per_wall_s": rays / render / 1e6,
            **json.loads(proc.stdout)}


def rays_per_core(rays: dict, mitsuba: dict, in_process: dict) -> dict:
    """Rays per CPU second on one core: warpshade's 8-wide BVH against Embree's single-ray API
    (bench/rays.py, the same rays) and Mitsuba's trace (its own camera rays and their shadow
    rays, traced alone); and whole renders on one thread, primary + shadow rays over the
    render's CPU seconds (warpshade's shadow rays as bench/rays.py counts them). warpshade's
    figures are its rays as the renderer traces them on the bench stage (a frame of 1 spp on
    triangles alone, full tier, shadows in classic units): in packets, the camera rays'
    (`render.camera_packets`) and the shadow rays' (`render.shade_packets`); the single-ray
    query's figure is kept beside each."""
    packed = {"primary": "wide_packets_primary_mrays_per_s",
              "shadow": "wide_shadow_packets_mrays_per_s"}
    figures = {}
    for kind in ("primary", "shadow"):
        ours = rays[f"wide_{kind}_mrays_per_s"]
        single = ours
        if packed[kind] in rays:
            ours = rays[packed[kind]]
        figures[kind] = {"warpshade_mrays_per_s": ours, "single_ray_mrays_per_s": single,
                         "embree_mrays_per_s": rays[f"embree_{kind}_mrays_per_s"],
                         "mitsuba_mrays_per_s": mitsuba[f"{kind}_mrays_per_s"],
                         "ratio_to_embree": ours / rays[f"embree_{kind}_mrays_per_s"],
                         "ratio_to_mitsuba": ours / mitsuba[f"{kind}_mrays_per_s"]}
    rays_traced = rays["primary_rays"] + rays["shadow_rays"]
    ours = rays_traced / in_process["trace_1_thread_cpu_s"] / 1e6
    figures["render"] = {"warpshade_mrays_per_s": ours,
                         "mitsuba_mrays_per_s": mitsuba["render_mrays_per_s"],
                         "ratio_to_mitsuba": ours / mitsuba["render_mrays_per_s"]}
    return figures


def bvh(peer: dict, in_process: dict) -> dict:
    """Reading and building, per system: warpshade's read and BVH phases, the Embree peer's
    read and build, the Mitsuba peer's read (pxr) and load + BVH (its scene and Embree)."""
    ours, embree, mitsuba = (peer[k] for k in ("warpshade_phases_s", "peer_phases_s",
                                               "mitsuba_phases_s"))
    return {"warpshade_read_s": ours["read"], "warpshade_build_s": ours["build"],
            "embree_peer_read_s": embree["read"], "embree_peer_build_s": embree["build"],
            "mitsuba_read_s": mitsuba["read"], "mitsuba_load_bvh_s": mitsuba["load"],
            "build_ratio_to_mitsuba": ours["build"] / mitsuba["load"],
            "build_one_bvh_s": in_process["build_one_bvh_s"],
            "build_two_halves_s": in_process["build_two_halves_s"]}


def first_render(stage: Path, out: Path, runs: int) -> dict:
    """The first render after install against a warm one, whole processes on `stage`: each
    cold run has an empty Warp kernel cache of its own (WARP_CACHE_PATH), alternated with a
    warm run on the cache the first run filled."""
    argv = [PYTHON, "-m", "warpshade.cli", "render", str(stage), "-o", str(out / "first.exr"),
            "-q"]
    warm_env = dict(os.environ, WARP_CACHE_PATH=tempfile.mkdtemp(prefix="warp-warm-"))
    run_process(argv, warm_env)
    cold, warm = [], []
    for _ in range(runs):
        cold_env = dict(os.environ, WARP_CACHE_PATH=tempfile.mkdtemp(prefix="warp-cold-"))
        cold.append(run_process(argv, cold_env)[0])
        warm.append(run_process(argv, warm_env)[0])
    c, w = statistics.median(cold), statistics.median(warm)
    return {"stage": str(stage.relative_to(ROOT)), "cold_s": c, "warm_s": w, "ratio": c / w,
            "cold_runs_s": cold, "warm_runs_s": warm}


def alternated(a, b, repeat: int) -> tuple[float, float]:
    """Median seconds of calls a and b, run A B A B … (after one warm-up call of each), so that
    a noisy machine slows both sides alike."""
    a()
    b()
    times = ([], [])
    for _ in range(repeat):
        for side, call in zip(times, (a, b)):
            start = time.perf_counter()
            call()
            side.append(time.perf_counter() - start)
    return statistics.median(times[0]), statistics.median(times[1])


def in_process(stage: Path, repeat: int = 5) -> dict:
    """Trace-time figures from one loaded scene: threads, and specialisation savings (each pair
    alternated)."""
    import dataclasses

    from warpshade import RenderSettings, usd
    from warpshade.render import Renderer
    from warpshade.shading import ShadeFeatures

    base = usd.load_scene(usd.open_stage(str(stage)), RenderSettings())
    renderer = Renderer(base)
    one, two = alternated(lambda: renderer.render(RenderSettings(threads=1)),
                          lambda: renderer.render(RenderSettings(threads=2)), repeat)
    results = {"trace_1_thread_s": one, "trace_2_threads_s": two, "thread_speedup": one / two}
    cpu = []  # the process's CPU seconds of a one-thread trace: what a core gives it
    for _ in range(repeat):
        start = time.process_time()
        renderer.render(RenderSettings(threads=1))
        cpu.append(time.process_time() - start)
    results["trace_1_thread_cpu_s"] = statistics.median(cpu)

    # The general kernel: the scene's own geometry queries (a query for geometry that is not
    # there would read an empty BVH), with the shadow and specular code compiled in.
    variants = {
        "no_shadows": dataclasses.replace(base, lights=dataclasses.replace(
            base.lights, shadowed=np.zeros_like(base.lights.shadowed))),
        "no_specular": dataclasses.replace(base, materials=dataclasses.replace(
            base.materials, specular=np.zeros_like(base.materials.specular))),
    }
    for name, scene in variants.items():
        r = Renderer(scene)
        everything = dataclasses.replace(r.features(1), shadows=True,
                                         shade=ShadeFeatures(specular=True))
        a = r.render(RenderSettings())
        b = r.render(RenderSettings(), features=everything)
        assert np.array_equal(a, b), f"{name}: specialised and general kernels disagree"
        special, general = alternated(lambda: r.render(RenderSettings()),
                                      lambda: r.render(RenderSettings(), features=everything),
                                      repeat)
        results[f"{name}_specialised_s"] = special
        results[f"{name}_general_s"] = general
        results[f"{name}_saving"] = 1.0 - special / general
    results["triangles"] = int(base.triangles.count)
    results.update(build_split(base, repeat))
    return results


def build_split(scene, repeat: int) -> dict:
    """BVH build wall time: one BVH over every triangle against two halves built at once on
    two threads (what the renderer does from accel.SPLIT_MIN_TRIANGLES on), and the trace time
    of each (2 threads), alternated, with the images compared."""
    from warpshade import RenderSettings, accel
    from warpshade.render import Renderer

    saved = accel.SPLIT_MIN_TRIANGLES
    sides = {"one_bvh": 1 << 62, "two_halves": saved}
    builds, traces, images = {k: [] for k in sides}, {k: [] for k in sides}, {}
    try:
        for _ in range(repeat):
            for name, threshold in sides.items():
                accel.SPLIT_MIN_TRIANGLES = threshold
                start = time.perf_counter()
                renderer = Renderer(scene)
                builds[name].append(time.perf_counter() - start)
                renderer.render(RenderSettings(threads=2))
                start = time.perf_counter()
                images[name] = renderer.render(RenderSettings(threads=2))
                traces[name].append(time.perf_counter() - start)
                del renderer
    finally:
        accel.SPLIT_MIN_TRIANGLES = saved
    figures = {}
    for name in sides:
        figures[f"build_{name}_s"] = statistics.median(builds[name])
        figures[f"trace_{name}_s"] = statistics.median(traces[name])
    differ = np.any(images["one_bvh"] != images["two_halves"], axis=-1).mean()
    figures["split_pixels_differing"] = float(differ)
    return figures


def machine() -> dict:
    """Which machine and code measured this: figures from different CPUs do not compare."""
    cpu = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                cpu.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    commit = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True).stdout.strip()
    return {"machine_cpu": cpu.get("model name", "unknown"),
            "machine_cpu_mhz": cpu.get("cpu MHz", "unknown"),
            "measured_at": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "commit": commit or "unknown"}


def main(argv=None) -> int:
    import scenes

    parser = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    parser.add_argument("--stage", default=str(ROOT / "build" / "blob_cards.usdc"))
    parser.add_argument("--variant", choices=scenes.VARIANTS, default="cards",
                        help="the bench stage written to --stage when it is missing")
    parser.add_argument("--triangles", type=int, default=1_300_000)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--out", default=str(ROOT / "bench" / "results"))
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stage = Path(args.stage)
    if not stage.exists():
        stage.parent.mkdir(parents=True, exist_ok=True)
        scenes.write_stage(str(stage), args.triangles, args.variant)
    scratch = Path(tempfile.mkdtemp(prefix="warpshade-bench-"))
    started = time.perf_counter()

    import rays

    results = {"stage": str(stage), "machine_cores": os.cpu_count(), **machine()}
    results["peer"] = peer_comparison(stage, args.runs, scratch)
    results["startup"] = startup(results["peer"])
    results["rays"] = rays.measure(str(stage))
    results["mitsuba_rays"] = mitsuba_rays(stage, scratch)
    results["in_process"] = in_process(stage)
    results["rays_per_core"] = rays_per_core(results["rays"], results["mitsuba_rays"],
                                             results["in_process"])
    results["bvh"] = bvh(results["peer"], results["in_process"])
    results["first_render"] = first_render(FIRST_RENDER_STAGE, scratch, args.runs)
    tri_m = results["in_process"]["triangles"] / 1e6
    results["memory"] = {
        "warpshade_mib_per_mtri": results["peer"]["warpshade_peak_rss_mib"] / tri_m,
        "peer_mib_per_mtri": results["peer"]["peer_peak_rss_mib"] / tri_m,
        "mitsuba_mib_per_mtri": results["peer"]["mitsuba_peak_rss_mib"] / tri_m}
    results["bench_seconds"] = time.perf_counter() - started
    (out / "performance.json").write_text(json.dumps(results, indent=1))
    with open(out / "performance.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["group", "figure", "value"])
        for group, values in results.items():
            if isinstance(values, dict):
                for key, value in _flat(values):
                    writer.writerow([group, key, value])
    print(json.dumps(results, indent=1))
    return 0


def _flat(values: dict, prefix: str = ""):
    """(dotted key, value) of each figure of `values`, nested groups flattened, lists left out."""
    for key, value in values.items():
        if isinstance(value, dict):
            yield from _flat(value, f"{prefix}{key}.")
        elif not isinstance(value, list):
            yield f"{prefix}{key}", value


if __name__ == "__main__":
    sys.exit(main())
