"""The lighting sum (docs/contract.md, "The sum"), per RGB channel:

    I = ma·Ia + Σ_lights [ md·Is·max(0, N·L) + ms·Is·max(0, R·V)^mh ],  R = 2(N·L)N − L

diffuse and specular are 0 where V·N < 0; specular is also 0 where L·N < 0.

In physical light units (docs/contract.md, "Physical light units") each light sample i brings
the irradiance E_i (the receiver's cosine included) from direction ω_i, and the sum becomes

    I = ma·Ia + Σ_lights Σ_i (E_i/π) [ md + ms·max(0, R_i·V)^mh ],  R_i = 2(N·ω_i)N − ω_i
"""
from __future__ import annotations

import dataclasses
import math

import warp as wp

from .runtime import DEVICE
from .scene import Materials


@wp.struct
class MaterialData:
    ambient: wp.array(dtype=wp.vec3)    # ma
    diffuse: wp.array(dtype=wp.vec3)    # md
    specular: wp.array(dtype=wp.vec3)   # ms
    shininess: wp.array(dtype=wp.float32)  # mh
    texture: wp.array(dtype=wp.int32)      # diffuse texture, −1 for none
    diffuse_scale: wp.array(dtype=wp.float32)  # md = diffuse_scale · texture colour
    vertex_color: wp.array(dtype=wp.int32)     # 1: ma = md = the interpolated displayColor


@dataclasses.dataclass(frozen=True)
class ShadeFeatures:
    specular: bool  # some material has ms ≠ 0
    textures: bool = False  # some material samples a diffuse texture or interpolated colours


@wp.func
def specular_lobe(materials: MaterialData, m: int, n: wp.vec3, v: wp.vec3, l: wp.vec3,
                  n_dot_l: float, weight: wp.vec3) -> wp.vec3:
    """ms·weight·max(0, R·V)^mh with R = 2(N·L)N − L, for N·L ≥ 0 (the caller checks); 0^0 = 1
    as in C."""
    r = 2.0 * n_dot_l * n - l
    lobe = wp.pow(wp.max(0.0, wp.dot(r, v)), materials.shininess[m])
    return wp.cw_mul(materials.specular[m], weight) * lobe


def make_light_term(features: ShadeFeatures):
    SPECULAR = features.specular

    @wp.func
    def light_term(materials: MaterialData, m: int, md: wp.vec3, n: wp.vec3, v: wp.vec3,
                   l: wp.vec3, intensity: wp.vec3) -> wp.vec3:
        """One light's diffuse + specular at a point where V·N ≥ 0 (the caller checks); md is
        the diffuse coefficient there (the material's, or its texture's)."""
        n_dot_l = wp.dot(n, l)
        color = wp.cw_mul(md, intensity) * wp.max(0.0, n_dot_l)
        if wp.static(SPECULAR):
            if n_dot_l >= 0.0:
                color = color + specular_lobe(materials, m, n, v, l, n_dot_l, intensity)
        return color

    return light_term


def make_irradiance_term(features: ShadeFeatures):
    SPECULAR = features.specular

    @wp.func
    def irradiance_term(materials: MaterialData, m: int, md: wp.vec3, n: wp.vec3, v: wp.vec3,
                        l: wp.vec3, irradiance: wp.vec3) -> wp.vec3:
        """One light sample's (E/π)·(md + ms·max(0, R·V)^mh) at a point where V·N ≥ 0 (the
        caller checks): Lambertian diffuse md·E/π, and the classic Phong lobe weighted by the
        same E/π. `irradiance` E already holds max(0, N·L), so it is 0 where L·N < 0."""
        radiance = irradiance * float(1.0 / math.pi)
        color = wp.cw_mul(md, radiance)
        if wp.static(SPECULAR):
            n_dot_l = wp.dot(n, l)
            if n_dot_l >= 0.0:
                color = color + specular_lobe(materials, m, n, v, l, n_dot_l, radiance)
        return color

    return irradiance_term


def material_data(materials: Materials) -> MaterialData:
    data = MaterialData()
    data.ambient = wp.array(materials.ambient, dtype=wp.vec3, device=DEVICE)
    data.diffuse = wp.array(materials.diffuse, dtype=wp.vec3, device=DEVICE)
    data.specular = wp.array(materials.specular, dtype=wp.vec3, device=DEVICE)
    data.shininess = wp.array(materials.shininess, dtype=wp.float32, device=DEVICE)
    data.texture = wp.array(materials.texture, dtype=wp.int32, device=DEVICE)
    data.diffuse_scale = wp.array(materials.diffuse_scale, dtype=wp.float32, device=DEVICE)
    data.vertex_color = wp.array(materials.vertex_color, dtype=wp.int32, device=DEVICE)
    return data
