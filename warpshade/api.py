"""The Python API for pipelines: render an open `Usd.Stage` (or a file) to NumPy and/or EXR."""
from __future__ import annotations

import dataclasses
import os
import time as time_module

import numpy as np

from . import __version__, film, usd
from .usd.diagnostics import log
from .errors import WarpshadeError
from .render import Renderer
from .scene import Scene
from .settings import RenderSettings, check_ray_budget, check_resolution


@dataclasses.dataclass
class RenderResult:
    image: np.ndarray          # float32 (H, W, 4) RGBA, row 0 at the top
    scene: Scene
    seconds: dict[str, float]  # "read", "build", "trace", "write"
    aovs: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # settings.aovs

    @property
    def warnings(self) -> list[str]:
        return self.scene.notes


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
    materials, the camera and visibility are re-read at every frame."""

    def __init__(self, stage, settings: RenderSettings | None = None):
        self.stage = stage
        self.settings = settings or RenderSettings()
        self._renderer: Renderer | None = None
        self._origin = None
        self._warned: set[str] = set()
        self.last_update = None  # "built", "kept", "refit" or "rebuilt"

    def render(self, time: float | None = None, *, exr_path: str | None = None,
               preview_path: str | None = None, progress=None, cancel=None,
               header_times: bool = False) -> RenderResult:
        """Render at `time` (default: the settings' time); see `render_stage`. With
        `header_times`, the EXR header also carries the frame's seconds (read, BVH, trace and
        their sum): the file then differs between runs of the same command."""
        settings = self.settings if time is None else self.settings.replace(time=time)
        check_output_path(exr_path, ".exr", "output")
        check_output_path(preview_path, ".png", "--preview")
        t0 = time_module.perf_counter()
        scene = usd.load_scene(self.stage, settings, origin=self._origin, log_warnings=False)
        for line in scene.notes:  # each warning once per sequence, not once per frame
            if line not in self._warned:
                self._warned.add(line)
                log.warning(line)
        check_resolution(scene.resolution, settings.spp)
        check_ray_budget(scene.resolution, settings.spp, scene.lights.shadow_rays,
                         settings.max_rays)
        t1 = time_module.perf_counter()
        if self._renderer is None:
            self._renderer = Renderer(scene)
            self._origin = scene.origin
            self.last_update = "built"
        else:
            self.last_update = self._renderer.update(scene)
        t2 = time_module.perf_counter()
        image = self._renderer.render(settings, progress=progress, cancel=cancel)
        aovs = {name: self._renderer.aovs[name] for name in settings.aovs}
        t3 = time_module.perf_counter()
        if exr_path:
            attributes = exr_attributes(self.stage, scene, settings)
            if header_times:
                attributes.update({"warpshade:readSeconds": f"{t1 - t0:.3f}",
                                   "warpshade:bvhSeconds": f"{t2 - t1:.3f}",
                                   "warpshade:traceSeconds": f"{t3 - t2:.3f}",
                                   "warpshade:renderSeconds": f"{t3 - t0:.3f}"})
            film.write_exr(exr_path, image, attributes,
                           film.aov_channels(aovs, set(settings.half_aovs)))
        if preview_path:
            film.write_png(preview_path, image)
        t4 = time_module.perf_counter()
        return RenderResult(image=image, scene=scene, aovs=aovs,
                            seconds={"read": t1 - t0, "build": t2 - t1, "trace": t3 - t2,
                                     "write": t4 - t3})


def render_file(path: str, settings: RenderSettings | None = None, **outputs) -> RenderResult:
    """Open the USD file at `path` and render it (see `render_stage`)."""
    return render_stage(usd.open_stage(path), settings, **outputs)


def camera_matrices(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """OpenEXR's worldToCamera and worldToNDC (Imath row-vector convention, p' = p·M).

    Camera space is USD's (looking down −Z, +Y up). NDC is warpshade's pixel mapping: after the
    divide by w, x and y run from −1 to 1 across the image (y up), as in docs/contract.md."""
    cam = scene.camera
    world_from_camera = cam.world_from_camera.copy()
    world_from_camera[:3, 3] += scene.origin
    camera_from_world = np.linalg.inv(world_from_camera)
    # x_ndc = (x − cx) / (hAperture/2) on the window plane (z = −1 for perspective, the
    # camera's xy plane for orthographic), cx the horizontal aperture offset; y likewise.
    h, v = cam.horizontal_aperture, cam.vertical_aperture
    cx, cy = cam.horizontal_aperture_offset, cam.vertical_aperture_offset
    if cam.orthographic:
        projection = np.diag([20.0 / h, 20.0 / v, 0.0, 1.0])
        projection[0, 3] = -2.0 * cx / h
        projection[1, 3] = -2.0 * cy / v
        projection[2, 3] = 1.0
    else:
        projection = np.zeros((4, 4))
        projection[0, 0] = 2.0 * cam.focal_length / h
        projection[1, 1] = 2.0 * cam.focal_length / v
        projection[0, 2] = 2.0 * cx / h
        projection[1, 2] = 2.0 * cy / v
        projection[2, 3] = 1.0
        projection[3, 2] = -1.0
    # C order: OpenEXR reads the array's memory as rows.
    return (np.ascontiguousarray(camera_from_world.T, dtype=np.float32),
            np.ascontiguousarray((projection @ camera_from_world).T, dtype=np.float32))


def exr_attributes(stage, scene: Scene, settings: RenderSettings) -> dict:
    """Header attributes. Nothing that varies between runs (no timings), so the same command
    writes the same bytes."""
    world_to_camera, world_to_ndc = camera_matrices(scene)
    units = {}
    if scene.lights.physical:  # classic headers stay as they were
        units = {"warpshade:lightUnits": "physical",
                 "warpshade:lightSamples": str(scene.lights.light_samples)}
    return {
        "worldToCamera": world_to_camera,
        "worldToNDC": world_to_ndc,
        "software": f"warpshade {__version__}",
        "warpshade:stage": stage.GetRootLayer().identifier,
        "warpshade:camera": scene.camera.path,
        "warpshade:time": "earliest" if scene.time is None else f"{scene.time:g}",
        "warpshade:spp": str(settings.spp),
        "warpshade:sampler": settings.sampler,
        "warpshade:seed": str(settings.seed),
        "warpshade:shadows": "all" if settings.shadows else "ShadowAPI",
        **units,
    }
