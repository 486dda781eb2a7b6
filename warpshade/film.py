"""Writing images: float32 OpenEXR (R, G, B, A, the AOVs, a header naming how the frame was
made) and a tone-mapped PNG preview.

Both are written atomically: to a temporary file beside the destination, flushed and
fsynced, then renamed into place, so an interrupted render never leaves a partial file.
"""
from __future__ import annotations

import contextlib
import json
import os
import struct
import tempfile
import zlib

import numpy as np
import OpenEXR

from . import __version__
from .camera import camera_matrices
from .errors import WarpshadeError
from .scene import Scene
from .settings import ID_AOVS, RenderSettings


@contextlib.contextmanager
def atomic_path(path: str):
    """Yield a temporary path beside `path`; on success fsync it and rename it to `path`."""
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise WarpshadeError(f"{path}: folder {folder} does not exist")
    suffix = os.path.splitext(path)[1]
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=f".tmp{suffix}",
                               dir=folder)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs get the usual permissions
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):
        dir_fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


# AOV channel names, as OpenEXR and compositors expect them.
AOV_CHANNELS = {"depth": ("Z",), "normal": ("N.x", "N.y", "N.z"),
                "albedo": ("albedo.R", "albedo.G", "albedo.B"), "position": ("P.x", "P.y", "P.z"),
                "primId": ("primId",), "instanceId": ("instanceId",),
                "semantic": ("semantic",)}


def aov_channels(aovs: dict, half: set[str] = frozenset()) -> dict:
    """AOV arrays (H, W) or (H, W, 3) → EXR channels: float32, or float16 for names in
    `half` (ids are always float32: float16 holds integers exactly only up to 2048)."""
    channels = {}
    for name, array in aovs.items():
        dtype = np.float16 if name in half and name not in ID_AOVS else np.float32
        planes = array[..., None] if array.ndim == 2 else array
        for k, channel in enumerate(AOV_CHANNELS[name]):
            channels[channel] = np.ascontiguousarray(planes[..., k], dtype=dtype)
    return channels


def exr_attributes(stage, scene: Scene, settings: RenderSettings) -> dict:
    """A frame's header attributes: the camera's matrices (`camera.camera_matrices`), the
    stage, camera, time and sampling that made it. Nothing that varies between runs (no
    timings), so the same command writes the same bytes."""
    world_to_camera, world_to_ndc = camera_matrices(scene)
    extra = {}
    if scene.semantics is not None and "semantic" in settings.aovs:
        # The semantic AOV's index → label table (docs/contract.md, "AOVs").
        extra = {"warpshade:semanticTaxonomy": scene.semantics.taxonomy,
                 "warpshade:semanticLabels": json.dumps(list(scene.semantics.labels))}
    if settings.adaptive is not None:  # uniform headers stay as they were
        extra["warpshade:adaptive"] = f"{settings.adaptive:g}"
    if scene.lights.physical:  # classic headers stay as they were
        extra.update({"warpshade:lightUnits": "physical",
                      "warpshade:lightSamples": str(scene.lights.light_samples)})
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
        **extra,
    }


def write_exr(path: str, rgba: np.ndarray, attributes: dict | None = None,
              extra_channels: dict | None = None) -> None:
    """Write (H, W, 4) RGBA as a float32 scanline EXR (ZIP), row 0 at the top, with any
    `extra_channels` (name → (H, W) array; float16 arrays are written as half)."""
    rgba = np.ascontiguousarray(rgba, dtype=np.float32)
    if OpenEXR.global_thread_count() == 0:  # compress scanline blocks on every core
        OpenEXR.set_global_thread_count(len(os.sched_getaffinity(0)))
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    header.update(attributes or {})
    channels = {name: np.ascontiguousarray(rgba[..., c]) for c, name in enumerate("RGBA")}
    channels.update(extra_channels or {})
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, channels) as exr:
            exr.write(tmp)


def read_exr(path: str) -> np.ndarray:
    """Read an RGBA EXR back as float32 (H, W, 4)."""
    channels = read_exr_channels(path)
    return np.stack([channels[c].astype(np.float32) for c in "RGBA"], axis=-1)


def read_exr_channels(path: str) -> dict:
    """Every channel of an EXR, name → (H, W) array in its stored type."""
    with OpenEXR.File(path, separate_channels=True) as exr:
        return {name: channel.pixels for name, channel in exr.channels().items()}


def read_exr_header(path: str) -> dict:
    with OpenEXR.File(path, separate_channels=True) as exr:
        return dict(exr.header())


def tone_map(rgba: np.ndarray) -> np.ndarray:
    """Linear RGB → 8-bit sRGB, clamped to [0, 1], opaque (misses stay black, as in the EXR).
    Returns uint8 (H, W, 3)."""
    linear = np.clip(np.nan_to_num(rgba[..., :3], nan=0.0), 0.0, 1.0)
    srgb = np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * linear ** (1 / 2.4) - 0.055)
    return np.round(srgb * 255.0).astype(np.uint8)


def png_bytes(rgb8: np.ndarray) -> bytes:
    """Encode uint8 (H, W, 3) as an 8-bit RGB PNG."""
    height, width, _ = rgb8.shape
    raw = b"".join(b"\x00" + rgb8[row].tobytes() for row in range(height))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + kind + data
                + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))

    return (b"\x89PNG\r\n\x1a\n"
            + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def write_png(path: str, rgba: np.ndarray) -> None:
    """Write a tone-mapped preview of a linear float RGBA image."""
    data = png_bytes(tone_map(rgba))
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
