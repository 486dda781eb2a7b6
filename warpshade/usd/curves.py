"""UsdGeom.BasisCurves as round tubes (docs/contract.md, "Points and curves"): each curve's
centre line becomes straight pieces, each piece a round cone (`warpshade.round_cones`) from
the width at its start to the width at its end, so that consecutive pieces share their end
sphere and make a closed tube.

- `linear`: one piece per segment between consecutive vertices (periodic curves close).
- `cubic`: each segment of the `bezier`, `bspline` or `catmullRom` basis is evaluated at
  PIECES_PER_CUBIC_SEGMENT + 1 evenly spaced parameters, joined by straight pieces. `wrap`
  `nonperiodic`, `periodic` and `pinned` (phantom points P[−1] = 2·P[0] − P[1] and
  P[n] = 2·P[n−1] − P[n−2], for bspline and catmullRom) count segments and choose control
  points as the UsdGeomBasisCurves documentation defines them.

Primvars (widths, displayColor): `vertex` values are evaluated with the curve's basis like the
points, `varying` (and `faceVarying`) values linearly between a segment's two ends, `uniform`
per curve, `constant` once.
"""
from __future__ import annotations

import numpy as np
from pxr import UsdGeom

from .round_cones import RoundConePart, display_colors, radius_scale, to_world, widths

# Straight pieces per cubic segment: a segment that turns through 90° is then followed within
# 0.5% of its radius of curvature.
PIECES_PER_CUBIC_SEGMENT = 8

# Cubic bases as polynomial matrices: the weights of the 4 control points at parameter u are
# [1, u, u², u³] @ BASIS.
BASES = {
    "bezier": np.array([[1, 0, 0, 0], [-3, 3, 0, 0], [3, -6, 3, 0], [-1, 3, -3, 1]], float),
    "bspline": np.array([[1, 4, 1, 0], [-3, 0, 3, 0], [3, -6, 3, 0], [-1, 3, -3, 1]],
                        float) / 6.0,
    "catmullRom": np.array([[0, 2, 0, 0], [-1, 0, 1, 0], [2, -5, 4, -1], [-1, 3, -3, 1]],
                           float) / 2.0,
}
VSTEP = {"bezier": 3, "bspline": 1, "catmullRom": 1}


def basis_weights(basis: str, u: np.ndarray) -> np.ndarray:
    """(len(u), 4) weights of a cubic segment's control points at parameters u in [0, 1]."""
    u = np.asarray(u, np.float64)
    return np.stack([np.ones_like(u), u, u * u, u * u * u], axis=1) @ BASES[basis]


class CurveLayout:
    """How one BasisCurves prim's vertices make segments, and its primvars' values along them.

    After pinned curves get their phantom points, every segment has `order` control vertices
    (2 linear, 4 cubic); `controls` (S, order) indexes the expanded vertices, each expanded
    vertex a combination wa·V[ia] + wb·V[ib] of authored ones. `ends` (S, 2) indexes a
    segment's two varying values, `curve` (S,) its curve."""

    def __init__(self, counts: np.ndarray, kind: str, basis: str, wrap: str):
        self.cubic = kind == UsdGeom.Tokens.cubic
        self.basis = basis
        periodic = wrap == UsdGeom.Tokens.periodic
        pinned = wrap == UsdGeom.Tokens.pinned and self.cubic and basis != "bezier"
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        vertex = np.arange(int(counts.sum()))
        self.ia, self.ib = vertex, vertex
        self.wa, self.wb = np.ones(len(vertex)), np.zeros(len(vertex))
        if pinned:
            self._add_phantoms(counts, starts)
            counts = counts + 2
            starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        step = VSTEP[basis] if self.cubic else 1
        self.order = 4 if self.cubic else 2
        if periodic:
            segments = counts // step
            valid = (counts >= max(self.order - 1, 2)) & (counts % step == 0)
        else:
            segments = (counts - self.order) // step + 1
            valid = (counts >= self.order) & ((counts - self.order) % step == 0)
        self.valid = bool(valid.all())
        segments = np.where(valid, segments, 0)
        self.segments_per_curve = segments
        self.curve = np.repeat(np.arange(len(counts)), segments)
        first = np.concatenate([[0], np.cumsum(segments)[:-1]]).astype(np.int64)
        j = np.arange(int(segments.sum())) - first[self.curve]  # segment within its curve
        n = counts[self.curve]
        local = step * j[:, None] + np.arange(self.order)[None, :]
        if periodic:
            local %= n[:, None]
        self.controls = starts[self.curve][:, None] + local
        # Varying values: one per segment end (a periodic curve's last end is its first).
        varying_per_curve = segments if periodic else segments + 1
        varying_start = np.concatenate([[0], np.cumsum(varying_per_curve)[:-1]]).astype(np.int64)
        end = j + 1
        if periodic:
            end %= np.maximum(segments[self.curve], 1)
        self.ends = varying_start[self.curve][:, None] + np.stack([j, end], axis=1)
        self.varying_count = int(varying_per_curve.sum())

    def _add_phantoms(self, counts, starts) -> None:
        """Pinned: P[−1] = 2·P[0] − P[1] before each curve, P[n] = 2·P[n−1] − P[n−2] after."""
        ia, ib, wa, wb = [], [], [], []
        for start, n in zip(starts, counts):
            inner = np.arange(start, start + n)
            second, last_but_one = start + min(1, n - 1), start + max(n - 2, 0)
            ia.append(np.concatenate([[start], inner, [start + n - 1]]))
            ib.append(np.concatenate([[second], inner, [last_but_one]]))
            wa.append(np.concatenate([[2.0], np.ones(n), [2.0]]))
            wb.append(np.concatenate([[-1.0], np.zeros(n), [-1.0]]))
        self.ia, self.ib = np.concatenate(ia), np.concatenate(ib)
        self.wa, self.wb = np.concatenate(wa), np.concatenate(wb)

    def parameters(self) -> np.ndarray:
        """The parameters each segment is evaluated at (its ends and the pieces' joints)."""
        return np.linspace(0.0, 1.0, (PIECES_PER_CUBIC_SEGMENT if self.cubic else 1) + 1)

    def vertex(self, values: np.ndarray) -> np.ndarray:
        """(S, K + 1, C): a vertex primvar along every segment, with the curve's basis."""
        expanded = self.wa[:, None] * values[self.ia] + self.wb[:, None] * values[self.ib]
        u = self.parameters()
        weights = basis_weights(self.basis, u) if self.cubic else np.stack([1 - u, u], axis=1)
        return np.einsum("ko,soc->skc", weights, expanded[self.controls])

    def varying(self, values: np.ndarray) -> np.ndarray:
        """(S, K + 1, C): a varying primvar, linear over each segment."""
        u = self.parameters()[None, :, None]
        return (1.0 - u) * values[self.ends[:, :1]] + u * values[self.ends[:, 1:]]

    def along(self, values: np.ndarray, interpolation: str) -> np.ndarray:
        """(S, K + 1, C) values of a primvar of any interpolation along every segment."""
        values = values.reshape(len(values), -1)
        if interpolation == "vertex":
            return self.vertex(values)
        if interpolation in ("varying", "faceVarying"):
            return self.varying(values)
        per_curve = self.curve if interpolation == "uniform" else np.zeros_like(self.curve)
        row = values[per_curve]
        return np.repeat(row[:, None, :], len(self.parameters()), axis=1)


def read_basis_curves(prim, time, world_from_object: np.ndarray, material_row: int,
                      colors: bool, diag) -> RoundConePart | None:
    """The prim's tube pieces in world space, or None (warned) when its points, vertex counts
    or widths do not fit together. `colors`: carry displayColor to the pieces' ends."""
    path = str(prim.GetPath())
    curves = UsdGeom.BasisCurves(prim)
    points = curves.GetPointsAttr().Get(time)
    counts = curves.GetCurveVertexCountsAttr().Get(time)
    if points is None or len(points) == 0 or counts is None or len(counts) == 0:
        diag.warn("BasisCurves without points or curveVertexCounts are skipped", path)
        return None
    points = np.asarray(points, np.float64).reshape(-1, 3)
    counts = np.asarray(counts, np.int64)
    if np.any(counts < 0) or counts.sum() != len(points) or not np.all(np.isfinite(points)):
        diag.warn("BasisCurves whose curveVertexCounts do not sum to their finite points are "
                  "skipped", path)
        return None
    kind = curves.GetTypeAttr().Get(time)
    basis = curves.GetBasisAttr().Get(time)
    if kind == UsdGeom.Tokens.cubic and basis not in BASES:
        diag.warn(f"BasisCurves of basis {basis} are skipped (bezier, bspline and "
                  "catmullRom are drawn)", path)
        return None
    layout = CurveLayout(counts, kind, basis, curves.GetWrapAttr().Get(time))
    if not layout.valid:
        diag.warn("BasisCurves with curves too short for their type, basis and wrap are "
                  "skipped", path)
        return None
    primvar_counts = {"constant": 1, "uniform": len(counts), "vertex": len(points),
                      "varying": layout.varying_count, "faceVarying": layout.varying_count}
    width = widths(prim, time, primvar_counts, diag, "BasisCurves")
    if width is None:
        return None
    if curves.GetNormalsAttr().HasAuthoredValue():
        diag.warn("BasisCurves normals are ignored: curves are drawn as round tubes", path)
    centre = to_world(layout.vertex(points), world_from_object)
    radius = (0.5 * radius_scale(world_from_object)
              * np.maximum(layout.along(width[0], width[1])[..., 0], 0.0))
    part = RoundConePart(p0=centre[:, :-1].reshape(-1, 3), p1=centre[:, 1:].reshape(-1, 3),
                         r0=radius[:, :-1].reshape(-1), r1=radius[:, 1:].reshape(-1),
                         material=material_row)
    if colors:
        values, interpolation = display_colors(prim, time, primvar_counts, diag, "BasisCurves")
        color = layout.along(values, interpolation).astype(np.float32)
        part.c0, part.c1 = color[:, :-1].reshape(-1, 3), color[:, 1:].reshape(-1, 3)
    return part
