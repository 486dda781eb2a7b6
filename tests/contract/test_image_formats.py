"""Texture files as real stages use them (docs/contract.md, "Textures"): Radiance RGBE
(.hdr) pictures, 16-bit PNGs and float TIFFs read at full precision, and a clean message for a
file that is no image. Each against values written here: the RGBE files come from the test's
own writer (Radiance's setcolr quantisation, new-style run-length and flat scanlines), the PNGs
from raw samples the test encodes itself.
"""
from __future__ import annotations

import logging
import math
import os
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from pxr import Usd

import warpshade
from test_light_shaping import latlong_mean_by_quadrature
from warpshade import usd
from warpshade.usd.textures import load_image, srgb_to_linear

SCENES = Path(os.environ.get("WARPSHADE_SHARED_SCENES",
                             Path(__file__).resolve().parents[3] / "shared" / "scenes"))


# --- a reference Radiance writer ---------------------------------------------------------------

def to_rgbe(rgb: np.ndarray) -> np.ndarray:
    """(…, 3) float → (…, 4) uint8 as Radiance's setcolr: the largest component's frexp
    exponent, mantissas truncated to 8 bits."""
    flat = rgb.reshape(-1, 3).astype(np.float64)
    out = np.zeros((len(flat), 4), np.uint8)
    for k, (r, g, b) in enumerate(flat):
        biggest = max(r, g, b)
        if biggest < 1e-32:
            continue
        mantissa, exponent = math.frexp(biggest)
        d = mantissa * 256.0 / biggest
        out[k] = (int(r * d), int(g * d), int(b * d), exponent + 128)
    return out.reshape(rgb.shape[:-1] + (4,))


def from_rgbe(rgbe: np.ndarray) -> np.ndarray:
    """The exact linear values (float64) the RGBE bytes stand for: m · 2^(e − 136)."""
    e = rgbe[..., 3:].astype(np.float64)
    return np.where(e > 0, rgbe[..., :3] * 2.0 ** (e - 136.0), 0.0)


def rle_channel(values: bytes) -> bytes:
    """One channel of a scanline as Radiance writes it: runs of ≥ 4 equal bytes as
    (128 + n, byte), the rest as literal stretches of at most 128."""
    out, i, literal = bytearray(), 0, bytearray()

    def flush():
        for start in range(0, len(literal), 128):
            chunk = literal[start:start + 128]
            out.append(len(chunk))
            out.extend(chunk)
        literal.clear()
    while i < len(values):
        run = 1
        while i + run < len(values) and values[i + run] == values[i] and run < 127:
            run += 1
        if run >= 4:
            flush()
            out.extend((128 + run, values[i]))
            i += run
        else:
            literal.append(values[i])
            i += 1
    flush()
    return bytes(out)


def write_hdr(path, rgbe: np.ndarray, rle, resolution: str | None = None,
              header: str = "FORMAT=32-bit_rle_rgbe\nEXPOSURE=1.0\n") -> None:
    """Write (H, W, 4) RGBE bytes as stored scanlines (row 0 first): all run-length
    (rle True), all flat (False) or alternating ("mixed", as a reader must take them)."""
    height, width = rgbe.shape[:2]
    body = bytearray()
    for k, row in enumerate(rgbe):
        if rle is True or (rle == "mixed" and k % 2 == 0):
            body.extend((2, 2, width >> 8, width & 0xFF))
            for channel in range(4):
                body.extend(rle_channel(row[:, channel].tobytes()))
        else:
            body.extend(row.tobytes())
    text = f"#?RADIANCE\n{header}\n{resolution or f'-Y {height} +X {width}'}\n"
    Path(path).write_bytes(text.encode() + bytes(body))


def sky(height=24, width=40, seed=3):
    """Float RGB with flat stretches (runs), noise (literals), zeros and large values."""
    rng = np.random.default_rng(seed)
    rgb = rng.random((height, width, 3)) * 4.0
    rgb[:4] = (1.0, 0.5, 0.25)              # exactly representable: a run in every channel
    rgb[5, :] *= 3000.0                      # a bright sun band
    rgb[6, :10] = 0.0                        # e = 0
    rgb[7, ::2] = (1e-3, 2e-3, 5e-4)
    return rgb


@pytest.mark.parametrize("rle", [True, False, "mixed"])
def test_hdr_decodes_to_the_exact_quantised_values(tmp_path, rle):
    rgbe = to_rgbe(sky())
    path = tmp_path / "sky.hdr"
    write_hdr(path, rgbe, rle)
    image = load_image(str(path), "auto")
    assert image.dtype == np.float32 and image.shape == (24, 40, 4)
    np.testing.assert_array_equal(image[..., :3], from_rgbe(rgbe))
    np.testing.assert_array_equal(image[..., 3], 1.0)
    np.testing.assert_array_equal(image[0, 0, :3], (1.0, 0.5, 0.25))  # linear, no sRGB decode
    np.testing.assert_array_equal(image[6, 0, :3], 0.0)


@pytest.mark.parametrize("resolution, turn", [
    ("+Y 24 +X 40", lambda a: a[::-1]),
    ("-Y 24 -X 40", lambda a: a[:, ::-1]),
    ("-X 40 -Y 24", lambda a: a[:, ::-1]),  # column-major: stored column k is x = W − 1 − k
    ("+X 40 -Y 24", lambda a: a),
])
def test_hdr_orientations_turn_to_rows_top_down(tmp_path, resolution, turn):
    rgbe = to_rgbe(sky())                   # (H, W): rows top down, as shown
    stored = turn(rgbe)
    if resolution[1] == "X":                 # scanlines are columns
        stored = stored.transpose(1, 0, 2)
    path = tmp_path / "turned.hdr"
    write_hdr(path, np.ascontiguousarray(stored), rle=True, resolution=resolution)
    np.testing.assert_array_equal(load_image(str(path), "auto")[..., :3], from_rgbe(rgbe))


@pytest.mark.parametrize("header, body, message", [
    ("FORMAT=32-bit_rle_xyze\n", None, "FORMAT=32-bit_rle_xyze are not read"),
    ("EXPOSURE=bright\n", None, "malformed EXPOSURE=bright"),
    ("", b"-Y 24\n", "without a resolution line"),
    ("", "truncate", "truncated"),
])
def test_broken_hdr_files_are_refused_clearly(tmp_path, header, body, message):
    path = tmp_path / "bad.hdr"
    write_hdr(path, to_rgbe(sky()), rle=True, header=header)
    data = path.read_bytes()
    if body == "truncate":
        data = data[:-100]
    elif body is not None:
        data = data[:data.index(b"\n-Y") + 1] + body + data[data.index(b"+X 40\n") + 6:]
    path.write_bytes(data)
    with pytest.raises(ValueError, match=message):
        load_image(str(path), "auto")


# --- 16-bit and float images -------------------------------------------------------------------

def png16(path, samples: np.ndarray, colour_type: int) -> None:
    """A 16-bit PNG of (H, W, C) uint16 samples, written here (every row filter 1, Sub, so
    the decoder's un-filtering is exercised)."""
    height, width = samples.shape[:2]
    rows = samples.reshape(height, -1).astype(">u2").view(np.uint8).reshape(height, -1)
    bpp = rows.shape[1] // width
    raw = bytearray()
    for row in rows:
        left = np.concatenate([np.zeros(bpp, np.uint8), row[:-bpp]])
        raw += b"\x01" + ((row.astype(np.int32) - left) % 256).astype(np.uint8).tobytes()

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = struct.pack(">I", zlib.crc32(kind + data))
        return struct.pack(">I", len(data)) + kind + data + crc
    header = struct.pack(">IIBBBBB", width, height, 16, colour_type, 0, 0, 0)
    Path(path).write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
                           + chunk(b"IDAT", zlib.compress(bytes(raw))) + chunk(b"IEND", b""))


SAMPLES = (np.arange(6 * 5 * 4, dtype=np.uint32).reshape(6, 5, 4) * 2741 % 65536).astype(np.uint16)
SAMPLES[0, 0] = 65535
SAMPLES[0, 1] = 257   # 8-bit reading would clip this to 1.0 or round it to 1/255


@pytest.mark.parametrize("colour_type, channels, expand", [
    (0, 1, [0, 0, 0]), (4, 2, [0, 0, 0, 1]), (2, 3, [0, 1, 2]), (6, 4, [0, 1, 2, 3])])
def test_16bit_pngs_read_at_full_precision(tmp_path, colour_type, channels, expand):
    samples = SAMPLES[..., :channels]
    assert samples.max() > 60000 and len(np.unique(samples % 256)) > 8  # low bytes matter
    path = tmp_path / "deep.png"
    png16(path, samples, colour_type)
    image = load_image(str(path), "auto")  # 16-bit is linear: no sRGB decode under auto
    expected = np.ones((6, 5, 4))
    expected[..., :len(expand)] = samples[..., expand] / 65535.0
    np.testing.assert_allclose(image, expected, rtol=0, atol=1e-7)


def test_float_tiffs_keep_their_values(tmp_path):
    values = np.array([[0.5, 3.0, 1e-4], [0.0, 250.5, 1.0]], np.float32)
    Image.fromarray(values).save(tmp_path / "float.tif")
    image = load_image(str(tmp_path / "float.tif"), "auto")
    np.testing.assert_array_equal(image[..., 0], values)
    np.testing.assert_array_equal(image[..., 2], values)
    np.testing.assert_array_equal(image[..., 3], 1.0)


def test_16bit_grey_tiffs_are_not_clipped(tmp_path):
    samples = np.array([[0, 300, 65535]], np.uint16)
    Image.fromarray(samples).save(tmp_path / "deep.tif")
    np.testing.assert_allclose(load_image(str(tmp_path / "deep.tif"), "auto")[..., 1],
                               samples / 65535.0, rtol=0, atol=1e-7)


# 8-bit images and EXRs as warpshade read them before their samples went through tables and
# straight into place: the same float32 bits are the contract.

def decoded_by_formula(path, color_space):
    with Image.open(path) as image:
        kind = "grey" if image.mode in ("1", "L", "LA", "La") else "colour"
        rgba = np.asarray(image.convert("RGBA"), np.float32) / 255.0
    if kind == "colour" and color_space != "raw" or kind == "grey" and color_space == "sRGB":
        rgba[..., :3] = srgb_to_linear(rgba[..., :3])
    return rgba.astype(np.float32)


@pytest.mark.parametrize("mode", ["RGB", "RGBA", "L", "LA", "P"])
@pytest.mark.parametrize("color_space", ["auto", "raw", "sRGB"])
def test_8bit_images_decode_as_their_formula_bit_for_bit(tmp_path, mode, color_space):
    rng = np.random.default_rng(len(mode))
    samples = rng.integers(0, 256, size=(301, 257, 4), dtype=np.uint8)  # odd sizes: SIMD tails
    samples[0, :256] = np.arange(256, dtype=np.uint8)[:, None]  # every value in every channel
    image = Image.fromarray(samples)  # (H, W, 4) uint8: RGBA
    image = image.quantize(256) if mode == "P" else image.convert(mode)
    image.save(tmp_path / "t.png")
    got = load_image(str(tmp_path / "t.png"), color_space)
    expected = decoded_by_formula(tmp_path / "t.png", color_space)
    assert got.dtype == np.float32 and got.shape == (301, 257, 4)
    np.testing.assert_array_equal(got.view(np.int32), expected.view(np.int32))


@pytest.mark.parametrize("channels", [("R", "G", "B"), ("R", "G", "B", "A"), ("Y",), ("B", "G")])
@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.uint32])
def test_exr_textures_keep_their_samples(tmp_path, channels, dtype):
    import OpenEXR
    rng = np.random.default_rng(len(channels))
    planes = {name: (rng.random((37, 41)) * 300).astype(dtype) for name in channels}
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, dict(planes)) as exr:  # it makes its values Channels
        exr.write(str(tmp_path / "t.exr"))
    names = [c for c in ("R", "G", "B") if c in planes] or sorted(planes)[:1]
    expected = np.ones((37, 41, 4), np.float32)
    for k in range(3):
        expected[..., k] = planes[names[min(k, len(names) - 1)]].astype(np.float32)
    if "A" in planes:
        expected[..., 3] = planes["A"].astype(np.float32)
    got = load_image(str(tmp_path / "t.exr"), "auto")
    np.testing.assert_array_equal(got.view(np.int32), expected.view(np.int32))


def test_a_file_that_is_no_image_warns_without_a_python_repr(tmp_path, caplog):
    from test_textures import W, H, textured_quad
    stage = textured_quad(tmp_path)
    (tmp_path / "checker.png").write_bytes(b"this is not an image")
    with caplog.at_level(logging.WARNING, logger="warpshade"):
        warpshade.render_stage(stage, warpshade.RenderSettings(resolution=(W, H), camera="/Cam"))
    messages = [r.getMessage() for r in caplog.records if "cannot be read" in r.getMessage()]
    assert len(messages) == 1
    assert "checker.png (not an image format warpshade reads (PNG, JPEG, TGA, BMP, TIFF, EXR, " \
           "HDR))" in messages[0]
    assert "<" not in messages[0] and "object at 0x" not in messages[0]


# --- the shared scene's dome -------------------------------------------------------------------

def test_the_native_default_dome_uses_its_hdr_mean():
    root = SCENES / "openusd_preview_surface_lights" / "nativeDefault.usda"
    if not root.exists():
        pytest.skip(f"{root} not present (set WARPSHADE_SHARED_SCENES)")
    decoded = load_image(str(root.parent / "StinsonBeach.hdr"), "auto")
    assert decoded.shape == (512, 1024, 4)
    stage = Usd.Stage.Open(str(root))
    scene = usd.load_scene(stage, warpshade.RenderSettings())
    assert not [n for n in scene.notes if "dome" in n]
    # The dome: colour 1, intensity 1, exposure 0: Ia is the texture's mean.
    np.testing.assert_allclose(scene.lights.ambient,
                               latlong_mean_by_quadrature(decoded[..., :3].astype(np.float64)),
                               rtol=1e-5)
