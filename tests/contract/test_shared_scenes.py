"""Every root layer of the public scenes in ../shared/scenes renders to an EXR (an empty one, A = 0,
for the stages with nothing to draw), warning in one line about what it does not model: never a
traceback, never a hang, never a partial file."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from warpshade.film import read_exr

ROOT = Path(__file__).resolve().parents[2]
SCENES = Path(os.environ.get("WARPSHADE_SHARED_SCENES", ROOT.parent / "shared" / "scenes"))
TIMEOUT_S = 300


def roots():
    manifest = SCENES / "manifest.json"
    if not manifest.exists():
        return []
    return [f"{entry['name']}/{root}" for entry in json.loads(manifest.read_text())
            for root in entry["roots"]]


# Roots with nothing to draw (only lights, a camera, value clips): an empty frame, A = 0.
EMPTY = {
    "intent_vfx_teapots/scenes/teapotScene_camera.usd",
    "luxtest_usdlux/usd/dome.usda",
    "luxtest_usdlux/usd/visibleRect.usda",
}
# Roots whose gprims are all smaller than a pixel at 64x48 (1000 unit spheres and cubes, 494
# teapots, framed from 840 units): every camera ray misses; at 640x480 about 1500 pixels hit.
SUBPIXEL = {
    "intent_vfx_simple_asset/scenes/simpleAssetScene.usd",
    "intent_vfx_teapots/scenes/teapotScene_layout.usd",
}
# Roots whose frame comes with a warning that must be there (a fallback the user must know of).
EXPECTED_WARNINGS = {
    "luxtest_usdlux/usd/iesTest.usda": "/Render/Settings.camera names /cameras/camera1, no prim",
}


def test_the_shared_scenes_are_there():
    if not SCENES.exists() and not os.environ.get("CI"):
        pytest.skip(f"{SCENES} not present (set WARPSHADE_SHARED_SCENES)")
    assert len(roots()) >= 50, f"expected the shared scene manifest at {SCENES}"


@pytest.mark.slow
@pytest.mark.parametrize("root", roots())
def test_shared_root_renders(root, tmp_path):
    out = tmp_path / "frame.exr"
    proc = subprocess.run(
        [sys.executable, "-m", "warpshade.cli", "render", str(SCENES / root), "-o", str(out),
         "--res", "64x48", "-q"], capture_output=True, text=True, timeout=TIMEOUT_S)
    assert "Traceback" not in proc.stderr
    assert "Warning: in" not in proc.stderr  # USD's diagnostics come as our one-liners
    assert proc.returncode == 0, proc.stderr
    warnings = [line for line in proc.stderr.splitlines()
                if line.startswith("warpshade: warning:")]
    image = read_exr(str(out))
    assert image.shape == (48, 64, 4)
    assert np.isfinite(image).all()
    assert set(np.unique(image[..., 3])) <= {0.0, 1.0}
    assert os.listdir(tmp_path) == ["frame.exr"]
    if root in EMPTY:
        np.testing.assert_array_equal(image, np.zeros((48, 64, 4), np.float32))
        assert any("nothing to draw" in line for line in warnings), proc.stderr
    else:
        assert image[..., 3].any() != (root in SUBPIXEL), "no geometry was hit"
        assert not any("nothing to draw" in line for line in warnings), proc.stderr
    if root in EXPECTED_WARNINGS:
        assert any(EXPECTED_WARNINGS[root] in line for line in warnings), proc.stderr
