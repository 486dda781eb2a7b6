"""Broken parts do not stop the frame (docs/contract.md, "Broken parts and USD's diagnostics"):
a gprim or PointInstancer with inconsistent data is skipped with one warning naming it, a stage
with nothing to draw renders an empty frame, USD's own diagnostics become one-line warnings.
And subdivision surfaces ignore authored normals ("Normals and sides")."""
from __future__ import annotations

import logging

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdRender

import warpshade
from stages import distant_light, mesh, new_stage, perspective_camera, quad, render
from warpshade.cli import main
from warpshade.film import read_exr

W, H = 48, 36


def lit_stage():
    stage = new_stage()
    world_from_camera = np.eye(4)
    world_from_camera[:3, 3] = (0.0, 0.0, 6.0)
    perspective_camera(stage, world_from_camera=world_from_camera)
    distant_light(stage, "/Sun", (0.3, 0.4, 1.0))
    return stage


def warnings_of(caplog, word: str) -> list[str]:
    return [r.message for r in caplog.records if word in r.message]


def assert_renders_as(stage, simpler, caplog, word: str, warning: str) -> np.ndarray:
    """`stage` renders as `simpler` does, with `warning` the one line that contains `word`."""
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        image = render(stage, (W, H))
    assert warnings_of(caplog, word) == [warning]
    np.testing.assert_array_equal(image, render(simpler, (W, H)))
    return image


def instancer(stage, path="/Inst", positions=None):
    inst = UsdGeom.PointInstancer.Define(stage, path)
    UsdGeom.Sphere.Define(stage, path + "/Protos/Ball").CreateRadiusAttr(0.4)
    inst.CreatePrototypesRel().AddTarget(path + "/Protos")
    inst.CreateProtoIndicesAttr([0, 0, 0])
    if positions is not None:
        inst.CreatePositionsAttr([Gf.Vec3f(*p) for p in positions])
    return inst


@pytest.mark.parametrize("positions, detail", [
    (None, "0 positions for 3 protoIndices"),
    ([(-1, 0, 0), (1, 0, 0)], "2 positions for 3 protoIndices")])
def test_a_malformed_point_instancer_is_skipped_and_the_rest_renders(positions, detail, caplog):
    broken, without = lit_stage(), lit_stage()
    for stage in (broken, without):
        quad(stage, "/Floor", half=1.5, z=-0.5)
        instancer(stage, "/Good", [(-1, 1, 0), (0, 1, 0), (1, 1, 0)])
    instancer(broken, "/Bad", positions)
    image = assert_renders_as(
        broken, without, caplog, "PointInstancers",
        f"PointInstancers with inconsistent data are skipped: /Bad.positions ({detail})")
    assert image[..., 3].sum() > 0.2 * W * H  # the floor and the good instances are there


def test_proto_indices_out_of_range_skip_the_instancer(caplog):
    broken, without = lit_stage(), lit_stage()
    quad(broken, "/Floor")
    quad(without, "/Floor")
    instancer(broken, "/Bad", [(0, 0, 1)] * 3).CreateProtoIndicesAttr([0, 2, 0])
    assert_renders_as(broken, without, caplog, "PointInstancers",
                      "PointInstancers with inconsistent data are skipped: /Bad.protoIndices "
                      "(index 2 out of range, 1 prototypes)")


def test_only_lights_and_a_camera_render_an_empty_frame(caplog):
    stage = lit_stage()
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        result = warpshade.render_stage(stage, warpshade.RenderSettings(resolution=(W, H),
                                                                         aovs=("depth",)))
    np.testing.assert_array_equal(result.image, np.zeros((H, W, 4), np.float32))
    np.testing.assert_array_equal(result.aovs["depth"], np.zeros((H, W), np.float32))
    assert warnings_of(caplog, "nothing to draw") == [
        "nothing to draw at time earliest: the frame is empty"]


def test_every_gprim_broken_is_an_empty_frame_with_both_warnings(caplog):
    stage = lit_stage()
    mesh(stage, "/Tri", [(0, 0, 0), (1, 0, 0), (0, 1, 0)], [3], [0, 1, 5])
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        image = render(stage, (W, H))
    assert image.max() == 0.0
    assert len(warnings_of(caplog, "inconsistent data")) == 1
    assert len(warnings_of(caplog, "nothing to draw")) == 1


def test_a_settings_camera_that_is_missing_falls_back_with_a_warning(caplog):
    named, unnamed = lit_stage(), lit_stage()
    for stage in (named, unnamed):
        quad(stage, "/Floor")
        settings = UsdRender.Settings.Define(stage, "/Render/Settings")
        settings.CreateResolutionAttr(Gf.Vec2i(W, H))
    named.GetPrimAtPath("/Render/Settings").CreateRelationship("camera").AddTarget("/No/Cam")
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        image = warpshade.render_stage(named).image
    assert warnings_of(caplog, "/Render/Settings.camera") == [
        "/Render/Settings.camera names /No/Cam, no prim; the stage is rendered as if it named "
        "no camera"]
    np.testing.assert_array_equal(image, warpshade.render_stage(unnamed).image)


def test_usd_diagnostics_become_one_line_warnings(tmp_path, capfd):
    """A reference to a missing file (composition) and a PointInstancer read without
    positions (a warning USD posts while we read): one line each, no raw Tf output."""
    root = tmp_path / "root.usda"
    refs = "".join(f'def Xform "Ref{k}" (references = @missing{k}.usda@) {{}}\n' for k in range(3))
    root.write_text('#usda 1.0\n' + refs + 'def Sphere "Ball" {}\n'
                    'def PointInstancer "Inst" {\n  rel prototypes = </Inst/P>\n'
                    '  int[] protoIndices = [0]\n  def Sphere "P" {}\n}\n')
    out = tmp_path / "o.exr"
    assert main(["render", str(root), "-o", str(out), "--res", "16x12"]) == 0
    err = capfd.readouterr().err
    assert "Warning: in" not in err and "pxr" not in err and "0x" not in err
    usd = [line for line in err.splitlines() if line.startswith("warpshade: warning: USD: ")]
    assert len(usd) == 2, err
    assert "Could not open asset @missing" in usd[0]
    assert usd[0].endswith("(+2 more like it)")
    assert usd[1] == "warpshade: warning: USD: /Inst -- no positions"
    assert "None" not in err
    assert read_exr(str(out))[..., 3].max() == 1.0  # the ball


def tent(stage, path, scheme, normals=None):
    """A two-quad tent (a crease along x = 0), with optional authored vertex normals."""
    points = [(-1, -1, 0), (0, -1, 0.6), (1, -1, 0), (1, 1, 0), (0, 1, 0.6), (-1, 1, 0)]
    m = mesh(stage, path, points, [4, 4], [0, 1, 4, 5, 1, 2, 3, 4], subdivisionScheme=scheme)
    if normals is not None:
        pv = UsdGeom.PrimvarsAPI(m).CreatePrimvar("normals", Sdf.ValueTypeNames.Normal3fArray,
                                                  UsdGeom.Tokens.vertex)
        pv.Set([Gf.Vec3f(*n) for n in normals])
    m.AddRotateXOp().Set(-30.0)
    return m


SKEWED = [(0.6, 0.0, 0.8)] * 6  # normals no cage would give


@pytest.mark.parametrize("scheme", ["catmullClark", "loop", "bilinear"])
def test_subdivision_surfaces_ignore_authored_normals(scheme, caplog):
    authored, plain = lit_stage(), lit_stage()
    tent(authored, "/Tent", scheme, SKEWED)
    tent(plain, "/Tent", scheme)
    assert_renders_as(authored, plain, caplog, "authored normals",
                      "authored normals on subdivision surfaces are ignored (USD: normals are "
                      "for subdivisionScheme none): /Tent")


def test_polygonal_meshes_keep_their_authored_normals():
    authored, plain = lit_stage(), lit_stage()
    tent(authored, "/Tent", "none", SKEWED)
    tent(plain, "/Tent", "none")
    a, p = render(authored, (W, H)), render(plain, (W, H))
    assert np.abs(a - p).max() > 0.03  # the skewed normals show
    # Lit by the sun along (0.3, 0.4, 1) with the constant normal (0.6, 0, 0.8) turned by the
    # tent's −30° about x: md·Is·(N·L) with md 0.18, Is 1, where the tent covers the pixel.
    angle = np.radians(-30.0)
    rot = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)],
                    [0, np.sin(angle), np.cos(angle)]])
    n = rot @ np.array([0.6, 0.0, 0.8])
    sun = np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0])
    hit = a[..., 3] > 0
    np.testing.assert_allclose(a[..., 0][hit], 0.18 * max(0.0, n @ sun), rtol=1e-5)


def text_stage(text: str):
    layer = Sdf.Layer.CreateAnonymous(".usda")
    layer.ImportFromString(text)
    return Usd.Stage.Open(layer)


def prim_text(kind: str, name: str, body: str) -> str:
    return f'def {kind} "{name}"\n{{\n{body}}}\n'


# A stage as text: a camera, a sun, a floor and a ball the broken prims sit beside.
GOOD = '''#usda 1.0
(
    upAxis = "Y"
)
def Camera "Cam"
{
    float focalLength = 35
    float horizontalAperture = 24
    float verticalAperture = 18
    double3 xformOp:translate = (0, 0, 6)
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
def DistantLight "Sun"
{
    float3 xformOp:rotateXYZ = (-20, 30, 0)
    uniform token[] xformOpOrder = ["xformOp:rotateXYZ"]
}
def Mesh "Floor"
{
    point3f[] points = [(-2, -1, -2), (2, -1, -2), (2, -1, 2), (-2, -1, 2)]
    int[] faceVertexCounts = [4]
    int[] faceVertexIndices = [0, 3, 2, 1]
    uniform token subdivisionScheme = "none"
}
def Sphere "Ball"
{
    double radius = 0.5
    double3 xformOp:translate = (-1, 0, 0)
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
'''
AT_RIGHT = '''    double3 xformOp:translate = (1, 0, 0)
    uniform token[] xformOpOrder = ["xformOp:translate"]
'''
TRIANGLE = '''    point3f[] points = [(0, 0, 0), (0.8, 0, 0), (0, 0.8, 0)]
    int[] faceVertexCounts = [3]
    int[] faceVertexIndices = [0, 1, 2]
    uniform token subdivisionScheme = "none"
'''
INSTANCES = '''    rel prototypes = </Bad/Protos/Ball>
    int[] protoIndices = [0, 0]
    point3f[] positions = [(1, 0, 0), (1, 1, 0)]
'''
PROTOTYPES = prim_text("Xform", "Protos", prim_text("Sphere", "Ball", "    double radius = 0.3\n"))


BROKEN_GPRIMS = {
    "an op of a type the op cannot use (a USD error)": (
        prim_text("Mesh", "Bad", TRIANGLE + '    string xformOp:translate = "right"\n'
                  '    uniform token[] xformOpOrder = ["xformOp:translate"]\n'),
        "/Bad.xformOp:translate (Invalid combination of opType (TypeTranslate) and opVal "
        "(right). Returning identity matrix.)"),
    "a dimension of the wrong type": (
        prim_text("Cube", "Bad", '    string size = "big"\n' + AT_RIGHT),
        "/Bad.size (authored as string, its type is double)"),
    "a vector where a number belongs": (
        prim_text("Capsule", "Bad", '    double3 height = (1, 1, 1)\n' + AT_RIGHT),
        "/Bad.height (authored as double3, its type is double)"),
    "face vertex indices of the wrong type": (
        prim_text("Mesh", "Bad", TRIANGLE.replace("int[] faceVertexIndices = [0, 1, 2]",
                                                  "int faceVertexIndices = 2") + AT_RIGHT),
        "/Bad.faceVertexIndices (authored as int, its type is int[])"),
    "points widths of the wrong type": (
        prim_text("Points", "Bad", '    point3f[] points = [(0, 0, 0), (0, 0.5, 0)]\n'
                  '    string widths = "thin"\n' + AT_RIGHT),
        "/Bad.widths (authored as string, its type is float[])"),
    "curve vertex counts of the wrong type": (
        prim_text("BasisCurves", "Bad", '    point3f[] points = [(0, 0, 0), (0, 0.5, 0)]\n'
                  '    float[] widths = [0.1]\n    string curveVertexCounts = "two"\n'
                  + AT_RIGHT),
        "/Bad.curveVertexCounts (authored as string, its type is int[])"),
    "instancer protoIndices of the wrong type": (
        prim_text("PointInstancer", "Bad", INSTANCES.replace("int[] protoIndices = [0, 0]",
                                                             'string protoIndices = "0 0"')
                  + PROTOTYPES),
        "/Bad.protoIndices (authored as string, its type is int[])"),
    "an Xform above a gprim with an op of a type the op cannot use": (
        prim_text("Xform", "Bad", '    float2 xformOp:scale = (2, 2)\n'
                  '    uniform token[] xformOpOrder = ["xformOp:scale"]\n'
                  + prim_text("Sphere", "Child", AT_RIGHT)),
        "/Bad.xformOp:scale (Invalid combination of opType (TypeScale) and opVal ((2, 2))."
        " Returning identity matrix.)"),
}


@pytest.mark.parametrize("case", list(BROKEN_GPRIMS))
def test_a_gprim_with_inconsistent_data_is_skipped_and_the_rest_renders(case, caplog):
    """Before: USD's error (an op's value of the wrong type) failed the frame, and so did the
    Python exceptions the other values raised in the readers."""
    text, detail = BROKEN_GPRIMS[case]
    image = assert_renders_as(text_stage(GOOD + text), text_stage(GOOD), caplog,
                              "inconsistent", f"prims with inconsistent data are skipped: {detail}")
    assert image[..., 3].sum() > 0.2 * W * H  # the floor and the ball are there


def test_an_op_xform_op_order_names_without_a_value_is_left_out_as_usd_leaves_it():
    """Not a broken part: USD computes the transform without the op, and so does usdImaging
    (OpenUSD's testUsdImagingGLInstancingWithMaterials has such an Xform)."""
    missing = prim_text("Cube", "Odd", '    double size = 0.5\n    double3 xformOp:translate = '
                        '(1, 0, 0)\n    uniform token[] xformOpOrder = ["xformOp:translate", '
                        '"xformOp:scale"]\n')
    image = render(text_stage(GOOD + missing), (W, H))
    np.testing.assert_array_equal(image, render(text_stage(GOOD + missing.replace(
        ', "xformOp:scale"', "")), (W, H)))


@pytest.mark.parametrize("prototype, detail", [
    (PROTOTYPES.replace("double radius = 0.3", 'string radius = "small"'),
     "/Bad/Protos/Ball.radius (authored as string, its type is double)"),
    # A mesh prototype used twice: drawn by two levels (one BVH, placed per instance).
    (prim_text("Xform", "Protos", prim_text("Mesh", "Ball", TRIANGLE.replace(
        "int[] faceVertexCounts = [3]", 'string faceVertexCounts = "3"'))),
     "/Bad/Protos/Ball.faceVertexCounts (authored as string, its type is int[])")])
def test_a_broken_prototype_prim_is_skipped_in_every_instance(prototype, detail, caplog):
    assert_renders_as(text_stage(GOOD + prim_text("PointInstancer", "Bad",
                                                  INSTANCES + prototype)),
                      text_stage(GOOD), caplog, "inconsistent",
                      f"prims with inconsistent data are skipped: {detail}")


def test_a_broken_light_is_skipped_and_the_others_light_the_stage(caplog):
    lamp = prim_text("SphereLight", "Lamp", '    float inputs:radius = 0.1\n'
                     '    string inputs:intensity = "bright"\n' + AT_RIGHT)
    assert_renders_as(text_stage(GOOD + lamp), text_stage(GOOD), caplog, "inconsistent",
                      "prims with inconsistent data are skipped: /Lamp.inputs:intensity "
                      "(authored as string, its type is float)")


def test_a_broken_material_falls_back_to_display_color(caplog):
    bound = GOOD.replace('def Sphere "Ball"\n{',
                         'def Sphere "Ball" (prepend apiSchemas = ["MaterialBindingAPI"])\n{\n'
                         '    rel material:binding = </Mat>')
    material = '''def Material "Mat"
{
    token outputs:surface.connect = </Mat/Surface.outputs:surface>
    def Shader "Surface"
    {
        uniform token info:id = "UsdPreviewSurface"
        string inputs:diffuseColor = "red"
        token outputs:surface
    }
}
'''
    assert_renders_as(text_stage(bound + material), text_stage(GOOD), caplog, "inconsistent",
                      "materials with inconsistent data are not used (their gprims take "
                      "displayColor): /Mat/Surface.inputs:diffuseColor (authored as string, its "
                      "type is color3f)")


BROKEN_CAMERA = GOOD.replace("float focalLength = 35", 'string focalLength = "long"')


def test_a_broken_camera_is_skipped_and_the_scene_framed(caplog):
    without = text_stage(GOOD)
    without.RemovePrim("/Cam")
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        image = render(text_stage(BROKEN_CAMERA), (W, H), camera=None)
    assert warnings_of(caplog, "inconsistent") == [
        "prims with inconsistent data are skipped: /Cam.focalLength (authored as string, its "
        "type is float)"]
    assert len(warnings_of(caplog, "no camera in the stage")) == 1
    np.testing.assert_array_equal(image, render(without, (W, H), camera=None))


def test_a_broken_settings_camera_falls_back_to_the_stage_camera(caplog):
    second = prim_text("Camera", "Good", '    float focalLength = 50\n    float '
                       'horizontalAperture = 24\n    float verticalAperture = 18\n'
                       '    double3 xformOp:translate = (0, 0.5, 7)\n'
                       '    uniform token[] xformOpOrder = ["xformOp:translate"]\n')
    settings = '''def Scope "Render"
{
    def RenderSettings "Settings"
    {
        rel camera = </Cam>
        uniform int2 resolution = (48, 36)
    }
}
'''
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        image = warpshade.render_stage(text_stage(BROKEN_CAMERA + second + settings)).image
    assert warnings_of(caplog, "Settings.camera") == [
        "/Render/Settings.camera names /Cam, a camera with inconsistent data (skipped); the "
        "stage is rendered as if it named no camera"]
    np.testing.assert_array_equal(image, render(text_stage(GOOD + second), (W, H),
                                                camera="/Good").astype(np.float32))


def test_camera_naming_a_broken_camera_is_an_error():
    with pytest.raises(warpshade.SceneError, match=r"/Cam: --camera names a camera with "
                       r"inconsistent data: focalLength \(authored as string, its type is "
                       r"float\)"):
        render(text_stage(BROKEN_CAMERA), (W, H))
