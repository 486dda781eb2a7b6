"""Open a stage and read it, at one time, into a `Scene`."""
from __future__ import annotations

import os

import numpy as np
from pxr import Sdf, Tf, Usd, UsdGeom, UsdRender, UsdShade

from ..errors import SceneError
from ..scene import Camera, Materials, Scene, Shapes, Triangles
from ..settings import RenderSettings
from . import camera as cameras
from .diagnostics import Diagnostics
from .geometry import read_mesh, read_shape, shape_world_bounds
from .lights import LightCollector, is_light
from .materials import MaterialTable

RENDERED_PURPOSES = {UsdGeom.Tokens.default_, UsdGeom.Tokens.render}
SHAPE_TYPES = (UsdGeom.Sphere, UsdGeom.Cube)


def open_stage(path: str) -> Usd.Stage:
    """Open a USD layer as a stage. Raises SceneError naming the file on any failure."""
    if not os.path.exists(path):
        raise SceneError("no such file", layer=path)
    if os.path.isdir(path):
        raise SceneError("is a folder, not a USD file", layer=path)
    if not Sdf.FileFormat.FindByExtension(os.path.splitext(path)[1].lstrip(".") or "-"):
        raise SceneError("is not a USD file (unknown extension)", layer=path)
    try:
        stage = Usd.Stage.Open(path)
    except Tf.ErrorException as error:
        raise SceneError(f"cannot be opened as USD: {_first_line(error)}", layer=path) from None
    if stage is None:
        raise SceneError("cannot be opened as USD", layer=path)
    return stage


def _first_line(error: Exception) -> str:
    """The first message of a Tf error ("Error in 'func' at line N in file F : 'message'")."""
    first = [part for part in str(error).split("Error in ") if part.strip()][0]
    message = first.split(" : ", 1)[1] if " : " in first else first
    return " ".join(message.split()).strip("'\" ")[:300]


def render_time(stage, settings: RenderSettings) -> Usd.TimeCode:
    if settings.time is not None:
        return Usd.TimeCode(settings.time)
    if stage.HasAuthoredTimeCodeRange():
        return Usd.TimeCode(stage.GetStartTimeCode())
    return Usd.TimeCode.EarliestTime()


def load_scene(stage: Usd.Stage, settings: RenderSettings) -> Scene:
    """Read everything the renderer needs from `stage` at the settings' time.

    Raises SceneError (naming the layer, prim and attribute) when the stage cannot be rendered
    as asked: no geometry, an unknown camera path, invalid topology. Warnings for what the
    model does not cover are logged on the "warpshade" logger and kept in `Scene.notes`."""
    time = render_time(stage, settings)
    layer = stage.GetRootLayer().identifier
    diag = Diagnostics()
    xforms = UsdGeom.XformCache(time)
    materials = MaterialTable(time, diag)
    lights = LightCollector(time, settings.shadows, diag)
    mesh_parts, shape_parts, prim_paths, part_prims = [], [], [], []
    camera_prims, settings_prims = [], []

    def world_from(prim):
        return np.array(xforms.GetLocalToWorldTransform(prim), np.float64).T

    iterator = iter(Usd.PrimRange(stage.GetPseudoRoot(), Usd.TraverseInstanceProxies()))
    for prim in iterator:
        if prim.IsA(UsdGeom.Imageable):
            imageable = UsdGeom.Imageable(prim)
            if imageable.GetVisibilityAttr().Get(time) == UsdGeom.Tokens.invisible:
                iterator.PruneChildren()  # invisibility is inherited
                continue
            if imageable.ComputePurpose() not in RENDERED_PURPOSES:
                iterator.PruneChildren()  # so is a guide or proxy purpose
                continue
        if prim.IsA(UsdGeom.Camera):
            camera_prims.append(prim)
        elif is_light(prim):
            lights.add(prim, world_from(prim))
        elif prim.IsA(UsdGeom.PointInstancer):
            diag.warn("PointInstancer is not supported yet; skipped with its prototypes",
                      str(prim.GetPath()))
            iterator.PruneChildren()
        elif prim.IsA(UsdGeom.Mesh):
            subsets = [(np.asarray(s.GetIndicesAttr().Get(time) or [], np.int64),
                        materials.for_prim(s.GetPrim()))
                       for s in UsdShade.MaterialBindingAPI(prim).GetMaterialBindSubsets()]
            part = read_mesh(prim, time, world_from(prim), materials.for_prim(prim), subsets, diag)
            if part is not None and len(part.indices):
                mesh_parts.append(part)
                part_prims.append(len(prim_paths))
                prim_paths.append(str(prim.GetPath()))
        elif any(prim.IsA(t) for t in SHAPE_TYPES):
            world = world_from(prim)
            if abs(np.linalg.det(world[:3, :3])) < np.finfo(np.float64).tiny:
                diag.warn("gprims with a non-invertible (zero-scale) transform are skipped",
                          str(prim.GetPath()))
                continue
            shape_parts.append((read_shape(prim, time, world, materials.for_prim(prim)),
                                len(prim_paths)))
            prim_paths.append(str(prim.GetPath()))
        elif prim.IsA(UsdGeom.Gprim):
            diag.warn(f"unsupported prim type {prim.GetTypeName()} is not rendered",
                      str(prim.GetPath()))
        elif prim.IsA(UsdRender.Settings):
            settings_prims.append(prim)

    if not mesh_parts and not shape_parts:
        raise SceneError("no renderable geometry (Mesh, Sphere or Cube) at time "
                         f"{_time_text(time)}", layer=layer)

    triangles = _concatenate_meshes(mesh_parts, part_prims)
    shapes = _shape_arrays(shape_parts)
    lower = np.minimum(triangles.points.min(axis=0) if triangles.count else np.inf,
                       shapes.lower.min(axis=0) if shapes.count else np.inf)
    upper = np.maximum(triangles.points.max(axis=0) if triangles.count else -np.inf,
                       shapes.upper.max(axis=0) if shapes.count else -np.inf)

    render_settings = cameras.find_render_settings(stage, settings_prims)
    resolution = (settings.resolution or cameras.settings_resolution(render_settings, time)
                  or cameras.DEFAULT_RESOLUTION)
    camera = _choose_camera(stage, settings, render_settings, camera_prims, time, xforms,
                            (lower, upper), resolution, diag)
    ma, md, ms, mh = materials.arrays()
    return Scene(triangles=triangles, shapes=shapes,
                 materials=Materials(ambient=ma, diffuse=md, specular=ms, shininess=mh),
                 lights=lights.build(), camera=camera, resolution=resolution,
                 prim_paths=prim_paths, bounds=(lower, upper),
                 time=None if time.IsEarliestTime() else time.GetValue(),
                 notes=diag.emit())


def _time_text(time) -> str:
    return "earliest" if time.IsEarliestTime() else f"{time.GetValue():g}"


def _choose_camera(stage, settings, render_settings, camera_prims, time, xforms, bounds,
                   resolution, diag) -> Camera:
    def read(path, source):
        prim = stage.GetPrimAtPath(path) if Sdf.Path.IsValidPathString(path) else None
        world = (np.array(xforms.GetLocalToWorldTransform(prim), np.float64).T
                 if prim and prim.IsA(UsdGeom.Xformable) else np.eye(4))
        return cameras.read_camera(stage, path, time, world, source)

    if settings.camera:
        return read(settings.camera, "--camera")
    path = cameras.settings_camera_path(render_settings)
    if path:
        return read(path, f"{render_settings.GetPath()}.camera")
    if camera_prims:
        chosen = str(camera_prims[0].GetPath())
        if len(camera_prims) > 1:
            diag.warn(f"several cameras and no render settings camera; using {chosen} "
                      "(choose with --camera)")
        return read(chosen, "camera")
    up_axis = UsdGeom.GetStageUpAxis(stage)
    diag.warn(f"no camera in the stage: framing the scene's bounds from the "
              f"{'-Y' if up_axis == UsdGeom.Tokens.z else '+Z'} side ({up_axis}-up)")
    return cameras.framing_camera(*bounds, resolution, up_axis)


def _concatenate_meshes(parts, part_prims) -> Triangles:
    if not parts:
        return Triangles(points=np.zeros((0, 3), np.float32), indices=np.zeros((0, 3), np.int32),
                         corner_normals=np.zeros((0, 3, 3), np.float32),
                         material=np.zeros(0, np.int32), double_sided=np.zeros(0, np.int32),
                         prim=np.zeros(0, np.int32), flat=True)
    offsets = np.cumsum([0] + [len(p.points) for p in parts])
    return Triangles(
        points=np.concatenate([p.points for p in parts]).astype(np.float32),
        indices=np.concatenate([p.indices + o for p, o in zip(parts, offsets)]).astype(np.int32),
        corner_normals=np.concatenate([p.corner_normals for p in parts]).astype(np.float32),
        material=np.concatenate([p.face_material for p in parts]).astype(np.int32),
        double_sided=np.concatenate([np.full(len(p.indices), int(p.double_sided), np.int32)
                                     for p in parts]),
        prim=np.concatenate([np.full(len(p.indices), i, np.int32)
                             for p, i in zip(parts, part_prims)]),
        flat=all(p.flat for p in parts),
    )


def _shape_arrays(parts) -> Shapes:
    n = len(parts)
    bounds = [shape_world_bounds(p) for p, _ in parts]
    return Shapes(
        kind=np.array([p.kind for p, _ in parts], np.int32),
        object_from_world=np.array([np.linalg.inv(p.world_from_object) for p, _ in parts],
                                   np.float32).reshape(n, 4, 4),
        size=np.array([p.size for p, _ in parts], np.float32),
        material=np.array([p.material for p, _ in parts], np.int32),
        double_sided=np.array([int(p.double_sided) for p, _ in parts], np.int32),
        prim=np.array([i for _, i in parts], np.int32),
        lower=np.array([b[0] for b in bounds], np.float32).reshape(n, 3),
        upper=np.array([b[1] for b in bounds], np.float32).reshape(n, 3),
    )
