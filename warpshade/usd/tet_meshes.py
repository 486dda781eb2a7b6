"""UsdGeom.TetMesh drawn exactly by its surface: the triangles that no two tetrahedra share
(`UsdGeom.TetMesh.ComputeSurfaceFaces`), as a flat-shaded mesh part. They follow the prim's
`orientation` like a mesh's faces (leftHanded: clockwise in front); the interior is not drawn."""
from __future__ import annotations

import numpy as np
from pxr import UsdGeom

from ..triangles import face_normals
from .geometry import MeshPart, fail, rows_times


def read_tet_mesh(prim, time, world_from_object: np.ndarray, material_row: int,
                  diag) -> MeshPart | None:
    """The TetMesh's surface triangles in world space. Raises SceneError naming the attribute
    for non-finite points or an index out of range."""
    tet_mesh = UsdGeom.TetMesh(prim)
    points = tet_mesh.GetPointsAttr().Get(time)
    tets = tet_mesh.GetTetVertexIndicesAttr().Get(time)
    if points is None or len(points) == 0 or tets is None or len(tets) == 0:
        diag.warn("tet meshes without points or tetrahedra are skipped", str(prim.GetPath()))
        return None
    points = np.asarray(points, np.float64).reshape(-1, 3)
    tets = np.asarray(tets, np.int64).reshape(-1, 4)
    if not np.all(np.isfinite(points)):
        fail(prim, "points", "has NaN or infinite coordinates")
    if tets.min() < 0 or tets.max() >= len(points):
        bad = tets[(tets < 0) | (tets >= len(points))][0]
        fail(prim, "tetVertexIndices", f"index {bad} out of range ({len(points)} points)")
    faces = np.asarray(UsdGeom.TetMesh.ComputeSurfaceFaces(tet_mesh, time), np.int32)
    faces = faces.reshape(-1, 3)
    left_handed = tet_mesh.GetOrientationAttr().Get(time) == UsdGeom.Tokens.leftHanded
    # A mirroring transform reverses the world winding, as does leftHanded; re-wind so that
    # the front stays front (as for meshes).
    if left_handed != (np.linalg.det(world_from_object[:3, :3]) < 0):
        faces = faces[:, [0, 2, 1]]
    m = world_from_object
    world_points = rows_times(points, m[:3, :3].T) + m[:3, 3]
    normals, ok = face_normals(world_points, faces)
    if not ok.all():
        diag.warn("zero-area triangles are dropped", str(prim.GetPath()))
    faces, normals = faces[ok], normals[ok]
    if not len(faces):
        return None
    return MeshPart(points=world_points, indices=faces, normals=normals,
                    normal_index=np.repeat(np.arange(len(faces), dtype=np.int32)[:, None], 3,
                                           axis=1),
                    face_material=np.full(len(faces), material_row, np.int32),
                    double_sided=bool(tet_mesh.GetDoubleSidedAttr().Get(time)), flat=True)
