"""Skinned meshes (docs/contract.md, "Skinned meshes"): posed at every frame with the points
UsdSkel computes, so a skinned stage renders as its UsdSkel.BakeSkinning bake; the BVH refits
between frames."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel

import warpshade
from stages import distant_light, new_stage, perspective_camera

ROOT = Path(__file__).resolve().parents[2]
SCENES = Path(os.environ.get("WARPSHADE_SHARED_SCENES", ROOT.parent / "shared" / "scenes"))
CESIUM_MAN = SCENES / "cesium_man_usdz" / "CesiumMan.usdz"  # CC BY 4.0, Cesium
FRAMES = (1.0, 2.0, 3.0, 4.0)
W, H = 64, 48


def skinned_stage(normals: str | None = None, rigid: bool = False) -> Usd.Stage:
    """A strip of four quads along x bound to a two-joint skeleton (the tip joint turns 20° a
    frame about z) and a blend shape lifting its middle points (weight 0.25 a frame); the
    SkelRoot and the mesh carry transforms of their own. `normals`: author vertex normals as
    the "normals" attribute or as "primvars:normals"; `rigid`: every point bound to the tip
    joint alone (constant influences)."""
    stage = new_stage()
    stage.SetStartTimeCode(FRAMES[0])
    stage.SetEndTimeCode(FRAMES[-1])
    world_from_camera = np.eye(4)
    world_from_camera[:3, 3] = (1.0, 0.3, 5.0)
    perspective_camera(stage, world_from_camera=world_from_camera)
    distant_light(stage, "/Sun", (0.3, 0.2, 1.0))
    root = UsdSkel.Root.Define(stage, "/Char")
    root.AddTranslateOp().Set(Gf.Vec3d(0.5, -0.2, 0.0))
    skel = UsdSkel.Skeleton.Define(stage, "/Char/Skel")
    skel.CreateJointsAttr(["a", "a/b"])
    rest = [Gf.Matrix4d(1), Gf.Matrix4d(1).SetTranslate(Gf.Vec3d(1, 0, 0))]
    skel.CreateBindTransformsAttr(rest)
    skel.CreateRestTransformsAttr(rest)
    anim = UsdSkel.Animation.Define(stage, "/Char/Skel/Anim")
    anim.CreateJointsAttr(["a", "a/b"])
    anim.CreateBlendShapesAttr(["lift"])
    for t in FRAMES:
        half = np.radians(10.0 * t)
        anim.CreateRotationsAttr().Set([Gf.Quatf(1, 0, 0, 0),
                                        Gf.Quatf(float(np.cos(half)), 0, 0, float(np.sin(half)))], t)
        anim.CreateTranslationsAttr().Set([Gf.Vec3f(0, 0, 0), Gf.Vec3f(1, 0, 0)], t)
        anim.CreateScalesAttr().Set([Gf.Vec3h(1, 1, 1)] * 2, t)
        anim.CreateBlendShapeWeightsAttr().Set([0.25 * t], t)
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets(
        [anim.GetPath()])
    mesh = UsdGeom.Mesh.Define(stage, "/Char/Body")
    xs = np.linspace(0.0, 2.0, 5)
    mesh.CreatePointsAttr([Gf.Vec3f(float(x), y, 0.0) for x in xs for y in (-0.3, 0.3)])
    mesh.CreateFaceVertexCountsAttr([4] * 4)
    mesh.CreateFaceVertexIndicesAttr([i for k in range(4)
                                      for i in (2 * k, 2 * k + 2, 2 * k + 3, 2 * k + 1)])
    mesh.CreateSubdivisionSchemeAttr("none")
    mesh.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.1, 0.2))
    tilted = [Gf.Vec3f(0.2, 0.1 * k, 1.0) for k in range(10)]
    if normals == "normals":
        mesh.CreateNormalsAttr(tilted)
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    elif normals == "primvars:normals":
        UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(
            "normals", Sdf.ValueTypeNames.Normal3fArray, UsdGeom.Tokens.vertex).Set(tilted)
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    if rigid:
        binding.CreateJointIndicesPrimvar(True, 1).Set([1])
        binding.CreateJointWeightsPrimvar(True, 1).Set([1.0])
    else:
        share = [min(max(float(x) - 0.5, 0.0), 1.0) for x in xs for _ in (0, 1)]
        binding.CreateJointIndicesPrimvar(False, 2).Set([j for _ in share for j in (0, 1)])
        binding.CreateJointWeightsPrimvar(False, 2).Set([w for f in share for w in (1 - f, f)])
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1).SetTranslate(Gf.Vec3d(0.0, 0.05, 0.0)))
    shape = UsdSkel.BlendShape.Define(stage, "/Char/Body/lift")
    shape.CreateOffsetsAttr([Gf.Vec3f(0, 0, 0.4), Gf.Vec3f(0, 0, 0.4)])
    shape.CreatePointIndicesAttr([4, 5])
    binding.CreateBlendShapesAttr(["lift"])
    binding.CreateBlendShapeTargetsRel().SetTargets([shape.GetPath()])
    return stage


def baked(stage: Usd.Stage, root: str, frames) -> Usd.Stage:
    """The stage with its skinning baked by UsdSkel (into the session layer)."""
    with Usd.EditContext(stage, stage.GetSessionLayer()):
        assert UsdSkel.BakeSkinning(UsdSkel.Root(stage.GetPrimAtPath(root)),
                                    Gf.Interval(min(frames), max(frames)))
    assert not stage.GetPrimAtPath(root).IsA(UsdSkel.Root)  # the bake leaves plain meshes
    return stage


def assert_renders_as_bake(images, bakes):
    """Equal to the bake's frames: the same hits (A bit for bit) and colours within 1e-6 (the
    bake stores its points as float32 in the mesh's space; where it re-poses a rigid mesh by
    its transform, a float32 rounding may differ: measured 7.5e-9 at most)."""
    for image, reference in zip(images, bakes):
        np.testing.assert_array_equal(image[..., 3], reference[..., 3])
        np.testing.assert_allclose(image, reference, rtol=0, atol=1e-6)


def frames_of(stage, frames, settings):
    renderer = warpshade.StageRenderer(stage, settings)
    images, updates = [], []
    for t in frames:
        images.append(renderer.render(t).image)
        updates.append(renderer.last_update)
    return images, updates


@pytest.mark.parametrize("normals, rigid", [(None, False), ("normals", False), (None, True)])
def test_a_skinned_mesh_renders_as_its_bake_and_refits(normals, rigid):
    settings = warpshade.RenderSettings(resolution=(W, H), camera="/Cam")
    skinned, updates = frames_of(skinned_stage(normals, rigid), FRAMES, settings)
    bake, _ = frames_of(baked(skinned_stage(normals, rigid), "/Char", FRAMES), FRAMES, settings)
    assert_renders_as_bake(skinned, bake)
    assert updates == ["built", "refit", "refit", "refit"]
    assert all(np.abs(image - skinned[0]).max() > 0.1 for image in skinned[1:])  # it moves


def test_primvars_normals_of_a_skinned_mesh_stay_as_authored_like_the_bake():
    settings = warpshade.RenderSettings(resolution=(W, H), camera="/Cam")
    skinned, _ = frames_of(skinned_stage("primvars:normals"), FRAMES[2:], settings)
    bake, _ = frames_of(baked(skinned_stage("primvars:normals"), "/Char", FRAMES), FRAMES[2:],
                        settings)
    assert_renders_as_bake(skinned, bake)
    result = warpshade.render_stage(skinned_stage("primvars:normals"), settings.replace(time=3.0))
    assert any(line.startswith("primvars:normals of skinned meshes stay as authored")
               for line in result.warnings)


@pytest.mark.slow
@pytest.mark.skipif(not CESIUM_MAN.exists(), reason="shared scenes not present")
def test_cesium_man_renders_as_its_bake():
    """A public skinned asset (usd-wg/assets, CC BY 4.0): 19 joints, 3273 points."""
    frames = (1.0, 12.0, 30.0)
    settings = warpshade.RenderSettings(resolution=(80, 60))
    skinned, updates = frames_of(warpshade.usd.open_stage(str(CESIUM_MAN)), frames, settings)
    bake, _ = frames_of(baked(Usd.Stage.Open(str(CESIUM_MAN)),
                              "/CesiumMan/Geom/Z_UP/Armature/Skeleton_torso_joint_1_3",
                              (1.0, 48.0)), frames, settings)
    assert_renders_as_bake(skinned, bake)
    assert updates == ["built", "refit", "refit"]
    assert np.abs(skinned[0] - skinned[1]).max() > 0.1  # he walks
