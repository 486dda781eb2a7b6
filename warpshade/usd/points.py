"""UsdGeom.Points: each point a sphere of diameter `widths` (docs/contract.md, "Points and
curves"), traced as round cones whose ends coincide (`warpshade.round_cones`)."""
from __future__ import annotations

import numpy as np
from pxr import UsdGeom

from .round_cones import RoundConePart, display_colors, radius_scale, to_world, widths


def read_points(prim, time, world_from_object: np.ndarray, material_row: int, colors: bool,
                diag) -> RoundConePart | None:
    """The prim's spheres in world space, or None (warned) when it has no points, non-finite
    ones, or widths that do not match them. `colors`: read displayColor per point (the
    material row interpolates it)."""
    path = str(prim.GetPath())
    geom = UsdGeom.Points(prim)
    points = geom.GetPointsAttr().Get(time)
    if points is None or len(points) == 0:
        diag.warn("Points without points are skipped", path)
        return None
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(points)):
        diag.warn("Points with NaN or infinite points are skipped", path)
        return None
    n = len(points)
    # Points have no faces: uniform is one value for the prim, as constant.
    counts = {"constant": 1, "uniform": 1, "varying": n, "vertex": n, "faceVarying": n}
    width = widths(prim, time, counts, diag, "Points")
    if width is None:
        return None
    if geom.GetNormalsAttr().HasAuthoredValue():
        diag.warn("Points normals are ignored: points are drawn as spheres", path)
    radius = np.broadcast_to(0.5 * radius_scale(world_from_object) * width[0], (n,))
    c0 = None
    if colors:
        values, _ = display_colors(prim, time, counts, diag, "Points")
        c0 = np.broadcast_to(values.astype(np.float32), (n, 3))
    return RoundConePart(p0=to_world(points, world_from_object), r0=radius,
                         material=material_row, c0=c0)
