"""warpshade's speed, measured: against the Embree + NumPy peer (whole processes, alternated),
rays per second per core against Embree, 1 vs 2 threads, cold start, memory, and what kernel
specialisation saves. Writes bench/results/performance.json and performance.csv.

    python bench/performance.py [--stage build/blob.usdc] [--runs 5]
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


PHASES = re.compile(r"read (?P<read>[\d.]+)s, \w+ BVH (?P<build>[\d.]+)s, trace (?P<trace>[\d.]+)s, "
                    r"write (?P<write>[\d.]+)s")


def run_process(argv, env=None, phases=None) -> tuple[float, float]:
    """Run a whole process; (wall seconds, peak RSS MiB). Fails loudly on a non-zero exit.
    With `phases` (a list), the phase seconds `warpshade render` reports are appended to it."""
    start = time.perf_counter()
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    stderr = proc.stderr.read().decode()
    proc.stderr.close()
    if status != 0:
        raise SystemExit(f"{' '.join(map(str, argv))} failed:\n{stderr}")
    if phases is not None:
        found = PHASES.search(stderr)
        phases.append({k: float(v) for k, v in found.groupdict().items()} | {"whole": wall})
    return wall, usage.ru_maxrss / 1024.0


def images_agree(a_path, b_path) -> dict:
    from warpshade.film import read_exr
    a, b = read_exr(str(a_path)).astype(np.float64), read_exr(str(b_path)).astype(np.float64)
    limit = 2e-3 + 2e-3 * np.abs(a[..., :3])
    off = np.any(np.abs(a[..., :3] - b[..., :3]) > limit, axis=-1).mean()
    return {"pixels_off": float(off), "alpha_mismatch": float((a[..., 3] != b[..., 3]).mean())}


def peer_comparison(stage: Path, runs: int, out: Path) -> dict:
    """Whole-process time of `warpshade render` and of the peer, alternated A B A B …"""
    ours = [PYTHON, "-m", "warpshade.cli", "render", str(stage), "-o", str(out / "ws.exr")]
    peer = [PYTHON, str(ROOT / "bench" / "peer_embree.py"), str(stage), "-o",
            str(out / "peer.exr")]
    run_process(ours)  # kernel cache warm, files in the page cache, for both
    run_process(peer)
    times = {"warpshade": [], "peer": []}
    rss = {"warpshade": [], "peer": []}
    phases = []
    for _ in range(runs):
        for name, argv in (("warpshade", ours), ("peer", peer)):
            wall, peak = run_process(argv, phases=phases if name == "warpshade" else None)
            times[name].append(wall)
            rss[name].append(peak)
    median = {k: statistics.median(v) for k, v in times.items()}
    return {"warpshade_s": median["warpshade"], "peer_s": median["peer"],
            "ratio": median["warpshade"] / median["peer"],
            "warpshade_runs_s": times["warpshade"], "peer_runs_s": times["peer"],
            "warpshade_peak_rss_mib": max(rss["warpshade"]), "peer_peak_rss_mib": max(rss["peer"]),
            # Median seconds of each phase; "other" is start-up (interpreter, imports, Warp).
            "warpshade_phases_s": _phase_medians(phases),
            **images_agree(out / "peer.exr", out / "ws.exr")}


def _phase_medians(phases: list[dict]) -> dict:
    medians = {k: statistics.median(p[k] for p in phases) for k in phases[0]}
    medians["other"] = statistics.median(
        p["whole"] - p["read"] - p["build"] - p["trace"] - p["write"] for p in phases)
    return medians


def cold_start(stage: Path, out: Path) -> dict:
    """First run with an empty Warp kernel cache against a warm run."""
    cache = tempfile.mkdtemp(prefix="warp-cold-")
    env = dict(os.environ, WARP_CACHE_PATH=cache)
    argv = [PYTHON, "-m", "warpshade.cli", "render", str(stage), "-o", str(out / "cold.exr"),
            "-q"]
    cold, _ = run_process(argv, env)
    warm = statistics.median(run_process(argv, env)[0] for _ in range(3))
    return {"cold_s": cold, "warm_s": warm, "compile_s": cold - warm}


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
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stage", default=str(ROOT / "build" / "blob.usdc"))
    parser.add_argument("--triangles", type=int, default=1_300_000)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--out", default=str(ROOT / "bench" / "results"))
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stage = Path(args.stage)
    if not stage.exists():
        import scenes
        stage.parent.mkdir(parents=True, exist_ok=True)
        scenes.write_stage(str(stage), args.triangles)
    scratch = Path(tempfile.mkdtemp(prefix="warpshade-bench-"))

    import rays

    results = {"stage": str(stage), "machine_cores": os.cpu_count(), **machine()}
    results["peer"] = peer_comparison(stage, args.runs, scratch)
    results["rays"] = rays.measure(str(stage))
    results["in_process"] = in_process(stage)
    results["cold_start"] = cold_start(stage, scratch)
    tri_m = results["in_process"]["triangles"] / 1e6
    results["memory"] = {
        "warpshade_mib_per_mtri": results["peer"]["warpshade_peak_rss_mib"] / tri_m,
        "peer_mib_per_mtri": results["peer"]["peer_peak_rss_mib"] / tri_m}
    (out / "performance.json").write_text(json.dumps(results, indent=1))
    with open(out / "performance.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["group", "figure", "value"])
        for group, values in results.items():
            if isinstance(values, dict):
                for key, value in values.items():
                    if not isinstance(value, list):
                        writer.writerow([group, key, value])
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
