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
from .wide_bvh import PACKET, wide_any_packet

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


@wp.struct
class ShadowRay:
    origin: wp.vec3
    direction: wp.vec3  # unit length
    t_max: float        # where it ends (UNBOUNDED towards a distant light)


@wp.struct
class ShadowRays:
    """Room for shadow rays, one per index (`make_packet_shadows`)."""
    origins: wp.array(dtype=wp.vec3)
    directions: wp.array(dtype=wp.vec3)
    t_max: wp.array(dtype=float)


@wp.func
def shadow_ray(surface: Surface, lift: float, s: LightSample) -> ShadowRay:
    """The shadow ray towards light sample `s`: lifted by `lift` (`shadow_lift`) along the
    geometric normal to the light's side of the surface, up to the sample's end when it is
    bounded."""
    side = 1.0
    if wp.dot(surface.ng, s.direction) < 0.0:
        side = -1.0
    ray = ShadowRay()
    ray.origin = surface.p + (side * lift) * surface.ng
    ray.direction = s.direction
    ray.t_max = float(UNBOUNDED)
    if s.bounded != 0:
        delta = s.end - ray.origin
        ray.t_max = wp.length(delta)
        ray.direction = delta / ray.t_max
    return ray


@wp.func
def adds(term: wp.vec3) -> bool:
    """Whether a light sample's term adds anything (else it needs no shadow ray)."""
    return term[0] != 0.0 or term[1] != 0.0 or term[2] != 0.0


def make_light_sample(features: ShadeFeatures, physical: bool):
    """Light k's sample for the units in effect, its weight gated where the light is
    (`lights.emission_gate`): (lights, k, p, n, u) -> LightSample."""
    sample_light = light_sampler(physical)
    GATED = features.gated

    @wp.func
    def light_sample(lights: LightData, k: int, p: wp.vec3, n: wp.vec3,
                     u: wp.vec2) -> LightSample:
        s = sample_light(lights, k, p, n, u)
        if wp.static(GATED):
            # One-sided classic emitters and ShapingAPI (docs/contract.md, "Light shaping").
            if lights.gate[k] != 0:
                s.weight = wp.cw_mul(s.weight, emission_gate(lights, k, p, s))
        return s

    return light_sample


def make_shade(features: ShadeFeatures, occluded, shadows: bool, physical: bool):
    """The lighting sum at a surface point, for the kernel's features: `occluded` is the
    scene's any-hit query (`cutouts.make_visible_queries`), `shadows` whether any light casts
    shadows, `physical` the units."""
    light_term = make_light_term(features)
    light_sample = make_light_sample(features, physical)
    SHADOWS, PHYSICAL = shadows, physical

    @wp.func
    def shadowed(g: GeometryData, a: SurfaceData, materials: MaterialData,
                 textures: TextureData, surface: Surface, lift: float, s: LightSample,
                 key: int) -> bool:
        """Whether something lies between the point and the light sample (`shadow_ray`;
        `key`: the occlusion query's hint, `accel`'s `occluded`)."""
        ray = shadow_ray(surface, lift, s)
        return occluded(g, a, materials, textures, ray.origin, ray.direction, ray.t_max, lift,
                        key)

    @wp.func
    def shade(g: GeometryData, a: SurfaceData, materials: MaterialData,
              textures: TextureData, lights: LightData, surface: Surface, lift: float,
              light_key: int, shadow_key: int, traced: int, blocked: int) -> wp.vec3:
        """I at `surface`; `lift` is the shadow rays' offset (`shadow_lift`), `light_key` the
        (pixel, pixel sample)'s key of the light samples' random numbers (physical units).
        Light k's shadow rays take occlusion hint key `shadow_key` + k: the caller gives
        each run of neighbouring points traced one after the other (a tile) keys of its own,
        so that each light's hint follows its shadows across them. A light k of bit k in
        `traced` had its one sample's shadow ray traced already (classic units,
        `make_packet_shadows`): bit k of `blocked` says whether it is occluded. The others'
        are traced here."""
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
                s = light_sample(lights, k, surface.p, surface.n, u)
                term = light_term(materials, surface, s)
                if wp.static(SHADOWS):
                    # Only a sample that would add something needs a shadow ray (about half of
                    # them face away, N·L < 0, and add exactly 0 either way).
                    if lights.shadowed[k] != 0 and adds(term):
                        if (traced >> k) & 1 != 0:
                            if (blocked >> k) & 1 != 0:
                                continue
                        elif shadowed(g, a, materials, textures, surface, lift, s,
                                      shadow_key + k):
                            continue
                color = color + term
        return color

    return shade


def make_packet_shadows(features: ShadeFeatures):
    """The shadow rays of a packet of up to PACKET points (neighbouring camera hits) in
    classic units, traced light by light, the packet's rays towards one light together
    (`wide_bvh.wide_any_packet`): for each point, the `traced` and `blocked` bits `shade`
    takes. The rays are `shade`'s own, made by the same functions (`light_sample`,
    `shadow_ray`), and each answer is the single-ray query's. A light's ray is traced where
    its sample faces the point's side (N·L not below 0) with some weight: wherever `shade`'s
    term adds something, but for non-finite inputs, whose rays `shade` then traces itself;
    the term itself (and its specular power) is left to `shade`."""
    light_sample = make_light_sample(features, False)

    @wp.func
    def packet_shadows(g: GeometryData, lights: LightData,
                       points: wp.array(dtype=Surface), first: int, ready: int, lift_scene: float,
                       lift_position: float, eye: wp.vec3, rays: ShadowRays,
                       traced: wp.array(dtype=wp.int32), blocked: wp.array(dtype=wp.int32),
                       key: int):
        """Points `first` + k of `points` for the bits k of `ready`: their bits at the same
        index of `traced` and `blocked` (none traced where the packet's stack ran out);
        `rays` (as long as `points`) holds the rays of one light at a time; light l's rays
        take hint key `key` + l, as `shade`'s."""
        for k in range(PACKET):
            if (ready >> k) & 1 != 0:
                traced[first + k] = 0
                blocked[first + k] = 0
        for l in range(lights.count):
            if lights.shadowed[l] == 0:
                continue
            need = int(0)
            k = int(0)
            while k < PACKET:  # not unrolled: one copy of the light's sampling
                if (ready >> k) & 1 != 0:
                    surface = points[first + k]
                    if wp.dot(surface.wo, surface.n) >= 0.0:  # else `shade` traces none
                        s = light_sample(lights, l, surface.p, surface.n, wp.vec2(0.0))
                        w = s.weight
                        if not (wp.dot(surface.n, s.direction) < 0.0) and (
                                w[0] != 0.0 or w[1] != 0.0 or w[2] != 0.0):
                            lift = shadow_lift(lift_scene, lift_position, surface.p, eye)
                            ray = shadow_ray(surface, lift, s)
                            rays.origins[first + k] = ray.origin
                            rays.directions[first + k] = ray.direction
                            rays.t_max[first + k] = ray.t_max
                            need = need | (1 << k)
                k += 1
            if need == 0:
                continue
            overflow = int(0)
            hit = wide_any_packet(g.wide_nodes, g.wide_triangles, g.wide_root, g.wide_parents,
                                  g.wide_hints, key + l, rays.origins, rays.directions, first,
                                  need, rays.t_max, overflow)
            if overflow != 0:
                continue
            for k in range(PACKET):
                if (need >> k) & 1 != 0:
                    traced[first + k] = traced[first + k] | (1 << l)
                    if (hit >> k) & 1 != 0:
                        blocked[first + k] = blocked[first + k] | (1 << l)

    return packet_shadows
