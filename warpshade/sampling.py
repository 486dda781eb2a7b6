"""Stratified sampling, for the pixel samples and the light samples alike: `count` samples on
an nx × ny grid of the unit square, sample i in cell (i mod nx, i div nx)."""
from __future__ import annotations

import math

import warp as wp


def stratification(count: int) -> tuple[int, int]:
    """Grid (nx, ny), nx·ny = count, nx the largest divisor of count not above √count."""
    nx = max(d for d in range(1, math.isqrt(count) + 1) if count % d == 0)
    return nx, count // nx


@wp.func
def stratified_point(i: int, nx: int, ny: int, x: float, y: float) -> wp.vec2:
    """The point (x, y) of the unit square moved into cell (i mod nx, i div nx) of the nx × ny
    grid: one uniform point in that cell when (x, y) is uniform."""
    return wp.vec2((float(i % nx) + x) / float(nx), (float(i / nx) + y) / float(ny))
