"""A frame's camera rays traced in packets before each tile (render.camera_packets): the same
bytes as each pixel tracing its own, with near clipping (the clipped rays traced again in the
tile), clipping planes, AOVs, an image whose edges cut packets and blocks, odd tiles and
threads; frames of several samples per pixel, with analytic shapes or in the quick compile
tier trace in the tile."""
from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from pxr import Gf, UsdGeom

import warpshade
from stages import distant_light, mesh, new_stage, perspective_camera, quad, sphere_light
from warpshade import render

from test_wide_bvh import blob_triangles


def blob_stage(near=None, planes=None, sphere=False):
    """bench/'s blob (20 000 triangles) on a floor, seen from a corner; `near` clips into
    the blob, `planes` are clipping planes; `sphere` adds an analytic sphere."""
    stage = new_stage()
    eye = np.array([2.5, 1.5, 3.5])
    forward = -eye / np.linalg.norm(eye)
    right = np.cross(forward, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    world_from_camera = np.eye(4)
    world_from_camera[:3, :3] = np.stack([right, up, -forward], axis=1)
    world_from_camera[:3, 3] = eye
    cam = perspective_camera(stage, world_from_camera=world_from_camera)
    if near is not None:
        cam.CreateClippingRangeAttr(Gf.Vec2f(near, 1.0e6))
    if planes is not None:
        cam.CreateClippingPlanesAttr([Gf.Vec4f(*p) for p in planes])
    distant_light(stage, "/Sun", (0.3, 1.0, 0.5), shadow=True)
    sphere_light(stage, "/Lamp", (-1.0, 2.0, 1.0), intensity=3.0)
    points, triangles = blob_triangles(20000)
    mesh(stage, "/Blob", points.tolist(), [3] * len(triangles), triangles.ravel().tolist())
    floor = quad(stage, "/Floor", half=4.0)
    floor.AddTranslateOp().Set(Gf.Vec3d(0.0, -1.2, 0.0))
    floor.AddRotateXOp().Set(-90.0)
    if sphere:
        ball = UsdGeom.Sphere.Define(stage, "/Ball")
        ball.CreateRadiusAttr(0.4)
        ball.AddTranslateOp().Set((1.2, -0.8, 0.6))
    return stage


def render_both(monkeypatch, stage, tier="full", **settings):
    """The frame (compiled in `tier`) with the camera packets and without; and how many
    packet launches each made."""
    launches = []
    launch = wp.launch

    def counted(kernel, *args, **kwargs):
        launches.append(kernel.key)
        return launch(kernel, *args, **kwargs)

    monkeypatch.setattr(wp, "launch", counted)
    monkeypatch.setenv(render.TIER_ENV, tier)
    results, packets = [], []
    for packed in (True, False):
        if not packed:
            monkeypatch.setattr(render, "camera_packets", lambda features, tier: False)
        launches.clear()
        results.append(warpshade.render_stage(stage, warpshade.RenderSettings(
            camera="/Cam", **settings)))
        packets.append(sum("trace_packets" in key for key in launches))
    monkeypatch.undo()
    return results, packets


def assert_same_frames(with_packets, without):
    assert with_packets.image.tobytes() == without.image.tobytes()
    assert with_packets.aovs.keys() == without.aovs.keys()
    for name in without.aovs:
        assert with_packets.aovs[name].tobytes() == without.aovs[name].tobytes(), name


@pytest.mark.parametrize("resolution, tile_rows, threads", [
    ((67, 45), 5, 2),    # edges that cut packets and blocks, tiles of an odd number of rows
    ((64, 48), 16, 1),
])
@pytest.mark.parametrize("clipping", ["none", "near", "planes"])
def test_packets_render_the_bytes_each_pixel_traces_alone(monkeypatch, resolution, tile_rows,
                                                          threads, clipping):
    near = 4.0 if clipping == "near" else None  # through the blob: those rays trace twice
    planes = [(0.3, 0.0, 1.0, 4.2)] if clipping == "planes" else None
    stage = blob_stage(near=near, planes=planes)
    (packed, alone), launches = render_both(
        monkeypatch, stage, resolution=resolution, tile_rows=tile_rows, threads=threads,
        aovs=("depth", "normal", "primId"))
    tiles = -(-resolution[1] // tile_rows)
    assert launches == [tiles, 0]
    assert_same_frames(packed, alone)
    covered = packed.image[..., 3].mean()
    assert 0.3 < covered < 1.0, covered
    if clipping != "none":  # the clipping cuts the blob: what it shows differs
        whole = warpshade.render_stage(blob_stage(), warpshade.RenderSettings(
            camera="/Cam", resolution=resolution, tile_rows=tile_rows, threads=threads))
        assert np.any(whole.image != packed.image)


@pytest.mark.parametrize("settings, sphere, tier", [
    (dict(spp=4), False, "full"), (dict(), True, "full"), (dict(), False, "quick")])
def test_jittered_frames_shapes_and_quick_frames_trace_in_the_tile(monkeypatch, settings,
                                                                    sphere, tier):
    (first, second), launches = render_both(monkeypatch, blob_stage(sphere=sphere), tier,
                                            resolution=(40, 30), **settings)
    assert launches == [0, 0]
    assert_same_frames(first, second)
