"""The array steps of reading a stage (warpshade/usd/geometry.py, scene.py) that replace a slower
NumPy spelling give its result bit for bit: the images must not change."""
from __future__ import annotations

import numpy as np

from warpshade.scene import point_bounds
from warpshade.usd import geometry


def test_point_bounds_are_numpys_axis_0_min_and_max():
    rng = np.random.default_rng(1)
    for dtype in (np.float32, np.float64):
        points = (rng.normal(size=(5000, 3)) * (1e3, 1.0, 1e-3)).astype(dtype)
        lower, upper = point_bounds(points)
        assert lower.dtype == dtype and upper.dtype == dtype
        np.testing.assert_array_equal(lower, points.min(axis=0))
        np.testing.assert_array_equal(upper, points.max(axis=0))


def test_rows_through_a_matrix_in_blocks_are_one_product_bit_for_bit():
    rng = np.random.default_rng(2)
    rows = rng.normal(size=(3 * geometry.ROWS_PER_PRODUCT + 17, 3)) * 1e2
    matrix = np.linalg.inv(rng.normal(size=(3, 3))).T  # a transposed view, as read_mesh has
    out = geometry.rows_times(rows, matrix)
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out.view(np.int64), (rows @ matrix).view(np.int64))
    single = rows.astype(np.float32)  # float32 rows are products in float64, as with `@`
    np.testing.assert_array_equal(geometry.rows_times(single, matrix), single @ matrix)


def test_row_sums_are_np_add_at_bit_for_bit():
    rng = np.random.default_rng(3)
    index = rng.integers(0, 700, size=20000)
    rows = rng.normal(size=(20000, 3)) * 10.0 ** rng.integers(-6, 6, size=(20000, 1))
    rows[::5] = -0.0
    expected = np.zeros((800, 3))  # bins past the last index, and empty ones, stay +0
    np.add.at(expected, index, rows)
    summed = geometry._sum_rows(index, rows, 800)
    np.testing.assert_array_equal(summed.view(np.int64), expected.view(np.int64))
