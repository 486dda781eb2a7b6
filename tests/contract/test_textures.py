"""UsdUVTexture on diffuseColor: read with Pillow, decoded from sRGB, sampled bilinearly at the
hit's st in the kernel, with wrap modes, scale and bias (docs/contract.md, "Textures")."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image
from pxr import Gf, Sdf, UsdGeom, UsdShade

from stages import bind, distant_light, new_stage, ortho_camera, quad, render

W, H = 40, 30
TEXELS = np.array([[[255, 0, 0], [0, 255, 0]],      # top row: red, green
                   [[0, 0, 255], [255, 255, 255]]],  # bottom row: blue, white
                  np.uint8)


def srgb(c):
    c = c / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def textured_quad(tmp_path, st_scale=1.0, wrap="repeat", scale=None, bias=None, metallic=0.0,
                  color_space="auto"):
    path = tmp_path / "checker.png"
    Image.fromarray(TEXELS).save(path)
    stage = new_stage()
    ortho_camera(stage)
    q = quad(stage, "/Quad", half=1.5)  # fills x in (−1.5, 1.5), y in (−1.5, 1.5)
    st = UsdGeom.PrimvarsAPI(q).CreatePrimvar("st", Sdf.ValueTypeNames.TexCoord2fArray,
                                               UsdGeom.Tokens.vertex)
    st.Set([(0, 0), (st_scale, 0), (st_scale, st_scale), (0, st_scale)])
    material = UsdShade.Material.Define(stage, "/M")
    surface = UsdShade.Shader.Define(stage, "/M/Surface")
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
    surface.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(metallic)
    material.CreateSurfaceOutput().ConnectToSource(surface.ConnectableAPI(), "surface")
    reader = UsdShade.Shader.Define(stage, "/M/St")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    texture = UsdShade.Shader.Define(stage, "/M/Tex")
    texture.CreateIdAttr("UsdUVTexture")
    texture.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(str(path))
    texture.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(
        reader.ConnectableAPI(), "result")
    texture.CreateInput("wrapS", Sdf.ValueTypeNames.Token).Set(wrap)
    texture.CreateInput("wrapT", Sdf.ValueTypeNames.Token).Set(wrap)
    texture.CreateInput("sourceColorSpace", Sdf.ValueTypeNames.Token).Set(color_space)
    if scale is not None:
        texture.CreateInput("scale", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(*scale))
    if bias is not None:
        texture.CreateInput("bias", Sdf.ValueTypeNames.Float4).Set(Gf.Vec4f(*bias))
    rgb = texture.CreateOutput("rgb", Sdf.ValueTypeNames.Float3)
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(rgb)
    bind(q, material)
    distant_light(stage, "/Sun", (0, 0, 1))  # N·L = 1: diffuse = md
    return stage


def pixel_at(image, x, y):
    """The pixel whose centre is nearest world (x, y) (0.1 units a pixel), and the st of that
    centre on the quad (st_scale 1)."""
    row, col = int(round((1.5 - y) / 0.1 - 0.5)), int(round((x + 2.0) / 0.1 - 0.5))
    cx, cy = -2.0 + 0.1 * (col + 0.5), 1.5 - 0.1 * (row + 0.5)
    return image[row, col], ((cx + 1.5) / 3.0, (cy + 1.5) / 3.0)


def bilinear(texels, s, t, wrap="repeat"):
    """The test's own bilinear lookup: st (0, 0) at the bottom-left, texel centres at half
    integers, row 0 at the top."""
    h, w, _ = texels.shape
    x, y = s * w - 0.5, (1 - t) * h - 0.5
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    fx, fy = x - x0, y - y0

    def fetch(i, j):
        if wrap == "clamp":
            i, j = min(max(i, 0), w - 1), min(max(j, 0), h - 1)
        elif wrap == "black" and not (0 <= i < w and 0 <= j < h):
            return np.zeros(3)
        elif wrap == "mirror":
            i, j = (i % (2 * w)), (j % (2 * h))
            i, j = (2 * w - 1 - i if i >= w else i), (2 * h - 1 - j if j >= h else j)
        else:
            i, j = i % w, j % h
        return texels[j, i]
    top = (1 - fx) * fetch(x0, y0) + fx * fetch(x0 + 1, y0)
    bottom = (1 - fx) * fetch(x0, y0 + 1) + fx * fetch(x0 + 1, y0 + 1)
    return (1 - fy) * top + fy * bottom


def test_texels_land_where_st_puts_them(tmp_path):
    image = render(textured_quad(tmp_path), (W, H))
    # st = (0, 0) at the quad's bottom-left; texel row 0 is the image's top. Centres of the four
    # texels are at st (0.25, 0.75) red, (0.75, 0.75) green, (0.25, 0.25) blue, (0.75, 0.25)
    # white; metallic 0 so md = texture and specular 0.04 (roughness 1: mh = 0).
    linear = srgb(TEXELS.astype(float))
    for s, t in ((0.25, 0.75), (0.75, 0.75), (0.25, 0.25), (0.75, 0.25), (0.5, 0.5), (0.1, 0.9)):
        value, (ps, pt) = pixel_at(image, -1.5 + 3 * s, -1.5 + 3 * t)
        np.testing.assert_allclose(value[:3], bilinear(linear, ps, pt) + 0.04, atol=1e-5)
    # The texel centres themselves: red top-left, white bottom-right.
    np.testing.assert_allclose(bilinear(linear, 0.25, 0.75), [1, 0, 0])
    np.testing.assert_allclose(bilinear(linear, 0.75, 0.25), [1, 1, 1])


def test_bilinear_midpoint_and_raw_colour_space(tmp_path):
    image = render(textured_quad(tmp_path, color_space="raw"), (W, H))
    # Near st (0.5, 0.75), between red and green, with the raw (undecoded) values.
    value, (ps, pt) = pixel_at(image, 0.0, 0.75)
    np.testing.assert_allclose(value[:3], bilinear(TEXELS / 255.0, ps, pt) + 0.04, atol=1e-5)


@pytest.mark.parametrize("color_space, decoded", [("auto", False), ("sRGB", True),
                                                   ("raw", False)])
def test_grey_8bit_images_are_data_under_auto(tmp_path, color_space, decoded):
    """An 8-bit grey image (mode L: a roughness or opacity map) is read linear under "auto", as
    Hio reads it, and decoded from sRGB only when the texture says "sRGB"."""
    stage = textured_quad(tmp_path, color_space=color_space)
    grey = np.array([[64, 128], [192, 255]], np.uint8)
    Image.fromarray(grey, mode="L").save(tmp_path / "checker.png")  # the texture's file
    image = render(stage, (W, H))
    texels = np.repeat(grey[..., None], 3, axis=-1).astype(float)
    expected = srgb(texels) if decoded else texels / 255.0
    for s, t in ((0.25, 0.75), (0.5, 0.5), (0.7, 0.3)):
        value, (ps, pt) = pixel_at(image, -1.5 + 3 * s, -1.5 + 3 * t)
        np.testing.assert_allclose(value[:3], bilinear(expected, ps, pt) + 0.04, atol=1e-5,
                                   err_msg=f"{color_space} at st ({s}, {t})")


@pytest.mark.parametrize("wrap", ["repeat", "clamp", "black", "mirror"])
def test_wrap_modes(tmp_path, wrap):
    image = render(textured_quad(tmp_path, st_scale=2.0, wrap=wrap), (W, H))
    linear = srgb(TEXELS.astype(float))
    # st runs 0 … 2 over the quad here; sample inside and outside [0, 1]².
    for s, t in ((1.25, 1.75), (0.25, 0.75), (1.9, 0.3), (1.02, 1.02)):
        value, (ps, pt) = pixel_at(image, -1.5 + 1.5 * s, -1.5 + 1.5 * t)
        np.testing.assert_allclose(value[:3] - 0.04, bilinear(linear, 2 * ps, 2 * pt, wrap),
                                   atol=1e-5, err_msg=f"{wrap} at st ({s}, {t})")


def test_scale_bias_and_metallic(tmp_path):
    image = render(textured_quad(tmp_path, scale=(0.5, 0.5, 0.5, 1), bias=(0.1, 0.2, 0.3, 0),
                                 metallic=0.5), (W, H))
    value, (ps, pt) = pixel_at(image, 0.75 * 3 - 1.5, 0.25 * 3 - 1.5)
    texture = 0.5 * bilinear(srgb(TEXELS.astype(float)), ps, pt) + np.array([0.1, 0.2, 0.3])
    # md = texture · (1 − metallic); ms = 0.04·0.5 + texture·0.5 (diffuseColor is the texture
    # there); roughness 1 → mh = 0 → specular = ms.
    np.testing.assert_allclose(value[:3], texture * 0.5 + (0.02 + texture * 0.5), atol=1e-5)


def test_missing_texture_file_falls_back_with_a_warning(tmp_path, caplog):
    import logging
    stage = textured_quad(tmp_path)
    (tmp_path / "checker.png").unlink()
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        image = render(stage, (W, H))
    assert any("cannot be found" in r.message and "/M" in r.message for r in caplog.records)
    np.testing.assert_allclose(image[15, 20, :3], 0.18 + 0.04, rtol=1e-5)  # the default grey

