"""Fine tessellations of the analytic gprims, with their analytic normals, written from the
UsdGeom schema's own words (not from warpshade's shape code): what each analytic prim is
checked against (a mesh is a verified feature).

A surface of revolution is given by its profile: points (ρ, s) along the spine coordinate s
from bottom to top with their outward normals (nρ, ns); the spine is the prim's `axis`, and
the two ring coordinates follow it cyclically (X: y, z; Y: z, x; Z: x, y)."""
from __future__ import annotations

import math

import numpy as np
from pxr import Gf, UsdGeom, Vt

SPINE = {"X": 0, "Y": 1, "Z": 2}


def _place(ring_a, ring_b, spine, axis):
    """Prim-space points from ring coordinates and spine coordinate for `axis`."""
    k = SPINE[axis]
    out = np.zeros(np.broadcast(ring_a, ring_b, spine).shape + (3,))
    out[..., k] = spine
    out[..., (k + 1) % 3] = ring_a
    out[..., (k + 2) % 3] = ring_b
    return out


def revolution(stage, path, profile, axis="Z", segments=512, caps=True):
    """A closed mesh of revolution: rings at each profile point (ρ, s, nρ, ns), quads between
    them, and flat caps (normal ∓spine) where the first or last ring has ρ > 0 and `caps`.
    Normals are faceVarying, analytic."""
    profile = np.asarray(profile, np.float64)
    rho, s, n_rho, n_s = profile.T
    phi = 2.0 * math.pi * np.arange(segments) / segments
    c, sn = np.cos(phi), np.sin(phi)
    points = _place(rho[:, None] * c, rho[:, None] * sn, s[:, None], axis).reshape(-1, 3)
    vertex_normals = _place(n_rho[:, None] * c, n_rho[:, None] * sn, n_s[:, None] + 0 * c,
                            axis).reshape(-1, 3)
    counts, indices, normals = [], [], []
    for j in range(len(profile) - 1):
        for k in range(segments):
            k1 = (k + 1) % segments
            quad = [j * segments + k, j * segments + k1, (j + 1) * segments + k1,
                    (j + 1) * segments + k]
            counts.append(4)
            indices += quad
            normals += [vertex_normals[q] for q in quad]
    spine_unit = _place(0.0, 0.0, 1.0, axis)
    for ring, sign in ((0, -1.0), (len(profile) - 1, 1.0)):
        if caps and rho[ring] > 0:
            cap = [ring * segments + k for k in range(segments)]
            counts.append(segments)
            indices += cap if sign > 0 else cap[::-1]
            normals += [sign * spine_unit] * segments
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
    mesh.CreateFaceVertexCountsAttr(counts)
    mesh.CreateFaceVertexIndicesAttr(indices)
    mesh.CreateSubdivisionSchemeAttr("none")
    mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(normals, np.float32)))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.faceVarying)
    return mesh


def frustum_profile(bottom, top, height):
    """Cylinder_1 (a Cylinder: bottom = top; a Cone: top = 0, its apex at +height/2): the
    straight side from (bottom, −h/2) to (top, +h/2); its normal is perpendicular to that
    line."""
    h = 0.5 * height
    n = np.array([2.0 * h, bottom - top])
    n /= np.linalg.norm(n)
    return [(bottom, -h, n[0], n[1]), (top, h, n[0], n[1])]


def capsule_profile(bottom, top, height, rings=256):
    """Capsule_1 (a Capsule: bottom = top): spheres of radius `bottom` at −height/2 and `top`
    at +height/2 joined by the line tangent to both (USD's capsule mesh generator clips the
    spheres at that tangent's latitude)."""
    h = 0.5 * height
    latitude = math.asin((bottom - top) / height)  # of the tangent points, on both spheres
    out = []
    for centre, radius, lo, hi in ((-h, bottom, -math.pi / 2, latitude),
                                   (h, top, latitude, math.pi / 2)):
        for a in np.linspace(lo, hi, rings):
            out.append((radius * math.cos(a), centre + radius * math.sin(a), math.cos(a),
                        math.sin(a)))
    return out


def plane(stage, path, width, length, axis="Z", double_sided=True):
    """UsdGeom.Plane's quad: width along x (axis Z or Y) or z (axis X), length along y (axis
    Z or X) or z (axis Y), facing +axis."""
    k = SPINE[axis]
    w_axis = 2 if axis == "X" else 0
    l_axis = 2 if axis == "Y" else 1
    corners = []
    for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        p = [0.0, 0.0, 0.0]
        p[w_axis] = a * width / 2
        p[l_axis] = b * length / 2
        corners.append(p)
    corners = np.array(corners)
    normal = np.zeros(3)
    normal[k] = 1.0
    # Wind the quad counter-clockwise seen from +axis.
    if np.dot(np.cross(corners[1] - corners[0], corners[2] - corners[0]), normal) < 0:
        corners = corners[::-1]
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreatePointsAttr([Gf.Vec3f(*p) for p in corners])
    mesh.CreateFaceVertexCountsAttr([4])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    mesh.CreateSubdivisionSchemeAttr("none")
    mesh.CreateDoubleSidedAttr(double_sided)
    return mesh
