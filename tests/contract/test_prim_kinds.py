"""The walk's classification of prims by type (usd/stage.py `_Traversal._type_facts`, looked up
once per type name) is what `IsA` says of each prim: its order of tests as the walk had them
prim by prim, for every kind of prim a stage holds."""
from __future__ import annotations

from pxr import Usd, UsdGeom, UsdRender

from warpshade.settings import RenderSettings
from warpshade.usd import stage as stage_module
from warpshade.usd.diagnostics import Diagnostics
from warpshade.usd.shapes import SHAPE_TYPES

TYPES = ["Xform", "Scope", "", "Mesh", "TetMesh", "Sphere", "Cube", "Cylinder", "Cone",
         "Capsule", "Plane", "Points", "BasisCurves", "NurbsCurves", "NurbsPatch",
         "PointInstancer", "Camera", "SphereLight", "DistantLight", "DomeLight",
         "RenderSettings", "RenderProduct", "SkelRoot", "Skeleton", "Material", "Shader",
         "GeomSubset", "NoSuchSchema"]


def kind_by_isa(prim) -> str:
    if prim.IsA(UsdGeom.PointInstancer):
        return "instancer"
    if prim.IsA(UsdGeom.Mesh) or prim.IsA(UsdGeom.TetMesh) or any(prim.IsA(t)
                                                                   for t in SHAPE_TYPES):
        return "gprim"
    if prim.IsA(UsdGeom.Points) or prim.IsA(UsdGeom.BasisCurves):
        return "round cones"
    if prim.IsA(UsdGeom.Gprim):
        return "unsupported"
    if prim.IsA(UsdGeom.Camera):
        return "camera"
    if prim.IsA(UsdRender.Settings):
        return "render settings"
    return ""


def test_type_facts_are_what_isa_says_of_each_prim():
    stage = Usd.Stage.CreateInMemory()
    for k, type_name in enumerate(TYPES):
        for copy in range(2):  # the second prim of a type is answered from the first
            stage.DefinePrim(f"/P{k}_{copy}", type_name)
    walk = stage_module._Traversal(stage, Usd.TimeCode.Default(), RenderSettings(),
                                   Diagnostics())
    kinds = set()
    for prim in stage.Traverse():
        facts = walk._type_facts(prim)
        assert facts == (prim.IsA(UsdGeom.Imageable), prim.IsA("SkelRoot"), kind_by_isa(prim)), \
            prim.GetPath()
        kinds.add(facts[2])
    assert kinds == {"instancer", "gprim", "round cones", "unsupported", "camera",
                     "render settings", ""}
    assert len(walk._types) == len(TYPES)
