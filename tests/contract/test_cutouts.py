"""Cut-outs (docs/contract.md, "Cut-outs"): where opacity (constant, primvar or a texture's
alpha) is below opacityThreshold the surface is not there, for camera and shadow rays alike —
each stage against the same stage with the cut-away part removed from the geometry."""
from __future__ import annotations

import logging

import numpy as np
from PIL import Image
from pxr import Sdf, UsdGeom, UsdShade

from stages import (bind, distant_light, mesh, new_stage, ortho_camera, preview_material, quad,
                    render)

RES = (40, 30)  # 0.1 world units a pixel: the cut at x = 0.05 runs through pixel centres' gaps


def floor_and_light(stage):
    """A floor at z = −1 behind the card, lit at a slant by a light that casts shadows (the
    card's shadow falls on the floor, shifted in x)."""
    ortho_camera(stage)
    bind(quad(stage, "/Floor", half=2.5, z=-1.0),
         preview_material(stage, "/FloorMaterial", diffuseColor=(0.8, 0.8, 0.8), roughness=1.0))
    distant_light(stage, "/Sun", (0.5, 0.0, 1.0), shadow=True)


def card(stage, x0=-1.05, x1=1.05):
    """The card: x in (x0, x1), y in (−1, 1), z = 0, st (0..1, 0..1) over x in (−1.05, 1.05)."""
    points = [(x0, -1, 0), (x1, -1, 0), (x1, 1, 0), (x0, 1, 0)]
    m = mesh(stage, "/Card", points, [4], [0, 1, 2, 3])
    s = [((x + 1.05) / 2.1) for x in (x0, x1, x1, x0)]
    UsdGeom.PrimvarsAPI(m).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                         UsdGeom.Tokens.vertex).Set(
        list(zip(s, [0, 0, 1, 1])))
    return m


def cutout_material(stage, opacity_from, threshold=0.5, tmp_path=None):
    material = preview_material(stage, "/CardMaterial", diffuseColor=(0.9, 0.2, 0.1),
                                roughness=1.0)
    shader = UsdShade.Shader(stage.GetPrimAtPath("/CardMaterial/Preview"))
    shader.CreateInput("opacityThreshold", Sdf.ValueTypeNames.Float).Set(threshold)
    opacity = shader.CreateInput("opacity", Sdf.ValueTypeNames.Float)
    if opacity_from == "texture":
        # Alpha 0 on the left half of the image, 1 on the right: bilinear alpha crosses 0.5
        # at s = 0.5 (x = 0).
        rgba = np.zeros((1, 2, 4), np.uint8)
        rgba[..., 3] = [[0, 255]]
        Image.fromarray(rgba).save(tmp_path / "alpha.png")
        reader = UsdShade.Shader.Define(stage, "/CardMaterial/St")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
        tex = UsdShade.Shader.Define(stage, "/CardMaterial/Alpha")
        tex.CreateIdAttr("UsdUVTexture")
        tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(str(tmp_path / "alpha.png"))
        tex.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set("clamp")
        tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
            reader.CreateOutput("result", Sdf.ValueTypeNames.Float2))
        opacity.ConnectToSource(tex.CreateOutput("a", Sdf.ValueTypeNames.Float))
    elif opacity_from == "primvar":
        reader = UsdShade.Shader.Define(stage, "/CardMaterial/Opacity")
        reader.CreateIdAttr("UsdPrimvarReader_float")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("alpha")
        opacity.ConnectToSource(reader.CreateOutput("result", Sdf.ValueTypeNames.Float))
    else:
        opacity.Set(float(opacity_from))
    return material


def test_a_texture_alpha_cut_out_equals_the_card_without_its_cut_part(tmp_path):
    stage = new_stage()
    floor_and_light(stage)
    bind(card(stage), cutout_material(stage, "texture", tmp_path=tmp_path))
    reference = new_stage()
    floor_and_light(reference)
    bind(card(reference, x0=0.0), preview_material(reference, "/CardMaterial",
                                                   diffuseColor=(0.9, 0.2, 0.1), roughness=1.0))
    image, expected = render(stage, RES), render(reference, RES)
    # Camera rays see the floor through the left half, and the shadow on the floor is the
    # right half's only; the columns either side of x = 0 are not on the cut.
    np.testing.assert_allclose(image, expected, atol=1e-6)
    whole = new_stage()
    floor_and_light(whole)
    bind(card(whole), preview_material(whole, "/CardMaterial", diffuseColor=(0.9, 0.2, 0.1),
                                       roughness=1.0))
    assert np.abs(render(whole, RES) - expected).max() > 0.1  # the cut is seen


def test_a_primvar_opacity_cut_out_is_per_face():
    def stage_with(cut):
        stage = new_stage()
        floor_and_light(stage)
        # Two faces: left (x < 0) and right; uniform alpha 0.2 and 0.9.
        points = [(-1.05, -1, 0), (0, -1, 0), (1.05, -1, 0), (1.05, 1, 0), (0, 1, 0),
                  (-1.05, 1, 0)]
        if cut:
            m = mesh(stage, "/Card", points, [4, 4], [0, 1, 4, 5, 1, 2, 3, 4])
            UsdGeom.PrimvarsAPI(m).CreatePrimvar("alpha", Sdf.ValueTypeNames.FloatArray,
                                                 UsdGeom.Tokens.uniform).Set([0.2, 0.9])
            bind(m, cutout_material(stage, "primvar"))
        else:
            m = mesh(stage, "/Card", points, [4], [1, 2, 3, 4])
            bind(m, preview_material(stage, "/CardMaterial", diffuseColor=(0.9, 0.2, 0.1),
                                     roughness=1.0))
        return stage
    np.testing.assert_allclose(render(stage_with(True), RES), render(stage_with(False), RES),
                               atol=1e-6)


def test_constant_opacity_below_the_threshold_removes_the_surface():
    stage = new_stage()
    floor_and_light(stage)
    bind(card(stage), cutout_material(stage, 0.3))
    reference = new_stage()
    floor_and_light(reference)
    np.testing.assert_allclose(render(stage, RES), render(reference, RES), atol=0)


def test_partial_opacity_without_a_threshold_is_opaque_with_one_warning(caplog):
    def stage_with(opacity, threshold):
        stage = new_stage()
        floor_and_light(stage)
        bind(card(stage), cutout_material(stage, opacity, threshold=threshold))
        return stage
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        image = render(stage_with(0.3, 0.0), RES)
    np.testing.assert_array_equal(image, render(stage_with(1.0, 0.0), RES))
    warned = [r.message for r in caplog.records if "opacityThreshold" in r.message]
    assert len(warned) == 1 and "/CardMaterial" in warned[0]
