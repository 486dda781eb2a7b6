"""The reference's UsdGeom Cylinder, Cone, Cylinder_1, Capsule, Capsule_1 and Plane, and the round
cones of Points and linear BasisCurves (`hull_parts`, placed by `round_cone_frame`), read from
the schema and docs/contract.md alone, in NumPy float64, brute force, never tessellated.

Each is a union of parts in its prim's own space: surfaces of revolution about the spine (the
prim's ``axis``) made of straight segments, sphere zones and disks, or one rectangle. A ray
meets each part in closed form (``part_hits``); the hit is the nearest part, and its normal is
that part's (``part_normals``): the reference knows which part it hit, where the renderer
judges from the point.

Coordinates: ``(a, b, s)`` with the spine coordinate s last; for axis X that is (y, z, x), Y
(z, x, y), Z (x, y, z), the ring coordinates following the spine cyclically.
"""
from __future__ import annotations

import math

import numpy as np
from pxr import UsdGeom

KINDS = {UsdGeom.Cylinder: "cylinder", UsdGeom.Cone: "cone", UsdGeom.Cylinder_1: "cylinder_1",
         UsdGeom.Capsule: "capsule", UsdGeom.Capsule_1: "capsule_1", UsdGeom.Plane: "plane"}
SPINES = {"X": 0, "Y": 1, "Z": 2}


def kind_of(prim) -> str | None:
    return next((k for t, k in KINDS.items() if prim.IsA(t)), None)


def read(prim, kind: str, time, fail) -> dict:
    """The prim's dimensions as parts: {"spine": 0-2, "parts": [...]} (see `part_hits`).
    `fail(attribute, value)` raises for a value the contract rejects."""
    def number(name, positive=True):
        value = prim.GetAttribute(name).Get(time)
        if value is None or not math.isfinite(value) or value < 0 or (positive and value == 0):
            fail(name, value)
        return float(value)

    axis = prim.GetAttribute("axis").Get(time)
    if axis not in SPINES:
        fail("axis", axis)
    if kind == "plane":
        width, length = number("width"), number("length")
        # Schema: width along x for axis Z or Y, else z; length along y for Z or X, else z.
        # In (a, b) coordinates: axis Z (x, y), X (y, z), Y (z, x).
        half = {"Z": (width, length), "X": (length, width), "Y": (length, width)}[axis]
        return {"spine": SPINES[axis], "parts": [("rect", 0.5 * half[0], 0.5 * half[1])]}
    if kind in ("cylinder", "cone", "capsule"):
        radius = number("radius")
        bottom, top = radius, (0.0 if kind == "cone" else radius)
    else:
        bottom, top = number("radiusBottom", False), number("radiusTop", False)
        if bottom == 0 and top == 0:
            fail("radiusTop", 0.0)
    height = number("height", positive=kind.startswith("cylinder") or kind == "cone")
    h = 0.5 * height
    if kind in ("cylinder", "cone", "cylinder_1"):
        parts = [("segment", (bottom, -h), (top, h))]
        parts += [("disk", z, r, sign) for z, r, sign in ((-h, bottom, -1.0), (h, top, 1.0))
                  if r > 0]
    else:
        parts = hull_parts(bottom, top, height)
    return {"spine": SPINES[axis], "parts": parts}


def hull_parts(bottom: float, top: float, height: float) -> list:
    """The convex hull of two spheres on the spine, radius `bottom` centred at −height/2 and
    `top` at +height/2, as parts: a capsule, and a round cone of Points or BasisCurves."""
    h = 0.5 * height
    if abs(bottom - top) >= height:
        # One sphere holds the other: their hull is the larger one.
        centre, r = (-h, bottom) if bottom > top else (h, top)
        return [("zone", centre, r, -math.inf, math.inf)]
    # Each sphere up to the latitude where the line tangent to both touches it
    # (sin = (bottom − top) / height), the two joined along that line (USD's capsule too).
    latitude = math.asin((bottom - top) / height)
    low = (bottom * math.cos(latitude), -h + bottom * math.sin(latitude))
    high = (top * math.cos(latitude), h + top * math.sin(latitude))
    return [("zone", -h, bottom, -math.inf, low[1]), ("segment", low, high),
            ("zone", h, top, high[1], math.inf)]


def round_cone_frame(p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """A row-vector 4×4 placing `hull_parts` (spine Z, centred) from p0 (bottom) to p1 (top):
    rotation rows an orthonormal frame whose third row is the unit p1 − p0, translation the
    midpoint. Coincident ends: no rotation."""
    frame = np.eye(4)
    axis = p1 - p0
    length = np.linalg.norm(axis)
    if length > 0:
        z = axis / length
        helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = np.cross(helper, z)
        x /= np.linalg.norm(x)
        frame[:3, :3] = np.stack([x, np.cross(z, x), z])
    frame[3, :3] = 0.5 * (p0 + p1)
    return frame


def to_local(v: np.ndarray, spine: int) -> np.ndarray:
    """Prim-space rows to (a, b, s)."""
    return v[:, [(spine + 1) % 3, (spine + 2) % 3, spine]]


def from_local(v: np.ndarray, spine: int) -> np.ndarray:
    out = np.empty_like(v)
    out[:, [(spine + 1) % 3, (spine + 2) % 3, spine]] = v
    return out


def corners(shape: dict) -> np.ndarray:
    """The 8 prim-space corners of a box holding every part."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for part in shape["parts"]:
        if part[0] == "rect":
            box = np.array([[-part[1], -part[2], 0.0], [part[1], part[2], 0.0]])
        elif part[0] == "segment":
            r = max(part[1][0], part[2][0])
            box = np.array([[-r, -r, part[1][1]], [r, r, part[2][1]]])
        elif part[0] == "disk":
            box = np.array([[-part[2], -part[2], part[1]], [part[2], part[2], part[1]]])
        else:
            _, c, r, _, _ = part
            box = np.array([[-r, -r, c - r], [r, r, c + r]])
        lo, hi = np.minimum(lo, box[0]), np.maximum(hi, box[1])
    local = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                      for z in (lo[2], hi[2])])
    return from_local(local, shape["spine"])


def _roots(a, b, c):
    """Both roots of a t² + b t + c = 0 per ray (the stable form, so a = 0 leaves the linear
    root), inf where there are none."""
    disc = b * b - 4.0 * a * c
    q = -0.5 * (b + np.copysign(np.sqrt(np.maximum(disc, 0.0)), b))
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = np.where(a != 0, q / a, np.inf)
        t1 = np.where(q != 0, c / q, np.inf)
    miss = disc < 0
    return np.where(miss, np.inf, t0), np.where(miss, np.inf, t1)


def part_hits(shape: dict, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """t (P, R) where each ray (prim-space o, d, unnormalised) meets each part, inf if not."""
    o, d = to_local(o, shape["spine"]), to_local(d, shape["spine"])
    out = []
    with np.errstate(divide="ignore", invalid="ignore"):
        for part in shape["parts"]:
            if part[0] in ("rect", "disk"):
                z = 0.0 if part[0] == "rect" else part[1]
                t = (z - o[:, 2]) / d[:, 2]
                a, b = o[:, 0] + t * d[:, 0], o[:, 1] + t * d[:, 1]
                inside = ((np.abs(a) <= part[1]) & (np.abs(b) <= part[2]) if part[0] == "rect"
                          else a * a + b * b <= part[2] ** 2)
                out.append(np.where(inside & np.isfinite(t), t, np.inf))
                continue
            if part[0] == "segment":
                (r0, z0), (r1, z1) = part[1], part[2]
                k = (r1 - r0) / (z1 - z0)  # radius along the spine: ρ = r0 + k (s − z0)
                m = r0 + k * (o[:, 2] - z0)
                roots = _roots(d[:, 0] ** 2 + d[:, 1] ** 2 - (k * d[:, 2]) ** 2,
                               2.0 * (o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1] - m * k * d[:, 2]),
                               o[:, 0] ** 2 + o[:, 1] ** 2 - m * m)
                lo, hi = z0, z1
                extra = [m + k * t * d[:, 2] >= 0 for t in roots]  # not the mirrored nappe
            else:
                _, c, r, lo, hi = part
                oc = o - np.array([0.0, 0.0, c])
                roots = _roots(np.sum(d * d, axis=1), 2.0 * np.sum(oc * d, axis=1),
                               np.sum(oc * oc, axis=1) - r * r)
                extra = [True, True]
            for t, ok in zip(roots, extra):
                s = o[:, 2] + t * d[:, 2]
                out.append(np.where((s >= lo) & (s <= hi) & ok & np.isfinite(t), t, np.inf))
    return np.array(out)


def part_owner(shape: dict) -> list[int]:
    """For each row of `part_hits`, the index of its part."""
    owner = []
    for i, part in enumerate(shape["parts"]):
        owner += [i] * (1 if part[0] in ("rect", "disk") else 2)
    return owner


def part_normals(shape: dict, part_index: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Outward prim-space normals (not unit) at prim-space points p on parts `part_index`."""
    local = to_local(p, shape["spine"])
    n = np.zeros_like(local)
    for i, part in enumerate(shape["parts"]):
        on = part_index == i
        if part[0] == "rect":
            n[on] = (0.0, 0.0, 1.0)
        elif part[0] == "disk":
            n[on] = (0.0, 0.0, part[3])
        elif part[0] == "segment":
            (r0, z0), (r1, z1) = part[1], part[2]
            rho = np.hypot(local[on, 0], local[on, 1])[:, None]
            with np.errstate(divide="ignore", invalid="ignore"):
                ring = np.where(rho > 0, local[on, :2] / rho, 0.0)
            # The segment's outward normal in the (ρ, s) half-plane is (z1 − z0, −(r1 − r0)).
            n[on] = np.concatenate([ring * (z1 - z0), np.full((on.sum(), 1), -(r1 - r0))],
                                   axis=1)
        else:
            n[on] = local[on] - np.array([0.0, 0.0, part[1]])
    return from_local(n, shape["spine"])
