"""The frame: camera rays, closest hits, their surface records and the lighting sum, in tiles
of rows launched from a thread pool (one Warp CPU launch runs on one core; launches from
several Python threads run in parallel).

Per pixel sample: `camera.pixel_ray` → `accel` closest hit → `surface` record →
`shading` light loop (its shadow rays through `accel`'s any-hit query) → the pixel's average and
its AOVs. Kernels are generated per feature set (triangles, shapes, smooth normals, shadows,
specular, textures, jittered samples, physical light units) so that a scene pays only for what
it uses. On world triangles alone, in the full tier (`camera_packets`), a tile's camera rays of
the first pass (up to PACKET_RAYS rays a tile) are first made and traced in packets of
PACKET_COLUMNS × PACKET_ROWS pixels, sample by sample (`wide_bvh.wide_closest_packet`, about
1.2 times the rays per second on bench/'s stage), and the tile reads each sample's ray and hit:
the same ray (`sampling.pixel_sample` places a jittered sample for both), the same hit, bit
for bit. A frame with shadows in classic units is shaded there too (`shade_packets`): each
hit's surface record, the packet's shadow rays towards each light traced together
(`shading.make_packet_shadows`), `shade` given their answers; a uniform frame's packets then
finish their pixels, and a tile they finished whole is not launched.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import math
import os
import queue
import threading

import numpy as np
import warp as wp

from . import adaptive, runtime
from .accel import (BVH_CONSTRUCTOR, Geometry, GeometryData, TraceFeatures, make_queries,
                    no_hit, triangle_hit)
from .camera import CameraData, Ray, camera_data, pixel_ray
from .cutouts import make_visible_queries
from .errors import WarpshadeError
from .lights import LightData, light_data
from .materials import MaterialData, material_data
from .runtime import DEVICE
from .sampling import digit_table, pixel_sample, stratification
from .scene import Scene
from .settings import AOVS, RenderSettings
from .shading import (OFFSET_POSITION_FRACTION, OFFSET_SCENE_FRACTION, ShadeFeatures,
                      ShadowRays, make_packet_shadows, make_shade, shadow_lift)
from .surface import Surface, SurfaceData, make_surface, surface_data
from .textures import TextureData, texture_data
from .wide_bvh import PACKET, wide_closest_packet


# Physical mode: the light samples' random numbers come from a stream of their own, keyed by
# (seed, pixel, pixel sample, light), apart from the pixel jitter's.
LIGHT_STREAM = 0x5EED
# The scramble of the strata's order (sampling.progressive_cell): a stream of its own, keyed by
# (seed, pixel).
STRATA_STREAM = 0x57A7
# Fewest pixels a refining pass of adaptive sampling hands a thread at a time.
REFINE_PIECE = 256
# Columns per block of pixels a tile visits in turn (render_tile).
PIXEL_BLOCK = 16
# The pixels of a packet of camera rays (wide_bvh.PACKET of them, traced together).
PACKET_COLUMNS = 4
PACKET_ROWS = 2
assert PACKET_COLUMNS * PACKET_ROWS == PACKET and PIXEL_BLOCK % PACKET_COLUMNS == 0
BLOCK_PACKETS = PIXEL_BLOCK // PACKET_COLUMNS  # packets across a block
# The most camera rays of a tile's first pass traced in packets, for more than one sample a
# pixel: its CameraHits hold them all (52 bytes a ray: 26 MiB at most; 25 samples of a tile of
# 16 rows of 1280 pixels). A pass of more traces in the tile.
PACKET_RAYS = 1 << 19


@dataclasses.dataclass(frozen=True)
class KernelFeatures:
    trace: TraceFeatures
    shade: ShadeFeatures
    shadows: bool   # some light casts shadows
    jitter: bool    # more than one sample per pixel
    aovs: bool = False  # write depth, normal, albedo, position, primId, instanceId
    physical: bool = False  # physical light units (docs/contract.md, "Physical light units")
    cutouts: bool = False  # some material has opacityThreshold > 0 (docs/contract.md, "Cut-outs")


# Arbitrary output variables beside the colour (docs/contract.md, "AOVs").
AOV_NAMES = AOVS


@wp.struct
class AovData:
    # Continuous AOVs hold their sums over the pixel's samples (the host divides).
    depth: wp.array(dtype=wp.float32)     # camera distance of the hit, 0 where missed
    normal: wp.array(dtype=wp.vec3)       # world shading normal, facing as shaded
    albedo: wp.array(dtype=wp.vec3)       # md
    position: wp.array(dtype=wp.vec3)     # hit point, camera-relative (the host adds origin)
    prim: wp.array(dtype=wp.float32)      # index into Scene.prim_paths, −1 where missed
    instance: wp.array(dtype=wp.float32)  # PointInstancer instance, −1 where none


@wp.struct
class PassData:
    """One pass over the image: samples `first` .. `last` − 1 of each pixel it samples
    (adaptive sampling renders in several passes, docs/contract.md "Adaptive sampling"; a
    uniform render is one pass, 0 .. spp − 1, with the arrays empty)."""
    first: int
    last: int
    digits: wp.array(dtype=wp.vec3i)    # the strata's order (sampling.digit_table)
    pixels: wp.array(dtype=wp.int32)    # the pixels (j·W + i) this pass samples; empty: all
    # Kept between passes (empty in a single pass): the RGBA sum, the sum of r² + g² + b²
    # over the samples, and the jitter's random state after them.
    sums: wp.array(dtype=wp.vec4)
    squares: wp.array(dtype=wp.float32)
    rng: wp.array(dtype=wp.uint32)


# A frame of at most this much work (`frame_work`) uses the quick tier. The full tier's tile
# kernel compiles about 2.8 s longer (4.8 s against 2 s, 2-core machine) and traces about 20%
# faster, at about 1e-7 s per unit of work on two threads: up to 1e7 a quick frame's warm
# trace loses at most about 0.25 s, a tenth of the compile it saves on a first render. The
# README's scenes are about 4e6, bench/'s stage 1.1e8.
QUICK_WORK = 1.0e7
# The compile tiers whose frames trace their camera rays in packets (camera_packets). Not the
# quick one: a quick frame's trace is too short to repay the compile (the packet kernel about
# 0.7 s and its tile kernel 0.3 s more, 2-core machine, against about 1.5 s for the quick tile
# kernel alone).
PACKET_TIERS = ("full",)
# Forces a tier (a key of runtime.TIERS) for every frame of the process: for comparing the tiers'
# images (tests, scripts/render_hashes.py), not a setting.
TIER_ENV = "WARPSHADE_COMPILE_TIER"


def frame_work(pixels: int, spp: int, shadow_rays: int, primitives: int) -> float:
    """A frame's estimated trace work: its rays (pixels × spp × (1 + shadow rays per camera
    ray)) times the depth of a BVH over its primitives (log2)."""
    return pixels * spp * (1 + shadow_rays) * math.log2(2 + primitives)


def compile_tier(work: float) -> str:
    """The compile tier of a frame of `work` (`frame_work`): "quick" up to QUICK_WORK, else
    "full"; $WARPSHADE_COMPILE_TIER overrides it. Depends on the frame alone, never on what
    Warp's kernel cache holds, so a command's tier is the same on every machine."""
    forced = os.environ.get(TIER_ENV)
    if forced:
        if forced not in runtime.TIERS:
            raise WarpshadeError(f"${TIER_ENV}: {forced!r} is not one of "
                                 f"{', '.join(runtime.TIERS)}")
        return forced
    return "quick" if work <= QUICK_WORK else "full"

_kernels: dict[tuple[KernelFeatures, str], object] = {}
_kernels_lock = threading.Lock()


@wp.struct
class CameraHits:
    """A tile's camera rays and their closest hits, for each sample of the pass, traced in
    packets before the tile (`packet_kernel`): a packet covers PACKET_COLUMNS × PACKET_ROWS
    pixels, the packets of a block of PIXEL_BLOCK columns row by row, one block after the
    other (as the tile visits its pixels: neighbouring packets meet the same nodes while they
    are in the cache); lane k of packet p for sample s of the pass's n (from run.first) at
    entry (p·n + s)·PACKET + k (`camera_entry`): a packet's samples one after the other, as
    the tile reads them."""
    origins: wp.array(dtype=wp.vec3)  # the rays (camera.pixel_ray's)
    directions: wp.array(dtype=wp.vec3)
    t_min: wp.array(dtype=float)
    t_max: wp.array(dtype=float)
    found: wp.array(dtype=wp.int32)   # 1, 0, or −1: not answered (the stack ran out)
    t: wp.array(dtype=float)
    u: wp.array(dtype=float)
    v: wp.array(dtype=float)
    normal: wp.array(dtype=wp.vec3)   # none: the tile makes its surface record
    row: wp.array(dtype=wp.int32)     # the triangle's row
    states: wp.array(dtype=wp.uint32)  # the pixels' random states, one sample's entries
    traced: int                       # 1: the tile's camera hits are here
    # A frame shaded in packets (`shade_packets`): found 2 where the hit is shaded, its I
    # in `color`; per packet lane of the tile (index p·PACKET + k), its surface record, its
    # shadow rays towards one light at a time and which lights' rays were traced and are
    # blocked (bits). Else empty.
    color: wp.array(dtype=wp.vec3)
    surfaces: wp.array(dtype=Surface)
    shadows: ShadowRays
    lights_traced: wp.array(dtype=wp.int32)
    lights_blocked: wp.array(dtype=wp.int32)
    # A pass the packets finish (`trace_packets`' `finish`): how many of its packets have a
    # pixel they did not (the tile then renders the tile).
    unfinished: wp.array(dtype=wp.int32)


def camera_hits(entries: int, traced: int, samples: int = 1, shaded: bool = False) -> CameraHits:
    """Room for `samples` × `entries` camera hits (0 and `traced` 0: none, the tile traces its
    own), and with `shaded` for their shading in packets (`shade_packets`)."""
    hits = CameraHits()
    states = entries
    lanes = entries if shaded else 0
    entries *= samples
    hits.origins = wp.empty(entries, dtype=wp.vec3, device=DEVICE)
    hits.directions = wp.empty(entries, dtype=wp.vec3, device=DEVICE)
    hits.t_min = wp.empty(entries, dtype=float, device=DEVICE)
    hits.t_max = wp.empty(entries, dtype=float, device=DEVICE)
    hits.found = wp.empty(entries, dtype=wp.int32, device=DEVICE)
    hits.t = wp.empty(entries, dtype=float, device=DEVICE)
    hits.u = wp.empty(entries, dtype=float, device=DEVICE)
    hits.v = wp.empty(entries, dtype=float, device=DEVICE)
    hits.normal = wp.empty(0, dtype=wp.vec3, device=DEVICE)
    hits.row = wp.empty(entries, dtype=wp.int32, device=DEVICE)
    hits.states = wp.empty(states, dtype=wp.uint32, device=DEVICE)
    hits.traced = traced
    hits.color = wp.empty(entries if shaded else 0, dtype=wp.vec3, device=DEVICE)
    hits.surfaces = wp.empty(lanes, dtype=Surface, device=DEVICE)
    hits.shadows = ShadowRays()
    hits.shadows.origins = wp.empty(lanes, dtype=wp.vec3, device=DEVICE)
    hits.shadows.directions = wp.empty(lanes, dtype=wp.vec3, device=DEVICE)
    hits.shadows.t_max = wp.empty(lanes, dtype=float, device=DEVICE)
    hits.lights_traced = wp.empty(lanes, dtype=wp.int32, device=DEVICE)
    hits.lights_blocked = wp.empty(lanes, dtype=wp.int32, device=DEVICE)
    hits.unfinished = wp.zeros(1 if shaded else 0, dtype=wp.int32, device=DEVICE)
    return hits


def packet_entries(width: int, rows: int) -> int:
    """The `CameraHits` entries of a tile of `rows` rows of `width` pixels (whole blocks)."""
    return -(-width // PIXEL_BLOCK) * BLOCK_PACKETS * -(-rows // PACKET_ROWS) * PACKET


@wp.func
def packed_ray(hits: CameraHits, entry: int) -> Ray:
    """The camera ray of `entry` as `trace_packets` made it."""
    ray = Ray()
    ray.origin = hits.origins[entry]
    ray.direction = hits.directions[entry]
    ray.t_min = hits.t_min[entry]
    ray.t_max = hits.t_max[entry]
    return ray


@wp.func
def camera_entry(rows: int, row0: int, i: int, j: int, samples: int, sample: int) -> int:
    """Pixel (i, j)'s entry for `sample` of the pass's `samples` in the `CameraHits` of the
    tile of `rows` rows from row `row0`."""
    r = j - row0
    column = i % PIXEL_BLOCK
    packet = (i / PIXEL_BLOCK) * BLOCK_PACKETS * ((rows + PACKET_ROWS - 1) / PACKET_ROWS) \
        + (r / PACKET_ROWS) * BLOCK_PACKETS + column / PACKET_COLUMNS
    return (packet * samples + sample) * PACKET + (r % PACKET_ROWS) * PACKET_COLUMNS \
        + column % PACKET_COLUMNS


def camera_packets(features: KernelFeatures, tier: str) -> bool:
    """Whether a frame of `features` compiled in `tier` traces its camera rays in packets
    before each tile: world triangles only, no cut-outs (`closest_hit` is then the wide BVH's
    query, which `wide_closest_packet` answers alike, bit for bit), in a tier of
    PACKET_TIERS. Only the first pass's tiles do (of PACKET_RAYS rays at most, unless one
    sample a pixel)."""
    return (tier in PACKET_TIERS and features.trace.triangles_only and not features.cutouts)


def shade_packets(features: KernelFeatures) -> bool:
    """Whether a frame of `features` whose camera rays go in packets (`camera_packets`) also
    shades its hits there, the shadow rays of a packet's points towards each light traced
    together (`shading.make_packet_shadows`): where some light casts shadows, in classic units
    (a delta light's one sample each; `Renderer.render` also wants at most MAX_PACKET_LIGHTS
    lights, one bit each), without AOVs (which want the surface record in the tile). The
    tile then reads each hit's I."""
    return features.shadows and not features.physical and not features.aovs


# The most lights a frame shaded in packets has: each light one bit of a point's `traced` and
# `blocked` (int32).
MAX_PACKET_LIGHTS = 32

_packet_kernels: dict[tuple[KernelFeatures | None, str], object] = {}


def packet_kernel(tier: str = "full", features: KernelFeatures | None = None):
    """The kernel that traces a tile's camera rays in packets, compiled in `tier` (as the
    tile kernel is: the same camera rays), built once per process; with `features` it also
    shades their hits (`shade_packets`), and is built with the tile kernel of `features`, in
    its Warp module (`render_kernel`)."""
    if features is not None:
        render_kernel(features, tier)
    with _kernels_lock:
        if (features, tier) not in _packet_kernels:
            # The plain one; or, where the tile kernel was built without the packets (a
            # caller's own choice of features), a shading one in a module of its own.
            _packet_kernels[features, tier] = _make_packet_kernel(
                runtime.tier_options(tier), "unique",
                *(_frame_functions(features)[1:] if features is not None else (None, None)),
                features)
        return _packet_kernels[features, tier]


def _frame_functions(features: KernelFeatures):
    """The closest-hit query, the surface record and the lighting sum of `features`, as
    the kernels call them: (closest_hit, surface_at, shade)."""
    closest_hit, occluded = make_visible_queries(*make_queries(features.trace),
                                                 features.cutouts)
    return (closest_hit, make_surface(features.trace, features.shade.textures),
            make_shade(features.shade, occluded, features.shadows, features.physical))


def _kernel(function, module, options: dict):
    """`function` as a Warp kernel without adjoints (a renderer needs no gradients: it
    compiles in about half the time, and the ray queries' native snippets have none), in
    `module` (a Warp module, its options set by the caller) or a module of its own compiled
    with `options` ("unique")."""
    if module == "unique":
        return wp.kernel(function, enable_backward=False, module="unique",
                         module_options=options)
    return wp.kernel(function, enable_backward=False, module=module)


def _make_packet_kernel(options: dict, module="unique", surface_at=None, shade=None,
                        features: KernelFeatures | None = None):
    """The packets' kernel; with `features`, `surface_at` and `shade` (the tile kernel's
    functions), in `module`, it shades too (`shade_packets`)."""
    SHADE = features is not None
    if SHADE:
        packet_shadows = make_packet_shadows(features.shade)

        @wp.func
        def shade_packet(g: GeometryData, surfaces: SurfaceData, materials: MaterialData,
                         textures: TextureData, lights: LightData, lift_scene: float,
                         lift_position: float, eye: wp.vec3, hits: CameraHits, at: int,
                         first: int, lanes: int, key: int):
            """The lanes of the packet at entry `at` whose camera ray hit, unclipped: their
            I (`shade`, given their shadows traced in packets) at their entries, found 2.
            `first`: the packet's lanes in `hits.surfaces`, `hits.shadows`, `hits.blocked`."""
            # The lanes in loops that are not unrolled (`while`, not `range(PACKET)`): eight
            # inlined copies of the surface record and the light loop would fill the
            # instruction cache.
            ready = int(0)
            k = int(0)
            while k < PACKET:
                e = at + k
                if (lanes >> k) & 1 != 0 and hits.found[e] == 1 and hits.t[e] >= hits.t_min[e]:
                    hit = triangle_hit(hits.row[e], -1, hits.t[e], hits.u[e], hits.v[e])
                    hits.surfaces[first + k] = surface_at(g, surfaces, materials, textures, hit,
                                                          hits.origins[e], hits.directions[e])
                    ready = ready | (1 << k)
                k += 1
            if ready == 0:
                return
            packet_shadows(g, lights, hits.surfaces, first, ready, lift_scene,
                           lift_position, eye, hits.shadows, hits.lights_traced,
                           hits.lights_blocked, key)
            k = int(0)
            while k < PACKET:
                if (ready >> k) & 1 != 0:
                    surface = hits.surfaces[first + k]
                    lift = shadow_lift(lift_scene, lift_position, surface.p, eye)
                    hits.color[at + k] = shade(g, surfaces, materials, textures, lights,
                                               surface, lift, 0, key,
                                               hits.lights_traced[first + k],
                                               hits.lights_blocked[first + k])
                    hits.found[at + k] = 2
                k += 1

    def trace_packets(g: GeometryData, surfaces: SurfaceData, materials: MaterialData,
                      lights: LightData, textures: TextureData, cam: CameraData,
                      offset_scene: float, offset_position: float, width: int, height: int,
                      row0: int, rows: int, run: PassData, nx: int, ny: int, jitter: int,
                      stratified: int, seed: int, hits: CameraHits,
                      image: wp.array(dtype=wp.vec4), finish: int):
        # Packet p of the tile's (CameraHits' order), sample by sample of the pass: its
        # pixels' rays (those in the image; each sample's position as render_tile draws it,
        # from the same random state), then their hits (and, shaded in packets, their I:
        # the tile's own light keys and shadow hint keys). With `finish` (a uniform pass,
        # shaded in packets), its pixels too where every sample was shaded here or missed.
        p = wp.tid()
        in_block = BLOCK_PACKETS * ((rows + PACKET_ROWS - 1) / PACKET_ROWS)
        block = p / in_block
        local = p - block * in_block
        first = p * PACKET
        lanes = int(0)
        for k in range(PACKET):
            i = block * PIXEL_BLOCK + (local % BLOCK_PACKETS) * PACKET_COLUMNS \
                + k % PACKET_COLUMNS
            j = row0 + (local / BLOCK_PACKETS) * PACKET_ROWS + k / PACKET_COLUMNS
            if i < width and j < row0 + rows:
                lanes = lanes | (1 << k)
                hits.states[first + k] = wp.rand_init(seed, j * width + i)
        for s in range(run.first, run.last):
            at = (p * (run.last - run.first) + s - run.first) * PACKET
            for k in range(PACKET):
                if (lanes >> k) & 1 != 0:
                    i = block * PIXEL_BLOCK + (local % BLOCK_PACKETS) * PACKET_COLUMNS \
                        + k % PACKET_COLUMNS
                    j = row0 + (local / BLOCK_PACKETS) * PACKET_ROWS + k / PACKET_COLUMNS
                    position = wp.vec2(0.5, 0.5)
                    if jitter != 0:
                        state = hits.states[first + k]
                        position, state = pixel_sample(
                            state, wp.rand_init(seed + STRATA_STREAM, j * width + i),
                            run.digits, s, stratified, nx, ny)
                        hits.states[first + k] = state
                    ray = pixel_ray(cam, width, height, i, j, position[0], position[1])
                    hits.origins[at + k] = ray.origin
                    hits.directions[at + k] = ray.direction
                    hits.t_min[at + k] = ray.t_min
                    hits.t_max[at + k] = ray.t_max
            overflow = int(0)
            wide_closest_packet(g.wide_nodes, g.wide_triangles, g.wide_rows, g.wide_root,
                                hits.origins, hits.directions, at, lanes, hits.t_max,
                                hits.found, hits.t, hits.u, hits.v, hits.normal, hits.row,
                                overflow)
            if overflow != 0:
                for k in range(PACKET):
                    hits.found[at + k] = -1
            elif wp.static(SHADE):
                eye = wp.vec3(cam.world_from_camera[0, 3], cam.world_from_camera[1, 3],
                              cam.world_from_camera[2, 3])
                shade_packet(g, surfaces, materials, textures, lights, offset_scene,
                             offset_position, eye, hits, at, first, lanes,
                             row0 * lights.count)
        if wp.static(SHADE):
            if finish != 0:
                # The pixel as the tile makes it (render_tile: the same sum, sample by sample,
                # over the same I, then the mean); a pixel with a sample left to the tile
                # (clipped, or the packet's stack ran out) leaves the tile to render its tile.
                done = int(1)
                k = int(0)
                while k < PACKET:
                    if (lanes >> k) & 1 != 0:
                        total = wp.vec4(0.0, 0.0, 0.0, 0.0)
                        for s in range(run.first, run.last):
                            e = (p * (run.last - run.first) + s - run.first) * PACKET + k
                            answered = hits.found[e]
                            if answered == 2:
                                c = hits.color[e]
                                total = total + wp.vec4(c[0], c[1], c[2], 1.0)
                            elif answered != 0:
                                done = 0
                        i = block * PIXEL_BLOCK + (local % BLOCK_PACKETS) * PACKET_COLUMNS \
                            + k % PACKET_COLUMNS
                        j = row0 + (local / BLOCK_PACKETS) * PACKET_ROWS + k / PACKET_COLUMNS
                        image[j * width + i] = total / float(run.last)
                    k += 1
                if done == 0:
                    wp.atomic_add(hits.unfinished, 0, 1)

    return _kernel(trace_packets, module, options)


def render_kernel(features: KernelFeatures, tier: str = "full"):
    """The tile kernel for `features` compiled in `tier` (a key of runtime.TIERS), built once
    per process."""
    with _kernels_lock:
        if (features, tier) not in _kernels:
            _kernels[features, tier] = _make_render_kernel(features, tier)
        return _kernels[features, tier]


def _make_render_kernel(features: KernelFeatures, tier: str):
    options = runtime.tier_options(tier)
    closest_hit, surface_at, shade = _frame_functions(features)
    SHADOWS, JITTER, AOVS = features.shadows, features.jitter, features.aovs
    PHYSICAL = features.physical
    PACKETS = camera_packets(features, tier)
    # Frames that shade in packets: the tile kernel and the packets' in one Warp module (one
    # hash, one compile, their shared functions generated and compiled once), named for the
    # feature set and tier. The tier's options (runtime.TIERS).
    module = "unique"
    if PACKETS and shade_packets(features):
        digest = hashlib.sha1(repr((features, tier)).encode()).hexdigest()[:16]
        module = wp.get_module(f"warpshade_frame_{digest}")
        wp.set_module_options(options, module=module)
        _packet_kernels[features, tier] = _make_packet_kernel(options, module, surface_at,
                                                              shade, features)

    def render_tile(g: GeometryData, surfaces: SurfaceData, materials: MaterialData,
                    lights: LightData, cam: CameraData, offset_scene: float,
                    offset_position: float, width: int, height: int, row0: int, rows: int,
                    run: PassData, nx: int, ny: int, stratified: int, seed: int,
                    image: wp.array(dtype=wp.vec4), aov: AovData, textures: TextureData,
                    packed: CameraHits):
        # The tile's pixels in blocks of PIXEL_BLOCK columns × its rows, one block after the
        # other (the last one narrower): neighbouring rays visit the same BVH nodes while they
        # are still in the cache. Each pixel's value does not depend on the order.
        # A refining pass (run.pixels given) takes pixels row0 .. row0 + launch size − 1 of
        # its list instead.
        tid = wp.tid()
        i = int(0)
        j = int(0)
        if run.pixels.shape[0] > 0:
            listed = run.pixels[row0 + tid]
            j = listed / width
            i = listed - j * width
        else:
            full_blocks = width / PIXEL_BLOCK
            in_full = full_blocks * PIXEL_BLOCK * rows
            block_width = int(PIXEL_BLOCK)
            first_column = int(0)
            local = tid
            if tid < in_full:
                block = tid / (PIXEL_BLOCK * rows)
                first_column = block * PIXEL_BLOCK
                local = tid - block * PIXEL_BLOCK * rows
            else:
                block_width = width - full_blocks * PIXEL_BLOCK
                first_column = full_blocks * PIXEL_BLOCK
                local = tid - in_full
            r = local / block_width
            i = first_column + local - r * block_width
            j = row0 + r
            if j >= height:
                return
        pixel = j * width + i
        eye = wp.vec3(cam.world_from_camera[0, 3], cam.world_from_camera[1, 3],
                      cam.world_from_camera[2, 3])
        total = wp.vec4(0.0, 0.0, 0.0, 0.0)
        depth = float(0.0)
        normal = wp.vec3(0.0)
        albedo = wp.vec3(0.0)
        position = wp.vec3(0.0)
        prim = float(-1.0)
        instance = float(-1.0)
        square = float(0.0)
        state = wp.rand_init(seed, pixel)
        if run.first > 0:  # a later pass goes on from the sums and state the last one kept
            total = run.sums[pixel]
            square = run.squares[pixel]
            state = run.rng[pixel]
            if wp.static(AOVS):
                depth = aov.depth[pixel]
                normal = aov.normal[pixel]
                albedo = aov.albedo[pixel]
                position = aov.position[pixel]
        strata_key = wp.uint32(0)
        if wp.static(JITTER):
            strata_key = wp.rand_init(seed + STRATA_STREAM, pixel)
        pixel_key = int(0)
        if wp.static(PHYSICAL):
            pixel_key = int(wp.rand_init(seed + LIGHT_STREAM, pixel))
        in_packets = int(0)
        if wp.static(PACKETS):
            in_packets = packed.traced
            if in_packets != 0:
                # The pass's rays were made before the tile, from this pixel's random state:
                # the state after them.
                state = packed.states[camera_entry(rows, row0, i, j, 1, 0)]
        for s in range(run.first, run.last):
            # The camera ray and its closest hit: made and traced in its packet before the
            # tile (found −1: the packet's stack ran out, the tile traces the ray), or here.
            answered = int(-1)
            entry = int(0)
            ray = Ray()
            if in_packets != 0:
                entry = camera_entry(rows, row0, i, j, run.last - run.first, s - run.first)
                answered = packed.found[entry]
                if answered == 2:  # shaded in its packet: its I is all the tile needs
                    c = packed.color[entry]
                    total = total + wp.vec4(c[0], c[1], c[2], 1.0)
                    square += wp.dot(c, c)
                    continue
                ray = packed_ray(packed, entry)
            else:
                sx = 0.5
                sy = 0.5
                if wp.static(JITTER):
                    at = wp.vec2(0.0)
                    at, state = pixel_sample(state, strata_key, run.digits, s, stratified,
                                             nx, ny)
                    sx = at[0]
                    sy = at[1]
                ray = pixel_ray(cam, width, height, i, j, sx, sy)
            hit = no_hit(ray.t_max)
            if answered == 1:
                hit = triangle_hit(packed.row[entry], -1, packed.t[entry], packed.u[entry],
                                   packed.v[entry])
            elif answered < 0:
                hit = closest_hit(g, surfaces, materials, textures, ray.origin, ray.direction,
                                  ray.t_max, offset_scene)
            if hit.found != 0 and hit.t < ray.t_min:
                # Near clipping: the closest surface from the near limit on (only such rays
                # trace twice, so an unclipped frame keeps its hits bit for bit).
                hit = closest_hit(g, surfaces, materials, textures,
                                  ray.origin + ray.t_min * ray.direction, ray.direction,
                                  ray.t_max - ray.t_min, offset_scene)
                hit.t = hit.t + ray.t_min
            if hit.found != 0:
                surface = surface_at(g, surfaces, materials, textures, hit, ray.origin,
                                     ray.direction)
                lift = float(0.0)
                if wp.static(SHADOWS):
                    lift = shadow_lift(offset_scene, offset_position, surface.p, eye)
                light_key = int(0)
                if wp.static(PHYSICAL):
                    light_key = int(wp.rand_init(pixel_key, s))
                # The tile's own occlusion hints (its launch's pixels are traced in turn).
                c = shade(g, surfaces, materials, textures, lights, surface, lift, light_key,
                          row0 * lights.count, 0, 0)
                total = total + wp.vec4(c[0], c[1], c[2], 1.0)
                square += wp.dot(c, c)
                if wp.static(AOVS):
                    # Continuous AOVs are averaged like the colour; ids come from sample 0.
                    depth += hit.t
                    normal = normal + surface.n
                    albedo = albedo + surface.md
                    position = position + ray.origin + hit.t * ray.direction
                    if s == 0:
                        prim = float(surface.prim)
                        instance = float(surface.instance)
        image[pixel] = total / float(run.last)
        if run.sums.shape[0] > 0:
            run.sums[pixel] = total
            run.squares[pixel] = square
            run.rng[pixel] = state
        if wp.static(AOVS):
            aov.depth[pixel] = depth
            aov.normal[pixel] = normal
            aov.albedo[pixel] = albedo
            aov.position[pixel] = position
            if run.first == 0:
                aov.prim[pixel] = prim
                aov.instance[pixel] = instance

    return _kernel(render_tile, module, options)


def kernel_features(trace: TraceFeatures, specular: bool, textures: bool, shadows: bool,
                    jitter: bool, physical: bool, aovs: bool = False,
                    cutouts: bool = False, gated: bool = False) -> KernelFeatures:
    """The kernel for a scene of these features. Physical light units compile specular and
    shadows in (a runtime branch per light), so that they make no variants. Gated lights
    (one-sided classic emitters, ShapingAPI) are rare: they compile on first use."""
    if physical:
        specular = shadows = True
    return KernelFeatures(trace=trace, shade=ShadeFeatures(specular=specular, textures=textures,
                                                           gated=gated),
                          shadows=shadows, jitter=jitter, aovs=aovs, physical=physical,
                          cutouts=cutouts)


def all_features() -> list[KernelFeatures]:
    """Every feature set a scene can need (for `warpshade warmup`): every geometry without
    two-level instances, with textures on triangles only; AOVs with textures or in physical
    light units, two-level instances and cut-outs compile on first use."""
    traces = [TraceFeatures(triangles=t, shapes=s, smooth=sm)
              for t in (True, False) for s in (True, False) for sm in (False, True)
              if (t or s) and (t or not sm)]
    flags = (False, True)
    variants = [kernel_features(trace, spec, tex, sh, j, phys, aov)
                for phys in flags for trace in traces for tex in flags
                if trace.triangles or not tex
                for spec in flags for sh in flags for j in flags
                for aov in flags if not (aov and (tex or phys))]
    return list(dict.fromkeys(variants))  # physical ones repeat (specular, shadows compiled in)


def warmup(progress=None, threads: int | None = None, tiers=tuple(runtime.TIERS)) -> int:
    """Compile (or load from Warp's kernel cache) every tile kernel in each of `tiers`, and
    the camera packets' kernel in those of PACKET_TIERS
    (default: every compile tier of runtime.TIERS; the quick ones compile in about half the
    full ones' time), on `threads` threads (default: one per core); returns how many."""
    runtime.init()  # the kernels every render needs (runtime.fixed_modules) load there
    modules = [render_kernel(f, tier).module  # code generation: one thread
               for tier in tiers for f in all_features()]
    modules += [packet_kernel(tier).module for tier in tiers if tier in PACKET_TIERS]
    # Compiling is native (Warp's clang, without the GIL): one module per core at a time.
    workers = len(os.sched_getaffinity(0)) if threads is None else threads
    # Each thread compiles with the precompiled header the Warp thread built (or found).
    with concurrent.futures.ThreadPoolExecutor(
            max(1, workers), initializer=runtime.share_precompiled_header) as pool:
        loads = [pool.submit(wp.load_module, module, device=DEVICE) for module in modules]
        for done, load in enumerate(concurrent.futures.as_completed(loads), 1):
            load.result()
            if progress is not None:
                progress(done, len(modules))
    return len(modules)


def _aov_buffers(count: int) -> AovData:
    aov = AovData()
    aov.depth = wp.zeros(count, dtype=wp.float32, device=DEVICE)
    aov.normal = wp.zeros(count, dtype=wp.vec3, device=DEVICE)
    aov.albedo = wp.zeros(count, dtype=wp.vec3, device=DEVICE)
    aov.position = wp.zeros(count, dtype=wp.vec3, device=DEVICE)
    aov.prim = wp.zeros(count, dtype=wp.float32, device=DEVICE)
    aov.instance = wp.zeros(count, dtype=wp.float32, device=DEVICE)
    return aov


class RenderCanceled(WarpshadeError):
    """The render was canceled (`Renderer.render(cancel=...)`)."""


class Renderer:
    """Renders one `Scene` (keep the object to re-render it: the BVHs and arrays stay)."""

    def __init__(self, scene: Scene, bvh_constructor: str = BVH_CONSTRUCTOR):
        runtime.init()
        self.geometry = Geometry(scene, bvh_constructor)
        self.update(scene, geometry=False)

    def update(self, scene: Scene, geometry: bool = True) -> str:
        """Take the next frame's scene: the BVH is kept, refitted or rebuilt as the geometry
        requires (see `Geometry.update`); lights, materials and the camera are re-read."""
        action = self.geometry.update(scene) if geometry else "built"
        self.scene = scene
        self.surfaces = surface_data(scene)
        self.materials = material_data(scene.materials)
        self.textures = texture_data(scene.textures)
        self.lights = light_data(scene.lights)
        self.camera = camera_data(scene.camera)
        # The shadow-ray lift (docs/contract.md, "Shadows"); attributes so that the stability
        # report can measure what a fixed epsilon would do instead.
        self.offset_scene = OFFSET_SCENE_FRACTION * scene.extent
        self.offset_position = OFFSET_POSITION_FRACTION
        return action

    def features(self, spp: int) -> KernelFeatures:
        lights, materials = self.scene.lights, self.scene.materials
        return kernel_features(self.geometry.features,
                               specular=materials.has_specular and lights.count > 0,
                               textures=self._textured(),
                               shadows=bool(lights.count and lights.shadowed.any()),
                               jitter=spp > 1, physical=lights.physical,
                               cutouts=materials.cutouts, gated=lights.gated)

    def _textured(self) -> bool:
        materials = self.scene.materials
        return bool(materials.varying.any() or materials.vertex_color.any())

    def render(self, settings: RenderSettings, progress=None,
               features: KernelFeatures | None = None, cancel=None) -> np.ndarray:
        """Render at the scene's resolution. Returns float32 (H, W, 4) RGBA, row 0 at the top;
        with `settings.aovs`, `self.aovs` then holds every AOV (see `AOV_NAMES`) as float32;
        `self.samples` (H, W int32) holds each pixel's sample count (spp unless
        `settings.adaptive`).

        `progress(done, total)` is called from worker threads as tiles finish: pixels traced
        of W·H (an adaptive render: of W·H per pass of `adaptive.passes`).
        `cancel` (anything with `is_set()`, e.g. a threading.Event) is checked before each
        tile; when set, RenderCanceled is raised once the tiles in flight finish. `features`
        overrides the scene's own kernel feature set (benchmarks use it to measure what
        specialisation saves); it must include every feature the scene needs, and its geometry
        queries must be the scene's own (a query for absent geometry would read an empty BVH)."""
        if features is not None and features.trace != self.geometry.features:
            raise ValueError(f"features.trace {features.trace} is not the scene's "
                             f"{self.geometry.features}")
        width, height = self.scene.resolution
        features = features or self.features(settings.spp)
        if settings.aovs:
            features = dataclasses.replace(features, aovs=True)
        pixels = width * height
        scene = self.scene
        work = frame_work(pixels, settings.spp, scene.lights.shadow_rays,
                          scene.triangles.count + scene.shapes.count)
        tier = compile_tier(work)
        kernel = render_kernel(features, tier)
        runtime.load(kernel.module)  # compiled on the Warp thread on first use
        image = wp.zeros(pixels, dtype=wp.vec4, device=DEVICE)
        aov = _aov_buffers(pixels if features.aovs else 0)
        spp = settings.spp
        nx, ny = stratification(spp)
        # Uniform: one pass of spp samples. Adaptive: passes of more samples for the pixels
        # `adaptive.refine` picks (docs/contract.md, "Adaptive sampling").
        counts_at = adaptive.passes(spp) if settings.adaptive is not None else [spp]
        kept = pixels if len(counts_at) > 1 else 0
        run = PassData()
        run.digits = wp.array(digit_table(spp), dtype=wp.vec3i, device=DEVICE)
        run.pixels = wp.zeros(0, dtype=wp.int32, device=DEVICE)
        run.first, run.last = 0, counts_at[0]
        run.sums = wp.zeros(kept, dtype=wp.vec4, device=DEVICE)
        run.squares = wp.zeros(kept, dtype=wp.float32, device=DEVICE)
        run.rng = wp.zeros(kept, dtype=wp.uint32, device=DEVICE)
        counts = np.full((height, width), counts_at[0], dtype=np.int32)
        rows = settings.tile_rows
        # The first pass's camera rays, traced in packets before each tile where they can be
        # (camera_packets; a tree too deep for the wide BVH's stack cannot; refining passes
        # of adaptive sampling trace in the tile): one buffer per tile in flight.
        packets = (camera_packets(features, tier) and self.geometry.data.wide != 0
                   and (counts_at[0] == 1
                        or counts_at[0] * packet_entries(width, rows) <= PACKET_RAYS))
        shaded = (packets and shade_packets(features)
                  and scene.lights.count <= MAX_PACKET_LIGHTS)
        # A uniform render shaded in packets: the packets finish their pixels, and a tile whose
        # packets finished every pixel needs no tile launch.
        finish = shaded and len(counts_at) == 1
        if packets:
            tracer = packet_kernel(tier, features if shaded else None)
            runtime.load(tracer.module)
        unpacked = camera_hits(0, 0)
        free_hits: queue.SimpleQueue = queue.SimpleQueue()
        starts = list(range(0, height, rows))
        total = pixels * len(counts_at)
        done = [0]
        done_lock = threading.Lock()

        def launch(start: int, rows: int, size: int) -> None:
            """The first pass: `rows` image rows from row `start`; a later one: pixels `start`
            .. `start` + `size` − 1 of `run.pixels` (`rows` = 0)."""
            if cancel is not None and cancel.is_set():
                raise RenderCanceled("render canceled")
            hits = unpacked
            finished = False
            if packets and rows > 0:
                hits = free_hits.get()
                if finish:
                    hits.unfinished.zero_()
                wp.launch(tracer, dim=packet_entries(width, rows) // PACKET, device=DEVICE,
                          inputs=[self.geometry.data, self.surfaces, self.materials,
                                  self.lights, self.textures, self.camera, self.offset_scene,
                                  self.offset_position, width, height, start, rows, run, nx,
                                  ny, int(features.jitter),
                                  int(settings.sampler == "stratified"), settings.seed, hits,
                                  image, int(finish)])
                finished = finish and int(hits.unfinished.numpy()[0]) == 0
            try:
                if not finished:
                    wp.launch(kernel, dim=size, device=DEVICE,
                              inputs=[self.geometry.data, self.surfaces, self.materials,
                                      self.lights, self.camera, self.offset_scene,
                                      self.offset_position, width, height, start, rows, run,
                                      nx, ny, int(settings.sampler == "stratified"),
                                      settings.seed, image, aov, self.textures, hits])
            finally:
                if hits is not unpacked:
                    free_hits.put(hits)
            if progress is not None:
                with done_lock:
                    done[0] += size
                    progress(done[0], total)

        threads = settings.thread_count
        if packets:
            for _ in range(max(threads, 1)):
                free_hits.put(camera_hits(packet_entries(width, rows), 1, counts_at[0],
                                          shaded))
        pool = concurrent.futures.ThreadPoolExecutor(threads) if threads > 1 else None
        try:
            launches = [(r, min(rows, height - r), min(rows, height - r) * width)
                        for r in starts]
            for n, last in enumerate(counts_at):
                if pool is None or len(launches) == 1:
                    for args in launches:
                        launch(*args)
                else:
                    for future in [pool.submit(launch, *args) for args in launches]:
                        future.result()
                if last == spp:
                    break
                refined = adaptive.refine(run.sums.numpy().reshape(height, width, 4),
                                          run.squares.numpy().reshape(height, width), counts,
                                          last, settings.adaptive, first=n == 0)
                if not refined.any():
                    break
                counts[refined] = counts_at[n + 1]
                # The next pass samples the refined pixels only, in row order, in pieces
                # small enough to keep every thread busy to the end (the pass is a barrier).
                listed = np.flatnonzero(refined).astype(np.int32)
                run.pixels = wp.array(listed, dtype=wp.int32, device=DEVICE)
                run.first, run.last = last, counts_at[n + 1]
                piece = max(REFINE_PIECE, -(-len(listed) // (threads * 8)))
                launches = [(k, 0, min(piece, len(listed) - k))
                            for k in range(0, len(listed), piece)]
        finally:
            if pool is not None:
                # On an error, a cancel or Ctrl-C, drop the tiles not started yet.
                pool.shutdown(wait=True, cancel_futures=True)
        if progress is not None and done[0] < total:
            progress(total, total)  # the passes no pixel needed
        self.samples = counts
        self.aovs = {}
        if features.aovs:
            shape = (height, width)
            hit = image.numpy().reshape(height, width, 4)[..., 3:4] > 0
            # The continuous AOVs' means: their sums times 1 / samples, in float32.
            weight = (np.float32(1.0) / counts.astype(np.float32))[..., None]
            self.aovs = {
                "depth": aov.depth.numpy().reshape(shape) * weight[..., 0],
                "normal": aov.normal.numpy().reshape(shape + (3,)) * weight,
                "albedo": aov.albedo.numpy().reshape(shape + (3,)) * weight,
                # World position: camera-relative plus the origin, where a ray hit.
                "position": np.where(hit, aov.position.numpy().reshape(shape + (3,)) * weight
                                     + self.scene.origin, 0.0).astype(np.float32),
                "primId": aov.prim.numpy().reshape(shape),
                "instanceId": aov.instance.numpy().reshape(shape),
            }
            if self.scene.semantics is not None:
                # The label index of each pixel's gprim (docs/contract.md, "AOVs").
                self.aovs["semantic"] = self.scene.semantics.of_prims(self.aovs["primId"])
        return image.numpy().reshape(height, width, 4)
