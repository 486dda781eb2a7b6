"""Triangle set-up in a Warp kernel: the face normal of every triangle, and whether it has any
area. Run on the world-space points in float64, so that a mesh far from the origin keeps its
small triangles; the unit normal is stored in float32, and a triangle whose float32 cross
product has no finite, non-zero length is degenerate (docs/stability.md)."""
from __future__ import annotations

import numpy as np
import warp as wp

from . import runtime

wp.set_module_options({"enable_backward": False})


@wp.kernel
def _face_normals(points: wp.array(dtype=wp.vec3d), indices: wp.array2d(dtype=wp.int32),
                  normals: wp.array(dtype=wp.vec3), ok: wp.array(dtype=wp.uint8)):
    t = wp.tid()
    p0 = points[indices[t, 0]]
    c = wp.cross(points[indices[t, 1]] - p0, points[indices[t, 2]] - p0)
    n = wp.vec3(wp.float32(c[0]), wp.float32(c[1]), wp.float32(c[2]))
    length = wp.sqrt(wp.dot(n, n))
    if wp.isfinite(length) and length > 0.0:
        normals[t] = n / length
        ok[t] = wp.uint8(1)
    else:
        normals[t] = wp.vec3(0.0)
        ok[t] = wp.uint8(0)


def face_normals(points: np.ndarray, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit face normals (T, 3) float32 of counter-clockwise triangles `indices` (T, 3) into
    `points` (P, 3) float64, zero where degenerate, and the (T,) mask of non-degenerate ones."""
    runtime.init()
    normals = np.empty((len(indices), 3), np.float32)
    ok = np.empty(len(indices), np.uint8)
    if len(indices):
        # NumPy arrays go in as they are (Warp reads a CPU array's __array_interface__):
        # no wp.array to build, which costs more than the kernel on a mesh of a few
        # thousand triangles.
        wp.launch(_face_normals, dim=len(indices), device=runtime.DEVICE,
                  inputs=[np.ascontiguousarray(points, np.float64),
                          np.ascontiguousarray(indices, np.int32), normals, ok])
    return normals, ok.view(bool)
