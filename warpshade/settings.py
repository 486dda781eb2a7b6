"""The one typed settings object for a render, with defaults, descriptions and limits.

The CLI builds it from its flags, the service from a job request, pipelines by hand; every
value is checked here, so a bad value fails before any USD is read.
"""
from __future__ import annotations

import dataclasses
import math
import os
import re

from .errors import SettingsError

# Largest image side, and largest total work, accepted before anything is allocated.
MAX_SIDE = 16384
MAX_PIXEL_SAMPLES = 1 << 32  # width · height · spp
MAX_SPP = 65536
# Default budget of rays per frame: W·H·spp·(1 + shadowed lights). A 4K frame at 16 spp with
# eight shadowed lights is 1.2e10; the budget refuses what would run for hours on a CPU.
DEFAULT_MAX_RAYS = 20_000_000_000
# Rows per tile: bands of 16+ rows pulled by threads balance the two cores (see README).
DEFAULT_TILE_ROWS = 16
SAMPLERS = ("stratified", "random")
PURPOSES = ("default", "render", "proxy", "guide")
AOVS = ("depth", "normal", "albedo", "position", "primId", "instanceId")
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


@dataclasses.dataclass(frozen=True)
class RenderSettings:
    """What to render and how. ``None`` means "take it from the stage".

    resolution: (width, height) in pixels; else the stage's UsdRender.Settings, else 640×480.
    camera: a camera prim path (or a camera's prim name); else the render settings' camera,
        else the stage's first camera, else a camera framing the scene's bounds.
    time: a USD time code; else the stage's start time code, else its earliest time sample.
    spp: samples per pixel (1 = one ray through each pixel centre).
    shadows: every light casts shadows (otherwise only lights with ShadowAPI enabled).
    threads: worker threads for tiles (default: the machine's cores).
    seed: the sampling seed for spp > 1.
    sampler: "stratified" (jittered on an nx × ny grid) or "random" (uniform in the pixel),
        for spp > 1.
    tile_rows: image rows per tile.
    max_rays: refuse a frame whose rays, W·H·spp·(1 + shadowed lights), exceed this.
    purposes: the UsdGeom purposes rendered (of default, render, proxy, guide); else the
        render settings' includedPurposes, else default and render.
    aovs: outputs beside the colour: depth, normal, albedo, position, primId, instanceId.
    half_aovs: those of `aovs` written as half floats (ids stay float32).
    default_light: light a stage that has no lights with a headlight.
    light_units: "classic" (the contract's Is, no falloff) or "physical" (the irradiance a
        UsdLux light delivers); else the render settings' warpshade:lightUnits, else classic.
    light_samples: stratified samples per area light and shaded point in physical mode (each
        with its own shadow ray); else the render settings' warpshade:lightSamples, else 16.
    pixel_aspect: the pixels' width over their height; else the render settings'
        pixelAspectRatio (a RenderProduct's own, for its product), else 1.
    conform_policy: how the camera's apertures fit the image (one of CONFORM_POLICIES, as
        UsdRender's aspectRatioConformPolicy); else the render settings' (a RenderProduct's
        own, for its product), else expandAperture.
    """

    resolution: tuple[int, int] | None = None
    camera: str | None = None
    time: float | None = None
    spp: int = 1
    shadows: bool = False
    threads: int | None = None
    seed: int = 0
    sampler: str = "stratified"
    tile_rows: int = DEFAULT_TILE_ROWS
    max_rays: int = DEFAULT_MAX_RAYS
    purposes: tuple[str, ...] | None = None
    aovs: tuple[str, ...] = ()
    half_aovs: tuple[str, ...] = ()
    default_light: bool = True
    light_units: str | None = None
    light_samples: int | None = None
    pixel_aspect: float | None = None
    conform_policy: str | None = None

    def __post_init__(self):
        if self.resolution is not None:
            check_resolution(self.resolution)
        if not isinstance(self.spp, int) or not 1 <= self.spp <= MAX_SPP:
            raise SettingsError(f"spp: {self.spp!r} is not a whole number from 1 to {MAX_SPP}")
        if self.threads is not None and (not isinstance(self.threads, int) or self.threads < 1):
            raise SettingsError(f"threads: {self.threads!r} is not a whole number >= 1")
        if not isinstance(self.tile_rows, int) or self.tile_rows < 1:
            raise SettingsError(f"tile_rows: {self.tile_rows!r} is not a whole number >= 1")
        if not isinstance(self.seed, int) or not 0 <= self.seed < 2**31:
            raise SettingsError(f"seed: {self.seed!r} is not a whole number from 0 to 2^31-1")
        if not isinstance(self.max_rays, int) or self.max_rays < 1:
            raise SettingsError(f"max_rays: {self.max_rays!r} is not a whole number >= 1")
        if self.sampler not in SAMPLERS:
            raise SettingsError(f"sampler: {self.sampler!r} is not one of {', '.join(SAMPLERS)}")
        if self.light_units is not None and self.light_units not in LIGHT_UNITS:
            raise SettingsError(f"light_units: {self.light_units!r} is not one of "
                                f"{', '.join(LIGHT_UNITS)}")
        if self.light_samples is not None:
            check_light_samples(self.light_samples, "light_samples")
        if self.pixel_aspect is not None and not (
                isinstance(self.pixel_aspect, (int, float)) and math.isfinite(self.pixel_aspect)
                and self.pixel_aspect > 0):
            raise SettingsError(f"pixel_aspect: {self.pixel_aspect!r} is not a positive finite "
                                "number")
        if self.conform_policy is not None and self.conform_policy not in CONFORM_POLICIES:
            raise SettingsError(f"conform_policy: {self.conform_policy!r} is not one of "
                                f"{', '.join(CONFORM_POLICIES)}")
        if self.camera is not None and not self.camera.strip():
            raise SettingsError("camera: empty; give a camera prim path or name")
        unknown = [a for a in self.aovs if a not in AOVS]
        if unknown:
            raise SettingsError(f"aovs: {', '.join(unknown)}: choose from {', '.join(AOVS)}")
        bad = [p for p in (self.purposes or ()) if p not in PURPOSES]
        if bad or self.purposes == ():
            raise SettingsError(f"purposes: {', '.join(bad) or 'none given'}: choose from "
                                f"{', '.join(PURPOSES)}")

    @property
    def thread_count(self) -> int:
        return self.threads or os.cpu_count() or 1

    def replace(self, **changes) -> "RenderSettings":
        return dataclasses.replace(self, **changes)


def check_resolution(resolution, spp: int = 1, source: str = "resolution") -> tuple[int, int]:
    """Return ``(width, height)`` as ints, or raise SettingsError naming ``source``."""
    try:
        width, height = (int(v) for v in resolution)
        if (width, height) != tuple(resolution):
            raise ValueError
    except (TypeError, ValueError):
        raise SettingsError(f"{source}: {resolution!r} is not a pair of whole numbers") from None
    if not (1 <= width <= MAX_SIDE and 1 <= height <= MAX_SIDE):
        raise SettingsError(f"{source}: {width}x{height} is outside 1..{MAX_SIDE} pixels a side")
    if width * height * spp > MAX_PIXEL_SAMPLES:
        raise SettingsError(f"{source}: {width}x{height} at {spp} spp exceeds "
                            f"{MAX_PIXEL_SAMPLES} samples")
    return width, height


def check_light_samples(value, source: str) -> int:
    """`value` as light samples (1..MAX_LIGHT_SAMPLES), or SettingsError naming `source`."""
    if isinstance(value, bool) or not isinstance(value, int) \
            or not 1 <= value <= MAX_LIGHT_SAMPLES:
        raise SettingsError(f"{source}: {value!r} is not a whole number from 1 to "
                            f"{MAX_LIGHT_SAMPLES}")
    return value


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
    """Parse ``"WxH"`` (e.g. ``1280x720``)."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if not match:
        raise SettingsError(f"--res: {text!r} is not WIDTHxHEIGHT, e.g. 1280x720")
    return check_resolution((int(match[1]), int(match[2])), source="--res")
