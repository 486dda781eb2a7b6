"""What a worker keeps between the frames of one scene: the opened `Usd.Stage` and the
`warpshade.render.Renderer` with its BVHs.

Each frame is read afresh (`warpshade.usd.load_scene` at the frame's time: camera, lights and
materials may be animated), then its geometry is compared with the kept renderer's, array by
array, which is exact whatever USD animated (points, transforms, visibility, instancers):
- identical geometry (lights or materials move, the camera stays): the BVHs are kept as they
  are ("kept");
- the same topology with moved points or shapes: the points are written into the kept
  `wp.Mesh` / the shape bounds into the kept `wp.Bvh`, and both are refit, not rebuilt
  ("refit"). A moving camera lands here too: warpshade stores the scene camera-relative
  (world minus camera position, for float32 precision), so a camera move shifts every point;
  keeping the BVH as is would need `load_scene` to take the previous frame's origin;
- anything else (faces added or removed, a prim hidden): a new renderer ("rebuilt").
The decision is returned, and the worker writes it into the attempt's log.

A cached stage is dropped when its file's size or modification time changes.
"""
from __future__ import annotations

import collections
import dataclasses
import os
import time

import numpy as np
import warp as wp

from warpshade import usd
from warpshade.camera import camera_data
from warpshade.lights import light_data
from warpshade.render import OFFSET_SCENE_FRACTION, Renderer
from warpshade.runtime import DEVICE
from warpshade.scene import Scene
from warpshade.settings import RenderSettings, check_ray_budget, check_resolution
from warpshade.shading import material_data

# Scenes a worker keeps open at once (a worker usually renders consecutive frames of one job).
DEFAULT_CAPACITY = 2

KEPT, REFIT, BUILT, REBUILT = "kept", "refit", "built", "rebuilt"


class _Entry:
    def __init__(self, key, stage):
        self.key = key
        self.stage = stage
        self.renderer: Renderer | None = None


class SceneCache:
    """Opened stages and their renderers, least recently used dropped first."""

    def __init__(self, capacity: int = DEFAULT_CAPACITY):
        self.capacity = capacity
        self._entries: collections.OrderedDict[str, _Entry] = collections.OrderedDict()

    def prepare(self, path: str, settings: RenderSettings) -> "Prepared":
        """The renderer for `path` at `settings.time`, the stage, how the renderer was
        obtained (kept, refit, built, rebuilt) and the seconds spent. Raises SceneError /
        SettingsError."""
        t0 = time.perf_counter()
        stat = os.stat(path)
        key = (stat.st_size, stat.st_mtime_ns)
        entry = self._entries.get(path)
        if entry is None or entry.key != key:
            self._entries.pop(path, None)
            entry = _Entry(key, usd.open_stage(path))
            self._entries[path] = entry
            while len(self._entries) > self.capacity:
                self._entries.popitem(last=False)
        self._entries.move_to_end(path)
        t1 = time.perf_counter()
        scene = usd.load_scene(entry.stage, settings)
        # The checks `warpshade.render_stage` makes before rendering.
        check_resolution(scene.resolution, settings.spp)
        check_ray_budget(scene.resolution, settings.spp, int(scene.lights.shadowed.sum()),
                         settings.max_rays)
        t2 = time.perf_counter()
        if entry.renderer is None:
            entry.renderer, how = Renderer(scene), BUILT
        elif same_geometry(entry.renderer.scene, scene):
            _retarget(entry.renderer, scene)
            how = KEPT
        elif same_topology(entry.renderer.scene, scene):
            _refit(entry.renderer, scene)
            _retarget(entry.renderer, scene)
            how = REFIT
        else:
            entry.renderer, how = Renderer(scene), REBUILT
        t3 = time.perf_counter()
        return Prepared(entry.renderer, entry.stage, how,
                        {"open": t1 - t0, "read": t2 - t1, "bvh": t3 - t2})


@dataclasses.dataclass(frozen=True)
class Prepared:
    renderer: Renderer
    stage: object                  # the pxr Usd.Stage
    geometry: str                  # kept, refit, built, rebuilt
    seconds: dict[str, float]      # open (0 when the stage was kept), read, bvh


_TOPOLOGY = {"triangles": ("indices", "normal_index", "material", "double_sided", "prim"),
             "shapes": ("kind", "material", "double_sided", "prim")}
_PLACEMENT = {"triangles": ("points", "normals"),
              "shapes": ("object_from_world", "size", "lower", "upper")}


def same_topology(a: Scene, b: Scene) -> bool:
    """The same faces, shapes, materials and sides; points and placements may differ."""
    if a.triangles.flat != b.triangles.flat:
        return False
    for part, fields in _TOPOLOGY.items():
        for name in fields + _PLACEMENT[part]:
            x, y = getattr(getattr(a, part), name), getattr(getattr(b, part), name)
            if x.shape != y.shape or (name in fields and not np.array_equal(x, y)):
                return False
    return True


def same_geometry(a: Scene, b: Scene) -> bool:
    """Bit-identical geometry: the kept BVHs are exactly the ones this frame would build."""
    return same_topology(a, b) and all(
        np.array_equal(getattr(getattr(a, part), name), getattr(getattr(b, part), name))
        for part, fields in _PLACEMENT.items() for name in fields)


def _refit(renderer: Renderer, scene: Scene) -> None:
    """Move the kept BVHs' primitives to this frame's placement and refit the trees."""
    geometry = renderer.geometry
    tris, shapes = scene.triangles, scene.shapes
    arr = lambda a, dtype: wp.array(a, dtype=dtype, device=DEVICE)  # noqa: E731
    if tris.count:
        geometry.mesh.points.assign(np.ascontiguousarray(tris.points, np.float32))
        geometry.mesh.refit()
        geometry.data.normals = arr(tris.normals, wp.vec3)
    if shapes.count:
        geometry.shape_bvh.lowers.assign(np.ascontiguousarray(shapes.lower, np.float32))
        geometry.shape_bvh.uppers.assign(np.ascontiguousarray(shapes.upper, np.float32))
        geometry.shape_bvh.refit()
        geometry.data.shape_object_from_world = arr(shapes.object_from_world, wp.mat44)
        geometry.data.shape_size = arr(shapes.size, wp.float32)


def _retarget(renderer: Renderer, scene: Scene) -> None:
    """Point a kept renderer at this frame's scene: camera, lights, materials, resolution.
    Mirrors `Renderer.__init__` minus the geometry (an API for this, `Renderer.update(scene)`,
    would belong in warpshade.render)."""
    renderer.scene = scene
    renderer.materials = material_data(scene.materials)
    renderer.lights = light_data(scene.lights)
    renderer.camera = camera_data(scene.camera)
    renderer.offset_scene = OFFSET_SCENE_FRACTION * scene.extent
