"""Warp's kernel cache: a kernel's entry is named by its module's hash, so that hash must not
depend on what the process compiled before it. Otherwise `warpshade warmup` (which compiles
every variant in one process) fills the cache with entries that a render, in a fresh process,
never finds: it compiles again (warpshade/shapes/__init__.py says how the shapes' dispatch
once did this). Warp's precompiled header is kept there too (runtime.share_precompiled_header):
built by the first process that compiles, used by the later ones."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# Loads (compiling into the cache, or reading from it) the quick tile kernels of the feature
# sets named on its command line, in that order: analytic shapes only, diffuse, specular or
# jittered, so that each has the shapes' intersection and normal functions.
_LOAD = """
import sys
import warp as wp
from warpshade import render, runtime
from warpshade.accel import TraceFeatures

runtime.init()
for name in sys.argv[1:]:
    features = render.kernel_features(TraceFeatures(triangles=False, shapes=True, smooth=False),
                                      specular=name == "specular", textures=False,
                                      shadows=False, jitter=name == "jittered", physical=False)
    wp.load_module(render.render_kernel(features, "quick").module, device=runtime.DEVICE)
"""


def _load(cache: Path, *names: str) -> None:
    env = dict(os.environ, WARP_CACHE_PATH=str(cache))
    subprocess.run([sys.executable, "-c", _LOAD, *names], cwd=ROOT, env=env, check=True,
                   timeout=600)


def _entries(cache: Path) -> set[str]:
    return {entry.name for folder in cache.iterdir() if folder.is_dir()
            for entry in folder.iterdir()}


@pytest.fixture(scope="module")
def warmed(tmp_path_factory):
    """A kernel cache where one process compiled two kernels with shapes, the second after the
    first (as warmup does)."""
    cache = tmp_path_factory.mktemp("kernel-cache")
    _load(cache, "diffuse", "specular")
    return cache


def test_a_kernel_compiled_after_another_is_found_by_a_fresh_process(warmed):
    before = _entries(warmed)
    assert any("render_tile" in name for name in before)
    # A fresh process loading the second alone finds it: it compiles nothing, adds no entry.
    _load(warmed, "specular")
    assert _entries(warmed) == before


def test_the_precompiled_header_is_built_once_and_kept(warmed):
    headers = list(warmed.glob("*/wp_warpshade_pch_*/*.pch"))
    assert len(headers) == 1  # the quick tier's options
    built = headers[0].stat()
    # A later process compiling another kernel (in the same tier) uses it as it is.
    before = _entries(warmed)
    _load(warmed, "jittered")
    assert len(_entries(warmed) - before) == 1  # it did compile
    assert list(warmed.glob("*/wp_warpshade_pch_*/*.pch")) == headers
    kept = headers[0].stat()
    assert (kept.st_ino, kept.st_mtime_ns, kept.st_size) == (built.st_ino, built.st_mtime_ns,
                                                             built.st_size)


def test_clearing_warps_kernel_cache_clears_the_kept_header(warmed, tmp_path):
    cache = tmp_path / "cache"
    shutil.copytree(warmed, cache)
    assert list(cache.glob("*/wp_warpshade_pch_*/*.pch"))
    subprocess.run([sys.executable, "-c", "import warp as wp; wp.init(); wp.clear_kernel_cache()"],
                   env=dict(os.environ, WARP_CACHE_PATH=str(cache)), check=True, timeout=120,
                   capture_output=True)
    assert not list(cache.glob("*/wp_warpshade_pch_*"))
