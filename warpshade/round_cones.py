"""Round cones: what `UsdGeom.Points` and `UsdGeom.BasisCurves` become (docs/contract.md,
"Points and curves"). A round cone is the convex hull of two spheres (centre p0, radius r0 and
centre p1, radius r1): two spherical caps joined by the cone tangent to both. A point is one
whose spheres coincide (a sphere); a piece of a curve one per straight piece, so that
consecutive pieces, sharing an end sphere, make a closed round tube.

They are kept in world (camera-relative) space, not as shapes with a matrix each, and traced
through their own `wp.Bvh` over their world boxes: a million points cost a million
(centre, radius) pairs and one tree. Intersection is exact (after iq's round-cone
intersection, written for any ray direction and for rays that start inside).
"""
from __future__ import annotations

import numpy as np
import warp as wp

from .runtime import DEVICE
from .scene import RoundCones

# cuBQL builds a million points' tree in 0.4 s against SAH's 1.2 s (4 per leaf, 2 cores).
BVH_CONSTRUCTOR = "cubql"
BVH_LEAF_SIZE = 4


@wp.struct
class RoundConeData:
    bvh: wp.uint64                           # over the world boxes
    p0: wp.array(dtype=wp.vec3)              # end centres (camera-relative world space)
    p1: wp.array(dtype=wp.vec3)
    r0: wp.array(dtype=wp.float32)           # end radii (world units)
    r1: wp.array(dtype=wp.float32)
    c0: wp.array(dtype=wp.vec3)              # displayColor at each end
    c1: wp.array(dtype=wp.vec3)
    material: wp.array(dtype=wp.int32)
    prim: wp.array(dtype=wp.int32)
    instance: wp.array(dtype=wp.int32)


class RoundConeTree:
    """Owns a scene's round cones on the device and their BVH (keep it alive while tracing)."""

    def __init__(self):
        self.data = RoundConeData()
        self._host = None
        self.update(None)

    def update(self, cones: RoundCones | None) -> None:
        """Take `cones` (None or empty: nothing to trace); the tree is kept when they did not
        change and rebuilt otherwise."""
        if cones is None or cones.count == 0:
            cones = RoundCones.empty()
        key = (cones.p0, cones.p1, cones.r0, cones.r1)
        if self._host is not None and all(np.array_equal(a, b) for a, b in zip(key, self._host)):
            self._host = key
        else:
            self._host = key
            self._build(cones)
        d = self.data
        d.c0, d.c1 = _array(cones.c0, wp.vec3), _array(cones.c1, wp.vec3)
        d.material = _array(cones.material, wp.int32)
        d.prim = _array(cones.prim, wp.int32)
        d.instance = _array(cones.instance, wp.int32)

    def _build(self, cones: RoundCones) -> None:
        d = self.data
        d.p0, d.r0 = _array(cones.p0, wp.vec3), _array(cones.r0, wp.float32)
        # Points share one array for both ends (no memory for the second).
        d.p1 = d.p0 if cones.p1 is cones.p0 else _array(cones.p1, wp.vec3)
        d.r1 = d.r0 if cones.r1 is cones.r0 else _array(cones.r1, wp.float32)
        self.bvh = None
        d.bvh = 0
        if cones.count:
            lower, upper = cones.bounds()
            self._lower, self._upper = _array(lower, wp.vec3), _array(upper, wp.vec3)
            self.bvh = wp.Bvh(self._lower, self._upper, constructor=BVH_CONSTRUCTOR,
                              leaf_size=BVH_LEAF_SIZE)
            d.bvh = self.bvh.id


def _array(a: np.ndarray, dtype) -> wp.array:
    """Shared with NumPy on the CPU device (no copy)."""
    return wp.array(np.ascontiguousarray(a), dtype=dtype, device=DEVICE, copy=DEVICE != "cpu")


@wp.func
def _sphere_roots(oc: wp.vec3, d: wp.vec3, dd: float, r: float, lo: float, best: float,
                  ba: wp.vec3, y_from: float, side: float) -> float:
    """The nearer of `best` and each root t in (lo, best) of |oc + t·d| = r (oc: the origin
    from the sphere's centre) where side·(ba·(oc + t·d) − y_from) ≥ 0: on its cap (side ±1) or
    anywhere (side 0). The perpendicular form keeps float32 precision for small spheres (Ray
    Tracing Gems, chapter 7)."""
    t_mid = -wp.dot(oc, d) / dd
    l = oc + t_mid * d
    disc = r * r - wp.dot(l, l)
    if disc >= 0.0:
        h = wp.sqrt(disc / dd)
        for k in range(2):
            t = t_mid - h
            if k == 1:
                t = t_mid + h
            if t > lo and t < best and side * (wp.dot(ba, oc + t * d) - y_from) >= 0.0:
                best = t
    return best


@wp.func
def intersect_round_cone(p0: wp.vec3, p1: wp.vec3, r0: float, r1: float, o: wp.vec3,
                         d: wp.vec3, t_min: float, t_max: float) -> float:
    """Nearest t in (t_min, t_max) where o + t·d meets the round cone's surface, else exactly
    t_max. With ba = p1 − p0, rr = r0 − r1, d2 = |ba|² − rr² and the axial coordinate
    y = ba·(p − p0) − r0·rr of a point p, the surface is the body (the tangent cone where
    0 ≤ y ≤ d2), cap 0 (sphere 0 where y ≤ 0) and cap 1 (sphere 1 where y ≥ d2); when one
    sphere holds the other (d2 ≤ 0, a point among them) it is the larger sphere."""
    dd = wp.dot(d, d)
    # Solved from the ray's point nearest the piece's middle: the quadratics then subtract
    # numbers of the piece's size, not of its distance (float32 keeps small points round).
    t_shift = wp.dot(0.5 * (p0 + p1) - o, d) / dd
    o = o + t_shift * d
    lo = t_min - t_shift
    hi = t_max - t_shift
    ba = p1 - p0
    oa = o - p0
    rr = r0 - r1
    m0 = wp.dot(ba, ba)
    d2 = m0 - rr * rr
    best = hi
    if d2 <= 0.0:
        if r0 >= r1:
            best = _sphere_roots(oa, d, dd, r0, lo, best, ba, 0.0, 0.0)
        else:
            best = _sphere_roots(o - p1, d, dd, r1, lo, best, ba, 0.0, 0.0)
    else:
        # Body: d2·|q|² − (ba·q)² + 2·r0·rr·(ba·q) − m0·r0² = 0 for q = oa + t·d.
        m1 = wp.dot(ba, oa)
        m2 = wp.dot(ba, d)
        m3 = wp.dot(d, oa)
        k2 = d2 * dd - m2 * m2
        k1 = d2 * m3 - m1 * m2 + m2 * rr * r0
        k0 = d2 * wp.dot(oa, oa) - m1 * m1 + 2.0 * m1 * rr * r0 - m0 * r0 * r0
        h = k1 * k1 - k0 * k2
        if h >= 0.0 and k2 != 0.0:
            sq = wp.sqrt(h)
            for k in range(2):
                t = (-k1 - sq) / k2
                if k == 1:
                    t = (-k1 + sq) / k2
                y = m1 - r0 * rr + t * m2
                if t > lo and t < best and y >= 0.0 and y <= d2:
                    best = t
        # Caps: y ≤ 0 on sphere 0; y ≥ d2 on sphere 1, i.e. ba·(p − p1) ≥ rr·r1.
        best = _sphere_roots(oa, d, dd, r0, lo, best, ba, r0 * rr, -1.0)
        best = _sphere_roots(o - p1, d, dd, r1, lo, best, ba, rr * r1, 1.0)
    if best < hi:
        return best + t_shift
    return t_max


@wp.func
def intersect_piece(c: RoundConeData, index: int, o: wp.vec3, d: wp.vec3, t_min: float,
                    t_max: float) -> float:
    """`intersect_round_cone` for round cone `index`."""
    return intersect_round_cone(c.p0[index], c.p1[index], c.r0[index], c.r1[index], o, d,
                                t_min, t_max)


@wp.func
def piece_parameter(c: RoundConeData, index: int, p: wp.vec3) -> float:
    """Where the surface point p lies along round cone `index`, 0 at p0 to 1 at p1: on the body
    y/d2 (the centre of the sphere, swept from end to end, that touches the surface at p),
    0 on cap 0 and 1 on cap 1; the larger end when one sphere holds the other."""
    p0 = c.p0[index]
    ba = c.p1[index] - p0
    r0 = c.r0[index]
    rr = r0 - c.r1[index]
    d2 = wp.dot(ba, ba) - rr * rr
    s = float(0.0)
    if d2 > 0.0:
        s = wp.clamp((wp.dot(ba, p - p0) - r0 * rr) / d2, 0.0, 1.0)
    elif rr < 0.0:
        s = 1.0
    return s


@wp.func
def piece_normal(c: RoundConeData, index: int, p: wp.vec3, s: float) -> wp.vec3:
    """Unit outward normal at the surface point p of round cone `index`, whose
    `piece_parameter` is s: from the centre of the sphere touching there (p0 + s·ba, the
    sphere's own centre on a cap) to p."""
    p0 = c.p0[index]
    return wp.normalize(p - (p0 + s * (c.p1[index] - p0)))


@wp.func
def piece_color(c: RoundConeData, index: int, s: float) -> wp.vec3:
    """displayColor at parameter s, linear between the two ends."""
    return (1.0 - s) * c.c0[index] + s * c.c1[index]
