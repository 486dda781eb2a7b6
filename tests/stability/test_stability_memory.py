"""Memory stays bounded on a 10 M-triangle stage (docs/stability.md, "Memory")."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))

TRIANGLES = 10_000_000
# Measured 3.0 GB peak here (about 275 MB per million triangles over a 250 MB base: the USD
# arrays, the float64 world-space pass, the float32 scene and the BVH). The bound leaves room
# for allocator differences, and fails if memory grew per pixel or per light, or doubled.
PEAK_RSS_BOUND_GIB = 4.5


@pytest.mark.slow
def test_ten_million_triangles_render_within_the_memory_bound(tmp_path):
    import scenes

    stage = scenes.write_stage(str(tmp_path / "dense.usdc"), TRIANGLES)
    out = tmp_path / "dense.exr"
    proc = subprocess.Popen([sys.executable, "-m", "warpshade.cli", "render", stage, "-o",
                             str(out), "--res", "160x90", "-q"], stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    err = proc.stderr.read().decode()
    proc.stderr.close()
    assert status == 0, err
    peak_gib = usage.ru_maxrss / 2**20
    assert peak_gib < PEAK_RSS_BOUND_GIB, f"peak RSS {peak_gib:.2f} GiB"
    assert out.exists()
