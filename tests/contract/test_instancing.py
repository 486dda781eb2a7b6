"""Scene-graph instancing: native instances and PointInstancers are flattened into the frame."""
from __future__ import annotations

import numpy as np
import pytest
from pxr import Gf, Sdf, UsdGeom, Vt

from stages import distant_light, new_stage, ortho_camera, ortho_pixel_points, render

W, H = 40, 30


def instancer_stage():
    stage = new_stage()
    ortho_camera(stage)
    inst = UsdGeom.PointInstancer.Define(stage, "/Inst")
    ball = UsdGeom.Sphere.Define(stage, "/Inst/Protos/Ball")
    ball.CreateRadiusAttr(0.3)
    box = UsdGeom.Mesh.Define(stage, "/Inst/Protos/Tile")
    box.CreatePointsAttr([(-0.2, -0.2, 0), (0.2, -0.2, 0), (0.2, 0.2, 0), (-0.2, 0.2, 0)])
    box.CreateFaceVertexCountsAttr([4])
    box.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    inst.CreatePrototypesRel().SetTargets([Sdf.Path("/Inst/Protos/Ball"),
                                           Sdf.Path("/Inst/Protos/Tile")])
    inst.CreateProtoIndicesAttr([0, 0, 1, 0])
    inst.CreatePositionsAttr([(-1.5, 0, 0), (0, 0.8, 0), (1.2, -0.6, 0), (1.5, 1.0, 0)])
    inst.CreateScalesAttr([(1, 1, 1), (2, 1, 1), (1.5, 1.5, 1.5), (1, 1, 1)])
    inst.CreateOrientationsAttr(Vt.QuathArray([Gf.Quath(1, 0, 0, 0)] * 4))
    inst.CreateInvisibleIdsAttr([3])
    distant_light(stage, "/Sun", (0, 0, 1))
    return stage


def test_point_instancer_instances_are_rendered_and_prototypes_are_not():
    image = render(instancer_stage(), (W, H))
    x, y = ortho_pixel_points(W, H)
    expected = ((x + 1.5) ** 2 + y**2 < 0.09)                       # ball at (−1.5, 0)
    expected |= ((x / 2.0) ** 2 + (y - 0.8) ** 2 < 0.09)            # ball scaled ×2 in x
    expected |= (np.abs(x - 1.2) < 0.3) & (np.abs(y + 0.6) < 0.3)   # tile scaled ×1.5
    # Instance 3 is invisible; the prototypes at the origin are not rendered on their own.
    np.testing.assert_array_equal(image[..., 3] > 0, expected)
    # The stretched ball keeps inverse-transpose normals: its centre pixel faces the light.
    np.testing.assert_allclose(image[..., 0][expected].max(), 0.18, rtol=1e-3)


def test_native_instances_render_like_their_prototype():
    stage = new_stage()
    ortho_camera(stage)
    src = UsdGeom.Xform.Define(stage, "/Src")
    UsdGeom.Sphere.Define(stage, "/Src/Ball").CreateRadiusAttr(0.4)
    src.GetPrim().SetSpecifier(Sdf.SpecifierClass)
    for k, x in enumerate((-1.0, 1.0)):
        prim = stage.DefinePrim(f"/I{k}", "Xform")
        prim.GetInherits().AddInherit("/Src")
        prim.SetInstanceable(True)
        UsdGeom.Xformable(prim).AddTranslateOp().Set(Gf.Vec3d(x, 0, 0))
    alpha = render(stage, (W, H))[..., 3]
    x, y = ortho_pixel_points(W, H)
    expected = ((x + 1) ** 2 + y**2 < 0.16) | ((x - 1) ** 2 + y**2 < 0.16)
    np.testing.assert_array_equal(alpha > 0, expected)


def two_level_stage(as_instancer: bool):
    """Four copies of a tilted, smooth-shaded pentagonal pyramid mesh, placed by a PointInstancer
    (two levels) or authored as four separately transformed meshes (the flattened truth);
    rotations, non-uniform and mirroring scales; a shadowed light and a floor."""
    from pxr import UsdLux
    stage = new_stage()
    ortho_camera(stage)
    floor = UsdGeom.Mesh.Define(stage, "/Floor")
    floor.CreatePointsAttr([(-3, -3, -1), (3, -3, -1), (3, 3, -1), (-3, 3, -1)])
    floor.CreateFaceVertexCountsAttr([4])
    floor.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    floor.CreateSubdivisionSchemeAttr("none")
    import math
    ring = [(0.4 * math.cos(a), 0.4 * math.sin(a), 0.0) for a in
            [2 * math.pi * k / 5 for k in range(5)]]
    points = ring + [(0.0, 0.0, 0.5)]
    counts = [3] * 5 + [5]
    indices = sum(([k, (k + 1) % 5, 5] for k in range(5)), []) + [4, 3, 2, 1, 0]
    positions = [(-1.5, -1.0, 0), (1.2, -0.8, 0), (-1.0, 1.2, 0), (1.3, 1.1, 0)]
    scales = [(1, 1, 1), (1.5, 0.7, 1), (1, 1, 2), (-1, 1, 1)]
    angles = [0, 40, 90, 200]
    quats = [Gf.Rotation(Gf.Vec3d(0, 0, 1), a).GetQuat() for a in angles]

    def author(path):
        m = UsdGeom.Mesh.Define(stage, path)
        m.CreatePointsAttr(points)
        m.CreateFaceVertexCountsAttr(counts)
        m.CreateFaceVertexIndicesAttr(indices)
        m.CreateSubdivisionSchemeAttr("catmullClark")  # smooth cage normals
        return m

    if as_instancer:
        inst = UsdGeom.PointInstancer.Define(stage, "/Inst")
        author("/Inst/Protos/Pyramid")
        inst.CreatePrototypesRel().SetTargets([Sdf.Path("/Inst/Protos/Pyramid")])
        inst.CreateProtoIndicesAttr([0, 0, 0, 0])
        inst.CreatePositionsAttr(positions)
        inst.CreateScalesAttr(scales)
        inst.CreateOrientationsAttr(Vt.QuathArray([Gf.Quath(q) for q in quats]))
    else:
        for k, (p, s, a) in enumerate(zip(positions, scales, angles)):
            m = author(f"/Copies/P{k}")
            m.AddTranslateOp().Set(Gf.Vec3d(*p))
            m.AddRotateZOp().Set(float(a))
            m.AddScaleOp().Set(Gf.Vec3f(*s))
    light = UsdLux.DistantLight.Define(stage, "/Sun")
    light.CreateIntensityAttr(1.0)
    light.AddRotateXYZOp().Set(Gf.Vec3f(35, 20, 0))
    UsdLux.ShadowAPI.Apply(light.GetPrim()).CreateShadowEnableAttr(True)
    return stage


def test_two_level_instances_render_like_flattened_copies():
    import warpshade
    settings = warpshade.RenderSettings(resolution=(W, H), camera="/Cam", aovs=("instanceId",))
    instanced = warpshade.render_stage(two_level_stage(True), settings)
    flattened = warpshade.render_stage(two_level_stage(False), settings)
    assert instanced.scene.instances.count == 4          # two levels were used
    assert instanced.scene.triangles.count == 2 + 8      # one prototype, not four copies
    assert flattened.scene.triangles.count == 2 + 4 * 8
    # The two paths round differently in float32 (prototype space, then the instance matrix):
    # the renderer's accuracy tolerance applies (2e-3 + 2e-3·|ref|).
    np.testing.assert_array_equal(instanced.image[..., 3], flattened.image[..., 3])
    off = np.abs(instanced.image - flattened.image)[..., :3] > 2e-3 + 2e-3 * np.abs(
        flattened.image[..., :3])
    assert off.any(axis=-1).mean() <= 0.005
    ids = instanced.aovs["instanceId"]
    assert set(np.unique(ids)) == {-1, 0, 1, 2, 3}


SHARED = __import__("pathlib").Path(__import__("os").environ.get(
    "WARPSHADE_SHARED_SCENES",
    __import__("pathlib").Path(__file__).resolve().parents[3] / "shared" / "scenes"))


@pytest.mark.parametrize("root", [
    "openusd_instancing_purpose/testUsdImagingGLInstancingWithMaterials/"
    "ni_ni_material_binding_resolution.usda",
    "openusd_instancing_purpose/testUsdImagingGLInstancing/instancedCubes.usda",
    "openusd_instancing_purpose/testUsdImagingGLPointInstancer/pi_ni.usda",
    "intent_vfx_teapots/scenes/teapotScene.usd"])
def test_shared_instanced_scenes_render_the_same_with_two_levels(root, monkeypatch):
    import warpshade
    from warpshade.usd import stage as stage_module
    path = SHARED / root
    if not path.exists():
        pytest.skip(f"{path} not present")
    settings = warpshade.RenderSettings(resolution=(64, 48))
    two = warpshade.render_file(str(path), settings)
    monkeypatch.setattr(stage_module, "TWO_LEVEL_MIN_USES", 10**9)  # flatten everything
    flat = warpshade.render_file(str(path), settings)
    assert flat.scene.instances.count == 0
    np.testing.assert_array_equal(two.image[..., 3], flat.image[..., 3])
    off = np.abs(two.image - flat.image)[..., :3] > 2e-3 + 2e-3 * np.abs(flat.image[..., :3])
    assert off.any(axis=-1).mean() <= 0.005

