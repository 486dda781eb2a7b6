"""A textured DomeLight's contribution to the ambient Ia (docs/contract.md, "Lights"): its
texture's mean radiance over the sphere of directions, each texel weighted by the solid angle
it covers.

Latitude-longitude images (`inputs:texture:format` "latlong", or "automatic"), as the DomeLight
documentation lays them out: row j of H spans latitudes π/2 − jπ/H down to π/2 − (j+1)π/H, so
each of its W texels covers (2π/W)·(sin lat_top − sin lat_bottom) steradians, and the mean is

    Σ_j (sin lat_top(j) − sin lat_bottom(j)) · mean_i texel(i, j)  /  2

(the bands' solid angles sum to 4π, over W texels of 2π/W). The mean does not depend on the
dome's orientation. Other formats are warned about and the texture ignored (uniform dome).
"""
from __future__ import annotations

import functools
import os

import numpy as np
from pxr import Sdf

from .textures import load_image

LATLONG_FORMATS = ("latlong", "automatic")


def latlong_mean(texels: np.ndarray) -> np.ndarray:
    """The solid-angle weighted mean (RGB, float64) of an (H, W, 3) latlong image, row 0 at
    the top (latitude +π/2)."""
    height = texels.shape[0]
    latitude = np.pi / 2.0 - np.pi * np.arange(height + 1) / height  # band edges, top down
    band = np.sin(latitude[:-1]) - np.sin(latitude[1:])              # Σ band = 2
    rows = texels.astype(np.float64).mean(axis=1)                    # (H, 3)
    return band @ rows / 2.0


@functools.lru_cache(maxsize=8)
def _file_mean(resolved: str, mtime: float, size: int) -> np.ndarray:
    """The mean of a resolved image (a file, or a .usdz member), cached while the file (the
    package) keeps its time and size."""
    return latlong_mean(load_image(resolved, "auto")[..., :3])


def dome_texture_mean(prim, time, diag) -> np.ndarray | None:
    """The mean radiance factor of the dome's texture (RGB), or None when it has no texture,
    its format is not latlong, or the file cannot be read (warned)."""
    attr = prim.GetAttribute("inputs:texture:file")
    asset = attr.Get(time) if attr else None
    path = str(prim.GetPath())
    if asset is not None and not isinstance(asset, Sdf.AssetPath):
        diag.warn("dome light textures whose file is not an asset path are ignored (uniform "
                  "ambient)", f"{path} (inputs:texture:file is {type(asset).__name__})")
        return None
    if asset is None or not asset.path:
        return None
    format_attr = prim.GetAttribute("inputs:texture:format")
    layout = str(format_attr.Get(time)) if format_attr and format_attr.Get(time) else "automatic"
    if layout not in LATLONG_FORMATS:
        diag.warn(f"dome light textures of format {layout} are ignored (uniform ambient)", path)
        return None
    resolved = asset.resolvedPath  # through Ar: a file, or a member of a .usdz package
    if not resolved:
        diag.warn("dome light textures that cannot be found are ignored (uniform ambient)",
                  f"{path} ({asset.path})")
        return None
    try:
        stat = os.stat(resolved.split("[", 1)[0])
        return _file_mean(resolved, stat.st_mtime, stat.st_size)
    except (OSError, ValueError) as error:
        diag.warn("dome light textures that cannot be read are ignored (uniform ambient)",
                  f"{path} ({asset.path}: {error})")
        return None
