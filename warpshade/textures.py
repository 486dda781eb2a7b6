"""Texture lookups in the kernels: bilinear filtering of linear RGBA texels with repeat, clamp,
mirror or black wrapping. st (0, 0) is the image's bottom-left corner (USD); texel row 0 is
the image's top. (How UsdUVTexture images are read is `warpshade.usd.textures`.)"""
from __future__ import annotations

import numpy as np
import warp as wp

from .accel import device_array
from .runtime import DEVICE
from .scene import Textures

WRAP_REPEAT, WRAP_CLAMP, WRAP_MIRROR, WRAP_BLACK = 0, 1, 2, 3


@wp.struct
class TextureData:
    texels: wp.array(dtype=wp.vec4)
    offset: wp.array(dtype=wp.int32)
    width: wp.array(dtype=wp.int32)
    height: wp.array(dtype=wp.int32)
    wrap_s: wp.array(dtype=wp.int32)
    wrap_t: wp.array(dtype=wp.int32)
    scale: wp.array(dtype=wp.vec4)
    bias: wp.array(dtype=wp.vec4)


@wp.func
def _wrap(i: int, n: int, mode: int) -> int:
    """Texel index i wrapped into [0, n), or −1 outside for "black"."""
    r = i
    if mode == WRAP_CLAMP:
        r = wp.clamp(i, 0, n - 1)
    elif mode == WRAP_BLACK:
        if i < 0 or i >= n:
            r = -1
    elif mode == WRAP_MIRROR:
        period = 2 * n
        m = ((i % period) + period) % period
        r = m
        if m >= n:
            r = period - 1 - m
    else:
        r = ((i % n) + n) % n
    return r


@wp.func
def _texel(t: TextureData, k: int, x: int, y: int) -> wp.vec4:
    xs = _wrap(x, t.width[k], t.wrap_s[k])
    ys = _wrap(y, t.height[k], t.wrap_t[k])
    value = wp.vec4(0.0)
    if xs >= 0 and ys >= 0:
        value = t.texels[t.offset[k] + ys * t.width[k] + xs]
    return value


@wp.func
def sample_texture(t: TextureData, k: int, st: wp.vec2) -> wp.vec4:
    """Bilinear sample of texture k at st (RGBA), then scale · texel + bias."""
    w = float(t.width[k])
    h = float(t.height[k])
    # Texel centres sit at half-integer positions; row 0 is the top (t = 1).
    x = st[0] * w - 0.5
    y = (1.0 - st[1]) * h - 0.5
    x0 = wp.floor(x)
    y0 = wp.floor(y)
    fx = x - x0
    fy = y - y0
    ix = int(x0)
    iy = int(y0)
    top = (1.0 - fx) * _texel(t, k, ix, iy) + fx * _texel(t, k, ix + 1, iy)
    bottom = (1.0 - fx) * _texel(t, k, ix, iy + 1) + fx * _texel(t, k, ix + 1, iy + 1)
    return wp.cw_mul((1.0 - fy) * top + fy * bottom, t.scale[k]) + t.bias[k]


def texture_data(textures: Textures | None) -> TextureData:
    data = TextureData()
    empty = textures is None or textures.count == 0
    arr = lambda a, dtype: wp.array(a, dtype=dtype, device=DEVICE)  # noqa: E731
    # The texels are shared with the scene, not copied (2048² texels are 64 MB).
    data.texels = device_array(np.zeros((1, 4), np.float32) if empty else textures.texels,
                               wp.vec4)
    count = 0 if empty else textures.count
    data.offset = arr(textures.offset if count else np.zeros(0, np.int32), wp.int32)
    data.width = arr(textures.width if count else np.zeros(0, np.int32), wp.int32)
    data.height = arr(textures.height if count else np.zeros(0, np.int32), wp.int32)
    data.wrap_s = arr(textures.wrap[:, 0].copy() if count else np.zeros(0, np.int32), wp.int32)
    data.wrap_t = arr(textures.wrap[:, 1].copy() if count else np.zeros(0, np.int32), wp.int32)
    data.scale = arr(textures.scale if count else np.zeros((0, 4), np.float32), wp.vec4)
    data.bias = arr(textures.bias if count else np.zeros((0, 4), np.float32), wp.vec4)
    return data
