"""Benchmark stages, generated (never committed): a dense displaced blob with authored vertex
normals over a ground plane, shadowed lights and a dome, 1280×720. Two variants:

- `six-lights` (the default of `write_stage`): six shadowed lights (three sphere, three distant).
- `cards`: issue 15's stage, the peers' comparison's (bench/performance.py): three upright cards
  around the blob (double-sided quads) and five shadowed lights (three sphere, two distant).

    python bench/scenes.py OUT.usdc [--triangles 1300000] [--variant six-lights|cards]
"""
from __future__ import annotations

import argparse
import math

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdRender, UsdShade, Vt

RESOLUTION = (1280, 720)


def blob(triangles: int, seed: int = 0):
    """A UV sphere displaced by a few seeded sine waves: (points, counts, indices, normals)."""
    rng = np.random.default_rng(seed)
    nu = int(round(math.sqrt(triangles / 2 * 1.6)))
    nv = max(2, int(round(triangles / 2 / nu)))
    theta = np.linspace(0.0, math.pi, nv + 1)[1:-1]              # poles added separately
    phi = np.linspace(0.0, 2 * math.pi, nu, endpoint=False)
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    waves = rng.uniform(3, 14, size=(4, 2)).round()
    r = 1.0 + sum(0.04 * np.sin(a * th) * np.cos(b * ph + k) for k, (a, b) in enumerate(waves))
    ring = np.stack([r * np.sin(th) * np.cos(ph), r * np.cos(th), r * np.sin(th) * np.sin(ph)],
                    axis=-1).reshape(-1, 3)
    points = np.concatenate([[[0, 1, 0]], ring, [[0, -1, 0]]]).astype(np.float32)
    grid = 1 + np.arange(len(ring)).reshape(nv - 1, nu)
    right = np.roll(grid, -1, axis=1)
    # Counter-clockwise seen from outside.
    quads = np.stack([grid[:-1], right[:-1], right[1:], grid[1:]], axis=-1).reshape(-1, 4)
    top = np.stack([np.zeros(nu, int), right[0], grid[0]], axis=-1)
    bottom = np.stack([np.full(nu, len(points) - 1), grid[-1], right[-1]], axis=-1)
    counts = np.concatenate([np.full(len(top), 3), np.full(len(quads), 4), np.full(nu, 3)])
    indices = np.concatenate([top.ravel(), quads.ravel(), bottom.ravel()])
    # Vertex normals: area-weighted sums of the faces' vector areas (counter-clockwise outside).
    tri = np.concatenate([top, quads[:, [0, 1, 2]], quads[:, [0, 2, 3]], bottom])
    p0, p1, p2 = (points[tri[:, k]].astype(np.float64) for k in range(3))
    face = np.cross(p1 - p0, p2 - p0)
    normals = np.zeros((len(points), 3))
    for k in range(3):
        np.add.at(normals, tri[:, k], face)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return points, counts.astype(np.int32), indices.astype(np.int32), normals.astype(np.float32)


def define_blob(stage, triangles: int, seed: int = 0):
    """/World/Blob: `blob(triangles, seed)` with its vertex normals and a clay
    UsdPreviewSurface. Returns the UsdGeom.Mesh."""
    points, counts, indices, normals = blob(triangles, seed)
    mesh = UsdGeom.Mesh.Define(stage, "/World/Blob")
    mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(counts))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(indices))
    mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(normals))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    material = UsdShade.Material.Define(stage, "/World/Looks/Clay")
    shader = UsdShade.Shader.Define(stage, "/World/Looks/Clay/Surface")
    shader.CreateIdAttr("UsdPreviewSurface")
    shader.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(0.7, 0.45, 0.3))
    shader.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(0.35)
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)
    return mesh


def define_ground(stage, half: float, y: float):
    """/World/Ground: a grey square of side 2·half at height y, front face up."""
    ground = UsdGeom.Mesh.Define(stage, "/World/Ground")
    ground.CreatePointsAttr([(-half, y, -half), (half, y, -half), (half, y, half),
                             (-half, y, half)])
    ground.CreateFaceVertexCountsAttr([4])
    ground.CreateFaceVertexIndicesAttr([0, 3, 2, 1])  # counter-clockwise seen from above
    ground.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    ground.CreateDisplayColorAttr([Gf.Vec3f(0.6, 0.6, 0.62)])
    return ground


def define_card(stage, path: str, center, size, yaw: float, color):
    """A double-sided upright quad of `size` (width, height) standing on its bottom edge at
    `center` (x, y, z), turned `yaw` degrees about +Y from facing +Z."""
    (w, h), a = size, math.radians(yaw)
    right = np.array([math.cos(a), 0.0, -math.sin(a)]) * w / 2
    bottom, up = np.asarray(center, float), np.array([0.0, h, 0.0])
    card = UsdGeom.Mesh.Define(stage, path)
    card.CreatePointsAttr([Gf.Vec3f(*map(float, p)) for p in
                           (bottom - right, bottom + right, bottom + right + up,
                            bottom - right + up)])
    card.CreateFaceVertexCountsAttr([4])
    card.CreateFaceVertexIndicesAttr([0, 1, 2, 3])  # counter-clockwise seen from the front
    card.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    card.CreateDoubleSidedAttr(True)
    card.CreateDisplayColorAttr([Gf.Vec3f(*color)])
    return card


VARIANTS = ("six-lights", "cards")


def write_stage(path: str, triangles: int = 1_300_000, variant: str = "six-lights") -> str:
    """Write the bench stage `variant` (one of VARIANTS) with a blob of about `triangles`
    triangles to `path` (.usdc or .usda); returns `path`. ValueError for an unknown variant."""
    if variant not in VARIANTS:
        raise ValueError(f"variant {variant!r}: expected one of {', '.join(VARIANTS)}")
    stage = Usd.Stage.CreateNew(path)
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    define_blob(stage, triangles)
    define_ground(stage, half=12.0, y=-1.15)
    cards = variant == "cards"
    if cards:
        for k, (center, size, yaw, color) in enumerate((
                ((-2.1, -1.15, -1.6), (1.1, 1.7), 35.0, (0.35, 0.55, 0.7)),
                ((2.2, -1.15, -1.9), (1.2, 1.4), -40.0, (0.75, 0.7, 0.35)),
                ((-0.9, -1.15, -4.0), (3.0, 2.6), 5.0, (0.5, 0.5, 0.55)))):
            define_card(stage, f"/World/Cards/Card{k}", center, size, yaw, color)

    def shadowed(light, color, intensity):
        light.CreateColorAttr(Gf.Vec3f(*color))
        light.CreateIntensityAttr(intensity)
        UsdLux.ShadowAPI.Apply(light.GetPrim()).CreateShadowEnableAttr(True)

    for k, (pos, color) in enumerate((((2.5, 3.0, 2.0), (1.0, 0.9, 0.8)),
                                      ((-3.0, 2.0, 1.5), (0.6, 0.7, 1.0)),
                                      ((0.5, 4.0, -3.0), (1.0, 0.8, 0.9)))):
        light = UsdLux.SphereLight.Define(stage, f"/World/Lights/Lamp{k}")
        light.AddTranslateOp().Set(Gf.Vec3d(*pos))
        shadowed(light, color, 0.25)
    suns = (((-50, 30, 0), (1.0, 1.0, 0.95)), ((-35, -60, 0), (0.8, 0.85, 1.0)),
            ((-70, 160, 0), (1.0, 0.9, 0.7)))
    for k, (rot, color) in enumerate(suns[:2] if cards else suns):
        light = UsdLux.DistantLight.Define(stage, f"/World/Lights/Sun{k}")
        light.AddRotateXYZOp().Set(Gf.Vec3f(*rot))
        shadowed(light, color, 0.2)
    dome = UsdLux.DomeLight.Define(stage, "/World/Lights/Sky")
    dome.CreateIntensityAttr(0.15)

    camera = define_camera_and_settings(stage, RESOLUTION)
    camera.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.6, 4.2))
    camera.AddRotateXOp().Set(-10.0)
    stage.GetRootLayer().Save()
    return path


def define_camera_and_settings(stage, resolution):
    """/World/Camera (35 mm lens, 36 mm aperture of the image's aspect; the caller places it)
    and /Render/Settings rendering it at `resolution`; /World becomes the default prim."""
    camera = UsdGeom.Camera.Define(stage, "/World/Camera")
    camera.CreateFocalLengthAttr(35.0)
    camera.CreateHorizontalApertureAttr(36.0)
    camera.CreateVerticalApertureAttr(36.0 * resolution[1] / resolution[0])
    settings = UsdRender.Settings.Define(stage, "/Render/Settings")
    settings.CreateResolutionAttr(Gf.Vec2i(*resolution))
    settings.CreateCameraRel().SetTargets([camera.GetPath()])
    stage.SetMetadata("renderSettingsPrimPath", "/Render/Settings")
    stage.SetDefaultPrim(stage.GetPrimAtPath("/World"))
    return camera


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out")
    parser.add_argument("--triangles", type=int, default=1_300_000)
    parser.add_argument("--variant", choices=VARIANTS, default="six-lights")
    args = parser.parse_args()
    print(write_stage(args.out, args.triangles, args.variant))
