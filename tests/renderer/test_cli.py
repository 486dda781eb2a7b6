"""The command line as a user runs it: success, outputs, and one clear line for every failure."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from warpshade.cli import main
from warpshade.film import read_exr

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "scenes" / "usd" / "showcase.usda"
CORNELL = ROOT / "scenes" / "usd" / "cornell_box.usda"


def run_cli(*args, cwd=None):
    """Run the real console entry point in a subprocess (the way a user does)."""
    return subprocess.run([sys.executable, "-m", "warpshade.cli", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd, timeout=600)


def test_render_writes_rgba_float_exr_and_preview(tmp_path):
    out, preview = tmp_path / "demo.exr", tmp_path / "demo.png"
    proc = run_cli("render", CORNELL, "-o", out, "--res", "64x48", "--preview", preview)
    assert proc.returncode == 0, proc.stderr
    import OpenEXR
    with OpenEXR.File(str(out), separate_channels=True) as exr:
        channels = exr.channels()
        assert sorted(channels) == ["A", "B", "G", "R"]
        assert all(c.pixels.dtype == np.float32 for c in channels.values())
        assert channels["R"].pixels.shape == (48, 64)
    assert preview.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "Traceback" not in proc.stderr


def test_start_up_counts_this_program_where_a_shell_ran_others_first(tmp_path):
    # `bash -c 'a && warpshade render ...'` execs its last command in the shell's own process,
    # whose start the kernel keeps: the start-up must not take in `a` (here 6 s, most of it
    # asleep after a few clock ticks of work, as pip's are).
    import re
    import shlex

    first = f"{sys.executable} -c " + shlex.quote(
        "import time\nt = time.process_time()\nwhile time.process_time() - t < 0.1: pass\n"
        "time.sleep(6)")
    render = shlex.join([sys.executable, "-m", "warpshade.cli", "render", str(CORNELL), "-o",
                         str(tmp_path / "c.exr"), "--res", "32x32"])
    proc = subprocess.run(["bash", "-c", f"{first} && exec {render}"], capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    startup = float(re.search(r"start-up (\d+\.\d+)s", proc.stderr).group(1))
    assert startup < 6.0, proc.stderr


def test_resolution_and_camera_come_from_render_settings(tmp_path):
    out = tmp_path / "c.exr"
    assert main(["render", str(CORNELL), "-o", str(out), "-q"]) == 0
    image = read_exr(str(out))
    assert image.shape[:2] == (640, 640)  # cornell_box.usda's RenderSettings resolution


def test_flags_override_render_settings(tmp_path):
    out = tmp_path / "c.exr"
    assert main(["render", str(CORNELL), "-o", str(out), "-q", "--res", "30x20"]) == 0
    assert read_exr(str(out)).shape[:2] == (20, 30)


def test_same_command_gives_the_same_file(tmp_path):
    a, b = tmp_path / "a.exr", tmp_path / "b.exr"
    for path, threads in ((a, "1"), (b, "2")):
        assert main(["render", str(DEMO), "-o", str(path), "-q", "--res", "48x32", "--spp", "4",
                     "--threads", threads]) == 0
    assert a.read_bytes() == b.read_bytes()


def test_no_camera_frames_the_bounds_and_says_so(tmp_path, capsys):
    stage = tmp_path / "nocam.usda"
    stage.write_text('#usda 1.0\n(\n    upAxis = "Z"\n)\ndef Sphere "Ball"\n{\n    double radius = 2\n}\n')
    out = tmp_path / "o.exr"
    assert main(["render", str(stage), "-o", str(out), "--res", "32x32"]) == 0
    err = capsys.readouterr().err
    assert "no camera" in err and "-Y side" in err
    alpha = read_exr(str(out))[..., 3]
    assert alpha[16, 16] == 1.0 and alpha[0, 0] == 0.0  # centred, inside the frame


def bad(tmp_path, *args, expect):
    """Run the CLI on bad input; it must fail with one line naming `expect`, and no output."""
    out = tmp_path / "never.exr"
    proc = run_cli("render", *args, "-o", out) if "-o" not in args else run_cli("render", *args)
    assert proc.returncode != 0
    lines = [line for line in proc.stderr.splitlines() if line.startswith("warpshade")]
    assert "Traceback" not in proc.stderr
    assert any(expect in line for line in lines), proc.stderr
    assert not out.exists()
    return proc


def test_missing_file(tmp_path):
    bad(tmp_path, tmp_path / "nope.usda", expect="nope.usda: no such file")


def test_not_a_usd_file(tmp_path):
    junk = tmp_path / "junk.usda"
    junk.write_text("this is not usd\n")
    proc = bad(tmp_path, junk, expect="junk.usda: cannot be opened as USD")
    assert "pxrInternal" not in proc.stderr
    other = tmp_path / "picture.png"
    other.write_bytes(b"\x89PNG")
    bad(tmp_path, other, expect="not a USD file")


def test_no_geometry_writes_an_empty_frame_and_says_so(tmp_path, capsys):
    empty = tmp_path / "empty.usda"
    empty.write_text('#usda 1.0\ndef Xform "World" {}\n')
    out = tmp_path / "o.exr"
    assert main(["render", str(empty), "-o", str(out), "--res", "8x6"]) == 0
    assert "nothing to draw at time earliest: the frame is empty" in capsys.readouterr().err
    np.testing.assert_array_equal(read_exr(str(out)), np.zeros((6, 8, 4), np.float32))


@pytest.mark.parametrize("res", ["0x10", "10", "axb", "99999x10", "-5x5"])
def test_bad_resolution(tmp_path, res):
    bad(tmp_path, DEMO, "--res", res, expect="--res")


def test_unknown_camera_path(tmp_path):
    bad(tmp_path, DEMO, "--camera", "/World/NoSuchCamera", expect="/World/NoSuchCamera")
    bad(tmp_path, DEMO, "--camera", "/World/Ground", expect="not a Camera")


def test_bad_topology_is_skipped_naming_prim_and_attribute(tmp_path, capsys):
    broken = tmp_path / "broken.usda"
    broken.write_text('#usda 1.0\ndef Mesh "Tri" {\n point3f[] points = [(0,0,0), (1,0,0), (0,1,0)]\n'
                      ' int[] faceVertexCounts = [3]\n int[] faceVertexIndices = [0, 1, 7]\n}\n')
    out = tmp_path / "o.exr"
    assert main(["render", str(broken), "-o", str(out), "--res", "8x6"]) == 0
    err = capsys.readouterr().err
    assert ("gprims with inconsistent data are skipped: /Tri.faceVertexIndices (index 7 out of "
            "range (3 points))") in err
    assert read_exr(str(out))[..., 3].max() == 0.0


def test_bad_camera_attribute_names_it(tmp_path):
    stage = tmp_path / "cam.usda"
    stage.write_text('#usda 1.0\ndef Camera "Cam"\n{\n    float focalLength = 0\n}\n'
                     'def Sphere "Ball"\n{\n}\n')
    bad(tmp_path, stage, expect="/Cam.focalLength")


def test_output_folder_missing(tmp_path):
    bad(tmp_path, DEMO, "-o", tmp_path / "no" / "such" / "dir.exr", expect="does not exist")


def test_bad_spp_and_threads(tmp_path):
    bad(tmp_path, DEMO, "--spp", "0", expect="spp")
    bad(tmp_path, DEMO, "--threads", "0", expect="threads")


def test_existing_output_survives_a_failed_render(tmp_path):
    out = tmp_path / "keep.exr"
    out.write_bytes(b"previous frame")
    proc = run_cli("render", tmp_path / "missing.usda", "-o", out)
    assert proc.returncode != 0
    assert out.read_bytes() == b"previous frame"


def test_no_temporary_files_left_behind(tmp_path):
    out = tmp_path / "x.exr"
    assert main(["render", str(DEMO), "-o", str(out), "-q", "--res", "16x16"]) == 0
    assert sorted(os.listdir(tmp_path)) == ["x.exr"]


def test_framing_fits_the_box_tightly(tmp_path):
    # A wide, flat box with no camera: its silhouette spans the frame's width (within the 5%
    # margin and perspective), centred.
    stage = tmp_path / "wide.usda"
    stage.write_text('#usda 1.0\ndef Cube "Slab"\n{\n    double size = 1\n'
                     '    float3 xformOp:scale = (8, 0.5, 1)\n'
                     '    uniform token[] xformOpOrder = ["xformOp:scale"]\n}\n')
    out = tmp_path / "wide.exr"
    assert main(["render", str(stage), "-o", str(out), "--res", "200x100", "-q"]) == 0
    cols = np.nonzero(read_exr(str(out))[..., 3].max(axis=0))[0]
    assert cols.min() <= 12 and cols.max() >= 187          # nearly edge to edge
    assert abs((cols.min() + cols.max()) / 2 - 99.5) <= 1  # centred
