"""Lights as the kernels see them: point and distant lights with intensity Is, and the ambient Ia.

(How UsdLux prims become these is `warpshade.usd.lights`.) No light falls off with distance.
"""
from __future__ import annotations

import warp as wp

from .runtime import DEVICE
from .scene import LIGHT_POINT, Lights

# Shadow rays towards a distant light are unbounded.
UNBOUNDED = 1.0e30


@wp.struct
class LightData:
    count: int
    kind: wp.array(dtype=wp.int32)
    vector: wp.array(dtype=wp.vec3)      # point: world position; distant: unit vector to light
    intensity: wp.array(dtype=wp.vec3)   # Is per channel
    shadowed: wp.array(dtype=wp.int32)
    ambient: wp.vec3                     # Ia per channel


@wp.struct
class LightSample:
    direction: wp.vec3  # unit L, from the point towards the light
    distance: float     # to the light; UNBOUNDED for distant lights


@wp.func
def sample_light(lights: LightData, k: int, p: wp.vec3) -> LightSample:
    """L and the distance to light `k` as seen from world point `p`."""
    s = LightSample()
    if lights.kind[k] == LIGHT_POINT:
        to_light = lights.vector[k] - p
        s.distance = wp.length(to_light)
        s.direction = to_light / s.distance
    else:
        s.direction = lights.vector[k]
        s.distance = UNBOUNDED
    return s


def light_data(lights: Lights) -> LightData:
    data = LightData()
    data.count = lights.count
    data.kind = wp.array(lights.kind, dtype=wp.int32, device=DEVICE)
    data.vector = wp.array(lights.vector, dtype=wp.vec3, device=DEVICE)
    data.intensity = wp.array(lights.intensity, dtype=wp.vec3, device=DEVICE)
    data.shadowed = wp.array(lights.shadowed, dtype=wp.int32, device=DEVICE)
    data.ambient = wp.vec3(*[float(c) for c in lights.ambient])
    return data
