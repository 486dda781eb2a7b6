"""The one typed settings object for a render: every setting stated once, in one table, with
its type, default, limits, description and command-line flag.

`RenderSettings`' fields are the table (each field's metadata holds its `Setting` row;
`SETTINGS` lists them by name). From it the CLI builds the `render` and `submit` flags
(warpshade/cli.py) and the service its request model (service/routes_jobs.py) and the settings
a job stores (`RenderSettings.job_values` / `from_job_values`). Every value is checked here,
once, so a bad value fails before any USD is read, with a `SettingsError` naming the field;
only the CLI turns a field into its flag. To add a render setting: a field here (and where the
renderer reads it); `job=True` also puts it on `warpshade submit` and POST /v1/jobs.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
import os
import re
from collections.abc import Mapping

from .errors import SettingsError

# Largest image side, and largest total work, accepted before anything is allocated.
MAX_SIDE = 16384
MAX_PIXEL_SAMPLES = 1 << 32  # width · height · spp
MAX_SPP = 65536
MAX_SEED = 2**31 - 1
# Default budget of rays per frame: W·H·spp·(1 + shadowed lights). A 4K frame at 16 spp with
# eight shadowed lights is 1.2e10; the budget refuses what would run for hours on a CPU.
DEFAULT_MAX_RAYS = 20_000_000_000
# Rows per tile: bands of 16+ rows pulled by threads balance the two cores (see README).
DEFAULT_TILE_ROWS = 16
SAMPLERS = ("stratified", "random")
PURPOSES = ("default", "render", "proxy", "guide")
AOVS = ("depth", "normal", "albedo", "position", "primId", "instanceId", "semantic")
# AOVs that hold indices: always float32 (float16 holds integers exactly only up to 2048).
ID_AOVS = ("primId", "instanceId", "semantic")
# Light units (docs/contract.md): "classic" is the contract's Is with no falloff; "physical" is
# the irradiance UsdLux lights deliver ("Physical light units").
LIGHT_UNITS = ("classic", "physical")
# UsdRender.SettingsBase's aspectRatioConformPolicy tokens; the first is the schema's fallback.
CONFORM_POLICIES = ("expandAperture", "cropAperture", "adjustApertureWidth",
                    "adjustApertureHeight", "adjustPixelAspectRatio")
DEFAULT_LIGHT_UNITS = "classic"
# Samples per area light and shaded point in physical mode (an nx × ny stratified grid, as for
# spp). 16 leaves 2-6% noise per pixel (1 spp) under a light about as large as its distance
# (docs/contract.md); the error falls about as 1/N, and pixel samples average it further.
DEFAULT_LIGHT_SAMPLES = 16
MAX_LIGHT_SAMPLES = 4096

KINDS = ("int", "float", "bool", "text", "choice", "names", "resolution")


@dataclasses.dataclass(frozen=True)
class Setting:
    """One row of the settings table.

    kind: int (a whole number from `low` to `high`), float (a finite number above `low`),
        bool, text (a non-empty string), choice (one of `choices`), names (a tuple of
        `choices`, each once, at least `low` of them), resolution ((width, height), 1..MAX_SIDE a side).
    help: what it does, and what decides it when it is None ("take it from the stage").
    flag: its command-line spelling; None: not on the command line. A bool that defaults to
        True is turned off by its flag (``--no-default-light``).
    job: a render job carries it (`warpshade submit`'s flags, POST /v1/jobs' fields).
    name, default: the field's, filled in by `SETTINGS`.
    """

    kind: str
    help: str
    flag: str | None = None
    metavar: str | None = None
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()
    job: bool = False
    name: str = ""
    default: object = None


def _setting(default, kind: str, help: str, **row):
    assert kind in KINDS, kind
    return dataclasses.field(default=default, metadata={"setting": Setting(kind, help, **row)})


@dataclasses.dataclass(frozen=True)
class RenderSettings:
    """What to render and how; each field is described in its `Setting` (`SETTINGS[name]`).
    ``None`` means "take it from the stage". Raises SettingsError naming the field."""

    resolution: tuple[int, int] | None = _setting(
        None, "resolution", "image width and height in pixels (default: the stage's render "
        "settings, else 640x480)", flag="--res", metavar="WxH", job=True)
    camera: str | None = _setting(
        None, "text", "camera prim path or prim name (default: the render settings' camera, "
        "else the stage's first camera, else a camera framing the scene's bounds)",
        flag="--camera", metavar="PATH", job=True)
    time: float | None = _setting(
        None, "float", "USD time code to render (default: the stage's start time code, else "
        "its earliest time sample)", flag="--frame", metavar="TIME")
    spp: int = _setting(1, "int", "samples per pixel (1: one ray through each pixel centre)",
                        flag="--spp", metavar="N", low=1, high=MAX_SPP, job=True)
    adaptive: float | None = _setting(
        None, "float", "adaptive sampling: a first pass of 4 samples a pixel, then twice the "
        "samples, up to spp, for each pixel of n samples whose standard error (of R, G, B and "
        "alpha) is above this target times √(n/4), and its neighbours (default: every pixel "
        "takes spp samples)",
        flag="--adaptive", metavar="ERROR", low=0, job=True)
    shadows: bool = _setting(False, "bool", "every light casts shadows (otherwise only lights "
                             "with ShadowAPI enabled)", flag="--shadows", job=True)
    threads: int | None = _setting(None, "int", "worker threads for tiles (default: the "
                                   "machine's cores)", flag="--threads", metavar="N", low=1)
    seed: int = _setting(0, "int", "sampling seed, for more than one sample per pixel",
                         flag="--seed", metavar="N", low=0, high=MAX_SEED, job=True)
    sampler: str = _setting("stratified", "choice", "sample placement, for more than one "
                            "sample per pixel: stratified (jittered on an nx × ny grid) or "
                            "random (uniform in the pixel)", flag="--sampler",
                            choices=SAMPLERS)
    tile_rows: int = _setting(DEFAULT_TILE_ROWS, "int", "image rows per tile", low=1)
    max_rays: int = _setting(DEFAULT_MAX_RAYS, "int", "refuse a frame tracing more rays, "
                             "W·H·spp·(1 + shadow rays per camera ray): one shadow ray per "
                             "shadowed light, one per light sample in physical units",
                             flag="--max-rays", metavar="N", low=1)
    purposes: tuple[str, ...] | None = _setting(
        None, "names", "UsdGeom purposes to render, of default, render, proxy, guide "
        "(default: the render settings' includedPurposes, else default and render)",
        flag="--purposes", metavar="LIST", choices=PURPOSES, low=1)
    aovs: tuple[str, ...] = _setting(
        (), "names", "outputs beside the colour: depth, normal, albedo, position, primId, "
        "instanceId, semantic", flag="--aov", metavar="NAME[:half]", choices=AOVS, job=True)
    half_aovs: tuple[str, ...] = _setting(
        (), "names", "those of the AOVs written as half floats (ids stay float32)",
        choices=AOVS, job=True)
    semantic_taxonomy: str = _setting(
        "class", "text", "the UsdSemantics.LabelsAPI taxonomy the semantic AOV reads",
        flag="--semantic-taxonomy", metavar="NAME", job=True)
    default_light: bool = _setting(True, "bool", "light a stage that has no lights with a "
                                   "headlight", flag="--no-default-light")
    light_units: str | None = _setting(
        None, "choice", "classic (the contract's Is, no falloff) or physical (the irradiance "
        "UsdLux lights deliver, with soft shadows) (default: the render settings' "
        "warpshade:lightUnits, else classic)", flag="--light-units", choices=LIGHT_UNITS,
        job=True)
    light_samples: int | None = _setting(
        None, "int", "physical units: stratified samples (each with its shadow ray) per area "
        "light and shaded point (default: the render settings' warpshade:lightSamples, else "
        f"{DEFAULT_LIGHT_SAMPLES})", flag="--light-samples", metavar="N", low=1,
        high=MAX_LIGHT_SAMPLES, job=True)
    pixel_aspect: float | None = _setting(
        None, "float", "the pixels' width over their height (default: the render settings' "
        "pixelAspectRatio, a RenderProduct's own for its product, else 1)", low=0)
    conform_policy: str | None = _setting(
        None, "choice", "how the camera's apertures fit the image, as UsdRender's "
        "aspectRatioConformPolicy (default: the render settings', a RenderProduct's own for "
        "its product, else expandAperture)", choices=CONFORM_POLICIES)

    def __post_init__(self):
        for name, row in SETTINGS.items():
            value = getattr(self, name)
            if value is None and row.default is None:
                continue  # the stage decides
            checked = check(row, value)
            if checked is not value:
                object.__setattr__(self, name, checked)

    @property
    def thread_count(self) -> int:
        return self.threads or os.cpu_count() or 1

    def replace(self, **changes) -> "RenderSettings":
        return dataclasses.replace(self, **changes)

    def job_values(self) -> dict:
        """The settings a render job carries that are set (None: the stage decides), as JSON
        values: what the service stores with a job and its API shows as the job's `render`."""
        values = {}
        for name in JOB_SETTINGS:
            value = getattr(self, name)
            if value is not None:
                values[name] = list(value) if isinstance(value, tuple) else value
        return values

    @classmethod
    def from_job_values(cls, values: Mapping, **others) -> "RenderSettings":
        """The settings of `job_values` (other keys are ignored), with `others` (e.g. the
        frame's time) on top."""
        return cls(**{name: values[name] for name in JOB_SETTINGS if name in values}, **others)


SETTINGS: dict[str, Setting] = {
    f.name: dataclasses.replace(f.metadata["setting"], name=f.name, default=f.default)
    for f in dataclasses.fields(RenderSettings)}
JOB_SETTINGS = tuple(name for name, row in SETTINGS.items() if row.job)


def check(row: Setting, value, field: str | None = None):
    """`value` as setting `row` takes it (a resolution or names as a tuple), or SettingsError
    naming `field` (default: the setting's name)."""
    field = field or row.name
    low, high = row.low, row.high
    if row.kind == "int":
        if isinstance(value, bool) or not isinstance(value, int) \
                or (low is not None and value < low) or (high is not None and value > high):
            bounds = f"from {low} to {high}" if high is not None else f">= {low}"
            raise SettingsError(f"{value!r} is not a whole number {bounds}", field=field)
    elif row.kind == "float":
        if isinstance(value, bool) or not isinstance(value, numbers.Real) \
                or not math.isfinite(value) or (low is not None and value <= low):
            above = f" above {low:g}" if low is not None else ""
            raise SettingsError(f"{value!r} is not a finite number{above}", field=field)
    elif row.kind == "bool":
        if not isinstance(value, bool):
            raise SettingsError(f"{value!r} is not true or false", field=field)
    elif row.kind == "text":
        if not isinstance(value, str) or not value.strip():
            raise SettingsError(f"{value!r} is empty or not text", field=field)
    elif row.kind == "choice":
        if value not in row.choices:
            raise SettingsError(f"{value!r} is not one of {', '.join(row.choices)}",
                                field=field)
    elif row.kind == "names":
        if isinstance(value, str):
            raise SettingsError(f"{value!r} is not a list of names", field=field)
        value = tuple(value)
        unknown = [str(v) for v in value if v not in row.choices]
        if unknown or len(value) < (low or 0):
            raise SettingsError(f"{', '.join(unknown) or 'none given'}: choose from "
                                f"{', '.join(row.choices)}", field=field)
        value = tuple(dict.fromkeys(value))  # each name once, in the order given
    elif row.kind == "resolution":
        value = check_resolution(value, source=field)
    return value


def check_resolution(resolution, spp: int = 1, source: str = "resolution") -> tuple[int, int]:
    """Return ``(width, height)`` as ints, or raise SettingsError naming ``source``."""
    try:
        width, height = (int(v) for v in resolution)
        if (width, height) != tuple(resolution):
            raise ValueError
    except (TypeError, ValueError):
        raise SettingsError(f"{resolution!r} is not a pair of whole numbers",
                            field=source) from None
    if not (1 <= width <= MAX_SIDE and 1 <= height <= MAX_SIDE):
        raise SettingsError(f"{width}x{height} is outside 1..{MAX_SIDE} pixels a side",
                            field=source)
    if width * height * spp > MAX_PIXEL_SAMPLES:
        raise SettingsError(f"{width}x{height} at {spp} spp exceeds {MAX_PIXEL_SAMPLES} samples",
                            field=source)
    return width, height


def check_light_samples(value, source: str) -> int:
    """`value` as light samples (1..MAX_LIGHT_SAMPLES), or SettingsError naming `source`."""
    return check(SETTINGS["light_samples"], value, field=source)


def check_ray_budget(resolution, spp: int, shadow_rays: int, max_rays: int) -> int:
    """Rays a frame traces at most, W·H·spp·(1 + shadow_rays), `shadow_rays` being the shadow
    rays per camera ray at most (`Lights.shadow_rays`: one per shadowed light in classic mode,
    one per light sample in physical mode); raise SettingsError naming the budget when over."""
    width, height = resolution
    rays = width * height * spp * (1 + shadow_rays)
    if rays > max_rays:
        raise SettingsError(f"{width}x{height} at {spp} spp with {shadow_rays} shadow rays per "
                            f"camera ray is {rays:.3g} rays, over the budget of {max_rays:.3g} "
                            "(max_rays)")
    return rays


def parse_resolution(text: str) -> tuple[int, int]:
    """Parse ``"WxH"`` (e.g. ``1280x720``); SettingsError naming ``resolution`` otherwise."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if not match:
        raise SettingsError(f"{text!r} is not WIDTHxHEIGHT, e.g. 1280x720", field="resolution")
    return check_resolution((int(match[1]), int(match[2])))
