"""Every root layer of the public scenes in ../shared/scenes renders to an EXR, or fails with one
line that names what is unsupported: never a traceback, never a hang, never a partial file."""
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


# Roots that cannot render in this model, and the reason their one-line error must give.
EXPECTED_ERRORS = {
    "intent_vfx_teapots/scenes/teapotScene_camera.usd": "no renderable geometry",
    "luxtest_usdlux/usd/dome.usda": "no renderable geometry",
    "luxtest_usdlux/usd/visibleRect.usda": "no renderable geometry",
    "luxtest_usdlux/usd/iesTest.usda": "/Render/Settings.camera: no prim at /cameras/camera1",
}


def test_the_shared_scenes_are_there():
    if not SCENES.exists() and not os.environ.get("CI"):
        pytest.skip(f"{SCENES} not present (set WARPSHADE_SHARED_SCENES)")
    assert len(roots()) >= 50, f"expected the shared scene manifest at {SCENES}"


@pytest.mark.slow
@pytest.mark.parametrize("root", roots())
def test_shared_root_renders_or_fails_cleanly(root, tmp_path):
    out = tmp_path / "frame.exr"
    proc = subprocess.run(
        [sys.executable, "-m", "warpshade.cli", "render", str(SCENES / root), "-o", str(out),
         "--res", "64x48", "-q"], capture_output=True, text=True, timeout=TIMEOUT_S)
    assert "Traceback" not in proc.stderr
    ours = [line for line in proc.stderr.splitlines() if line.startswith("warpshade:")]
    if root in EXPECTED_ERRORS:
        assert proc.returncode == 1
        errors = [line for line in ours if line.startswith("warpshade: error:")]
        assert len(errors) == 1 and EXPECTED_ERRORS[root] in errors[0], proc.stderr
        assert not out.exists()
    else:
        assert proc.returncode == 0, proc.stderr
        image = read_exr(str(out))
        assert image.shape == (48, 64, 4)
        assert np.isfinite(image).all()
        assert set(np.unique(image[..., 3])) <= {0.0, 1.0}
        assert os.listdir(tmp_path) == ["frame.exr"]
