"""Adaptive sampling (docs/contract.md, "Adaptive sampling"): a pixel's samples are the first
k of the uniform render's, a pixel that takes them all equals the uniform render bit for bit,
flat regions stay at the first pass, edges are refined, and the result depends on neither the
thread count nor the tiles."""
from __future__ import annotations

import numpy as np
import pytest
import warp as wp

import warpshade
from stages import half_plane_stage, ortho_pixel_points
from warpshade import adaptive
from warpshade.sampling import digit_table, progressive_cell, stratification, \
    stratified_prefixes

W, H = 40, 30


def render(stage, **settings) -> warpshade.RenderResult:
    return warpshade.render_stage(stage, warpshade.RenderSettings(
        resolution=(W, H), camera="/Cam", **settings))


def edge_column() -> int:
    x, _ = ortho_pixel_points(W, H)
    return int(np.argmin(np.abs(x[0] - 0.05)))


def test_passes_double_the_samples_on_stratified_prefixes():
    assert adaptive.passes(64) == [4, 8, 16, 32, 64]
    assert adaptive.passes(256) == [4, 8, 16, 32, 64, 128, 256]
    assert adaptive.passes(12) == [6, 12]   # prefixes 1, 2, 6, 12 (3 x 4 grid)
    assert adaptive.passes(2) == [2]
    assert adaptive.passes(1) == [1]
    assert stratified_prefixes(9) == [1, 3, 9]


@wp.kernel
def _cells(digits: wp.array(dtype=wp.vec3i), keys: wp.array(dtype=wp.uint32),
           out: wp.array2d(dtype=int)):
    k, s = wp.tid()
    out[k, s] = progressive_cell(digits, keys[k], s)


def cells(count: int, pixels: int = 256) -> np.ndarray:
    """(pixels, count) cells of each sample, for `pixels` different pixel keys."""
    keys = wp.array((np.arange(pixels, dtype=np.uint64) * 2654435761 % 2**32).astype(np.uint32),
                    dtype=wp.uint32,
                    device="cpu")
    out = wp.zeros((pixels, count), dtype=int, device="cpu")
    wp.launch(_cells, dim=(pixels, count), device="cpu",
              inputs=[wp.array(digit_table(count), dtype=wp.vec3i, device="cpu"), keys, out])
    return out.numpy()


@pytest.mark.parametrize("count", [4, 12, 16, 64])
def test_the_sample_order_is_a_permutation_stratified_at_every_prefix(count):
    nx, ny = stratification(count)
    found = cells(count)
    assert (np.sort(found, axis=1) == np.arange(count)).all()  # every cell once
    x, y = found % nx, found // nx
    for used, p in enumerate(stratified_prefixes(count)):
        # The coarse grid of p cells: the `used` leading digits of x and y.
        bases = digit_table(count)[:used]
        px = int(np.prod([base for axis, base, _ in bases if axis == 0]))
        py = p // px
        coarse = (y[:, :p] // (ny // py)) * px + x[:, :p] // (nx // px)
        assert (np.sort(coarse, axis=1) == np.arange(p)).all(), p


def test_the_first_sample_is_scrambled_over_the_pixel():
    # Unscrambled, sample 0 would sit in cell 0 of every pixel: the first pass's mean biased.
    first = cells(64, pixels=4096)[:, 0]
    assert len(np.unique(first)) == 64


def test_a_pixel_that_takes_every_sample_equals_the_uniform_render():
    stage = half_plane_stage(ball=True)
    uniform = render(stage, spp=64)
    result = render(stage, spp=64, adaptive=0.01)
    full = result.samples == 64
    assert full.sum() >= 100 and (result.samples == 4).sum() >= 500
    np.testing.assert_array_equal(result.image[full], uniform.image[full])
    assert (uniform.samples == 64).all()


def test_aovs_average_each_pixels_own_samples():
    stage = half_plane_stage(ball=True)
    aovs = ("depth", "normal", "primId")
    uniform = render(stage, spp=16, aovs=aovs)
    result = render(stage, spp=16, adaptive=0.01, aovs=aovs)
    full = result.samples == 16
    assert 0 < full.sum() < W * H
    for name in aovs:
        np.testing.assert_array_equal(result.aovs[name][full], uniform.aovs[name][full])
    np.testing.assert_array_equal(result.aovs["primId"], uniform.aovs["primId"])  # sample 0
    flat = (result.samples == 4) & (result.image[..., 3] == 1.0)
    # The quad at z = 0 seen from z = 10: every sample's depth is 10.
    on_quad = flat & (uniform.aovs["primId"] == uniform.aovs["primId"][0, 0])
    np.testing.assert_allclose(result.aovs["depth"][on_quad], 10.0, rtol=1e-6)


def test_flat_regions_stay_at_the_first_pass_and_the_edge_is_refined():
    col = edge_column()
    result = render(half_plane_stage(), spp=64, adaptive=0.01)
    samples = result.samples
    # The edge column (half covered) and, by the dilation, its neighbours take every sample.
    assert (samples[:, col - 1:col + 2] == 64).all()
    assert (samples[:, :col - 1] == 4).all() and (samples[:, col + 2:] == 4).all()
    np.testing.assert_allclose(result.image[:, col, 3], 0.5, atol=1e-6)  # 8 x 8 strata
    lit = result.image[:, :col - 1]
    np.testing.assert_allclose(lit[..., :3], 0.18, rtol=1e-6)
    np.testing.assert_array_equal(lit[..., 3], 1.0)


@pytest.mark.parametrize("spp", [16, 64])
def test_the_first_pass_holds_a_sample_in_each_quadrant(spp):
    # A target no standard error reaches: every pixel stops after the first pass, 4 samples,
    # one per quadrant: two each side of the edge through the pixels' middle.
    col = edge_column()
    result = render(half_plane_stage(), spp=spp, adaptive=10.0)
    assert (result.samples == 4).all()
    np.testing.assert_array_equal(result.image[:, col, 3], 0.5)


def test_same_seed_same_image_for_any_threads_and_tiles_and_another_seed_differs():
    stage = half_plane_stage(ball=True)
    runs = [render(stage, spp=32, adaptive=0.01, seed=5, threads=t, tile_rows=r)
            for t, r in ((1, 16), (2, 16), (2, 1), (2, 7))]
    for run in runs[1:]:
        np.testing.assert_array_equal(run.image, runs[0].image)
        np.testing.assert_array_equal(run.samples, runs[0].samples)
    other = render(stage, spp=32, adaptive=0.01, seed=6)
    assert np.any(other.image != runs[0].image)


@pytest.mark.parametrize("value", [0, -0.5, float("nan"), "0.01", True])
def test_a_bad_target_is_named_by_its_field(value):
    with pytest.raises(warpshade.SettingsError) as error:
        warpshade.RenderSettings(adaptive=value)
    assert error.value.field == "adaptive"
