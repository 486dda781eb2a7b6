"""UsdRender products: each RenderProduct is one EXR (its productName) holding the colour and the
AOVs its orderedVars name, with the product's own camera, resolution, pixelAspectRatio and
aspectRatioConformPolicy when it has them."""
from __future__ import annotations

import dataclasses

from pxr import UsdRender

from ..errors import SceneError
from ..settings import check_resolution
from .camera import conform_attributes

# RenderVar sourceName → warpshade output. "color" is always written (R, G, B, A).
SOURCE_NAMES = {
    "color": "color", "Ci": "color", "rgba": "color", "C": "color",
    "depth": "depth", "z": "depth", "Z": "depth",
    "normal": "normal", "N": "normal",
    "albedo": "albedo", "diffuseColor": "albedo",
    "position": "position", "P": "position",
    "primId": "primId", "instanceId": "instanceId", "semantic": "semantic",
}
HALF_TYPES = {"half", "half2", "half3", "half4", "color3h", "color4h", "normal3h", "point3h"}


@dataclasses.dataclass
class Product:
    path: str                  # the productName (may hold a frame token)
    camera: str | None         # its own camera, else the settings'
    resolution: tuple[int, int] | None
    pixel_aspect: float | None     # its own pixelAspectRatio, else the settings'
    conform_policy: str | None     # its own aspectRatioConformPolicy, else the settings'
    aovs: tuple[str, ...]
    half_aovs: tuple[str, ...]


def read_products(render_settings, time, diag) -> list[Product]:
    """The products of a UsdRender.Settings prim (empty when it names none)."""
    if render_settings is None:
        return []
    stage = render_settings.GetPrim().GetStage()
    products = []
    for path in render_settings.GetProductsRel().GetForwardedTargets():
        prim = stage.GetPrimAtPath(path)
        if not prim or not prim.IsA(UsdRender.Product):
            raise SceneError(f"products: {path} is not a RenderProduct",
                             prim=str(render_settings.GetPath()))
        product = UsdRender.Product(prim)
        name = product.GetProductNameAttr().Get(time)
        if not name:
            raise SceneError("is empty", prim=str(path), attribute="productName")
        cameras = product.GetCameraRel().GetForwardedTargets()
        resolution = None
        if product.GetResolutionAttr().HasAuthoredValue():
            resolution = check_resolution(tuple(product.GetResolutionAttr().Get(time)),
                                          source=f"{path}.resolution")
        pixel_aspect, policy = conform_attributes(prim, time)
        aovs, half = [], []
        for var_path in product.GetOrderedVarsRel().GetForwardedTargets():
            var = UsdRender.Var(stage.GetPrimAtPath(var_path))
            source = var.GetSourceNameAttr().Get(time) if var else None
            output = SOURCE_NAMES.get(source or "")
            if output is None:
                diag.warn("RenderVars whose sourceName warpshade does not produce are skipped",
                          f"{var_path} ({source or 'no sourceName'})")
                continue
            if output != "color" and output not in aovs:
                aovs.append(output)
                if str(var.GetDataTypeAttr().Get(time)) in HALF_TYPES:
                    half.append(output)
        products.append(Product(path=str(name), camera=str(cameras[0]) if cameras else None,
                                resolution=resolution, pixel_aspect=pixel_aspect,
                                conform_policy=policy, aovs=tuple(aovs),
                                half_aovs=tuple(half)))
    return products
