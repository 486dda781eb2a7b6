"""What a job asks for, checked: the frame list, the render settings, the scene it names and
where each frame's EXR goes. Every check raises `InvalidRequest` naming the request field, so
the HTTP layer answers 422 with that name and the CLI prints it as one line."""
from __future__ import annotations

import dataclasses
import os
import re
import string
from pathlib import Path, PurePosixPath

from warpshade.errors import SettingsError
from warpshade.settings import MAX_SIDE, MAX_SPP, RenderSettings

from .errors import InvalidRequest
from .settings import ServiceSettings

# Uploaded scenes are named by the sha256 of their bytes.
SCENE_ID = re.compile(r"[0-9a-f]{64}")
# USD formats a job may name, and how each file starts (usdz is a zip archive).
SCENE_FORMATS = {"usda": (b"#usda",), "usdc": (b"PXR-USDC",), "usdz": (b"PK\x03\x04",),
                 "usd": (b"#usda", b"PXR-USDC")}
DEFAULT_OUTPUT = "{job}/{name}.{frame:04d}.exr"
OUTPUT_FIELDS = {"job", "name", "frame"}
NAME_CHARACTERS = re.compile(r"[^A-Za-z0-9._-]+")
MAX_NAME = 100


@dataclasses.dataclass(frozen=True)
class JobSpec:
    """A checked job request. `scene_path` is the absolute file the workers open; `render`
    holds what every frame shares (the frame sets only the USD time)."""

    scene: str                 # as given: an uploaded scene id or a path under the scene root
    scene_path: str
    name: str
    frames: tuple[int, ...]
    render: dict               # RenderSettings fields: resolution, camera, spp, shadows, seed,
                               # light_units, light_samples
    priority: int
    output: str                # template relative to DIR/outputs
    paused: bool = False       # submitted on hold: no frame runs until the job is resumed

    def output_path(self, job_id: int, frame: int) -> str:
        """The frame's output, relative to DIR/outputs (POSIX separators)."""
        return self.output.format(job=job_id, name=self.name, frame=frame)


def render_settings(render: dict, frame: int, threads: int = 1) -> RenderSettings:
    """The warpshade settings of one frame of a job (the frame is the USD time code)."""
    resolution = render.get("resolution")
    return RenderSettings(resolution=tuple(resolution) if resolution else None,
                          camera=render.get("camera"), time=float(frame),
                          spp=render.get("spp", 1), shadows=render.get("shadows", False),
                          seed=render.get("seed", 0), threads=threads,
                          light_units=render.get("light_units"),
                          light_samples=render.get("light_samples"))


def parse_frames(text: str, limit: int) -> tuple[int, ...]:
    """``"1-48"``, ``"7"``, ``"1-9x2"`` (every 2nd), ``"1,5,10-12"`` → sorted whole frames."""
    if not isinstance(text, str) or not text.strip():
        raise InvalidRequest("frames", f"{text!r} is not a frame list such as \"1-48\"")
    frames: set[int] = set()
    for part in text.split(","):
        match = re.fullmatch(r"\s*(\d{1,9})\s*(?:-\s*(\d{1,9})\s*(?:x\s*(\d{1,9})\s*)?)?", part)
        if not match:
            raise InvalidRequest("frames", f"{part.strip()!r} is not N, A-B or A-BxSTEP "
                                           "(whole frames from 0)")
        first = int(match[1])
        last = int(match[2]) if match[2] else first
        step = int(match[3]) if match[3] else 1
        if last < first or step < 1:
            raise InvalidRequest("frames", f"{part.strip()!r} is an empty range")
        if (last - first) // step + 1 + len(frames) > limit:
            raise InvalidRequest("frames", f"{text!r} is more than {limit} frames")
        frames.update(range(first, last + 1, step))
    return tuple(sorted(frames))


def check_render(resolution, spp: int, camera: str | None, shadows: bool, seed: int,
                 settings: ServiceSettings, light_units: str | None = None,
                 light_samples: int | None = None) -> dict:
    """The shared render settings of a job, within the service's limits."""
    # The limit travels with the job: a frame whose resolution comes from the stage is
    # checked against it by the worker, once the stage is read.
    render = {"spp": spp, "shadows": bool(shadows), "seed": seed,
              "max_samples": settings.max_samples_per_frame}
    if resolution is not None:
        if len(resolution) != 2:
            raise InvalidRequest("resolution", f"{resolution!r} is not [width, height]")
        width, height = resolution
        if not (1 <= width <= MAX_SIDE and 1 <= height <= MAX_SIDE):
            raise InvalidRequest("resolution", f"{width}x{height} is outside 1..{MAX_SIDE} "
                                               "pixels a side")
        if width * height * spp > settings.max_samples_per_frame:
            raise InvalidRequest("resolution", f"{width}x{height} at {spp} spp is "
                                               f"{width * height * spp} samples a frame, more "
                                               f"than this service's limit of "
                                               f"{settings.max_samples_per_frame}")
        render["resolution"] = [width, height]
    if not 1 <= spp <= MAX_SPP:
        raise InvalidRequest("spp", f"{spp} is not from 1 to {MAX_SPP}")
    if camera is not None:
        render["camera"] = camera
    if light_units is not None:  # else the stage's render settings, else classic
        render["light_units"] = light_units
    if light_samples is not None:
        render["light_samples"] = light_samples
    try:  # the renderer's own checks (camera path form, seed range), at submission time
        render_settings(render, 0)
    except SettingsError as error:
        field, _, message = str(error).partition(": ")
        raise InvalidRequest(field, message) from None
    return render


def check_samples(resolution, spp: int, limit: int | None) -> None:
    """A frame's width · height · spp within the job's limit (SettingsError otherwise)."""
    width, height = resolution
    if limit is not None and width * height * spp > limit:
        raise SettingsError(f"resolution: {width}x{height} (from the stage) at {spp} spp is "
                            f"{width * height * spp} samples a frame, more than this "
                            f"service's limit of {limit}")


def check_output_template(template: str) -> str:
    """A template for frame paths relative to DIR/outputs that cannot leave it."""
    if not isinstance(template, str) or not template:
        raise InvalidRequest("output", "is empty")
    try:
        fields = {name for _, name, _, _ in string.Formatter().parse(template) if name is not None}
    except ValueError as error:
        raise InvalidRequest("output", f"{template!r} is not a valid template ({error}); "
                                       "fields: {job}, {name}, {frame}") from None
    # Only the bare names: "{name.__class__}" or "{frame[0]}" would reach into objects.
    unknown = fields - OUTPUT_FIELDS
    if unknown:
        raise InvalidRequest("output", f"unknown field {{{sorted(unknown)[0]}}}; allowed: "
                                       "{job}, {name}, {frame}")
    try:
        sample = template.format(job=1, name="scene", frame=1)
    except (ValueError, TypeError) as error:
        raise InvalidRequest("output", f"{template!r} is not a valid template ({error})") from None
    if "frame" not in fields:
        raise InvalidRequest("output", "must contain {frame}, else every frame writes one file")
    path = PurePosixPath(sample)
    if "\\" in template or path.is_absolute() or ".." in path.parts or "." in path.parts:
        raise InvalidRequest("output", f"{template!r} must stay inside the output root "
                                       "(a relative path without '.', '..' or '\\')")
    if not sample.lower().endswith(".exr"):
        raise InvalidRequest("output", f"{template!r} must end in .exr")
    return template


def job_name(name: str | None, scene_path: str) -> str:
    """A file-name-safe job name: the one given, else the scene file's stem."""
    raw = name if name is not None else Path(scene_path).stem
    clean = NAME_CHARACTERS.sub("_", raw).strip("._")[:MAX_NAME]
    if not clean:
        raise InvalidRequest("name", f"{raw!r} has no usable characters (A-Z a-z 0-9 . _ -)")
    return clean


def resolve_scene(ref: str, settings: ServiceSettings, uploaded) -> str:
    """The absolute file a job's `scene` names: an uploaded scene id (`uploaded(id)` returns
    its path or None) or a relative path under the scene root."""
    if not isinstance(ref, str) or not ref:
        raise InvalidRequest("scene", "is empty")
    if SCENE_ID.fullmatch(ref):
        path = uploaded(ref)
        if path is None:
            raise InvalidRequest("scene", f"no uploaded scene {ref}")
        return path
    if "\x00" in ref or ".." in PurePosixPath(ref.replace("\\", "/")).parts:
        raise InvalidRequest("scene", f"{ref!r} may not contain '..'")
    if settings.scene_root is None:
        raise InvalidRequest("scene", f"{ref!r} is neither an uploaded scene id nor allowed as "
                                      "a path: this server has no --scene-root")
    root = settings.scene_root
    candidate = Path(ref)
    if not candidate.is_absolute():
        candidate = root / candidate
    real = Path(os.path.realpath(candidate))  # symlinks out of the root do not count as in
    if real != root and root not in real.parents:
        raise InvalidRequest("scene", f"{ref!r} is outside the scene root {root}")
    if not real.is_file():
        raise InvalidRequest("scene", f"{ref!r} is not a file under the scene root {root}")
    if real.suffix.lower().lstrip(".") not in SCENE_FORMATS:
        raise InvalidRequest("scene", f"{ref!r} is not a USD file (.usd, .usda, .usdc, .usdz)")
    return str(real)


def make_spec(settings: ServiceSettings, *, scene: str, frames: str = "1", resolution=None,
              spp: int = 1, camera: str | None = None, shadows: bool = False, priority: int = 0,
              seed: int = 0, name: str | None = None, output: str = DEFAULT_OUTPUT,
              light_units: str | None = None, light_samples: int | None = None,
              paused: bool = False, uploaded=lambda scene_id: None) -> JobSpec:
    """Check a job request. `uploaded(id)` returns (path, file name) of an uploaded scene,
    or None. Raises InvalidRequest naming the first field at fault."""
    found = {}

    def uploaded_path(scene_id):
        found["scene"] = uploaded(scene_id)
        return found["scene"][0] if found["scene"] else None

    scene_path = resolve_scene(scene, settings, uploaded_path)
    stem_of = found["scene"][1] if found.get("scene") else scene_path
    frame_list = parse_frames(frames, settings.max_frames)
    render = check_render(resolution, spp, camera, shadows, seed, settings, light_units,
                          light_samples)
    # Every frame is rendered camera-relative to the camera at the job's first frame, as
    # `warpshade render --frames` does (see scene_cache.py).
    render["origin_time"] = frame_list[0]
    return JobSpec(scene=scene, scene_path=scene_path, name=job_name(name, stem_of),
                   frames=frame_list, render=render, priority=priority,
                   output=check_output_template(output), paused=paused)
