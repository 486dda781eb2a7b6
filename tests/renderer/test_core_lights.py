"""The light-sample record (warpshade/lights.py): what each light answers the shading loop.
Classic lights are delta lights (weight Is, the cosine left to the term, no falloff); physical
samples carry E_i/(π·samples), so that a light's samples sum to E/π, its irradiance in closed
form."""
from __future__ import annotations

import math

import numpy as np
import warp as wp

from warpshade import runtime
from warpshade.lights import (LightData, light_data, sample_classic, sample_physical)
from warpshade.sampling import stratification
from warpshade.scene import LIGHT_DISK, LIGHT_DISTANT, LIGHT_POINT, LIGHT_RECT, LIGHT_SPHERE, \
    Lights

SEED = 12


def _kernel(sampler):
    @wp.kernel(module="unique", enable_backward=False)
    def sample(lights: LightData, k: int, p: wp.array(dtype=wp.vec3),
               n: wp.array(dtype=wp.vec3), u: wp.array(dtype=wp.vec2),
               direction: wp.array(dtype=wp.vec3), end: wp.array(dtype=wp.vec3),
               bounded: wp.array(dtype=wp.int32), weight: wp.array(dtype=wp.vec3),
               cosine: wp.array(dtype=wp.float32)):
        i = wp.tid()
        s = sampler(lights, k, p[i], n[i], u[i])
        direction[i] = s.direction
        end[i] = s.end
        bounded[i] = s.bounded
        weight[i] = s.weight
        cosine[i] = s.cosine

    return sample


_SAMPLERS = {}


def sample(lights: Lights, k, p, n, u=None):
    """Light k's samples at points p (N, 3) of normals n, at u (N, 2): a dict of NumPy arrays."""
    runtime.init()
    physical = lights.physical
    if physical not in _SAMPLERS:
        _SAMPLERS[physical] = _kernel(sample_physical if physical else sample_classic)
    p = np.atleast_2d(np.asarray(p, np.float32))
    count = len(p)
    n = np.broadcast_to(np.asarray(n, np.float32), (count, 3))
    u = np.full((count, 2), 0.5, np.float32) if u is None else np.asarray(u, np.float32)
    out = {"direction": wp.zeros(count, dtype=wp.vec3), "end": wp.zeros(count, dtype=wp.vec3),
           "bounded": wp.zeros(count, dtype=wp.int32), "weight": wp.zeros(count, dtype=wp.vec3),
           "cosine": wp.zeros(count, dtype=wp.float32)}
    wp.launch(_SAMPLERS[physical], dim=count,
              inputs=[light_data(lights), k, wp.array(p, dtype=wp.vec3),
                      wp.array(np.ascontiguousarray(n), dtype=wp.vec3),
                      wp.array(u, dtype=wp.vec2)] + list(out.values()))
    return {name: a.numpy() for name, a in out.items()}


def lights(kind, vector, intensity, physical=False, samples=1, **physical_arrays):
    arrays = {name: np.asarray(value, np.float32) for name, value in physical_arrays.items()}
    return Lights(kind=np.array([kind], np.int32), vector=np.array([vector], np.float32),
                  intensity=np.array([intensity], np.float32), shadowed=np.ones(1, np.int32),
                  ambient=np.zeros(3, np.float32), prim_paths=["/L"], physical=physical,
                  samples=np.array([samples], np.int32), **arrays)


def stratified_u(count):
    """`count` stratified points of the unit square, seeded jitter."""
    nx, ny = stratification(count)
    i = np.arange(count)
    jitter = np.random.default_rng(SEED).random((count, 2))
    return np.stack([(i % nx + jitter[:, 0]) / nx, (i // nx + jitter[:, 1]) / ny], axis=1)


def test_classic_point_light_is_a_delta_light_without_falloff():
    s = sample(lights(LIGHT_POINT, (0, 0, 4), (0.5, 1.0, 2.0)), 0,
               [(0, 0, 0), (3, 0, 0), (0, 0, 8)], (0, 0, 1))
    np.testing.assert_allclose(s["direction"], [[0, 0, 1], [-0.6, 0, 0.8], [0, 0, -1]],
                               atol=1e-7)
    np.testing.assert_array_equal(s["end"], [[0, 0, 4]] * 3)
    np.testing.assert_array_equal(s["bounded"], [1, 1, 1])
    np.testing.assert_array_equal(s["weight"], [[0.5, 1.0, 2.0]] * 3)  # no 1/d²
    np.testing.assert_allclose(s["cosine"], [1.0, 0.8, 0.0], atol=1e-7)  # max(0, N·L)


def test_classic_distant_light_is_unbounded():
    s = sample(lights(LIGHT_DISTANT, (0, 0.6, 0.8), (1, 1, 1)), 0, [(5, 5, 5)], (0, 0, 1))
    np.testing.assert_allclose(s["direction"], [[0, 0.6, 0.8]], atol=1e-7)
    assert s["bounded"][0] == 0
    np.testing.assert_allclose(s["cosine"], [0.8], atol=1e-7)


def test_classic_lights_take_one_sample_whatever_samples_holds():
    data = light_data(lights(LIGHT_POINT, (0, 0, 4), (1, 1, 1), samples=9))
    assert data.samples.numpy().tolist() == [1] and data.strata.numpy().tolist() == [1]
    data = light_data(lights(LIGHT_SPHERE, (0, 0, 4), (1, 1, 1), physical=True, samples=9,
                             size=[0.5]))
    assert data.samples.numpy().tolist() == [9] and data.strata.numpy().tolist() == [3]


def test_physical_point_light_falls_off_with_the_square_of_distance():
    s = sample(lights(LIGHT_POINT, (0, 0, 2), (2, 4, 8), physical=True), 0,
               [(0, 0, 0), (0, 0, -2), (0, 0, 0)], [(0, 0, 1), (0, 0, 1), (0, 0, -1)])
    # E = I·cosθ/d² (d = 2, then 4); nothing reaches the point that faces away.
    e = np.array([2.0, 4.0, 8.0]) / math.pi
    np.testing.assert_allclose(s["weight"], [e / 4.0, e / 16.0, [0, 0, 0]], rtol=1e-6)
    np.testing.assert_array_equal(s["cosine"], [1.0, 1.0, 1.0])
    np.testing.assert_array_equal(s["bounded"], [1, 1, 1])


def test_disk_light_samples_sum_to_its_irradiance_over_pi():
    count, radius, height = 1024, 1.0, 1.0
    disk = lights(LIGHT_DISK, (0, 0, height), (1, 1, 1), physical=True, samples=count,
                  axis_u=[(radius, 0, 0)], axis_v=[(0, radius, 0)], normal=[(0, 0, -1)],
                  size=[math.pi * radius**2])
    s = sample(disk, 0, np.zeros((count, 3)), (0, 0, 1), stratified_u(count))
    # On the axis of a disk of radiance L: E = π·L·R²/(h² + R²).
    e = math.pi * radius**2 / (height**2 + radius**2)
    np.testing.assert_allclose(s["weight"].sum(axis=0), [e / math.pi] * 3, rtol=2e-3)
    # Each shadow ray ends at its sampled point of the disk.
    np.testing.assert_allclose(s["end"][:, 2], height, rtol=1e-6)
    assert np.all(np.hypot(s["end"][:, 0], s["end"][:, 1]) <= radius * (1 + 1e-6))


def test_rect_light_samples_sum_to_a_brute_force_irradiance():
    count, half, height = 1024, 1.0, 1.5
    point = np.array([0.4, -0.3, 0.0])
    rect = lights(LIGHT_RECT, (0, 0, height), (1, 1, 1), physical=True, samples=count,
                  axis_u=[(2 * half, 0, 0)], axis_v=[(0, 2 * half, 0)], normal=[(0, 0, -1)],
                  size=[(2 * half) ** 2])
    s = sample(rect, 0, np.tile(point, (count, 1)), (0, 0, 1), stratified_u(count))
    # E = ∫ L·cosθ·cosθ'/r² dA over the rect, midpoint rule on a 2000² grid (float64).
    g = (np.arange(2000) + 0.5) / 2000 * 2 * half - half
    x, y = np.meshgrid(g, g)
    w = np.stack([x - point[0], y - point[1], np.full_like(x, height)], axis=-1)
    r2 = np.sum(w * w, axis=-1)
    e = np.sum((height / np.sqrt(r2)) ** 2 / r2) * (2 * half / 2000) ** 2
    np.testing.assert_allclose(s["weight"].sum(axis=0), [e / math.pi] * 3, rtol=2e-3)


def test_sphere_light_samples_sum_to_its_irradiance_over_pi():
    count, radius, distance = 1024, 0.5, 2.0
    sphere = lights(LIGHT_SPHERE, (0, 0, distance), (1, 1, 1), physical=True, samples=count,
                    size=[radius])
    s = sample(sphere, 0, np.zeros((count, 3)), (0, 0, 1), stratified_u(count))
    # A sphere wholly above the horizon: E = π·L·sin²θmax, sin θmax = r/d.
    np.testing.assert_allclose(s["weight"].sum(axis=0), [(radius / distance) ** 2] * 3,
                               rtol=2e-3)
    # Each shadow ray ends on the sphere, where its direction first meets it.
    np.testing.assert_allclose(np.linalg.norm(s["end"] - [0, 0, distance], axis=1), radius,
                               rtol=1e-5)
    assert np.all(s["end"][:, 2] < distance)


def test_distant_cone_samples_sum_to_its_irradiance_over_pi():
    count, half_angle = 1024, math.radians(10.0)
    one_minus_cos = 2.0 * math.sin(half_angle / 2.0) ** 2
    cone = lights(LIGHT_DISTANT, (0, 0, 1), (1, 1, 1), physical=True, samples=count,
                  axis_u=[(1, 0, 0)], axis_v=[(0, 1, 0)], size=[one_minus_cos])
    s = sample(cone, 0, np.zeros((count, 3)), (0, 0, 1), stratified_u(count))
    # On a surface facing the cone's axis: E = π·L·sin²(half angle).
    np.testing.assert_allclose(s["weight"].sum(axis=0), [math.sin(half_angle) ** 2] * 3,
                               rtol=2e-3)
    np.testing.assert_array_equal(s["bounded"], np.zeros(count))
    assert np.all(s["direction"][:, 2] >= math.cos(half_angle) - 1e-6)
