"""What a worker keeps between the frames of one scene: the opened `Usd.Stage` and its
`warpshade.StageRenderer` (with the BVHs), the same frame pipeline `warpshade render` and
`warpshade.render_stage` use.

Each frame is read afresh (at the frame's time: camera, lights, materials and visibility may
be animated) and the kept renderer compares the geometry: identical triangles keep the BVH as
it is ("kept"), moved points refit it ("refit"), a changed topology rebuilds it ("rebuilt").

Camera-relative coordinates: every frame of a job uses one origin, the camera position at the
job's first frame (`origin_time`, see `StageRenderer`), as `warpshade render --frames` does for
a sequence, so that a frame's bytes do not depend on which worker rendered it, or after which
other frames: the service writes exactly what `warpshade render STAGE --frames <the job's
frames>` writes.

A cached stage is dropped when its file's size or modification time changes. With a
`Confinement` (service/assets.py), a stage's dependencies are checked before it is opened and
its composed layers and prims after, and a frame reads textures only inside the roots.
"""
from __future__ import annotations

import collections
import dataclasses
import os
import time

from warpshade import usd
from warpshade.usd import textures
from warpshade.api import PreparedFrame, StageRenderer
from warpshade.settings import RenderSettings

# Scenes a worker keeps open at once (a worker usually renders consecutive frames of one job).
DEFAULT_CAPACITY = 2


@dataclasses.dataclass(frozen=True)
class Prepared:
    renderer: StageRenderer        # trace `frame` with renderer.trace(frame, ...)
    frame: PreparedFrame           # read, checked, its BVH up to date
    opened: bool                   # the stage was opened for this frame (else it was kept)
    seconds: dict[str, float]      # open (0 when the stage was kept), read, bvh


class SceneCache:
    """Opened stages and their renderers, least recently used dropped first."""

    def __init__(self, capacity: int = DEFAULT_CAPACITY):
        self.capacity = capacity
        # path → ((size, mtime), the stage's renderer)
        self._entries: collections.OrderedDict[str, tuple] = collections.OrderedDict()

    def prepare(self, path: str, settings: RenderSettings, origin_time: float,
                confinement=None) -> Prepared:
        """The frame of `path` at `settings.time`, in the camera-relative space of
        `origin_time`, ready to trace, reading only what `confinement` (an
        `assets.Confinement`) allows. Raises SceneError / SettingsError naming what is
        wrong."""
        t0 = time.perf_counter()
        stat = os.stat(path)
        key = (stat.st_size, stat.st_mtime_ns)
        seen, renderer = self._entries.get(path, (None, None))
        opened = seen != key
        if opened:
            self._entries.pop(path, None)
            # The walk's layers, held while the stage opens, are not read twice.
            held = confinement.check_dependencies(path) if confinement is not None else []
            stage = usd.open_stage(path)
            del held
            if confinement is not None:
                confinement.check_stage(stage)
            # Every attempt keeps its own log: the warnings are logged at every frame.
            renderer = StageRenderer(stage, warn_once=False)
            self._entries[path] = (key, renderer)
            while len(self._entries) > self.capacity:
                self._entries.popitem(last=False)
        self._entries.move_to_end(path)
        t1 = time.perf_counter()
        allows = confinement.allows if confinement is not None else None
        with textures.confined_to(allows):
            frame = renderer.prepare(settings=settings, origin_time=origin_time)
        return Prepared(renderer, frame, opened,
                        {"open": t1 - t0 if opened else 0.0, "read": frame.seconds["read"],
                         "bvh": frame.seconds["build"]})
