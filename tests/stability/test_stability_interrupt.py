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

ROOT = Path(__file__).resolve().parents[2]
SCENE = ROOT / "scenes" / "usd" / "showcase.usda"
PREVIOUS = b"the previous frame, which must survive"


COMMAND = [sys.executable, "-m", "warpshade.cli", "render", str(SCENE), "--res", "1600x900",
           "--spp", "16"]   # seconds of tracing on two cores


def ctrl_c_as_at_a_terminal():
    """The render's SIGINT as a terminal gives it (the default): a suite started in the
    background of a non-interactive shell (`cmd &`) hands its children SIGINT ignored, and
    Python then keeps ignoring it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class Render:
    """`warpshade render` with stderr on a pseudo-terminal, so that it draws its progress bar:
    the bar's first percentage says the render is tracing, whatever the machine's speed."""

    def __init__(self, out: Path):
        import pty

        self.controller, terminal = pty.openpty()
        self.proc = subprocess.Popen([*COMMAND, "-o", str(out)], stdout=subprocess.DEVNULL,
                                     stderr=terminal, preexec_fn=ctrl_c_as_at_a_terminal)
        os.close(terminal)
        self.text = ""

    def read(self) -> bool:
        """Read what the render wrote; False once its side of the terminal is closed."""
        import select

        if not select.select([self.controller], [], [], 0.1)[0]:
            return True
        try:
            chunk = os.read(self.controller, 65536)
        except OSError:  # EIO: the process ended and its output is drained
            return False
        self.text += chunk.decode(errors="replace")
        return bool(chunk)

    def wait_until_tracing(self, timeout: float = 120) -> None:
        deadline = time.monotonic() + timeout
        while "%" not in self.text:
            assert self.proc.poll() is None, self.text
            assert time.monotonic() < deadline, f"no progress in {timeout}s: {self.text}"
            self.read()

    def finish(self) -> tuple[int, str]:
        self.proc.wait(timeout=60)
        while self.read():
            pass
        os.close(self.controller)
        return self.proc.returncode, self.text


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_interrupted_render_leaves_the_destination_untouched(tmp_path, sig):
    out = tmp_path / "frame.exr"
    out.write_bytes(PREVIOUS)
    render = Render(out)
    render.wait_until_tracing()
    render.proc.send_signal(sig)
    code, err = render.finish()
    assert code == (130 if sig == signal.SIGINT else -signal.SIGKILL), err
    if sig == signal.SIGINT:
        assert "warpshade: interrupted" in err and "Traceback" not in err, err
    assert out.read_bytes() == PREVIOUS
    assert sorted(os.listdir(tmp_path)) == ["frame.exr"]  # nothing half-written beside it


@pytest.mark.parametrize("delay", [0.1, 0.25, 0.4, 0.6, 0.9])
def test_ctrl_c_while_the_command_starts_ends_with_one_line(tmp_path, delay):
    """Ctrl-C while USD and Warp load (the first second or so). USD's module loader
    turns an interrupt into a warning and loads on, so without care the render would finish
    and write its file as though nothing was pressed."""
    out = tmp_path / "frame.exr"
    started = time.monotonic()
    proc = subprocess.Popen([*COMMAND, "-o", str(out), "-q"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=ctrl_c_as_at_a_terminal)
    # Not before USD's library loads: until the command's first lines run (Python's own start-up,
    # some 0.05 s, longer on a busy machine) Ctrl-C ends it as any Python program.
    wait_until_mapped(proc, "libusd")
    time.sleep(max(0.0, delay - (time.monotonic() - started)))
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert (proc.returncode, err) == (130, "warpshade: interrupted\n")
    assert os.listdir(tmp_path) == []


def wait_until_mapped(proc, library: str, timeout: float = 60) -> None:
    """Wait until the process has loaded a shared library whose file name holds `library`."""
    deadline = time.monotonic() + timeout
    while True:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, f"{library} not loaded in {timeout}s"
        with open(f"/proc/{proc.pid}/maps") as maps:
            if library in maps.read():
                return
        time.sleep(0.005)


def test_cancel_stops_between_tiles():
    stage = usd.open_stage(str(SCENE))
    settings = warpshade.RenderSettings(resolution=(320, 240), tile_rows=1, threads=2)
    renderer = Renderer(usd.load_scene(stage, settings))
    cancel = threading.Event()
    width = settings.resolution[0]
    rows_done = []

    def progress(done, total):  # pixels traced
        rows_done.append(done // width)
        if done >= 10 * width:
            cancel.set()

    with pytest.raises(RenderCanceled):
        renderer.render(settings, progress=progress, cancel=cancel)
    assert 10 <= max(rows_done) < 40  # stopped within the tiles in flight
    # The renderer is still usable afterwards.
    image = renderer.render(settings)
    assert image.shape == (240, 320, 4) and np.isfinite(image).all()


def test_the_command_starts_without_usd_or_warp():
    """`import warpshade.cli` loads neither (the public names load on first use), so the
    command's own Ctrl-C handling is in place before they do; and they still load on use (the
    reader's modules load both)."""
    check = ("import sys, warpshade.cli; heavy = {'pxr', 'warp'} & set(sys.modules); "
             "assert not heavy, heavy; import warpshade; warpshade.usd.load_scene; "
             "assert {'pxr', 'warp'} <= set(sys.modules)")
    subprocess.run([sys.executable, "-c", check], check=True, timeout=120)


def test_ctrl_c_while_a_kernel_compiles_ends_at_once(tmp_path):
    """Ctrl-C while the frame's kernel compiles (a first render, Warp's kernel cache empty):
    the compile runs on the Warp thread, so the command ends at once with one line, the
    compile abandoned (its object file never reaches the cache), rather than seconds later
    once the compile is done."""
    cache, out = tmp_path / "cache", tmp_path / "frame.exr"
    proc = subprocess.Popen([*COMMAND, "-o", str(out), "-q"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "WARP_CACHE_PATH": str(cache)},
                            preexec_fn=ctrl_c_as_at_a_terminal)
    # Warp compiles a module in a build folder of its own beside the module's cache folder
    # (wp_<module>_<hash>_p<pid>_t<thread>); the tile kernel's module is render_tile's.
    deadline = time.monotonic() + 300
    while not list(cache.glob("*/wp_*render_tile*_p*")):
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() < deadline, "the tile kernel never started compiling"
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert (proc.returncode, err) == (130, "warpshade: interrupted\n")
    assert not out.exists()
    assert not list(cache.glob("*/wp_*render_tile*/*.o"))  # the compile did not finish
