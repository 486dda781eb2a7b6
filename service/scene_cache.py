"""What a worker keeps between the frames of one scene: the opened `Usd.Stage` and the
`warpshade.render.Renderer` with its BVHs.

Each frame is read afresh (`warpshade.usd.load_scene` at the frame's time: camera, lights,
materials and visibility may be animated) and handed to the kept renderer, whose
`Renderer.update` compares the geometry: identical triangles keep the BVH as it is ("kept"),
moved points refit it ("refit"), a changed topology rebuilds it ("rebuilt").

Camera-relative coordinates: warpshade subtracts an origin (the camera position) from every
point before casting to float32. Every frame of a job uses one origin, the camera position at
the job's first frame (`origin_time`), as `warpshade render --frames` does for a sequence, so
that a moving camera does not move the geometry (the BVH is kept), and so that a frame's bytes
do not depend on which worker rendered it, or after which other frames: the service writes
exactly what `warpshade render STAGE --frames <the job's frames>` writes.

A cached stage is dropped when its file's size or modification time changes.
"""
from __future__ import annotations

import collections
import dataclasses
import os
import time

from warpshade import usd
from warpshade.render import Renderer
from warpshade.settings import RenderSettings, check_ray_budget, check_resolution

# Scenes a worker keeps open at once (a worker usually renders consecutive frames of one job).
DEFAULT_CAPACITY = 2


@dataclasses.dataclass(frozen=True)
class Prepared:
    renderer: Renderer
    stage: object                  # the pxr Usd.Stage
    geometry: str                  # built, kept, refit, rebuilt (see Renderer.update)
    seconds: dict[str, float]      # open (0 when the stage was kept), read, bvh


class _Entry:
    def __init__(self, key, stage):
        self.key = key
        self.stage = stage
        self.origins: dict[float, object] = {}   # origin_time → camera-relative origin
        self.renderer: Renderer | None = None


class SceneCache:
    """Opened stages and their renderers, least recently used dropped first."""

    def __init__(self, capacity: int = DEFAULT_CAPACITY):
        self.capacity = capacity
        self._entries: collections.OrderedDict[str, _Entry] = collections.OrderedDict()

    def prepare(self, path: str, settings: RenderSettings, origin_time: float) -> Prepared:
        """The renderer for `path` at `settings.time`, in the camera-relative space of
        `origin_time`. Raises SceneError / SettingsError naming what is wrong."""
        t0 = time.perf_counter()
        stat = os.stat(path)
        key = (stat.st_size, stat.st_mtime_ns)
        entry = self._entries.get(path)
        opened = entry is None or entry.key != key
        if opened:
            self._entries.pop(path, None)
            entry = _Entry(key, usd.open_stage(path))
            self._entries[path] = entry
            while len(self._entries) > self.capacity:
                self._entries.popitem(last=False)
        self._entries.move_to_end(path)
        t1 = time.perf_counter()
        origin = entry.origins.get(origin_time)
        if origin is None and settings.time != origin_time:
            # This worker's first frame of the job is not the job's first: read the first
            # frame once for its camera position.
            first = usd.load_scene(entry.stage, settings.replace(time=origin_time),
                                   log_warnings=False)
            origin = entry.origins[origin_time] = first.origin
        scene = usd.load_scene(entry.stage, settings, origin=origin)
        entry.origins.setdefault(origin_time, scene.origin)
        # The checks `warpshade.render_stage` makes before rendering.
        check_resolution(scene.resolution, settings.spp)
        check_ray_budget(scene.resolution, settings.spp, scene.lights.shadow_rays,
                         settings.max_rays)
        t2 = time.perf_counter()
        if entry.renderer is None:
            entry.renderer, how = Renderer(scene), "built"
        else:
            how = entry.renderer.update(scene)
        t3 = time.perf_counter()
        return Prepared(entry.renderer, entry.stage, how,
                        {"open": t1 - t0 if opened else 0.0, "read": t2 - t1, "bvh": t3 - t2})
