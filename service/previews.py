"""A published frame's preview.png, made in bounded memory: the EXR is read a band of
scanlines at a time and box-filtered down so that its longer side is at most `max_side`
(an integer step: every step × step block of pixels is averaged, in linear light, and a
partial block at the right or bottom edge is dropped), then tone-mapped as `warpshade render
--preview` does. A frame no larger than `max_side` gives exactly that preview. At most
`CONCURRENT` previews are made at once; the others wait."""
from __future__ import annotations

import math
import threading

import numpy as np

from warpshade import film

# Previews made at once by one API process, and output rows read per band.
CONCURRENT = 2
BAND_ROWS = 8
_slots = threading.BoundedSemaphore(CONCURRENT)


def preview_png(path: str, max_side: int) -> bytes:
    """The PNG bytes of the EXR at `path`, at most `max_side` pixels on its longer side."""
    import Imath
    import OpenEXR

    with _slots:
        exr = OpenEXR.InputFile(path)
        try:
            window = exr.header()["dataWindow"]
            width = window.max.x - window.min.x + 1
            height = window.max.y - window.min.y + 1
            step = max(1, math.ceil(max(width, height) / max_side))
            out_w, out_h = max(1, width // step), max(1, height // step)
            pixel = Imath.PixelType(Imath.PixelType.FLOAT)
            rows = []
            for top in range(0, out_h, BAND_ROWS):
                count = min(BAND_ROWS, out_h - top)
                first = window.min.y + top * step
                last = first + count * step - 1
                band = np.stack([np.frombuffer(exr.channel(c, pixel, first, last), np.float32)
                                 .reshape(count * step, width) for c in "RGB"], axis=-1)
                band = band[:, :out_w * step]
                if step > 1:
                    band = band.reshape(count, step, out_w, step, 3).mean((1, 3))
                rows.append(film.tone_map(band))
        finally:
            exr.close()
    return film.png_bytes(np.concatenate(rows))
