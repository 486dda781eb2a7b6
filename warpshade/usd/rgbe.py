"""Radiance RGBE pictures (.hdr, .pic): the format most dome-light maps come in.

The file (Greg Ward's "Radiance picture format"): a header of text lines after the magic
`#?RADIANCE` (or `#?RGBE`, any `#?` program name) up to a blank line — `FORMAT=32-bit_rle_rgbe`
(the default when absent; `32-bit_rle_xyze` is refused), `EXPOSURE=` (a multiplier already
applied to the pixels; validated, not undone: values are read as stored, as USD's own readers,
Hio's stb_image and OpenImageIO, read them) — then the resolution line, `-Y H +X W` for rows
top to bottom of pixels left to right (any of the eight orientations, `+Y`, `-X` and
column-major `±X W ±Y H`, is turned to that one), then one scanline after another: new-style
run-length (bytes 2, 2, then the length in two bytes, then each of the four channels as runs:
a count above 128 repeats the next byte count − 128 times, another count copies that many
bytes) or flat (four bytes a pixel). A pixel (r, g, b, e) is linear `m · 2^(e − 136)` per
mantissa m, zero where e = 0.
"""
from __future__ import annotations

import re

import numpy as np

MAGIC = b"#?"
FORMATS_READ = ("32-bit_rle_rgbe",)
# Run-length scanlines exist for these lengths only; others are always flat (Radiance's
# MINELEN, MAXELEN).
RLE_LENGTHS = range(8, 0x8000)
_RESOLUTION = re.compile(rb"([-+])([XY]) +(\d+) +([-+])([XY]) +(\d+)")


def is_rgbe(data: bytes) -> bool:
    return data[:2] == MAGIC


def _header(data: bytes) -> tuple[tuple, int]:
    """((major sign, major axis, major count, minor sign, minor axis, minor count), offset of
    the first scanline). Raises ValueError."""
    end = data.find(b"\n\n")
    if not is_rgbe(data) or end < 0:
        raise ValueError("not a Radiance picture (no '#?' header ended by a blank line)")
    for line in data[:end].split(b"\n")[1:]:
        key, _, text = line.partition(b"=")
        if key.strip() == b"FORMAT" and text.strip().decode("latin-1") not in FORMATS_READ:
            raise ValueError(f"Radiance pictures of FORMAT={text.strip().decode('latin-1')} are "
                             f"not read (only {', '.join(FORMATS_READ)})")
        if key.strip() == b"EXPOSURE":
            try:
                exposure = float(text)
            except ValueError:
                exposure = 0.0
            if not exposure > 0.0:
                raise ValueError(f"Radiance picture with a malformed EXPOSURE="
                                 f"{text.strip().decode('latin-1')}")
    line_end = data.find(b"\n", end + 2)
    match = _RESOLUTION.fullmatch(data[end + 2:line_end].strip()) if line_end > 0 else None
    if match is None or match[2] == match[5]:
        raise ValueError("Radiance picture without a resolution line such as '-Y 512 +X 1024'")
    major_sign, major, count, minor_sign, minor, length = match.groups()
    if int(count) == 0 or int(length) == 0:
        raise ValueError("Radiance picture of size 0")
    return (major_sign, major, int(count), minor_sign, minor, int(length)), line_end + 1


def _runs(data: bytes, pos: int, count: int, length: int) -> tuple[list, list, list, int]:
    """Walk the scanlines: (offsets of run-length scanlines, offsets of each of their runs'
    count byte, (row, offset) of flat scanlines, the offset after the last). The one loop over runs
    in Python; the bytes are moved by `_scanlines`, vectorised."""
    rle_lines, heads, flat_lines = [], [], []
    head = heads.append
    rle_start = bytes((2, 2, length >> 8, length & 0xFF))
    try:
        for row in range(count):
            start = data[pos:pos + 4]
            if not (length in RLE_LENGTHS and start[:2] == b"\x02\x02" and start[2] < 128):
                flat_lines.append((row, pos))
                pos += 4 * length
                continue
            if start != rle_start:
                raise ValueError("Radiance picture with a scanline of another length")
            rle_lines.append(pos)
            pos += 4
            o = 0
            for channel_end in range(length, 4 * length + 1, length):
                while o < channel_end:
                    run = data[pos]
                    head(pos)
                    if run > 128:    # a run: the next byte, run − 128 times
                        o += run - 128
                        pos += 2
                    else:            # literal: the next `run` bytes
                        o += run
                        pos += 1 + run
                if o != channel_end:
                    raise ValueError("Radiance picture with a run across a channel's end")
    except IndexError:
        pos = len(data) + 1
    if pos > len(data):
        raise ValueError("Radiance picture truncated (fewer scanlines than its resolution "
                         "line says)")
    return rle_lines, heads, flat_lines, pos


def _scanlines(data: bytes, pos: int, count: int, length: int) -> np.ndarray:
    """(count, length, 4) uint8 RGBE, scanline by scanline as stored. Run-length scanlines
    are expanded together: every literal byte of the file lands, in order, in the output
    positions of the literal runs, and every run's byte is repeated into the others."""
    rle_lines, heads, flat_lines, end = _runs(data, pos, count, length)
    buf = np.frombuffer(data, np.uint8)
    is_flat = np.zeros(count, bool)
    out = np.empty((count, length, 4), np.uint8)
    if rle_lines:
        heads = np.asarray(heads, np.int64)
        runs = buf[heads]
        repeated = runs > 128
        lengths = np.where(repeated, runs - 128, runs).astype(np.int64)
        if not lengths.all():
            raise ValueError("Radiance picture with a corrupt run-length scanline (a run of 0)")
        literal_source = np.ones(end - pos, bool)   # which stored bytes are literal payload
        literal_source[heads - pos] = False
        literal_source[heads[repeated] + 1 - pos] = False
        starts = np.asarray(rle_lines, np.int64) - pos
        for k in range(4):
            literal_source[starts + k] = False
        for _, flat in flat_lines:
            literal_source[flat - pos:flat - pos + 4 * length] = False
        literal_out = np.repeat(~repeated, lengths)
        planes = np.empty(len(literal_out), np.uint8)
        planes[literal_out] = buf[pos:end][literal_source]
        planes[~literal_out] = np.repeat(buf[heads[repeated] + 1], lengths[repeated])
        is_flat[[row for row, _ in flat_lines]] = True
        out[~is_flat] = planes.reshape(len(rle_lines), 4, length).transpose(0, 2, 1)
    for row, flat in flat_lines:  # r, g, b, e per pixel
        out[row] = buf[flat:flat + 4 * length].reshape(length, 4)
    return out


# 2^(e − 136) for each exponent byte e, 0 for e = 0 (every m · 2^(e − 136) is a float32).
_SCALE = np.concatenate([[0.0], np.ldexp(1.0, np.arange(1, 256) - 136)]).astype(np.float32)


def decode_rgbe(rgbe: np.ndarray) -> np.ndarray:
    """(..., 4) uint8 RGBE → (..., 3) float32 linear: m · 2^(e − 136), 0 where e = 0 (exact)."""
    return rgbe[..., :3] * _SCALE[rgbe[..., 3]][..., None]


def read_rgbe(data: bytes) -> np.ndarray:
    """A Radiance picture's bytes → (H, W, 4) float32 linear RGBA (alpha 1), row 0 at the
    top, left to right. Raises ValueError naming what is wrong with the file."""
    data = bytes(data)
    (major_sign, major, count, minor_sign, minor, length), pos = _header(data)
    rgbe = _scanlines(data, pos, count, length)
    # Turn the stored order to rows top (+Y) to bottom, columns left (−X) to right.
    if major == b"X":
        rgbe = rgbe.transpose(1, 0, 2)
    y_sign, x_sign = (major_sign, minor_sign) if major == b"Y" else (minor_sign, major_sign)
    if y_sign == b"+":
        rgbe = rgbe[::-1]
    if x_sign == b"-":
        rgbe = rgbe[:, ::-1]
    rgba = np.ones(rgbe.shape[:2] + (4,), np.float32)
    rgba[..., :3] = decode_rgbe(rgbe)
    return rgba
