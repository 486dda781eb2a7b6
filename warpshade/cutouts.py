"""Cut-outs (docs/contract.md, "Cut-outs"): a surface whose material has opacityThreshold > 0 is
not there where its opacity (constant, primvar or a texture's channel) is below the threshold,
for camera and shadow rays alike. `accel`'s queries stop at the closest hit; here a hit on a
cut-away part is stepped past and the query goes on behind it, up to `MAX_LAYERS` times.

Only kernels of scenes with a cut-out use the loop (`KernelFeatures.cutouts`); elsewhere the
queries are `accel`'s own, unchanged.
"""
from __future__ import annotations

import warp as wp

from .accel import HIT_ROUND_CONE, HIT_SHAPE, GeometryData, Hit
from .materials import MaterialData, opacity_at
from .surface import SurfaceData, hit_corners
from .textures import TextureData

# Cut-away layers a ray passes at most; behind the last one it counts as a miss (a camera
# ray) or unoccluded (a shadow ray). Foliage cards rarely stack deeper along one ray.
MAX_LAYERS = 64


def make_visible_queries(closest_hit, occluded, cutouts: bool):
    """(visible_hit, visible_occluded): `accel`'s closest-hit and any-hit queries that pass
    through cut-away parts when `cutouts`, taking the surface, material and texture arrays
    and `step`, how far past a cut-away hit the query resumes (a scene-scaled length: the
    same surface is not found again)."""
    CUTOUTS = cutouts

    @wp.func
    def cut_away(g: GeometryData, a: SurfaceData, materials: MaterialData,
                 textures: TextureData, hit: Hit) -> bool:
        """Whether the hit lies where its material's opacity is below its threshold."""
        m = int(0)
        if hit.kind == HIT_SHAPE:
            m = a.shape_material[hit.primitive]
        elif hit.kind == HIT_ROUND_CONE:
            m = g.round_cones.material[hit.primitive]
        else:
            m = a.tri_material[hit.primitive]
        threshold = materials.opacity_threshold[m]
        away = False
        if threshold > 0.0:
            away = opacity_at(materials, textures, a.primvars, m, hit_corners(hit)) < threshold
        return away

    @wp.func
    def visible_hit(g: GeometryData, a: SurfaceData, materials: MaterialData,
                    textures: TextureData, origin: wp.vec3, direction: wp.vec3, t_max: float,
                    step: float) -> Hit:
        """The closest hit in (0, t_max) that is not cut away (hit.t from `origin`)."""
        hit = closest_hit(g, origin, direction, t_max)
        if wp.static(CUTOUTS):
            travelled = float(0.0)
            layers = int(0)
            while hit.found != 0 and cut_away(g, a, materials, textures, hit):
                layers += 1
                travelled = travelled + hit.t + step
                if layers > MAX_LAYERS or travelled >= t_max:
                    hit.found = 0
                    hit.t = t_max
                    break
                hit = closest_hit(g, origin + travelled * direction, direction,
                                  t_max - travelled)
            if hit.found != 0:
                hit.t = hit.t + travelled
        return hit

    @wp.func
    def visible_occluded(g: GeometryData, a: SurfaceData, materials: MaterialData,
                         textures: TextureData, origin: wp.vec3, direction: wp.vec3,
                         t_max: float, step: float, key: int) -> bool:
        """Whether a surface that is not cut away lies along the ray in (0, t_max); `key` as
        `accel`'s `occluded` takes it."""
        blocked = False
        if wp.static(CUTOUTS):
            blocked = visible_hit(g, a, materials, textures, origin, direction, t_max,
                                  step).found != 0
        else:
            blocked = occluded(g, origin, direction, t_max, key)
        return blocked

    return visible_hit, visible_occluded
