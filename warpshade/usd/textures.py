"""UsdUVTexture images for diffuseColor: read with Pillow (8-bit) or OpenEXR (float), decoded to
linear RGB, packed into one texel array for the kernels (`warpshade.textures`).

Conventions (docs/contract.md, "Textures"): st (0, 0) is the image's bottom-left corner; wrapS /
wrapT repeat (the default, "useMetadata" included), clamp, mirror or black; sourceColorSpace
"auto" decodes 8-bit images as sRGB and float images as linear, "raw" never decodes; the result
is scale · texel + bias (RGB of the float4 inputs).
"""
from __future__ import annotations

import contextlib
import contextvars
import os

import numpy as np
from pxr import UsdShade

from ..scene import Textures

WRAP_MODES = {"repeat": 0, "useMetadata": 0, "clamp": 1, "mirror": 2, "black": 3}
CHANNELS = {"rgb": -1, "r": 0, "g": 1, "b": 2}
# Largest texture side kept; bigger images are box-filtered down (memory and cache misses).
MAX_SIDE = 4096
# Which resolved texture paths may be read: None (any), or a predicate a host sets around a
# read with `confined_to` (the job service keeps textures inside its scene roots). A refused
# file is never opened and warns as a missing one does.
_ALLOWED = contextvars.ContextVar("warpshade_texture_paths", default=None)


@contextlib.contextmanager
def confined_to(allows):
    """Within the block, read only textures whose resolved path `allows(path)` accepts."""
    token = _ALLOWED.set(allows)
    try:
        yield
    finally:
        _ALLOWED.reset(token)


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def load_image(path: str, color_space: str) -> np.ndarray:
    """(H, W, 3) float32 linear RGB, row 0 at the top. Raises OSError / ValueError."""
    if path.lower().endswith(".exr"):
        from ..film import read_exr_channels
        channels = read_exr_channels(path)
        names = [c for c in ("R", "G", "B") if c in channels] or sorted(channels)[:1]
        planes = [channels[names[min(k, len(names) - 1)]].astype(np.float32) for k in range(3)]
        return np.stack(planes, axis=-1)
    from PIL import Image
    with Image.open(path) as image:
        rgb = np.asarray(image.convert("RGB"), np.float32) / 255.0
    return srgb_to_linear(rgb).astype(np.float32) if color_space != "raw" else rgb


class TextureTable:
    def __init__(self, time, diag):
        self._time, self._diag = time, diag
        self._entries: list[tuple] = []
        self._images: list[np.ndarray] = []
        self._index: dict = {}

    def add(self, shader: UsdShade.Shader, output: str, material_path: str) -> int | None:
        """Index of the texture a UsdUVTexture shader's `output` gives, or None (warned)."""
        get = lambda name, default: (shader.GetInput(name).Get(self._time)  # noqa: E731
                                     if shader.GetInput(name) and
                                     shader.GetInput(name).Get(self._time) is not None
                                     else default)
        asset = get("file", None)
        path = asset.resolvedPath if asset is not None else ""
        allows = _ALLOWED.get()
        if not path or (allows is not None and not allows(path)) or not os.path.isfile(path):
            self._diag.warn("textures whose file cannot be found use the input's value",
                            f"{material_path} ({asset.path if asset is not None else 'no file'})")
            return None
        color_space = str(get("sourceColorSpace", "auto"))
        wrap = (WRAP_MODES.get(str(get("wrapS", "repeat")), 0),
                WRAP_MODES.get(str(get("wrapT", "repeat")), 0))
        scale = tuple(float(v) for v in get("scale", (1, 1, 1, 1)))[:3]
        bias = tuple(float(v) for v in get("bias", (0, 0, 0, 0)))[:3]
        key = (path, color_space, wrap, scale, bias, CHANNELS.get(output, -1))
        if key not in self._index:
            try:
                image = load_image(path, color_space)
            except (OSError, ValueError) as error:
                self._diag.warn("textures that cannot be read use the input's value",
                                f"{path} ({error})")
                return None
            step = max(1, int(np.ceil(max(image.shape[:2]) / MAX_SIDE)))
            if step > 1:
                h, w = (image.shape[0] // step) * step, (image.shape[1] // step) * step
                image = image[:h, :w].reshape(h // step, step, w // step, step, 3).mean((1, 3))
            self._index[key] = len(self._entries)
            self._entries.append(key)
            self._images.append(np.ascontiguousarray(image, np.float32))
        return self._index[key]

    def build(self) -> Textures:
        sizes = [img.shape[0] * img.shape[1] for img in self._images]
        offsets = np.cumsum([0] + sizes)[:-1]
        return Textures(
            texels=(np.concatenate([img.reshape(-1, 3) for img in self._images])
                    if self._images else np.zeros((0, 3), np.float32)),
            offset=np.asarray(offsets, np.int32),
            width=np.asarray([img.shape[1] for img in self._images], np.int32),
            height=np.asarray([img.shape[0] for img in self._images], np.int32),
            wrap=np.asarray([e[2] for e in self._entries], np.int32).reshape(-1, 2),
            scale=np.asarray([e[3] for e in self._entries], np.float32).reshape(-1, 3),
            bias=np.asarray([e[4] for e in self._entries], np.float32).reshape(-1, 3),
            channel=np.asarray([e[5] for e in self._entries], np.int32),
        )
