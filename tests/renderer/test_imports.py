"""What importing warpshade loads: a pipeline that imports it, or its public names, and never
renders loads neither USD nor Warp nor NumPy (they load when a stage is opened or rendered, and
still do)."""
from __future__ import annotations

import subprocess
import sys

HEAVY = ("pxr", "warp", "numpy")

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
