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
           params: wp.array(dtype=wp.vec4), origin: wp.array(dtype=wp.vec3),
           direction: wp.array(dtype=wp.vec3), t_out: wp.array(dtype=wp.float32),
           n_out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    t = intersect_shape(kind[i], object_from_world[i], params[i], origin[i], direction[i], 0.0,
                        MISS)
    t_out[i] = t
    if t < MISS:
        n_out[i] = shape_normal(kind[i], object_from_world[i], params[i], origin[i],
                                direction[i], t)


def trace(cases):
    """cases: (kind, world_from_object, params (a number or up to 4), origin, direction) →
    (t, world normal) per case."""
    runtime.init()
    count = len(cases)
    arrays = [wp.array(np.array([c[0] for c in cases], np.int32), dtype=wp.int32),
              wp.array(np.array([np.linalg.inv(c[1]) for c in cases], np.float32),
                       dtype=wp.mat44),
              wp.array(np.array([_params(c[2]) for c in cases], np.float32), dtype=wp.vec4),
              wp.array(np.array([c[3] for c in cases], np.float32), dtype=wp.vec3),
              wp.array(np.array([np.asarray(c[4]) / np.linalg.norm(c[4]) for c in cases],
                                np.float32), dtype=wp.vec3)]
    t = wp.zeros(count, dtype=wp.float32)
    n = wp.zeros(count, dtype=wp.vec3)
    wp.launch(_trace, dim=count, inputs=arrays + [t, n])
    return t.numpy(), n.numpy()


def _params(p):
    p = list(np.atleast_1d(p))
    return p + [0.0] * (4 - len(p))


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
    assert sorted(kinds) == sorted({scene.SHAPE_SPHERE, scene.SHAPE_CUBE, scene.SHAPE_CYLINDER,
                                    scene.SHAPE_CAPSULE, scene.SHAPE_PLANE})
    for shape in shapes.SHAPES:
        assert callable(shape.intersect) and callable(shape.normal) and callable(shape.bounds)


def test_the_kernel_dispatches_every_registered_shape():
    # Straight down onto each shape's top at the object origin: the hit is where its own box
    # says its top is, the normal up (the dispatch names each shape's functions).
    params = (1.0, 1.0, 1.0, 1.0)
    cases = [(shape.KIND, np.eye(4), params, (0, 0, 10), (0, 0, -1)) for shape in shapes.SHAPES]
    t, n = trace(cases)
    tops = [shapes.object_bounds(shape.KIND, params)[1][2] for shape in shapes.SHAPES]
    np.testing.assert_allclose(t, 10.0 - np.array(tops), atol=1e-3)
    np.testing.assert_allclose(n, [[0, 0, 1]] * len(cases), atol=1e-6)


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
                                 wp.vec4(2.0, 0.0, 0.0, 0.0), wp.vec3(0.0, 0.0, -7.0), wp.vec3(0.0, 0.0, 1.0), t_min,
                                 MISS)

    out = wp.zeros(1, dtype=wp.float32)
    wp.launch(first, dim=1, inputs=[t_min, out])
    assert out.numpy()[0] == expected


def test_cylinder_cone_and_frustum_hits_and_normals_in_closed_form():
    """One shape, the truncated cone (bottom, top, half height): a cylinder, a cone (apex at
    +Z), a frustum; sides, flat caps, an exit from inside, a miss past the end."""
    k = scene.SHAPE_CYLINDER
    cylinder, cone, frustum = (1.0, 1.0, 1.0), (1.0, 0.0, 1.0), (1.0, 0.5, 1.0)
    t, n = trace([
        (k, np.eye(4), cylinder, (0, 0, 5), (0, 0, -1)),        # the top cap
        (k, np.eye(4), cylinder, (5, 0, 0.5), (-1, 0, 0)),      # the side
        (k, np.eye(4), cylinder, (5, 0, 2), (-1, 0, 0)),        # past the top: a miss
        (k, np.eye(4), cylinder, (0, 0, 0), (0, 1, 0)),         # from inside: the exit
        (k, translate(0, 0, 1) @ scale(1, 1, 3), cylinder, (0, 0, 10), (0, 0, -1)),  # stretched
        (k, np.eye(4), cone, (5, 0, 0), (-1, 0, 0)),            # the side, r(0) = 0.5
        (k, np.eye(4), cone, (0.5, 0, 5), (0, 0, -1)),          # down onto the side
        (k, np.eye(4), cone, (0.5, 0, -5), (0, 0, 1)),          # up onto the base
        (k, np.eye(4), cone, (0.2, 0, 1.5), (0, 0, -1)),        # above the apex, onto the side at z = 0.6
        (k, np.eye(4), frustum, (5, 0, 0), (-1, 0, 0)),         # r(0) = 0.75
        (k, np.eye(4), frustum, (0, 0, 5), (0, 0, -1)),         # the smaller top cap
        (k, np.eye(4), frustum, (0.9, 0, 5), (0, 0, -1)),       # beside the top cap: the side at z = −0.6
    ])
    np.testing.assert_allclose(t, [4.0, 4.0, MISS, 1.0, 6.0, 4.5, 5.0, 4.0, 1.5 - 0.6,
                                   4.25, 4.0, 5.0 + 0.6], rtol=1e-6)
    cone_side = np.array([2.0, 0.0, 1.0]) / math.sqrt(5.0)       # ∝ (1, 0, −b), b = −1/2
    frustum_side = np.array([4.0, 0.0, 1.0]) / math.sqrt(17.0)   # b = −1/4
    hit = t < MISS
    np.testing.assert_allclose(n[hit], [[0, 0, 1], [1, 0, 0], [0, 1, 0], [0, 0, 1], cone_side,
                                        cone_side, [0, 0, -1], cone_side, frustum_side,
                                        [0, 0, 1], frustum_side], atol=1e-6)


def test_capsule_hits_and_normals_in_closed_form():
    """Spheres joined by the cone tangent to both: a capsule (0.5, 0.5, 0.5) and a cone-sphere
    (1, 0.5, 1), whose tangent line ρ·cos α + z·sin α = 0.75 (sin α = 1/4) touches the bottom
    sphere at z = −0.75, above its equator: at z = −0.9 the surface is still that sphere."""
    k = scene.SHAPE_CAPSULE
    capsule, cone_sphere = (0.5, 0.5, 0.5), (1.0, 0.5, 1.0)
    cos_a = math.sqrt(1.0 - 1.0 / 16.0)
    t, n = trace([
        (k, np.eye(4), capsule, (5, 0, 0), (-1, 0, 0)),          # the cylinder
        (k, np.eye(4), capsule, (0, 0, 5), (0, 0, -1)),          # the top sphere's pole
        (k, np.eye(4), capsule, (0.3, 0, 5), (0, 0, -1)),        # the top sphere, z = 0.9
        (k, np.eye(4), capsule, (0.6, 0, 5), (0, 0, -1)),        # beside it: a miss
        (k, np.eye(4), cone_sphere, (0, 0, -5), (0, 0, 1)),      # the bottom pole, z = −2
        (k, np.eye(4), cone_sphere, (5, 0, 0), (-1, 0, 0)),      # the cone
        (k, np.eye(4), cone_sphere, (5, 0, -1.5), (-1, 0, 0)),   # the bottom sphere
        (k, np.eye(4), cone_sphere, (5, 0, -0.9), (-1, 0, 0)),   # the sphere above its equator
        (k, np.eye(4), cone_sphere, (0, 0, 0), (0, 0, 1)),       # from inside: the top pole, z = 1.5
    ])
    rho_09 = math.sqrt(1.0 - 0.01)
    np.testing.assert_allclose(t, [4.5, 4.0, 4.1, MISS, 3.0, 5.0 - 0.75 / cos_a,
                                   5.0 - math.sqrt(0.75), 5.0 - rho_09, 1.5], rtol=1e-6)
    hit = t < MISS
    np.testing.assert_allclose(n[hit], [[1, 0, 0], [0, 0, 1], [0.6, 0, 0.8], [0, 0, -1],
                                        [cos_a, 0, 0.25], [math.sqrt(0.75), 0, -0.5],
                                        [rho_09, 0, 0.1], [0, 0, 1]], atol=1e-6)


def test_plane_hits_and_normals_in_closed_form():
    """The rectangle |x| ≤ 2, |y| ≤ 1 in z = 0, its normal +Z from either side (the sides are
    the surface record's), missed beside it and by a ray in its plane."""
    k = scene.SHAPE_PLANE
    rect = (2.0, 1.0)
    t, n = trace([
        (k, np.eye(4), rect, (1.5, 0.5, 5), (0, 0, -1)),
        (k, np.eye(4), rect, (1.5, 1.5, 5), (0, 0, -1)),       # beside it
        (k, np.eye(4), rect, (0, 0, -3), (0, 0, 1)),           # from behind
        (k, np.eye(4), rect, (-5, 0, 0), (1, 0, 0)),           # in its plane
        (k, rotate_z(90) @ scale(1, 1, 5), rect, (0.5, 1.5, 2), (0, 0, -1)),  # turned
    ])
    np.testing.assert_allclose(t, [5.0, MISS, 3.0, MISS, 2.0], rtol=1e-6)
    np.testing.assert_allclose(n[[0, 2, 4]], [[0, 0, 1]] * 3, atol=1e-6)


def test_shape_bounds_enclose_every_hit_under_any_transform():
    """The world box of each shape (its object box through the matrix) holds every point that
    rays from all around hit, under a random rotation, shear and scale."""
    from warpshade.usd.shapes import ShapePart, shape_world_bounds
    rng = np.random.default_rng(7)
    params = {scene.SHAPE_SPHERE: (0.7,), scene.SHAPE_CUBE: (0.5,),
              scene.SHAPE_CYLINDER: (0.4, 0.9, 0.6), scene.SHAPE_CAPSULE: (0.5, 0.2, 0.4),
              scene.SHAPE_PLANE: (0.6, 0.3)}
    for kind, p in params.items():
        m = np.eye(4)
        m[:3, :3] = rng.normal(size=(3, 3))
        m[:3, 3] = rng.normal(size=3)
        part = ShapePart(kind=kind, world_from_object=m, params=tuple(_params(p)), material=0,
                         double_sided=False)
        lower, upper = shape_world_bounds(part)
        centre = m[:3, 3]
        directions = rng.normal(size=(400, 3))
        origins = centre + 50.0 * directions / np.linalg.norm(directions, axis=1)[:, None]
        targets = centre + 0.3 * rng.normal(size=(400, 3))
        t, _ = trace([(kind, m, p, o, g - o) for o, g in zip(origins, targets)])
        hit = t < MISS
        unit = (targets - origins) / np.linalg.norm(targets - origins, axis=1)[:, None]
        points = origins[hit] + t[hit, None] * unit[hit]
        assert hit.sum() > 100
        slack = 1e-4 * np.abs(upper - lower).max()
        assert np.all(points >= lower - slack) and np.all(points <= upper + slack), kind
