"""A frame's camera rays traced in packets before each tile (render.camera_packets): the same
bytes as each pixel tracing its own, with near clipping (the clipped rays traced again in the
tile), clipping planes, AOVs, an image whose edges cut packets and blocks, odd tiles and
threads; jittered frames (stratified and random samplers), every sample from the pixel's
random state, and the first pass of adaptive sampling; frames of more than PACKET_RAYS rays a
tile, with analytic shapes or in the quick compile tier trace in the tile. Frames with shadows
in classic units are shaded in the packets too, each packet's shadow rays towards a light
traced together: the same bytes again, for every kind of light, gated ones and specular; more
lights than a packet's bits, physical units and AOVs are shaded in the tile. A uniform frame
shaded in packets finishes its pixels there too: a tile whose every pixel the packets finished
is not launched at all; one with a clipped ray is."""
from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from pxr import Gf, UsdGeom, UsdLux

import warpshade
from stages import (bind, distant_light, dome_light, mesh, new_stage, perspective_camera,
                    phong_material, quad, sphere_light)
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


def lit_stage(lights=4):
    """`blob_stage` with a specular blob, `lights` shadowed lights (a distant one, sphere
    lights, a one-sided rect light, a shaped one), an unshadowed lamp and a dome."""
    stage = blob_stage()
    stage.RemovePrim("/Sun")
    stage.RemovePrim("/Lamp")
    shiny = phong_material(stage, "/Shiny", ambient=(0.05, 0.05, 0.05), diffuse=(0.6, 0.4, 0.3),
                           specular=(0.5, 0.5, 0.5), shininess=30.0)
    bind(UsdGeom.Mesh.Get(stage, "/Blob"), shiny)
    distant_light(stage, "/Sun", (0.3, 1.0, 0.5), intensity=0.6, shadow=True)
    for k in range(lights - 1):
        if k == 1:
            rect = UsdLux.RectLight.Define(stage, "/Rect")
            rect.AddTranslateOp().Set(Gf.Vec3d(1.5, 2.5, 1.5))
            rect.AddRotateXOp().Set(-80.0)
            rect.CreateIntensityAttr(0.5)
            UsdLux.ShadowAPI.Apply(rect.GetPrim()).CreateShadowEnableAttr(True)
            continue
        light = sphere_light(stage, f"/Lamp{k}", (2.0 * np.cos(k), 2.5, 2.0 * np.sin(k)),
                             intensity=0.3, shadow=True)
        if k == 2:
            shaping = UsdLux.ShapingAPI.Apply(light.GetPrim())
            shaping.CreateShapingConeAngleAttr(40.0)
            shaping.CreateShapingFocusAttr(2.0)
    sphere_light(stage, "/Fill", (-2.0, 1.0, 3.0), intensity=0.2)
    dome_light(stage, intensity=0.1)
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


@pytest.mark.parametrize("spp, sampler, threads, tile_rows", [
    (2, "stratified", 2, 5), (4, "stratified", 1, 16), (9, "stratified", 2, 7),
    (16, "random", 1, 5), (3, "random", 2, 16)])
def test_jittered_frames_trace_every_sample_in_packets(monkeypatch, spp, sampler, threads,
                                                       tile_rows):
    # Every sample's ray from the pixel's random state, as the tile draws it: the same bytes,
    # AOVs included; near clipping re-traces in the tile.
    (packed, alone), launches = render_both(
        monkeypatch, blob_stage(near=4.0), resolution=(37, 29), spp=spp, sampler=sampler,
        seed=7, threads=threads, tile_rows=tile_rows, aovs=("depth", "normal", "primId"))
    assert launches == [-(-29 // tile_rows), 0]
    assert_same_frames(packed, alone)
    # The samples are jittered: a frame of the pixel centres differs.
    centres = warpshade.render_stage(blob_stage(near=4.0), warpshade.RenderSettings(
        camera="/Cam", resolution=(37, 29), threads=threads, tile_rows=tile_rows))
    assert np.any(centres.image != packed.image)


@pytest.mark.parametrize("threads", [1, 2])
def test_adaptive_first_pass_in_packets_leaves_the_refining_passes_their_state(monkeypatch,
                                                                             threads):
    # The first pass (4 samples) in packets, the refining ones in the tile from the random
    # state the first kept: the same bytes and sample counts as without packets.
    (packed, alone), launches = render_both(
        monkeypatch, blob_stage(), resolution=(40, 30), spp=32, adaptive=0.002, seed=3,
        threads=threads, tile_rows=8, aovs=("depth", "albedo"))
    assert launches == [4, 0]
    assert_same_frames(packed, alone)
    np.testing.assert_array_equal(packed.samples, alone.samples)
    # Some pixels stopped after the first pass, some were refined.
    assert packed.samples.min() == 4 and packed.samples.max() > 4, packed.samples.max()


@pytest.mark.parametrize("settings, sphere, tier, packets", [
    (dict(spp=4), False, "full", 2), (dict(spp=5), False, "full", 0), (dict(), True, "full", 0),
    (dict(), False, "quick", 0)])
def test_many_samples_shapes_and_quick_frames_trace_in_the_tile(monkeypatch, settings,
                                                                 sphere, tier, packets):
    # A tile of 40 × 16 pixels has 768 entries a sample: 4 samples fit in 3072 rays, 5 do not.
    monkeypatch.setattr(render, "PACKET_RAYS", 3072)
    (first, second), launches = render_both(monkeypatch, blob_stage(sphere=sphere), tier,
                                            resolution=(40, 30), tile_rows=16, **settings)
    assert launches == [packets, 0]
    assert_same_frames(first, second)


def shaded_in_packets(monkeypatch):
    """The feature sets the frames' packet kernels shade, as they are asked for."""
    shaded = []
    kernel = render.packet_kernel

    def recorded(tier="full", features=None):
        shaded.append(features)
        return kernel(tier, features)

    monkeypatch.setattr(render, "packet_kernel", recorded)
    return shaded


@pytest.mark.parametrize("lights, settings", [
    (4, dict(resolution=(67, 45), tile_rows=5, threads=2)),
    (4, dict(resolution=(40, 30), spp=4, seed=5, threads=1, tile_rows=16)),
    (6, dict(resolution=(48, 36), tile_rows=7, threads=2)),
    (2, dict(resolution=(40, 30), spp=16, adaptive=0.002, seed=3, threads=2, tile_rows=8)),
])
def test_shadowed_frames_shade_in_packets_to_the_same_bytes(monkeypatch, lights, settings):
    shaded = shaded_in_packets(monkeypatch)
    (packed, alone), launches = render_both(monkeypatch, lit_stage(lights), **settings)
    assert launches[0] > 0 and launches[1] == 0
    assert len(shaded) == 1 and shaded[0] is not None and shaded[0].shadows
    assert_same_frames(packed, alone)
    np.testing.assert_array_equal(packed.samples, alone.samples)
    # The shadows are there: the frame without them is brighter where a light is blocked (and
    # nowhere darker, but for adaptive sampling's other sample counts).
    stage = lit_stage(lights)
    for prim in stage.Traverse():
        if prim.HasAPI(UsdLux.ShadowAPI):
            UsdLux.ShadowAPI(prim).GetShadowEnableAttr().Set(False)
    unshadowed = warpshade.render_stage(stage, warpshade.RenderSettings(camera="/Cam",
                                                                        **settings))
    brighter = unshadowed.image[..., :3].sum(-1) - packed.image[..., :3].sum(-1)
    assert (brighter > 1e-3).mean() > 0.05 and (brighter < -1e-3).mean() < 0.01


@pytest.mark.parametrize("case", ["more lights than bits", "physical units", "AOVs"])
def test_frames_packets_cannot_shade_shade_in_the_tile(monkeypatch, case):
    settings = dict(resolution=(40, 30), tile_rows=8, threads=2)
    if case == "physical units":
        settings["light_units"] = "physical"
    elif case == "AOVs":
        settings["aovs"] = ("depth", "normal", "albedo", "primId")
    else:
        monkeypatch.setattr(render, "MAX_PACKET_LIGHTS", 3)
    shaded = shaded_in_packets(monkeypatch)
    (packed, alone), launches = render_both(monkeypatch, lit_stage(4), **settings)
    assert launches == [4, 0]  # the camera rays still go in packets
    assert shaded == [None]
    assert_same_frames(packed, alone)


@pytest.mark.parametrize("near, spp", [(None, 1), (None, 4), (4.0, 1)])
def test_packets_finish_their_pixels_and_the_tile_renders_only_what_they_left(monkeypatch,
                                                                            near, spp):
    tiles = []
    launch = wp.launch

    def counted(kernel, *args, **kwargs):
        if "render_tile" in kernel.key:
            tiles.append(kwargs["inputs"][9])  # the tile's first row
        return launch(kernel, *args, **kwargs)

    stage = lit_stage(3)
    if near is not None:  # through the blob: those rays are traced again in the tile
        UsdGeom.Camera.Get(stage, "/Cam").CreateClippingRangeAttr(Gf.Vec2f(near, 1.0e6))
    monkeypatch.setenv(render.TIER_ENV, "full")
    settings = warpshade.RenderSettings(camera="/Cam", resolution=(48, 40), tile_rows=8,
                                        threads=2, spp=spp, seed=2)
    monkeypatch.setattr(wp, "launch", counted)
    packed = warpshade.render_stage(stage, settings)
    launched = list(tiles)
    monkeypatch.setattr(render, "camera_packets", lambda features, tier: False)
    alone = warpshade.render_stage(stage, settings)
    assert_same_frames(packed, alone)
    assert len(tiles) == len(launched) + 5  # without packets, every tile
    if near is None:
        assert launched == []  # the packets finished every pixel
    else:
        assert launched, "the clipped rays are the tile's"
