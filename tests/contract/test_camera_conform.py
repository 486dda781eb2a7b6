"""The image is fitted to the camera by UsdRender's aspectRatioConformPolicy and
pixelAspectRatio (docs/contract.md, "Pixels and camera rays")."""
from __future__ import annotations

import numpy as np
import pytest
from pxr import Gf, UsdRender

import warpshade
from reference import render_reference
from stages import bind, new_stage, perspective_camera, phong_material, quad, sphere_light
from warpshade import usd
from warpshade.cli import main

W, H = 36, 20   # image aspect 1.8 with square pixels
H_AP, V_AP = 24.0, 18.0  # aperture aspect 4:3


def stage_with(policy=None, pixel_aspect=None):
    """A lit plane seen by a 24×18 mm camera, and a 36×20 render settings prim."""
    stage = new_stage()
    world_from_camera = np.eye(4)
    world_from_camera[:3, 3] = (0.3, -0.2, 4.0)
    perspective_camera(stage, world_from_camera=world_from_camera, focal=18.0,
                       aperture=(H_AP, V_AP))
    plane = quad(stage, "/Plane", half=20.0)
    bind(plane, phong_material(stage, "/Looks/Paper", diffuse=(0.6, 0.5, 0.4)))
    sphere_light(stage, "/Bulb", (1.0, 0.5, 1.5), intensity=2.0)
    settings = UsdRender.Settings.Define(stage, "/Render/Settings")
    settings.CreateResolutionAttr(Gf.Vec2i(W, H))
    settings.CreateCameraRel().SetTargets(["/Cam"])
    if policy is not None:
        settings.CreateAspectRatioConformPolicyAttr(policy)
    if pixel_aspect is not None:
        settings.CreatePixelAspectRatioAttr(pixel_aspect)
    return stage


# (policy, pixelAspectRatio) → the apertures worked out by hand from the UsdRender docs.
# Image aspect a = 36·par/20: 1.8 with square pixels, 0.9 with par 0.5; the aperture is 4:3.
CASES = [
    (None, None, (18.0 * 1.8, 18.0)),                     # expandAperture: wider image → widen
    ("expandAperture", 0.5, (24.0, 24.0 / 0.9)),          # narrower image → grow the height
    ("cropAperture", None, (24.0, 24.0 / 1.8)),           # wider image → crop the height
    ("cropAperture", 0.5, (18.0 * 0.9, 18.0)),            # narrower image → crop the width
    ("adjustApertureWidth", 0.5, (18.0 * 0.9, 18.0)),
    ("adjustApertureHeight", None, (24.0, 24.0 / 1.8)),
    ("adjustPixelAspectRatio", 2.0, (24.0, 18.0)),        # apertures as authored
]


@pytest.mark.parametrize("policy,pixel_aspect,apertures", CASES)
def test_apertures_follow_the_conform_policy(policy, pixel_aspect, apertures):
    stage = stage_with(policy, pixel_aspect)
    camera = usd.load_scene(stage, warpshade.RenderSettings()).camera
    np.testing.assert_allclose((camera.horizontal_aperture, camera.vertical_aperture), apertures,
                               rtol=1e-12)


@pytest.mark.parametrize("policy,pixel_aspect", [(p, a) for p, a, _ in CASES[:4]])
def test_conformed_renders_match_the_reference(policy, pixel_aspect):
    stage = stage_with(policy, pixel_aspect)
    image = warpshade.render_stage(stage).image.astype(np.float64)
    reference = render_reference(stage, W, H, "/Cam")
    assert image.shape == (H, W, 4)
    np.testing.assert_allclose(image, reference, atol=2e-5, rtol=2e-5)


def test_matching_aspects_leave_the_camera_alone():
    stage = stage_with()
    UsdRender.Settings(stage.GetPrimAtPath("/Render/Settings")).GetResolutionAttr().Set(
        Gf.Vec2i(32, 24))
    camera = usd.load_scene(stage, warpshade.RenderSettings()).camera
    assert (camera.horizontal_aperture, camera.vertical_aperture) == (H_AP, V_AP)


def test_the_resolution_flag_conforms_too():
    camera = usd.load_scene(stage_with(), warpshade.RenderSettings(resolution=(30, 30))).camera
    assert (camera.horizontal_aperture, camera.vertical_aperture) == (24.0, 24.0)


@pytest.mark.parametrize("attribute,value,expect", [
    ("pixelAspectRatio", 0.0, "pixelAspectRatio"),
    ("pixelAspectRatio", float("inf"), "pixelAspectRatio"),
    ("aspectRatioConformPolicy", "squash", "aspectRatioConformPolicy"),
])
def test_bad_conform_settings_are_named(tmp_path, capsys, attribute, value, expect):
    stage = stage_with()
    stage.GetPrimAtPath("/Render/Settings").GetAttribute(attribute).Set(value)
    path = tmp_path / "bad.usda"
    stage.GetRootLayer().Export(str(path))
    assert main(["render", str(path), "-o", str(tmp_path / "out.exr"), "-q"]) == 1
    err = capsys.readouterr().err
    assert expect in err and "/Render/Settings" in err
    assert not (tmp_path / "out.exr").exists()


def with_products(stage, tmp_path):
    """Two RenderProducts of the stage's settings: /Render/Plain inherits the settings'
    conform attributes, /Render/Own authors pixelAspectRatio 0.5 and cropAperture."""
    settings = UsdRender.Settings(stage.GetPrimAtPath("/Render/Settings"))
    plain = UsdRender.Product.Define(stage, "/Render/Plain")
    plain.CreateProductNameAttr(str(tmp_path / "plain.exr"))
    own = UsdRender.Product.Define(stage, "/Render/Own")
    own.CreateProductNameAttr(str(tmp_path / "own.exr"))
    own.CreatePixelAspectRatioAttr(0.5)
    own.CreateAspectRatioConformPolicyAttr("cropAperture")
    settings.CreateProductsRel().SetTargets(["/Render/Plain", "/Render/Own"])
    path = tmp_path / "products.usda"
    stage.GetRootLayer().Export(str(path))
    return path


def test_a_render_product_conforms_with_its_own_attributes(tmp_path):
    """UsdRender.Product is a SettingsBase: what it authors overrides the Settings' for its
    own output, and the other products keep the Settings'."""
    path = with_products(stage_with(), tmp_path)
    assert main(["render", str(path), "-q"]) == 0
    from warpshade.film import read_exr
    plain, own = (read_exr(str(tmp_path / name)).astype(np.float64)
                  for name in ("plain.exr", "own.exr"))
    stage = stage_with()
    np.testing.assert_array_equal(plain, warpshade.render_stage(stage).image)
    # cropAperture with pixel aspect 0.5: the apertures (18·0.9, 18), as in CASES.
    settings = warpshade.RenderSettings(pixel_aspect=0.5, conform_policy="cropAperture")
    np.testing.assert_array_equal(own, warpshade.render_stage(stage, settings).image)
    camera = usd.load_scene(stage, settings).camera
    assert (camera.horizontal_aperture, camera.vertical_aperture) == pytest.approx((16.2, 18.0))
    assert not np.allclose(plain, own)
    stage.GetPrimAtPath("/Render/Settings").GetAttribute("pixelAspectRatio").Set(0.5)
    stage.GetPrimAtPath("/Render/Settings").GetAttribute("aspectRatioConformPolicy").Set(
        "cropAperture")
    np.testing.assert_array_equal(own, warpshade.render_stage(stage).image)


def test_a_bad_product_conform_attribute_is_named(tmp_path, capsys):
    stage = stage_with()
    path = with_products(stage, tmp_path)
    stage.GetPrimAtPath("/Render/Own").GetAttribute("pixelAspectRatio").Set(-1.0)
    stage.GetRootLayer().Export(str(path))
    assert main(["render", str(path), "-q"]) == 1
    err = capsys.readouterr().err
    assert "/Render/Own" in err and "pixelAspectRatio" in err
    assert not (tmp_path / "plain.exr").exists() and not (tmp_path / "own.exr").exists()


@pytest.mark.parametrize("field,value", [("pixel_aspect", 0.0), ("pixel_aspect", float("nan")),
                                         ("conform_policy", "squash")])
def test_bad_conform_settings_in_the_api_are_named(field, value):
    with pytest.raises(warpshade.SettingsError, match=field):
        warpshade.RenderSettings(**{field: value})
