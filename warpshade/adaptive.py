"""Adaptive sampling: which pixels take more samples (docs/contract.md, "Adaptive sampling").

A frame renders in passes. The first gives every pixel `FIRST_SAMPLES` samples; each later
pass doubles the samples of the pixels still uncertain, up to the frame's `spp`. A pixel of n
samples is uncertain when the standard error of its mean (R, G, B averaged, and alpha), σ/√n,
is above target · √(n / FIRST_SAMPLES): the target itself after the first pass, twice it at
16 samples, four times at 64. That is σ/n above target/2 — a pixel goes on while one more
sample takes off more squared error, about σ²/n², than a bar the same for every pixel — so
the samples of the frame fall as n ∝ σ, the split that makes the image's mean squared error
least for their number (a pixel σ times as noisy takes σ times the samples, not σ² times).
A pixel is also refined when a neighbour of it is uncertain (a 3 × 3 dilation: an edge that a
pixel's samples missed is caught through the neighbour whose samples straddle it), and after
the first pass when its mean differs from a neighbour's by more than CONTRAST × the target (an
edge along its side). A pixel's samples are always the first k of the uniform `spp` render's
(the same jitter, the same progressive strata, the same order), so a pixel that takes all
`spp` is bit for bit the uniform one's.
"""
from __future__ import annotations

import math

import numpy as np

from .sampling import stratified_prefixes

# Samples of the first pass: the four quadrants of the pixel (for spp a power of two), the
# fewest that give a variance and see an edge crossing the pixel.
FIRST_SAMPLES = 4
# After the first pass a pixel is also refined when its mean differs from a neighbour's by more
# than CONTRAST × the target: an edge along its side, of which a sliver up to about 1/CONTRAST
# of the pixel can lie inside it unseen by all of the first samples.
CONTRAST = 8.0


def passes(spp: int) -> list[int]:
    """The sample counts a pixel can stop at: the first of `stratified_prefixes(spp)` at
    least FIRST_SAMPLES (or spp), then each the first at least twice the one before; the
    last is spp. For 64: 4, 8, 16, 32, 64."""
    prefixes = stratified_prefixes(spp)
    counts = [next(p for p in prefixes if p >= min(FIRST_SAMPLES, spp))]
    while counts[-1] < spp:
        counts.append(next(p for p in prefixes if p >= 2 * counts[-1]))
    return counts


def standard_error(sums: np.ndarray, squares: np.ndarray, count: int) -> np.ndarray:
    """Per pixel, the standard error of the mean of `count` samples: √((mean of the R, G, B
    sample variances + the alpha sample variance) / count). `sums` (..., 4) are the RGBA
    sums, `squares` (...) the sums of r² + g² + b²; alpha per sample is 0 or 1, so its sum of
    squares is its sum."""
    n = float(count)
    rgb = sums[..., :3].astype(np.float64)
    alpha = sums[..., 3].astype(np.float64)
    rgb_spread = squares.astype(np.float64) - (rgb * rgb).sum(axis=-1) / n
    alpha_spread = alpha - alpha * alpha / n
    variance = np.maximum(rgb_spread / 3.0 + alpha_spread, 0.0) / (n - 1.0)
    return np.sqrt(variance / n)


def dilate(mask: np.ndarray) -> np.ndarray:
    """`mask` (H, W) grown by one pixel in all eight directions."""
    grown = mask.copy()
    grown[1:] |= mask[:-1]
    grown[:-1] |= mask[1:]
    rows = grown.copy()
    grown[:, 1:] |= rows[:, :-1]
    grown[:, :-1] |= rows[:, 1:]
    return grown


def contrast(sums: np.ndarray, count: int) -> np.ndarray:
    """Per pixel, the largest difference of its mean (any of R, G, B, A) from a 4-neighbour's,
    for pixels of `count` samples each."""
    mean = sums.astype(np.float64) / float(count)
    step = np.zeros(mean.shape[:2])
    dy = np.abs(mean[1:] - mean[:-1]).max(axis=-1)
    dx = np.abs(mean[:, 1:] - mean[:, :-1]).max(axis=-1)
    step[1:] = np.maximum(step[1:], dy)
    step[:-1] = np.maximum(step[:-1], dy)
    step[:, 1:] = np.maximum(step[:, 1:], dx)
    step[:, :-1] = np.maximum(step[:, :-1], dx)
    return step


def refine(sums: np.ndarray, squares: np.ndarray, counts: np.ndarray, count: int,
           target: float, first: bool = False) -> np.ndarray:
    """The pixels (H, W bool) of those holding `count` samples (`counts` == count) that the
    next pass samples: uncertain (standard error above `target` · √(count / FIRST_SAMPLES))
    or next to one that is; after
    the first pass (`first`) also those differing from a neighbour by more than
    CONTRAST × `target` (an edge along the pixel's side that its first samples all missed)."""
    holding = counts == count
    allowed = target * math.sqrt(count / FIRST_SAMPLES)
    uncertain = dilate(holding & (standard_error(sums, squares, count) > allowed))
    if first:
        uncertain |= contrast(sums, count) > CONTRAST * target
    return uncertain & holding
