"""Materials as the kernels see them: the Phong coefficients per material and where a surface's
colour comes from (how UsdPreviewSurface networks become these is `warpshade.usd.materials`)."""
from __future__ import annotations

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
