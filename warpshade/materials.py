"""Materials as the kernels see them: the Phong coefficients per material, where a surface's
colour comes from, and the UsdPreviewSurface inputs that vary over a surface, evaluated per hit
(`preview_inputs`). How UsdPreviewSurface networks become these is `warpshade.usd.materials`."""
from __future__ import annotations

import numpy as np
import warp as wp

from .runtime import DEVICE
from .scene import (INPUT_COUNT, INPUT_DIFFUSE, INPUT_METALLIC, INPUT_OPACITY,
                    INPUT_ROUGHNESS, INPUT_SPECULAR, Materials)
from .textures import TextureData, sample_texture

# Roughness is clamped away from 0 so that mh = 2/r⁴ − 2 stays finite (≤ 319998).
MIN_ROUGHNESS = 0.05
# Reflectance at normal incidence of a dielectric in the metallic workflow.
DIELECTRIC_F0 = 0.04


@wp.struct
class MaterialData:
    ambient: wp.array(dtype=wp.vec3)    # ma
    diffuse: wp.array(dtype=wp.vec3)    # md
    specular: wp.array(dtype=wp.vec3)   # ms
    shininess: wp.array(dtype=wp.float32)  # mh
    vertex_color: wp.array(dtype=wp.int32)     # 1: ma = md = the interpolated displayColor
    varying: wp.array(dtype=wp.int32)          # 1: some input comes from a source
    input_value: wp.array(dtype=wp.vec4)       # INPUT_COUNT per material
    input_source: wp.array(dtype=wp.int32)     # INPUT_COUNT per material, −1 constant
    specular_workflow: wp.array(dtype=wp.int32)
    opacity_threshold: wp.array(dtype=wp.float32)
    source_texture: wp.array(dtype=wp.int32)
    source_slot: wp.array(dtype=wp.int32)
    source_channel: wp.array(dtype=wp.int32)
    source_fallback: wp.array(dtype=wp.vec4)
    source_st: wp.array(dtype=wp.vec3)         # two rows per source: st' = row · (s, t, 1)


def material_data(materials: Materials) -> MaterialData:
    arr = lambda a, dtype: wp.array(np.ascontiguousarray(a), dtype=dtype,  # noqa: E731
                                    device=DEVICE)
    data = MaterialData()
    data.ambient = arr(materials.ambient, wp.vec3)
    data.diffuse = arr(materials.diffuse, wp.vec3)
    data.specular = arr(materials.specular, wp.vec3)
    data.shininess = arr(materials.shininess, wp.float32)
    data.vertex_color = arr(materials.vertex_color, wp.int32)
    data.varying = arr(materials.varying.astype(np.int32), wp.int32)
    data.input_value = arr(materials.input_value.reshape(-1, 4), wp.vec4)
    data.input_source = arr(materials.input_source.reshape(-1), wp.int32)
    data.specular_workflow = arr(materials.specular_workflow, wp.int32)
    data.opacity_threshold = arr(materials.opacity_threshold, wp.float32)
    data.source_texture = arr(materials.source_texture, wp.int32)
    data.source_slot = arr(materials.source_slot, wp.int32)
    data.source_channel = arr(materials.source_channel, wp.int32)
    data.source_fallback = arr(materials.source_fallback.reshape(-1, 4), wp.vec4)
    data.source_st = arr(materials.source_st.reshape(-1, 3), wp.vec3)
    return data


@wp.struct
class Primvars:
    """The primvars material sources read, per triangle corner: triangle t's corner c of slot
    s is values[index[(t · slots + s) · 3 + c]], index −1 where the mesh lacks it."""

    values: wp.array(dtype=wp.vec4)
    index: wp.array(dtype=wp.int32)
    slots: int


@wp.struct
class Corners:
    """Where a hit reads primvars: its triangle row and barycentrics (as
    wp.mesh_eval_position's); row −1 on a shape (no primvars: sources give their fallbacks)."""

    row: int
    u: float
    v: float


@wp.func
def source_value(materials: MaterialData, textures: TextureData, pv: Primvars, k: int,
                 at: Corners) -> wp.vec4:
    """Source k at a hit: its primvar interpolated over the triangle (or its fallback), then,
    for a texture, the texture at st = source_st · (value.xy, 1); one channel as grey."""
    value = materials.source_fallback[k]
    slot = materials.source_slot[k]
    if slot >= 0 and at.row >= 0:
        b = (at.row * pv.slots + slot) * 3
        i0 = pv.index[b]
        i1 = pv.index[b + 1]
        i2 = pv.index[b + 2]
        if i0 >= 0 and i1 >= 0 and i2 >= 0:
            value = (at.u * pv.values[i0] + at.v * pv.values[i1]
                     + (1.0 - at.u - at.v) * pv.values[i2])
    texture = materials.source_texture[k]
    if texture >= 0:
        st = wp.vec3(value[0], value[1], 1.0)
        value = sample_texture(textures, texture,
                               wp.vec2(wp.dot(materials.source_st[2 * k], st),
                                       wp.dot(materials.source_st[2 * k + 1], st)))
    channel = materials.source_channel[k]
    if channel >= 0:
        g = value[channel]
        value = wp.vec4(g, g, g, g)
    return value


@wp.func
def input_at(materials: MaterialData, textures: TextureData, pv: Primvars, m: int, which: int,
             at: Corners) -> wp.vec4:
    """Input `which` (INPUT_*) of material m at a hit: its source's value, else its constant."""
    k = materials.input_source[m * INPUT_COUNT + which]
    value = materials.input_value[m * INPUT_COUNT + which]
    if k >= 0:
        value = source_value(materials, textures, pv, k, at)
    return value


@wp.func
def opacity_at(materials: MaterialData, textures: TextureData,
               pv: Primvars, m: int, at: Corners) -> float:
    return input_at(materials, textures, pv, m, INPUT_OPACITY,
                    at)[0]


@wp.struct
class Coefficients:
    ma: wp.vec3
    md: wp.vec3
    ms: wp.vec3
    mh: float


@wp.func
def preview_inputs(materials: MaterialData, textures: TextureData,
                   pv: Primvars, m: int, at: Corners) -> Coefficients:
    """(ma, md, ms, mh) of UsdPreviewSurface material m at a hit, its inputs read from their
    sources (the mapping of `usd.materials.phong_from_preview_surface`)."""
    c = Coefficients()
    d = input_at(materials, textures, pv, m, INPUT_DIFFUSE, at)
    dc = wp.vec3(d[0], d[1], d[2])
    c.ma = dc
    c.mh = materials.shininess[m]
    if materials.input_source[m * INPUT_COUNT + INPUT_ROUGHNESS] >= 0:
        r = input_at(materials, textures, pv, m, INPUT_ROUGHNESS,
                     at)[0]
        r = wp.clamp(r, MIN_ROUGHNESS, 1.0)
        c.mh = 2.0 / (r * r * r * r) - 2.0
    if materials.specular_workflow[m] != 0:
        sc = input_at(materials, textures, pv, m, INPUT_SPECULAR,
                      at)
        c.md = dc
        c.ms = wp.vec3(sc[0], sc[1], sc[2])
    else:
        metal = input_at(materials, textures, pv, m,
                         INPUT_METALLIC, at)[0]
        c.md = dc * (1.0 - metal)
        c.ms = wp.vec3(DIELECTRIC_F0 * (1.0 - metal)) + dc * metal
    return c
