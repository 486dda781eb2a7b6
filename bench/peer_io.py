"""The peers' input and output (bench/peer_embree.py, bench/peer_mitsuba.py): a USD stage read
with pxr and a float32 RGBA OpenEXR written, as a competent Python user would write them
instead of warpshade's reader, by the same lighting
contract (docs/contract.md). It supports only what the benchmark needs: ``UsdGeom.Mesh`` gprims
(fan triangulation, orientation, holes, authored / flat / smooth cage normals, doubleSided,
materialBind subsets), SphereLight / DistantLight / DomeLight with ShadowAPI opt-in,
WarpshadePhong / UsdPreviewSurface / displayColor surfaces and a perspective camera. Sphere,
Cube, PointInstancer and orthographic cameras are refused (PeerError).
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import OpenEXR
from pxr import Usd, UsdGeom, UsdLux, UsdRender, UsdShade


GREY = np.full(3, 0.18)
PHONG = {"ambient": (0, 0, 0), "diffuse": (0.18,) * 3, "specular": (0, 0, 0), "shininess": 1.0}
PREVIEW = {"diffuseColor": (0.18,) * 3, "specularColor": (0, 0, 0), "roughness": 0.5,
           "metallic": 0.0, "useSpecularWorkflow": 0}


class PeerError(Exception):
    pass


def warn(message):
    print(f"{Path(sys.argv[0]).stem}: warning: {message}", file=sys.stderr)


def normalize(v):
    length = np.sqrt(np.einsum("...k,...k->...", v, v))[..., None]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(length > 0, v / length, 0.0)


def dot(a, b):
    return np.einsum("...k,...k->...", a, b)


def segment_sum(index, values, size):
    """Sum rows of `values` (N, 3) into `size` bins by `index` (a faster np.add.at)."""
    return np.stack([np.bincount(index, values[:, k], size) for k in range(3)], axis=1)


# --- Materials ---------------------------------------------------------------------------------

class Surfaces:
    """The (ma, md, ms, mh) table; each bound material is resolved once."""

    def __init__(self, t):
        self.t, self.rows, self.by_material, self.warned = t, [], {}, set()

    def index(self, prim, display_color):
        material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
        if material:
            key = str(material.GetPath())
            if key not in self.by_material:
                row = self.resolve(material)
                self.by_material[key] = None if row is None else self.add(*row)
            if self.by_material[key] is not None:
                return self.by_material[key]
        return self.add(display_color, display_color, np.zeros(3), 0.0)

    def add(self, ma, md, ms, mh):
        self.rows.append((np.asarray(ma, float), np.asarray(md, float), np.asarray(ms, float),
                          float(mh)))
        return len(self.rows) - 1

    def value(self, shader, name, default, material):
        """Own value, or the interface's value it is connected to; a texture-driven input
        keeps its own authored value (with a warning)."""
        own = current = shader.GetInput(name)
        if not own:
            return default
        for _ in range(64):
            sources, _ = current.GetConnectedSources()
            if not sources:
                break
            source = sources[0]
            if (source.sourceType != UsdShade.AttributeType.Input
                    or source.source.GetPrim().IsA(UsdShade.Shader)):
                if material not in self.warned:
                    self.warned.add(material)
                    warn(f"{material}: inputs driven by a texture or shader use their own value")
                current = own
                break
            current = source.source.GetInput(source.sourceName)
        value = current.Get(self.t)
        return default if value is None else value

    def resolve(self, material):
        path = str(material.GetPath())
        shader, _, _ = material.ComputeSurfaceSource()
        if not shader:
            warn(f"{path}: no surface shader, displayColor used")
            return None
        shader_id = shader.GetShaderId()

        def get(name, defaults):
            return self.value(shader, name, defaults[name], path)

        if shader_id == "WarpshadePhong":
            return (np.array(get("ambient", PHONG), float), np.array(get("diffuse", PHONG), float),
                    np.array(get("specular", PHONG), float), float(get("shininess", PHONG)))
        if shader_id == "UsdPreviewSurface":
            color = np.array(get("diffuseColor", PREVIEW), float)
            r = min(max(float(get("roughness", PREVIEW)), 0.05), 1.0)
            mh = 2.0 / r ** 4 - 2.0
            if int(get("useSpecularWorkflow", PREVIEW)) == 1:
                return color, color, np.array(get("specularColor", PREVIEW), float), mh
            metallic = float(get("metallic", PREVIEW))
            return color, color * (1 - metallic), 0.04 * (1 - metallic) + color * metallic, mh
        warn(f"{path}: surface shader {shader_id!r} not supported, displayColor used")
        return None


# --- Meshes --------------------------------------------------------------------------------------

def authored_normals(mesh, t):
    primvar = UsdGeom.PrimvarsAPI(mesh).GetPrimvar("normals")
    if primvar and primvar.HasAuthoredValue():
        return np.asarray(primvar.ComputeFlattened(t), float).reshape(-1, 3), primvar.GetInterpolation()
    attr = mesh.GetNormalsAttr()
    if attr.HasAuthoredValue():
        return np.asarray(attr.Get(t), float).reshape(-1, 3), mesh.GetNormalsInterpolation()
    return None, None


def read_mesh(mesh, t, surfaces):
    """World-space triangles of one mesh: dict of points (P,3), tris (T,3), ng (T,3), corner
    normals (T,3,3), surface (T,), double_sided (T,); or None if it renders nothing."""
    prim, path = mesh.GetPrim(), str(mesh.GetPath())
    points, counts, fvi = (a.Get(t) for a in (mesh.GetPointsAttr(), mesh.GetFaceVertexCountsAttr(),
                                              mesh.GetFaceVertexIndicesAttr()))
    if points is None or counts is None or fvi is None or len(points) == 0 or len(counts) == 0:
        return None
    points = np.asarray(points, float).reshape(-1, 3)
    counts, fvi = np.asarray(counts, np.int64), np.asarray(fvi, np.int64)
    if counts.sum() != len(fvi) or fvi.min() < 0 or fvi.max() >= len(points):
        raise PeerError(f"{path}: faceVertexCounts / faceVertexIndices are inconsistent")
    n_faces = len(counts)
    keep = counts >= 3
    if not keep.all():
        warn(f"{path}: faces with fewer than 3 vertices skipped")
    holes = np.asarray(mesh.GetHoleIndicesAttr().Get(t) or [], np.int64)
    keep[holes[(holes >= 0) & (holes < n_faces)]] = False

    # Fan triangulation (v0, v_k, v_k+1), as positions into faceVertexIndices.
    starts = np.cumsum(counts) - counts
    per_face = np.where(keep, counts - 2, 0)
    tri_face = np.repeat(np.arange(n_faces), per_face)
    k = np.arange(len(tri_face)) - np.repeat(np.cumsum(per_face) - per_face, per_face)
    corner = np.stack([starts[tri_face], starts[tri_face] + k + 1, starts[tri_face] + k + 2], 1)
    tris = fvi[corner]

    m = np.array(mesh.ComputeLocalToWorldTransform(t), float)  # row-vector convention
    if abs(np.linalg.det(m[:3, :3])) < 1e-300:
        warn(f"{path}: singular transform, skipped")
        return None
    to_normal = np.linalg.inv(m[:3, :3]).T
    sign = -1.0 if mesh.GetOrientationAttr().Get(t) == UsdGeom.Tokens.leftHanded else 1.0
    p0, p1, p2 = (points[tris[:, c]] for c in range(3))
    area = sign * np.cross(p1 - p0, p2 - p0)
    ng = normalize(area @ to_normal)

    values, interpolation = authored_normals(mesh, t)
    scheme = mesh.GetSubdivisionSchemeAttr().Get(t)
    if values is not None:
        lookup = {"constant": np.zeros_like(tris), "uniform": np.repeat(tri_face[:, None], 3, 1),
                  "vertex": tris, "varying": tris, "faceVarying": corner}.get(interpolation)
        if lookup is None or (len(lookup) and lookup.max() >= len(values)):
            raise PeerError(f"{path}: normals: bad interpolation {interpolation!r} or too few values")
        world_values = normalize(values @ to_normal)
        corners = world_values[lookup]
        if not world_values.any(axis=1).all():  # zero-length normals: use the face normal
            zero = ~corners.any(axis=-1)
            corners = np.where(zero[..., None], ng[:, None, :], corners)
    elif scheme in ("catmullClark", "loop"):
        face_area = segment_sum(tri_face, area, n_faces)
        face_of_corner = np.repeat(np.arange(n_faces), counts)
        used = keep[face_of_corner]
        vertex = segment_sum(fvi[used], face_area[face_of_corner[used]], len(points))
        corners = normalize(normalize(vertex) @ to_normal)[tris]
    elif scheme in ("none", "bilinear"):
        corners = np.repeat(ng[:, None, :], 3, axis=1)
    else:
        raise PeerError(f"{path}: unknown subdivisionScheme {scheme!r}")

    color = mesh.GetDisplayColorPrimvar().ComputeFlattened(t) if mesh.GetDisplayColorPrimvar() else None
    color = np.asarray(color[0], float) if color is not None and len(color) else GREY
    face_surface = np.full(n_faces, surfaces.index(prim, color), np.int64)
    for subset in UsdShade.MaterialBindingAPI(prim).GetMaterialBindSubsets():
        faces = np.asarray(subset.GetIndicesAttr().Get(t) or [], np.int64)
        face_surface[faces] = surfaces.index(subset.GetPrim(), color)

    nondegenerate = np.any(area != 0, axis=1)  # zero-area triangles cannot be hit
    sel = np.flatnonzero(nondegenerate)
    return {"points": points @ m[:3, :3] + m[3, :3], "tris": tris[sel], "ng": ng[sel],
            "normals": corners[sel], "surface": face_surface[tri_face[sel]],
            "double_sided": np.full(len(sel), bool(mesh.GetDoubleSidedAttr().Get(t)))}


# --- Stage ---------------------------------------------------------------------------------------

def light_radiance(prim, t):
    api = UsdLux.LightAPI(prim)
    color = np.asarray(api.GetColorAttr().Get(t), float)
    return color * float(api.GetIntensityAttr().Get(t)) * 2.0 ** float(api.GetExposureAttr().Get(t))


def read_stage(path, shadows_all):
    stage = Usd.Stage.Open(path)
    if stage is None:
        raise PeerError(f"{path}: cannot open as USD")
    t = Usd.TimeCode(stage.GetStartTimeCode()) if stage.HasAuthoredTimeCodeRange() \
        else Usd.TimeCode.EarliestTime()
    surfaces = Surfaces(t)
    parts, lights, cameras, ambient = [], [], [], np.zeros(3)
    iterator = iter(Usd.PrimRange(stage.GetPseudoRoot(), Usd.TraverseInstanceProxies()))
    for prim in iterator:
        if prim.IsA(UsdGeom.Imageable) and \
                UsdGeom.Imageable(prim).GetVisibilityAttr().Get(t) == UsdGeom.Tokens.invisible:
            iterator.PruneChildren()
            continue
        if prim.IsA(UsdGeom.PointInstancer):
            raise PeerError(f"{prim.GetPath()}: PointInstancer is not supported by the peer")
        if prim.IsA(UsdGeom.Gprim):
            if UsdGeom.Imageable(prim).ComputePurpose() in (UsdGeom.Tokens.guide, UsdGeom.Tokens.proxy):
                continue
            if not prim.IsA(UsdGeom.Mesh):
                raise PeerError(f"{prim.GetPath()}: {prim.GetTypeName()} is not supported by the "
                                "peer (meshes only)")
            part = read_mesh(UsdGeom.Mesh(prim), t, surfaces)
            if part is not None and len(part["tris"]):
                parts.append(part)
        elif prim.IsA(UsdGeom.Camera):
            cameras.append(prim)
        elif prim.HasAPI(UsdLux.LightAPI):
            m = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(t), float)
            shadowed = shadows_all or (prim.HasAPI(UsdLux.ShadowAPI) and
                                       bool(UsdLux.ShadowAPI(prim).GetShadowEnableAttr().Get(t)))
            if prim.IsA(UsdLux.SphereLight):
                lights.append((light_radiance(prim, t), shadowed, m[3, :3], None))
            elif prim.IsA(UsdLux.DistantLight):
                lights.append((light_radiance(prim, t), shadowed, None, normalize(m[2, :3])))
            elif prim.IsA(UsdLux.DomeLight):
                ambient = ambient + light_radiance(prim, t)
                texture = prim.GetAttribute("inputs:texture:file").Get(t)
                if texture is not None and texture.path:
                    warn(f"{prim.GetPath()}: dome texture ignored")
            else:
                warn(f"{prim.GetPath()}: {prim.GetTypeName()} lights are ignored")
    if not parts:
        raise PeerError(f"{path}: no renderable meshes")

    offsets = np.cumsum([0] + [len(p["points"]) for p in parts])
    scene = {key: np.concatenate([p[key] for p in parts])
             for key in ("points", "ng", "normals", "surface", "double_sided")}
    scene["tris"] = np.concatenate([p["tris"] + o for p, o in zip(parts, offsets)])
    used = np.zeros(len(scene["points"]), bool)
    used[scene["tris"].ravel()] = True
    used = scene["points"][used]
    scene["diagonal"] = float(np.linalg.norm(used.max(0) - used.min(0)))
    ma, md, ms, mh = (np.array(column) for column in zip(*surfaces.rows))
    scene.update(ma=ma, md=md, ms=ms, mh=mh, lights=lights, ambient=ambient)
    return stage, t, scene, cameras


def find_camera(stage, t, cameras, camera_path, res):
    settings = None
    settings_path = stage.GetMetadata("renderSettingsPrimPath")
    if settings_path:
        settings = UsdRender.Settings(stage.GetPrimAtPath(settings_path))
        if not settings:
            raise PeerError(f"renderSettingsPrimPath {settings_path!r} is not a RenderSettings prim")
    if res is None and settings and settings.GetResolutionAttr().HasAuthoredValue():
        res = tuple(settings.GetResolutionAttr().Get(t))
    targets = settings.GetCameraRel().GetForwardedTargets() if settings else []
    camera_path = camera_path or (str(targets[0]) if targets else None) \
        or (str(cameras[0].GetPath()) if cameras else None)
    if camera_path is None:
        raise PeerError("no camera in the stage (pass --camera)")
    prim = stage.GetPrimAtPath(camera_path)
    if not prim or not prim.IsA(UsdGeom.Camera):
        raise PeerError(f"{camera_path}: not a Camera")
    camera = UsdGeom.Camera(prim)
    if camera.GetProjectionAttr().Get(t) != UsdGeom.Tokens.perspective:
        raise PeerError(f"{camera_path}: only perspective cameras are supported by the peer")
    return camera, res or (640, 480)


def camera_rays(camera, t, width, height):
    """Origins and unit directions (H*W, 3), row 0 at the top, through pixel centres."""
    h_ap, v_ap, focal = (float(a.Get(t)) for a in (camera.GetHorizontalApertureAttr(),
                                                   camera.GetVerticalApertureAttr(),
                                                   camera.GetFocalLengthAttr()))
    m = np.array(camera.ComputeLocalToWorldTransform(t), float)
    x = 2.0 * (np.arange(width) + 0.5) / width - 1.0
    y = 1.0 - 2.0 * (np.arange(height) + 0.5) / height
    xx, yy = np.meshgrid(x * h_ap / 2 / focal, y * v_ap / 2 / focal)
    local = np.stack([xx, yy, -np.ones_like(xx)], axis=-1).reshape(-1, 3)
    directions = normalize(local @ m[:3, :3])
    return np.broadcast_to(m[3, :3], directions.shape), directions


# --- Output ------------------------------------------------------------------------------------

def write_exr(path, rgba):
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    channels = {c: np.ascontiguousarray(rgba[..., k], np.float32) for k, c in enumerate("RGBA")}
    tmp = f"{path}.tmp{os.getpid()}.exr"
    try:
        OpenEXR.File(header, channels).write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
