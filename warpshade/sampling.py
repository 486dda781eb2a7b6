"""Stratified sampling, for the pixel samples and the light samples alike: `count` samples on
an nx × ny grid of the unit square, sample i in cell (i mod nx, i div nx).

Pixel samples visit the cells in a progressive order (`progressive_cell`): the first k of a
pixel's N samples are spread over the pixel, not packed in its top rows, so that adaptive
sampling (docs/contract.md, "Adaptive sampling") can stop a pixel after any of its
`stratified_prefixes` and still hold one sample in each cell of a coarser grid, each sample
uniform over the pixel.
"""
from __future__ import annotations

import math

import numpy as np
import warp as wp


def stratification(count: int) -> tuple[int, int]:
    """Grid (nx, ny), nx·ny = count, nx the largest divisor of count not above √count."""
    nx = max(d for d in range(1, math.isqrt(count) + 1) if count % d == 0)
    return nx, count // nx


def _digits(count: int) -> list[tuple[int, int, int]]:
    """The mixed-radix digits of a sample index, least significant first, as (axis, base,
    place): each digit is the next most significant digit of the cell's x (axis 0) or y
    (axis 1), taken from the axis with more cells left to split (y on a tie), in that axis'
    smallest prime factor."""
    left = list(stratification(count))
    digits = []
    while left[0] * left[1] > 1:
        axis = 1 if left[1] >= left[0] else 0
        base = next(p for p in range(2, left[axis] + 1) if left[axis] % p == 0)
        left[axis] //= base
        digits.append((axis, base, left[axis]))
    return digits


def digit_table(count: int) -> np.ndarray:
    """int32 (digits, 3): `_digits(count)` as rows (axis, base, place), for `progressive_cell`."""
    return np.array(_digits(count) or [(0, 1, 0)], dtype=np.int32).reshape(-1, 3)


def stratified_prefixes(count: int) -> list[int]:
    """The sample counts after which a pixel's samples are stratified over a coarser grid
    (the products of `progressive_cell`'s digit bases): 1, 2, 4, … for a power of two,
    1, 3, 9 for 9, 1, 2, 6, 12 for 12; always ends with `count`."""
    prefixes = [1]
    for _, base, _ in _digits(count):
        prefixes.append(prefixes[-1] * base)
    return prefixes


@wp.func
def stratified_point(i: int, nx: int, ny: int, x: float, y: float) -> wp.vec2:
    """The point (x, y) of the unit square moved into cell (i mod nx, i div nx) of the nx × ny
    grid: one uniform point in that cell when (x, y) is uniform."""
    return wp.vec2((float(i % nx) + x) / float(nx), (float(i / nx) + y) / float(ny))


@wp.func
def progressive_cell(digits: wp.array(dtype=wp.vec3i), key: wp.uint32, s: int) -> int:
    """The grid cell (row-major, y·nx + x, as `stratified_point` takes it) of pixel sample `s`
    for the grid of `digit_table`: s's mixed-radix digits, least significant first, each the
    next most significant digit of the cell's x or y, and each shifted (mod its base) by a
    random number keyed by `key` (the pixel's), the digit and the digits below it (a nested
    scramble, as Owen's). Over s = 0 .. N − 1 a bijection onto the N cells; the first p
    samples, p of `stratified_prefixes`, lie one in each cell of a grid of p cells, and each
    sample's cell is uniform over the grid, so any prefix's mean is unbiased."""
    rest = s
    low = int(0)    # s mod (the product of the bases so far)
    below = int(1)  # that product
    x = int(0)
    y = int(0)
    nx = int(1)
    for j in range(digits.shape[0]):
        axis = digits[j][0]
        base = digits[j][1]
        place = digits[j][2]
        d = rest % base
        rest = rest / base
        state = wp.rand_init(int(key) + j, low)
        shifted = (d + wp.randi(state, 0, base)) % base
        if axis == 0:
            x += shifted * place
            nx *= base
        else:
            y += shifted * place
        low += d * below
        below *= base
    return y * nx + x


@wp.func
def pixel_sample(state: wp.uint32, key: wp.uint32, digits: wp.array(dtype=wp.vec3i), s: int,
                 stratified: int, nx: int, ny: int):
    """Pixel sample `s`'s position in the pixel, in [0, 1)², and the pixel's random state
    after it: two draws from `state`, moved into the sample's cell of the nx × ny grid
    (`progressive_cell`, scrambled by the pixel's `key`) when `stratified` is not 0. Every
    jittered camera ray's position is made here (render's tile and camera packets alike)."""
    x = wp.randf(state)
    y = wp.randf(state)
    if stratified != 0:
        cell = stratified_point(progressive_cell(digits, key, s), nx, ny, x, y)
        x = cell[0]
        y = cell[1]
    return wp.vec2(x, y), state
