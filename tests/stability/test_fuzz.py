"""Fuzzing: USD text layers mutated from our demo scenes and the public test scenes must give an
image or a clear WarpshadeError — never another exception, a hang, NaN, or a file at the output
path after a failure. `WARPSHADE_FUZZ_EXAMPLES` sets the number of cases (CI runs 150; the
figure in docs/stability.md comes from a longer run)."""
from __future__ import annotations

import math
import os
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import warpshade
from warpshade.film import read_exr

ROOT = Path(__file__).resolve().parents[2]
SHARED = Path(os.environ.get("WARPSHADE_SHARED_SCENES", ROOT.parent / "shared" / "scenes"))
SEEDS = sorted((ROOT / "scenes" / "usd").glob("*.usda")) + [
    p for p in (SHARED / "usdgeom_schema_tests/schemaTests/usdGeom/primitives/all_primitives.usda",
                SHARED / "usdgeom_schema_tests/schemaTests/usdGeom/meshes/5_face/5_face.usda",
                SHARED / "cornell_box/usdpreviewsurface/cornell-box.usda",
                SHARED / "openusd_preview_surface_lights/nativeDefault.usda")
    if p.exists()]
EXAMPLES = int(os.environ.get("WARPSHADE_FUZZ_EXAMPLES", "150"))
NUMBER = re.compile(r"(?<![\w.])-?\d+(\.\d+)?(e-?\d+)?(?![\w.])")
EXTREMES = ["nan", "inf", "-inf", "0", "-0", "-1", "1e38", "-1e38", "1e-38", "99999999",
            "2147483647", "-2147483648", "3.5e38"]
TOKENS = {"Mesh": ["Sphere", "Cube", "Camera", "Xform", "Cylinder", "PointInstancer", "Bogus"],
          "rightHanded": ["leftHanded", "sideways"], "vertex": ["faceVarying", "uniform",
                                                                "constant", "bogus"],
          "SphereLight": ["DistantLight", "DomeLight", "RectLight"], "invisible": ["inherited"],
          "catmullClark": ["none", "loop", "bilinear"], "UsdPreviewSurface": ["WarpshadePhong",
                                                                              "ND_foo"]}
TEXTS = {p: p.read_text() for p in SEEDS}


@st.composite
def mutated_layer(draw):
    path = draw(st.sampled_from(SEEDS))
    lines = TEXTS[path].splitlines()
    for _ in range(draw(st.integers(1, 4))):
        k = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(["number", "number", "token", "delete", "duplicate", "swap",
                                   "truncate", "garble"]))
        if op == "number":
            matches = list(NUMBER.finditer(lines[k]))
            if matches:
                m = draw(st.sampled_from(matches))
                lines[k] = lines[k][:m.start()] + draw(st.sampled_from(EXTREMES)) + lines[k][m.end():]
        elif op == "token":
            for word, others in TOKENS.items():
                if word in lines[k]:
                    lines[k] = lines[k].replace(word, draw(st.sampled_from(others)), 1)
                    break
        elif op == "delete":
            del lines[k]
        elif op == "duplicate":
            lines.insert(k, lines[k])
        elif op == "swap":
            j = draw(st.integers(0, len(lines) - 1))
            lines[k], lines[j] = lines[j], lines[k]
        elif op == "truncate":
            lines = lines[:max(k, 1)]
        else:
            pos = draw(st.integers(0, max(len(lines[k]) - 1, 0)))
            lines[k] = lines[k][:pos] + draw(st.sampled_from(list("{}()[]\"=@<>,;#\\"))) \
                + lines[k][pos + 1:]
        if not lines:
            lines = ["#usda 1.0"]
    return path.name, "\n".join(lines) + "\n"


@settings(max_examples=EXAMPLES, deadline=30_000, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(case=mutated_layer())
def test_mutated_layers_render_or_fail_cleanly(case, tmp_path_factory):
    name, text = case
    folder = tmp_path_factory.mktemp("fuzz")
    layer = folder / name
    layer.write_text(text)
    out = folder / "out.exr"
    settings_ = warpshade.RenderSettings(resolution=(16, 12), threads=1)
    try:
        result = warpshade.render_file(str(layer), settings_, exr_path=str(out))
    except warpshade.WarpshadeError as error:
        message = str(error)
        event(f"error: {type(error).__name__}")
        assert message and "\n" not in message.strip()
        assert not out.exists()
        return
    event("rendered")
    assert not np.isnan(result.image).any()
    np.testing.assert_array_equal(read_exr(str(out)), result.image)
    assert math.isfinite(float(result.image[..., 3].sum()))


def test_fuzz_has_seeds():
    assert len(SEEDS) >= 3
    pytest.importorskip("hypothesis")
