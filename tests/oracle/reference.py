"""Reference renderer: an independent NumPy float64 brute-force reading of ``docs/contract.md``.

It is written from the contract alone, never from ``warpshade``, so that the test suite can hold
the renderer to it: the same USD stage in, the same image out, to float32 precision.

Conventions (stated once, used throughout)
------------------------------------------
- USD matrices are **row-vector**: with ``world_from_object = np.array(ComputeLocalToWorldTransform)``
  a point goes to world space as ``p @ M[:3, :3] + M[3, :3]``, a direction as ``d @ M[:3, :3]``
  and a normal as ``n @ inv(M[:3, :3]).T`` (the inverse transpose, written in row form).
- Images are ``(height, width, 4)`` float64 RGBA, row 0 at the **top**, column 0 at the left.
- Geometric normals ``Ng`` face the front side: counter-clockwise winding (in object space) for
  ``orientation = "rightHanded"``, clockwise for ``"leftHanded"``, outward for spheres and cubes;
  they are object-space normals taken to world space by the inverse transpose, so a mirroring
  transform does not turn a surface inside out.
- Everything is brute force: every ray is tested against every triangle and analytic gprim
  (triangles in chunks, all rays at once), nothing is accelerated or approximated. Spheres,
  cubes and the gprims of ``reference_gprims`` are intersected exactly in object space, never
  tessellated; so are Points (a sphere each) and linear BasisCurves (a round cone, the hull
  of two spheres, per segment).

Resolutions of points the contract leaves open are marked ``Contract reading:`` where they are made.
"""

from __future__ import annotations

import dataclasses
import os
import warnings
from collections import defaultdict

import numpy as np
from pxr import Usd, UsdGeom, UsdLux, UsdRender, UsdShade

import reference_gprims

# --- Named constants of the model (docs/contract.md) -------------------------------------------

#: Colour of a gprim without ``primvars:displayColor`` (and of the shader defaults).
DEFAULT_GREY = 0.18
#: Shadow-ray offset, first part: a fraction of the scene bounding-box diagonal, so that the
#: shadow ray clears the surface it starts on whatever the scene's scale.
SHADOW_OFFSET_PER_SCENE_DIAGONAL = 1e-4
#: Shadow-ray offset, second part: a fraction of the hit point's largest coordinate, to stay
#: above float32 rounding of positions far from the origin.
SHADOW_OFFSET_PER_POSITION = 1e-5
#: USD gives orthographic apertures in tenths of a scene unit: aperture units per scene unit.
ORTHOGRAPHIC_APERTURE_PER_UNIT = 10.0
#: UsdPreviewSurface roughness is clamped to this range before ``mh = 2/r^4 - 2``.
ROUGHNESS_RANGE = (0.05, 1.0)
#: Specular reflectance of a dielectric in UsdPreviewSurface's metallic workflow.
DIELECTRIC_SPECULAR = 0.04

#: ``WarpshadePhong`` input name -> default value (ambient, diffuse, specular, shininess).
PHONG_DEFAULTS = {
    "ambient": (0.0, 0.0, 0.0),
    "diffuse": (DEFAULT_GREY,) * 3,
    "specular": (0.0, 0.0, 0.0),
    "shininess": 1.0,
}
#: ``UsdPreviewSurface`` input name -> default value, for the inputs the model reads.
PREVIEW_SURFACE_DEFAULTS = {
    "diffuseColor": (DEFAULT_GREY,) * 3,
    "specularColor": (0.0, 0.0, 0.0),
    "roughness": 0.5,
    "metallic": 0.0,
    "useSpecularWorkflow": 0,
}

#: Physical light units: each light is integrated by the midpoint rule on a
#: PHYSICAL_QUADRATURE x PHYSICAL_QUADRATURE grid over its (u, v) parametrisation.
PHYSICAL_QUADRATURE = 32
#: ... and its visibility (shadowed lights) traced on a coarser PHYSICAL_VISIBILITY^2 grid of the
#: same cells, each fine cell taking its coarse cell's visibility.
PHYSICAL_VISIBILITY = 8
#: Physical light units: shaded points per vectorised step (points x quadrature cells in memory).
_POINTS_PER_STEP = 256

#: How many (triangle, ray) pairs one vectorised intersection step holds in memory.
_PAIRS_PER_CHUNK = 1 << 16

_SMOOTH_SCHEMES = ("catmullClark", "loop")
_FLAT_SCHEMES = ("none", "bilinear")


class ReferenceSceneError(ValueError):
    """The stage asks for something the reference cannot honour; the message names prim and attribute."""


# --- Scene description, as the reference holds it ----------------------------------------------


@dataclasses.dataclass(frozen=True)
class SurfaceConstants:
    """Material constants of the lighting sum: RGB ``ma``, ``md``, ``ms`` and scalar ``mh``."""

    ambient: np.ndarray
    diffuse: np.ndarray
    specular: np.ndarray
    shininess: float


@dataclasses.dataclass
class _Triangles:
    """All rendered mesh triangles in world space, one row per triangle.

    ``p0, p1, p2``: vertices; ``ng``: front-facing unit geometric normal; ``n0, n1, n2``: the
    (unnormalised) world-space shading normals at the corners, to be interpolated
    barycentrically and then normalised; ``double_sided`` and ``surface`` (index into the
    scene's surfaces) per triangle.
    """

    p0: np.ndarray
    p1: np.ndarray
    p2: np.ndarray
    ng: np.ndarray
    n0: np.ndarray
    n1: np.ndarray
    n2: np.ndarray
    double_sided: np.ndarray
    surface: np.ndarray

    @property
    def count(self) -> int:
        return len(self.p0)


@dataclasses.dataclass(frozen=True)
class _Quadric:
    """A ``Sphere`` (``half_extent`` = radius) or ``Cube`` (``half_extent`` = size / 2), centred
    on its object-space origin, or one of `reference_gprims.KINDS` (``parts``: its parts), or
    a "round_cone": one point of a Points prim or one segment of a linear BasisCurves
    (``parts``: `reference_gprims.hull_parts`, placed by its frame)."""

    path: str
    kind: str  # "sphere", "cube", or a reference_gprims kind
    half_extent: float
    world_from_object: np.ndarray
    object_from_world: np.ndarray
    double_sided: bool
    surface: int
    parts: dict | None = None
    corners: np.ndarray | None = None  # world points bounding it, where not its object box


@dataclasses.dataclass(frozen=True)
class _Light:
    """A point light (``position``) or a distant light (``direction`` = unit L), with
    ``radiance`` Is = color * intensity * 2^exposure per channel; ``side`` (unit): a classic
    rect or disk light lights only points P with (P - position).side > 0."""

    path: str
    radiance: np.ndarray
    shadowed: bool
    position: np.ndarray | None = None
    direction: np.ndarray | None = None
    side: np.ndarray | None = None


@dataclasses.dataclass(frozen=True)
class _PhysicalLight:
    """A light in physical units (docs/contract.md, "Physical light units").

    ``kind``: "point" (``value`` = radiant intensity I), "delta" (distant of angle 0, ``value``
    = irradiance on a facing surface), "cone" (distant, ``value`` = radiance L), "sphere",
    "rect", "disk" (``value`` = radiance L, after normalize). World quantities: ``position``
    (centre), ``direction`` (unit, towards a distant light), ``radius`` (sphere),
    ``axis_u``/``axis_v`` (rect edges, disk semi-axes), ``normal`` (the side a rect or disk
    emits to), ``area``, ``half_angle`` (cone, radians).
    """

    path: str
    kind: str
    value: np.ndarray
    shadowed: bool
    position: np.ndarray | None = None
    direction: np.ndarray | None = None
    radius: float = 0.0
    axis_u: np.ndarray | None = None
    axis_v: np.ndarray | None = None
    normal: np.ndarray | None = None
    area: float = 0.0
    half_angle: float = 0.0


@dataclasses.dataclass
class _Scene:
    triangles: _Triangles
    quadrics: list[_Quadric]
    surfaces: list[SurfaceConstants]
    lights: list[_Light]
    ambient: np.ndarray  # Ia, the sum over dome lights
    scene_diagonal: float  # world bounding-box diagonal of all rendered geometry
    physical: bool = False  # lights are _PhysicalLight (docs/contract.md, "Physical light units")
    camera_position: np.ndarray | None = None  # world origin of the camera (contract: |P| is
    # measured from it in the shadow offset)


class _WarningLog:
    """Collects what the reference ignores and warns once per kind, naming the prims."""

    def __init__(self) -> None:
        self._paths: dict[str, list[str]] = defaultdict(list)

    def add(self, kind: str, path: str) -> None:
        if path not in self._paths[kind]:
            self._paths[kind].append(path)

    def emit(self) -> None:
        for kind, paths in self._paths.items():
            warnings.warn(f"reference renderer: {kind}: {', '.join(paths)}", stacklevel=3)


# --- Small vector helpers ------------------------------------------------------------------------


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("...k,...k->...", a, b)


def _normalize(v: np.ndarray) -> np.ndarray:
    """Unit vectors along the last axis; zero vectors stay zero (they are never hit or lit)."""
    length = np.linalg.norm(v, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(length > 0, v / length, 0.0)


def _vec3(value) -> np.ndarray:
    return np.array(value, dtype=np.float64).reshape(3)


def _transform_points(points: np.ndarray, world_from_object: np.ndarray) -> np.ndarray:
    """Row-vector convention: ``[p, 1] @ M`` (affine part only)."""
    return points @ world_from_object[:3, :3] + world_from_object[3, :3]


def _normal_matrix(world_from_object: np.ndarray, path: str) -> np.ndarray:
    """Row form of the inverse transpose: a normal goes to world space as ``n @ this``."""
    try:
        return np.linalg.inv(world_from_object[:3, :3]).T
    except np.linalg.LinAlgError as error:
        raise ReferenceSceneError(f"{path}: singular local-to-world transform, normals undefined") from error


# --- Reading USD ---------------------------------------------------------------------------------


def _time_code(time) -> Usd.TimeCode:
    if time is None:
        return Usd.TimeCode.EarliestTime()
    if isinstance(time, Usd.TimeCode):
        return time
    return Usd.TimeCode(float(time))


def _display_color(gprim: UsdGeom.Gprim, time: Usd.TimeCode) -> np.ndarray:
    """``primvars:displayColor[0]`` (of the flattened value), 0.18 grey if absent or empty."""
    primvar = gprim.GetDisplayColorPrimvar()
    value = primvar.ComputeFlattened(time) if primvar else None
    if value is None or len(value) == 0:
        return np.full(3, DEFAULT_GREY)
    return _vec3(value[0])


def _follow_input(shader_input: UsdShade.Input):
    """Where an input's value comes from.

    Returns ``("own", None)`` for an unconnected input, ``("interface", input)`` for the
    material / node-graph interface input that finally provides it, and ``("driven", None)``
    when a shader output (a texture or another node) drives it.

    Contract reading: with several connection sources the first is used; a chain of interface
    inputs (nested node graphs) is followed to its end.
    """
    current = shader_input
    visited = set()
    while True:
        sources, _invalid = current.GetConnectedSources()
        if not sources:
            return ("own", None) if current is shader_input else ("interface", current)
        source = sources[0]
        source_prim = source.source.GetPrim()
        if source.sourceType != UsdShade.AttributeType.Input or source_prim.IsA(UsdShade.Shader):
            return ("driven", None)
        key = (str(source_prim.GetPath()), str(source.sourceName))
        if key in visited:
            raise ReferenceSceneError(f"{shader_input.GetAttr().GetPath()}: connection cycle")
        visited.add(key)
        current = source.source.GetInput(source.sourceName)


def _input_value(shader: UsdShade.Shader, name: str, default, time, material_path: str, log: _WarningLog):
    """The value an input contributes to the model (see the contract's Materials section).

    Unconnected: its own value, else ``default``. Connected to the material's interface: the
    interface's value, else ``default`` (a connected input's own value is not used, as in USD).
    Driven by a shader output: its own authored value, else ``default``, with one warning per
    material.
    """
    shader_input = shader.GetInput(name)
    if not shader_input:
        return default
    source, interface_input = _follow_input(shader_input)
    if source == "interface":
        value = interface_input.Get(time)
    else:
        if source == "driven":
            log.add("inputs driven by a texture or another shader (own value used) in materials", material_path)
        value = shader_input.Get(time)
    return default if value is None else value


def _surface_of_material(material: UsdShade.Material, time, log: _WarningLog) -> SurfaceConstants | None:
    """Map a bound material to the model's ma, md, ms, mh; ``None`` where the gprim's
    displayColor is to be used instead (no surface shader, or one of another kind)."""
    path = str(material.GetPath())
    shader, _source_name, _source_type = material.ComputeSurfaceSource()
    if not shader:
        log.add("materials without a universal surface shader (displayColor used)", path)
        return None
    shader_id = shader.GetShaderId()

    def value(name, defaults):
        return _input_value(shader, name, defaults[name], time, path, log)

    if shader_id == "WarpshadePhong":
        return SurfaceConstants(
            ambient=_vec3(value("ambient", PHONG_DEFAULTS)),
            diffuse=_vec3(value("diffuse", PHONG_DEFAULTS)),
            specular=_vec3(value("specular", PHONG_DEFAULTS)),
            shininess=float(value("shininess", PHONG_DEFAULTS)),
        )
    if shader_id == "UsdPreviewSurface":
        diffuse_color = _vec3(value("diffuseColor", PREVIEW_SURFACE_DEFAULTS))
        roughness = float(np.clip(float(value("roughness", PREVIEW_SURFACE_DEFAULTS)), *ROUGHNESS_RANGE))
        shininess = 2.0 / roughness**4 - 2.0
        if int(value("useSpecularWorkflow", PREVIEW_SURFACE_DEFAULTS)) == 1:
            specular = _vec3(value("specularColor", PREVIEW_SURFACE_DEFAULTS))
            return SurfaceConstants(diffuse_color, diffuse_color, specular, shininess)
        # Contract reading: metallic is used as authored, not clamped to [0, 1].
        metallic = float(value("metallic", PREVIEW_SURFACE_DEFAULTS))
        return SurfaceConstants(
            ambient=diffuse_color,
            diffuse=diffuse_color * (1.0 - metallic),
            specular=DIELECTRIC_SPECULAR * (1.0 - metallic) + diffuse_color * metallic,
            shininess=shininess,
        )
    log.add(f"surface shaders of another kind (info:id {shader_id!r}; displayColor used) in materials", path)
    return None


class _SurfaceTable:
    """Surfaces in scene order; each material is resolved (and warns) once and shared."""

    def __init__(self, time, log: _WarningLog) -> None:
        self.surfaces: list[SurfaceConstants] = []
        self._by_material: dict[str, int | None] = {}
        self._time = time
        self._log = log

    def index(self, bound_prim: Usd.Prim, display_color: np.ndarray) -> int:
        """Surface index for a gprim or GeomSubset prim, by ``ComputeBoundMaterial``."""
        material, _relationship = UsdShade.MaterialBindingAPI(bound_prim).ComputeBoundMaterial()
        if material:
            key = str(material.GetPath())
            if key not in self._by_material:
                surface = _surface_of_material(material, self._time, self._log)
                self._by_material[key] = None if surface is None else self._append(surface)
            if self._by_material[key] is not None:
                return self._by_material[key]
        # No material, or no usable shader: ma = md = displayColor[0], ms = 0, mh = 0.
        return self._append(SurfaceConstants(display_color, display_color, np.zeros(3), 0.0))

    def _append(self, surface: SurfaceConstants) -> int:
        self.surfaces.append(surface)
        return len(self.surfaces) - 1


def _authored_normals(mesh: UsdGeom.Mesh, time):
    """``(values, interpolation, attribute name)`` of ``primvars:normals`` if authored (indexed
    primvars flattened), else of ``normals``, else ``(None, None, None)``."""
    primvar = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("normals")
    if primvar and primvar.HasAuthoredValue():
        values = primvar.ComputeFlattened(time)
        return np.array(values, dtype=np.float64).reshape(-1, 3), primvar.GetInterpolation(), "primvars:normals"
    attribute = mesh.GetNormalsAttr()
    if attribute.HasAuthoredValue():
        values = attribute.Get(time)
        return np.array(values, dtype=np.float64).reshape(-1, 3), mesh.GetNormalsInterpolation(), "normals"
    return None, None, None


def _mesh_triangles(mesh: UsdGeom.Mesh, time, surfaces: _SurfaceTable, log: _WarningLog):
    """Fan-triangulate one mesh into world space; returns a dict of per-triangle arrays or None."""
    prim = mesh.GetPrim()
    path = str(prim.GetPath())
    points = mesh.GetPointsAttr().Get(time)
    counts = mesh.GetFaceVertexCountsAttr().Get(time)
    indices = mesh.GetFaceVertexIndicesAttr().Get(time)
    if points is None or counts is None or indices is None or len(points) == 0 or len(counts) == 0:
        return None
    points = np.array(points, dtype=np.float64).reshape(-1, 3)
    counts = np.array(counts, dtype=np.int64)
    indices = np.array(indices, dtype=np.int64)
    if np.any(counts < 0) or counts.sum() != len(indices):
        raise ReferenceSceneError(
            f"{path}.faceVertexCounts: sums to {counts.sum()}, faceVertexIndices has {len(indices)}"
        )
    if len(indices) and (indices.min() < 0 or indices.max() >= len(points)):
        raise ReferenceSceneError(f"{path}.faceVertexIndices: index out of range of {len(points)} points")
    holes = set(int(h) for h in (mesh.GetHoleIndicesAttr().Get(time) or []))
    orientation_sign = -1.0 if mesh.GetOrientationAttr().Get(time) == UsdGeom.Tokens.leftHanded else 1.0
    double_sided = bool(mesh.GetDoubleSidedAttr().Get(time))
    scheme = mesh.GetSubdivisionSchemeAttr().Get(time)
    if scheme not in _SMOOTH_SCHEMES + _FLAT_SCHEMES:
        raise ReferenceSceneError(f"{path}.subdivisionScheme: unknown scheme {scheme!r}")

    # Fan triangulation (v0, v_k, v_{k+1}); face_vertex holds positions into faceVertexIndices.
    starts = np.cumsum(counts) - counts
    tri_face, tri_face_vertex = [], []
    for face, (start, count) in enumerate(zip(starts.tolist(), counts.tolist())):
        if face in holes:
            continue
        if count < 3:
            log.add("faces with fewer than 3 vertices skipped in meshes", path)
            continue
        for k in range(1, count - 1):
            tri_face.append(face)
            tri_face_vertex.append((start, start + k, start + k + 1))
    if not tri_face:
        return None
    tri_face = np.array(tri_face, dtype=np.int64)
    tri_face_vertex = np.array(tri_face_vertex, dtype=np.int64)
    tri_point = indices[tri_face_vertex]  # (T, 3) point indices

    world_from_object = np.array(mesh.ComputeLocalToWorldTransform(time), dtype=np.float64)
    normal_from_object = _normal_matrix(world_from_object, path)
    corners_object = points[tri_point]  # (T, 3 corners, 3)
    corners_world = _transform_points(corners_object, world_from_object)

    # Geometric normal: the object-space front-facing face normal by the inverse transpose.
    # Contract reading: this keeps Ng outward under a mirroring (negative-determinant)
    # transform, as for spheres and cubes, rather than re-deriving the winding in world space.
    area_normals = orientation_sign * np.cross(
        corners_object[:, 1] - corners_object[:, 0], corners_object[:, 2] - corners_object[:, 0]
    )
    ng = _normalize(area_normals @ normal_from_object)

    # Shading normals at the three corners, in object space.
    # Authored normals are for polygonal meshes: a subdivision scheme ignores them (as USD).
    values, interpolation, attribute = (_authored_normals(mesh, time) if scheme == "none"
                                        else (None, None, None))
    if values is not None:
        if interpolation == UsdGeom.Tokens.constant:
            lookup = np.zeros_like(tri_point)
        elif interpolation == UsdGeom.Tokens.uniform:
            lookup = np.repeat(tri_face[:, None], 3, axis=1)
        elif interpolation in (UsdGeom.Tokens.vertex, UsdGeom.Tokens.varying):
            lookup = tri_point
        elif interpolation == UsdGeom.Tokens.faceVarying:
            lookup = tri_face_vertex
        else:
            raise ReferenceSceneError(f"{path}.{attribute}: unsupported interpolation {interpolation!r}")
        if lookup.max() >= len(values):
            raise ReferenceSceneError(
                f"{path}.{attribute}: {len(values)} values are too few for {interpolation} interpolation"
            )
        # Contract: each corner normal is taken to world space and normalised before the
        # barycentric interpolation; a zero-length one is replaced by Ng.
        corner_normals = _normalize(values[lookup] @ normal_from_object)
        zero = np.linalg.norm(corner_normals, axis=-1) == 0
        corner_normals = np.where(zero[..., None], ng[:, None, :], corner_normals)
    elif scheme in _SMOOTH_SCHEMES:
        # Smooth cage normals: every rendered face adds its area-weighted normal (its vector
        # area, the sum of its fan triangles' cross products) to each of its points; the sums
        # are normalised per point.
        # Contract reading: the weight is the area of the cage *face* (not of the fan triangles
        # touching the point, which would depend on the triangulation); hole faces add nothing;
        # the per-point sum is normalised in object space before interpolation.
        face_area_normals = np.zeros((len(counts), 3))
        np.add.at(face_area_normals, tri_face, area_normals)
        rendered_faces = np.unique(tri_face)
        face_of_face_vertex = np.repeat(np.arange(len(counts)), counts)
        rendered_face_vertex = np.isin(face_of_face_vertex, rendered_faces)
        vertex_normals = np.zeros_like(points)
        np.add.at(
            vertex_normals,
            indices[rendered_face_vertex],
            face_area_normals[face_of_face_vertex[rendered_face_vertex]],
        )
        corner_normals = _normalize(_normalize(vertex_normals)[tri_point] @ normal_from_object)
    else:
        corner_normals = np.repeat(ng[:, None, :], 3, axis=1)

    # Materials: the gprim's binding, overridden per face by materialBind GeomSubsets.
    display_color = _display_color(mesh, time)
    face_surface = np.full(len(counts), surfaces.index(prim, display_color), dtype=np.int64)
    claimed = np.zeros(len(counts), dtype=bool)
    for subset in UsdShade.MaterialBindingAPI(prim).GetMaterialBindSubsets():
        subset_path = str(subset.GetPath())
        if subset.GetElementTypeAttr().Get(time) != UsdGeom.Tokens.face:
            raise ReferenceSceneError(f"{subset_path}.elementType: materialBind subsets must be of faces")
        faces = np.array(subset.GetIndicesAttr().Get(time) or [], dtype=np.int64)
        if len(faces) and (faces.min() < 0 or faces.max() >= len(counts)):
            raise ReferenceSceneError(f"{subset_path}.indices: face index out of range of {len(counts)} faces")
        # Contract reading: the contract does not say which of two overlapping subsets wins,
        # so overlap is rejected rather than guessed.
        if np.any(claimed[faces]):
            raise ReferenceSceneError(f"{subset_path}.indices: overlaps another materialBind subset")
        claimed[faces] = True
        face_surface[faces] = surfaces.index(subset.GetPrim(), display_color)

    return {
        "p0": corners_world[:, 0],
        "p1": corners_world[:, 1],
        "p2": corners_world[:, 2],
        "ng": ng,
        "n0": corner_normals[:, 0],
        "n1": corner_normals[:, 1],
        "n2": corner_normals[:, 2],
        "double_sided": np.full(len(tri_face), double_sided),
        "surface": face_surface[tri_face],
    }


def _quadric(gprim, kind: str, time, surfaces: _SurfaceTable) -> _Quadric:
    prim = gprim.GetPrim()
    path = str(prim.GetPath())
    parts, half_extent = None, 0.0

    def fail(attribute, value):
        raise ReferenceSceneError(f"{path}.{attribute}: not a valid dimension, got {value}")

    if kind == "sphere":
        half_extent = float(gprim.GetRadiusAttr().Get(time))
        attribute = "radius"
    elif kind == "cube":
        half_extent = 0.5 * float(gprim.GetSizeAttr().Get(time))
        attribute = "size"
    else:
        parts = reference_gprims.read(prim, kind, time, fail)
    if parts is None and not half_extent > 0:
        fail(attribute, prim.GetAttribute(attribute).Get(time))
    world_from_object = np.array(gprim.ComputeLocalToWorldTransform(time), dtype=np.float64)
    _normal_matrix(world_from_object, path)  # rejects singular transforms
    return _Quadric(
        path=path,
        kind=kind,
        half_extent=half_extent,
        world_from_object=world_from_object,
        object_from_world=np.linalg.inv(world_from_object),
        double_sided=bool(gprim.GetDoubleSidedAttr().Get(time)),
        surface=surfaces.index(prim, _display_color(gprim, time)),
        parts=parts,
    )


def _quadric_corners(quadric: _Quadric) -> np.ndarray:
    """World positions of the 8 corners of the object-space bounding box."""
    if quadric.corners is not None:
        return quadric.corners
    if quadric.parts is not None:
        return _transform_points(reference_gprims.corners(quadric.parts), quadric.world_from_object)
    h = quadric.half_extent
    corners = np.array([[x, y, z] for x in (-h, h) for y in (-h, h) for z in (-h, h)])
    return _transform_points(corners, quadric.world_from_object)


def _widths(geom, time):
    """(widths, their interpolation) of a Points or Curves prim; 1.0 constant unauthored."""
    attr = geom.GetWidthsAttr()
    if not attr.HasAuthoredValue():
        return np.array([1.0]), "constant"
    return np.asarray(attr.Get(time), np.float64), geom.GetWidthsInterpolation()


def _round_cone_quadric(path, p0, r0, p1, r1, surface) -> _Quadric:
    """A sphere pair's hull as a quadric: p0, p1 world centres, r0, r1 world radii. Its bound
    is the box of the two spheres (the renderer's scene bound is that)."""
    frame = reference_gprims.round_cone_frame(p0, p1)
    length = float(np.linalg.norm(p1 - p0))
    corners = np.array([c + s * r for c, r in ((p0, r0), (p1, r1)) for s in (-1.0, 1.0)])
    return _Quadric(path=path, kind="round_cone", half_extent=0.0, world_from_object=frame,
                    object_from_world=np.linalg.inv(frame), double_sided=False, surface=surface,
                    parts={"spine": 2, "parts": reference_gprims.hull_parts(r0, r1, length)},
                    corners=corners)


def _round_cone_quadrics(prim, time, surfaces: _SurfaceTable, log: _WarningLog) -> list:
    """Points (a sphere per point) and linear BasisCurves (a round cone per segment) as
    quadrics, in world space: docs/contract.md, "Points and curves". A width is a diameter in
    object space; the world radius is width/2 * |det M|^(1/3)."""
    path = str(prim.GetPath())
    geom = UsdGeom.PointBased(prim)
    world_from_object = np.array(geom.ComputeLocalToWorldTransform(time), dtype=np.float64)
    scale = abs(np.linalg.det(world_from_object[:3, :3])) ** (1.0 / 3.0)
    points = _transform_points(np.asarray(geom.GetPointsAttr().Get(time), np.float64),
                               world_from_object)
    n = len(points)
    primvar = UsdGeom.Gprim(prim).GetDisplayColorPrimvar()
    colors = primvar.ComputeFlattened(time) if primvar.HasValue() else None
    per_point_colors = (colors is not None and len(colors) == n and n > 1
                        and primvar.GetInterpolation() in ("vertex", "varying"))
    constant_surface = surfaces.index(prim, _display_color(UsdGeom.Gprim(prim), time))
    material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()

    def surface(k):
        if per_point_colors and not material:
            return surfaces.index(prim, _vec3(colors[k]))
        return constant_surface

    if prim.IsA(UsdGeom.Points):
        widths, interpolation = _widths(UsdGeom.Points(prim), time)
        # One width per point (vertex, varying), else one for all.
        width = widths if interpolation in ("vertex", "varying") else np.full(n, widths[0])
        radius = 0.5 * scale * width
        return [_round_cone_quadric(path, points[k], radius[k], points[k], radius[k], surface(k))
                for k in range(n)]
    curves = UsdGeom.BasisCurves(prim)
    widths, interpolation = _widths(curves, time)
    if curves.GetTypeAttr().Get(time) != UsdGeom.Tokens.linear:
        log.add("cubic BasisCurves not rendered by the reference", path)
        return []
    counts = np.asarray(curves.GetCurveVertexCountsAttr().Get(time), np.int64)
    periodic = curves.GetWrapAttr().Get(time) == UsdGeom.Tokens.periodic
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    if interpolation in ("vertex", "varying"):  # for a linear curve, both are per vertex
        width = widths
    elif interpolation == "uniform":
        width = np.repeat(widths, counts)
    else:
        width = np.full(n, widths[0])
    radius = 0.5 * scale * np.maximum(width, 0.0)
    out = []
    for start, count in zip(starts, counts):
        # Consecutive vertices; a periodic curve also joins its last vertex to its first.
        ends = [(start + j, start + j + 1) for j in range(count - 1)]
        if periodic:
            ends.append((start + count - 1, start))
        out += [_round_cone_quadric(path, points[a], radius[a], points[b], radius[b],
                                    constant_surface) for a, b in ends]
    return out


def _light_radiance(light_api: UsdLux.LightAPI, time) -> np.ndarray:
    """Is = color * intensity * 2^exposure, per channel."""
    color = _vec3(light_api.GetColorAttr().Get(time))
    intensity = float(light_api.GetIntensityAttr().Get(time))
    exposure = float(light_api.GetExposureAttr().Get(time))
    return color * intensity * 2.0**exposure


def _casts_shadows(prim: Usd.Prim, time, shadows_all: bool) -> bool:
    if shadows_all:
        return True
    return prim.HasAPI(UsdLux.ShadowAPI) and bool(UsdLux.ShadowAPI(prim).GetShadowEnableAttr().Get(time))


def _is_dome(prim: Usd.Prim) -> bool:
    # Contract reading: DomeLight_1 (the newer dome schema) is treated as a DomeLight too.
    dome_1 = getattr(UsdLux, "DomeLight_1", None)
    return prim.IsA(UsdLux.DomeLight) or (dome_1 is not None and prim.IsA(dome_1))


def _physical_light(prim: Usd.Prim, time, shadows_all: bool, log: _WarningLog):
    """The contract's physical reading of one SphereLight, RectLight, DiskLight or
    DistantLight prim, or None (with a warning) for a light that delivers nothing."""
    path = str(prim.GetPath())
    light_api = UsdLux.LightAPI(prim)
    radiance = _light_radiance(light_api, time)
    if light_api.GetEnableColorTemperatureAttr().Get(time):
        temperature = float(light_api.GetColorTemperatureAttr().Get(time))
        radiance = radiance * _vec3(UsdLux.BlackbodyTemperatureAsRgb(temperature))
    normalize = bool(light_api.GetNormalizeAttr().Get(time))
    shadowed = _casts_shadows(prim, time, shadows_all)
    # Row-vector matrix: rows 0-2 are the images of the local axes, row 3 the origin.
    world_from_light = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time), np.float64)
    x_axis, y_axis, z_axis, origin = (world_from_light[k, :3] for k in range(4))

    def nonnegative(name: str) -> float:
        value = float(prim.GetAttribute(name).Get(time))
        if not (np.isfinite(value) and value >= 0):
            raise ReferenceSceneError(f"{path}.{name}: {value} is not a non-negative number")
        return value

    if prim.IsA(UsdLux.SphereLight):
        radius = nonnegative("inputs:radius") * abs(np.linalg.det(world_from_light[:3, :3])) ** (1.0 / 3.0)
        if UsdLux.SphereLight(prim).GetTreatAsPointAttr().Get(time) or radius == 0:
            # The sphere's far field: I = pi r^2 L, or L / 4 when normalized.
            intensity = radiance / 4.0 if normalize else radiance * np.pi * radius**2
            return _PhysicalLight(path, "point", intensity, shadowed, position=origin)
        if normalize:
            radiance = radiance / (4.0 * np.pi * radius**2)
        return _PhysicalLight(path, "sphere", radiance, shadowed, position=origin, radius=radius)
    if prim.IsA(UsdLux.RectLight) or prim.IsA(UsdLux.DiskLight):
        if prim.IsA(UsdLux.RectLight):
            axis_u = nonnegative("inputs:width") * x_axis
            axis_v = nonnegative("inputs:height") * y_axis
            area = np.linalg.norm(np.cross(axis_u, axis_v))
            kind = "rect"
        else:
            radius = nonnegative("inputs:radius")
            axis_u, axis_v = radius * x_axis, radius * y_axis
            area = np.pi * np.linalg.norm(np.cross(axis_u, axis_v))
            kind = "disk"
        if area == 0:
            log.add("rect and disk lights of zero area ignored", path)
            return None
        normal = _normalize(np.cross(axis_u, axis_v))
        if np.dot(normal, -z_axis) < 0:  # it emits towards its local -Z
            normal = -normal
        if normalize:
            radiance = radiance / area
        return _PhysicalLight(path, kind, radiance, shadowed, position=origin, axis_u=axis_u,
                              axis_v=axis_v, normal=normal, area=area)
    # DistantLight: a cone of half-angle angle/2 around its world +Z axis.
    angle = nonnegative("inputs:angle")
    if angle >= 360:
        raise ReferenceSceneError(f"{path}.inputs:angle: {angle} is not below 360")
    half_angle = np.radians(angle) / 2.0
    direction = _normalize(z_axis)
    if angle == 0:
        if not normalize:
            log.add("distant lights of angle 0 without normalize deliver nothing", path)
            return None
        return _PhysicalLight(path, "delta", radiance, shadowed, direction=direction)
    if normalize:
        radiance = radiance / (np.pi * np.sin(min(half_angle, np.pi / 2)) ** 2)
    return _PhysicalLight(path, "cone", radiance, shadowed, direction=direction, half_angle=half_angle)


def _load_scene(stage: Usd.Stage, time, shadows_all: bool, log: _WarningLog,
                physical: bool = False) -> _Scene:
    surfaces = _SurfaceTable(time, log)
    triangle_parts: list[dict] = []
    quadrics: list[_Quadric] = []
    lights: list[_Light] = []
    ambient = np.zeros(3)

    for prim in Usd.PrimRange(stage.GetPseudoRoot(), Usd.TraverseInstanceProxies()):
        if prim.IsPseudoRoot():
            continue
        is_light = prim.HasAPI(UsdLux.LightAPI)
        is_gprim = prim.IsA(UsdGeom.Gprim)
        if not (is_light or is_gprim):
            continue
        imageable = UsdGeom.Imageable(prim)
        if imageable.ComputeVisibility(time) == UsdGeom.Tokens.invisible:
            continue
        path = str(prim.GetPath())

        if is_light and physical:
            light_api = UsdLux.LightAPI(prim)
            if _is_dome(prim):
                ambient = ambient + _light_radiance(light_api, time) * (
                    _vec3(UsdLux.BlackbodyTemperatureAsRgb(float(light_api.GetColorTemperatureAttr().Get(time))))
                    if light_api.GetEnableColorTemperatureAttr().Get(time) else 1.0)
            elif any(prim.IsA(t) for t in (UsdLux.SphereLight, UsdLux.RectLight, UsdLux.DiskLight,
                                           UsdLux.DistantLight)):
                light = _physical_light(prim, time, shadows_all, log)
                if light is not None:
                    lights.append(light)
            else:
                log.add(f"lights of unsupported type {prim.GetTypeName() or 'with LightAPI'} ignored", path)
        elif is_light:
            light_api = UsdLux.LightAPI(prim)
            if prim.IsA(UsdLux.SphereLight):
                world_from_light = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time))
                lights.append(_Light(path, _light_radiance(light_api, time), _casts_shadows(prim, time, shadows_all),
                                     position=world_from_light[3, :3].astype(np.float64)))
            elif any(prim.IsA(t) for t in (UsdLux.RectLight, UsdLux.DiskLight, UsdLux.CylinderLight)):
                # Classic: a point light at the centre; a rect or disk lights only the side its
                # local -Z points to (the half-space beyond its XY plane).
                world_from_light = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time))
                side = None
                if not prim.IsA(UsdLux.CylinderLight):
                    side = _normalize(np.cross(world_from_light[0, :3], world_from_light[1, :3]))
                    if np.dot(side, -world_from_light[2, :3]) < 0:
                        side = -side
                lights.append(_Light(path, _light_radiance(light_api, time), _casts_shadows(prim, time, shadows_all),
                                     position=world_from_light[3, :3].astype(np.float64), side=side))
            elif prim.IsA(UsdLux.DistantLight):
                world_from_light = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(time))
                # The light shines along its local -Z, so L is its world +Z axis (row 2, row-vector).
                direction = _normalize(world_from_light[2, :3].astype(np.float64))
                lights.append(_Light(path, _light_radiance(light_api, time), _casts_shadows(prim, time, shadows_all),
                                     direction=direction))
            elif _is_dome(prim):
                ambient = ambient + _light_radiance(light_api, time)
                texture = prim.GetAttribute("inputs:texture:file").Get(time)
                if texture is not None and texture.path:
                    log.add("dome light textures ignored", path)
            else:
                log.add(f"lights of unsupported type {prim.GetTypeName() or 'with LightAPI'} ignored", path)

        if is_gprim:
            if imageable.ComputePurpose() in (UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy):
                continue
            if prim.IsA(UsdGeom.Mesh):
                part = _mesh_triangles(UsdGeom.Mesh(prim), time, surfaces, log)
                if part is not None:
                    triangle_parts.append(part)
            elif prim.IsA(UsdGeom.Sphere):
                quadrics.append(_quadric(UsdGeom.Sphere(prim), "sphere", time, surfaces))
            elif prim.IsA(UsdGeom.Cube):
                quadrics.append(_quadric(UsdGeom.Cube(prim), "cube", time, surfaces))
            elif reference_gprims.kind_of(prim):
                quadrics.append(_quadric(UsdGeom.Gprim(prim), reference_gprims.kind_of(prim),
                                         time, surfaces))
            elif prim.IsA(UsdGeom.Points) or prim.IsA(UsdGeom.BasisCurves):
                quadrics += _round_cone_quadrics(prim, time, surfaces, log)
            else:
                log.add(f"gprims of unsupported type {prim.GetTypeName()} not rendered", path)

    fields = [f.name for f in dataclasses.fields(_Triangles)]
    if triangle_parts:
        triangles = _Triangles(**{name: np.concatenate([part[name] for part in triangle_parts]) for name in fields})
    else:
        empty = np.zeros((0, 3))
        triangles = _Triangles(empty, empty, empty, empty, empty, empty, empty,
                               np.zeros(0, dtype=bool), np.zeros(0, dtype=np.int64))

    # Scene bound: rendered triangle vertices and the transformed object boxes of quadrics.
    bound_points = [triangles.p0, triangles.p1, triangles.p2] + [_quadric_corners(q) for q in quadrics]
    bound_points = np.concatenate(bound_points)
    diagonal = float(np.linalg.norm(bound_points.max(axis=0) - bound_points.min(axis=0))) if len(bound_points) else 0.0

    return _Scene(triangles, quadrics, surfaces.surfaces, lights, ambient, diagonal, physical=physical)


# --- Camera rays -------------------------------------------------------------------------------


def _conformed_apertures(stage, h_aperture, v_aperture, width, height, time):
    """UsdRender's aspectRatioConformPolicy: fit the apertures to the image aspect
    width * pixelAspectRatio / height. Settings from the stage's render settings prim (its
    renderSettingsPrimPath, else its only UsdRender.Settings), else the schema fallbacks."""
    path = stage.GetMetadata("renderSettingsPrimPath")
    if path:
        settings = UsdRender.Settings(stage.GetPrimAtPath(path))
    else:
        found = [p for p in stage.Traverse() if p.IsA(UsdRender.Settings)]
        settings = UsdRender.Settings(found[0]) if len(found) == 1 else None
    pixel_aspect, policy = 1.0, "expandAperture"
    if settings:
        pixel_aspect = float(settings.GetPixelAspectRatioAttr().Get(time) or 1.0)
        policy = settings.GetAspectRatioConformPolicyAttr().Get(time) or "expandAperture"
    image_aspect = width * pixel_aspect / height
    aperture_aspect = h_aperture / v_aperture
    if policy == "adjustPixelAspectRatio" or abs(image_aspect - aperture_aspect) <= 1e-9 * image_aspect:
        return h_aperture, v_aperture
    grow_width = {
        "adjustApertureWidth": True,
        "adjustApertureHeight": False,
        "expandAperture": image_aspect > aperture_aspect,  # widen the narrower side
        "cropAperture": image_aspect < aperture_aspect,  # narrow the wider side
    }[policy]
    if grow_width:
        return v_aperture * image_aspect, v_aperture
    return h_aperture, h_aperture / image_aspect


def _camera_rays(stage: Usd.Stage, camera_path: str, width: int, height: int, offsets: np.ndarray, time):
    """World-space ray origins and unit directions, shape ``(height, width, S, 3)``.

    ``offsets[j, i, s] = (ox, oy)`` places sample s inside pixel (column i, row j): ``ox`` to the
    right, ``oy`` downwards from the pixel's top-left corner; (0.5, 0.5) is the pixel centre.
    """
    prim = stage.GetPrimAtPath(camera_path)
    if not prim or not prim.IsA(UsdGeom.Camera):
        raise ReferenceSceneError(f"{camera_path}: no UsdGeom.Camera at this path")
    camera = UsdGeom.Camera(prim)
    h_aperture = float(camera.GetHorizontalApertureAttr().Get(time))
    v_aperture = float(camera.GetVerticalApertureAttr().Get(time))
    focal_length = float(camera.GetFocalLengthAttr().Get(time))
    # The window's centre on the aperture plane, in aperture units (conforming keeps it).
    h_offset = float(camera.GetHorizontalApertureOffsetAttr().Get(time) or 0.0)
    v_offset = float(camera.GetVerticalApertureOffsetAttr().Get(time) or 0.0)
    projection = camera.GetProjectionAttr().Get(time)
    world_from_camera = np.array(camera.ComputeLocalToWorldTransform(time), dtype=np.float64)

    h_aperture, v_aperture = _conformed_apertures(stage, h_aperture, v_aperture, width, height, time)

    columns = np.arange(width, dtype=np.float64)[None, :, None]
    rows = np.arange(height, dtype=np.float64)[:, None, None]
    x = 2.0 * (columns + offsets[..., 0]) / width - 1.0
    y = 1.0 - 2.0 * (rows + offsets[..., 1]) / height
    zeros = np.zeros_like(x)

    if projection == UsdGeom.Tokens.perspective:
        if not focal_length > 0:
            raise ReferenceSceneError(f"{camera_path}.focalLength: must be positive, got {focal_length}")
        origins_camera = np.zeros(x.shape + (3,))
        directions_camera = np.stack(
            [(x * h_aperture / 2.0 + h_offset) / focal_length, (y * v_aperture / 2.0 + v_offset) / focal_length,
             zeros - 1.0], axis=-1
        )
    elif projection == UsdGeom.Tokens.orthographic:
        half_width = h_aperture / 2.0 / ORTHOGRAPHIC_APERTURE_PER_UNIT
        half_height = v_aperture / 2.0 / ORTHOGRAPHIC_APERTURE_PER_UNIT
        origins_camera = np.stack([x * half_width + h_offset / ORTHOGRAPHIC_APERTURE_PER_UNIT,
                                   y * half_height + v_offset / ORTHOGRAPHIC_APERTURE_PER_UNIT, zeros], axis=-1)
        directions_camera = np.stack([zeros, zeros, zeros - 1.0], axis=-1)
    else:
        raise ReferenceSceneError(f"{camera_path}.projection: unsupported projection {projection!r}")

    origins = _transform_points(origins_camera, world_from_camera)
    directions = _normalize(directions_camera @ world_from_camera[:3, :3])
    return origins, directions


# --- Intersection ------------------------------------------------------------------------------


def _triangle_chunk_hits(origins, directions, t_range, p0, e1, e2):
    """Möller–Trumbore for C triangles against R rays.

    ``p0`` (C, 3) is each triangle's first vertex and ``e1 = p1 - p0``, ``e2 = p2 - p0`` its
    edges. Returns ``(t, u, v)`` of shape (C, R) with ``t = inf`` where the ray misses the
    triangle or the hit lies outside the open range ``t_range = (t_min, t_max)``; the hit point
    is ``(1-u-v) p0 + u p1 + v p2``. Edges and vertices count as inside. Written per component
    (arrays of shape (C, R)) to keep the brute force affordable.
    """
    t_min, t_max = t_range
    dx, dy, dz = (directions[None, :, k] for k in range(3))
    e1x, e1y, e1z = (e1[:, k, None] for k in range(3))
    e2x, e2y, e2z = (e2[:, k, None] for k in range(3))
    # pvec = d x e2, det = e1 . pvec
    px = dy * e2z - dz * e2y
    py = dz * e2x - dx * e2z
    pz = dx * e2y - dy * e2x
    det = e1x * px + e1y * py + e1z * pz
    # tvec = o - p0, qvec = tvec x e1
    tx = origins[None, :, 0] - p0[:, 0, None]
    ty = origins[None, :, 1] - p0[:, 1, None]
    tz = origins[None, :, 2] - p0[:, 2, None]
    qx = ty * e1z - tz * e1y
    qy = tz * e1x - tx * e1z
    qz = tx * e1y - ty * e1x
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_det = 1.0 / det
        u = (tx * px + ty * py + tz * pz) * inv_det
        v = (dx * qx + dy * qy + dz * qz) * inv_det
        t = (e2x * qx + e2y * qy + e2z * qz) * inv_det
        hit = (det != 0) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > t_min) & (t < t_max)
    return np.where(hit, t, np.inf), u, v


def _triangle_chunks(triangles: _Triangles, ray_count: int):
    """Slices of the triangle list small enough that a chunk of (triangle, ray) pairs fits."""
    step = max(1, _PAIRS_PER_CHUNK // max(ray_count, 1))
    for start in range(0, triangles.count, step):
        yield slice(start, min(start + step, triangles.count))


def _quadric_hit(quadric: _Quadric, origins, directions, t_range):
    """Nearest object-space intersection with a sphere or cube in the open range ``t_range``.

    The ray is taken to object space unnormalised, so its parameter t is the world one.
    Returns t of shape (R,), ``inf`` on a miss.
    """
    t_min, t_max = t_range
    o = _transform_points(origins, quadric.object_from_world)
    d = directions @ quadric.object_from_world[:3, :3]
    h = quadric.half_extent
    if quadric.parts is not None:
        t = reference_gprims.part_hits(quadric.parts, o, d)
        return np.where((t > t_min) & (t < t_max), t, np.inf).min(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        if quadric.kind == "sphere":
            # |o + t d|^2 = r^2, roots by the numerically stable form.
            a = _dot(d, d)
            b = 2.0 * _dot(o, d)
            c = _dot(o, o) - h * h
            discriminant = b * b - 4.0 * a * c
            q = -0.5 * (b + np.copysign(np.sqrt(np.maximum(discriminant, 0.0)), b))
            roots = np.stack([q / a, c / q])
            near, far = roots.min(axis=0), roots.max(axis=0)
            present = discriminant >= 0
        else:
            # Slab test on [-h, h]^3; an axis-parallel ray is inside or outside its slab for all t.
            t1 = (-h - o) / d
            t2 = (h - o) / d
            parallel = d == 0
            inside_slab = np.abs(o) <= h
            slab_near = np.where(parallel, np.where(inside_slab, -np.inf, np.inf), np.minimum(t1, t2))
            slab_far = np.where(parallel, np.where(inside_slab, np.inf, -np.inf), np.maximum(t1, t2))
            near, far = slab_near.max(axis=1), slab_far.min(axis=1)
            present = near <= far
    near_ok = present & (near > t_min) & (near < t_max)
    far_ok = present & (far > t_min) & (far < t_max)
    return np.where(near_ok, near, np.where(far_ok, far, np.inf))


@dataclasses.dataclass
class _Hit:
    """Closest hit per ray: ``t`` (inf on miss), ``shape`` (-1 miss, 0 a triangle, k + 1 quadric
    k), ``index`` (the triangle) and barycentrics ``u, v``."""

    t: np.ndarray
    shape: np.ndarray
    index: np.ndarray
    u: np.ndarray
    v: np.ndarray


def _closest_hit(scene: _Scene, origins, directions) -> _Hit:
    """Closest intersection with t > 0 over all triangles, spheres and cubes (ties: first in
    scene order)."""
    count = len(origins)
    hit = _Hit(
        t=np.full(count, np.inf),
        shape=np.full(count, -1),
        index=np.zeros(count, dtype=np.int64),
        u=np.zeros(count),
        v=np.zeros(count),
    )
    rays = np.arange(count)
    tris = scene.triangles
    for chunk in _triangle_chunks(tris, count):
        p0 = tris.p0[chunk]
        t, u, v = _triangle_chunk_hits(origins, directions, (0.0, np.inf), p0, tris.p1[chunk] - p0, tris.p2[chunk] - p0)
        best = np.argmin(t, axis=0)
        best_t = t[best, rays]
        closer = best_t < hit.t
        hit.t[closer] = best_t[closer]
        hit.shape[closer] = 0
        hit.index[closer] = chunk.start + best[closer]
        hit.u[closer] = u[best, rays][closer]
        hit.v[closer] = v[best, rays][closer]
    for k, quadric in enumerate(scene.quadrics):
        t = _quadric_hit(quadric, origins, directions, (0.0, np.inf))
        closer = t < hit.t
        hit.t[closer] = t[closer]
        hit.shape[closer] = k + 1
    return hit


def _any_hit(scene: _Scene, origins, directions, t_range) -> np.ndarray:
    """Whether anything (single- or double-sided) lies on each ray within the open ``t_range``."""
    occluded = np.zeros(len(origins), dtype=bool)
    tris = scene.triangles
    for chunk in _triangle_chunks(tris, len(origins)):
        p0 = tris.p0[chunk]
        t, _u, _v = _triangle_chunk_hits(origins, directions, t_range, p0, tris.p1[chunk] - p0, tris.p2[chunk] - p0)
        occluded |= np.isfinite(t).any(axis=0)
    for quadric in scene.quadrics:
        occluded |= np.isfinite(_quadric_hit(quadric, origins, directions, t_range))
    return occluded


# --- Shading -----------------------------------------------------------------------------------


def _hit_normals(scene: _Scene, hit: _Hit, origins, directions):
    """Hit point P, geometric normal Ng, shading normal N (unit, world space, after the
    doubleSided flip) and surface index, for rays that hit."""
    count = len(origins)
    points = origins + hit.t[:, None] * directions
    ng = np.zeros((count, 3))
    n = np.zeros((count, 3))
    double_sided = np.zeros(count, dtype=bool)
    surface = np.zeros(count, dtype=np.int64)

    on_triangle = hit.shape == 0
    if on_triangle.any():
        tris = scene.triangles
        index = hit.index[on_triangle]
        u = hit.u[on_triangle][:, None]
        v = hit.v[on_triangle][:, None]
        ng[on_triangle] = tris.ng[index]
        n[on_triangle] = _normalize((1.0 - u - v) * tris.n0[index] + u * tris.n1[index] + v * tris.n2[index])
        double_sided[on_triangle] = tris.double_sided[index]
        surface[on_triangle] = tris.surface[index]

    for k, quadric in enumerate(scene.quadrics):
        on_quadric = hit.shape == k + 1
        if not on_quadric.any():
            continue
        p_object = _transform_points(points[on_quadric], quadric.object_from_world)
        if quadric.parts is not None:
            # The part the ray met first (the same closed forms as the hit).
            o = _transform_points(origins[on_quadric], quadric.object_from_world)
            d = directions[on_quadric] @ quadric.object_from_world[:3, :3]
            t = reference_gprims.part_hits(quadric.parts, o, d)
            first = np.argmin(np.where(t > 0, t, np.inf), axis=0)
            owner = np.array(reference_gprims.part_owner(quadric.parts))[first]
            normal_object = reference_gprims.part_normals(quadric.parts, owner, p_object)
        elif quadric.kind == "sphere":
            normal_object = p_object / quadric.half_extent
        else:
            # The cube face hit is the axis where the point reaches the box's half extent.
            axis = np.argmax(np.abs(p_object), axis=1)
            normal_object = np.zeros_like(p_object)
            rows = np.arange(len(p_object))
            normal_object[rows, axis] = np.sign(p_object[rows, axis])
        normal = _normalize(normal_object @ quadric.object_from_world[:3, :3].T)
        ng[on_quadric] = normal
        n[on_quadric] = normal
        double_sided[on_quadric] = quadric.double_sided
        surface[on_quadric] = quadric.surface

    # doubleSided: a back-facing hit is shaded as the front of the flipped surface.
    flip = double_sided & (_dot(directions, ng) > 0)
    ng[flip] = -ng[flip]
    n[flip] = -n[flip]
    return points, ng, n, surface


def _shade(scene: _Scene, origins, directions, hit: _Hit) -> np.ndarray:
    """RGB of the lighting sum for rays that hit (all rows of the inputs hit)."""
    points, ng, n, surface_index = _hit_normals(scene, hit, origins, directions)
    surfaces = scene.surfaces
    ma = np.array([s.ambient for s in surfaces])[surface_index]
    md = np.array([s.diffuse for s in surfaces])[surface_index]
    ms = np.array([s.specular for s in surfaces])[surface_index]
    mh = np.array([s.shininess for s in surfaces])[surface_index]

    view = -directions
    facing_viewer = _dot(view, n) >= 0  # diffuse and specular are 0 where V.N < 0

    # Ambient: ma * Ia.
    color = ma * scene.ambient

    # Shadow-ray origin offset, per hit point (see the contract's Shadows section).
    offset = (
        SHADOW_OFFSET_PER_SCENE_DIAGONAL * scene.scene_diagonal
        + SHADOW_OFFSET_PER_POSITION * np.abs(points - scene.camera_position).max(axis=1)
    )

    if scene.physical:
        lit = _shade_physical(scene, points, ng, n, view, md, ms, mh, offset)
        return color + np.where(facing_viewer[:, None], lit, 0.0)

    for light in scene.lights:
        if light.position is not None:
            light_vector = _normalize(light.position - points)
        else:
            light_vector = np.broadcast_to(light.direction, points.shape)
        n_dot_l = _dot(n, light_vector)

        # Diffuse: md * Is * max(0, N.L).
        diffuse = md * light.radiance * np.maximum(0.0, n_dot_l)[:, None]
        # Specular: ms * Is * max(0, R.V)^mh with R = 2(N.L)N - L, 0 where L.N < 0; 0^0 = 1.
        reflected = 2.0 * n_dot_l[:, None] * n - light_vector
        r_dot_v = np.maximum(0.0, _dot(reflected, view))
        specular = ms * light.radiance * np.power(r_dot_v, mh)[:, None]
        specular[n_dot_l < 0] = 0.0

        lit = facing_viewer.copy()
        if light.side is not None:
            lit &= _dot(points - light.position, light.side) > 0
        if light.shadowed:
            # Shadow ray from P pushed along Ng to the light's side, to the light (or unbounded).
            side = np.where(_dot(ng, light_vector) >= 0, 1.0, -1.0)
            shadow_origins = points + (side * offset)[:, None] * ng
            if light.position is not None:
                to_light = light.position - shadow_origins
                distance = np.linalg.norm(to_light, axis=1)
                occluded = _any_hit(scene, shadow_origins, _normalize(to_light), (0.0, distance))
            else:
                occluded = _any_hit(scene, shadow_origins, np.ascontiguousarray(light_vector), (0.0, np.inf))
            lit &= ~occluded
        color += np.where(lit[:, None], diffuse + specular, 0.0)
    return color


def _basis(axis: np.ndarray):
    """Two unit vectors completing each unit row of ``axis`` (..., 3) to an orthonormal basis."""
    helper = np.where(np.abs(axis[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    u = _normalize(np.cross(helper, axis))
    return u, np.cross(axis, u)


def _light_quadrature(light: _PhysicalLight, points: np.ndarray, n: np.ndarray, cells: int):
    """The midpoint rule over ``cells`` x ``cells`` cells of the light's (u, v), from each point.

    Returns ``omega`` (P, S, 3) unit directions towards the cell's point of the light, ``g``
    (P, S) with the cell's irradiance ``E_s = value * g`` (receiver's cosine and the cell's
    weight included) and ``t`` (P, S), the distance to that point (inf for distant lights).
    """
    a = (np.arange(cells) + 0.5) / cells
    u, v = (c.ravel() for c in np.meshgrid(a, a, indexing="ij"))
    weight = 1.0 / cells**2
    count = len(points)
    if light.kind in ("point", "delta"):
        if light.kind == "point":
            to_light = light.position - points
            d = np.linalg.norm(to_light, axis=1)
            omega = to_light / d[:, None]
            g = np.maximum(0.0, _dot(n, omega)) / d**2
        else:
            omega = np.broadcast_to(light.direction, points.shape)
            d = np.full(count, np.inf)
            g = np.maximum(0.0, _dot(n, omega))
        return omega[:, None, :], g[:, None], d[:, None]
    if light.kind in ("cone", "sphere"):
        # Uniform in solid angle over a cone: cos(theta) = 1 - u (1 - cos(theta_max)), phi = 2 pi v.
        if light.kind == "cone":
            axis = np.broadcast_to(light.direction, points.shape)
            one_minus_cos = np.full(count, 1.0 - np.cos(light.half_angle))
            inside = np.zeros(count, dtype=bool)
        else:
            to_centre = light.position - points
            d = np.linalg.norm(to_centre, axis=1)
            inside = d <= light.radius
            axis = to_centre / d[:, None]
            sin_max = np.minimum(light.radius / d, 1.0)
            one_minus_cos = 1.0 - np.sqrt(1.0 - sin_max**2)
        cos_theta = 1.0 - u[None, :] * one_minus_cos[:, None]
        sin_theta = np.sqrt(np.maximum(0.0, 1.0 - cos_theta**2))
        phi = 2.0 * np.pi * v[None, :]
        e1, e2 = _basis(axis)
        omega = (cos_theta[..., None] * axis[:, None, :]
                 + (sin_theta * np.cos(phi))[..., None] * e1[:, None, :]
                 + (sin_theta * np.sin(phi))[..., None] * e2[:, None, :])
        solid_angle = 2.0 * np.pi * one_minus_cos
        g = np.maximum(0.0, np.einsum("pk,psk->ps", n, omega)) * (solid_angle * weight)[:, None]
        g[inside] = 0.0  # one-sided: nothing inside a sphere light
        if light.kind == "cone":
            t = np.full(g.shape, np.inf)
        else:
            b = np.einsum("psk,pk->ps", omega, to_centre)
            t = b - np.sqrt(np.maximum(0.0, light.radius**2 - (d[:, None] ** 2 - b**2)))
        return omega, g, t
    # Rect and disk: uniform in area.
    if light.kind == "rect":
        q = light.position + (u - 0.5)[:, None] * light.axis_u + (v - 0.5)[:, None] * light.axis_v
    else:
        rho, phi = np.sqrt(u), 2.0 * np.pi * v
        q = (light.position + (rho * np.cos(phi))[:, None] * light.axis_u
             + (rho * np.sin(phi))[:, None] * light.axis_v)
    w = q[None, :, :] - points[:, None, :]
    t = np.linalg.norm(w, axis=2)
    omega = w / t[..., None]
    cos_light = np.maximum(0.0, -(omega @ light.normal))
    g = (np.maximum(0.0, np.einsum("pk,psk->ps", n, omega)) * cos_light * light.area * weight) / t**2
    return omega, g, t


def _physical_visibility(scene: _Scene, light: _PhysicalLight, points, n, ng, offset):
    """(P, Sv) visibility of the light's PHYSICAL_VISIBILITY^2 coarse cells, shadow rays lifted
    as in the contract's Shadows section and ending at the cell's point of the light."""
    omega, _g, t = _light_quadrature(light, points, n, PHYSICAL_VISIBILITY)
    count, cells = t.shape
    side = np.where(np.einsum("pk,psk->ps", ng, omega) >= 0, 1.0, -1.0)
    origins = points[:, None, :] + (side * offset[:, None])[..., None] * ng[:, None, :]
    if np.isfinite(t).all():
        to_light = points[:, None, :] + omega * t[..., None] - origins
        distance = np.linalg.norm(to_light, axis=2)
        directions = to_light / distance[..., None]
    else:
        distance = np.full(t.shape, np.inf)
        directions = omega
    occluded = _any_hit(scene, origins.reshape(-1, 3), np.ascontiguousarray(directions.reshape(-1, 3)),
                        (0.0, distance.reshape(-1)))
    return ~occluded.reshape(count, cells)


def _shade_physical(scene: _Scene, points, ng, n, view, md, ms, mh, offset) -> np.ndarray:
    """Diffuse and specular of the physical sum (ambient and the V.N test are the caller's)."""
    color = np.zeros_like(points)
    fine, coarse = PHYSICAL_QUADRATURE, PHYSICAL_VISIBILITY
    # Which coarse visibility cell each fine cell lies in (both grids indexed u-major).
    a = np.arange(fine) * coarse // fine
    coarse_cell = (a[:, None] * coarse + a[None, :]).ravel()
    for light in scene.lights:
        cells = 1 if light.kind in ("point", "delta") else fine
        for start in range(0, len(points), _POINTS_PER_STEP):
            rows = slice(start, start + _POINTS_PER_STEP)
            omega, g, _t = _light_quadrature(light, points[rows], n[rows], cells)
            if light.shadowed:
                visible = _physical_visibility(scene, light, points[rows], n[rows], ng[rows], offset[rows])
                g = g * (visible if cells == 1 else visible[:, coarse_cell])
            # Specular lobe per cell: max(0, R.V)^mh, R = 2 (N.w) N - w, 0 where N.w < 0.
            n_dot_w = np.einsum("pk,psk->ps", n[rows], omega)
            reflected = 2.0 * n_dot_w[..., None] * n[rows][:, None, :] - omega
            r_dot_v = np.maximum(0.0, np.einsum("psk,pk->ps", reflected, view[rows]))
            lobe = np.where(n_dot_w >= 0, np.power(r_dot_v, mh[rows][:, None]), 0.0)
            irradiance = g.sum(axis=1)[:, None] * light.value
            specular = (g * lobe).sum(axis=1)[:, None] * light.value
            color[rows] += (md[rows] * irradiance + ms[rows] * specular) / np.pi
    return color


# --- Entry point -------------------------------------------------------------------------------


def render_reference(stage, width, height, camera_path, time=None, shadows_all=False, samples=None,
                     light_units="classic") -> np.ndarray:
    """Render a USD stage by the warpshade contract, brute force in NumPy float64.

    Args:
        stage: a ``pxr.Usd.Stage``, or a path to a USD file to open.
        width, height: image size in pixels.
        camera_path: path of the ``UsdGeom.Camera`` prim to look through.
        time: a time code (float or ``Usd.TimeCode``); ``None`` means ``Usd.TimeCode.EarliestTime()``.
        shadows_all: every light casts shadows (``--shadows``), not only those with an enabled
            ``UsdLux.ShadowAPI``.
        light_units: "classic" (the contract's Is) or "physical" (its "Physical light units":
            each light integrated by the midpoint rule on PHYSICAL_QUADRATURE^2 cells, visibility
            on PHYSICAL_VISIBILITY^2 of them).
        samples: ``None`` for one ray through each pixel centre, or an array of shape
            ``(height, width, S, 2)`` of sub-pixel offsets in [0, 1)^2 (``[..., 0]`` to the right,
            ``[..., 1]`` downwards from the pixel's top-left corner) whose S results are averaged.

    Returns:
        float64 array ``(height, width, 4)``: RGBA, row 0 at the top; A = 1 where the camera ray
        hits, and R = G = B = A = 0 where it misses (averaged over the samples).

    Raises:
        ReferenceSceneError: the camera is missing or malformed, or the scene holds something the
            reference cannot honour (the message names the prim and attribute).
        ValueError: ``samples`` has the wrong shape or values outside [0, 1).
    """
    if not isinstance(stage, Usd.Stage):
        path = os.fspath(stage)
        opened = Usd.Stage.Open(path)
        if opened is None:
            raise ReferenceSceneError(f"{path}: cannot open as a USD stage")
        stage = opened
    if samples is None:
        offsets = np.full((height, width, 1, 2), 0.5)
    else:
        offsets = np.asarray(samples, dtype=np.float64)
        if offsets.ndim != 4 or offsets.shape[:2] != (height, width) or offsets.shape[3] != 2 or offsets.shape[2] < 1:
            raise ValueError(f"samples must have shape ({height}, {width}, S, 2), got {offsets.shape}")
        if offsets.min() < 0 or offsets.max() >= 1:
            raise ValueError("samples must lie in [0, 1)")

    time_code = _time_code(time)
    log = _WarningLog()
    if light_units not in ("classic", "physical"):
        raise ValueError(f"light_units must be classic or physical, got {light_units!r}")
    scene = _load_scene(stage, time_code, shadows_all, log, physical=light_units == "physical")
    origins, directions = _camera_rays(stage, camera_path, width, height, offsets, time_code)
    camera_world = np.array(UsdGeom.Camera(stage.GetPrimAtPath(camera_path))
                            .ComputeLocalToWorldTransform(time_code), dtype=np.float64)
    scene.camera_position = camera_world[3, :3]
    log.emit()

    origins = origins.reshape(-1, 3)
    directions = directions.reshape(-1, 3)
    rgba = np.zeros((len(origins), 4))
    hit = _closest_hit(scene, origins, directions)
    hits = np.isfinite(hit.t)
    if hits.any():
        hit_rows = _Hit(hit.t[hits], hit.shape[hits], hit.index[hits], hit.u[hits], hit.v[hits])
        rgba[hits, :3] = _shade(scene, origins[hits], directions[hits], hit_rows)
        rgba[hits, 3] = 1.0
    return rgba.reshape(height, width, offsets.shape[2], 4).mean(axis=2)
