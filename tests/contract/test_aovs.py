"""AOVs: depth, normal, albedo, position, primId, instanceId in the EXR, checked against closed
forms; header camera matrices."""
from __future__ import annotations

import time

import numpy as np
import pytest
from pxr import Gf, Sdf, UsdGeom

import warpshade
from stages import (bind, distant_light, new_stage, ortho_camera, ortho_pixel_points,
                    perspective_camera, phong_material, quad)
from warpshade.cli import main
from warpshade.film import read_exr_channels, read_exr_header

W, H = 40, 30
ALL = ("depth", "normal", "albedo", "position", "primId", "instanceId")


def render_aovs(stage, **settings):
    settings.setdefault("resolution", (W, H))
    settings.setdefault("camera", "/Cam")
    return warpshade.render_stage(stage, warpshade.RenderSettings(aovs=ALL, **settings))


def test_depth_and_position_on_a_plane_match_the_ray_geometry():
    stage = new_stage()
    perspective_camera(stage, focal=20.0, aperture=(16.0, 12.0))
    quad(stage, "/Wall", half=50.0, z=-5.0)
    distant_light(stage, "/Sun", (0, 0, 1))
    aovs = render_aovs(stage).aovs
    i, j = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    dx = (2 * i / W - 1) * 16.0 / 2 / 20.0
    dy = (1 - 2 * j / H) * 12.0 / 2 / 20.0
    np.testing.assert_allclose(aovs["depth"], 5.0 * np.sqrt(dx**2 + dy**2 + 1), rtol=2e-6)
    np.testing.assert_allclose(aovs["position"][..., 2], -5.0, atol=2e-6)
    np.testing.assert_allclose(aovs["position"][..., 0], 5.0 * dx, atol=2e-6)
    np.testing.assert_allclose(aovs["position"][..., 1], 5.0 * dy, atol=2e-6)
    np.testing.assert_allclose(aovs["normal"], np.broadcast_to([0, 0, 1], (H, W, 3)), atol=1e-7)


def test_normals_and_albedo_on_a_sphere():
    stage = new_stage()
    ortho_camera(stage)
    ball = UsdGeom.Sphere.Define(stage, "/Ball")
    ball.CreateRadiusAttr(1.2)
    ball.AddTranslateOp().Set(Gf.Vec3d(100.0, 0.0, 0.0))   # position adds the origin back
    UsdGeom.Xformable(stage.GetPrimAtPath("/Cam")).GetOrderedXformOps()[0].Set(
        Gf.Vec3d(100.0, 0.0, 10.0))
    bind(ball, phong_material(stage, "/M", diffuse=(0.3, 0.6, 0.9)))
    distant_light(stage, "/Sun", (0, 0, 1))
    aovs = render_aovs(stage).aovs
    x, y = ortho_pixel_points(W, H)
    r2 = 1.44 - x**2 - y**2
    hit = r2 > 0
    expected = np.stack([x, y, np.sqrt(np.maximum(r2, 0))], -1) / 1.2
    np.testing.assert_allclose(aovs["normal"][hit], expected[hit], atol=2e-5)
    np.testing.assert_allclose(aovs["normal"][~hit], 0.0)
    np.testing.assert_allclose(aovs["albedo"][hit], np.broadcast_to([0.3, 0.6, 0.9], (hit.sum(), 3)),
                               rtol=1e-6)
    np.testing.assert_allclose(aovs["position"][hit][:, 0], 100.0 + x[hit], atol=1e-4)
    np.testing.assert_allclose(aovs["depth"][hit], 10.0 - np.sqrt(r2[hit]), rtol=1e-5)
    assert np.all(aovs["depth"][~hit] == 0.0)


def test_prim_and_instance_ids():
    stage = new_stage()
    ortho_camera(stage)
    inst = UsdGeom.PointInstancer.Define(stage, "/Inst")
    UsdGeom.Sphere.Define(stage, "/Inst/Protos/Ball").CreateRadiusAttr(0.3)
    inst.CreatePrototypesRel().SetTargets([Sdf.Path("/Inst/Protos/Ball")])
    inst.CreateProtoIndicesAttr([0, 0, 0])
    inst.CreatePositionsAttr([(-1.5, 0, 0), (0, 0, 0), (1.5, 0, 0)])
    quad(stage, "/Floor", half=3.0, z=-1.0)
    distant_light(stage, "/Sun", (0, 0, 1))
    result = render_aovs(stage)
    prim, instance = result.aovs["primId"], result.aovs["instanceId"]
    paths = result.scene.prim_paths
    x, y = ortho_pixel_points(W, H)
    for k, cx in enumerate((-1.5, 0.0, 1.5)):
        inside = (x - cx) ** 2 + y**2 < 0.06
        assert set(np.unique(instance[inside])) == {k}
        assert {paths[int(p)] for p in np.unique(prim[inside])} == {"/Inst/Protos/Ball"}
    floor = (np.abs(y) > 0.5)
    assert {paths[int(p)] for p in np.unique(prim[floor])} == {"/Floor"}
    assert set(np.unique(instance[floor])) == {-1}


def test_misses_have_id_minus_one_and_zero_elsewhere():
    stage = new_stage()
    ortho_camera(stage)
    UsdGeom.Sphere.Define(stage, "/Ball").CreateRadiusAttr(0.5)
    aovs = render_aovs(stage).aovs
    miss = aovs["depth"] == 0
    assert miss.any()
    assert np.all(aovs["primId"][miss] == -1) and np.all(aovs["instanceId"][miss] == -1)
    assert np.all(aovs["position"][miss] == 0) and np.all(aovs["normal"][miss] == 0)


def test_exr_channels_types_and_camera_matrices(tmp_path):
    stage = new_stage()
    eye = np.eye(4)
    eye[:3, 3] = (0.5, 0.3, 8.0)
    perspective_camera(stage, world_from_camera=eye, focal=25.0, aperture=(24.0, 18.0))
    ball = UsdGeom.Sphere.Define(stage, "/Ball")
    ball.CreateRadiusAttr(0.2)
    ball.AddTranslateOp().Set(Gf.Vec3d(1.0, -0.8, 0.0))
    distant_light(stage, "/Sun", (0, 0, 1))
    path = tmp_path / "s.usda"
    stage.GetRootLayer().Export(str(path))
    out = tmp_path / "aov.exr"
    assert main(["render", str(path), "-o", str(out), "--res", "64x48", "--camera", "/Cam",
                 "--aov", "depth,normal:half", "--aov", "albedo,position,primId,instanceId",
                 "-q"]) == 0
    channels = read_exr_channels(str(out))
    assert sorted(channels) == sorted(["R", "G", "B", "A", "Z", "N.x", "N.y", "N.z", "albedo.R",
                                       "albedo.G", "albedo.B", "P.x", "P.y", "P.z", "primId",
                                       "instanceId"])
    assert channels["N.x"].dtype == np.float16 and channels["Z"].dtype == np.float32
    header = read_exr_header(str(out))
    # The sphere's centre, projected by worldToNDC (row vectors), lands on its silhouette's
    # centre in the image.
    ndc = np.array([1.0, -0.8, 0.0, 1.0]) @ header["worldToNDC"].astype(np.float64)
    ndc = ndc[:2] / ndc[3]
    col = (ndc[0] + 1) / 2 * 64
    row = (1 - ndc[1]) / 2 * 48
    alpha = channels["A"]
    rows, cols = np.nonzero(alpha)
    assert abs(cols.mean() + 0.5 - col) < 0.5 and abs(rows.mean() + 0.5 - row) < 0.5
    # worldToCamera takes the camera position to the origin.
    np.testing.assert_allclose(np.array([0.5, 0.3, 8.0, 1.0]) @ header["worldToCamera"],
                               [0, 0, 0, 1], atol=1e-6)


def test_exr_header_names_the_frame_and_its_camera(tmp_path):
    """The header every front end writes (`film.exr_attributes`): how the frame was made, and
    the camera's matrices in closed form, Imath row vectors (p' = p·M)."""
    stage = new_stage()
    eye = np.eye(4)
    eye[:3, 3] = (0.5, 0.3, 8.0)
    perspective_camera(stage, world_from_camera=eye, focal=25.0, aperture=(24.0, 18.0))
    quad(stage, "/Wall", half=5.0, z=-1.0)
    distant_light(stage, "/Sun", (0, 0, 1))
    path = tmp_path / "s.usda"
    stage.GetRootLayer().Export(str(path))
    out = tmp_path / "header.exr"
    assert main(["render", str(path), "-o", str(out), "--res", "32x24", "--camera", "/Cam",
                 "--frame", "2", "--spp", "4", "--seed", "7", "--shadows", "-q"]) == 0
    header = read_exr_header(str(out))
    assert {key: value for key, value in header.items() if isinstance(value, str)} == {
        "software": f"warpshade {warpshade.__version__}", "warpshade:stage": str(path),
        "warpshade:camera": "/Cam", "warpshade:time": "2", "warpshade:spp": "4",
        "warpshade:sampler": "stratified", "warpshade:seed": "7", "warpshade:shadows": "all"}
    world_to_camera = np.eye(4)
    world_to_camera[3, :3] = (-0.5, -0.3, -8.0)
    np.testing.assert_allclose(header["worldToCamera"], world_to_camera, atol=1e-6)
    # Perspective: x_ndc = (2f/h)·x / −z, y_ndc = (2f/v)·y / −z, w = −z.
    projection = np.array([[2 * 25.0 / 24.0, 0, 0, 0], [0, 2 * 25.0 / 18.0, 0, 0],
                           [0, 0, 0, -1.0], [0, 0, 1.0, 0]])
    np.testing.assert_allclose(header["worldToNDC"], world_to_camera @ projection, atol=1e-6)
    # The matrices are `camera.camera_matrices`, still importable from the API.
    assert warpshade.api.camera_matrices is warpshade.camera.camera_matrices
    assert warpshade.api.exr_attributes is warpshade.film.exr_attributes


def test_bad_aov_names(capsys):
    with pytest.raises(warpshade.SettingsError, match="aovs: beauty"):
        warpshade.RenderSettings(aovs=("depth", "beauty"))
    assert main(["render", "x.usda", "-o", "x.exr", "--aov", "depth:int8"]) == 1
    assert "--aov: 'depth:int8'" in capsys.readouterr().err
    assert main(["render", "x.usda", "-o", "x.exr", "--aov", "beauty"]) == 1
    assert "--aov: beauty: choose from depth, normal" in capsys.readouterr().err  # the flag


PRODUCTS = '''#usda 1.0
(
    renderSettingsPrimPath = "/Render/Settings"
    startTimeCode = 1
    endTimeCode = 2
)
def Sphere "Ball"
{
}
def Camera "Cam"
{
    double3 xformOp:translate = (0, 0, 8)
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
def Camera "Wide"
{
    float focalLength = 10
    double3 xformOp:translate = (0, 0, 8)
    uniform token[] xformOpOrder = ["xformOp:translate"]
}
def Scope "Render"
{
    def RenderSettings "Settings"
    {
        rel camera = </Cam>
        uniform int2 resolution = (32, 24)
        rel products = [</Render/Beauty>, </Render/Data>]
    }
    def RenderProduct "Beauty"
    {
        token productName = "beauty.####.exr"
        rel orderedVars = [</Render/Vars/Ci>]
    }
    def RenderProduct "Data"
    {
        token productName = "data.####.exr"
        rel camera = </Wide>
        uniform int2 resolution = (16, 12)
        rel orderedVars = [</Render/Vars/Ci>, </Render/Vars/Depth>, </Render/Vars/N>,
                           </Render/Vars/Foo>]
    }
    def Scope "Vars"
    {
        def RenderVar "Ci"
        {
            string sourceName = "Ci"
        }
        def RenderVar "Depth"
        {
            string sourceName = "depth"
            token dataType = "half"
        }
        def RenderVar "N"
        {
            string sourceName = "normal"
            token dataType = "color3f"
        }
        def RenderVar "Foo"
        {
            string sourceName = "cryptomatte"
        }
    }
}
'''


def test_render_products_write_one_exr_each_with_their_vars(tmp_path, monkeypatch, capsys):
    stage = tmp_path / "products.usda"
    stage.write_text(PRODUCTS)
    monkeypatch.chdir(tmp_path)
    assert main(["render", str(stage)]) == 0
    err = capsys.readouterr().err
    assert "cryptomatte" in err and "/Render/Vars/Foo" in err
    names = sorted(p.name for p in tmp_path.glob("*.exr"))
    assert names == ["beauty.0001.exr", "beauty.0002.exr", "data.0001.exr", "data.0002.exr"]
    beauty = read_exr_channels(str(tmp_path / "beauty.0001.exr"))
    data = read_exr_channels(str(tmp_path / "data.0002.exr"))
    assert sorted(beauty) == ["A", "B", "G", "R"] and beauty["R"].shape == (24, 32)
    assert sorted(data) == ["A", "B", "G", "N.x", "N.y", "N.z", "R", "Z"]
    assert data["Z"].dtype == np.float16 and data["N.x"].dtype == np.float32
    assert data["R"].shape == (12, 16)
    # The product's own camera (focal length 10) sees the unit sphere smaller than /Cam does.
    assert data["A"].mean() < beauty["A"].mean()
    # Depth of pixel (row 6, col 8): its ray from (0, 0, 8) against the unit sphere. The
    # 20.955 × 15.2908 aperture is conformed to the 16 × 12 image (expandAperture): the
    # vertical aperture grows to 20.955 · 12/16.
    v_aperture = 20.955 * 12 / 16
    d = np.array([(2 * 8.5 / 16 - 1) * 20.955 / 2 / 10, (1 - 2 * 6.5 / 12) * v_aperture / 2 / 10, -1])
    d /= np.linalg.norm(d)
    b = -8 * d[2]
    expected = b - np.sqrt(b * b - 63.0)
    np.testing.assert_allclose(data["Z"][6, 8], expected, rtol=1e-3)  # half precision


def test_header_times_are_written_only_when_asked(tmp_path):
    stage = new_stage()
    ortho_camera(stage)
    quad(stage, "/Quad")
    distant_light(stage, "/Sun", (0, 0, 1))
    path = tmp_path / "q.usda"
    stage.GetRootLayer().Export(str(path))
    plain, timed = tmp_path / "plain.exr", tmp_path / "timed.exr"
    assert main(["render", str(path), "-o", str(plain), "--res", "8x6", "-q"]) == 0
    start = time.perf_counter()
    assert main(["render", str(path), "-o", str(timed), "--res", "8x6", "-q",
                 "--header-times"]) == 0
    elapsed = time.perf_counter() - start
    assert not any(key.endswith("Seconds") for key in read_exr_header(str(plain)))
    header = read_exr_header(str(timed))
    parts = [float(header[f"warpshade:{k}Seconds"]) for k in ("read", "bvh", "trace")]
    total = float(header["warpshade:renderSeconds"])
    assert all(p >= 0 for p in parts) and 0 < total <= elapsed
    assert abs(sum(parts) - total) <= 0.0015  # each rounded to the millisecond
