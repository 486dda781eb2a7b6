"""Compile tiers (warpshade/runtime.py TIERS, render.compile_tier): a frame's tile kernel
compiles quick or full by the frame's work alone, and both tiers give the same bytes."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import warpshade
from warpshade import render, runtime
from warpshade.accel import TraceFeatures
from warpshade.errors import WarpshadeError

SCENES = Path(__file__).resolve().parents[2] / "scenes" / "usd"


@pytest.mark.parametrize("name, settings", [
    ("cornell_box.usda", dict(spp=1)),
    ("showcase.usda", dict(spp=4, aovs=("depth", "normal", "albedo", "primId"))),
    ("showcase.usda", dict(spp=2, light_units="physical", light_samples=2, shadows=True)),
])
def test_both_tiers_render_the_same_bytes(monkeypatch, name, settings):
    tiers = []
    make = render.render_kernel
    monkeypatch.setattr(render, "render_kernel",
                        lambda features, tier: tiers.append(tier) or make(features, tier))
    results = {}
    for tier in runtime.TIERS:
        monkeypatch.setenv(render.TIER_ENV, tier)
        results[tier] = warpshade.render_file(str(SCENES / name), warpshade.RenderSettings(
            resolution=(64, 48), **settings))
    assert tiers == list(runtime.TIERS)
    quick, full = results["quick"], results["full"]
    assert quick.image.tobytes() == full.image.tobytes()
    assert quick.aovs.keys() == full.aovs.keys()
    for name in full.aovs:
        assert quick.aovs[name].tobytes() == full.aovs[name].tobytes(), name
    assert np.count_nonzero(full.image[..., 3]) > 0  # the frame shows something


def test_the_tier_follows_the_frames_work(monkeypatch):
    monkeypatch.delenv(render.TIER_ENV, raising=False)
    # The README's Cornell box: 640 × 640, 1 spp, one shadowed light, 23 primitives.
    cornell = render.frame_work(640 * 640, 1, 1, 23)
    assert cornell == pytest.approx(640 * 640 * 2 * np.log2(25))
    assert render.compile_tier(cornell) == "quick"
    # bench/'s stage: 1280 × 720, five shadowed lights, 1.3 M triangles.
    assert render.compile_tier(render.frame_work(1280 * 720, 1, 5, 1_300_000)) == "full"
    assert render.compile_tier(render.QUICK_WORK) == "quick"
    assert render.compile_tier(np.nextafter(render.QUICK_WORK, np.inf)) == "full"


def test_a_small_render_uses_the_quick_tier_a_forced_one_the_full(monkeypatch):
    tiers = []
    make = render.render_kernel
    monkeypatch.setattr(render, "render_kernel",
                        lambda features, tier: tiers.append(tier) or make(features, tier))
    monkeypatch.delenv(render.TIER_ENV, raising=False)
    small = warpshade.RenderSettings(resolution=(32, 24))
    warpshade.render_file(str(SCENES / "cornell_box.usda"), small)
    monkeypatch.setenv(render.TIER_ENV, "full")
    warpshade.render_file(str(SCENES / "cornell_box.usda"), small)
    assert tiers == ["quick", "full"]
    features = render.kernel_features(TraceFeatures(triangles=True, shapes=False, smooth=False),
                                      specular=False,
                                      textures=False, shadows=False, jitter=False,
                                      physical=False)
    for tier in runtime.TIERS:
        options = runtime.tier_options(tier)
        module_options = make(features, tier).module.options
        assert {key: module_options[key] for key in options} == options


def test_a_forced_tier_that_does_not_exist_is_refused_naming_the_variable(monkeypatch):
    monkeypatch.setenv(render.TIER_ENV, "fast")
    with pytest.raises(WarpshadeError, match=r"\$WARPSHADE_COMPILE_TIER: 'fast' is not one "
                                             r"of full, quick"):
        render.compile_tier(1.0)


def test_warmup_compiles_every_variant_in_each_tier_asked_for(monkeypatch):
    import warp as wp

    features = render.kernel_features(TraceFeatures(triangles=True, shapes=False, smooth=False),
                                      specular=False, textures=False, shadows=False,
                                      jitter=False, physical=False)
    monkeypatch.setattr(render, "all_features", lambda: [features])
    runtime.init()  # the fixed modules load before the spy
    loaded = []
    load = wp.load_module
    monkeypatch.setattr(wp, "load_module",
                        lambda module, device: loaded.append(module) or load(module,
                                                                             device=device))
    assert render.warmup(tiers=("quick",)) == 1
    assert loaded == [render.render_kernel(features, "quick").module]
    loaded.clear()
    # Every tier, and the camera packets' kernel of the full one (render.PACKET_TIERS); loaded
    # on a thread per core: in any order.
    assert render.warmup() == 3
    assert sorted(map(id, loaded)) == sorted(
        [id(render.render_kernel(features, tier).module) for tier in runtime.TIERS]
        + [id(render.packet_kernel("full").module)])


def test_warmup_writes_the_bytecode_python_was_told_not_to(tmp_path):
    import importlib.util
    import os
    import shutil
    import subprocess
    import sys

    package = Path(warpshade.__file__).parent
    copy = tmp_path / "warpshade"
    shutil.copytree(package, copy, ignore=shutil.ignore_patterns("__pycache__"))
    # The kernels are another test's: only the bytecode step runs here.
    script = ("from warpshade import cli, render\n"
              "render.warmup = lambda **tiers: 0\n"
              "raise SystemExit(cli.main(['warmup', '-q']))\n")
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1", PYTHONPATH=str(tmp_path))
    subprocess.run([sys.executable, "-c", script], env=env, check=True, cwd=tmp_path)
    sources = sorted(copy.rglob("*.py"))
    missing = [str(p.relative_to(copy)) for p in sources
               if not Path(importlib.util.cache_from_source(str(p))).is_file()]
    assert len(sources) > 50 and missing == []


def test_the_full_tier_takes_warps_configured_flags_and_every_tier_leaves_out_bfloat16(
        monkeypatch):
    import warp as wp

    monkeypatch.setattr(wp.config, "cpu_compiler_flags", "-march=native -mllvm=-foo=1")
    assert runtime.tier_options("full") == {
        "cpu_compiler_flags": "-march=native -mllvm=-foo=1 -DWP_NO_BFLOAT16="}
    monkeypatch.setattr(wp.config, "cpu_compiler_flags", "")  # Warp's generic CPU target
    assert runtime.tier_options("full") == {"cpu_compiler_flags": "-DWP_NO_BFLOAT16="}
    monkeypatch.setattr(wp.config, "cpu_compiler_flags", None)  # the host's, LLVM's thresholds
    assert runtime.tier_options("full") == {
        "cpu_compiler_flags": "-march=native -DWP_NO_BFLOAT16="}
    assert runtime.tier_options("quick") == {
        "cpu_compiler_flags": "-march=native -DWP_NO_BFLOAT16="}
