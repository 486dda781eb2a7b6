"""What importing warpshade loads: a pipeline that imports it, or its public names, and never
renders loads neither USD nor Warp nor NumPy (they load when a stage is opened or rendered, and
still do); and what rendering loads: the readers and kernel functions of the features the stage
has, not those of the features it lacks."""
from __future__ import annotations

import ast
import subprocess
import sys

HEAVY = ("pxr", "warp", "numpy")
# The modules of features a stage of meshes lacks: analytic shapes (their Warp functions and
# bounds), Points and BasisCurves, tet meshes, skinning (and UsdSkel), Radiance pictures and
# the semantic AOV's labels (UsdSemantics).
FEATURE_MODULES = ("warpshade.shapes", "warpshade.usd.points", "warpshade.usd.curves",
                   "warpshade.usd.tet_meshes", "warpshade.usd.skinning", "pxr.UsdSkel",
                   "warpshade.usd.rgbe", "pxr.UsdSemantics")
# A lit quad seen by a camera; `{more}` adds prims.
STAGE = """#usda 1.0
def Camera "Cam"
{{
    double3 xformOp:translate = (0, 0, 5)
    uniform token[] xformOpOrder = ["xformOp:translate"]
}}
def Mesh "Quad"
{{
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 1, 2, 3]
    point3f[] points = [(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)]
}}
def DistantLight "Sun"
{{
}}
{more}
"""
# Renders the stage given on the command line, then prints the FEATURE_MODULES loaded.
RENDER = f"""
import sys
from warpshade.cli import main
assert main(["render", sys.argv[1], "-o", sys.argv[2], "--res", "16x12", "-q"]) == 0
print(sorted(set(sys.modules) & set({FEATURE_MODULES!r})))
"""

# Prints the heavy top-level packages loaded after each step, one line a step.
CHECK = f"""
import sys
HEAVY = {HEAVY!r}
def loaded():
    print(sorted({{name.partition(".")[0] for name in sys.modules}} & set(HEAVY)))
import warpshade
loaded()
from warpshade import (RenderResult, RenderSettings, SceneError, SettingsError, StageRenderer,
                       WarpshadeError, render_file, render_stage)
from warpshade import usd
RenderSettings(spp=4, resolution=(64, 48))
loaded()
usd.open_stage
loaded()
from warpshade.api import camera_matrices, exr_attributes
loaded()
"""


def test_importing_warpshade_and_its_public_names_loads_no_usd_warp_or_numpy():
    out = subprocess.run([sys.executable, "-c", CHECK], capture_output=True, text=True,
                         timeout=120, check=True).stdout.splitlines()
    assert out == ["[]",                  # import warpshade
                   "[]",                  # its public names, usd, a RenderSettings
                   "['pxr']",             # opening a stage loads USD alone
                   "['numpy', 'pxr', 'warp']"]  # the camera's matrices are Warp's


def feature_modules_loaded(tmp_path, more: str = "") -> list[str]:
    stage = tmp_path / "stage.usda"
    stage.write_text(STAGE.format(more=more))
    return ast.literal_eval(subprocess.run([sys.executable, "-c", RENDER, str(stage),
                                            str(tmp_path / "out.exr")], capture_output=True,
                                           text=True, timeout=600, check=True).stdout)


def test_rendering_meshes_loads_no_module_of_a_feature_the_stage_lacks(tmp_path):
    assert feature_modules_loaded(tmp_path) == []
    # A stage with a sphere and points loads their modules (the names above are modules that
    # load), the sphere's in its reader and its kernels.
    more = 'def Sphere "Ball"\n{\n}\ndef Points "Dots"\n{\n    point3f[] points = [(0, 0, 1)]\n}'
    assert feature_modules_loaded(tmp_path, more) == ["warpshade.shapes", "warpshade.usd.points"]
