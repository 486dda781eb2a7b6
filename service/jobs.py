"""What a job asks for, checked: the frame list, the render settings, the scene it names and
where each frame's EXR goes. Every check raises `InvalidRequest` naming the request field, so
the HTTP layer answers 422 with that name and the CLI prints it as one line.

The render settings are a `RenderSettings`, built and checked by the settings table
(warpshade/settings.py) exactly as `warpshade render` builds them; the frames are a FRAMESPEC
read by warpshade/frames.py (`101:109x2`, `1-9`, `1,5,10`), whole frames from 0. A job's
output template takes the frame as `####` or `$F4`, as `warpshade render -o` does, or as the
format field `{frame}`, with `{job}` and `{name}`."""
from __future__ import annotations

import dataclasses
import os
import re
import string
from pathlib import Path, PurePosixPath

from warpshade.errors import SettingsError
from warpshade.frames import frame_path, has_frame_token, parse_framespec
from warpshade.settings import JOB_SETTINGS, RenderSettings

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
    """A checked job request. `scene_path` is the absolute file the workers open; `settings`
    is what every frame shares (the frame sets only the USD time)."""

    scene: str                 # as given: an uploaded scene id or a path under the scene root
    scene_path: str
    name: str
    frames: tuple[int, ...]
    priority: int
    output: str                # template relative to DIR/outputs
    settings: RenderSettings = dataclasses.field(default_factory=RenderSettings)
    max_samples: int | None = None  # the service's width · height · spp limit at submission
    paused: bool = False       # submitted on hold: no frame runs until the job is resumed

    @property
    def render(self) -> dict:
        """What the store keeps of the settings (JSON; GET /v1/jobs/ID shows it as `render`):
        the settings a job carries, the sample limit, for a resolution the worker reads from
        the stage, and the origin time: every frame is rendered camera-relative to the camera
        at the job's first frame, as `warpshade render --frames` does (see scene_cache.py)."""
        limit = {} if self.max_samples is None else {"max_samples": self.max_samples}
        return {**self.settings.job_values(), **limit, "origin_time": self.frames[0]}

    def output_path(self, job_id: int, frame: int) -> str:
        """The frame's output, relative to DIR/outputs (POSIX separators)."""
        return _fill(self.output, job_id, self.name, frame)


def _fill(template: str, job_id: int, name: str, frame: int) -> str:
    """An output template's fields, then its frame tokens (#### / $F4), filled in."""
    return frame_path(template.format(job=job_id, name=name, frame=frame), frame)


def render_settings(render: dict, frame: int, threads: int = 1) -> RenderSettings:
    """The warpshade settings of one frame of a job, from the job's stored `render` (the frame
    is the USD time code)."""
    return RenderSettings.from_job_values(render, time=float(frame), threads=threads)


def parse_frames(text: str, limit: int) -> tuple[int, ...]:
    """A FRAMESPEC of whole frames (``"1:48"``, ``"1-48"``, ``"1:9x2"``, ``"1,5,10:12"``), at
    most `limit` of them → sorted frames."""
    try:
        times = parse_framespec(text, whole=True, limit=limit)
    except SettingsError as error:
        raise InvalidRequest(error.field, error.reason) from None
    return tuple(sorted(int(t) for t in times))


def check_render(values: dict, service: ServiceSettings) -> RenderSettings:
    """The settings every frame of a job shares (`values` by RenderSettings field name), within
    the service's limits."""
    unknown = sorted(set(values) - set(JOB_SETTINGS))
    if unknown:
        raise InvalidRequest(unknown[0], "unknown field")
    try:
        settings = RenderSettings(**values)
        if settings.resolution is not None:
            check_samples(settings.resolution, settings.spp, service.max_samples_per_frame,
                          where="")
    except SettingsError as error:
        raise InvalidRequest(error.field or "render", error.reason) from None
    return settings


def check_samples(resolution, spp: int, limit: int | None,
                  where: str = " (from the stage)") -> None:
    """A frame's width · height · spp within the service's `limit` (SettingsError naming the
    resolution otherwise; `where` says where the resolution came from)."""
    width, height = resolution
    if limit is not None and width * height * spp > limit:
        raise SettingsError(f"{width}x{height}{where} at {spp} spp is {width * height * spp} "
                            f"samples a frame, more than this service's limit of {limit}",
                            field="resolution")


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
        sample = _fill(template, 1, "scene", 1)
    except (ValueError, TypeError) as error:
        raise InvalidRequest("output", f"{template!r} is not a valid template ({error})") from None
    if "frame" not in fields and not has_frame_token(template):
        raise InvalidRequest("output", "must contain {frame}, #### or $F4, else every frame "
                                       "writes one file")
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


def make_spec(settings: ServiceSettings, *, scene: str, frames: str = "1", priority: int = 0,
              name: str | None = None, output: str = DEFAULT_OUTPUT, paused: bool = False,
              uploaded=lambda scene_id: None, **render) -> JobSpec:
    """Check a job request; `render` holds the RenderSettings fields a job carries
    (JOB_SETTINGS: resolution, camera, spp, ...). `uploaded(id)` returns (path, file name) of
    an uploaded scene, or None. Raises InvalidRequest naming the first field at fault."""
    found = {}

    def uploaded_path(scene_id):
        found["scene"] = uploaded(scene_id)
        return found["scene"][0] if found["scene"] else None

    scene_path = resolve_scene(scene, settings, uploaded_path)
    stem_of = found["scene"][1] if found.get("scene") else scene_path
    frame_list = parse_frames(frames, settings.max_frames)
    job_settings = check_render(render, settings)
    return JobSpec(scene=scene, scene_path=scene_path, name=job_name(name, stem_of),
                   frames=frame_list, settings=job_settings, priority=priority,
                   output=check_output_template(output),
                   max_samples=settings.max_samples_per_frame, paused=paused)
