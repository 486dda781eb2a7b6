"""Scene-graph instancing: native instances and PointInstancers are flattened into the frame."""
from __future__ import annotations

import numpy as np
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
