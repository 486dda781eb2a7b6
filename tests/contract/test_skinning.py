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


def skinned_stage(normals: str | None = None, rigid: bool = False,
                  interpolation: str = "vertex") -> Usd.Stage:
    """A strip of four quads along x bound to a two-joint skeleton (the tip joint turns 20° a
    frame about z) and a blend shape lifting its middle points (weight 0.25 a frame); the
    SkelRoot and the mesh carry transforms of their own. `normals`: author vertex normals as
    the "normals" attribute or as "primvars:normals", with `interpolation` (vertex or
    faceVarying); `rigid`: every point bound to the tip joint alone (constant influences)."""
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
    tilted = [Gf.Vec3f(0.2, 0.1 * k, 1.0 - 0.03 * k)
              for k in range(16 if interpolation == "faceVarying" else 10)]
    if normals == "normals":
        mesh.CreateNormalsAttr(tilted)
        mesh.SetNormalsInterpolation(interpolation)
    elif normals == "primvars:normals":
        UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(
            "normals", Sdf.ValueTypeNames.Normal3fArray, interpolation).Set(tilted)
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


@pytest.mark.parametrize("normals, rigid, interpolation", [
    (None, False, "vertex"), ("normals", False, "vertex"), ("normals", False, "faceVarying"),
    ("normals", True, "vertex"), (None, True, "vertex")])
def test_a_skinned_mesh_renders_as_its_bake_and_refits(normals, rigid, interpolation):
    settings = warpshade.RenderSettings(resolution=(W, H), camera="/Cam")
    skinned, updates = frames_of(skinned_stage(normals, rigid, interpolation), FRAMES, settings)
    bake, _ = frames_of(baked(skinned_stage(normals, rigid, interpolation), "/Char", FRAMES),
                        FRAMES, settings)
    assert_renders_as_bake(skinned, bake)
    assert updates == ["built", "refit", "refit", "refit"]
    assert all(np.abs(image - skinned[0]).max() > 0.1 for image in skinned[1:])  # it moves


@pytest.mark.parametrize("interpolation", ["vertex", "faceVarying"])
def test_primvars_normals_of_a_skinned_mesh_are_skinned_as_the_bake_skins_normals(
        interpolation):
    """The bake leaves primvars:normals in the bind pose; they are skinned as it skins the
    `normals` attribute, so the stage renders as the bake of the same normals authored so."""
    settings = warpshade.RenderSettings(resolution=(W, H), camera="/Cam")
    skinned, _ = frames_of(skinned_stage("primvars:normals", interpolation=interpolation),
                           FRAMES, settings)
    bake, _ = frames_of(baked(skinned_stage("normals", interpolation=interpolation), "/Char",
                              FRAMES), FRAMES, settings)
    assert_renders_as_bake(skinned, bake)
    bind_pose, _ = frames_of(baked(skinned_stage("primvars:normals",
                                                 interpolation=interpolation), "/Char", FRAMES),
                             FRAMES[-1:], settings)
    assert np.abs(skinned[-1] - bind_pose[0]).max() > 0.01  # the bind-pose normals differ


def test_a_turned_joint_turns_the_normals():
    """A quad bound (per vertex) to one joint that turns θ about z: lit by a distant light,
    it shades md·(R(θ)·n)·L with its authored normal n (0.6, 0, 0.8) turned."""
    stage = new_stage()
    world_from_camera = np.eye(4)
    world_from_camera[:3, 3] = (0.0, 0.0, 5.0)
    perspective_camera(stage, world_from_camera=world_from_camera)
    to_light = np.array([0.5, 0.3, 1.0]) / np.linalg.norm([0.5, 0.3, 1.0])
    distant_light(stage, "/Sun", tuple(to_light))
    root = UsdSkel.Root.Define(stage, "/Char")
    skel = UsdSkel.Skeleton.Define(stage, "/Char/Skel")
    skel.CreateJointsAttr(["a"])
    skel.CreateBindTransformsAttr([Gf.Matrix4d(1)])
    skel.CreateRestTransformsAttr([Gf.Matrix4d(1)])
    anim = UsdSkel.Animation.Define(stage, "/Char/Skel/Anim")
    anim.CreateJointsAttr(["a"])
    theta = np.radians(70.0)
    anim.CreateRotationsAttr().Set([Gf.Quatf(float(np.cos(theta / 2)), 0, 0,
                                             float(np.sin(theta / 2)))], 1.0)
    anim.CreateTranslationsAttr().Set([Gf.Vec3f(0, 0, 0)], 1.0)
    anim.CreateScalesAttr().Set([Gf.Vec3h(1, 1, 1)], 1.0)
    UsdSkel.BindingAPI.Apply(skel.GetPrim()).CreateAnimationSourceRel().SetTargets(
        [anim.GetPath()])
    mesh = UsdGeom.Mesh.Define(stage, "/Char/Quad")
    mesh.CreatePointsAttr([Gf.Vec3f(*p) for p in [(-1, -1, 0), (1, -1, 0), (1, 1, 0),
                                                   (-1, 1, 0)]])
    mesh.CreateFaceVertexCountsAttr([4])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    mesh.CreateSubdivisionSchemeAttr("none")
    n = np.array([0.6, 0.0, 0.8])
    UsdGeom.PrimvarsAPI(mesh).CreatePrimvar("normals", Sdf.ValueTypeNames.Normal3fArray,
                                            UsdGeom.Tokens.vertex).Set([Gf.Vec3f(*n)] * 4)
    binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
    binding.CreateSkeletonRel().SetTargets([skel.GetPath()])
    binding.CreateJointIndicesPrimvar(False, 1).Set([0] * 4)  # per vertex: not rigid
    binding.CreateJointWeightsPrimvar(False, 1).Set([1.0] * 4)
    binding.CreateGeomBindTransformAttr(Gf.Matrix4d(1))
    image = warpshade.render_stage(stage, warpshade.RenderSettings(
        resolution=(W, H), camera="/Cam", time=1.0)).image
    turned = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0],
                       [0, 0, 1]]) @ n
    hit = image[..., 3] > 0
    assert hit.sum() > 0.2 * W * H
    np.testing.assert_allclose(image[..., 0][hit], 0.18 * turned @ to_light, rtol=1e-5)


def moved_character(stage: Usd.Stage, to: str) -> Usd.Stage:
    """skinned_stage's /Char moved to `to` in the root layer."""
    layer = stage.GetRootLayer()
    parent = Sdf.Path(to).GetParentPath()
    if parent != Sdf.Path.absoluteRootPath:
        stage.DefinePrim(parent)  # a def, so that what is under it is drawn
    assert Sdf.CopySpec(layer, "/Char", layer, to)
    stage.RemovePrim("/Char")
    return stage


def placements(count: int) -> list[tuple[float, float, float]]:
    return [(-1.5 + k, 0.8 * k - 0.8, -0.5 * k) for k in range(count)]


def instanced_character(count: int, bake: bool = False) -> Usd.Stage:
    """The character as the prototype of a PointInstancer with `count` instances; `bake`: its
    UsdSkel.BakeSkinning bake (made where the character stands alone: under an instancer
    the bake writes nothing)."""
    stage = skinned_stage("normals")
    if bake:
        flat = baked(stage, "/Char", FRAMES).Flatten()
        stage = Usd.Stage.Open(flat)
    stage = moved_character(stage, "/Crowd/Protos/Char")
    crowd = UsdGeom.PointInstancer.Define(stage, "/Crowd")
    crowd.CreatePrototypesRel().SetTargets(["/Crowd/Protos/Char"])
    crowd.CreateProtoIndicesAttr([0] * count)
    crowd.CreatePositionsAttr([Gf.Vec3f(*p) for p in placements(count)])
    return stage


def referenced_characters(count: int, instanceable: bool) -> Usd.Stage:
    """`count` prims referencing the character (a class), native instances or not."""
    stage = moved_character(skinned_stage("normals"), "/Source")
    stage.GetPrimAtPath("/Source").SetSpecifier(Sdf.SpecifierClass)
    for k, p in enumerate(placements(count)):
        prim = stage.DefinePrim(f"/Char{k}")  # a SkelRoot through the reference
        prim.GetReferences().AddInternalReference("/Source")
        prim.SetInstanceable(instanceable)
        UsdGeom.Xformable(prim).AddTranslateOp(opSuffix="place").Set(Gf.Vec3d(*p))
    return stage


@pytest.mark.parametrize("count", [1, 3])  # 1: flattened; 3: the prototype by two levels
def test_a_skinned_prototype_of_a_point_instancer_renders_as_its_bake(count):
    """Before: with two levels the prototype stayed in its bind pose at every frame."""
    settings = warpshade.RenderSettings(resolution=(W, H), camera="/Cam")
    skinned, _ = frames_of(instanced_character(count), FRAMES, settings)
    bake, _ = frames_of(instanced_character(count, bake=True), FRAMES, settings)
    assert_renders_as_bake(skinned, bake)
    assert all(np.abs(image - skinned[0]).max() > 0.1 for image in skinned[1:])  # they move


@pytest.mark.parametrize("count", [1, 3])
def test_skinned_native_instances_render_as_the_bake_of_the_stage_uninstanced(count):
    """Before: one instance's skeleton was placed where its prototype is (not the world), and
    instances drawn by two levels stayed in the bind pose."""
    settings = warpshade.RenderSettings(resolution=(W, H), camera="/Cam")
    skinned, _ = frames_of(referenced_characters(count, instanceable=True), FRAMES, settings)
    stage = referenced_characters(count, instanceable=False)
    with Usd.EditContext(stage, stage.GetSessionLayer()):
        for k in range(count):
            assert UsdSkel.BakeSkinning(UsdSkel.Root(stage.GetPrimAtPath(f"/Char{k}")),
                                        Gf.Interval(min(FRAMES), max(FRAMES)))
    assert not any(stage.GetPrimAtPath(f"/Char{k}").IsA(UsdSkel.Root) for k in range(count))
    bake, _ = frames_of(stage, FRAMES, settings)
    assert_renders_as_bake(skinned, bake)
    assert all(np.abs(image - skinned[0]).max() > 0.1 for image in skinned[1:])


def normals_as_attribute(stage: Usd.Stage) -> Usd.Stage:
    """Every mesh's primvars:normals authored as its `normals` attribute instead (in the
    session layer, the primvar blocked), so that the bake skins them."""
    with Usd.EditContext(stage, stage.GetSessionLayer()):
        for prim in stage.Traverse():
            primvar = UsdGeom.PrimvarsAPI(prim).GetPrimvar("normals")
            if prim.IsA(UsdGeom.Mesh) and primvar and primvar.HasAuthoredValue():
                mesh = UsdGeom.Mesh(prim)
                mesh.CreateNormalsAttr(primvar.ComputeFlattened())
                mesh.SetNormalsInterpolation(primvar.GetInterpolation())
                primvar.GetAttr().Block()
    return stage


@pytest.mark.slow
@pytest.mark.skipif(not CESIUM_MAN.exists(), reason="shared scenes not present")
def test_cesium_man_renders_as_its_bake():
    """A public skinned asset (usd-wg/assets, CC BY 4.0): 19 joints, 3273 points, vertex
    primvars:normals (skinned: the bake's reference has them as the normals it skins)."""
    frames = (1.0, 12.0, 30.0)
    settings = warpshade.RenderSettings(resolution=(80, 60))
    skinned, updates = frames_of(warpshade.usd.open_stage(str(CESIUM_MAN)), frames, settings)
    bake, _ = frames_of(baked(normals_as_attribute(Usd.Stage.Open(str(CESIUM_MAN))),
                              "/CesiumMan/Geom/Z_UP/Armature/Skeleton_torso_joint_1_3",
                              (1.0, 48.0)), frames, settings)
    assert_renders_as_bake(skinned, bake)
    assert updates == ["built", "refit", "refit"]
    assert np.abs(skinned[0] - skinned[1]).max() > 0.1  # he walks
