"""Reading real stages: the seconds `warpshade.usd.load_scene` takes on stages nobody here wrote
(many small meshes, many prims, large textures), for the working tree and, with `--baseline`,
another commit, alternated in one run (A B A B ..., medians): what a change to the reader
gained on this machine, apart from what the machine gives.

    python bench/reads.py [STAGE ...] [--runs 5] [--reads 5] [--baseline COMMIT] [--out FILE]

Each run is a process of its own that opens the stage once and reads it `--reads` times: the
first read (what `warpshade render` pays, its memory touched for the first time) and the
median of the others (warm) are reported, in wall seconds and in the process's CPU seconds
(which waiting for a core on a loaded machine does not count). The baseline commit is checked
out in a temporary git worktree (`commits.worktrees`) and run with the same Python. Every
read's scene is hashed (its arrays' bytes): a baseline whose scene differs is reported as
such. The default stages are the shared scenes' slowest reads ($WARPSHADE_SHARED_SCENES,
default ../shared/scenes).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from commits import worktrees  # noqa: E402  (bench/commits.py)

SCENES = Path(os.environ.get("WARPSHADE_SHARED_SCENES", ROOT.parent / "shared" / "scenes"))
STAGES = ["intent_vfx_teapots/scenes/teapotScene.usd",
          "intent_vfx_simple_asset/scenes/simpleAssetScene.usd",
          "chess_set/chess_set.usda",
          "standard_shader_ball/standard_shader_ball_scene.usda",
          "materials_variants_shoe/MaterialsVariantsShoe.usdc",
          "teapot_drawmodes/DrawModes.usd"]

# One run: open the stage, read it `reads` times, print the times and the scene's hash.
_RUN = """
import dataclasses, gc, hashlib, json, statistics, sys, time
import numpy as np
import warpshade
from warpshade import runtime
from warpshade.usd import load_scene, open_stage
path, reads = sys.argv[1], int(sys.argv[2])
gc.disable()  # as `warpshade render` reads
runtime.init()
stage = open_stage(path, None, [])
settings = warpshade.RenderSettings()
walls, cpus, digest = [], [], None
for _ in range(reads):
    wall, cpu = time.perf_counter(), time.process_time()
    scene = load_scene(stage, settings, log_warnings=False)
    walls.append(time.perf_counter() - wall)
    cpus.append(time.process_time() - cpu)
    if digest is None:
        h = hashlib.sha256()
        for part in (scene.triangles, scene.shapes, scene.textures):
            if part is None:
                continue
            for field in dataclasses.fields(part):
                value = getattr(part, field.name)
                if isinstance(value, np.ndarray):
                    h.update(field.name.encode())
                    h.update(np.ascontiguousarray(value).tobytes())
        digest = h.hexdigest()
print(json.dumps({"package": warpshade.__file__, "first_s": walls[0], "first_cpu_s": cpus[0],
                  "warm_s": statistics.median(walls[1:] or walls),
                  "warm_cpu_s": statistics.median(cpus[1:] or cpus), "scene": digest}))
"""


def run(src: str, stage: Path, reads: int, cwd: str) -> dict:
    """One run of `src`'s reader. `python -c` puts its working directory first on sys.path:
    it runs in `cwd`, a folder without a `warpshade` package, so that PYTHONPATH's is the one
    imported."""
    env = dict(os.environ, PYTHONPATH=src)
    done = subprocess.run([sys.executable, "-c", _RUN, str(stage), str(reads)], env=env,
                          cwd=cwd, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def measure(stages: list[Path], runs: int, reads: int, baseline: str | None) -> dict:
    with tempfile.TemporaryDirectory(prefix="warpshade-reads-") as tmp, \
            worktrees([baseline] if baseline else [], Path(tmp)) as trees:
        variants = {"working tree": str(ROOT), **{c: str(t) for c, t in trees.items()}}
        results = {}
        for stage in stages:
            got = {name: [] for name in variants}
            for _ in range(runs):
                for name, src in variants.items():
                    got[name].append(run(src, stage, reads, tmp))
            results[str(stage.relative_to(SCENES) if stage.is_relative_to(SCENES)
                         else stage)] = summary(got, baseline)
    return {"runs": runs, "reads": reads, "baseline": baseline, "stages": results}


def summary(got: dict, baseline: str | None) -> dict:
    out = {}
    for name, runs in got.items():
        out[name] = {key: statistics.median(r[key] for r in runs)
                     for key in ("first_s", "first_cpu_s", "warm_s", "warm_cpu_s")}
        out[name]["scenes"] = sorted({r["scene"] for r in runs})
        out[name]["package"] = runs[0]["package"]
    if baseline:
        new, old = out["working tree"], out[baseline]
        out["same_scene"] = new["scenes"] == old["scenes"]
        for key in ("first_s", "first_cpu_s", "warm_s", "warm_cpu_s"):
            out[f"{key}_ratio"] = new[key] / old[key]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stages", nargs="*", type=Path)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--reads", type=int, default=5)
    parser.add_argument("--baseline", metavar="COMMIT")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    stages = [p.resolve() for p in args.stages] or [SCENES / s for s in STAGES]
    missing = [str(p) for p in stages if not p.exists()]
    if missing:
        sys.exit(f"reads.py: no such stage: {', '.join(missing)}")
    text = json.dumps(measure(stages, args.runs, args.reads, args.baseline), indent=1)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
