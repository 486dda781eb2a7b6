"""The benchmark's stage and its Mitsuba 3 peer: the `cards` stage is issue 15's description, and
the peer covers exactly the pixels warpshade covers (its shading model differs, its alpha must
not)."""
from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pxr import Usd, UsdGeom, UsdLux

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))

import scenes  # noqa: E402  (bench/scenes.py)

LIBLLVM = Path("/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1")  # scripts/bench.sh installs it


def test_the_cards_stage_is_the_issues_description(tmp_path):
    """Blob with vertex normals, ground, three double-sided cards, five shadowed lights (three
    sphere, two distant) and a dome at 1280×720; the six-light stage keeps its six, no cards."""
    path = scenes.write_stage(str(tmp_path / "cards.usdc"), 20_000, "cards")
    stage = Usd.Stage.Open(path)
    prims = list(stage.Traverse())
    lights = [p for p in prims if p.HasAPI(UsdLux.LightAPI) and not p.IsA(UsdLux.DomeLight)]
    assert sorted(p.GetTypeName() for p in lights) == ["DistantLight"] * 2 + ["SphereLight"] * 3
    assert all(UsdLux.ShadowAPI(p).GetShadowEnableAttr().Get() for p in lights)
    assert [p.GetName() for p in prims if p.IsA(UsdLux.DomeLight)] == ["Sky"]
    cards = [UsdGeom.Mesh(p) for p in prims if str(p.GetPath()).startswith("/World/Cards/")]
    assert len(cards) == 3 and all(c.GetDoubleSidedAttr().Get() for c in cards)
    blob = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Blob"))
    assert blob.GetNormalsInterpolation() == UsdGeom.Tokens.vertex
    assert stage.GetPrimAtPath("/Render/Settings").GetAttribute("resolution").Get() == (1280, 720)

    six = Usd.Stage.Open(scenes.write_stage(str(tmp_path / "six.usdc"), 20_000))
    assert len([p for p in six.Traverse() if p.HasAPI(UsdLux.ShadowAPI)]) == 6
    assert not six.GetPrimAtPath("/World/Cards")
    with pytest.raises(ValueError, match="'five'"):
        scenes.write_stage(str(tmp_path / "bad.usdc"), 100, "five")


@pytest.mark.skipif(importlib.util.find_spec("mitsuba") is None or not LIBLLVM.exists(),
                    reason="the bench extra (mitsuba) and Debian's libllvm19 (scripts/bench.sh)")
def test_the_mitsuba_peer_covers_warpshades_pixels(tmp_path):
    from warpshade.film import read_exr

    stage = scenes.write_stage(str(tmp_path / "cards.usdc"), 20_000, "cards")
    env = dict(os.environ, DRJIT_LIBLLVM_PATH=str(LIBLLVM))
    ours = subprocess.run([sys.executable, "-m", "warpshade.cli", "render", stage, "-o",
                           str(tmp_path / "ws.exr"), "-q"], capture_output=True, text=True)
    assert ours.returncode == 0, ours.stderr
    peer = subprocess.run([sys.executable, str(ROOT / "bench" / "peer_mitsuba.py"), stage, "-o",
                           str(tmp_path / "mi.exr")], capture_output=True, text=True, env=env)
    assert peer.returncode == 0, peer.stderr
    assert "1280x720" in peer.stderr and "primary 921600 rays" in peer.stderr
    a, b = read_exr(str(tmp_path / "ws.exr")), read_exr(str(tmp_path / "mi.exr"))
    covered = a[..., 3] > 0
    assert 0.5 < covered.mean() < 0.95  # sky at the top, geometry elsewhere
    np.testing.assert_array_equal(b[..., 3], a[..., 3])


def test_reads_bench_imports_each_checkout_and_hashes_one_scene(tmp_path):
    """bench/reads.py times each variant's own reader (the baseline's package, not the working
    tree's: `python -c` would put its working directory first) and every read of a stage gives
    one scene."""
    out = tmp_path / "reads.json"
    cornell = ROOT / "scenes" / "usd" / "cornell_box.usda"
    subprocess.run([sys.executable, str(ROOT / "bench" / "reads.py"), str(cornell), "--runs",
                    "2", "--reads", "2", "--baseline", "HEAD", "--out", str(out)], check=True,
                   capture_output=True, timeout=600, cwd=ROOT)
    result = json.loads(out.read_text())["stages"][str(cornell)]
    assert result["working tree"]["package"] == str(ROOT / "warpshade" / "__init__.py")
    assert result["HEAD"]["package"] != result["working tree"]["package"]
    assert "/warpshade-reads-" in result["HEAD"]["package"]  # its temporary worktree
    assert len(result["working tree"]["scenes"]) == 1
    # A clean checkout's HEAD reads what its working tree reads.
    assert result["HEAD"]["scenes"] == result["working tree"]["scenes"] and result["same_scene"]
