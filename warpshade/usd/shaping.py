"""UsdLux.ShapingAPI read into the light gate (docs/contract.md, "Light shaping"), in both units.

The definitions are UsdLux's (openusd.org, user_guides/schemas/usdLux/ShapingAPI), with θ the
angle between the light's primary axis (its world −Z) and the emission direction:

- cone: θ_cutoff = radians(inputs:shaping:cone:angle); the emission is 0 where θ > θ_cutoff;
- softness: θ_smoothStart = lerp(softness, θ_cutoff, 0) = (1 − softness)·θ_cutoff, softness
  clamped to [0, 1]; the emission is multiplied by 1 − smoothstep(θ_smoothStart, θ_cutoff, θ);
- focus (values ≤ 0 ignored): focusFactor = |cos θ|^focus, and the emission is multiplied by
  lerp(focusFactor, focusTint, 1) = focusTint + focusFactor·(1 − focusTint), as hdEmbree, the
  UsdLux reference renderer, applies it (the docs leave open how the tint combines).

The light's surface normal the docs name for focus is, for a rect or disk, the normal of its
plane; for the other lights (points in classic units) the −Z axis stands for it, as in hdEmbree.
The API applied with only its fallbacks (cone 90°, softness 0, focus 0) keeps a sphere or point
light to its −Z hemisphere, as the definitions say. IES profiles are not modelled (warned).
"""
from __future__ import annotations

import numpy as np
from pxr import Sdf, UsdLux

from ..errors import SceneError

# The gate's shaping parameters for a light without ShapingAPI: nothing cut, no focus.
NO_SHAPING = (np.pi, np.pi, 0.0)


def _value(prim, attr, time) -> float:
    value = attr.Get(time)
    if value is None or not np.isfinite(value):
        raise SceneError(f"{value!r} is not a finite number", prim=str(prim.GetPath()),
                         attribute=attr.GetName())
    return float(value)


def read_shaping(prim, time, diag):
    """(θ_cutoff, θ_smoothStart, focus) and focusTint of a light with ShapingAPI applied, or
    None when it has none or its shaping changes nothing (a cone of 180° or more, no focus).
    Raises SceneError naming the attribute of a value that is not finite, or a negative angle.
    """
    if not prim.HasAPI(UsdLux.ShapingAPI):
        return None
    shaping = UsdLux.ShapingAPI(prim)
    path = str(prim.GetPath())
    ies = shaping.GetShapingIesFileAttr().Get(time)
    if ies is not None and (getattr(ies, "path", None) or not isinstance(ies, Sdf.AssetPath)):
        diag.warn("light IES profiles (ShapingAPI ies:file) are ignored", path)
    angle = _value(prim, shaping.GetShapingConeAngleAttr(), time)
    if angle < 0.0:
        raise SceneError(f"{angle:g} is negative", prim=path,
                         attribute=shaping.GetShapingConeAngleAttr().GetName())
    softness = min(max(_value(prim, shaping.GetShapingConeSoftnessAttr(), time), 0.0), 1.0)
    focus = max(_value(prim, shaping.GetShapingFocusAttr(), time), 0.0)
    tint = np.asarray(shaping.GetShapingFocusTintAttr().Get(time), np.float64)
    if not np.all(np.isfinite(tint)):
        raise SceneError(f"{tint.tolist()!r} is not finite", prim=path,
                         attribute=shaping.GetShapingFocusTintAttr().GetName())
    cutoff = np.radians(angle)
    if cutoff >= np.pi and focus == 0.0:
        return None
    return (min(cutoff, np.pi), (1.0 - softness) * min(cutoff, np.pi), focus), tint
