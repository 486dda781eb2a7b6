"""Throughput of the job service across worker processes (issue 5): the frames of a small
animated stage through a real `warpshade serve` on PostgreSQL, with one worker process and
then with two, each rendering with one thread; frames per minute and each worker's
utilisation, from the job store's own timestamps.

    python bench/service_throughput.py [--frames 200] [--res 320x180] [--spp 4]
                                       [--queues procrastinate,poll] [--workers 1,2]
                                       [-o bench/results/service_throughput.json]

PostgreSQL: the server `$WARPSHADE_TEST_DSN` names (default
postgresql+psycopg://postgres@127.0.0.1:5432/postgres; `bash scripts/postgres.sh` starts
one). Every run creates a fresh database there (one schema per configuration) and drops it
at the end.

What is measured, per configuration (queue x workers), from the store (the database's clock):
- window: the first attempt's claim to the last frame's publish; frames per minute =
  frames / window.
- a worker's utilisation: the sum of its attempts' claim-to-end times (reading the stage,
  BVH update, tracing, writing and publishing the EXR) over the window. The rest is the
  claim round trip, the idle wait before its first frame and after its last.
- submit to done: the job's creation to its finish (includes the wake-up of the workers).
Before the runs, one frame is rendered in this process so Warp's kernel cache holds the
stage's kernel (workers then load it in milliseconds).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from pxr import Gf, Usd, UsdGeom, UsdLux

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT))

from report import service_table  # noqa: E402  (bench/report.py: the same table as docs/performance.md)
from scenes import define_blob, define_camera_and_settings, define_ground  # noqa: E402  (bench/scenes.py)

RESULTS = ROOT / "bench" / "results" / "service_throughput.json"
START_TIMEOUT = 120.0
POLL = 0.5


# -- the stage ------------------------------------------------------------------------------

def write_stage(path: str | os.PathLike, frames: int, resolution=(320, 180),
                triangles: int = 20_000) -> str:
    """An animated stage of `frames` time codes (1..frames): a displaced blob of about
    `triangles` triangles turning once (its points move in world space: the BVH is refit at
    every frame), three spheres circling it, a ground, a shadowed sun and a lamp, and a
    camera that dollies in. Returns the path."""
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    stage.SetStartTimeCode(1)
    stage.SetEndTimeCode(frames)
    keys = np.linspace(1, frames, 9)

    mesh = define_blob(stage, triangles, seed=3)
    turn = mesh.AddRotateYOp()
    for t in keys:
        turn.Set(float(360.0 * (t - 1) / max(frames - 1, 1)), Usd.TimeCode(float(t)))

    for k, color in enumerate(((0.9, 0.2, 0.2), (0.2, 0.8, 0.3), (0.2, 0.4, 0.9))):
        ball = UsdGeom.Sphere.Define(stage, f"/World/Ball{k}")
        ball.CreateRadiusAttr(0.3)
        ball.CreateDisplayColorAttr([Gf.Vec3f(*color)])
        move = ball.AddTranslateOp()
        for t in keys:
            angle = 2 * math.pi * (k / 3 + 2 * (t - 1) / max(frames - 1, 1))
            move.Set(Gf.Vec3d(1.8 * math.cos(angle), -0.4 + 0.3 * k, 1.8 * math.sin(angle)),
                     Usd.TimeCode(float(t)))

    define_ground(stage, half=8.0, y=-1.1)

    sun = UsdLux.DistantLight.Define(stage, "/World/Lights/Sun")
    sun.AddRotateXYZOp().Set(Gf.Vec3f(-50, 30, 0))
    sun.CreateIntensityAttr(0.8)
    UsdLux.ShadowAPI.Apply(sun.GetPrim()).CreateShadowEnableAttr(True)
    lamp = UsdLux.SphereLight.Define(stage, "/World/Lights/Lamp")
    lamp.AddTranslateOp().Set(Gf.Vec3d(-2.5, 2.5, 2.0))
    lamp.CreateIntensityAttr(0.4)
    UsdLux.DomeLight.Define(stage, "/World/Lights/Sky").CreateIntensityAttr(0.15)

    camera = define_camera_and_settings(stage, resolution)
    dolly = camera.AddTranslateOp()
    dolly.Set(Gf.Vec3d(0.0, 0.8, 6.0), Usd.TimeCode(1.0))
    dolly.Set(Gf.Vec3d(0.0, 0.6, 4.5), Usd.TimeCode(float(frames)))
    camera.AddRotateXOp().Set(-10.0)
    stage.GetRootLayer().Save()
    return str(path)


# -- what the store says --------------------------------------------------------------------

def utilisation(store, job_id: int) -> dict:
    """Frames per minute and each worker's busy share of one job, from the store: the window
    runs from the first attempt's claim to the last frame's publish; a worker is busy from
    each of its claims to that attempt's end (published, failed, lost or handed back).
    Raises ValueError when the job has frames not yet published."""
    frames = store.frames_of(job_id)
    unpublished = [f.frame for f in frames if f.state != "succeeded"]
    if unpublished:
        raise ValueError(f"job {job_id}: {len(unpublished)} frames not published "
                         f"(first: {unpublished[0]})")
    attempts = [a for f in frames for a in store.attempts_of(f.id)]
    start = min(a.started_at for a in attempts)
    end = max(f.finished_at for f in frames)
    window = end - start
    job = store.job(job_id)
    workers: dict[str, dict] = {}
    for a in attempts:
        w = workers.setdefault(a.worker_id, {"frames": 0, "attempts": 0, "busy_seconds": 0.0,
                                             "first_claim": a.started_at})
        w["attempts"] += 1
        w["frames"] += a.state == "succeeded"
        w["busy_seconds"] += a.finished_at - a.started_at
        w["first_claim"] = min(w["first_claim"], a.started_at)
    for w in workers.values():
        w["utilisation"] = w["busy_seconds"] / window
        w["first_claim_after"] = w.pop("first_claim") - start
    return {"frames": len(frames), "window_seconds": window,
            "frames_per_minute": 60.0 * len(frames) / window,
            "submit_to_done_seconds": job.finished_at - job.created_at,
            "render_seconds_mean": float(np.mean([f.seconds for f in frames])),
            "workers": dict(sorted(workers.items()))}


# -- one configuration ----------------------------------------------------------------------

def run(queue: str, workers: int, frames: int, resolution, spp: int, db_url: str,
        scene: Path, folder: Path, timeout: float) -> dict:
    """Start `warpshade serve` with `workers` one-thread workers on `db_url`, submit the
    stage's `frames`, wait for them, stop the service and measure the job."""
    from service.client import Client
    from service.store import JobStore

    data = folder / f"{queue}-{workers}"
    env = {k: v for k, v in os.environ.items() if k not in ("WARPSHADE_DB", "WARPSHADE_TOKEN")}
    log_path = data.with_suffix(".log")
    data.mkdir(parents=True)
    proc = subprocess.Popen(
        [sys.executable, "-m", "warpshade.cli", "serve", "--data", str(data), "--db", db_url,
         "--queue", queue, "--workers", str(workers), "--threads", "1", "--port", "0",
         "--scene-root", str(scene.parent)],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=open(log_path, "w"),
        env=env, start_new_session=True)
    try:
        info = data / "serve.json"
        deadline = time.monotonic() + START_TIMEOUT
        while not (info.exists() and info.read_text()):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"serve did not start: {log_path.read_text()}")
            time.sleep(0.1)
        with Client(json.loads(info.read_text())["url"]) as client:
            while len([w for w in client.workers() if w["state"] == "idle"]) < workers:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"{workers} workers did not start: {log_path.read_text()}")
                time.sleep(0.1)
            job = client.submit(scene=scene.name, frames=f"1-{frames}",
                                resolution=list(resolution), spp=spp)
            deadline = time.monotonic() + timeout
            while job["state"] not in ("succeeded", "failed", "canceled"):
                if time.monotonic() > deadline:
                    raise RuntimeError(f"job {job['id']} not done after {timeout:g}s: {job}")
                time.sleep(POLL)
                job = client.job(job["id"])
            if job["state"] != "succeeded":
                raise RuntimeError(f"job {job['id']} {job['state']}: {job['errors'][:3]}")
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    store = JobStore(db_url)
    try:
        measured = utilisation(store, job["id"])
    finally:
        store.close()
    return {"queue": queue, "processes": workers, **measured}


def machine() -> dict:
    model = next((line.split(":", 1)[1].strip() for line in
                  Path("/proc/cpuinfo").read_text().splitlines()
                  if line.startswith("model name")), platform.processor()) \
        if Path("/proc/cpuinfo").exists() else platform.processor()
    return {"cpu": model, "cores": os.cpu_count(), "python": platform.python_version()}


def main(argv=None) -> int:
    from warpshade.settings import parse_resolution

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--res", default="320x180", help="WxH (default 320x180)")
    parser.add_argument("--spp", type=int, default=4)
    parser.add_argument("--queues", default="procrastinate,poll",
                        help="comma-separated: procrastinate, poll (default both)")
    parser.add_argument("--workers", default="1,2", help="worker counts (default 1,2)")
    parser.add_argument("--timeout", type=float, default=1800.0,
                        help="seconds one configuration may take")
    parser.add_argument("-o", "--output", default=str(RESULTS))
    args = parser.parse_args(argv)
    resolution = parse_resolution(args.res)
    queues = [q.strip() for q in args.queues.split(",") if q.strip()]
    counts = [int(n) for n in args.workers.split(",")]
    if args.frames < 1 or any(n < 1 for n in counts):
        parser.error("--frames and --workers must be positive")
    for q in queues:
        if q not in ("procrastinate", "poll"):
            parser.error(f"--queues: {q!r} is neither procrastinate nor poll")

    import warpshade
    from service.settings import redact_url
    from service.testing import TestDatabase, test_dsn

    dsn = test_dsn()
    database = TestDatabase(dsn)
    results = []
    try:
        with tempfile.TemporaryDirectory(prefix="warpshade-throughput-") as tmp:
            folder = Path(tmp)
            (folder / "scenes").mkdir()
            scene = Path(write_stage(folder / "scenes" / "turntable.usda", args.frames,
                                     resolution))
            # Warm Warp's kernel cache for this stage's kernel (untimed).
            warpshade.render_file(str(scene), warpshade.RenderSettings(
                resolution=resolution, spp=args.spp, time=1.0, threads=1),
                exr_path=str(folder / "warm.exr"))
            for queue in queues:
                for n in counts:
                    print(f"{queue}, {n} worker(s): {args.frames} frames ...", file=sys.stderr,
                          flush=True)
                    load = os.getloadavg()[0]
                    result = run(queue, n, args.frames, resolution, args.spp,
                                 database.new_schema(), scene, folder / "runs", args.timeout)
                    result["load_before"] = load
                    result["workers"] = [{"id": k, **v} for k, v in result["workers"].items()]
                    results.append(result)
                    print(f"  {result['frames_per_minute']:.0f} frames/min, busy "
                          + ", ".join(f"{w['utilisation']:.1%}" for w in result["workers"]),
                          file=sys.stderr, flush=True)
    finally:
        database.close()
    report = {"date": time.strftime("%Y-%m-%d"), "machine": machine(),
              "database": redact_url(dsn), "threads_per_worker": 1,
              "stage": {"frames": args.frames, "resolution": list(resolution),
                        "spp": args.spp, "triangles": 20_000,
                        "what": "blob turning (BVH refit every frame), three spheres, ground, "
                                "shadowed sun, lamp, dome, dollying camera"},
              "runs": results}
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(service_table(report))
    print(f"wrote {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
