"""Interrupted renders never leave a truncated or partial EXR at the destination (SIGINT,
SIGKILL), and a canceled render stops between tiles."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import warpshade
from warpshade.render import RenderCanceled, Renderer
from warpshade import usd

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "scenes" / "usd" / "showcase.usda"
PREVIOUS = b"the previous frame, which must survive"


def start_long_render(out: Path):
    # Large enough to run for seconds on two cores.
    return subprocess.Popen([sys.executable, "-m", "warpshade.cli", "render", str(SCENE), "-o",
                             str(out), "--res", "1600x900", "--spp", "16", "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def wait_until_rendering(proc, seconds=1.5):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read().decode()
        time.sleep(0.05)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_interrupted_render_leaves_the_destination_untouched(tmp_path, sig):
    out = tmp_path / "frame.exr"
    out.write_bytes(PREVIOUS)
    proc = start_long_render(out)
    wait_until_rendering(proc)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == (130 if sig == signal.SIGINT else -signal.SIGKILL), err
    if sig == signal.SIGINT:
        assert b"interrupted" in err and b"Traceback" not in err
    assert out.read_bytes() == PREVIOUS
    assert sorted(os.listdir(tmp_path)) == ["frame.exr"]  # nothing half-written beside it


def test_cancel_stops_between_tiles():
    stage = usd.open_stage(str(SCENE))
    settings = warpshade.RenderSettings(resolution=(320, 240), tile_rows=1, threads=2)
    renderer = Renderer(usd.load_scene(stage, settings))
    cancel = threading.Event()
    rows_done = []

    def progress(done, total):
        rows_done.append(done)
        if done >= 10:
            cancel.set()

    with pytest.raises(RenderCanceled):
        renderer.render(settings, progress=progress, cancel=cancel)
    assert 10 <= max(rows_done) < 40  # stopped within the tiles in flight
    # The renderer is still usable afterwards.
    image = renderer.render(settings)
    assert image.shape == (240, 320, 4) and np.isfinite(image).all()
