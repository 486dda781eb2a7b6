"""The whole `warpshade render` process at other commits against the working tree, and the
Embree + NumPy peer, alternated in one run (A B C A B C ..., medians): what a change gained on
this machine, apart from what the machine gives.

    python bench/commits.py COMMIT [COMMIT ...] [--stage build/blob.usdc] [--runs 5]

Each commit is checked out in a temporary git worktree and run with the same Python (the
worktree's `warpshade` package first on PYTHONPATH). Every variant renders once, not timed,
to fill Warp's kernel cache.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from performance import PYTHON, run_process  # noqa: E402
import scenes  # noqa: E402


@contextlib.contextmanager
def worktrees(commits: list[str], folder: Path):
    """Each of `commits` checked out in a git worktree of its own under `folder`, yielded as
    {commit: path}; every one made is removed after, also when a later checkout or the block
    fails. A commit git cannot check out ends the script with git's one line."""
    trees = {}
    try:
        for k, commit in enumerate(commits):
            tree = folder / f"commit-{k}"
            done = subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach",
                                   str(tree), commit], capture_output=True, text=True)
            if done.returncode != 0:
                why = (done.stderr.strip().splitlines() or ["git worktree add failed"])[-1]
                raise SystemExit(f"{Path(sys.argv[0]).name}: cannot check out {commit!r}: {why}")
            trees[commit] = tree
        yield trees
    finally:
        for tree in trees.values():
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)],
                           check=False)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("commits", nargs="+")
    parser.add_argument("--stage", type=Path, default=ROOT / "build" / "blob.usdc")
    parser.add_argument("--runs", type=int, default=5)
    args = parser.parse_args()
    stage = args.stage.resolve()
    if not stage.exists():
        stage.parent.mkdir(parents=True, exist_ok=True)
        scenes.write_stage(str(stage))
    with tempfile.TemporaryDirectory(prefix="warpshade-commits-") as tmp, \
            worktrees(args.commits, Path(tmp)) as trees:
        tmp = Path(tmp)
        variants = {"working tree": (str(ROOT), [PYTHON, "-m", "warpshade.cli", "render",
                                                 str(stage), "-o", str(tmp / "wt.exr")])}
        for k, (commit, tree) in enumerate(trees.items()):
            variants[commit] = (str(tree), [PYTHON, "-m", "warpshade.cli", "render", str(stage),
                                            "-o", str(tmp / f"commit-{k}.exr")])
        variants["peer"] = (str(ROOT), [PYTHON, str(ROOT / "bench" / "peer_embree.py"),
                                        str(stage), "-o", str(tmp / "peer.exr")])
        os.chdir(tmp)  # `python -m` puts the working directory first on sys.path
        times = {name: [] for name in variants}
        for round_ in range(args.runs + 1):
            for name, (src, argv) in variants.items():
                env = dict(os.environ, PYTHONPATH=src)
                wall, _ = run_process(argv, env=env)
                if round_:  # the first round warms the kernel cache
                    times[name].append(wall)
    medians = {name: statistics.median(t) for name, t in times.items()}
    print(json.dumps({"stage": str(stage), "runs": args.runs, "median_s": medians,
                      "ratio_to_peer": {n: medians[n] / medians["peer"] for n in medians},
                      "runs_s": times}, indent=1))


if __name__ == "__main__":
    main()
