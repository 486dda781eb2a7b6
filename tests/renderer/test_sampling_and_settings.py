"""Samples per pixel, determinism across threads and tiles, time, and render settings."""
from __future__ import annotations

import numpy as np
import pytest
from pxr import Gf, Sdf, UsdGeom, UsdRender

import warpshade
from stages import half_plane_stage, new_stage, ortho_camera, ortho_pixel_points, render
from warpshade.render import stratification

W, H = 40, 30


@pytest.mark.parametrize("spp,grid", [(1, (1, 1)), (4, (2, 2)), (6, (2, 3)), (7, (1, 7)),
                                      (16, (4, 4))])
def test_stratification_grid(spp, grid):
    assert stratification(spp) == grid


def test_supersampling_converges_to_pixel_coverage():
    # The pixel column straddling x = 0.05 is half covered; with stratified samples its alpha is
    # the fraction of samples left of the edge: exactly 0.5 on an even grid in x.
    x, _ = ortho_pixel_points(W, H)
    col = int(np.argmin(np.abs(x[0] - 0.05)))
    one = render(half_plane_stage(), (W, H))
    many = render(half_plane_stage(), (W, H), spp=64)
    assert set(one[:, col, 3]) <= {0.0, 1.0}
    np.testing.assert_allclose(many[:, col, 3], 0.5, atol=1e-6)   # 8 × 8 strata, edge at half
    np.testing.assert_allclose(many[:, col - 1, 3], 1.0)
    np.testing.assert_allclose(many[:, col, 0], 0.5 * 0.18, rtol=1e-5)


def test_random_sampler_is_unstratified_but_unbiased():
    x, _ = ortho_pixel_points(W, H)
    col = int(np.argmin(np.abs(x[0] - 0.05)))
    alpha = render(half_plane_stage(), (W, H), spp=64, sampler="random")[:, col, 3]
    assert np.any(np.abs(alpha - 0.5) > 1e-6)          # not the exact stratified answer
    assert abs(alpha.mean() - 0.5) < 0.05               # 30 rows × 64 samples, σ ≈ 0.011


def test_same_seed_same_image_across_threads_and_tiles_and_different_seed_differs():
    stage = half_plane_stage()
    ball = UsdGeom.Sphere.Define(stage, "/Ball")
    ball.CreateRadiusAttr(1.0)
    images = [render(stage, (W, H), spp=5, threads=t, tile_rows=r)
              for t, r in ((1, 16), (2, 16), (2, 1), (2, 7))]
    for image in images[1:]:
        np.testing.assert_array_equal(image, images[0])
    other = render(stage, (W, H), spp=5, seed=1)
    assert np.any(other != images[0])


def test_frame_selects_the_time_sample():
    stage = new_stage()
    ortho_camera(stage)
    ball = UsdGeom.Sphere.Define(stage, "/Ball")
    ball.CreateRadiusAttr(0.3)
    op = ball.AddTranslateOp()
    op.Set(Gf.Vec3d(-1.5, 0, 0), 1.0)
    op.Set(Gf.Vec3d(1.5, 0, 0), 11.0)
    x, _ = ortho_pixel_points(W, H)

    def centre_x(**settings):
        alpha = render(stage, (W, H), **settings)[..., 3]
        return float(np.mean(x[alpha > 0]))

    assert abs(centre_x(time=1.0) + 1.5) < 0.05
    assert abs(centre_x(time=6.0) - 0.0) < 0.05    # linear interpolation halfway
    assert abs(centre_x(time=11.0) - 1.5) < 0.05
    assert abs(centre_x() + 1.5) < 0.05            # default: the earliest sample
    stage.SetStartTimeCode(11.0)
    stage.SetEndTimeCode(11.0)
    assert abs(centre_x() - 1.5) < 0.05            # default: the stage's start time code


def test_the_only_render_settings_prim_is_used_without_metadata():
    stage = half_plane_stage()
    ortho_camera(stage, "/Other", center=(0, 0, 10), size=(8.0, 6.0))
    settings = UsdRender.Settings.Define(stage, "/Render/Settings")
    settings.CreateResolutionAttr(Gf.Vec2i(20, 10))
    settings.CreateCameraRel().SetTargets([Sdf.Path("/Other")])
    result = warpshade.render_stage(stage, warpshade.RenderSettings())
    assert result.image.shape == (10, 20, 4)
    assert result.scene.camera.path == "/Other"
    # Flags win over the settings prim.
    result = warpshade.render_stage(stage, warpshade.RenderSettings(resolution=(8, 6),
                                                                    camera="/Cam"))
    assert result.image.shape == (6, 8, 4) and result.scene.camera.path == "/Cam"


def test_settings_reject_bad_values_up_front():
    for bad in ({"spp": 0}, {"threads": 0}, {"resolution": (0, 5)},
                {"resolution": (20000, 5)}, {"camera": "  "}, {"purposes": ("beauty",)}, {"seed": -1},
                {"sampler": "sobol"}):
        with pytest.raises(warpshade.SettingsError):
            warpshade.RenderSettings(**bad)


def test_oversized_work_from_the_stage_is_refused_before_rendering():
    stage = half_plane_stage()
    settings = UsdRender.Settings.Define(stage, "/Render/Settings")
    settings.CreateResolutionAttr(Gf.Vec2i(16384, 16384))
    settings.CreateCameraRel().SetTargets([Sdf.Path("/Cam")])
    with pytest.raises(warpshade.SettingsError, match="exceeds"):
        warpshade.render_stage(stage, warpshade.RenderSettings(spp=64))



def test_ray_budget_counts_shadow_rays_and_names_the_limit():
    stage = half_plane_stage()
    from pxr import UsdLux
    UsdLux.ShadowAPI.Apply(stage.GetPrimAtPath("/Sun")).CreateShadowEnableAttr(True)
    # 40·30·4 samples · (1 + 1 shadowed light) = 9600 rays.
    render(stage, (W, H), spp=4, max_rays=9600)
    with pytest.raises(warpshade.SettingsError, match="9.6e\\+03 rays, over the budget"):
        render(stage, (W, H), spp=4, max_rays=9599)
