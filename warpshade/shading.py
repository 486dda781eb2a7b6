"""The lighting sum (docs/contract.md, "The sum"): one loop over the lights and their samples,
each sample (`lights.LightSample`: direction L, weight W, the cosine c the diffuse term still
applies) adding, per RGB channel,

    I = ma·Ia + Σ_lights Σ_samples [ md·W·c + ms·W·max(0, R·V)^mh ],  R = 2(N·L)N − L

unless a shadow ray finds something between the point and the light. Diffuse and specular are 0
where V·N < 0; specular is also 0 where L·N < 0. In classic units a light is one sample of
W = Is, c = max(0, N·L); in physical units (docs/contract.md, "Physical light units") sample i
brings W = E_i/(π·samples), c = 1 (the irradiance E_i holds the receiver's cosine). A gated
light's W is multiplied by its `lights.emission_gate` (one-sided classic emitters, ShapingAPI).
"""
from __future__ import annotations

import dataclasses

import warp as wp

from .accel import GeometryData
from .lights import UNBOUNDED, LightData, LightSample, emission_gate, light_sampler
from .materials import MaterialData
from .sampling import stratified_point
from .surface import Surface, SurfaceData
from .textures import TextureData

# Shadow-ray origin offset along the geometric normal (docs/contract.md, "Shadows"): a part that
# scales with the scene, so the offset holds at any unit scale, and a part that scales with the
# hit point's magnitude, to stay above float32 rounding of positions far from the origin.
OFFSET_SCENE_FRACTION = 1.0e-4
OFFSET_POSITION_FRACTION = 1.0e-5


@dataclasses.dataclass(frozen=True)
class ShadeFeatures:
    specular: bool  # some material has ms ≠ 0
    textures: bool = False  # some material input comes from a texture, primvar or vertex colour
    gated: bool = False     # some light is gated (one-sided classic emitters, ShapingAPI)


@wp.func
def specular_lobe(ms: wp.vec3, mh: float, n: wp.vec3, v: wp.vec3, l: wp.vec3,
                  n_dot_l: float, weight: wp.vec3) -> wp.vec3:
    """ms·weight·max(0, R·V)^mh with R = 2(N·L)N − L, for N·L ≥ 0 (the caller checks); 0^0 = 1
    as in C."""
    r = 2.0 * n_dot_l * n - l
    lobe = wp.pow(wp.max(0.0, wp.dot(r, v)), mh)
    return wp.cw_mul(ms, weight) * lobe


@wp.func
def shadow_lift(offset_scene: float, offset_position: float, p: wp.vec3,
                eye: wp.vec3) -> float:
    """How far a shadow ray starts off the surface (docs/contract.md, "Shadows"): |P − C|
    counts because float32 rounding grows with the distance from the camera."""
    e = p - eye
    return offset_scene + offset_position * wp.max(wp.abs(e[0]),
                                                   wp.max(wp.abs(e[1]), wp.abs(e[2])))


def make_light_term(features: ShadeFeatures):
    SPECULAR = features.specular

    @wp.func
    def light_term(materials: MaterialData, surface: Surface, s: LightSample) -> wp.vec3:
        """One light sample's diffuse + specular at a point where V·N ≥ 0 (the caller
        checks)."""
        n_dot_l = wp.dot(surface.n, s.direction)
        color = wp.cw_mul(surface.md, s.weight) * s.cosine
        if wp.static(SPECULAR):
            if n_dot_l >= 0.0:
                color = color + specular_lobe(surface.ms, surface.mh, surface.n, surface.wo,
                                              s.direction, n_dot_l, s.weight)
        return color

    return light_term


def make_shade(features: ShadeFeatures, occluded, shadows: bool, physical: bool):
    """The lighting sum at a surface point, for the kernel's features: `occluded` is the
    scene's any-hit query (`cutouts.make_visible_queries`), `shadows` whether any light casts
    shadows, `physical` the units."""
    light_term = make_light_term(features)
    sample_light = light_sampler(physical)
    SHADOWS, PHYSICAL, GATED = shadows, physical, features.gated

    @wp.func
    def shadowed(g: GeometryData, a: SurfaceData, materials: MaterialData,
                 textures: TextureData, surface: Surface, lift: float, s: LightSample,
                 key: int) -> bool:
        """Whether something lies between the point and the light sample: a shadow ray lifted
        to the light's side of the surface, up to the sample's end when it is bounded (`key`:
        the occlusion query's hint, `accel`'s `occluded`)."""
        side = 1.0
        if wp.dot(surface.ng, s.direction) < 0.0:
            side = -1.0
        start = surface.p + (side * lift) * surface.ng
        to_light = s.direction
        t_max = float(UNBOUNDED)
        if s.bounded != 0:
            delta = s.end - start
            t_max = wp.length(delta)
            to_light = delta / t_max
        return occluded(g, a, materials, textures, start, to_light, t_max, lift, key)

    @wp.func
    def shade(g: GeometryData, a: SurfaceData, materials: MaterialData,
              textures: TextureData, lights: LightData, surface: Surface, lift: float,
              light_key: int, shadow_key: int) -> wp.vec3:
        """I at `surface`; `lift` is the shadow rays' offset (`shadow_lift`), `light_key` the
        (pixel, pixel sample)'s key of the light samples' random numbers (physical units).
        Light k's shadow rays take occlusion hint key `shadow_key` + k: the caller gives
        each run of neighbouring points traced one after the other (a tile) keys of its own,
        so that each light's hint follows its shadows across them."""
        color = wp.cw_mul(surface.ma, lights.ambient)
        if wp.dot(surface.wo, surface.n) < 0.0:
            return color  # seen from behind: diffuse and specular are 0
        for k in range(lights.count):
            count = lights.samples[k]
            nx = lights.strata[k]
            ny = count / nx
            rng = wp.uint32(0)
            if wp.static(PHYSICAL):
                # One stream per (pixel, pixel sample, light), two numbers per light sample.
                rng = wp.rand_init(light_key, k)
            for i in range(count):
                u = wp.vec2(0.0)
                if wp.static(PHYSICAL):
                    x = wp.randf(rng)
                    y = wp.randf(rng)
                    u = stratified_point(i, nx, ny, x, y)
                s = sample_light(lights, k, surface.p, surface.n, u)
                if wp.static(GATED):
                    # One-sided classic emitters and ShapingAPI (docs/contract.md, "Light
                    # shaping").
                    if lights.gate[k] != 0:
                        s.weight = wp.cw_mul(s.weight, emission_gate(lights, k, surface.p, s))
                term = light_term(materials, surface, s)
                if wp.static(SHADOWS):
                    # Only a sample that would add something needs a shadow ray (about half of
                    # them face away, N·L < 0, and add exactly 0 either way).
                    if lights.shadowed[k] != 0 and (term[0] != 0.0 or term[1] != 0.0
                                                    or term[2] != 0.0):
                        if shadowed(g, a, materials, textures, surface, lift, s,
                                    shadow_key + k):
                            continue
                color = color + term
        return color

    return shade
