"""Textures as real files use them (docs/contract.md, "Textures"), each against an equivalent
stage of features already verified: a .usdz against its files unpacked, UsdTransform2d
against pre-transformed st, UDIM tiles against one atlas with st remapped, a file connected
to the Material's interface against the same file on the texture, primvar readers against
displayColor and constants, textures on roughness, metallic and specularColor against the
constants they encode."""
from __future__ import annotations

import math

import numpy as np
from PIL import Image
from pxr import Gf, Sdf, Usd, UsdGeom, UsdShade, UsdUtils

from stages import bind, distant_light, new_stage, ortho_camera, preview_material, quad, render

RES = (40, 30)
# A 4 × 2 image with distinct texels (row 0 at the top).
TEXELS = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0]],
                   [[0, 255, 255], [255, 0, 255], [128, 128, 128], [255, 255, 255]]], np.uint8)
ST = [(0, 0), (1, 0), (1, 1), (0, 1)]


def save(texels, path):
    Image.fromarray(np.asarray(texels, np.uint8)).save(path)
    return path


def lit_quad(stage, st=ST, st_name="st"):
    """The ortho camera's view filled by a quad (x, y in (−1.5, 1.5)) with st per corner, lit
    head-on (N·L = 1) by a light casting shadows."""
    ortho_camera(stage)
    q = quad(stage, "/Quad", half=1.5)
    UsdGeom.PrimvarsAPI(q).CreatePrimvar(st_name, Sdf.ValueTypeNames.TexCoord2fArray,
                                         UsdGeom.Tokens.vertex).Set(st)
    distant_light(stage, "/Sun", (0, 0, 1), shadow=True)
    return q


def surface(stage, path="/M", **inputs):
    material = preview_material(stage, path, **inputs)
    return material, UsdShade.Shader(stage.GetPrimAtPath(path + "/Preview"))


def texture(stage, path, file, st_source=None, output="rgb", output_type=None, **inputs):
    """A UsdUVTexture reading `file` at the st of a primvar reader (or `st_source`)."""
    tex = UsdShade.Shader.Define(stage, path)
    tex.CreateIdAttr("UsdUVTexture")
    if file is not None:
        tex.CreateInput("file", Sdf.ValueTypeNames.Asset).Set(file)
    if st_source is None:
        reader = UsdShade.Shader.Define(stage, path + "St")
        reader.CreateIdAttr("UsdPrimvarReader_float2")
        reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
        st_source = reader.CreateOutput("result", Sdf.ValueTypeNames.Float2)
    tex.CreateInput("st", Sdf.ValueTypeNames.Float2).ConnectToSource(st_source)
    for name, (kind, value) in inputs.items():
        tex.CreateInput(name, kind).Set(value)
    return tex, tex.CreateOutput(output, output_type or Sdf.ValueTypeNames.Float3)


def diffuse_textured(stage, file, st_source=None, **inputs):
    material, shader = surface(stage, roughness=1.0)
    _, rgb = texture(stage, "/M/Tex", file, st_source, **inputs)
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(rgb)
    return material


def test_usdz_textures_equal_the_same_files_unpacked(tmp_path):
    unpacked = tmp_path / "asset"
    unpacked.mkdir()
    save(TEXELS, unpacked / "checker.png")
    stage = Usd.Stage.CreateNew(str(unpacked / "asset.usda"))
    bind(lit_quad(stage), diffuse_textured(stage, "checker.png"))
    stage.GetRootLayer().Save()
    package = tmp_path / "asset.usdz"
    assert UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(unpacked / "asset.usda")),
                                         str(package))
    (unpacked / "checker.png").unlink()  # only the package holds the texture now
    files = render(Usd.Stage.Open(str(unpacked / "asset.usda")), RES)
    save(TEXELS, unpacked / "checker.png")
    expected = render(Usd.Stage.Open(str(unpacked / "asset.usda")), RES)
    packaged = render(Usd.Stage.Open(str(package)), RES)
    np.testing.assert_array_equal(packaged, expected)
    assert not np.array_equal(files, expected)  # without the file: the fallback grey


def test_transform_2d_equals_pre_transformed_st(tmp_path):
    file = str(save(TEXELS, tmp_path / "checker.png"))
    scale, angle, translation = (1.7, 0.6), 35.0, (0.3, -0.2)
    stage = new_stage()
    q = lit_quad(stage)
    reader = UsdShade.Shader.Define(stage, "/M/St")
    reader.CreateIdAttr("UsdPrimvarReader_float2")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("st")
    transform = UsdShade.Shader.Define(stage, "/M/Transform")
    transform.CreateIdAttr("UsdTransform2d")
    transform.CreateInput("in", Sdf.ValueTypeNames.Float2).ConnectToSource(
        reader.CreateOutput("result", Sdf.ValueTypeNames.Float2))
    transform.CreateInput("scale", Sdf.ValueTypeNames.Float2).Set(Gf.Vec2f(*scale))
    transform.CreateInput("rotation", Sdf.ValueTypeNames.Float).Set(angle)
    transform.CreateInput("translation", Sdf.ValueTypeNames.Float2).Set(Gf.Vec2f(*translation))
    bind(q, diffuse_textured(stage, file, transform.CreateOutput(
        "result", Sdf.ValueTypeNames.Float2)))
    # The same st, scaled, then rotated counter-clockwise, then translated, on the host.
    c, s = math.cos(math.radians(angle)), math.sin(math.radians(angle))
    moved = [(c * scale[0] * u - s * scale[1] * v + translation[0],
              s * scale[0] * u + c * scale[1] * v + translation[1]) for u, v in ST]
    reference = new_stage()
    bind(lit_quad(reference, moved), diffuse_textured(reference, file))
    np.testing.assert_allclose(render(stage, RES), render(reference, RES), atol=2e-5)


def test_udim_tiles_equal_one_atlas_with_st_remapped(tmp_path):
    left, right = TEXELS[:, :2], TEXELS[:, 2:]
    save(left, tmp_path / "tile.1001.png")
    save(right, tmp_path / "tile.1002.png")
    save(TEXELS, tmp_path / "atlas.png")  # tile 1001 | tile 1002
    stage = Usd.Stage.CreateNew(str(tmp_path / "udim.usda"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    bind(lit_quad(stage, [(0, 0), (2, 0), (2, 1), (0, 1)]),
         diffuse_textured(stage, "./tile.<UDIM>.png",
                          wrapS=(Sdf.ValueTypeNames.Token, "clamp"),
                          wrapT=(Sdf.ValueTypeNames.Token, "clamp")))
    stage.GetRootLayer().Save()
    reference = new_stage()
    bind(lit_quad(reference), diffuse_textured(reference, str(tmp_path / "atlas.png"),
                                               wrapS=(Sdf.ValueTypeNames.Token, "clamp"),
                                               wrapT=(Sdf.ValueTypeNames.Token, "clamp")))
    udim = render(Usd.Stage.Open(str(tmp_path / "udim.usda")), RES)
    np.testing.assert_allclose(udim, render(reference, RES), atol=1e-6)
    # Packaged: the tiles are found inside the .usdz.
    package = tmp_path / "packed" / "udim.usdz"
    package.parent.mkdir()
    assert UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(tmp_path / "udim.usda")),
                                         str(package))
    for tile in ("tile.1001.png", "tile.1002.png"):
        (tmp_path / tile).unlink()  # only the package holds them now
    np.testing.assert_array_equal(render(Usd.Stage.Open(str(package)), RES), udim)


def test_a_file_connected_to_the_material_interface_is_the_interface_value(tmp_path):
    file = str(save(TEXELS, tmp_path / "checker.png"))
    save(TEXELS[::-1], tmp_path / "other.png")
    stage = new_stage()
    material = diffuse_textured(stage, str(tmp_path / "other.png"))  # its own value: ignored
    public = material.CreateInput("texture", Sdf.ValueTypeNames.Asset)
    public.Set(file)
    UsdShade.Shader(stage.GetPrimAtPath("/M/Tex")).GetInput("file").ConnectToSource(public)
    bind(lit_quad(stage), material)
    reference = new_stage()
    bind(lit_quad(reference), diffuse_textured(reference, file))
    np.testing.assert_array_equal(render(stage, RES), render(reference, RES))


def primvar_reader(stage, path, kind, varname, fallback=None):
    reader = UsdShade.Shader.Define(stage, path)
    reader.CreateIdAttr(f"UsdPrimvarReader_{kind}")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set(varname)
    types = {"float": Sdf.ValueTypeNames.Float, "float3": Sdf.ValueTypeNames.Float3}
    if fallback is not None:
        reader.CreateInput("fallback", types[kind]).Set(fallback)
    return reader.CreateOutput("result", types[kind])


def test_primvar_reader_float3_equals_display_color_albedo():
    colors = [Gf.Vec3f(1, 0, 0), Gf.Vec3f(0, 1, 0), Gf.Vec3f(0, 0, 1), Gf.Vec3f(1, 1, 1)]

    def stage_with(material_reads):
        stage = new_stage()
        q = lit_quad(stage)
        UsdGeom.Gprim(q).CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(colors)
        if material_reads:
            material, shader = surface(stage, roughness=1.0)
            shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
                primvar_reader(stage, "/M/Color", "float3", "displayColor"))
            bind(q, material)
        return stage
    read = warpshade_albedo(stage_with(True))
    np.testing.assert_allclose(read, warpshade_albedo(stage_with(False)), atol=1e-6)
    assert read.std() > 0.1  # the colours vary over the quad


def warpshade_albedo(stage):
    import warpshade
    result = warpshade.render_stage(stage, warpshade.RenderSettings(
        resolution=RES, camera="/Cam", aovs=("albedo",)))
    return result.aovs["albedo"]


def test_primvar_readers_and_fallbacks_equal_the_constants_they_read():
    def stage_with(inputs_from_primvars):
        stage = new_stage()
        q = lit_quad(stage)
        api = UsdGeom.PrimvarsAPI(q)
        api.CreatePrimvar("tint", Sdf.ValueTypeNames.Color3fArray,
                          UsdGeom.Tokens.constant).Set([Gf.Vec3f(0.2, 0.5, 0.7)])
        api.CreatePrimvar("rough", Sdf.ValueTypeNames.FloatArray,
                          UsdGeom.Tokens.uniform).Set([0.35])
        if not inputs_from_primvars:
            bind(q, preview_material(stage, "/M", diffuseColor=(0.2, 0.5, 0.7), roughness=0.35,
                                     metallic=0.25))
            return stage
        material, shader = surface(stage)
        shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
            primvar_reader(stage, "/M/Tint", "float3", "tint"))
        shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).ConnectToSource(
            primvar_reader(stage, "/M/Rough", "float", "rough"))
        # No such primvar on the quad: the reader's fallback.
        shader.CreateInput("metallic", Sdf.ValueTypeNames.Float).ConnectToSource(
            primvar_reader(stage, "/M/Metal", "float", "missing", fallback=0.25))
        bind(q, material)
        return stage
    distant = lambda s: distant_light(s, "/Key", (0.3, 0.2, 1.0))  # noqa: E731 specular lobe
    a, b = stage_with(True), stage_with(False)
    distant(a), distant(b)
    np.testing.assert_allclose(render(a, RES), render(b, RES), rtol=2e-5, atol=1e-6)


def grey_texture(tmp_path, name, level):
    return str(save(np.full((2, 2, 3), level, np.uint8), tmp_path / f"{name}.png"))


def test_textures_on_roughness_metallic_and_specular_equal_their_constants(tmp_path):
    raw = (Sdf.ValueTypeNames.Token, "raw")
    levels = {"roughness": 89, "metallic": 166, "specularColor": 51}

    def stage_with(textured, specular_workflow):
        stage = new_stage()
        q = lit_quad(stage)
        distant_light(stage, "/Key", (0.3, 0.2, 1.0))
        constants = {"diffuseColor": (0.6, 0.3, 0.2),
                     "useSpecularWorkflow": int(specular_workflow)}
        if not textured:
            constants.update({name: (level / 255.0 if name != "specularColor"
                                     else (level / 255.0,) * 3)
                              for name, level in levels.items()})
            bind(q, preview_material(stage, "/M", **constants))
            return stage
        material, shader = surface(stage, **constants)
        for name, level in levels.items():
            kind = Sdf.ValueTypeNames.Color3f if name == "specularColor" else \
                Sdf.ValueTypeNames.Float
            _, out = texture(stage, f"/M/{name}Tex", grey_texture(tmp_path, name, level),
                             output="rgb" if name == "specularColor" else "r",
                             output_type=Sdf.ValueTypeNames.Float3 if name == "specularColor"
                             else Sdf.ValueTypeNames.Float, sourceColorSpace=raw)
            shader.CreateInput(name, kind).ConnectToSource(out)
        bind(q, material)
        return stage
    for workflow in (False, True):
        np.testing.assert_allclose(render(stage_with(True, workflow), RES),
                                   render(stage_with(False, workflow), RES),
                                   rtol=1e-4, atol=1e-6, err_msg=f"specular workflow {workflow}")


def test_an_unreadable_texture_uses_its_authored_fallback(tmp_path):
    stage = new_stage()
    material = diffuse_textured(stage, str(tmp_path / "missing.png"),
                                fallback=(Sdf.ValueTypeNames.Float4, Gf.Vec4f(0.3, 0.6, 0.1, 1)))
    bind(lit_quad(stage), material)
    reference = new_stage()
    bind(lit_quad(reference), preview_material(reference, "/M", diffuseColor=(0.3, 0.6, 0.1),
                                               roughness=1.0))
    np.testing.assert_allclose(render(stage, RES), render(reference, RES), atol=1e-6)


def test_a_shape_reads_its_primvar_once_through_a_reader():
    def stage_with(reader):
        stage = new_stage()
        ortho_camera(stage)
        distant_light(stage, "/Key", (0.3, 0.2, 1.0))
        ball = UsdGeom.Sphere.Define(stage, "/Ball")
        ball.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set([Gf.Vec3f(0.2, 0.5, 0.7)])
        if reader:
            material, shader = surface(stage, roughness=0.4)
            shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(
                primvar_reader(stage, "/M/Color", "float3", "displayColor"))
        else:
            material = preview_material(stage, "/M", diffuseColor=(0.2, 0.5, 0.7), roughness=0.4)
        bind(ball, material)
        return stage
    np.testing.assert_allclose(render(stage_with(True), RES), render(stage_with(False), RES),
                               atol=1e-6)


def test_inputs_through_node_graph_outputs_and_nested_interfaces(tmp_path):
    """diffuseColor ← a NodeGraph's output ← its texture, whose file ← the NodeGraph's input ←
    the Material's input (two interface levels)."""
    file = str(save(TEXELS, tmp_path / "checker.png"))
    stage = new_stage()
    material, shader = surface(stage, roughness=1.0)
    graph = UsdShade.NodeGraph.Define(stage, "/M/Graph")
    _, rgb = texture(stage, "/M/Graph/Tex", None)
    graph_file = graph.CreateInput("file", Sdf.ValueTypeNames.Asset)
    UsdShade.Shader(stage.GetPrimAtPath("/M/Graph/Tex")).CreateInput(
        "file", Sdf.ValueTypeNames.Asset).ConnectToSource(graph_file)
    public = material.CreateInput("file", Sdf.ValueTypeNames.Asset)
    public.Set(file)
    graph_file.ConnectToSource(public)
    out = graph.CreateOutput("color", Sdf.ValueTypeNames.Color3f)
    out.ConnectToSource(rgb)
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(out)
    bind(lit_quad(stage), material)
    reference = new_stage()
    bind(lit_quad(reference), diffuse_textured(reference, file))
    np.testing.assert_array_equal(render(stage, RES), render(reference, RES))
