"""The semantic AOV (docs/contract.md, "AOVs"): per pixel the index of the gprim's
UsdSemantics.LabelsAPI label, inherited down the hierarchy, −1 where none, with the index → label
table in the EXR header.

A stage seen from above whose labels are known: gprims with their own label, gprims that inherit
one from an ancestor (a PointInstancer's prototypes from the instancer), one with none; a second
taxonomy on one of them. The expected index of every pixel is computed here from the rendered
primId and the labels written here.
"""
from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from pxr import Gf, Usd, UsdGeom, UsdRender, UsdSemantics, Vt

import warpshade
from stages import mesh, new_stage, ortho_camera
from warpshade import cli
from warpshade.film import read_exr_channels, read_exr_header

W, H = 41, 31


def rect(stage, path, x0, x1, y0, y1, z=0.0):
    return mesh(stage, path, [(x0, y0, z), (x1, y0, z), (x1, y1, z), (x0, y1, z)], [4],
                [0, 1, 2, 3])


def label(prim, *labels, taxonomy="class"):
    UsdSemantics.LabelsAPI.Apply(prim, taxonomy).CreateLabelsAttr(Vt.TokenArray(list(labels)))


def labelled_stage():
    stage = new_stage()
    ortho_camera(stage)
    world = UsdGeom.Xform.Define(stage, "/World").GetPrim()
    label(world, "vehicle")
    car = UsdGeom.Xform.Define(stage, "/World/Car").GetPrim()
    label(car, "car")
    rect(stage, "/World/Car/Body", -1.9, -1.0, 0.2, 1.3)         # inherits "car"
    wheel = UsdGeom.Sphere.Define(stage, "/World/Car/Wheel")     # inherits "car"
    wheel.CreateRadiusAttr(0.3)
    wheel.AddTranslateOp().Set(Gf.Vec3d(-0.5, 0.8, 0.0))
    rect(stage, "/World/Bus", 0.0, 0.9, 0.2, 1.3)                 # inherits "vehicle"
    road = rect(stage, "/World/Road", -1.9, 1.9, -1.3, -0.5).GetPrim()
    label(road, "road", "asphalt-road")                           # its own; the first counts
    label(road, "asphalt", taxonomy="material")
    tree = UsdGeom.Cube.Define(stage, "/Tree")                    # no label anywhere
    tree.CreateSizeAttr(0.6)
    tree.AddTranslateOp().Set(Gf.Vec3d(1.5, 0.8, 0.0))
    # Crates: two instances of a cube prototype under an instancer labelled "crate".
    crates = UsdGeom.PointInstancer.Define(stage, "/Crates")
    label(crates.GetPrim(), "crate")
    UsdGeom.Cube.Define(stage, "/Crates/Protos/Box").CreateSizeAttr(0.25)
    crates.CreatePrototypesRel().SetTargets(["/Crates/Protos/Box"])
    crates.CreateProtoIndicesAttr([0, 0])
    crates.CreatePositionsAttr([Gf.Vec3f(-0.4, 0.0, 0.1), Gf.Vec3f(0.4, 0.0, 0.1)])
    return stage


EXPECTED = {"class": {"/World/Car/Body": "car", "/World/Car/Wheel": "car", "/World/Bus": "vehicle",
                      "/World/Road": "road", "/Crates/Protos/Box": "crate"},
            "material": {"/World/Road": "asphalt"}}


def render(stage, **settings):
    return warpshade.render_stage(stage, warpshade.RenderSettings(
        resolution=(W, H), camera="/Cam", aovs=("semantic", "primId"), **settings))


def expected_indices(result, taxonomy):
    labels = sorted(set(EXPECTED[taxonomy].values()))
    per_prim = [labels.index(EXPECTED[taxonomy][p]) if p in EXPECTED[taxonomy] else -1
                for p in result.scene.prim_paths] + [-1]
    prim = result.aovs["primId"].astype(int)
    return labels, np.asarray(per_prim, np.float32)[np.where(prim >= 0, prim, -1)]


@pytest.mark.parametrize("taxonomy", ["class", "material"])
def test_each_pixel_holds_its_gprims_inherited_label_index(taxonomy, caplog):
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        result = render(labelled_stage(), semantic_taxonomy=taxonomy)
    labels, expected = expected_indices(result, taxonomy)
    assert result.scene.semantics.labels == tuple(labels)
    np.testing.assert_array_equal(result.aovs["semantic"], expected)
    semantic = result.aovs["semantic"]
    assert semantic.dtype == np.float32
    # Every label is on the picture, and so are pixels without one (misses, the tree).
    assert set(np.unique(semantic)) == set(range(len(labels))) | {-1.0}
    assert (semantic[result.image[..., 3] == 0] == -1).all()
    if taxonomy == "class":
        assert "prims with several semantic labels give their first: " \
               "/World/Road (road, asphalt-road)" in caplog.text


def test_the_cli_writes_the_channel_and_the_label_table_in_the_header(tmp_path):
    stage_path = str(tmp_path / "labels.usda")
    stage = labelled_stage()  # held: the layer lives as long as its stage
    stage.GetRootLayer().Export(stage_path)
    out = str(tmp_path / "frame.exr")
    assert cli.main(["render", stage_path, "-o", out, "--res", f"{W}x{H}", "--camera", "/Cam",
                     "--aov", "semantic:half", "--semantic-taxonomy", "class", "-q"]) == 0
    header = read_exr_header(out)
    assert header["warpshade:semanticTaxonomy"] == "class"
    assert json.loads(header["warpshade:semanticLabels"]) == ["car", "crate", "road", "vehicle"]
    channel = read_exr_channels(out)["semantic"]
    assert channel.dtype == np.float32  # ids stay float32 even when half is asked
    direct = render(Usd.Stage.Open(stage_path))
    np.testing.assert_array_equal(channel, direct.aovs["semantic"])


def test_a_rendervar_named_semantic_adds_the_channel(tmp_path):
    stage = labelled_stage()
    settings = UsdRender.Settings.Define(stage, "/Render/Settings")
    settings.CreateResolutionAttr(Gf.Vec2i(W, H))
    settings.CreateCameraRel().SetTargets(["/Cam"])
    product = UsdRender.Product.Define(stage, "/Render/Product")
    product.CreateProductNameAttr(str(tmp_path / "product.exr"))
    var = UsdRender.Var.Define(stage, "/Render/Vars/semantic")
    var.CreateSourceNameAttr("semantic")
    var.CreateDataTypeAttr("float")
    product.CreateOrderedVarsRel().SetTargets([var.GetPath()])
    settings.CreateProductsRel().SetTargets([product.GetPath()])
    stage.SetMetadata("renderSettingsPrimPath", "/Render/Settings")
    stage_path = str(tmp_path / "labels.usda")
    stage.GetRootLayer().Export(stage_path)
    assert cli.main(["render", stage_path, "-q"]) == 0
    out = str(tmp_path / "product.exr")
    assert "semantic" in read_exr_channels(out)
    assert json.loads(read_exr_header(out)["warpshade:semanticLabels"]) == [
        "car", "crate", "road", "vehicle"]


def test_without_the_aov_no_labels_are_read_and_the_header_is_unchanged():
    result = warpshade.render_stage(labelled_stage(), warpshade.RenderSettings(
        resolution=(W, H), camera="/Cam", aovs=("primId",)))
    assert result.scene.semantics is None and "semantic" not in result.aovs


def test_a_bad_taxonomy_names_the_setting():
    with pytest.raises(warpshade.SettingsError, match="semantic_taxonomy"):
        warpshade.RenderSettings(semantic_taxonomy=" ")
