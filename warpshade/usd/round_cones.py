"""What `points` and `curves` share: the part a Points or BasisCurves prim becomes (round cones
in world space, see `warpshade.round_cones`), its move under instancing, the primvars both
read by interpolation (widths, displayColor), and the packing of all parts into the Scene's
`RoundCones`."""
from __future__ import annotations

import dataclasses

import numpy as np
from pxr import UsdGeom

from ..scene import RoundCones, point_bounds

# Width of a point or curve without `widths` (UsdImaging's fallback).
DEFAULT_WIDTH = 1.0
GREY = (0.18, 0.18, 0.18)


@dataclasses.dataclass
class RoundConePart:
    """One prim's round cones, world space (float64 until moved camera-relative): end centres
    p0, p1 (N, 3), radii r0, r1 (N,), displayColor c0, c1 (N, 3) float32 or None (the material
    row decides the colour). A Points part has p1 = r1 = c1 = None (both ends the same)."""

    p0: np.ndarray
    r0: np.ndarray
    material: int
    p1: np.ndarray = None
    r1: np.ndarray = None
    c0: np.ndarray = None
    c1: np.ndarray = None
    instance: int = -1

    @property
    def count(self) -> int:
        return len(self.r0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World AABB of every sphere end."""
        low, high = point_bounds(self.p0 - self.r0[:, None])[0], \
            point_bounds(self.p0 + self.r0[:, None])[1]
        if self.p1 is not None:
            low = np.minimum(low, point_bounds(self.p1 - self.r1[:, None])[0])
            high = np.maximum(high, point_bounds(self.p1 + self.r1[:, None])[1])
        return low, high


def radius_scale(world_from_object: np.ndarray) -> float:
    """How a width (a diameter in object space) scales into world space: the transform's
    uniform scale |det|^(1/3) (a non-uniform scale keeps the pieces round)."""
    return float(np.cbrt(abs(np.linalg.det(world_from_object[:3, :3]))))


def to_world(points: np.ndarray, world_from_object: np.ndarray) -> np.ndarray:
    """Points (..., 3) through a 4×4 (einsum: a fifth of matmul's time on a million rows)."""
    if np.array_equal(world_from_object, np.eye(4)):
        return points
    return (np.einsum("ij,...j->...i", world_from_object[:3, :3], points)
            + world_from_object[:3, 3])


def move_part(part: RoundConePart, world_from_part: np.ndarray) -> RoundConePart:
    """The part moved by a further 4×4 (a PointInstancer's instance)."""
    scale = radius_scale(world_from_part)
    return dataclasses.replace(
        part, p0=to_world(part.p0, world_from_part), r0=part.r0 * scale,
        p1=None if part.p1 is None else to_world(part.p1, world_from_part),
        r1=None if part.r1 is None else part.r1 * scale)


def interpolated(primvar_name: str, values, interpolation: str, counts: dict, path: str, diag,
                 what: str):
    """`values` as a float64 array when its length is what `interpolation` needs
    (`counts[interpolation]`) and they are finite, else None with the warning `what` (one
    line for all prims of the kind: the counts are in the contract, not in the line)."""
    needed = counts.get(interpolation)
    array = None if values is None else np.asarray(values, np.float64)
    if needed is None or array is None or len(array) != needed or not np.all(np.isfinite(array)):
        diag.warn(f"{what} ({primvar_name}: a count that does not fit its interpolation, or "
                  "non-finite values)", path)
        return None
    return array


def widths(prim, time, counts: dict, diag, kind: str):
    """(widths, interpolation), (DEFAULT_WIDTH, "constant") when unauthored, or None (the prim
    is skipped, warned) when their count does not match or one is negative."""
    geom = UsdGeom.Points(prim) if kind == "Points" else UsdGeom.Curves(prim)
    attr = geom.GetWidthsAttr()
    values = attr.Get(time) if attr.HasAuthoredValue() else None
    if values is None:
        return np.array([DEFAULT_WIDTH]), "constant"
    interpolation = geom.GetWidthsInterpolation()
    array = interpolated("widths", values, interpolation, counts, str(prim.GetPath()), diag,
                         f"{kind} whose widths do not match their points are skipped")
    if array is not None and np.any(array < 0):
        diag.warn(f"{kind} with negative widths are skipped", str(prim.GetPath()))
        array = None
    return None if array is None else (array, interpolation)


def display_colors(prim, time, counts: dict, diag, kind: str):
    """(displayColor values (K, 3), interpolation); a malformed one falls back to its first
    value (or grey) as "constant", warned."""
    primvar = UsdGeom.Gprim(prim).GetDisplayColorPrimvar()
    values = primvar.ComputeFlattened(time) if primvar.HasValue() else None
    interpolation = primvar.GetInterpolation()
    if values is not None and len(values) and interpolation == "constant":
        return np.asarray(values[0], np.float64).reshape(1, 3), "constant"
    array = interpolated("primvars:displayColor", values, interpolation, counts,
                         str(prim.GetPath()), diag,
                         f"{kind} with a malformed displayColor use its first value")
    if array is None:
        first = np.asarray(values[0] if values is not None and len(values) else GREY)
        return first.reshape(1, 3), "constant"
    return array.reshape(-1, 3), interpolation


def pack(parts, origin: np.ndarray) -> RoundCones:
    """Every part's round cones in one table, camera-relative (minus `origin` in float64, then
    float32). `parts` are (RoundConePart, prim index) pairs. Points-only tables share one array
    for both ends."""
    if not parts:
        return RoundCones.empty()
    points_only = all(p.p1 is None for p, _ in parts)
    f32 = np.float32
    p0 = (np.concatenate([p.p0 for p, _ in parts]) - origin).astype(f32)
    r0 = np.concatenate([p.r0 for p, _ in parts]).astype(f32)
    if points_only:
        p1, r1 = p0, r0
    else:
        p1 = (np.concatenate([p.p0 if p.p1 is None else p.p1 for p, _ in parts])
              - origin).astype(f32)
        r1 = np.concatenate([p.r0 if p.r1 is None else p.r1 for p, _ in parts]).astype(f32)
    if all(p.c0 is None for p, _ in parts):
        c0 = c1 = np.zeros((1, 3), f32)  # read only for rows that interpolate displayColor
    else:
        grey = [np.full((p.count, 3), GREY, f32) if p.c0 is None else None for p, _ in parts]
        c0 = np.concatenate([g if g is not None else p.c0 for g, (p, _) in zip(grey, parts)]
                            ).astype(f32)
        c1 = np.concatenate([g if g is not None else (p.c0 if p.c1 is None else p.c1)
                             for g, (p, _) in zip(grey, parts)]).astype(f32)
    repeat = lambda value: np.concatenate([np.full(p.count, value(p, i), np.int32)  # noqa: E731
                                           for p, i in parts])
    return RoundCones(p0=p0, p1=p1, r0=r0, r1=r1, c0=c0, c1=c1,
                      material=repeat(lambda p, i: p.material), prim=repeat(lambda p, i: i),
                      instance=repeat(lambda p, i: p.instance))
