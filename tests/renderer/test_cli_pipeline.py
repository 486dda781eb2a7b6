"""Pipeline flags: --variant, --session-layer, --camera by name, --list-cameras, --purposes."""
from __future__ import annotations

import numpy as np
import pytest

from warpshade.cli import main
from warpshade.film import read_exr

LAYER = '''#usda 1.0
def Xform "Asset" (
    variants = {
        string size = "small"
    }
    prepend variantSets = "size"
)
{
    variantSet "size" = {
        "small" {
            def Sphere "Ball" { double radius = 0.5 }
        }
        "large" {
            def Sphere "Ball" { double radius = 1.2 }
        }
    }
    def Sphere "Guide" (
    )
    {
        uniform token purpose = "guide"
        double radius = 0.2
        double3 xformOp:translate = (1.6, 0, 0)
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }
}
def Xform "Rig"
{
    def Camera "Main"
    {
        token projection = "orthographic"
        float horizontalAperture = 40
        float verticalAperture = 30
        double3 xformOp:translate = (0, 0, 10)
        uniform token[] xformOpOrder = ["xformOp:translate"]
    }
}
def Xform "Spare"
{
    def Camera "Main"
    {
    }
    def Camera "Side"
    {
    }
}
'''


@pytest.fixture
def layer(tmp_path):
    path = tmp_path / "asset.usda"
    path.write_text(LAYER.replace("{ double radius = 0.5 }", "{\n double radius = 0.5\n }")
                    .replace("{ double radius = 1.2 }", "{\n double radius = 1.2\n }"))
    return path


def coverage(tmp_path, layer, *flags):
    out = tmp_path / "o.exr"
    assert main(["render", str(layer), "-o", str(out), "--res", "40x30", "--camera",
                 "/Rig/Main", "-q", *flags]) == 0
    return read_exr(str(out))[..., 3]


def test_variant_selection_changes_the_render(tmp_path, layer):
    small = coverage(tmp_path, layer).sum()
    large = coverage(tmp_path, layer, "--variant", "/Asset:size=large").sum()
    # Disc areas in pixels (0.1 units a pixel): π·5² ≈ 79 and π·12² ≈ 452.
    assert abs(small - np.pi * 25) < 12 and abs(large - np.pi * 144) < 25


@pytest.mark.parametrize("flag,message", [
    ("/Nope:size=large", "no prim at /Nope"), ("/Asset:color=red", "no variant set 'color'"),
    ("/Asset:size=huge", "no variant 'huge' (it has large, small)"),
    ("Asset:size", "is not PRIM:SET=VALUE")])
def test_bad_variant_names_what_is_missing(tmp_path, layer, capsys, flag, message):
    assert main(["render", str(layer), "-o", str(tmp_path / "x.exr"), "--variant", flag]) == 1
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x.exr").exists()


def test_session_layer_overrides_the_stage(tmp_path, layer):
    session = tmp_path / "session.usda"
    session.write_text('#usda 1.0\nover "Asset"\n{\n    over "Ball"\n    {\n'
                       '        double radius = 1.2\n    }\n}\n')
    assert abs(coverage(tmp_path, layer, "--session-layer", str(session)).sum()
               - np.pi * 144) < 25
    assert main(["render", str(layer), "-o", str(tmp_path / "x.exr"), "--session-layer",
                 str(tmp_path / "missing.usda")]) == 1


def test_camera_by_name_and_list_cameras(tmp_path, layer, capsys):
    assert main(["render", str(layer), "--list-cameras"]) == 0
    assert capsys.readouterr().out.split() == ["/Rig/Main", "/Spare/Main", "/Spare/Side"]
    out = tmp_path / "side.exr"
    assert main(["render", str(layer), "-o", str(out), "--camera", "Side", "--res", "8x6",
                 "-q"]) == 0
    assert main(["render", str(layer), "-o", str(out), "--camera", "Main"]) == 1
    assert "2 cameras are named 'Main': /Rig/Main, /Spare/Main" in capsys.readouterr().err
    assert main(["render", str(layer), "-o", str(out), "--camera", "Top"]) == 1
    assert "no camera named 'Top'" in capsys.readouterr().err


def test_a_listing_whose_reader_went_away_ends_quietly(layer):
    """`warpshade render STAGE --list-cameras | head -0`: no traceback, no "internal error",
    the exit status of a shell tool killed by SIGPIPE."""
    import os
    import subprocess
    import sys

    read, write = os.pipe()
    os.close(read)  # the reader is gone before the first line is written
    try:
        proc = subprocess.run([sys.executable, "-c", "from warpshade.cli import run; run()",
                               "render", str(layer), "--list-cameras"], stdout=write,
                              stderr=subprocess.PIPE, text=True, timeout=120)
    finally:
        os.close(write)
    assert (proc.returncode, proc.stderr) == (141, "")


def test_purposes_flag(tmp_path, layer, capsys):
    x = (np.arange(40) + 0.5) * 0.1 - 2.0
    guide_cols = np.abs(x - 1.6) < 0.1
    assert coverage(tmp_path, layer)[:, guide_cols].sum() == 0
    assert coverage(tmp_path, layer, "--purposes", "default,guide")[:, guide_cols].sum() > 0
    assert main(["render", str(layer), "-o", str(tmp_path / "x.exr"), "--purposes",
                 "beauty"]) == 1
    assert "purposes: beauty" in capsys.readouterr().err


def test_render_settings_included_purposes_are_the_default(tmp_path):
    layer = tmp_path / "purposes.usda"
    layer.write_text('#usda 1.0\n(\n    renderSettingsPrimPath = "/Render"\n)\n'
                     'def Sphere "Guide"\n{\n    uniform token purpose = "guide"\n}\n'
                     'def Camera "Cam"\n{\n    double3 xformOp:translate = (0, 0, 8)\n'
                     '    uniform token[] xformOpOrder = ["xformOp:translate"]\n}\n'
                     'def RenderSettings "Render"\n{\n    rel camera = </Cam>\n'
                     '    uniform int2 resolution = (16, 12)\n'
                     '    uniform token[] includedPurposes = ["default", "guide"]\n}\n')
    out = tmp_path / "o.exr"
    assert main(["render", str(layer), "-o", str(out), "-q"]) == 0
    assert read_exr(str(out))[..., 3].sum() > 0          # the guide is drawn
    out.unlink()
    # The flag wins: without the guide purpose nothing is left to draw, an empty frame.
    assert main(["render", str(layer), "-o", str(out), "-q", "--purposes", "default"]) == 0
    assert not read_exr(str(out)).any()
