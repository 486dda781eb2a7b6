"""Acceptance: scenes the renderer has never seen (random, seeded, from docs/contract.md) are
rendered by the real CLI and compared per pixel with the independent float64 reference.

Tolerance (from the renderer issue): at most 0.5% of pixels (1% with shadows) may differ by more
than 2e-3 + 2e-3·|reference| in any channel, and A must match.
"""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from reference import render_reference
from scenegen import random_scene
from warpshade.film import read_exr

ABS_TOL = REL_TOL = 2e-3
WIDTH, HEIGHT = 64, 48


def compare(image, reference):
    limit = ABS_TOL + REL_TOL * np.abs(reference[..., :3])
    off = np.any(np.abs(image[..., :3] - reference[..., :3]) > limit, axis=-1)
    alpha_mismatch = image[..., 3] != reference[..., 3]
    return off.mean(), alpha_mismatch.mean()


@pytest.mark.parametrize("shadows", [False, True], ids=["no-shadows", "shadows"])
@pytest.mark.parametrize("seed", range(8))
def test_unseen_scene_matches_the_float64_reference(seed, shadows, tmp_path):
    stage = random_scene(seed, str(tmp_path / f"scene{seed}.usda"), shadows=shadows,
                         width=WIDTH, height=HEIGHT)
    out = tmp_path / "out.exr"
    proc = subprocess.run([sys.executable, "-m", "warpshade.cli", "render", stage, "-o",
                           str(out), "--spp", "1", "--camera", "/Camera", "--res",
                           f"{WIDTH}x{HEIGHT}", "-q"], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    image = read_exr(str(out)).astype(np.float64)
    reference = render_reference(stage, WIDTH, HEIGHT, "/Camera")
    assert reference[..., 3].mean() > 0.3, "the scene should cover the view"
    off, alpha_off = compare(image, reference)
    allowed = 0.01 if shadows else 0.005
    assert alpha_off == 0.0, f"A differs on {alpha_off:.2%} of pixels"
    assert off <= allowed, f"{off:.2%} of pixels off (allowed {allowed:.1%})"
