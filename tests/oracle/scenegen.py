"""Seeded random USD stages for acceptance tests: scenes warpshade has never seen.

``random_scene(seed, path, shadows=...)`` writes a Y-up ``.usda`` stage built only from what
docs/contract.md covers, small enough (at most ``MAX_TRIANGLES`` fan triangles; Spheres,
Cubes and the other analytic gprims are not tessellated) for the brute-force NumPy reference to render 64 x 48 in seconds.

- The same arguments always write the same file.
- ``shadows`` changes nothing but the ``UsdLux.ShadowAPI`` opinions: every random draw is made
  either way, so a seed's shadowed image can nowhere be brighter than its unshadowed one.
  With ``shadows=False`` no prim has ShadowAPI.

What every seed draws from
--------------------------
Camera ``/Camera``
    Perspective, on a random azimuth (all the way round), 15-40 degrees above the content and
    5.5-7 units from it, looking at it with up to 8 degrees of roll (``translate`` +
    ``rotateZXY``). ``horizontalAperture`` is 20.955, 24 or 36; ``verticalAperture`` keeps the
    ``width / height`` aspect; the focal length frames the content. ``/Render/Settings``
    (pointed to by ``renderSettingsPrimPath``) carries the resolution and the camera.
Ground
    A 4 x 4 grid of quads, 12 units on a side, at y = 0, facing up; subdivisionScheme
    ``none``, ``bilinear`` or unauthored (smooth normals of a flat grid are flat); sometimes
    authored ``constant`` up normals; sometimes one face listed in ``holeIndices``.
Backdrop (85 % of seeds; the rest show misses at the top)
    A 14 x 7 quad 4 units behind the content, across the view: facing the camera (75 %),
    single-sided and facing away so it is seen from behind (15 %), or facing away and
    ``doubleSided`` (10 %).
Objects (6-8, in a disc of radius 1.5, centres 0.35-1.3 above the ground, so they overlap
on screen and cast shadows onto the ground)
    Each seed has one of each of the first five, then 1-3 drawn from all seven:

    - ``analytic``: a ``Sphere`` (radius 0.35-0.6), a ``Cube`` (size 0.6-1.0), or a
      ``Cylinder``, ``Cone``, ``Cylinder_1``, ``Capsule``, ``Capsule_1`` or ``Plane`` on a
      random axis (``ANALYTIC_DIMENSIONS``; a Plane single-sided 30 % of the time): the
      seed's ``ANALYTIC_OBJECTS[seed % 8]``, so any 8 consecutive seeds hold every kind;
    - ``mesh_normals``: a box, icosahedron, n-gon prism or torus with authored normals:
      ``primvars:normals`` with ``vertex``, ``faceVarying`` or ``uniform`` interpolation, or
      the plain ``normals`` attribute; sometimes not unit length; under a random
      subdivisionScheme (``none`` uses them; a subdivision scheme ignores them: smooth
      cage normals, or flat for ``bilinear``);
    - ``mesh_smooth``: no normals, ``catmullClark`` authored or by fallback (``loop`` on the
      all-triangle icosahedron): smooth cage normals;
    - ``mesh_flat``: no normals, ``none`` or ``bilinear``: flat; the n-gon prism half the time;
    - ``panel_away`` or ``panel_double``: a single 4-6-gon in front of the rest, either
      single-sided with its front away from the camera (seen from behind: ambient only), or
      ``doubleSided`` at a random angle;
    - and as extras also ``sphere``/``cube`` again and the other panel.

    Prisms have 5-8-gon caps and quad sides; at most one torus (8 x 4 quads) per seed. Any
    mesh may be ``leftHanded`` (30 %): with its winding reversed so it still faces out, or,
    without authored normals, left inside out (front faces inward). Any mesh may be
    ``doubleSided`` (25 %). Each object sits under 1-3 nested Xforms: the outer one places it,
    and each further level and the gprim itself draw one of ``rotateXYZ`` + non-uniform
    ``scale`` (0.7-1.35 per axis, in either order, so some compose to a shear), ``orient`` +
    ``scale``, a small translate + single-axis rotate, or a full ``transform`` matrix.
    Panels are single n-gons with subdivisionScheme ``none`` or ``catmullClark``.
Points and BasisCurves (drawn after everything above, so the earlier draws are unchanged)
    One ``Points`` prim of 5-10 points (widths 0.15-0.4 per point, or one of 0.2-0.35 for all)
    and one linear ``BasisCurves`` prim of 1-2 curves of 3-5 vertices (widths 0.06-0.25 per
    vertex, or one of 0.08-0.2; ``nonperiodic`` twice as often as ``periodic``), each under
    ``_nest``'s transforms at a cluster point, with a Phong or UsdPreviewSurface material
    (40 %), else a constant displayColor (the points sometimes one per point, ``vertex``).
Materials (every seed has all four kinds, over ground, backdrop and objects)
    ``WarpshadePhong`` (shininess 1-316, or 0 at times), ``UsdPreviewSurface`` with
    ``useSpecularWorkflow = 1``, ``UsdPreviewSurface`` in the metallic workflow (metallic 0, 1
    or between; ``useSpecularWorkflow`` authored 0 or left out), roughness 0.05-1, and no
    material with a constant ``primvars:displayColor`` (left out 10 % of the time: 0.18 grey).
    Any input may be left unauthored (its default) or routed through the material's
    interface (with a decoy value on the shader input). A quarter of the bindings are on the
    object's outer Xform instead of the gprim; a quarter of bound gprims also carry a decoy
    displayColor.
Lights (under ``/World/Lights``)
    1-2 ``SphereLight`` and 1-2 ``DistantLight``; one DomeLight (85 %), two (10 %) or none
    (5 %). Colours are random tints, intensity 0.25-0.6 (dome 0.1-0.35), ``exposure`` -1..1.
    Point lights sit 2-3 units out and 2.8-4.5 up; distant lights 20-75 degrees up; either
    may sit under a translated, rotated, uniformly scaled parent Xform (world position and
    direction kept); unparented distant lights use ``rotateXYZ``, parented ones a matrix. With
    ``shadows=True`` the key light (from the side, 40-100 degrees off the view) has ShadowAPI
    with ``inputs:shadow:enable = true``; each other light has none, enable true, enable
    false, or ShadowAPI with enable left to its fallback (true); a dome sometimes has
    ShadowAPI too (it lights only the ambient term, which no shadow touches).
"""

from __future__ import annotations

import math
import random
from typing import NamedTuple

from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade

# Scene layout, in scene units (metres): content around TARGET, ground at y = 0.
TARGET = (0.0, 0.6, 0.0)
CLUSTER_RADIUS = 1.5
FRAME_HALF_WIDTH = 2.4  # half the width the camera frames at TARGET's distance
GROUND_HALF = 6.0
GROUND_CELLS = 4
BACKDROP_DISTANCE = 4.0
BACKDROP_HALF_WIDTH = 7.0
BACKDROP_HEIGHT = 7.0
MAX_TRIANGLES = 500

MATERIAL_KINDS = ("phong", "preview_specular", "preview_metallic", "display")
ANALYTIC_OBJECTS = ("sphere", "cube", "cylinder", "cone", "cylinder_1", "capsule", "capsule_1",
                    "plane")
CORE_OBJECTS = ("analytic", "mesh_normals", "mesh_smooth", "mesh_flat", "panel")
EXTRA_OBJECTS = ("sphere", "cube", "mesh_normals", "mesh_smooth", "mesh_flat",
                 "panel_away", "panel_double")


class Shape(NamedTuple):
    """A polygon mesh, right-handed, faces wound counter-clockwise seen from outside."""

    points: list
    counts: list
    indices: list
    vertex_normals: list  # outward, unit length, one per point


class Slot(NamedTuple):
    """A gprim that takes a material, and the prim a binding may go on instead."""

    gprim: Usd.Prim
    root: Usd.Prim


def random_scene(seed: int, path: str, *, shadows: bool, width: int = 64, height: int = 48) -> str:
    """Write a random stage for ``seed`` to ``path`` (overwriting it) and return ``path``.

    ``width`` and ``height`` are the render resolution in pixels: they set the camera's
    aperture aspect and ``/Render/Settings.resolution``. The module docstring lists what a
    seed draws from. Raises ``ValueError`` for a non-positive resolution.
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"resolution must be positive, got {width} x {height}")
    rng = random.Random(seed)
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.GetRootLayer().documentation = (
        f"tests/scenegen.py random_scene(seed={seed}, shadows={shadows}, "
        f"width={width}, height={height})")
    stage.SetDefaultPrim(UsdGeom.Xform.Define(stage, "/World").GetPrim())
    UsdGeom.Scope.Define(stage, "/World/Looks")

    azimuth = rng.uniform(-180.0, 180.0)
    _camera(stage, rng, azimuth, width, height)
    slots = [_ground(stage, rng)]
    if rng.random() < 0.85:
        slots.append(_backdrop(stage, rng, azimuth))
    slots += _objects(stage, rng, azimuth, ANALYTIC_OBJECTS[seed % len(ANALYTIC_OBJECTS)])
    _materials(stage, rng, slots)
    _lights(stage, rng, azimuth, shadows)
    # Drawn last, so the draws before them are those the seeds had without them.
    _round_cone_objects(stage, rng)

    stage.GetRootLayer().Export(path)
    # A stage still open on ``path`` would keep serving the old layer from USD's registry.
    open_layer = Sdf.Layer.Find(path)
    if open_layer:
        open_layer.Reload(force=True)
    return path


# --- small helpers ------------------------------------------------------------------------

def _u(rng: random.Random, lo: float, hi: float) -> float:
    """A uniform draw rounded to 4 decimals, so the written file reads cleanly."""
    return round(rng.uniform(lo, hi), 4)


def _unit(v) -> tuple:
    length = math.sqrt(sum(c * c for c in v))
    return tuple(c / length for c in v)


def _tint(rng: random.Random, lo: float = 0.5) -> Gf.Vec3f:
    """A light colour: random channels in lo..1, scaled so the largest is 1."""
    c = [rng.uniform(lo, 1.0) for _ in range(3)]
    m = max(c)
    return Gf.Vec3f(*(round(x / m, 4) for x in c))


def _color(rng: random.Random, lo: float, hi: float) -> Gf.Vec3f:
    return Gf.Vec3f(_u(rng, lo, hi), _u(rng, lo, hi), _u(rng, lo, hi))


def _random_rotation(rng: random.Random) -> Gf.Rotation:
    axis = _unit([rng.gauss(0.0, 1.0) for _ in range(3)])
    return Gf.Rotation(Gf.Vec3d(*axis), _u(rng, -180.0, 180.0))


def _random_scale(rng: random.Random) -> Gf.Vec3f:
    return Gf.Vec3f(_u(rng, 0.7, 1.35), _u(rng, 0.7, 1.35), _u(rng, 0.7, 1.35))


def _random_ops(rng: random.Random, xformable: UsdGeom.Xformable) -> None:
    """Author one random local transform: rotations, non-uniform scale, shear by order."""
    style = rng.choice(("rotate_scale", "scale_rotate", "orient", "axis", "matrix"))
    if style == "rotate_scale":
        xformable.AddRotateXYZOp().Set(Gf.Vec3f(*(_u(rng, -180, 180) for _ in range(3))))
        xformable.AddScaleOp().Set(_random_scale(rng))
    elif style == "scale_rotate":
        # Scale after rotating: a non-uniform scale along the parent's axes (a shear here).
        xformable.AddScaleOp().Set(_random_scale(rng))
        xformable.AddRotateXYZOp().Set(Gf.Vec3f(*(_u(rng, -180, 180) for _ in range(3))))
    elif style == "orient":
        q = _random_rotation(rng).GetQuat()
        xformable.AddOrientOp().Set(Gf.Quatf(q.GetReal(), Gf.Vec3f(q.GetImaginary())))
        xformable.AddScaleOp().Set(_random_scale(rng))
    elif style == "axis":
        small = Gf.Vec3d(_u(rng, -0.15, 0.15), _u(rng, -0.15, 0.15), _u(rng, -0.15, 0.15))
        xformable.AddTranslateOp().Set(small)
        op = rng.choice((xformable.AddRotateXOp, xformable.AddRotateYOp, xformable.AddRotateZOp))
        op().Set(_u(rng, -180, 180))
    else:
        s = _random_scale(rng)
        m = Gf.Matrix4d().SetScale(Gf.Vec3d(s)) * Gf.Matrix4d().SetRotate(_random_rotation(rng))
        xformable.AddTransformOp().Set(m)


def _cluster_point(rng: random.Random) -> tuple:
    r = CLUSTER_RADIUS * math.sqrt(rng.random())
    a = rng.uniform(0.0, 2.0 * math.pi)
    return (r * math.cos(a), _u(rng, 0.35, 1.3), r * math.sin(a))


def _toward(azimuth_deg: float) -> tuple:
    """Unit horizontal vector from the origin towards the camera's azimuth."""
    a = math.radians(azimuth_deg)
    return (math.sin(a), 0.0, math.cos(a))


# --- shapes (unit-ish size, centred on the origin) -----------------------------------------

def _box() -> Shape:
    h = 0.45
    pts = [(-h, -h, h), (h, -h, h), (-h, h, h), (h, h, h),
           (-h, h, -h), (h, h, -h), (-h, -h, -h), (h, -h, -h)]
    idx = [0, 1, 3, 2, 2, 3, 5, 4, 4, 5, 7, 6, 6, 7, 1, 0, 1, 7, 5, 3, 6, 0, 2, 4]
    return Shape(pts, [4] * 6, idx, [_unit(p) for p in pts])


def _icosahedron() -> Shape:
    t = (1.0 + math.sqrt(5.0)) / 2.0
    s = 0.5 / math.sqrt(1.0 + t * t)  # circumradius 0.5
    raw = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t),
           (0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    pts = [tuple(round(c * s, 6) for c in p) for p in raw]
    idx = [0, 11, 5, 0, 5, 1, 0, 1, 7, 0, 7, 10, 0, 10, 11, 1, 5, 9, 5, 11, 4, 11, 10, 2,
           10, 7, 6, 7, 1, 8, 3, 9, 4, 3, 4, 2, 3, 2, 6, 3, 6, 8, 3, 8, 9, 4, 9, 5, 2, 4, 11,
           6, 2, 10, 8, 6, 7, 9, 8, 1]
    return Shape(pts, [3] * 20, idx, [_unit(p) for p in pts])


def _prism(n: int) -> Shape:
    """Regular n-gon prism along Y: two n-gon caps and n quads."""
    r, h = 0.5, 0.4
    ring = [(round(r * math.cos(2 * math.pi * k / n), 6), round(r * math.sin(2 * math.pi * k / n), 6))
            for k in range(n)]
    pts = [(x, h, z) for x, z in ring] + [(x, -h, z) for x, z in ring]
    counts = [n, n] + [4] * n
    idx = list(range(n - 1, -1, -1)) + list(range(n, 2 * n))  # top faces +Y, bottom -Y
    for k in range(n):
        k1 = (k + 1) % n
        idx += [n + k, k, k1, n + k1]
    return Shape(pts, counts, idx, [_unit(p) for p in pts])


def _torus(major: int = 8, minor: int = 4) -> Shape:
    big, small = 0.38, 0.16
    pts, nrm = [], []
    for i in range(major):
        u = 2 * math.pi * i / major
        for j in range(minor):
            v = 2 * math.pi * (j + 0.5) / minor
            ring = big + small * math.cos(v)
            pts.append((round(ring * math.cos(u), 6), round(small * math.sin(v), 6),
                        round(ring * math.sin(u), 6)))
            nrm.append((math.cos(v) * math.cos(u), math.sin(v), math.cos(v) * math.sin(u)))
    idx = []
    for i in range(major):
        for j in range(minor):
            i1, j1 = (i + 1) % major, (j + 1) % minor
            idx += [i * minor + j, i * minor + j1, i1 * minor + j1, i1 * minor + j]
    return Shape(pts, [4] * (major * minor), idx, nrm)


def _panel(n: int, radius: float) -> Shape:
    """One regular n-gon in the XY plane facing +Z."""
    pts = [(round(radius * math.cos(2 * math.pi * k / n), 6),
            round(radius * math.sin(2 * math.pi * k / n), 6), 0.0) for k in range(n)]
    return Shape(pts, [n], list(range(n)), [(0.0, 0.0, 1.0)] * n)


def _grid(cells: int, half: float) -> Shape:
    """A cells x cells grid in the XZ plane facing +Y."""
    step = 2.0 * half / cells
    pts = [(-half + step * i, 0.0, -half + step * j) for j in range(cells + 1) for i in range(cells + 1)]
    row = cells + 1
    idx = []
    for j in range(cells):
        for i in range(cells):
            idx += [(j + 1) * row + i, (j + 1) * row + i + 1, j * row + i + 1, j * row + i]
    return Shape(pts, [4] * cells * cells, idx, [(0.0, 1.0, 0.0)] * len(pts))


def _triangle_count(shape: Shape) -> int:
    return sum(c - 2 for c in shape.counts)


def _face_normals(shape: Shape) -> list:
    """Newell normals, outward for counter-clockwise faces."""
    out, base = [], 0
    for c in shape.counts:
        ring = [shape.points[i] for i in shape.indices[base:base + c]]
        n = [0.0, 0.0, 0.0]
        for k in range(c):
            (x0, y0, z0), (x1, y1, z1) = ring[k], ring[(k + 1) % c]
            n[0] += (y0 - y1) * (z0 + z1)
            n[1] += (z0 - z1) * (x0 + x1)
            n[2] += (x0 - x1) * (y0 + y1)
        out.append(_unit(n))
        base += c
    return out


def _reverse_faces(counts: list, per_corner: list) -> list:
    """Reverse each face's corner order, keeping its first corner (for leftHanded)."""
    out, base = [], 0
    for c in counts:
        face = per_corner[base:base + c]
        out += face[:1] + face[:0:-1]
        base += c
    return out


# --- camera and render settings ------------------------------------------------------------

def _camera(stage: Usd.Stage, rng: random.Random, azimuth: float, width: int, height: int) -> None:
    elevation = _u(rng, 15.0, 40.0)
    distance = _u(rng, 5.5, 7.0)
    roll = _u(rng, -8.0, 8.0)
    h_aperture = rng.choice((20.955, 24.0, 36.0))
    focal = h_aperture / 2.0 * distance / (FRAME_HALF_WIDTH * rng.uniform(0.9, 1.1))

    camera = UsdGeom.Camera.Define(stage, "/Camera")
    camera.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    camera.CreateHorizontalApertureAttr(h_aperture)
    camera.CreateVerticalApertureAttr(h_aperture * height / width)
    camera.CreateFocalLengthAttr(round(focal, 4))
    # The camera looks down -Z: roll about it, pitch down, then turn to the azimuth.
    e, a = math.radians(elevation), math.radians(azimuth)
    eye = Gf.Vec3d(TARGET[0] + distance * math.cos(e) * math.sin(a),
                   TARGET[1] + distance * math.sin(e),
                   TARGET[2] + distance * math.cos(e) * math.cos(a))
    camera.AddTranslateOp().Set(eye)
    camera.AddRotateZXYOp().Set(Gf.Vec3f(-elevation, azimuth, roll))

    settings = UsdRender.Settings.Define(stage, "/Render/Settings")
    settings.CreateResolutionAttr(Gf.Vec2i(width, height))
    settings.CreateCameraRel().SetTargets([camera.GetPath()])
    stage.SetMetadata("renderSettingsPrimPath", "/Render/Settings")


# --- ground, backdrop, objects -------------------------------------------------------------

def _ground(stage: Usd.Stage, rng: random.Random) -> Slot:
    shape = _grid(GROUND_CELLS, GROUND_HALF)
    mesh = _define_mesh(stage, "/World/Ground", shape)
    scheme = rng.choice(("none", "bilinear", None))
    if scheme:
        mesh.CreateSubdivisionSchemeAttr(scheme)
    if rng.random() < 0.3:
        pv = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(
            "normals", Sdf.ValueTypeNames.Normal3fArray, UsdGeom.Tokens.constant)
        pv.Set([Gf.Vec3f(0.0, 1.0, 0.0)])
    if rng.random() < 0.3:
        mesh.CreateHoleIndicesAttr([rng.randrange(GROUND_CELLS * GROUND_CELLS)])
    return Slot(mesh.GetPrim(), mesh.GetPrim())


def _backdrop(stage: Usd.Stage, rng: random.Random, azimuth: float) -> Slot:
    w, top = BACKDROP_HALF_WIDTH, BACKDROP_HEIGHT
    shape = Shape([(-w, -0.5, 0.0), (w, -0.5, 0.0), (w, top, 0.0), (-w, top, 0.0)],
                  [4], [0, 1, 2, 3], [(0.0, 0.0, 1.0)] * 4)
    mesh = _define_mesh(stage, "/World/Backdrop", shape)
    mesh.CreateSubdivisionSchemeAttr("none")
    facing = rng.choices(("camera", "away", "away_double"), weights=(75, 15, 10))[0]
    back = _toward(azimuth)
    mesh.AddTranslateOp().Set(Gf.Vec3d(*(-BACKDROP_DISTANCE * c for c in back)))
    mesh.AddRotateYOp().Set(azimuth if facing == "camera" else azimuth + 180.0)
    if facing == "away_double":
        mesh.CreateDoubleSidedAttr(True)
    return Slot(mesh.GetPrim(), mesh.GetPrim())


def _objects(stage: Usd.Stage, rng: random.Random, azimuth: float, analytic: str) -> list:
    kinds = list(CORE_OBJECTS) + [rng.choice(EXTRA_OBJECTS) for _ in range(rng.randint(1, 3))]
    rng.shuffle(kinds)
    UsdGeom.Xform.Define(stage, "/World/Objects")
    state = {"torus": False}
    slots = []
    for i, kind in enumerate(kinds):
        if kind == "analytic":
            kind = analytic
        elif kind == "panel":
            kind = rng.choice(("panel_away", "panel_double"))
        root_path = f"/World/Objects/Obj{i}_{kind}"
        if kind.startswith("panel"):
            slots.append(_panel_object(stage, rng, root_path, kind, azimuth))
        else:
            slots.append(_solid_object(stage, rng, root_path, kind, state))
    return slots


# Dimension ranges of the other analytic gprims: attribute -> (low, high).
ANALYTIC_DIMENSIONS = {
    "cylinder": {"radius": (0.25, 0.45), "height": (0.6, 1.1)},
    "cone": {"radius": (0.3, 0.55), "height": (0.7, 1.2)},
    "cylinder_1": {"radiusBottom": (0.0, 0.5), "radiusTop": (0.1, 0.5), "height": (0.6, 1.1)},
    "capsule": {"radius": (0.2, 0.4), "height": (0.3, 0.8)},
    "capsule_1": {"radiusBottom": (0.15, 0.45), "radiusTop": (0.05, 0.35), "height": (0.1, 0.7)},
    "plane": {"width": (0.8, 1.4), "length": (0.6, 1.2)},
}


def _analytic(stage: Usd.Stage, rng: random.Random, path: str, kind: str):
    """A Cylinder, Cone, Cylinder_1, Capsule, Capsule_1 or Plane on a random axis (a Plane
    sometimes single-sided: its fallback is double-sided)."""
    type_name = kind.capitalize() if "_" not in kind else kind.split("_")[0].capitalize() + "_1"
    prim = stage.DefinePrim(path, type_name)
    for name, (low, high) in ANALYTIC_DIMENSIONS[kind].items():
        prim.GetAttribute(name).Set(_u(rng, low, high))
    prim.GetAttribute("axis").Set(rng.choice(("X", "Y", "Z")))
    if kind == "plane" and rng.random() < 0.3:
        prim.GetAttribute("doubleSided").Set(False)
    return UsdGeom.Gprim(prim)


def _nest(stage: Usd.Stage, rng: random.Random, root_path: str, center: tuple) -> str:
    """Outer Xform at ``center``, then 0-2 more levels of random transforms; the leaf path."""
    outer = UsdGeom.Xform.Define(stage, root_path)
    outer.AddTranslateOp().Set(Gf.Vec3d(*center))
    parent = root_path
    for level in range(rng.randint(0, 2)):
        parent = f"{parent}/Level{level}"
        _random_ops(rng, UsdGeom.Xform.Define(stage, parent))
    return parent + "/Geom"


def _solid_object(stage: Usd.Stage, rng: random.Random, root_path: str, kind: str,
                  state: dict) -> Slot:
    path = _nest(stage, rng, root_path, _cluster_point(rng))
    if kind == "sphere":
        radius = _u(rng, 0.35, 0.6)
        gprim = UsdGeom.Sphere.Define(stage, path)
        gprim.CreateRadiusAttr(radius)
        gprim.CreateExtentAttr([Gf.Vec3f(-radius), Gf.Vec3f(radius)])
    elif kind == "cube":
        size = _u(rng, 0.6, 1.0)
        gprim = UsdGeom.Cube.Define(stage, path)
        gprim.CreateSizeAttr(size)
        gprim.CreateExtentAttr([Gf.Vec3f(-size / 2), Gf.Vec3f(size / 2)])
    elif kind in ANALYTIC_OBJECTS:
        gprim = _analytic(stage, rng, path, kind)
    else:
        gprim = _solid_mesh(stage, rng, path, kind, state)
    if rng.random() < 0.25:
        gprim.CreateDoubleSidedAttr(True)
    _random_ops(rng, gprim)
    return Slot(gprim.GetPrim(), stage.GetPrimAtPath(root_path))


def _solid_mesh(stage: Usd.Stage, rng: random.Random, path: str, kind: str,
                state: dict) -> UsdGeom.Mesh:
    choices = {"mesh_normals": ("box", "icosahedron", "prism", "torus"),
               "mesh_smooth": ("icosahedron", "torus", "prism", "box"),
               "mesh_flat": ("prism", "prism", "box", "icosahedron")}[kind]
    name = rng.choice(choices)
    if name == "torus" and state["torus"]:
        name = "icosahedron"  # one torus a scene keeps the triangle count in budget
    state["torus"] |= name == "torus"
    shape = {"box": _box, "icosahedron": _icosahedron, "torus": _torus,
             "prism": lambda: _prism(rng.randint(5, 8))}[name]()

    authored = kind == "mesh_normals"
    left = rng.random() < 0.3
    # Without authored normals a leftHanded mesh may keep its winding: inside out.
    inside_out = left and not authored and rng.random() < 0.35
    normals = _draw_normals(rng, shape) if authored else None
    if left and not inside_out:
        shape = shape._replace(indices=_reverse_faces(shape.counts, shape.indices))
        if normals and normals[0] == "faceVarying":
            normals = (normals[0], _reverse_faces(shape.counts, normals[1]))
    mesh = _define_mesh(stage, path, shape)
    if left:
        mesh.CreateOrientationAttr(UsdGeom.Tokens.leftHanded)

    if authored:
        scheme = rng.choice(("none", "catmullClark", None))
        interpolation, values = normals
        values = [Gf.Vec3f(*v) for v in values]
        if interpolation == "attribute":
            mesh.CreateNormalsAttr(values)
            mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        else:
            UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(
                "normals", Sdf.ValueTypeNames.Normal3fArray, interpolation).Set(values)
    elif kind == "mesh_smooth":
        all_triangles = all(c == 3 for c in shape.counts)
        scheme = rng.choice(("catmullClark", None) + (("loop",) if all_triangles else ()))
    else:
        scheme = rng.choice(("none", "bilinear"))
    if scheme:
        mesh.CreateSubdivisionSchemeAttr(scheme)
    return mesh


def _draw_normals(rng: random.Random, shape: Shape) -> tuple:
    """(interpolation, values) for authored normals facing out of ``shape``'s faces."""
    interpolation = rng.choice(("vertex", "faceVarying", "uniform", "attribute"))
    if interpolation in ("vertex", "attribute"):
        values = list(shape.vertex_normals)
    elif interpolation == "faceVarying":
        # Per corner, between the face normal and the vertex's: differs across shared points.
        values, base = [], 0
        for c, fn in zip(shape.counts, _face_normals(shape)):
            for v in shape.indices[base:base + c]:
                vn = shape.vertex_normals[v]
                values.append(_unit([a + 0.6 * b for a, b in zip(fn, vn)]))
            base += c
    else:
        values = []
        for fn in _face_normals(shape):
            jitter = _unit([rng.gauss(0.0, 1.0) for _ in range(3)])
            values.append(_unit([a + 0.3 * b for a, b in zip(fn, jitter)]))
    if rng.random() < 0.3:
        # Not unit length: the contract normalizes each corner, and again after interpolating.
        values = [tuple(c * rng.uniform(0.5, 2.0) for c in v) for v in values]
    return interpolation, [tuple(round(c, 5) for c in v) for v in values]


def _panel_object(stage: Usd.Stage, rng: random.Random, root_path: str, kind: str,
                  azimuth: float) -> Slot:
    # In front of the rest of the content, so it is seen.
    x, y, z = _cluster_point(rng)
    fwd = _toward(azimuth)
    center = (x * 0.6 + 0.9 * fwd[0], y, z * 0.6 + 0.9 * fwd[2])
    shape = _panel(rng.randint(4, 6), _u(rng, 0.45, 0.65))
    if kind == "panel_away":
        # Single-sided, its front turned away from the camera: only the ambient term shows.
        root = UsdGeom.Xform.Define(stage, root_path)
        root.AddTranslateOp().Set(Gf.Vec3d(*center))
        root.AddRotateYOp().Set(azimuth + 180.0 + _u(rng, -25.0, 25.0))
        root.AddRotateXOp().Set(_u(rng, -25.0, 25.0))
        mesh = _define_mesh(stage, root_path + "/Geom", shape)
        mesh.AddScaleOp().Set(Gf.Vec3f(_u(rng, 0.8, 1.3), _u(rng, 0.8, 1.3), 1.0))
    else:
        mesh = _define_mesh(stage, _nest(stage, rng, root_path, center), shape)
        mesh.CreateDoubleSidedAttr(True)
        _random_ops(rng, mesh)
    mesh.CreateSubdivisionSchemeAttr(rng.choice(("none", "catmullClark")))
    return Slot(mesh.GetPrim(), stage.GetPrimAtPath(root_path))


def _define_mesh(stage: Usd.Stage, path: str, shape: Shape) -> UsdGeom.Mesh:
    mesh = UsdGeom.Mesh.Define(stage, path)
    points = [Gf.Vec3f(*p) for p in shape.points]
    mesh.CreatePointsAttr(points)
    mesh.CreateFaceVertexCountsAttr(shape.counts)
    mesh.CreateFaceVertexIndicesAttr(shape.indices)
    mesh.CreateExtentAttr(UsdGeom.PointBased.ComputeExtent(points))
    return mesh


# --- materials -----------------------------------------------------------------------------

def _materials(stage: Usd.Stage, rng: random.Random, slots: list) -> None:
    """Give every slot a material kind, all four kinds at least once."""
    kinds = list(MATERIAL_KINDS) + [rng.choice(MATERIAL_KINDS) for _ in slots[len(MATERIAL_KINDS):]]
    rng.shuffle(kinds)
    for i, (slot, kind) in enumerate(zip(slots, kinds)):
        gprim = UsdGeom.Gprim(slot.gprim)
        if kind == "display":
            if rng.random() < 0.9:
                gprim.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set([_color(rng, 0.1, 0.9)])
            continue
        material = _material(stage, rng, f"/World/Looks/M{i}_{kind}", kind)
        target = slot.root if rng.random() < 0.25 else slot.gprim
        UsdShade.MaterialBindingAPI.Apply(target).Bind(material)
        if rng.random() < 0.25:
            # Ignored: a bound material decides the colour.
            gprim.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set([_color(rng, 0.1, 0.9)])


def _decoy(rng: random.Random, type_name: Sdf.ValueTypeName):
    """A value for a shader input that is connected to the interface, so must be ignored."""
    if type_name == Sdf.ValueTypeNames.Color3f:
        return _color(rng, 0.0, 1.0)
    if type_name == Sdf.ValueTypeNames.Int:
        return 0
    return _u(rng, 0.05, 1.0)


def _material(stage: Usd.Stage, rng: random.Random, path: str, kind: str) -> UsdShade.Material:
    material = UsdShade.Material.Define(stage, path)
    shader = UsdShade.Shader.Define(stage, path + "/Surface")
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    color3f, float_ = Sdf.ValueTypeNames.Color3f, Sdf.ValueTypeNames.Float

    def put(name, type_name, value, optional=True):
        """Author an input on the shader, or leave it to its default, or route it through
        the material's interface (with a decoy value on the shader's own input)."""
        r = rng.random()
        if optional and r < 0.12:
            return
        shader_input = shader.CreateInput(name, type_name)
        if r < 0.27:
            interface = material.CreateInput(name, type_name)
            interface.Set(value)
            shader_input.ConnectToSource(interface)
            shader_input.Set(_decoy(rng, type_name))
        else:
            shader_input.Set(value)

    if kind == "phong":
        shader.CreateIdAttr("WarpshadePhong")
        diffuse = _color(rng, 0.1, 0.9)
        k = _u(rng, 0.3, 1.0)
        put("ambient", color3f, Gf.Vec3f(*(round(c * k, 4) for c in diffuse)))
        put("diffuse", color3f, diffuse)
        put("specular", color3f, _color(rng, 0.0, 0.7))
        shininess = 0.0 if rng.random() < 0.08 else round(10 ** rng.uniform(0.0, 2.5), 3)
        put("shininess", float_, shininess)
    else:
        shader.CreateIdAttr("UsdPreviewSurface")
        put("diffuseColor", color3f, _color(rng, 0.1, 0.9))
        put("roughness", float_, _u(rng, 0.05, 1.0))
        if kind == "preview_specular":
            put("useSpecularWorkflow", Sdf.ValueTypeNames.Int, 1, optional=False)
            put("specularColor", color3f, _color(rng, 0.0, 0.6))
        else:
            metallic = rng.choice((0.0, 1.0, _u(rng, 0.0, 1.0)))
            put("metallic", float_, metallic)
            if rng.random() < 0.5:
                shader.CreateInput("useSpecularWorkflow", Sdf.ValueTypeNames.Int).Set(0)
    shader.CreateOutput("surface", Sdf.ValueTypeNames.Token)
    return material


# --- Points and BasisCurves ----------------------------------------------------------------

def _round_cone_objects(stage: Usd.Stage, rng: random.Random) -> None:
    """One Points prim and one linear BasisCurves prim in the cluster, each under `_nest`'s
    transforms, with a displayColor or one of the material kinds."""
    points = UsdGeom.Points.Define(stage, _nest(stage, rng, "/World/Objects/Points",
                                                _cluster_point(rng)))
    count = rng.randint(5, 10)
    points.CreatePointsAttr([Gf.Vec3f(_u(rng, -0.7, 0.7), _u(rng, -0.3, 0.5),
                                      _u(rng, -0.7, 0.7)) for _ in range(count)])
    if rng.random() < 0.6:
        points.CreateWidthsAttr([_u(rng, 0.15, 0.4) for _ in range(count)])
        points.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
    else:
        points.CreateWidthsAttr([_u(rng, 0.2, 0.35)])
        points.SetWidthsInterpolation(UsdGeom.Tokens.constant)
    per_point = rng.random() < 0.5
    _round_cone_look(stage, rng, points, "Points", count if per_point else 0)

    curves = UsdGeom.BasisCurves.Define(stage, _nest(stage, rng, "/World/Objects/Curves",
                                                     _cluster_point(rng)))
    curves.CreateTypeAttr(UsdGeom.Tokens.linear)
    curves.CreateWrapAttr(rng.choice((UsdGeom.Tokens.nonperiodic, UsdGeom.Tokens.nonperiodic,
                                      UsdGeom.Tokens.periodic)))
    counts = [rng.randint(3, 5) for _ in range(rng.randint(1, 2))]
    curves.CreateCurveVertexCountsAttr(counts)
    curves.CreatePointsAttr([Gf.Vec3f(_u(rng, -0.8, 0.8), _u(rng, -0.4, 0.6),
                                      _u(rng, -0.8, 0.8)) for _ in range(sum(counts))])
    if rng.random() < 0.6:
        curves.CreateWidthsAttr([_u(rng, 0.06, 0.25) for _ in range(sum(counts))])
        curves.SetWidthsInterpolation(UsdGeom.Tokens.vertex)
    else:
        curves.CreateWidthsAttr([_u(rng, 0.08, 0.2)])
        curves.SetWidthsInterpolation(UsdGeom.Tokens.constant)
    _round_cone_look(stage, rng, curves, "Curves", 0)


def _round_cone_look(stage: Usd.Stage, rng: random.Random, gprim, name: str,
                     per_point: int) -> None:
    """A material of a random kind (40 %), else a displayColor: constant, or one per point
    when ``per_point`` (vertex interpolation)."""
    if rng.random() < 0.4:
        kind = rng.choice(MATERIAL_KINDS[:3])
        UsdShade.MaterialBindingAPI.Apply(gprim.GetPrim()).Bind(
            _material(stage, rng, f"/World/Looks/{name}_{kind}", kind))
    elif per_point:
        gprim.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(
            [_color(rng, 0.1, 0.9) for _ in range(per_point)])
    else:
        gprim.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set([_color(rng, 0.1, 0.9)])


# --- lights --------------------------------------------------------------------------------

def _lights(stage: Usd.Stage, rng: random.Random, azimuth: float, shadows: bool) -> None:
    UsdGeom.Xform.Define(stage, "/World/Lights")
    kinds = ["sphere"] * rng.randint(1, 2) + ["distant"] * rng.randint(1, 2)
    key = rng.randrange(len(kinds))
    for i, kind in enumerate(kinds):
        if i == key:
            # From the side, so the shadows it casts fall on visible ground.
            offset = rng.choice((-1, 1)) * rng.uniform(40.0, 100.0)
        else:
            offset = rng.uniform(-120.0, 120.0)
        heading = azimuth + offset
        path = f"/World/Lights/Light{i}_{kind}"
        if rng.random() < 0.3:
            parent = UsdGeom.Xform.Define(stage, path)
            parent.AddTranslateOp().Set(Gf.Vec3d(_u(rng, -1, 1), _u(rng, 0, 1), _u(rng, -1, 1)))
            parent.AddRotateYOp().Set(_u(rng, -180, 180))
            parent.AddScaleOp().Set(Gf.Vec3f(_u(rng, 0.5, 2.0)))
            path += "/Light"
        if kind == "sphere":
            light = _sphere_light(stage, rng, path, heading, key=i == key)
        else:
            light = _distant_light(stage, rng, path, heading, key=i == key)
        light.CreateColorAttr(_tint(rng))
        light.CreateIntensityAttr(_u(rng, 0.25, 0.6))
        light.CreateExposureAttr(_u(rng, -1.0, 1.0))
        mode = "on" if i == key else rng.choice(("none", "on", "off", "fallback"))
        if shadows:
            _shadow(light, mode)

    r = rng.random()
    for i in range(0 if r < 0.05 else 2 if r < 0.15 else 1):
        dome = UsdLux.DomeLight.Define(stage, f"/World/Lights/Dome{i}")
        dome.CreateColorAttr(_tint(rng, 0.6))
        dome.CreateIntensityAttr(_u(rng, 0.1, 0.35))
        dome.CreateExposureAttr(_u(rng, -1.0, 1.0))
        mode = rng.choice(("none", "none", "on"))
        if shadows:
            _shadow(dome, mode)


def _shadow(light: UsdLux.LightAPI, mode: str) -> None:
    if mode == "none":
        return
    api = UsdLux.ShadowAPI.Apply(light.GetPrim())
    if mode == "on":
        api.CreateShadowEnableAttr(True)
    elif mode == "off":
        api.CreateShadowEnableAttr(False)
    # "fallback": applied, inputs:shadow:enable unauthored; its fallback is true.


def _world_to_local(stage: Usd.Stage, path: str) -> Gf.Matrix4d:
    """Inverse of the parent's local-to-world, to author world placements under it."""
    parent = UsdGeom.Xformable(stage.GetPrimAtPath(path).GetParent())
    return parent.ComputeLocalToWorldTransform(Usd.TimeCode.Default()).GetInverse()


def _sphere_light(stage: Usd.Stage, rng: random.Random, path: str, heading: float,
                  key: bool) -> UsdLux.SphereLight:
    light = UsdLux.SphereLight.Define(stage, path)
    light.CreateRadiusAttr(_u(rng, 0.05, 0.5))
    if rng.random() < 0.2:
        light.CreateTreatAsPointAttr(True)
    out = _u(rng, 2.0, 3.0)
    up = _u(rng, 3.0, 4.5) if key else _u(rng, 2.8, 4.5)
    h = _toward(heading)
    world = Gf.Vec3d(out * h[0], up, out * h[2])
    light.AddTranslateOp().Set(_world_to_local(stage, path).Transform(world))
    return light


def _distant_light(stage: Usd.Stage, rng: random.Random, path: str, heading: float,
                   key: bool) -> UsdLux.DistantLight:
    light = UsdLux.DistantLight.Define(stage, path)
    light.CreateAngleAttr(_u(rng, 0.5, 5.0))
    elevation = _u(rng, 40.0, 65.0) if key else _u(rng, 20.0, 75.0)
    # World rotation that turns local +Z (towards the light) up to the elevation, then to the
    # heading; authored relative to any parent so the world direction is kept.
    if stage.GetPrimAtPath(path).GetParent().GetPath() == Sdf.Path("/World/Lights"):
        light.AddRotateXYZOp().Set(Gf.Vec3f(-elevation, heading, 0.0))
    else:
        world = Gf.Matrix4d().SetRotate(Gf.Rotation(Gf.Vec3d.XAxis(), -elevation)
                                        * Gf.Rotation(Gf.Vec3d.YAxis(), heading))
        light.AddTransformOp().Set(world * _world_to_local(stage, path))
    return light
