"""Plots and figures for docs/stability.md: where float32 ray tracing fails and what warpshade
does about it. Writes docs/images/stability_*.png and bench/results/stability.json.

    python bench/stability.py
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import warp as wp  # noqa: E402
from pxr import Gf, UsdGeom  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "tests" / "stability")]

import warpshade  # noqa: E402
from warpshade import runtime, usd  # noqa: E402
from warpshade.render import Renderer  # noqa: E402

IMAGES = ROOT / "docs" / "images"
RESULTS = ROOT / "bench" / "results"


def render_scene(stage, resolution, camera, fixed_epsilon=None, camera_relative=True, **kw):
    settings = warpshade.RenderSettings(resolution=resolution, camera=camera, **kw)
    renderer = Renderer(usd.load_scene(stage, settings, camera_relative=camera_relative))
    if fixed_epsilon is not None:
        renderer.offset_scene, renderer.offset_position = fixed_epsilon, 0.0
    return renderer.render(settings).astype(np.float64)


def scale_sweep():
    from test_stability_scale import H, W, off_fraction, scaled_scene

    scales = [1e-3, 1e-2, 1e-1, 1.0, 10.0, 1e2, 1e3, 1e4, 1e5]
    unit = render_scene(scaled_scene(1.0), (W, H), "/Root/Cam")
    rows = []
    for s in scales:
        row = {"scale": s}
        for name, kw in (("warpshade", {}), ("fixed_epsilon_1e-4", {"fixed_epsilon": 1e-4})):
            row[name] = off_fraction(render_scene(scaled_scene(s), (W, H), "/Root/Cam", **kw),
                                     unit)
        far = scaled_scene(s, offset=(1e5, -1e5, 1e5))
        row["offset_1e5_camera_relative"] = off_fraction(
            render_scene(far, (W, H), "/Root/Cam"), unit)
        row["offset_1e5_world_float32"] = off_fraction(
            render_scene(far, (W, H), "/Root/Cam", camera_relative=False), unit)
        rows.append(row)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, keys, title in (
            (axes[0], ("warpshade", "fixed_epsilon_1e-4"), "scene at the origin"),
            (axes[1], ("offset_1e5_camera_relative", "offset_1e5_world_float32"),
             "scene moved 1e5 units from the origin")):
        for key in keys:
            ax.plot(scales, [max(r[key], 1e-4) for r in rows], "o-", label=key.replace("_", " "))
        ax.axhline(0.01, color="grey", ls="--", lw=1, label="1% tolerance")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("scene scale")
        ax.set_title(title)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("fraction of pixels off vs the unit-scale render\n(floored at 1e-4)")
    fig.tight_layout()
    fig.savefig(IMAGES / "stability_scale.png", dpi=110)
    plt.close(fig)
    return rows


def watertight():
    from test_stability_watertight import (Geometry, edge_rays, icosphere, mesh_scene,
                                           naive_moller_trumbore, trace_closest)

    rng = np.random.default_rng(7)
    points, faces = icosphere(3)
    o, d = edge_rays(points, faces, rng)
    found = trace_closest(Geometry(mesh_scene(points, faces)), o, d)
    sample = 200_000
    naive = wp.zeros(sample, dtype=wp.int32)
    wp.launch(naive_moller_trumbore, dim=sample,
              inputs=[wp.array(points, dtype=wp.vec3), wp.array(faces.ravel(), dtype=wp.int32),
                      len(faces), wp.array(o[:sample], dtype=wp.vec3),
                      wp.array(d[:sample], dtype=wp.vec3), naive])
    result = {"rays": int(len(o)), "warpshade_holes": int((found == 0).sum()),
              "naive_rays": sample, "naive_holes": int((naive.numpy() == 0).sum())}
    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    per_million = [result["warpshade_holes"] / result["rays"] * 1e6,
                   result["naive_holes"] / sample * 1e6]
    ax.bar(["wp.mesh_query_ray\n(watertight, Woop 2013)", "naive Möller–Trumbore\n(strict edges)"],
           per_million, color=["tab:green", "tab:red"])
    for k, v in enumerate(per_million):
        ax.text(k, v, f"{v:.0f}", ha="center", va="bottom")
    ax.set_ylabel("holes per million rays")
    ax.set_title("rays aimed exactly at shared edges and vertices")
    fig.tight_layout()
    fig.savefig(IMAGES / "stability_watertight.png", dpi=110)
    plt.close(fig)
    return result


def uv_sphere_stage(segments, shadows=True):
    from stages import distant_light, dome_light, new_stage, ortho_camera

    stage = new_stage()
    ortho_camera(stage, size=(2.6, 2.6))
    if segments is None:
        UsdGeom.Sphere.Define(stage, "/Ball")
    else:
        nu, nv = segments, segments // 2
        theta = np.linspace(0, np.pi, nv + 1)
        phi = np.linspace(0, 2 * np.pi, nu + 1)[:-1]
        th, ph = np.meshgrid(theta, phi, indexing="ij")
        p = np.stack([np.sin(th) * np.cos(ph), np.cos(th), np.sin(th) * np.sin(ph)], -1)
        p = p.reshape(-1, 3)
        g = np.arange(len(p)).reshape(nv + 1, nu)
        r = np.roll(g, -1, axis=1)
        quads = np.stack([g[:-1], g[1:], r[1:], r[:-1]], -1).reshape(-1, 4)
        m = UsdGeom.Mesh.Define(stage, "/Ball")
        m.CreatePointsAttr([Gf.Vec3f(*x) for x in p])
        m.CreateFaceVertexCountsAttr([4] * len(quads))
        m.CreateFaceVertexIndicesAttr(quads[:, ::-1].ravel().tolist())
        m.CreateNormalsAttr([Gf.Vec3f(*x) for x in p])  # the analytic normals
        m.SetNormalsInterpolation("vertex")
    distant_light(stage, "/Sun", (1.0, 0.3, 0.15), shadow=shadows)
    dome_light(stage, "/Sky", intensity=0.1)  # so the unlit side's silhouette shows
    return stage


def terminator():
    res = (160, 160)
    analytic = render_scene(uv_sphere_stage(None), res, "/Cam")
    levels = [8, 16, 32, 64, 128]
    rows, images = [], {}
    for n in levels:
        row = {"segments": n}
        for shadows in (True, False):
            image = render_scene(uv_sphere_stage(n, shadows), res, "/Cam")
            both = (image[..., 3] > 0) & (analytic[..., 3] > 0)
            err = np.abs(image[..., 0] - analytic[..., 0])[both]
            row[f"{'shadows' if shadows else 'no_shadows'}_rmse"] = float(np.sqrt(np.mean(err**2)))
            row[f"{'shadows' if shadows else 'no_shadows'}_pixels_off"] = float(np.mean(err > 0.01))
            if n in (16, 64) and shadows:
                images[n] = image
        rows.append(row)
    fig = plt.figure(figsize=(12, 3.6))
    for k, (title, image) in enumerate((("analytic sphere", analytic),
                                         ("16×8 mesh, smooth normals", images[16]),
                                         ("64×32 mesh, smooth normals", images[64]))):
        ax = fig.add_subplot(1, 4, k + 1)
        ax.imshow(np.clip(image[..., :3], 0, 1) ** (1 / 2.2))
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    ax = fig.add_subplot(1, 4, 4)
    for key, label in (("shadows_rmse", "shadowed light"), ("no_shadows_rmse", "no shadows")):
        ax.plot(levels, [r[key] for r in rows], "o-", label=label)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("segments around")
    ax.set_ylabel("RMSE vs analytic")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(IMAGES / "stability_terminator.png", dpi=110)
    plt.close(fig)
    return rows


def sampling():
    scene_path = ROOT / "scenes" / "usd" / "showcase.usda"
    stage = usd.open_stage(str(scene_path))
    res = (96, 54)
    reference = render_scene(stage, res, None, spp=1024)
    rows = []
    spps = [1, 4, 16, 64, 256]
    for sampler in ("stratified", "random"):
        for spp in spps:
            image = render_scene(stage, res, None, spp=spp, sampler=sampler, seed=1)
            rows.append({"sampler": sampler, "spp": spp,
                         "rmse": float(np.sqrt(np.mean((image[..., :3] - reference[..., :3]) ** 2)))})
    fig, ax = plt.subplots(figsize=(5.5, 4))
    slopes = {}
    for sampler in ("stratified", "random"):
        e = [r["rmse"] for r in rows if r["sampler"] == sampler]
        slope = float(np.polyfit(np.log(spps), np.log(e), 1)[0])
        slopes[sampler] = slope
        ax.plot(spps, e, "o-", label=f"{sampler} (slope {slope:.2f})")
    ax.plot(spps, [rows[0]["rmse"] * s**-0.5 for s in spps], "k:", lw=1, label="spp^-1/2")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("samples per pixel")
    ax.set_ylabel("RMSE vs 1024-spp reference")
    ax.set_title("showcase.usda, 96×54")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(IMAGES / "stability_sampling.png", dpi=110)
    plt.close(fig)
    return {"rows": rows, "slopes": slopes}


def extremes():
    from test_stability_extremes import quad_value

    shininess = [0.0, 1e-6, 1e-3, 1.0, 10.0, 1e3, 1e6]
    intensity = [0.0, 1e-30, 1e-10, 1.0, 1e10, 1e30, 1e38]
    s_rows = [{"shininess": s, "rendered": float(quad_value(shininess=s)[0, 0, 0]),
               "closed_form": 0.05 + 0.4 + 0.5 * 0.8**s} for s in shininess]
    i_rows = [{"intensity": i, "rendered": float(quad_value(intensity=i)[0, 0, 0]),
               "closed_form": 0.05 + (0.4 + 0.5 * 0.8**10) * i} for i in intensity]
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, rows, key in ((axes[0], s_rows, "shininess"), (axes[1], i_rows, "intensity")):
        x = [max(r[key], 1e-40) for r in rows]
        rel = [abs(r["rendered"] - r["closed_form"]) / max(abs(r["closed_form"]), 1e-300)
               for r in rows]
        ax.plot(x, [max(v, 1e-9) for v in rel], "o-")
        ax.axhline(1e-5, color="grey", ls="--", lw=1, label="1e-5")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(f"{key} (0 plotted at the left edge)")
        ax.set_ylabel("relative error (floored at 1e-9)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(IMAGES / "stability_extremes.png", dpi=110)
    plt.close(fig)
    return {"shininess": s_rows, "intensity": i_rows}


def main() -> int:
    runtime.init()
    IMAGES.mkdir(parents=True, exist_ok=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    results = {"scale": scale_sweep(), "watertight": watertight(), "terminator": terminator(),
               "sampling": sampling(), "extremes": extremes()}
    (RESULTS / "stability.json").write_text(json.dumps(results, indent=1))
    print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
