"""What a job asks for, checked: the frame list, the render settings, the scene it names and
where each frame's EXR goes. Every check raises `InvalidRequest` naming the request field, so
the HTTP layer answers 422 with that name and the CLI prints it as one line.

The render settings are a `RenderSettings`, built and checked by the settings table
(warpshade/settings.py) exactly as `warpshade render` builds them; the frames are a FRAMESPEC
read by warpshade/frames.py (`101:109x2`, `1-9`, `1,5,10`), whole frames from 0. A job's
output template takes the frame as `####` or `$F4`, as `warpshade render -o` does, or as the
format field `{frame}` (`{frame:04d}`: zero-padded, at most `MAX_FRAME_PAD` digits), with
`{job}` and `{name}`; no other fields, conversions or format specs. Each frame's path is
normalised (`a//./b` is `a/b`), so two templates that name one file collide; names starting
with "." are the workers' temporary files and refused, and so are names ending in "." or " "
and text not in Unicode NFC (spellings that some file systems take as another name). Paths
are then compared byte for byte: `Shots/` and `shots/` are two folders (the output volume is
case-sensitive).

The scene's assets and size are checked by service/assets.py; the work a job asks for (pixels
a frame, rays a frame and a job) is bounded by the service's limits, each refused with a 422
naming the limit (a frame with AOVs counts its pixels `AOV_PIXEL_WEIGHT` times: they hold
that much more memory), and the limits travel with the job (`render["limits"]`) for the workers."""
from __future__ import annotations

import dataclasses
import os
import re
import string
import unicodedata
from pathlib import Path, PurePosixPath

from pxr import Usd

from warpshade.errors import SceneError, SettingsError
from warpshade.frames import frame_path, has_frame_token, parse_framespec
from warpshade.usd import camera as cameras
from warpshade.settings import (DEFAULT_LIGHT_SAMPLES, DEFAULT_MAX_RAYS, JOB_SETTINGS,
                                RenderSettings)

from .assets import Confinement
from .errors import InvalidRequest
from .settings import ServiceSettings

# Uploaded scenes are named by the sha256 of their bytes.
SCENE_ID = re.compile(r"[0-9a-f]{64}")
# USD formats a job may name, and how each file starts (usdz is a zip archive).
SCENE_FORMATS = {"usda": (b"#usda",), "usdc": (b"PXR-USDC",), "usdz": (b"PK\x03\x04",),
                 "usd": (b"#usda", b"PXR-USDC")}
DEFAULT_OUTPUT = "{job}/{name}.{frame:04d}.exr"
OUTPUT_FIELDS = {"job", "name", "frame"}
# `{frame}`'s only format spec: zero padding to 1..MAX_FRAME_PAD digits (`{frame:04d}`).
MAX_FRAME_PAD = 9
FRAME_SPEC = re.compile(r"(?:0[1-9]d?|d)?")
# A frame's output path, relative to DIR/outputs: UTF-8 bytes in all and in one component.
MAX_OUTPUT_PATH = 1024
MAX_OUTPUT_COMPONENT = 255
# Job ids at submit are not known yet: the length check fills in one this long.
JOB_ID_SAMPLE = 10 ** 12
# A frame with AOVs holds every AOV buffer and its EXR channels besides the colour: its peak
# memory a pixel, measured at 3072x3072 (warpshade render, cornell_box), is 113 to 123 bytes
# against 33 for the colour alone. The pixel limit counts each of its pixels this many times.
AOV_PIXEL_WEIGHT = 4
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
    limits: dict = dataclasses.field(default_factory=dict)  # what the workers enforce again

    @property
    def render(self) -> dict:
        """What the store keeps of the settings (JSON; GET /v1/jobs/ID shows it as `render`):
        the settings a job carries, the sample limit, for a resolution the worker reads from
        the stage, and the origin time: every frame is rendered camera-relative to the camera
        at the job's first frame, as `warpshade render --frames` does (see scene_cache.py)."""
        limit = {} if self.max_samples is None else {"max_samples": self.max_samples}
        limits = {"limits": self.limits} if self.limits else {}
        return {**self.settings.job_values(), **limit, **limits, "origin_time": self.frames[0]}

    def output_path(self, job_id: int, frame: int) -> str:
        """The frame's output, relative to DIR/outputs (POSIX separators)."""
        return _fill(self.output, job_id, self.name, frame)


def _fill(template: str, job_id: int, name: str, frame: int) -> str:
    """An output template's fields, then its frame tokens (#### / $F4), filled in, as a
    normal POSIX path (no empty or "." components)."""
    filled = frame_path(template.format(job=job_id, name=name, frame=frame), frame)
    return PurePosixPath(filled).as_posix()


def render_settings(render: dict, frame: int, threads: int = 1) -> RenderSettings:
    """The warpshade settings of one frame of a job, from the job's stored `render` (the frame
    is the USD time code), with the job's ray limit a frame as the render's ray budget."""
    rays = render.get("limits", {}).get("rays_per_frame", DEFAULT_MAX_RAYS)
    return RenderSettings.from_job_values(render, time=float(frame), threads=threads,
                                          max_rays=rays)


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
            check_pixels(settings.resolution, service.max_pixels_per_frame, where="",
                         aovs=settings.aovs)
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


def check_pixels(resolution, limit: int | None, where: str = " (from the stage)",
                 aovs=()) -> None:
    """A frame's width · height within the service's `limit` (SettingsError naming the
    resolution otherwise); with `aovs`, each pixel counts as `AOV_PIXEL_WEIGHT`."""
    width, height = resolution
    weight = AOV_PIXEL_WEIGHT if aovs else 1
    if limit is not None and width * height * weight > limit:
        counted = (f", counted {weight} times with AOVs ({', '.join(aovs)})"
                   if weight > 1 else "")
        raise SettingsError(f"{width}x{height}{where} is {width * height} pixels{counted}, "
                            f"more than this service's limit of {limit} "
                            "(max_pixels_per_frame)", field="resolution")


def check_frame(resolution, spp: int, render: dict) -> None:
    """A worker's check of a frame whose resolution came from the stage: the job's sample and
    pixel limits (SettingsError naming the resolution)."""
    check_samples(resolution, spp, render.get("max_samples"))
    check_pixels(resolution, render.get("limits", {}).get("pixels_per_frame"),
                 aovs=tuple(render.get("aovs", ())))


def check_work(settings: RenderSettings, stage, lights: int, frames: int,
               service: ServiceSettings) -> None:
    """The rays a job asks for at most, W·H·spp·(1 + shadow rays per camera ray) a frame
    (every light shadowed, `light_samples` each in physical units), within the service's
    limits a frame and a job; the pixels of a resolution the stage gives, too. Raises
    InvalidRequest naming the limit. A stage whose render settings do not read is left to the
    worker (its frame fails saying why)."""
    try:
        time = Usd.TimeCode(stage.GetStartTimeCode()) if stage.HasAuthoredTimeCodeRange() \
            else Usd.TimeCode.EarliestTime()
        found = cameras.find_render_settings(stage)
        resolution = settings.resolution
        if resolution is None:
            resolution = cameras.settings_resolution(found, time) or cameras.DEFAULT_RESOLUTION
            check_samples(resolution, settings.spp, service.max_samples_per_frame)
            check_pixels(resolution, service.max_pixels_per_frame, aovs=settings.aovs)
        units = settings.light_units or cameras.settings_light_units(found, time) or "classic"
        samples = (settings.light_samples or cameras.settings_light_samples(found, time)
                   or DEFAULT_LIGHT_SAMPLES) if units == "physical" else 1
    except SceneError:
        return
    except SettingsError as error:
        raise InvalidRequest(error.field or "resolution", error.reason) from None
    width, height = resolution
    shadow_rays = max(lights, 1) * samples  # a stage without lights gets a headlight
    per_frame = width * height * settings.spp * (1 + shadow_rays)
    for limit, name, rays, what in (
            (service.max_rays_per_frame, "max_rays_per_frame", per_frame, "a frame"),
            (service.max_rays_per_job, "max_rays_per_job", per_frame * frames,
             f"{frames} frames")):
        if rays > limit:
            raise InvalidRequest(
                "frames" if what != "a frame" else "spp",
                f"{width}x{height} at {settings.spp} spp with up to {shadow_rays} shadow rays "
                f"per camera ray is up to {rays:.3g} rays for {what}, more than this "
                f"service's limit of {limit:.3g} ({name})")


def check_output_template(template: str, name: str = "scene", frames=(1,)) -> str:
    """A template for frame paths relative to DIR/outputs that cannot leave it."""
    if not isinstance(template, str) or not template:
        raise InvalidRequest("output", "is empty")
    if any(ord(c) < 32 or ord(c) == 127 for c in template):
        raise InvalidRequest("output", f"{template!r} holds a control character")
    try:
        parsed = list(string.Formatter().parse(template))
    except ValueError as error:
        raise InvalidRequest("output", f"{template!r} is not a valid template ({error}); "
                                       "fields: {job}, {name}, {frame}") from None
    fields = set()
    for _, field, spec, conversion in parsed:
        if field is None:
            continue
        # Only the bare names: "{name.__class__}" or "{frame[0]}" would reach into objects,
        # "{job:{frame}}" would take a width from the frame number.
        if field not in OUTPUT_FIELDS:
            raise InvalidRequest("output", f"unknown field {{{field}}}; allowed: "
                                           "{job}, {name}, {frame}")
        if conversion is not None or (spec and field != "frame") or \
                (field == "frame" and not FRAME_SPEC.fullmatch(spec)):
            raise InvalidRequest("output", f"{{{field}{'!' + conversion if conversion else ''}"
                                           f"{':' + spec if spec else ''}}} is not allowed: "
                                           "{job} and {name} take no format, {frame} only a "
                                           f"zero padding of 1 to {MAX_FRAME_PAD} digits "
                                           "({frame:04d})")
        fields.add(field)
    if any(len(m) > MAX_FRAME_PAD for m in re.findall(r"#+", template)) or any(
            int(d) > MAX_FRAME_PAD for d in re.findall(r"\$F(\d+)", template)):
        raise InvalidRequest("output", f"{template!r}: a frame token pads to at most "
                                       f"{MAX_FRAME_PAD} digits")
    if "frame" not in fields and not has_frame_token(template):
        raise InvalidRequest("output", "must contain {frame}, #### or $F4, else every frame "
                                       "writes one file")
    sample = _fill(template, JOB_ID_SAMPLE, name, max(frames))
    path = PurePosixPath(template.replace("{", "").replace("}", ""))
    if "\\" in template or path.is_absolute() or ".." in PurePosixPath(sample).parts \
            or ".." in template.split("/"):
        raise InvalidRequest("output", f"{template!r} must stay inside the output root "
                                       "(a relative path without '..' or '\\')")
    if any(part.startswith(".") for part in PurePosixPath(sample).parts):
        raise InvalidRequest("output", f"{template!r}: a name starting with '.' is reserved "
                                       "for the workers' temporary files")
    if any(part != part.rstrip(". ") for part in PurePosixPath(sample).parts[:-1]) or \
            PurePosixPath(sample).name != PurePosixPath(sample).name.rstrip(" "):
        raise InvalidRequest("output", f"{template!r}: a name ending in '.' or ' ' is refused "
                                       "(some file systems drop them, making it another "
                                       "job's name)")
    if unicodedata.normalize("NFC", template) != template:
        raise InvalidRequest("output", f"{template!r} is not in Unicode normal form C (NFC): "
                                       "two spellings of one name would be two files, or "
                                       "one on some file systems")
    if not sample.lower().endswith(".exr"):
        raise InvalidRequest("output", f"{template!r} must end in .exr")
    encoded = sample.encode("utf-8", "surrogatepass")
    if len(encoded) > MAX_OUTPUT_PATH or any(
            len(part.encode("utf-8", "surrogatepass")) > MAX_OUTPUT_COMPONENT
            for part in PurePosixPath(sample).parts):
        raise InvalidRequest("output", f"a frame's path is {len(encoded)} bytes; at most "
                                       f"{MAX_OUTPUT_PATH} in all and {MAX_OUTPUT_COMPONENT} "
                                       "a name")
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
    job = job_name(name, stem_of)
    template = check_output_template(output, job, frame_list)
    confinement = Confinement.of(settings)
    try:
        size, stage = confinement.check_scene(scene_path)
    except SceneError as error:
        raise InvalidRequest("scene", str(error)) from None
    if stage is not None:
        check_work(job_settings, stage, size.lights, len(frame_list), settings)
    limits = {"pixels_per_frame": settings.max_pixels_per_frame,
              "rays_per_frame": min(settings.max_rays_per_frame,
                                    settings.max_rays_per_job // len(frame_list)),
              **confinement.job_limits()}
    return JobSpec(scene=scene, scene_path=scene_path, name=job, frames=frame_list,
                   settings=job_settings, priority=priority, output=template,
                   max_samples=settings.max_samples_per_frame, paused=paused, limits=limits)
