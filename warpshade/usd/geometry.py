"""Gprims: UsdGeom.Mesh fan-triangulated into world space (the analytic ones are `shapes`).

Conventions (docs/contract.md, "Normals and sides"): triangles leave here counter-clockwise
front-facing (leftHanded meshes and mirroring transforms are re-wound), with indexed unit
shading normals in world space; normals transform by the inverse transpose of the
local-to-world matrix.
"""
from __future__ import annotations

import dataclasses
import functools

import numpy as np
from pxr import UsdGeom

from ..errors import SceneError
from ..triangles import face_normals

SMOOTH_SCHEMES = {"catmullClark", "loop"}
# OpenBLAS runs a product of more than 2^18 multiply-adds on its threads, and on a busy
# two-core machine a process's first such products take 0.1-0.5 s each (2 ms on one thread:
# 650 k normals through a 3×3). Rows go through a matrix in blocks under that size instead:
# each block is the same single-threaded dgemm, so the result is the same bit for bit.
ROWS_PER_PRODUCT = 16384


@dataclasses.dataclass
class MeshPart:
    """One mesh prim's triangles (world space), before all parts are concatenated.

    Shading normals are indexed: corner c of triangle t uses normals[normal_index[t, c]], so
    vertex-interpolated normals are stored once per point, not three times per triangle."""

    points: np.ndarray        # (P, 3) float64 (cast after moving to camera-relative space)
    indices: np.ndarray       # (T, 3) int32 into points
    normals: np.ndarray       # (Q, 3) float32, unit
    normal_index: np.ndarray  # (T, 3) int32 into normals
    face_material: np.ndarray  # (T,) int32
    double_sided: bool
    flat: bool                # normals are the face normals
    instance: int = -1        # PointInstancer instance index, -1 outside instancers
    # Primvars that material sources read: slot → (values (V, 4) float32, index (T, 3) int32).
    primvars: dict = dataclasses.field(default_factory=dict)
    colors: np.ndarray = None       # (C, 3) float32 displayColor, or None
    color_index: np.ndarray = None  # (T, 3) int32 into colors


class _Fan:
    """A mesh's fan triangulation in face-vertex ("corner") index space: the triangles of a
    face whose corners start at s are (s, s+k, s+k+1), k = 1..n-2, the last two swapped for a
    leftHanded mesh, so that they are counter-clockwise front in object space (`rewind` swaps
    them again under a mirroring transform). Index arithmetic in int32: half the memory of
    NumPy's default on million-face meshes.

    `indices` (T, 3) are the triangles' point indices and `face` (T,) their faces. Corner
    indices (`corners`) are made when first asked for (faceVarying attributes, smooth
    normals): a mesh whose attributes are per point, as dense meshes' are, never needs them."""

    def __init__(self, counts: np.ndarray, fvi: np.ndarray, keep: np.ndarray,
                 left_handed: bool):
        self.face_count, self.corner_count = len(counts), len(fvi)
        self._left_handed, self._rewound, self._corners = left_handed, False, None
        self._all_kept = bool(keep.all())
        if np.all(counts == 3) and self._all_kept:
            # All triangles (the common case for dense meshes): corner c of face f is 3f + c.
            self._face_start = None
            self.tris_per_face = np.ones(len(counts), np.int32)
            self.indices = fvi.reshape(-1, 3)
            if left_handed:
                self.indices = self.indices[:, [0, 2, 1]]
            return
        self._face_start = np.cumsum(counts, dtype=np.int32)
        self._face_start -= counts
        self.tris_per_face = counts - 2
        if not self._all_kept:
            self.tris_per_face[~keep] = 0
        # Point indices straight from the corners' arithmetic: corner s of each face is looked
        # up once per face, s + k and s + k + 1 once per triangle.
        second, third = (2, 1) if left_handed else (1, 2)
        starts, repeats = self._face_start, self.tris_per_face
        if not self._all_kept:  # a skipped face's start may lie past the last corner
            fanned = repeats > 0
            starts, repeats = starts[fanned], repeats[fanned]
        middle = self._middle_corners()
        self.indices = np.empty((len(middle), 3), np.int32)
        self.indices[:, 0] = np.repeat(fvi[starts], repeats)
        self.indices[:, second] = np.take(fvi, middle)
        self.indices[:, third] = np.take(fvi[1:], middle)  # fvi[s + k + 1]

    @functools.cached_property
    def face(self) -> np.ndarray:
        """(T,) int32 the face of each triangle."""
        faces = np.arange(self.face_count, dtype=np.int32)
        return faces if self._face_start is None else np.repeat(faces, self.tris_per_face)

    def _middle_corners(self) -> np.ndarray:
        """(T,) corner s + k of each triangle: k = t − (its face's first triangle) + 1."""
        if self._all_kept:
            # Each face has two corners more than triangles, so face f's first triangle is
            # s − 2f, and s + k = t + 2f + 1.
            middle = np.repeat(np.arange(1, 2 * self.face_count, 2, dtype=np.int32),
                               self.tris_per_face)
            middle += np.arange(len(middle), dtype=np.int32)
            return middle
        first_tri = np.cumsum(self.tris_per_face, dtype=np.int32)
        triangles = int(first_tri[-1])
        first_tri -= self.tris_per_face
        return np.arange(triangles, dtype=np.int32) + np.repeat(
            self._face_start - first_tri + 1, self.tris_per_face)

    def object_corners(self) -> np.ndarray:
        """(T, 3) int32 corner indices, counter-clockwise front in object space."""
        if self._face_start is None:
            corners = np.arange(self.corner_count, dtype=np.int32).reshape(-1, 3)
            return corners[:, [0, 2, 1]] if self._left_handed else corners
        corners = np.empty((len(self.indices), 3), np.int32)
        second, third = (2, 1) if self._left_handed else (1, 2)
        middle = self._middle_corners()
        corners[:, second] = middle
        middle += 1
        corners[:, third] = middle
        corners[:, 0] = np.repeat(self._face_start, self.tris_per_face)
        return corners

    @property
    def corners(self) -> np.ndarray:
        """(T, 3) int32 corner indices in the triangles' winding (`indices` = fvi[corners])."""
        if self._corners is None:
            corners = self.object_corners()
            self._corners = corners[:, [0, 2, 1]] if self._rewound else corners
        return self._corners

    def rewind(self) -> None:
        """Reverse the triangles' winding (a mirroring transform's)."""
        self.indices = self.indices[:, [0, 2, 1]]
        self._rewound, self._corners = not self._rewound, None


def fail(prim, attribute: str, message: str):
    """Raise a SceneError naming the prim, its layer and the attribute at fault."""
    raise SceneError(message, layer=_layer_of(prim), prim=str(prim.GetPath()), attribute=attribute)


def _layer_of(prim) -> str | None:
    stack = prim.GetPrimStack()
    return stack[0].layer.identifier if stack else None


def rows_times(rows: np.ndarray, matrix: np.ndarray, dtype=np.float64) -> np.ndarray:
    """rows (N, 3) @ matrix (3, K), computed in float64 (see ROWS_PER_PRODUCT) and returned in
    `dtype`: a float32 result is the float64 product rounded, without a float64 array of all
    N rows (each block is taken to float64, multiplied and rounded in turn)."""
    out = np.empty((len(rows), matrix.shape[1]), dtype)
    rounded = np.dtype(dtype) != np.float64
    product = np.empty((ROWS_PER_PRODUCT, matrix.shape[1])) if rounded else None
    for start in range(0, len(rows), ROWS_PER_PRODUCT):
        block = np.asarray(rows[start:start + ROWS_PER_PRODUCT], np.float64)
        rows_out = out[start:start + len(block)]
        if rounded:
            rows_out[:] = np.matmul(block, matrix, out=product[:len(block)])
        else:
            np.matmul(block, matrix, out=rows_out)
    return out


def _normalize_rows(v: np.ndarray, out: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Unit rows (zero where unusable; written to `out`, which may be `v`) and a mask of the
    rows that had a finite, non-zero length."""
    length = np.sqrt(np.einsum("...i,...i->...", v, v))
    ok = np.isfinite(length) & (length > 0)
    everywhere = ok.all()
    unit = np.divide(v, (length if everywhere else np.where(ok, length, 1.0))[..., None], out=out)
    if not everywhere:
        unit[~ok] = 0.0
    return unit, ok


def _cage_normals(points: np.ndarray, counts: np.ndarray, fvi: np.ndarray, keep: np.ndarray,
                  fan: _Fan) -> np.ndarray:
    """Smooth cage normals (P, 3) float64 of a mesh's `points` (P, 3) float64, unit (zero where
    unusable): each rendered face adds its object-space vector area (the sum of its fan
    triangles' cross products, front-wound) to each of its vertices. Spelled column by column
    with `np.take`, the sums those of `np.cross` and `np.add.at` over the rows bit for bit (a
    mesh of a few thousand triangles reads in 0.15 ms instead of 0.26 ms)."""
    corners = fan.object_corners()
    o0, o1, o2 = (np.take(points, np.take(fvi, corners[:, j]), axis=0) for j in range(3))
    a, b = o1 - o0, o2 - o0
    # np.cross's products and differences, one column each.
    cross = (a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
             a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])
    face_area = [np.bincount(fan.face, weights=c, minlength=len(counts)) for c in cross]
    rendered = keep & (fan.tris_per_face > 0)
    face_of_corner = np.repeat(np.arange(len(counts)), counts)
    used = rendered[face_of_corner]
    corner_face = face_of_corner[used]
    vertex = fvi if used.all() else fvi[used]
    vertex_sum = np.stack([np.bincount(vertex, weights=np.take(area, corner_face),
                                       minlength=len(points)) for area in face_area], axis=1)
    return _normalize_rows(vertex_sum)[0]


def read_mesh(prim, time, world_from_object: np.ndarray, material_row: int,
              subset_rows: list[tuple[np.ndarray, int]], diag,
              primvars: dict[int, str] | None = None,
              display_colors: bool = False, posed=None) -> MeshPart | None:
    """Triangulate a UsdGeom.Mesh. `subset_rows` are (face indices, material row) pairs from
    its materialBind GeomSubsets; `primvars` (slot → name) the primvars its materials read;
    `posed` a skinned mesh's points and normals at `time` (`skinning.Posed`), used instead of
    its authored ones. Raises SceneError naming the attribute for invalid topology."""
    mesh = UsdGeom.Mesh(prim)
    posed_normals = None
    if posed is not None and posed.points is not None:
        points, posed_normals = posed.points, posed.normals
    else:
        points = mesh.GetPointsAttr().Get(time)
    counts = mesh.GetFaceVertexCountsAttr().Get(time)
    fvi = mesh.GetFaceVertexIndicesAttr().Get(time)
    if points is None or len(points) == 0 or counts is None or len(counts) == 0 or fvi is None:
        diag.warn("meshes without points or faces are skipped", str(prim.GetPath()))
        return None
    points = np.asarray(points, np.float64).reshape(-1, 3)
    counts = np.asarray(counts, np.int32)
    fvi = np.asarray(fvi, np.int32)
    if len(fvi) >= 2**31 - 1:
        fail(prim, "faceVertexIndices", f"{len(fvi)} face-vertices is more than 2^31")
    if not np.all(np.isfinite(points)):
        fail(prim, "points", "has NaN or infinite coordinates")
    if np.any(counts < 0) or counts.sum(dtype=np.int64) != len(fvi):
        fail(prim, "faceVertexCounts", f"counts sum to {counts.sum(dtype=np.int64)} but "
                                        f"faceVertexIndices has {len(fvi)} entries")
    if len(fvi) and (fvi.min() < 0 or fvi.max() >= len(points)):
        bad = fvi[(fvi < 0) | (fvi >= len(points))][0]
        fail(prim, "faceVertexIndices", f"index {bad} out of range ({len(points)} points)")

    keep = counts >= 3
    if np.any(~keep):
        diag.warn("faces with fewer than 3 vertices are skipped", str(prim.GetPath()))
    holes = mesh.GetHoleIndicesAttr().Get(time)
    if holes is not None and len(holes):
        holes = np.asarray(holes, np.int64)
        keep[holes[(holes >= 0) & (holes < len(counts))]] = False
    left_handed = mesh.GetOrientationAttr().Get(time) == UsdGeom.Tokens.leftHanded
    fan = _Fan(counts, fvi, keep, left_handed)

    m = world_from_object
    if np.linalg.det(m[:3, :3]) < 0:
        # A mirroring transform reverses the world-space winding; re-wind so that the side that
        # is front in object space stays front (the front normal maps by the inverse transpose).
        fan.rewind()
    indices = fan.indices
    if np.array_equal(m, np.eye(4)):
        world_points = points
    else:
        world_points = np.einsum("ij,nj->ni", m[:3, :3], points) + m[:3, 3]
    ng, nondegenerate = face_normals(world_points, indices)
    if not np.all(nondegenerate):
        diag.warn("zero-area triangles are dropped", str(prim.GetPath()))

    # Authored normals are for polygonal meshes (subdivisionScheme "none"): a subdivision
    # surface defines its own, so USD ignores them there, and so do we.
    scheme = mesh.GetSubdivisionSchemeAttr().Get(time)
    authored = None
    if scheme == UsdGeom.Tokens.none:
        authored = _authored_normals(prim, mesh, time, fan, len(points), posed_normals, diag)
    elif _has_authored_normals(prim, mesh):
        diag.warn("authored normals on subdivision surfaces are ignored (USD: normals are for "
                  "subdivisionScheme none)", str(prim.GetPath()))
    if authored is None and scheme in SMOOTH_SCHEMES:
        authored = (_cage_normals(points, counts, fvi, keep, fan), indices)
    if authored is not None:
        values, normal_index = authored
        normal_from_object = np.linalg.inv(m[:3, :3]).T
        normals = rows_times(values, normal_from_object.T, np.float32)
        normals, ok = _normalize_rows(normals, out=normals)
        bad = None if ok.all() else ~ok[normal_index]
        if bad is not None and bad.any():
            # A zero-length normal is replaced by the face normal of each triangle using it.
            diag.warn("zero-length normals are replaced by the face normal", str(prim.GetPath()))
            tris = np.nonzero(bad.any(axis=1))[0]
            normal_index = normal_index.copy()
            rows, cols = np.nonzero(bad[tris])
            normal_index[tris[rows], cols] = len(normals) + rows
            normals = np.concatenate([normals, ng[tris[rows]]])
        flat = False
    else:
        normals = ng
        flat = True

    if subset_rows:
        face_material = np.full(len(counts), material_row, np.int32)
        for faces, row in subset_rows:
            faces = faces[(faces >= 0) & (faces < len(counts))]
            face_material[faces] = row
        tri_material = face_material[fan.face]
    else:  # one row for every triangle: a read-only view, written once into the Scene's table
        tri_material = np.broadcast_to(np.int32(material_row), (len(indices),))
    read = {}
    for slot, name in (primvars or {}).items():
        found = _primvar_values(prim, time, name, fan, len(points), diag)
        if found is not None:
            read[slot] = found
    colors, color_index = (_display_colors(prim, time, fan, len(points), diag)
                           if display_colors else (None, None))
    keep_tris = slice(None) if nondegenerate.all() else nondegenerate
    if flat:  # face normals of dropped triangles are not needed either
        normals = normals[keep_tris]
        normal_index = np.repeat(np.arange(len(normals), dtype=np.int32)[:, None], 3, axis=1)
    else:
        normal_index = normal_index[keep_tris]
    return MeshPart(points=world_points, indices=indices[keep_tris].astype(np.int32, copy=False),
                    normals=normals.astype(np.float32, copy=False),
                    normal_index=normal_index.astype(np.int32, copy=False),
                    face_material=tri_material[keep_tris],
                    double_sided=bool(mesh.GetDoubleSidedAttr().Get(time)), flat=flat,
                    primvars={slot: (values, index[keep_tris])
                              for slot, (values, index) in read.items()},
                    colors=colors,
                    color_index=None if color_index is None else color_index[keep_tris])


def _display_colors(prim, time, fan, n_points, diag):
    """primvars:displayColor per triangle corner, any interpolation: (values, index)."""
    primvar = UsdGeom.Gprim(prim).GetDisplayColorPrimvar()
    values = np.asarray(primvar.ComputeFlattened(time), np.float32).reshape(-1, 3)
    index, needed = _interpolated_index(primvar.GetInterpolation(), fan, n_points)
    if index is None or len(values) < needed or not np.all(np.isfinite(values)):
        diag.warn("malformed primvars:displayColor: its first value is used",
                  str(prim.GetPath()))
        return values[:1], np.zeros(fan.indices.shape, np.int32)
    return values, index.astype(np.int32)


def _interpolated_index(interpolation, fan, n_points):
    """Per triangle corner of `fan` (`_Fan`), the index into a primvar's values for its
    interpolation, and the number of values it needs; None for an unknown interpolation."""
    if interpolation in ("vertex", "varying"):
        return fan.indices, n_points
    if interpolation == "faceVarying":
        return fan.corners, fan.corner_count
    if interpolation == "uniform":
        return np.repeat(fan.face[:, None], 3, axis=1), fan.face_count
    if interpolation == "constant":
        return np.zeros(fan.indices.shape, np.int32), 1
    return None, None


def _primvar_values(prim, time, name, fan, n_points, diag):
    """A primvar a material source reads (a number or a vector of up to 4), as (values (V, 4)
    float32, index (T, 3)), or None with a warning when it is missing or malformed."""
    primvar = UsdGeom.PrimvarsAPI(prim).GetPrimvar(name)
    values = primvar.ComputeFlattened(time) if primvar and primvar.HasValue() else None
    if values is None:
        diag.warn(f"meshes without a primvar their material reads use the reader's fallback "
                  f"(primvars:{name})", str(prim.GetPath()))
        return None
    values = np.asarray(values)
    values = values.reshape(len(values), -1) if values.ndim >= 1 and len(values) else values
    index, needed = _interpolated_index(primvar.GetInterpolation(), fan, n_points)
    if values.ndim != 2 or not 1 <= values.shape[1] <= 4 or values.dtype.kind not in "fiub" \
            or index is None or len(values) < needed or not np.all(np.isfinite(values)):
        diag.warn(f"malformed primvars:{name} is ignored (the reader's fallback is used)",
                  str(prim.GetPath()))
        return None
    padded = np.zeros((len(values), 4), np.float32)
    padded[:, :values.shape[1]] = values
    return padded, index.astype(np.int32)


def _has_authored_normals(prim, mesh) -> bool:
    primvar = UsdGeom.PrimvarsAPI(prim).GetPrimvar("normals")
    return bool(primvar and primvar.HasAuthoredValue()) or mesh.GetNormalsAttr().HasAuthoredValue()


def _authored_normals(prim, mesh, time, fan, n_points, posed, diag):
    """Authored normals as (object-space values (Q, 3), index (T, 3) per triangle corner), or
    None. primvars:normals wins over the normals attribute; `posed` replaces the winner's
    values (a skinned mesh's, flattened). The values are USD's own array where they can be
    (float32, read-only): `rows_times` takes them to float64 block by block."""
    primvar = UsdGeom.PrimvarsAPI(prim).GetPrimvar("normals")
    if primvar and primvar.HasAuthoredValue():
        values, interpolation, attribute = (
            primvar.ComputeFlattened(time) if posed is None else posed,
            primvar.GetInterpolation(), "primvars:normals")
    elif mesh.GetNormalsAttr().HasAuthoredValue():
        values, interpolation, attribute = (
            mesh.GetNormalsAttr().Get(time) if posed is None else posed,
            mesh.GetNormalsInterpolation(), "normals")
    else:
        return None
    if values is None:
        return None
    values = np.asarray(values)
    if values.ndim != 2 or values.shape[1] != 3 or values.dtype.kind != "f":
        diag.warn(f"{attribute} that are not an array of 3-vectors are ignored",
                  str(prim.GetPath()))
        return None
    expected = {"vertex": n_points, "varying": n_points, "faceVarying": fan.corner_count,
                "uniform": fan.face_count, "constant": 1}.get(interpolation)
    if expected is None or len(values) < expected:
        needs = "an unknown interpolation" if expected is None else f"needs {expected}"
        diag.warn(f"{attribute} with {len(values)} values for {interpolation} interpolation "
                  f"({needs}) are ignored", str(prim.GetPath()))
        return None
    if not np.all(np.isfinite(values)):
        fail(prim, attribute, "has NaN or infinite values")
    values = values[:expected]
    if interpolation in ("vertex", "varying"):
        return values, fan.indices
    if interpolation == "faceVarying":
        return values, fan.corners
    if interpolation == "uniform":
        return values, np.repeat(fan.face[:, None], 3, axis=1)
    return values, np.zeros(fan.indices.shape, np.int32)


def transform_part(part, world_from_part: np.ndarray):
    """A mesh or shape part moved by a further 4×4 (instancing): points by the matrix, normals by
    its inverse transpose, winding re-wound under a mirroring matrix."""
    linear = world_from_part[:3, :3]
    if not isinstance(part, MeshPart):  # an analytic shape
        return dataclasses.replace(part, world_from_object=world_from_part @ part.world_from_object)
    normals, _ = _normalize_rows(rows_times(part.normals, np.linalg.inv(linear)).astype(np.float32))
    per_corner = {"indices": part.indices, "normal_index": part.normal_index,
                  "color_index": part.color_index}
    primvars = part.primvars
    if np.linalg.det(linear) < 0:
        per_corner = {k: None if v is None else v[:, [0, 2, 1]] for k, v in per_corner.items()}
        primvars = {slot: (values, index[:, [0, 2, 1]])
                    for slot, (values, index) in primvars.items()}
    points = rows_times(part.points, linear.T) + world_from_part[:3, 3]
    return dataclasses.replace(part, points=points, normals=normals, primvars=primvars,
                               **per_corner)
