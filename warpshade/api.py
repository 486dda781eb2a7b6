"""The Python API for pipelines: render an open `Usd.Stage` (or a file) to NumPy and/or EXR.

One frame pipeline for every front end: `warpshade render`, `render_stage` and the service's
workers all go through `StageRenderer`: `prepare` (read the stage at the frame's time, check the
frame against the limits, bring the BVH up to date), `trace` (the pixels), then
`RenderResult.write_exr` (the EXR, its header from `film.exr_attributes`).

Importing this module loads neither USD nor Warp nor NumPy (`warpshade`'s names load it): the
film, the reader and the renderer load when a frame is read or written.
"""
from __future__ import annotations

import collections
import dataclasses
import importlib
import os
import time as time_module
from typing import TYPE_CHECKING

from . import usd
from .errors import WarpshadeError
from .settings import RenderSettings, check_ray_budget, check_resolution

if TYPE_CHECKING:
    import numpy as np

    from .render import Renderer
    from .scene import Scene

# Origins a renderer remembers for `origin_time` (one per sequence it serves: a worker's jobs of
# one scene); one forgotten is read again, the same.
ORIGINS_KEPT = 64


@dataclasses.dataclass
class RenderResult:
    image: np.ndarray          # float32 (H, W, 4) RGBA, row 0 at the top
    scene: Scene
    seconds: dict[str, float]  # "read", "build", "trace", "write"
    aovs: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # settings.aovs
    stage: object = None       # the pxr Usd.Stage it was rendered from
    settings: RenderSettings | None = None  # the frame's, its time included
    rays: int = 0              # camera and shadow rays at most, as the ray budget counts them
    samples: np.ndarray | None = None  # int32 (H, W): each pixel's samples (spp unless adaptive)

    @property
    def warnings(self) -> list[str]:
        return self.scene.notes

    def write_exr(self, path: str, attributes: dict | None = None) -> None:
        """Write the frame as `warpshade render` does, atomically (`film.write_exr`): float32
        R, G, B, A, the AOVs (float16 where the settings ask), the header of
        `film.exr_attributes` and any further `attributes`."""
        from . import film

        header = {**film.exr_attributes(self.stage, self.scene, self.settings),
                  **(attributes or {})}
        film.write_exr(path, self.image, header,
                       film.aov_channels(self.aovs, set(self.settings.half_aovs)))


@dataclasses.dataclass(frozen=True)
class PreparedFrame:
    """A frame read and checked, its BVH up to date: what `StageRenderer.trace` renders."""

    scene: Scene
    settings: RenderSettings
    rays: int                  # as `RenderResult.rays`
    geometry: str              # what the BVH needed: built, kept, refit or rebuilt
    seconds: dict[str, float]  # "read", "build"


def check_output_path(path: str | None, extension: str, flag: str) -> None:
    """Fail before rendering when an output cannot be written."""
    if path is None:
        return
    if not path.lower().endswith(extension):
        raise WarpshadeError(f"{flag}: {path!r} must end in {extension}")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise WarpshadeError(f"{flag}: folder {folder} does not exist")
    if os.path.isdir(path):
        raise WarpshadeError(f"{flag}: {path} is a folder")


def render_stage(stage, settings: RenderSettings | None = None, *, exr_path: str | None = None,
                 preview_path: str | None = None, progress=None, cancel=None,
                 header_times: bool = False) -> RenderResult:
    """Render `stage` (a `pxr.Usd.Stage`, already open) with `settings`, at `settings.time`.

    Returns the image as float32 (H, W, 4) RGBA (row 0 at the top, A = 1 where a camera ray hit
    geometry) and writes it to `exr_path` (float32 R, G, B, A) and a tone-mapped PNG to
    `preview_path` when given; `header_times` adds the render seconds to its header. Raises
    SceneError / SettingsError / WarpshadeError with a message naming the file, prim or
    setting at fault; RenderCanceled when `cancel` is set."""
    return StageRenderer(stage, settings).render(exr_path=exr_path, preview_path=preview_path,
                                                 progress=progress, cancel=cancel,
                                                 header_times=header_times)


class StageRenderer:
    """Renders frames of one open stage. Between frames the BVH is kept when the geometry does
    not change, refitted when only points move, rebuilt when the topology changes; lights,
    materials, the camera and visibility are re-read at every frame.

    Camera-relative space: every frame of a sequence uses one origin, so that a moving camera
    does not move the geometry (the BVH is kept) and a frame's bytes do not depend on which
    frames came before it. By default that is the camera position at the first frame this
    renderer reads; `origin_time` names the frame instead (a service worker that may start in
    the middle of a job passes the job's first frame, and writes what `warpshade render
    --frames` writes).

    Each warning is logged once for all frames (`warn_once`), or at every frame."""

    def __init__(self, stage, settings: RenderSettings | None = None, *, warn_once: bool = True):
        self.stage = stage
        self.settings = settings or RenderSettings()
        self.warn_once = warn_once
        self._renderer: Renderer | None = None
        self._origin = None            # the first frame's origin
        # The settings at an origin_time → that frame's origin, most recently used last.
        self._origins: collections.OrderedDict = collections.OrderedDict()
        self._warned: set[str] = set()
        self._frame: PreparedFrame | None = None  # the frame the BVH is up to date for
        self.last_update = None  # "built", "kept", "refit" or "rebuilt"

    def render(self, time: float | None = None, *, settings: RenderSettings | None = None,
               origin_time: float | None = None, exr_path: str | None = None,
               preview_path: str | None = None, progress=None, cancel=None,
               header_times: bool = False) -> RenderResult:
        """Render at `time` (default: the settings' time) with `settings` (default: this
        renderer's); see `render_stage`, and the class for `origin_time`. With
        `header_times`, the EXR header also carries the frame's seconds (read, BVH, trace and
        their sum): the file then differs between runs of the same command."""
        check_output_path(exr_path, ".exr", "output")
        check_output_path(preview_path, ".png", "--preview")
        result = self.trace(self.prepare(time, settings=settings, origin_time=origin_time),
                            progress=progress, cancel=cancel)
        t0 = time_module.perf_counter()
        if exr_path:
            sec = result.seconds
            result.write_exr(exr_path, {
                "warpshade:readSeconds": f"{sec['read']:.3f}",
                "warpshade:bvhSeconds": f"{sec['build']:.3f}",
                "warpshade:traceSeconds": f"{sec['trace']:.3f}",
                "warpshade:renderSeconds": f"{sec['read'] + sec['build'] + sec['trace']:.3f}",
            } if header_times else None)
        if preview_path:
            from .film import write_png

            write_png(preview_path, result.image)
        result.seconds["write"] = time_module.perf_counter() - t0
        return result

    def prepare(self, time: float | None = None, *, settings: RenderSettings | None = None,
                origin_time: float | None = None) -> PreparedFrame:
        """Read the frame at `time` (default: the settings' time), check its resolution and
        ray budget, and bring the BVH up to date for it. Raises SceneError / SettingsError
        naming what is wrong."""
        settings = settings or self.settings
        if time is not None:
            settings = settings.replace(time=time)
        t0 = time_module.perf_counter()
        if origin_time is None:
            origin = self._origin
        else:
            key = settings.replace(time=origin_time)
            origin = self._origins.get(key)
            if origin is None and settings.time != origin_time:
                # The first frame read is not the sequence's first: read that one once for its
                # camera position.
                origin = self._origins[key] = usd.load_scene(self.stage, key,
                                                             log_warnings=False).origin
        scene = usd.load_scene(self.stage, settings, origin=origin, log_warnings=False)
        if origin_time is not None:
            self._origins.setdefault(key, scene.origin)
            self._origins.move_to_end(key)
            while len(self._origins) > ORIGINS_KEPT:
                self._origins.popitem(last=False)
        for line in scene.notes:  # each warning once per sequence, or at every frame
            if line not in self._warned:
                if self.warn_once:
                    self._warned.add(line)
                usd.diagnostics.log.warning(line)
        check_resolution(scene.resolution, settings.spp)
        rays = check_ray_budget(scene.resolution, settings.spp, scene.lights.shadow_rays,
                                settings.max_rays)
        t1 = time_module.perf_counter()
        self._frame = None
        if self._renderer is None:
            from .render import Renderer

            self._renderer = Renderer(scene)
            self._origin = scene.origin
            self.last_update = "built"
        else:
            self.last_update = self._renderer.update(scene)
        t2 = time_module.perf_counter()
        self._frame = PreparedFrame(scene, settings, rays, self.last_update,
                                    {"read": t1 - t0, "build": t2 - t1})
        return self._frame

    def trace(self, frame: PreparedFrame, *, progress=None, cancel=None) -> RenderResult:
        """Render the frame `prepare` returned last (RuntimeError for any other): its image and
        AOVs, with what `RenderResult.write_exr` needs. Raises RenderCanceled when `cancel` is
        set."""
        if frame is not self._frame:
            raise RuntimeError("StageRenderer.trace: the frame is not the one prepared last")
        settings = frame.settings
        t0 = time_module.perf_counter()
        image = self._renderer.render(settings, progress=progress, cancel=cancel)
        aovs = {name: self._renderer.aovs[name] for name in settings.aovs}
        seconds = {**frame.seconds, "trace": time_module.perf_counter() - t0}
        return RenderResult(image=image, scene=frame.scene, seconds=seconds, aovs=aovs,
                            stage=self.stage, settings=settings, rays=frame.rays,
                            samples=self._renderer.samples)


def render_file(path: str, settings: RenderSettings | None = None, **outputs) -> RenderResult:
    """Open the USD file at `path` and render it (see `render_stage`)."""
    return render_stage(usd.open_stage(path), settings, **outputs)


# Re-exported (callers import them from here), loaded on first use: they load Warp and NumPy.
_REEXPORTED = {"camera_matrices": "camera", "exr_attributes": "film"}


def __getattr__(name: str):
    if name in _REEXPORTED:
        return getattr(importlib.import_module(f".{_REEXPORTED[name]}", __package__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
