"""The analytic shapes behind one interface (warpshade/shapes/): every registered shape is hit
where its closed form says, with its outward normal taken to world space by the inverse
transpose, under translation, rotation and non-uniform scale."""
from __future__ import annotations

import math

import numpy as np
import pytest
import warp as wp

from warpshade import runtime, scene, shapes
from warpshade.shapes import intersect_shape, shape_normal

MISS = 1.0e30


@wp.kernel(enable_backward=False)
def _trace(kind: wp.array(dtype=wp.int32), object_from_world: wp.array(dtype=wp.mat44),
           size: wp.array(dtype=wp.float32), origin: wp.array(dtype=wp.vec3),
           direction: wp.array(dtype=wp.vec3), t_out: wp.array(dtype=wp.float32),
           n_out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    t = intersect_shape(kind[i], object_from_world[i], size[i], origin[i], direction[i], 0.0,
                        MISS)
    t_out[i] = t
    if t < MISS:
        n_out[i] = shape_normal(kind[i], object_from_world[i], size[i], origin[i],
                                direction[i], t)


def trace(cases):
    """cases: (kind, world_from_object, size, origin, direction) → (t, world normal) per case."""
    runtime.init()
    count = len(cases)
    arrays = [wp.array(np.array([c[0] for c in cases], np.int32), dtype=wp.int32),
              wp.array(np.array([np.linalg.inv(c[1]) for c in cases], np.float32),
                       dtype=wp.mat44),
              wp.array(np.array([c[2] for c in cases], np.float32), dtype=wp.float32),
              wp.array(np.array([c[3] for c in cases], np.float32), dtype=wp.vec3),
              wp.array(np.array([np.asarray(c[4]) / np.linalg.norm(c[4]) for c in cases],
                                np.float32), dtype=wp.vec3)]
    t = wp.zeros(count, dtype=wp.float32)
    n = wp.zeros(count, dtype=wp.vec3)
    wp.launch(_trace, dim=count, inputs=arrays + [t, n])
    return t.numpy(), n.numpy()


def translate(x, y, z):
    m = np.eye(4)
    m[:3, 3] = (x, y, z)
    return m


def rotate_z(degrees):
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    return m


def scale(x, y, z):
    return np.diag([x, y, z, 1.0])


def test_every_shape_kind_is_registered_once_with_its_interface():
    kinds = [shape.KIND for shape in shapes.SHAPES]
    assert sorted(kinds) == sorted({scene.SHAPE_SPHERE, scene.SHAPE_CUBE})
    for shape in shapes.SHAPES:
        assert callable(shape.intersect) and callable(shape.normal)


def test_sphere_hits_and_normals_in_closed_form():
    s = scene.SHAPE_SPHERE
    r = math.sqrt(0.5)  # the ellipsoid x²/4 + y² + z² = 1 at x = √2
    t, n = trace([
        (s, translate(1, 2, 3), 2.0, (1, 2, -7), (0, 0, 1)),        # from outside
        (s, translate(1, 2, 3), 2.0, (1, 2, 3), (1, 0, 0)),         # from the centre: the exit
        (s, translate(1, 2, 3), 2.0, (1, 2, -7), (0, 0, -1)),       # pointing away: a miss
        (s, scale(2, 1, 1), 1.0, (math.sqrt(2), 5, 0), (0, -1, 0)),  # an ellipsoid
    ])
    np.testing.assert_allclose(t[:2], [8.0, 2.0], rtol=1e-6)
    assert t[2] == MISS
    np.testing.assert_allclose(t[3], 5.0 - r, rtol=1e-6)
    # The ellipsoid's normal ∝ ∇(x²/4 + y² + z²) = (x/2, 2y, 2z), not the scaled sphere normal.
    gradient = np.array([math.sqrt(2) / 2.0, 2.0 * r, 0.0])
    np.testing.assert_allclose(n[[0, 1, 3]], [[0, 0, -1], [1, 0, 0],
                                              gradient / np.linalg.norm(gradient)], atol=1e-6)


def test_cube_hits_and_normals_in_closed_form():
    c = scene.SHAPE_CUBE
    far = 6.0
    diagonal = np.array([1.0, 1.0, 0.0]) / math.sqrt(2.0)
    t, n = trace([
        (c, translate(0, 0, -4), 1.5, (0, 0, 0), (0, 0, -1)),       # from outside
        (c, translate(0, 0, -4), 1.5, (0, 0, -4), (0, 1, 0)),       # from the centre: the exit
        (c, rotate_z(45), 1.0, far * diagonal, -diagonal),          # a rotated face
        (c, translate(0, 0, -4) @ scale(1, 1, 3), 1.0, (0, 0, 0), (0, 0, -1)),  # a box
        (c, translate(0, 0, -4), 1.5, (0, 3, 0), (0, 0, -1)),       # beside it: a miss
    ])
    np.testing.assert_allclose(t[:4], [2.5, 1.5, far - 1.0, 1.0], rtol=1e-6)
    assert t[4] == MISS
    np.testing.assert_allclose(n[:4], [[0, 0, 1], [0, 1, 0], diagonal, [0, 0, 1]], atol=1e-6)


@pytest.mark.parametrize("t_min, expected", [(0.0, 8.0), (8.5, 12.0)])
def test_the_range_starts_after_t_min(t_min, expected):
    """t_min past the entry leaves the exit (a shadow ray from inside)."""
    runtime.init()

    @wp.kernel(enable_backward=False)
    def first(t_min: float, out: wp.array(dtype=wp.float32)):
        out[0] = intersect_shape(scene.SHAPE_SPHERE, wp.mat44(1.0, 0.0, 0.0, 0.0,
                                                              0.0, 1.0, 0.0, 0.0,
                                                              0.0, 0.0, 1.0, -3.0,
                                                              0.0, 0.0, 0.0, 1.0),
                                 2.0, wp.vec3(0.0, 0.0, -7.0), wp.vec3(0.0, 0.0, 1.0), t_min,
                                 MISS)

    out = wp.zeros(1, dtype=wp.float32)
    wp.launch(first, dim=1, inputs=[t_min, out])
    assert out.numpy()[0] == expected
