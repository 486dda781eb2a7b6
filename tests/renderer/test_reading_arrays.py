"""The array steps of reading a stage (warpshade/usd/geometry.py, scene.py) that replace a slower
NumPy spelling give its result bit for bit: the images must not change."""
from __future__ import annotations

import numpy as np
import pytest

from warpshade.scene import box_corners, point_bounds
from warpshade.usd import geometry


def test_point_bounds_are_numpys_axis_0_min_and_max():
    rng = np.random.default_rng(1)
    for dtype in (np.float32, np.float64):
        points = (rng.normal(size=(5000, 3)) * (1e3, 1.0, 1e-3)).astype(dtype)
        lower, upper = point_bounds(points)
        assert lower.dtype == dtype and upper.dtype == dtype
        np.testing.assert_array_equal(lower, points.min(axis=0))
        np.testing.assert_array_equal(upper, points.max(axis=0))


@pytest.mark.parametrize("dtypes", [(np.float32, np.float32), (np.float64, np.float64),
                                    (np.float32, np.float64), (float, float)])
def test_box_corners_are_meshgrids_in_its_order_and_dtype(dtypes):
    rng = np.random.default_rng(4)
    low, high = rng.normal(size=3), rng.normal(size=3) + 2.0
    lower = low.astype(dtypes[0]) if dtypes[0] is not float else list(low)
    upper = high.astype(dtypes[1]) if dtypes[1] is not float else list(high)
    expected = np.array(np.meshgrid(*zip(lower, upper))).reshape(3, -1).T
    got = box_corners(lower, upper)
    assert got.dtype == expected.dtype and got.shape == (8, 3)
    np.testing.assert_array_equal(got, expected)


def test_rows_through_a_matrix_in_blocks_are_one_product_bit_for_bit():
    rng = np.random.default_rng(2)
    rows = rng.normal(size=(3 * geometry.ROWS_PER_PRODUCT + 17, 3)) * 1e2
    matrix = np.linalg.inv(rng.normal(size=(3, 3))).T  # a transposed view, as read_mesh has
    out = geometry.rows_times(rows, matrix)
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out.view(np.int64), (rows @ matrix).view(np.int64))
    single = rows.astype(np.float32)  # float32 rows are products in float64, as with `@`
    np.testing.assert_array_equal(geometry.rows_times(single, matrix), single @ matrix)


def cage_normals_by_rows(points, counts, fvi, keep, fan):
    """The smooth cage normals spelled row by row: np.cross, then np.add.at per face and per
    vertex (geometry._cage_normals' contract)."""
    o0, o1, o2 = (points[fvi[c]] for c in fan.object_corners().T)
    face_area = np.zeros((len(counts), 3))
    np.add.at(face_area, fan.face, np.cross(o1 - o0, o2 - o0))
    rendered = keep & (fan.tris_per_face > 0)
    face_of_corner = np.repeat(np.arange(len(counts)), counts)
    used = rendered[face_of_corner]
    vertex_sum = np.zeros((len(points), 3))  # unused points, and empty sums, stay +0
    np.add.at(vertex_sum, fvi[used], face_area[face_of_corner[used]])
    return geometry._normalize_rows(vertex_sum)[0]


@pytest.mark.parametrize("sides", [(3,), (4,), (3, 4, 5, 6), (1, 2, 3, 4, 7)])
@pytest.mark.parametrize("left_handed", [False, True])
def test_cage_normals_are_the_row_by_row_sums_bit_for_bit(sides, left_handed):
    rng = np.random.default_rng(len(sides) * 2 + left_handed)
    points = rng.normal(size=(900, 3)) * 10.0 ** rng.integers(-4, 4, size=(900, 1))
    points[::7] = points[3]  # coincident points: zero-area triangles, zero sums
    counts = rng.choice(sides, size=1200).astype(np.int32)
    fvi = rng.integers(0, 850, size=int(counts.sum())).astype(np.int32)  # points 850+ unused
    keep = counts >= 3
    keep[rng.random(len(counts)) < 0.1] = False  # holes
    for kept in (keep, counts >= 3):
        fan = geometry._Fan(counts, fvi, kept, left_handed)
        got = geometry._cage_normals(points, counts, fvi, kept, fan)
        expected = cage_normals_by_rows(points, counts, fvi, kept, fan)
        assert got.dtype == np.float64 and got.shape == points.shape
        np.testing.assert_array_equal(got.view(np.int64), expected.view(np.int64))
