"""Smoke test of tests/scenegen.py: every seed writes a stage that opens cleanly and has what
the acceptance tests rely on (camera, lights, enough small geometry, all material kinds)."""

from pathlib import Path

import pytest
from pxr import Tf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade

from scenegen import MAX_TRIANGLES, random_scene

SEEDS = range(6)


def _open(path):
    """Open ``path`` and fail on any USD error raised while composing it."""
    mark = Tf.Error.Mark()
    stage = Usd.Stage.Open(str(path))
    errors = [e.commentary for e in mark.GetErrors()]
    assert stage is not None and errors == [], errors
    return stage


def _material_kind(gprim):
    material, _ = UsdShade.MaterialBindingAPI(gprim).ComputeBoundMaterial()
    if not material:
        return "display"
    shader = material.ComputeSurfaceSource()[0]
    shader_id = shader.GetIdAttr().Get()
    if shader_id == "WarpshadePhong":
        return "phong"
    assert shader_id == "UsdPreviewSurface", shader_id
    workflow = shader.GetInput("useSpecularWorkflow")
    # Follow a connection to the material's interface, as the contract does.
    sources = workflow.GetValueProducingAttributes() if workflow else []
    if sources and sources[0].Get() == 1:
        return "preview_specular"
    return "preview_metallic"


@pytest.mark.parametrize("shadows", [False, True])
@pytest.mark.parametrize("seed", SEEDS)
def test_random_scene_opens_with_camera_lights_and_gprims(tmp_path, seed, shadows):
    width, height = 64, 48
    path = random_scene(seed, str(tmp_path / f"scene_{seed}.usda"), shadows=shadows,
                        width=width, height=height)
    stage = _open(path)

    camera = UsdGeom.Camera.Get(stage, "/Camera")
    assert camera, "no UsdGeom.Camera at /Camera"
    assert camera.GetProjectionAttr().Get() == UsdGeom.Tokens.perspective
    aspect = camera.GetHorizontalApertureAttr().Get() / camera.GetVerticalApertureAttr().Get()
    assert aspect == pytest.approx(width / height, rel=1e-6)
    settings = UsdRender.Settings(stage.GetPrimAtPath(stage.GetMetadata("renderSettingsPrimPath")))
    assert tuple(settings.GetResolutionAttr().Get()) == (width, height)
    assert settings.GetCameraRel().GetTargets() == [camera.GetPath()]

    prims = list(stage.Traverse())
    lights = [p for p in prims if p.IsA(UsdLux.SphereLight) or p.IsA(UsdLux.DistantLight)]
    assert len(lights) >= 2, "expected a SphereLight and a DistantLight at least"
    assert any(p.IsA(UsdLux.SphereLight) for p in lights)
    assert any(p.IsA(UsdLux.DistantLight) for p in lights)

    gprims = [p for p in prims if p.IsA(UsdGeom.Gprim)]
    assert len(gprims) >= 3
    triangles = sum(sum(c - 2 for c in UsdGeom.Mesh(p).GetFaceVertexCountsAttr().Get())
                    for p in gprims if p.IsA(UsdGeom.Mesh))
    assert triangles <= MAX_TRIANGLES
    assert any(p.IsA(UsdGeom.Points) for p in gprims)
    assert any(p.IsA(UsdGeom.BasisCurves)
               and UsdGeom.BasisCurves(p).GetTypeAttr().Get() == UsdGeom.Tokens.linear
               for p in gprims)
    assert {_material_kind(p) for p in gprims} == {
        "phong", "preview_specular", "preview_metallic", "display"}

    shadowing = [p for p in prims if p.HasAPI(UsdLux.ShadowAPI)
                 and UsdLux.ShadowAPI(p).GetShadowEnableAttr().Get()]
    if shadows:
        assert any(not p.IsA(UsdLux.DomeLight) for p in shadowing)
    else:
        assert not any(p.HasAPI(UsdLux.ShadowAPI) for p in prims)


@pytest.mark.parametrize("seed", SEEDS)
def test_same_seed_same_file_and_shadows_change_only_shadow_opinions(tmp_path, seed):
    first = random_scene(seed, str(tmp_path / "first.usda"), shadows=True)
    again = random_scene(seed, str(tmp_path / "again.usda"), shadows=True)
    assert Path(first).read_text() == Path(again).read_text()

    lit = _open(random_scene(seed, str(tmp_path / "lit.usda"), shadows=False))
    shadowed = _open(random_scene(seed, str(tmp_path / "shadowed.usda"), shadows=True))
    assert [p.GetPath() for p in lit.Traverse()] == [p.GetPath() for p in shadowed.Traverse()]
    for prim in shadowed.Traverse():
        other = lit.GetPrimAtPath(prim.GetPath())
        for attr in prim.GetAuthoredAttributes():
            if not attr.GetName().startswith("inputs:shadow:"):
                assert other.GetAttribute(attr.GetName()).Get() == attr.Get(), attr.GetPath()
