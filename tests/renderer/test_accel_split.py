"""Large meshes are split in two halves whose BVHs build on two threads (warpshade/accel.py).
The split must be invisible: the same image as one BVH, on camera and shadow rays, after a
refit too."""
from __future__ import annotations

import numpy as np
import pytest
from pxr import Gf, Vt

import warpshade
from stages import mesh, new_stage, perspective_camera, phong_material, bind, sphere_light, \
    distant_light, quad
from warpshade import accel

W, H = 96, 72


def bumpy_sphere(stage, path, n=40, phase=0.0):
    """A closed UV sphere of 2·n·(n−1) triangles, displaced by a wave, with vertex normals."""
    theta = np.linspace(0, np.pi, n + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, 2 * n, endpoint=False)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    r = 1.0 + 0.08 * np.sin(5 * th + phase) * np.cos(4 * ph)
    ring = np.stack([r * np.sin(th) * np.cos(ph), r * np.cos(th), r * np.sin(th) * np.sin(ph)],
                    axis=-1).reshape(-1, 3)
    points = np.concatenate([[[0, 1, 0]], ring, [[0, -1, 0]]])
    grid = 1 + np.arange(len(ring)).reshape(n - 1, 2 * n)
    right = np.roll(grid, -1, axis=1)
    quads = np.stack([grid[:-1], right[:-1], right[1:], grid[1:]], axis=-1).reshape(-1, 4)
    top = np.stack([np.zeros(2 * n, int), right[0], grid[0]], axis=-1)
    bottom = np.stack([np.full(2 * n, len(points) - 1), grid[-1], right[-1]], axis=-1)
    counts = [3] * len(top) + [4] * len(quads) + [3] * len(bottom)
    indices = np.concatenate([top.ravel(), quads.ravel(), bottom.ravel()]).tolist()
    prim = mesh(stage, path, points.tolist(), counts, indices)
    normals = points / np.linalg.norm(points, axis=1, keepdims=True)
    prim.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(normals.astype(np.float32)))
    prim.SetNormalsInterpolation("vertex")
    return prim, points


def scene():
    stage = new_stage()
    world_from_camera = np.eye(4)
    world_from_camera[:3, 3] = (0.4, 0.6, 4.5)
    perspective_camera(stage, world_from_camera=world_from_camera)
    ball, points = bumpy_sphere(stage, "/Ball")
    bind(ball, phong_material(stage, "/Looks/Clay", ambient=(0.05, 0.05, 0.05),
                              diffuse=(0.7, 0.5, 0.3), specular=(0.4, 0.4, 0.4), shininess=30))
    ground = quad(stage, "/Ground", half=6.0)
    ground.AddTranslateOp().Set(Gf.Vec3d(0, -1.1, 0))
    ground.AddRotateXOp().Set(-90.0)
    sphere_light(stage, "/Key", (2.0, 3.0, 2.0), intensity=0.8, shadow=True)
    distant_light(stage, "/Sun", (-0.5, 0.8, 0.3), intensity=0.5, shadow=True)
    return stage, ball, points


def render_all(stage, frames):
    renderer = warpshade.StageRenderer(stage, warpshade.RenderSettings(resolution=(W, H),
                                                                       camera="/Cam"))
    images = [renderer.render(t).image for t in frames]
    return renderer, images


@pytest.fixture
def split_everything(monkeypatch):
    monkeypatch.setattr(accel, "SPLIT_MIN_TRIANGLES", 64)


def test_halves_partition_the_triangles_at_the_median_centroid():
    rng = np.random.default_rng(3)
    points = rng.normal(size=(500, 3)) * (5.0, 1.0, 1.0)  # longest along x
    indices = rng.integers(0, 500, size=(999, 3))
    (below, above), axis, split = accel._halves(points, indices)
    assert axis == 0
    assert np.array_equal(np.sort(np.concatenate([below, above])), np.arange(999))
    centroid = points[indices, 0].mean(axis=1)
    assert centroid[below].max() <= split + 1e-9 <= centroid[above].min() + 2e-9
    assert abs(len(below) - len(above)) <= 1


def test_halves_of_a_flat_mesh_still_split_in_two():
    points = np.zeros((30, 3))
    indices = np.arange(30).reshape(10, 3)
    (below, above), _, _ = accel._halves(points, indices)
    assert len(below) == 5 and len(above) == 5


def test_a_split_mesh_renders_the_same_image(monkeypatch):
    stage, _, _ = scene()
    whole_renderer, (whole,) = render_all(stage, [None])
    assert len(whole_renderer._renderer.geometry.meshes) == 1
    monkeypatch.setattr(accel, "SPLIT_MIN_TRIANGLES", 64)
    split_renderer, (split,) = render_all(stage, [None])
    assert len(split_renderer._renderer.geometry.meshes) == 2
    assert (whole[..., 3] > 0).mean() > 0.4  # the ball and the ground fill much of the frame
    # Only a ray exactly through an edge shared by the two halves could pick the other face.
    assert np.mean(np.any(whole != split, axis=-1)) <= 1e-3
    np.testing.assert_allclose(split, whole, atol=1e-5)


def test_a_split_mesh_refits_when_points_move(split_everything):
    stage, ball, points = scene()
    moved = points * 1.1 + (0.2, 0.0, 0.0)
    ball.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)), 1)
    ball.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(moved.astype(np.float32)), 2)
    renderer, (_, refit) = render_all(stage, [1, 2])
    assert renderer.last_update == "refit"
    _, (fresh,) = render_all(stage, [2])
    np.testing.assert_allclose(refit, fresh, atol=1e-5)


def test_parts_halve_each_half_again_along_its_longest_side(monkeypatch):
    monkeypatch.setattr(accel, "MAX_PARTS", 4)
    monkeypatch.setattr(accel, "PART_MIN_TRIANGLES", 100)
    rng = np.random.default_rng(5)
    points = rng.uniform(size=(3000, 3)) * (8.0, 5.0, 1.0)  # x, then y within each half
    indices = rng.integers(0, len(points), size=(4000, 3))
    rows, axis, _ = accel._parts(points, indices)
    assert axis == 0 and len(rows) == 4
    assert np.array_equal(np.sort(np.concatenate(rows)), np.arange(4000))
    assert [len(r) for r in rows] == [1000] * 4
    centroid = points[indices].mean(axis=1)
    # Lower x first, and within each half lower y first (each half is about 4 × 5 × 1).
    assert centroid[rows[1], 0].max() <= centroid[rows[2], 0].min() + 1e-9
    assert centroid[rows[0], 1].max() <= centroid[rows[1], 1].min() + 1e-9
    assert centroid[rows[2], 1].max() <= centroid[rows[3], 1].min() + 1e-9
    monkeypatch.setattr(accel, "PART_MIN_TRIANGLES", 1001)  # halves too small to halve again
    assert len(accel._parts(points, indices)[0]) == 2


def test_a_mesh_in_four_parts_renders_the_same_image(monkeypatch):
    stage, _, _ = scene()
    _, (whole,) = render_all(stage, [None])
    monkeypatch.setattr(accel, "SPLIT_MIN_TRIANGLES", 64)
    monkeypatch.setattr(accel, "PART_MIN_TRIANGLES", 64)
    monkeypatch.setattr(accel, "MAX_PARTS", 4)
    parts_renderer, (parts,) = render_all(stage, [None])
    assert len(parts_renderer._renderer.geometry.meshes) == 4
    assert parts_renderer._renderer.geometry.data.wide == 1
    assert np.mean(np.any(whole != parts, axis=-1)) <= 1e-3  # as for two halves
    np.testing.assert_allclose(parts, whole, atol=1e-5)


def test_prototypes_of_the_same_triangles_build_one_mesh(monkeypatch):
    """Two prototype prims with equal points and faces (a copy per material, say) are one
    wp.Mesh: the teapot layout's 494 prototype parts are a few distinct meshes."""
    from pxr import Sdf, UsdGeom
    stage = new_stage()
    world_from_camera = np.eye(4)
    world_from_camera[:3, 3] = (0.0, 0.0, 6.0)
    perspective_camera(stage, world_from_camera=world_from_camera)
    instancer = UsdGeom.PointInstancer.Define(stage, "/Inst")
    for name in ("A", "B"):  # a pyramid, twice
        mesh(stage, f"/Inst/Protos/{name}", [(-0.5, -0.5, 0), (0.5, -0.5, 0), (0.5, 0.5, 0),
                                             (-0.5, 0.5, 0), (0, 0, 0.6)],
             [3, 3, 3, 3], [0, 1, 4, 1, 2, 4, 2, 3, 4, 3, 0, 4])
    instancer.CreatePrototypesRel().SetTargets([Sdf.Path("/Inst/Protos/A"),
                                                Sdf.Path("/Inst/Protos/B")])
    instancer.CreateProtoIndicesAttr([0, 1, 0, 1])
    instancer.CreatePositionsAttr([(-1.5, 0, 0), (-0.5, 0, 0), (0.5, 0, 0), (1.5, 0, 0)])
    distant_light(stage, "/Sun", (0.2, 0.3, 1.0))
    builds = []
    real_mesh = accel.wp.Mesh

    def counting_mesh(*args, **kwargs):
        builds.append(kwargs["indices"].shape[0] // 3)
        return real_mesh(*args, **kwargs)

    monkeypatch.setattr(accel.wp, "Mesh", counting_mesh)
    result = warpshade.render_stage(stage, warpshade.RenderSettings(resolution=(W, H),
                                                                    camera="/Cam"))
    assert len(result.scene.instances.points) == 2  # two prototype parts, equal triangles
    assert result.scene.instances.count == 4
    assert builds == [4]  # one mesh of the pyramid's four triangles
    assert (result.image[..., 3] > 0).mean() > 0.05
