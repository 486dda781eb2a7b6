"""Small in-memory USD stages for tests, built with pxr, and the closed forms they are checked
against. Conventions: Y-up; the orthographic test camera looks down −Z."""
from __future__ import annotations

import numpy as np
from pxr import Gf, Sdf, Usd, UsdGeom, UsdLux, UsdShade

import warpshade


def new_stage(up_axis: str = "Y") -> Usd.Stage:
    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z if up_axis == "Z" else UsdGeom.Tokens.y)
    return stage


def set_matrix(prim, world_from_local: np.ndarray) -> None:
    """Author a 4×4 column-convention matrix as the prim's transform (USD is row-convention)."""
    op = UsdGeom.Xformable(prim).AddTransformOp()
    op.Set(Gf.Matrix4d(*np.asarray(world_from_local, np.float64).T.ravel().tolist()))


def rotation_to(z_axis) -> np.ndarray:
    """A rotation whose third column (local +Z in world) is `z_axis`."""
    z = np.asarray(z_axis, np.float64)
    z = z / np.linalg.norm(z)
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, :3] = np.stack([x, y, z], axis=1)
    return m


def ortho_camera(stage, path="/Cam", center=(0.0, 0.0, 10.0), size=(4.0, 3.0)):
    """Orthographic camera at `center` looking down −Z, seeing `size` world units."""
    cam = UsdGeom.Camera.Define(stage, path)
    cam.CreateProjectionAttr(UsdGeom.Tokens.orthographic)
    cam.CreateHorizontalApertureAttr(size[0] * 10.0)  # tenths of a unit
    cam.CreateVerticalApertureAttr(size[1] * 10.0)
    cam.AddTranslateOp().Set(Gf.Vec3d(*center))
    return cam


def perspective_camera(stage, path="/Cam", world_from_camera=None, focal=35.0,
                       aperture=(24.0, 18.0)):
    cam = UsdGeom.Camera.Define(stage, path)
    cam.CreateFocalLengthAttr(focal)
    cam.CreateHorizontalApertureAttr(aperture[0])
    cam.CreateVerticalApertureAttr(aperture[1])
    if world_from_camera is not None:
        set_matrix(cam.GetPrim(), world_from_camera)
    return cam


def ortho_pixel_points(width, height, center=(0.0, 0.0, 10.0), size=(4.0, 3.0)):
    """World (x, y) of each pixel centre's ray for `ortho_camera` (row 0 at the top), with the
    view conformed to the image by expandAperture (UsdRender's fallback policy)."""
    i = np.arange(width) + 0.5
    j = np.arange(height) + 0.5
    image, view = width / height, size[0] / size[1]
    size = (size[1] * image, size[1]) if image > view else (size[0], size[0] / image)
    x = center[0] + (2.0 * i / width - 1.0) * size[0] / 2.0
    y = center[1] + (1.0 - 2.0 * j / height) * size[1] / 2.0
    return np.meshgrid(x, y)


def _light_common(light, color, intensity, exposure, shadow):
    light.CreateColorAttr(Gf.Vec3f(*color))
    light.CreateIntensityAttr(float(intensity))
    light.CreateExposureAttr(float(exposure))
    if shadow is not None:
        UsdLux.ShadowAPI.Apply(light.GetPrim()).CreateShadowEnableAttr(bool(shadow))
    return light


def distant_light(stage, path, to_light, color=(1, 1, 1), intensity=1.0, exposure=0.0,
                  shadow=None):
    """A DistantLight whose world +Z axis (the direction L towards it) is `to_light`."""
    light = UsdLux.DistantLight.Define(stage, path)
    set_matrix(light.GetPrim(), rotation_to(to_light))
    return _light_common(light, color, intensity, exposure, shadow)


def sphere_light(stage, path, position, color=(1, 1, 1), intensity=1.0, exposure=0.0,
                 shadow=None):
    light = UsdLux.SphereLight.Define(stage, path)
    light.AddTranslateOp().Set(Gf.Vec3d(*position))
    return _light_common(light, color, intensity, exposure, shadow)


def dome_light(stage, path="/Dome", color=(1, 1, 1), intensity=1.0, exposure=0.0):
    return _light_common(UsdLux.DomeLight.Define(stage, path), color, intensity, exposure, None)


def phong_material(stage, path, ambient=(0, 0, 0), diffuse=(0.5, 0.5, 0.5), specular=(0, 0, 0),
                   shininess=10.0):
    material = UsdShade.Material.Define(stage, path)
    shader = UsdShade.Shader.Define(stage, path + "/Phong")
    shader.CreateIdAttr("WarpshadePhong")
    for name, value in (("ambient", ambient), ("diffuse", diffuse), ("specular", specular)):
        if value is not None:
            shader.CreateInput(name, Sdf.ValueTypeNames.Color3f).Set(Gf.Vec3f(*value))
    if shininess is not None:
        shader.CreateInput("shininess", Sdf.ValueTypeNames.Float).Set(float(shininess))
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    return material


def preview_material(stage, path, **inputs):
    """UsdPreviewSurface with the given inputs (diffuseColor, specularColor, roughness,
    metallic, useSpecularWorkflow)."""
    material = UsdShade.Material.Define(stage, path)
    shader = UsdShade.Shader.Define(stage, path + "/Preview")
    shader.CreateIdAttr("UsdPreviewSurface")
    types = {"diffuseColor": Sdf.ValueTypeNames.Color3f,
             "specularColor": Sdf.ValueTypeNames.Color3f,
             "roughness": Sdf.ValueTypeNames.Float, "metallic": Sdf.ValueTypeNames.Float,
             "useSpecularWorkflow": Sdf.ValueTypeNames.Int}
    for name, value in inputs.items():
        value = Gf.Vec3f(*value) if types[name] == Sdf.ValueTypeNames.Color3f else value
        shader.CreateInput(name, types[name]).Set(value)
    material.CreateSurfaceOutput().ConnectToSource(shader.ConnectableAPI(), "surface")
    return material


def bind(gprim, material):
    UsdShade.MaterialBindingAPI.Apply(gprim.GetPrim()).Bind(material)
    return gprim


def mesh(stage, path, points, counts, indices, **attrs):
    m = UsdGeom.Mesh.Define(stage, path)
    m.CreatePointsAttr([Gf.Vec3f(*p) for p in points])
    m.CreateFaceVertexCountsAttr(list(counts))
    m.CreateFaceVertexIndicesAttr(list(indices))
    m.CreateSubdivisionSchemeAttr(attrs.pop("subdivisionScheme", "none"))
    for name, value in attrs.items():
        m.GetPrim().GetAttribute(name).Set(value)
    return m


def quad(stage, path, half=1.0, z=0.0, **attrs):
    """A square in the plane z, counter-clockwise seen from +Z (front faces +Z)."""
    points = [(-half, -half, z), (half, -half, z), (half, half, z), (-half, half, z)]
    return mesh(stage, path, points, [4], [0, 1, 2, 3], **attrs)


def half_plane_stage(ball: bool = False):
    """A lit quad covering x < 0.05, the middle of a pixel column (columns are 0.1 wide at
    `ortho_camera`'s 40 pixels across; a column boundary at 0.0 and 0.1); with `ball`, a sphere in
    front of it too."""
    stage = new_stage()
    ortho_camera(stage)
    m = UsdGeom.Mesh.Define(stage, "/Half")
    m.CreatePointsAttr([(-3, -3, 0), (0.05, -3, 0), (0.05, 3, 0), (-3, 3, 0)])
    m.CreateFaceVertexCountsAttr([4])
    m.CreateFaceVertexIndicesAttr([0, 1, 2, 3])
    distant_light(stage, "/Sun", (0, 0, 1))
    if ball:
        sphere = UsdGeom.Sphere.Define(stage, "/Ball")
        sphere.CreateRadiusAttr(0.8)
        sphere.AddTranslateOp().Set((0.4, 0.2, 1.0))
    return stage


def render(stage, resolution, camera="/Cam", **settings) -> np.ndarray:
    """Render with the library; float64 (H, W, 4) for comparisons."""
    result = warpshade.render_stage(
        stage, warpshade.RenderSettings(resolution=resolution, camera=camera, **settings))
    return result.image.astype(np.float64)


def phong(n, l, v, ma, md, ms, mh, ia, is_):
    """The lighting sum for one light, float64, broadcasting over leading axes (the test's own
    transcription of docs/contract.md)."""
    n, l, v = (np.asarray(a, np.float64) for a in (n, l, v))
    ndl = np.sum(n * l, axis=-1, keepdims=True)
    vdn = np.sum(v * n, axis=-1, keepdims=True)
    r = 2.0 * ndl * n - l
    rdv = np.sum(r * v, axis=-1, keepdims=True)
    diffuse = np.asarray(md) * np.asarray(is_) * np.maximum(0.0, ndl)
    specular = np.asarray(ms) * np.asarray(is_) * np.maximum(0.0, rdv) ** mh
    front = vdn >= 0.0
    return (np.asarray(ma) * np.asarray(ia) + np.where(front, diffuse, 0.0)
            + np.where(front & (ndl >= 0.0), specular, 0.0))
