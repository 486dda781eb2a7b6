"""UsdUVTexture images: opened through USD's asset resolver (Ar), so files inside a `.usdz`
package read as files beside the layer do; UDIM sets (`<UDIM>` in the file name) gathered
into one atlas; decoded with Pillow (8-bit; 16-bit and float at full precision), OpenEXR or
the Radiance reader (`rgbe`) to linear RGBA, packed into one texel array for the kernels
(`warpshade.textures`).

Conventions (docs/contract.md, "Textures"): st (0, 0) is the image's bottom-left corner; wrapS /
wrapT repeat (the default, "useMetadata" included), clamp, mirror or black; sourceColorSpace
"auto" decodes 8-bit colour as sRGB (alpha stays linear), 8-bit grey, 16-bit and float images
as linear, "sRGB" every 8-bit image, "raw" never decodes; the result is scale · texel + bias.
"""
from __future__ import annotations

import contextlib
import contextvars
import io
import os
import tempfile

import numpy as np
from pxr import Ar, Sdf

from ..scene import Textures
from .shader_graph import IDENTITY_2D, value

WRAP_MODES = {"repeat": 0, "useMetadata": 0, "clamp": 1, "mirror": 2, "black": 3}
# Largest texture side kept; bigger images are box-filtered down (memory and cache misses).
MAX_SIDE = 4096
# Which resolved texture paths may be read: None (any), or a predicate a host sets around a
# read with `confined_to` (the job service keeps textures inside its scene roots). A refused
# file (a UDIM tile included) is never opened and warns as a missing one does.
_ALLOWED = contextvars.ContextVar("warpshade_texture_paths", default=None)
UDIM = "<UDIM>"
# UDIM tiles 1001 + u + 10·v, u in 0..9, v in 0..9 (the range Mari and USD's resolvers use).
UDIM_FIRST, UDIM_COLUMNS, UDIM_ROWS = 1001, 10, 10


@contextlib.contextmanager
def confined_to(allows):
    """Within the block, read only textures whose resolved path `allows(path)` accepts."""
    token = _ALLOWED.set(allows)
    try:
        yield
    finally:
        _ALLOWED.reset(token)


def _allowed(resolved: str) -> bool:
    allows = _ALLOWED.get()
    return bool(resolved) and (allows is None or allows(resolved))


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


# An 8-bit sample v as float32: v / 255, and that decoded from sRGB, each the same float32 as
# the formula on the image itself; an sRGB image's samples are looked up (its decode by the
# formula took 0.2 s of CPU for 2048² texels, the table 0.05 s).
_LINEAR_8BIT = np.arange(256, dtype=np.float32) / 255.0
_SRGB_8BIT = srgb_to_linear(_LINEAR_8BIT)


def read_asset(resolved: str) -> bytes | None:
    """The bytes of a resolved asset (a file, or a member of a .usdz: "pkg.usdz[tex.png]"),
    through Ar; None if it cannot be opened."""
    asset = Ar.GetResolver().OpenAsset(Ar.ResolvedPath(resolved)) if _allowed(resolved) \
        else None
    return asset.GetBuffer() if asset else None


# Named in the message of an image no reader here identifies.
FORMATS_READ = "PNG, JPEG, TGA, BMP, TIFF, EXR, HDR"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# (bit depth, colour type) of the PNGs Pillow reads as 8-bit: 16-bit grey+alpha, RGB, RGBA.
_PNG_16BIT_COLOUR = (bytes((16, 4)), bytes((16, 2)), bytes((16, 6)))


def load_image(resolved: str, color_space: str, data: bytes | None = None) -> np.ndarray:
    """(H, W, 4) float32 linear RGBA, row 0 at the top (alpha 1 where the image has none).
    EXR and Radiance HDR (values as stored), 16-bit images (value / 65535) and float TIFFs are
    linear; 8-bit images are decoded from sRGB unless `color_space` is "raw". Raises OSError /
    ValueError with a message fit for a warning (no Python repr)."""
    from . import rgbe  # as Pillow and OpenEXR: with the first image read

    data = read_asset(resolved) if data is None else data
    if data is None:
        raise OSError("cannot be opened")
    if resolved.lower().rstrip("]").endswith(".exr"):
        return _exr_image(resolved, data)
    if rgbe.is_rgbe(data):
        return rgbe.read_rgbe(data)
    rgba, encoded = _pillow_image(data)
    if rgba.dtype != np.uint8:
        return rgba.astype(np.float32)
    # "auto" reads 8-bit colour as sRGB and 8-bit grey as linear, as Hio does (a roughness
    # or opacity map is data); "sRGB" decodes every 8-bit image. Alpha is linear.
    if encoded == "colour" and color_space != "raw" or encoded == "grey" and color_space == "sRGB":
        decoded = _SRGB_8BIT[rgba]
        decoded[..., 3] = _LINEAR_8BIT[rgba[..., 3]]
        return decoded
    return np.divide(rgba, np.float32(255.0), dtype=np.float32)  # v / 255 in one pass


def _exr_image(resolved: str, data: bytes) -> np.ndarray:
    from ..film import read_exr_channels
    try:
        if os.path.isfile(resolved):
            channels = read_exr_channels(resolved)
        else:  # inside a package: OpenEXR reads files only
            with tempfile.NamedTemporaryFile(suffix=".exr") as f:
                f.write(data)
                f.flush()
                channels = read_exr_channels(f.name)
    except RuntimeError as error:  # OpenEXR's own message names the fault, never an object
        raise OSError(f"not a readable EXR ({error})") from None
    names = [c for c in ("R", "G", "B") if c in channels] or sorted(channels)[:1]
    first = channels[names[0]]
    rgba = np.empty(first.shape + (4,), np.float32)  # each channel converted where it goes
    for k in range(3):
        rgba[..., k] = channels[names[min(k, len(names) - 1)]]
    rgba[..., 3] = channels["A"] if "A" in channels else 1.0
    return rgba


def _pillow_image(data: bytes) -> tuple[np.ndarray, str]:
    """(H, W, 4) RGBA, uint8 samples as stored for 8-bit images, float in [0, 1] for 16-bit
    ones (float images as stored), and what it was: "colour" (8-bit RGB, RGBA or a palette),
    "grey" (8-bit grey, with or without alpha) or "" (16-bit, float). Pillow's
    convert("RGBA") clips 16-bit grey (mode I;16) and float (F) images to 8 bits, and Pillow
    reads 16-bit colour PNGs as 8-bit: those are read here at full precision."""
    from PIL import Image, UnidentifiedImageError
    try:
        image = Image.open(io.BytesIO(data))
    except UnidentifiedImageError:  # its message is the repr of our buffer
        raise OSError(f"not an image format warpshade reads ({FORMATS_READ})") from None
    except Image.DecompressionBombError as error:  # not an OSError: it would end the frame
        raise OSError(str(error)) from None
    with image:
        if image.format == "PNG" and _png_header(data)[8:10] in _PNG_16BIT_COLOUR:
            return _png_16bit_colour(data, image), ""
        # 16-bit grey (Pillow gives some 16-bit greys, e.g. PGM, as I) and float grey.
        if image.mode in ("I;16", "I;16B", "I;16L", "I", "F"):
            grey = np.asarray(image).astype(np.float32)
            if image.mode != "F":
                grey /= 65535.0
            rgba = np.ones(grey.shape + (4,), np.float32)
            rgba[..., :3] = grey[..., None]
            return rgba, ""
        kind = "grey" if image.mode in ("1", "L", "LA", "La") else "colour"
        return np.asarray(image.convert("RGBA")), kind


def _png_chunks(data: bytes):
    """(type, payload) of each chunk of a PNG."""
    pos = len(PNG_SIGNATURE)
    while pos + 8 <= len(data):
        size = int.from_bytes(data[pos:pos + 4], "big")
        yield data[pos + 4:pos + 8], data[pos + 8:pos + 8 + size]
        pos += 12 + size


def _png_header(data: bytes) -> bytes:
    """The IHDR payload (width, height, bit depth, colour type, …, interlace), or b""."""
    kind, header = next(_png_chunks(data), (b"", b""))
    return header if kind == b"IHDR" and len(header) == 13 else b""


def _png_16bit_colour(data: bytes, image) -> np.ndarray:
    """A 16-bit grey+alpha, RGB or RGBA PNG at full precision: Pillow's own PNG decoder
    (inflate, un-filter) run on the IDAT stream twice, once keeping each sample's high byte
    and once its low byte (grey+alpha: as 8-bit RGBA, whose 4 bytes a pixel un-filter alike)."""
    from PIL import Image
    header = _png_header(data)
    colour_type, interlace = header[9], header[12]
    if interlace:
        raise OSError("interlaced 16-bit colour PNGs are not read (save it non-interlaced)")
    stream = b"".join(payload for kind, payload in _png_chunks(data) if kind == b"IDAT")
    size = image.size
    channels = {4: 2, 2: 3, 6: 4}[colour_type]
    if channels == 2:  # grey, alpha: bytes (g_hi, g_lo, a_hi, a_lo) as one RGBA8 pixel
        raw = np.asarray(Image.frombytes("RGBA", size, stream, "zip", "RGBA"), np.uint16)
        samples = raw[..., 0::2] * 256 + raw[..., 1::2]
        samples = samples[..., [0, 0, 0, 1]]
    else:
        mode = "RGB" if channels == 3 else "RGBA"
        high = np.asarray(Image.frombytes(mode, size, stream, "zip", f"{mode};16B"), np.uint16)
        low = np.asarray(Image.frombytes(mode, size, stream, "zip", f"{mode};16L"), np.uint16)
        samples = high * 256 + low
    rgba = np.ones(samples.shape[:2] + (4,), np.float32)
    rgba[..., :samples.shape[2]] = samples / np.float32(65535.0)
    return rgba


def _authored_layer(attr, time):
    """The layer that authored the attribute's value (relative asset paths — UDIM patterns,
    which Ar does not resolve — are anchored there), or None."""
    for spec in attr.GetPropertyStack(time):
        if spec.HasDefaultValue() or spec.layer.GetNumTimeSamplesForPath(spec.path):
            return spec.layer
    return None


def _resolve(path: str, layer) -> str:
    """A relative path resolved beside `layer` (inside its package for a layer in a .usdz),
    then as a search path; "" when neither exists."""
    tries = [path] if path.startswith(("/", "./", "../")) or "://" in path else ["./" + path,
                                                                                    path]
    for candidate in tries:
        identifier = layer.ComputeAbsolutePath(candidate) if layer is not None else candidate
        resolved = Ar.GetResolver().Resolve(identifier)
        if resolved:
            return str(resolved)
    return ""


def udim_tiles(pattern: str, layer) -> dict[tuple[int, int], str]:
    """(u, v) → resolved path of each tile of a UDIM pattern (authored in `layer`) that
    exists."""
    tiles = {}
    for number in range(UDIM_FIRST, UDIM_FIRST + UDIM_COLUMNS * UDIM_ROWS):
        resolved = _resolve(pattern.replace(UDIM, str(number)), layer)
        if _allowed(resolved):
            tiles[((number - UDIM_FIRST) % UDIM_COLUMNS, (number - UDIM_FIRST) // UDIM_COLUMNS)] \
                = resolved
    return tiles


def udim_atlas(tiles: dict, color_space: str) -> np.ndarray:
    """The tiles as one image: tile (u, v) at column u, row v from the bottom, each resampled
    (nearest texel) to the first tile's size; tiles that do not exist are black."""
    images = {uv: load_image(path, color_space) for uv, path in sorted(tiles.items())}
    h, w = next(iter(images.values())).shape[:2]
    columns = max(u for u, _ in images) + 1
    rows = max(v for _, v in images) + 1
    atlas = np.zeros((rows * h, columns * w, 4), np.float32)
    for (u, v), image in images.items():
        if image.shape[:2] != (h, w):
            ys = (np.arange(h) * image.shape[0]) // h
            xs = (np.arange(w) * image.shape[1]) // w
            image = image[ys][:, xs]
        top = (rows - 1 - v) * h
        atlas[top:top + h, u * w:(u + 1) * w] = image
    return atlas


class TextureTable:
    def __init__(self, time, diag):
        self._time, self._diag = time, diag
        self._entries: list[tuple] = []
        self._images: list[np.ndarray] = []
        self._index: dict = {}

    def add(self, shader, material_path: str):
        """(texture index, atlas_from_st) for a UsdUVTexture shader, or None (warned): a
        UDIM set's atlas_from_st maps st to the atlas (1 / columns, 1 / rows)."""
        get = lambda name, default: value(shader.GetInput(name), self._time,  # noqa: E731
                                          default)
        asset = get("file", None)
        if asset is not None and not isinstance(asset, Sdf.AssetPath):
            # A broken part: inputs:file authored as another type (a string is no asset path
            # and is never resolved or read).
            self._diag.warn("textures whose file is not an asset path use the texture's "
                            "fallback or the input's value",
                            f"{material_path} (inputs:file is {type(asset).__name__})")
            return None
        authored = asset.path if asset is not None else ""
        color_space = str(get("sourceColorSpace", "auto"))
        wrap = (WRAP_MODES.get(str(get("wrapS", "repeat")), 0),
                WRAP_MODES.get(str(get("wrapT", "repeat")), 0))
        scale = tuple(float(v) for v in get("scale", (1, 1, 1, 1)))
        bias = tuple(float(v) for v in get("bias", (0, 0, 0, 0)))
        if UDIM in authored:
            file_input = shader.GetInput("file")
            producer = file_input.GetValueProducingAttributes()
            layer = _authored_layer(producer[0] if producer else file_input.GetAttr(),
                                    self._time)
            tiles = udim_tiles(authored, layer)
            identity = ("udim", tuple(sorted(tiles.items())))
        else:
            tiles = None
            identity = asset.resolvedPath if asset is not None else ""
        key = (identity, color_space, wrap, scale, bias)
        data = read_asset(identity) if tiles is None and key not in self._index else None
        if tiles == {} or (tiles is None and key not in self._index and data is None):
            self._diag.warn("textures whose file cannot be found use the texture's fallback "
                            "or the input's value",
                            f"{material_path} ({authored or 'no file'})")
            return None
        if key not in self._index:
            try:
                image = (udim_atlas(tiles, color_space) if tiles is not None
                         else load_image(identity, color_space, data))
            except (OSError, ValueError) as error:
                self._diag.warn("textures that cannot be read use the texture's fallback or "
                                "the input's value", f"{authored} ({error})")
                return None
            step = max(1, int(np.ceil(max(image.shape[:2]) / MAX_SIDE)))
            if step > 1:
                h, w = (image.shape[0] // step) * step, (image.shape[1] // step) * step
                image = image[:h, :w].reshape(h // step, step, w // step, step, 4).mean((1, 3))
            columns = max(u for u, _ in tiles) + 1 if tiles else 1
            rows = max(v for _, v in tiles) + 1 if tiles else 1
            self._index[key] = (len(self._entries),
                                ((1.0 / columns, 0.0, 0.0), (0.0, 1.0 / rows, 0.0))
                                if tiles else IDENTITY_2D)
            self._entries.append(key)
            self._images.append(np.ascontiguousarray(image, np.float32))
        return self._index[key]

    def build(self) -> Textures:
        sizes = [img.shape[0] * img.shape[1] for img in self._images]
        offsets = np.cumsum([0] + sizes)[:-1]
        return Textures(
            texels=(np.concatenate([img.reshape(-1, 4) for img in self._images])
                    if self._images else np.zeros((0, 4), np.float32)),
            offset=np.asarray(offsets, np.int32),
            width=np.asarray([img.shape[1] for img in self._images], np.int32),
            height=np.asarray([img.shape[0] for img in self._images], np.int32),
            wrap=np.asarray([e[2] for e in self._entries], np.int32).reshape(-1, 2),
            scale=np.asarray([e[3] for e in self._entries], np.float32).reshape(-1, 4),
            bias=np.asarray([e[4] for e in self._entries], np.float32).reshape(-1, 4),
        )
