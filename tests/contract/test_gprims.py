"""Every analytic gprim against a fine tessellation of it with analytic normals (tests/
tessellation.py, written from the schema), rendered through the library with shadows, a
specular highlight and a floor: the same picture but for edge pixels.

Tolerance: a pixel differs when any channel is off by more than PIXEL_LIMIT; at most
EDGE_FRACTION of the pixels may differ. The 512-gon's chords lie up to 2·10⁻⁵ radii inside the
circle, so the pixels that differ are on the silhouette and where the highlight changes fast
near it (measured: 0 to 6 of 19 200 pixels, ≤ 0.04 %); a shape drawn wrong (a cone upside down,
`test_the_comparison_sees_a_wrong_shape`) differs on several percent."""
from __future__ import annotations

import logging
import math

import numpy as np
import pytest
from pxr import Gf, UsdGeom

from tests import tessellation
from tests.stages import (bind, distant_light, new_stage, perspective_camera, phong_material,
                          quad, render, rotation_to, set_matrix, sphere_light)

W, H = 160, 120
PIXEL_LIMIT = 0.02
EDGE_FRACTION = 0.002


def placement(axis_tilt=(0.3, 1.0, 0.2), stretch=(1.0, 0.8, 1.3)):
    """A rotation and a non-uniform scale, lifted above the floor."""
    m = rotation_to(axis_tilt) @ np.diag(list(stretch) + [1.0])
    m[:3, 3] = (0.1, 1.2, 0.0)
    return m


def framed_stage(build, world_from_prim):
    """Camera, lights (one shadowing), a floor, and `build(stage, path)`'s gprim placed by
    `world_from_prim`."""
    stage = new_stage()
    look = np.eye(4)
    look[:3, :3] = rotation_to((0.35, 0.45, 1.0))[:3, :3]
    look[:3, 3] = np.array([0.35, 0.45, 1.0]) / np.linalg.norm([0.35, 0.45, 1.0]) * 5.0
    look[:3, 3] += (0.0, 1.0, 0.0)
    perspective_camera(stage, world_from_camera=look)
    distant_light(stage, "/Sun", (0.4, 0.8, 0.5), intensity=0.5, shadow=True)
    sphere_light(stage, "/Lamp", (-2.0, 3.0, 2.5), intensity=2.5)
    floor = quad(stage, "/Floor", half=4.0)
    set_matrix(floor.GetPrim(), rotation_to((0, 1, 0)))
    material = phong_material(stage, "/M", ambient=(0.05, 0.05, 0.05), diffuse=(0.7, 0.5, 0.3),
                              specular=(0.3, 0.3, 0.3), shininess=20.0)
    gprim = build(stage, "/Shape")
    set_matrix(gprim.GetPrim(), world_from_prim)
    bind(gprim, material)
    return stage


def compare(analytic, mesh, world_from_prim):
    a = render(framed_stage(analytic, world_from_prim), (W, H))
    b = render(framed_stage(mesh, world_from_prim), (W, H))
    return a, b, np.abs(a - b).max(axis=2) > PIXEL_LIMIT


def gprim(type_name, **attributes):
    """A builder of a prim of `type_name` with these attribute values."""
    def build(stage, path):
        prim = stage.DefinePrim(path, type_name)
        for name, value in attributes.items():
            prim.GetAttribute(name).Set(value)
        return UsdGeom.Gprim(prim)
    return build


def cylinder(radius, height, axis):
    return gprim("Cylinder", radius=radius, height=height, axis=axis)


def cone(radius, height, axis):
    return gprim("Cone", radius=radius, height=height, axis=axis)


def cylinder_1(bottom, top, height, axis):
    return gprim("Cylinder_1", radiusBottom=bottom, radiusTop=top, height=height, axis=axis)


def capsule(radius, height, axis):
    return gprim("Capsule", radius=radius, height=height, axis=axis)


def capsule_1(bottom, top, height, axis):
    return gprim("Capsule_1", radiusBottom=bottom, radiusTop=top, height=height, axis=axis)


def plane(width, length, axis, double_sided=None):
    attributes = {} if double_sided is None else {"doubleSided": double_sided}
    return gprim("Plane", width=width, length=length, axis=axis, **attributes)


def plane_mesh(width, length, axis, double_sided=True):
    return lambda stage, path: tessellation.plane(stage, path, width, length, axis, double_sided)


def revolution(profile, axis, caps=True):
    return lambda stage, path: tessellation.revolution(stage, path, profile, axis, caps=caps)


CASES = {
    "cylinder-Z": (cylinder(0.6, 1.5, "Z"), revolution(tessellation.frustum_profile(0.6, 0.6, 1.5), "Z")),
    "cylinder-X": (cylinder(0.5, 1.8, "X"), revolution(tessellation.frustum_profile(0.5, 0.5, 1.8), "X")),
    "cone-Y": (cone(0.7, 1.6, "Y"), revolution(tessellation.frustum_profile(0.7, 0.0, 1.6), "Y")),
    "cone-X": (cone(0.6, 1.4, "X"), revolution(tessellation.frustum_profile(0.6, 0.0, 1.4), "X")),
    "cylinder_1-Z": (cylinder_1(0.8, 0.3, 1.2, "Z"),
                     revolution(tessellation.frustum_profile(0.8, 0.3, 1.2), "Z")),
    "cylinder_1-Y": (cylinder_1(0.25, 0.7, 1.4, "Y"),
                     revolution(tessellation.frustum_profile(0.25, 0.7, 1.4), "Y")),
    "capsule-Z": (capsule(0.45, 1.0, "Z"),
                  revolution(tessellation.capsule_profile(0.45, 0.45, 1.0), "Z", caps=False)),
    "capsule-X": (capsule(0.4, 1.2, "X"),
                  revolution(tessellation.capsule_profile(0.4, 0.4, 1.2), "X", caps=False)),
    "capsule_1-Y": (capsule_1(0.7, 0.3, 1.0, "Y"),
                    revolution(tessellation.capsule_profile(0.7, 0.3, 1.0), "Y", caps=False)),
    "capsule_1-Z": (capsule_1(0.2, 0.6, 0.9, "Z"),
                    revolution(tessellation.capsule_profile(0.2, 0.6, 0.9), "Z", caps=False)),
    # A Plane is double-sided by default (the schema's fallback); seen from both sides.
    "plane-Z": (plane(1.6, 0.9, "Z"), plane_mesh(1.6, 0.9, "Z")),
    "plane-X": (plane(1.6, 0.9, "X"), plane_mesh(1.6, 0.9, "X")),
    "plane-Y": (plane(1.6, 0.9, "Y"), plane_mesh(1.6, 0.9, "Y")),
    "plane-Y-back": (plane(1.6, 0.9, "Y"), plane_mesh(1.6, 0.9, "Y"), (-0.3, -1.0, 0.4)),
    "plane-Z-single-back": (plane(1.6, 0.9, "Z", double_sided=False),
                            plane_mesh(1.6, 0.9, "Z", double_sided=False), (0.3, -1.0, -0.6)),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_analytic_gprim_matches_its_fine_tessellation(name):
    analytic, mesh, *tilt = CASES[name]
    a, b, differs = compare(analytic, mesh, placement(*tilt))
    assert (a[..., 3] > 0).sum() > 0.2 * W * H  # the shape and the floor fill the view
    fraction = differs.mean()
    assert fraction <= EDGE_FRACTION, f"{name}: {fraction:.2%} of pixels differ"


def test_the_comparison_sees_a_wrong_shape():
    """A cone against the tessellation of one with its apex at −height/2."""
    _, _, differs = compare(cone(0.7, 1.6, "Y"),
                            revolution(tessellation.frustum_profile(0.0, 0.7, 1.6), "Y"),
                            placement())
    assert differs.mean() > 10 * EDGE_FRACTION


def test_the_capsule_is_the_tangent_hull_not_a_cone_between_equators():
    """Capsule_1 against the naive shape: hemispheres joined at their equators by a cone."""
    bottom, top, height = 0.7, 0.3, 1.0
    h = 0.5 * height
    naive = ([(bottom * math.cos(a), -h + bottom * math.sin(a), math.cos(a), math.sin(a))
              for a in np.linspace(-math.pi / 2, 0.0, 128)]
             + [(top * math.cos(a), h + top * math.sin(a), math.cos(a), math.sin(a))
                for a in np.linspace(0.0, math.pi / 2, 128)])
    _, _, differs = compare(capsule_1(bottom, top, height, "Y"), revolution(naive, "Y", False),
                            placement())
    assert differs.mean() > 10 * EDGE_FRACTION


def test_a_capsule_that_holds_one_sphere_in_the_other_is_the_larger_sphere():
    """|radiusBottom − radiusTop| ≥ height: the hull is the larger sphere, at its end."""
    def sphere(stage, path):
        group = UsdGeom.Xform.Define(stage, path)  # placed as the capsule, its material bound
        s = UsdGeom.Sphere.Define(stage, path + "/Ball")
        s.CreateRadiusAttr(0.9)
        s.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, 0.25))
        return group
    a, b, differs = compare(capsule_1(0.2, 0.9, 0.5, "Z"), sphere, placement())
    assert differs.mean() == 0.0


@pytest.mark.parametrize("prim_type, attribute, value", [
    ("Cylinder", "radius", -1.0), ("Cone", "height", 0.0), ("Cylinder_1", "radiusTop", -0.5),
    ("Cylinder", "height", float("nan")), ("Cone", "axis", "W"),
    ("Capsule", "height", -1.0), ("Plane", "width", 0.0), ("Capsule_1", "radiusBottom", float("inf")),
])
def test_a_bad_dimension_skips_the_gprim_naming_the_prim_and_attribute(prim_type, attribute,
                                                                       value, caplog):
    """A broken gprim is skipped with one warning (docs/contract.md, "Broken parts")."""
    stage = new_stage()
    perspective_camera(stage, world_from_camera=np.eye(4))
    prim = stage.DefinePrim("/Bad", prim_type)
    prim.GetAttribute(attribute).Set(value)
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        image = render(stage, (8, 6))
    skipped = [r.message for r in caplog.records if "inconsistent data" in r.message]
    assert len(skipped) == 1
    assert skipped[0].startswith(f"gprims with inconsistent data are skipped: /Bad.{attribute} (")
    assert image.max() == 0.0


def tet_cube(stage, path, left_handed=False):
    """A TetMesh of the unit cube cut into five tetrahedra (a central one and four corners),
    each ordered to positive volume (reversed for leftHanded): its surface is the cube's 12
    triangles, its 8 inner faces shared."""
    corners = np.array([[x, y, z] for z in (-0.5, 0.5) for y in (-0.5, 0.5)
                        for x in (-0.5, 0.5)])
    tets = []
    for tet in ((0, 3, 5, 6), (1, 0, 3, 5), (2, 0, 3, 6), (4, 0, 5, 6), (7, 3, 5, 6)):
        p = corners[list(tet)]
        volume = np.linalg.det(p[1:] - p[0])
        if (volume < 0) != left_handed:
            tet = (tet[0], tet[2], tet[1], tet[3])
        tets.append(Gf.Vec4i(*tet))
    mesh = UsdGeom.TetMesh.Define(stage, path)
    mesh.CreatePointsAttr([Gf.Vec3f(*p) for p in corners])
    mesh.CreateTetVertexIndicesAttr(tets)
    if left_handed:
        mesh.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)
    return mesh


@pytest.mark.parametrize("left_handed", [False, True])
def test_a_tet_mesh_is_drawn_by_its_surface_faces(left_handed):
    """A TetMesh cube against the analytic Cube: the same flat faces (edge pixels apart)."""
    a, b, differs = compare(lambda stage, path: tet_cube(stage, path, left_handed),
                            gprim("Cube", size=1.0), placement())
    assert (a[..., 3] > 0).sum() > 0.2 * W * H
    assert differs.mean() <= EDGE_FRACTION, f"{differs.mean():.2%}"


def test_gprims_not_drawn_give_one_warning_per_type_naming_the_prims():
    from pxr import UsdVol
    import warpshade
    stage = new_stage()
    UsdGeom.NurbsPatch.Define(stage, "/PatchA")
    UsdGeom.NurbsPatch.Define(stage, "/PatchB")
    UsdVol.Volume.Define(stage, "/Fog")
    UsdGeom.Sphere.Define(stage, "/Ball")
    result = warpshade.render_stage(stage, warpshade.RenderSettings(resolution=(8, 6)))
    unsupported = [w for w in result.warnings if w.startswith("unsupported prim type")]
    assert unsupported == ["unsupported prim type NurbsPatch is not rendered: /PatchA, /PatchB",
                           "unsupported prim type Volume is not rendered: /Fog"]
