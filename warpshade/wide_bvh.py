"""An 8-wide BVH over a `wp.Mesh`'s triangles, traversed with SIMD box tests.

(Over 400 lines on purpose: the collapse, the node layout and the native traversal that reads
it are one data structure and change together.)

`wp.Mesh`'s BVH is binary: a ray visits one node per level and tests two boxes there, one
after the other. Collapsing it into 8-wide nodes (each node keeps up to eight of the binary
tree's descendants, which ones chosen by the surface area heuristic over the whole subtree,
as in Ylitie, Karras and Laine's 2017 wide BVHs: about 6 of 8 slots filled on bench/'s
stage, where opening the largest child first filled 4) cuts the levels a ray walks down to
about a third, and the eight child boxes of a node are tested at once in
8-lane vector registers (clang vector extensions; Warp compiles CPU kernels with
`-march=native`). On bench/'s 1.3 M-triangle blob, 8 wide traces 10-25% more rays per second
than 4 wide, and 16 wide fewer (`WIDTH`).

The leaves are `wp.Mesh`'s own: the same primitive ranges, their triangles copied in the
tree's order into blocks of BLOCK (4) triangles whose corners lie side by side per coordinate,
so that a block is tested at once in 4-lane registers with the watertight ray-triangle test of
`wp::intersect_ray_tri_woop`, operation for operation in each lane (its per-ray shear set up
once per ray): a hit's t, barycentrics and normal are bit for bit those of
`wp.mesh_query_ray`; only which of two triangles at exactly the same t is reported may differ
(the wide queries report the lowest leaf slot among them, whatever order they visit the boxes
in: TIE_SLACK). Closest-hit queries visit children near to far; any-hit queries in slot order
(sorting costs more than it saves there); the renderer's shadow rays first walk the subtree
where the last shadow ray of the same light was blocked (`wide_any_hinted`); its camera rays
are traced in packets of PACKET coherent rays, one walk for the packet
(`wide_closest_packet`, each ray's hit bit for bit `wide_closest`'s), and so can its shadow
rays (`wide_any_packet`, each ray's answer `wide_any`'s). `wp.Mesh` stays the reference
the tests compare against, and the fallback for a tree too deep for the traversal's stack
(`WideBvh.usable`), which never happens for the builders' depth-limited trees.

Each node is 8·WIDTH slots of 4 bytes (four cache lines): the children's boxes as lower x,
upper x, lower y, upper y, lower z, upper z (WIDTH floats each), then WIDTH child links and
WIDTH leaf sizes as int32. A link >= 0 is an inner node's index; a leaf links to
-(first + 1), `first` being its first block, and its size is its number of blocks; an empty
slot has an empty box. A block is BLOCK_FLOATS floats: for each of the 3 corners and 3 axes,
that coordinate of its BLOCK triangles (a leaf's last block repeats its first triangle in the
lanes it does not fill); `rows` holds BLOCK rows a block.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from .runtime import DEVICE

wp.set_module_options({"enable_backward": False})  # the snippets have no adjoints

WIDTH = 8  # children per node
NODE_SLOTS = 8 * WIDTH  # 6 box planes and 2 int rows of WIDTH each
BLOCK = 4  # triangles of a leaf tested at once
BLOCK_FLOATS = 9 * BLOCK  # a block's corners: 3 corners × 3 axes, BLOCK floats each
# Entries; a node pushes at most WIDTH − 1, so 36 levels fit: Warp's builders stop splitting
# at depth 32, and a wide tree is never deeper than its binary one (plus the top node).
STACK_SIZE = 256
MAX_DEPTH = STACK_SIZE // (WIDTH - 1)
# Entries of a tree's any-hit hints (`wide_any_hinted`), a power of 2: keys wrap around it.
HINTS = 4096
# Rays of a packet (`wide_closest_packet`, `wide_any_packet`): 8 neighbouring pixels.
PACKET = 8
# How far beyond a ray's best t, relative to it, the closest-hit queries still enter boxes: a
# triangle at exactly the best t (a tie) is never culled by a box entry rounded past it, so
# the lowest slot among equal t wins whatever order the boxes are visited in.
TIE_SLACK = 2.0 ** -20
_SLACK = f"{TIE_SLACK.hex()}f"
# From how many rays of a packet on a leaf its triangles are tested one at a time, all rays
# at once (fewer: ray by ray, a block of triangles at once).
LEAF_RAYS = 3
# From how many rays on a node every lane is tested (the rays going one way on every axis).
ALL_RAYS = 5

_COLLAPSE = """
    using namespace wp;
    const int W = %(width)d, SLOTS = %(slots)d;
    const int BLOCK = %(block)d, BLOCK_FLOATS = %(block_floats)d;
    Mesh m = mesh_get(mesh);
    const BVH& bvh = m.bvh;
    float* out = nodes.data + base * SLOTS;
    int* source = scratch.data + base;
    int* parent = parents.data + base;
    float* blocks = triangles.data + block_base * BLOCK_FLOATS;
    int* block_rows = rows.data + block_base * BLOCK;
    const float inf = __builtin_inff();
    // The SAH collapse (Ylitie, Karras and Laine 2017, without merging leaves): cost[n·W + i-1]
    // is the least expected cost of binary subtree n given at most i slots of a wide node
    // (one slot: it is a leaf, or a wide node of its own; more: it may be opened, its
    // children sharing the slots). A wide node costs its box area (the chance a ray enters
    // it, times its box tests); the leaves cost nothing, as each is a child of one wide node
    // in every collapse. Children come before parents in reverse breadth-first order.
    // split[n·W + i-1] is the slots n's left child takes when n is opened with i.
    info[3] = bvh.max_nodes > binary_capacity ? 1 : 0;
    if (info[3])
        return;
    int* order = orders.data;
    float* cost = costs.data;
    int8* split = splits.data;
    int ordered = 1;
    order[0] = *bvh.root;
    for (int q = 0; q < ordered; ++q) {
        const BVHPackedNodeHalf lo = bvh.node_lowers[order[q]];
        if (!lo.b) {
            order[ordered++] = lo.i;
            order[ordered++] = bvh.node_uppers[order[q]].i;
        }
    }
    for (int q = ordered - 1; q >= 0; --q) {
        const int n = order[q];
        const BVHPackedNodeHalf lo = bvh.node_lowers[n];
        const BVHPackedNodeHalf hi = bvh.node_uppers[n];
        const float dx = hi.x - lo.x, dy = hi.y - lo.y, dz = hi.z - lo.z;
        const float area = dx * dy + dy * dz + dz * dx;
        float* c = cost + n * W;
        if (lo.b) {
            for (int i = 0; i < W; ++i)
                c[i] = 0.0f;
            continue;
        }
        const float* left = cost + lo.i * W;
        const float* right = cost + hi.i * W;
        float opened[W + 1];
        for (int i = 2; i <= W; ++i) {
            opened[i] = inf;
            for (int j = 1; j < i; ++j) {
                const float both = left[j - 1] + right[i - j - 1];
                if (both < opened[i]) {
                    opened[i] = both;
                    split[n * W + i - 1] = int8(j);
                }
            }
        }
        c[0] = area + opened[W];
        for (int i = 2; i <= W; ++i)
            c[i - 1] = opened[i] < c[0] ? opened[i] : c[0];
    }
    // A wide node's children: its binary node opened with `slots`, the slots shared down the
    // subtree as the costs chose (a subtree kept whole where opening it costs no less).
    auto gather = [&](int n, int slots, int* child) -> int {
        if (slots == 1 || bvh.node_lowers[n].b) {
            child[0] = n;
            return 1;
        }
        int pending[W], pending_slots[W];
        int waiting = 0, found = 0;
        auto open = [&](int x, int i) {
            const int j = split[x * W + i - 1];
            pending[waiting] = bvh.node_uppers[x].i;
            pending_slots[waiting++] = i - j;
            pending[waiting] = bvh.node_lowers[x].i;
            pending_slots[waiting++] = j;
        };
        open(n, slots);
        while (waiting > 0) {
            --waiting;
            const int x = pending[waiting], i = pending_slots[waiting];
            if (i == 1 || bvh.node_lowers[x].b || !(cost[x * W + i - 1] < cost[x * W]))
                child[found++] = x;
            else
                open(x, i);
        }
        return found;
    };
    int count = 1;
    int block_count = 0;
    int depth = 1;
    int level_end = 1;
    source[0] = *bvh.root;
    parent[0] = 0;  // the part's root: under the top node, or the root of all
    for (int k = 0; k < count; ++k) {
        if (k == level_end) {
            depth += 1;
            level_end = count;
        }
        int child[W];
        // root_width slots at the part's root, whose children the top node takes over when
        // there are several parts.
        const int n = gather(source[k], k == 0 ? root_width : W, child);
        float* node = out + k * SLOTS;
        int* link = (int*)(node + 6 * W);
        for (int c = 0; c < W; ++c) {
            if (c < n) {
                const BVHPackedNodeHalf lo = bvh.node_lowers[child[c]];
                const BVHPackedNodeHalf hi = bvh.node_uppers[child[c]];
                node[c] = lo.x; node[W + c] = hi.x;
                node[2 * W + c] = lo.y; node[3 * W + c] = hi.y;
                node[4 * W + c] = lo.z; node[5 * W + c] = hi.z;
                if (lo.b) {
                    // The leaf's triangles in blocks of BLOCK, the corners of a block's
                    // triangles side by side per coordinate (9 rows of BLOCK floats); a last
                    // block not filled repeats its first triangle, which never wins a tie.
                    const int first = int(lo.i), size = int(hi.i) - int(lo.i);
                    const int leaf_blocks = (size + BLOCK - 1) / BLOCK;
                    link[c] = -(block_base + block_count) - 1;
                    link[W + c] = leaf_blocks;
                    for (int b = 0; b < leaf_blocks; ++b, ++block_count) {
                        float* block = blocks + block_count * BLOCK_FLOATS;
                        for (int lane = 0; lane < BLOCK; ++lane) {
                            const int at = b * BLOCK + (b * BLOCK + lane < size ? lane : 0);
                            const int face = bvh.primitive_indices[first + at];
                            block_rows[block_count * BLOCK + lane] = part_rows.data[face];
                            for (int corner = 0; corner < 3; ++corner) {
                                const vec3 p = m.points[m.indices[face * 3 + corner]];
                                for (int axis = 0; axis < 3; ++axis)
                                    block[(corner * 3 + axis) * BLOCK + lane] = p[axis];
                            }
                        }
                    }
                } else {
                    link[c] = base + count;
                    link[W + c] = 0;
                    parent[count] = base + k;
                    source[count++] = child[c];
                }
            } else {
                node[c] = inf; node[W + c] = -inf;
                node[2 * W + c] = inf; node[3 * W + c] = -inf;
                node[4 * W + c] = inf; node[5 * W + c] = -inf;
                link[c] = -1;
                link[W + c] = 0;
            }
        }
    }
    info[0] = count;
    info[1] = depth;
    info[2] = block_count;
""" % {"width": WIDTH, "slots": NODE_SLOTS, "block": BLOCK, "block_floats": BLOCK_FLOATS}


@wp.func_native(_COLLAPSE)
def _collapse(mesh: wp.uint64, nodes: wp.array(dtype=wp.float32),
              scratch: wp.array(dtype=wp.int32), parents: wp.array(dtype=wp.int32), base: int,
              root_width: int, triangles: wp.array(dtype=wp.float32),
              rows: wp.array(dtype=wp.int32), part_rows: wp.array(dtype=wp.int32), block_base: int,
              orders: wp.array(dtype=wp.int32), costs: wp.array(dtype=wp.float32),
              splits: wp.array(dtype=wp.int8), binary_capacity: int,
              info: wp.array(dtype=wp.int32)):
    """Write part `mesh`'s wide nodes from `base` on (and each one's parent node, 0 for its
    root), its leaf blocks and their rows from block `block_base` on; info = (node count,
    depth, block count, 1 if the binary tree has more than `binary_capacity` nodes and nothing
    was written). `orders`, `costs` and
    `splits` are the SAH collapse's scratch (binary_capacity, ·W and ·W entries)."""
    ...


@wp.kernel
def _collapse_kernel(mesh: wp.uint64, nodes: wp.array(dtype=wp.float32),
                     scratch: wp.array(dtype=wp.int32), parents: wp.array(dtype=wp.int32),
                     base: int, root_width: int, triangles: wp.array(dtype=wp.float32),
                     rows: wp.array(dtype=wp.int32), part_rows: wp.array(dtype=wp.int32),
                     block_base: int,
                     orders: wp.array(dtype=wp.int32), costs: wp.array(dtype=wp.float32),
                     splits: wp.array(dtype=wp.int8), binary_capacity: int,
                     info: wp.array(dtype=wp.int32)):
    _collapse(mesh, nodes, scratch, parents, base, root_width, triangles, rows, part_rows,
              block_base, orders, costs, splits, binary_capacity, info)


# What every query shares: the vector types, the slab's min and max, the prefetch, and the
# block test for a ray's shear.
_SHARED = """
    using namespace wp;
    const int W = %(width)d, SLOTS = %(slots)d, BLOCK_FLOATS = %(block_floats)d;
    typedef float fw __attribute__((ext_vector_type(%(width)d)));
    typedef int iw __attribute__((ext_vector_type(%(width)d)));
    const float* all = nodes.data;
    const float* blocks = triangles.data;
    // The slab test's max and min as one instruction each (x86's maxps: the second operand
    // where either is NaN), not IEEE maxNum's NaN handling: no slab distance is NaN, as no
    // direction component is 0 (mesh_query_ray_safe_dir).
    auto larger = [](fw a, fw b) -> fw { return a > b ? a : b; };
    auto smaller = [](fw a, fw b) -> fw { return a < b ? a : b; };
    // A hit inner child's four cache lines, asked for as soon as its box is hit (it is
    // visited next, or later from the stack).
    auto prefetch = [&](int child) {
        const char* line = (const char*)(all + child * SLOTS);
        for (int k = 0; k < SLOTS * 4; k += 64)
            __builtin_prefetch(line + k);
    };
    // A block's BLOCK triangles at once, lane by lane the same operations (so the same
    // floats): the lanes that hit in [0, best) (or [0, best] if `inclusive`) as bits, with
    // their t and barycentrics; the ray's shear (kx, ky, kz; Sx, Sy, Sz) and origin passed in.
    typedef float fb __attribute__((ext_vector_type(%(block)d)));
    typedef int ib __attribute__((ext_vector_type(%(block)d)));
    typedef bool bb __attribute__((ext_vector_type(%(block)d)));
    const int B = %(block)d;
    auto lane_row = [](const float* block, int r) -> fb {
        fb x;
        __builtin_memcpy(&x, block + r * B, sizeof(fb));
        return x;
    };
    auto diff_products = [](auto a, auto b, auto c, auto d) {  // wp::diff_product per lane
        const auto cd = c * d;
        const auto diff = __builtin_elementwise_fma(a, b, -cd);
        const auto error = __builtin_elementwise_fma(-c, d, cd);
        return diff + error;
    };
    // The test proper, lane by lane: over a block's triangles for one ray (fb), or over a
    // packet's rays for one triangle (fw); the corners' coordinates in the ray's (kx, ky, kz)
    // order. The same source is the same floats in either (contractions included).
    auto woop = [&](auto pax, auto pay, auto paz, auto pbx, auto pby, auto pbz, auto pcx,
                    auto pcy, auto pcz, auto okx, auto oky, auto okz, auto skx, auto sky,
                    auto skz, auto best, bool inclusive, auto& t, auto& u, auto& v) {
        typedef decltype(okx) F;
        typedef decltype(okx < okx) I;
        const F az = paz - okz, bz = pbz - okz;
        const F cz = pcz - okz;
        const F Ax = (pax - okx) - skx * az;
        const F Ay = (pay - oky) - sky * az;
        const F Bx = (pbx - okx) - skx * bz;
        const F By = (pby - oky) - sky * bz;
        const F Cx = (pcx - okx) - skx * cz;
        const F Cy = (pcy - oky) - sky * cz;
        F U = diff_products(Cx, By, Cy, Bx);
        F V = diff_products(Ax, Cy, Ay, Cx);
        F W = diff_products(Bx, Ay, By, Ax);
        const I zero = (U == 0.0f) | (V == 0.0f) | (W == 0.0f);
        if (__builtin_reduce_or(zero)) {  // on an edge or vertex: again in double precision
            for (int lane = 0; lane < int(sizeof(F) / sizeof(float)); ++lane) {
                if (!zero[lane])
                    continue;
                U[lane] = (float)((double)Cx[lane] * (double)By[lane]
                                  - (double)Cy[lane] * (double)Bx[lane]);
                V[lane] = (float)((double)Ax[lane] * (double)Cy[lane]
                                  - (double)Ay[lane] * (double)Cx[lane]);
                W[lane] = (float)((double)Bx[lane] * (double)Ay[lane]
                                  - (double)By[lane] * (double)Ax[lane]);
            }
        }
        const I outside = ((U < 0.0f) | (V < 0.0f) | (W < 0.0f))
                          & ((U > 0.0f) | (V > 0.0f) | (W > 0.0f));
        const F det = U + V + W;
        const F T = U * (skz * az) + V * (skz * bz) + W * (skz * cz);
        // xorf(T, sign_mask(det)) < 0: T and det of opposite signs, the hit behind the ray.
        const I signed_t = __builtin_bit_cast(I, T)
                           ^ (__builtin_bit_cast(I, det) & (I)(int)0x80000000);
        const I behind = __builtin_bit_cast(F, signed_t) < 0.0f;
        const F rcp_det = 1.0f / det;
        t = T * rcp_det;
        u = U * rcp_det;
        v = V * rcp_det;
        const I in_range = inclusive ? (I)(t <= best) : (I)(t < best);
        return (I)(~outside & (det != 0.0f) & ~behind & in_range & (t >= 0.0f));
    };
    auto watertight_ray = [&](const float* block, float best, bool inclusive, int kx, int ky,
                              int kz, fb okx, fb oky, fb okz, fb skx, fb sky, fb skz,
                              fb& t, fb& u, fb& v) -> unsigned {
        const ib hit = woop(lane_row(block, kx), lane_row(block, ky), lane_row(block, kz),
                            lane_row(block, 3 + kx), lane_row(block, 3 + ky),
                            lane_row(block, 3 + kz), lane_row(block, 6 + kx),
                            lane_row(block, 6 + ky), lane_row(block, 6 + kz), okx, oky, okz,
                            skx, sky, skz, (fb)best, inclusive, t, u, v);
        return __builtin_bit_cast(unsigned char, __builtin_convertvector(hit, bb))
               & ((1u << B) - 1);
    };
"""

# One ray's traversal, shared by the closest-hit and any-hit queries (each visits the
# children its own way: CLOSEST_VISIT, ANY_VISIT): the ray's set-up and block test.
_RAY = """
    const vec3 d = mesh_query_ray_safe_dir(direction);
    const float rx = 1.0f / d[0], ry = 1.0f / d[1], rz = 1.0f / d[2];
    const int near_x = rx >= 0.0f ? 0 : W, near_y = ry >= 0.0f ? 2 * W : 3 * W;
    const int near_z = rz >= 0.0f ? 4 * W : 5 * W;
    const int far_x = near_x ^ W, far_y = near_y ^ W, far_z = near_z ^ W;
    const fw ox = origin[0], oy = origin[1], oz = origin[2];
    const fw irx = rx, iry = ry, irz = rz;
    const fw zero = 0.0f;
    // wp::intersect_ray_tri_woop's watertight test (Woop, Benthin and Wald 2013), operation
    // for operation, with its per-ray shear set up once here rather than per triangle.
    const int kz = max_dim(direction);
    int kx = kz + 1 == 3 ? 0 : kz + 1;
    int ky = kx + 1 == 3 ? 0 : kx + 1;
    if (direction[kz] < 0.0f) {
        const int swap = kx;
        kx = ky;
        ky = swap;
    }
    const float Sx = direction[kx] / direction[kz];
    const float Sy = direction[ky] / direction[kz];
    const float Sz = 1.0f / direction[kz];
    const fb okx = origin[kx], oky = origin[ky], okz = origin[kz];
    const fb skx = Sx, sky = Sy, skz = Sz;
    auto watertight = [&](const float* block, float best, bool inclusive, fb& t, fb& u,
                          fb& v) -> unsigned {
        return watertight_ray(block, best, inclusive, kx, ky, kz, okx, oky, okz, skx, sky,
                              skz, t, u, v);
    };
"""

_TRAVERSE = _SHARED + _RAY

# The walk from node `root` down the tree, each node's hit children visited by `visit`.
_WALK = """
    float best = t_max;
    int stack_node[%(stack)d];
    float stack_t[%(stack)d];
    int top = 0;
    int node = root;
    %(declare)s
    while (true) {
        const float* box = all + node * SLOTS;
        const int* link = (const int*)(box + 6 * W);
        fw lx, fx, ly, fy, lz, fz;
        __builtin_memcpy(&lx, box + near_x, sizeof(fw));
        __builtin_memcpy(&fx, box + far_x, sizeof(fw));
        __builtin_memcpy(&ly, box + near_y, sizeof(fw));
        __builtin_memcpy(&fy, box + far_y, sizeof(fw));
        __builtin_memcpy(&lz, box + near_z, sizeof(fw));
        __builtin_memcpy(&fz, box + far_z, sizeof(fw));
        // The slabs, the ray's range folded in (up to `%(limit)s`: enter == limit is let
        // through, a box visited for nothing, never a box missed).
        const fw enter = larger(larger((lx - ox) * irx, (ly - oy) * iry),
                                larger((lz - oz) * irz, zero));
        const fw leave = smaller(smaller((fx - ox) * irx, (fy - oy) * iry),
                                 smaller((fz - oz) * irz, (fw)%(limit)s));
        const iw hit = enter <= leave;
        typedef bool bw __attribute__((ext_vector_type(%(width)d)));
        unsigned lanes = __builtin_bit_cast(unsigned char, __builtin_convertvector(hit, bw));
        float enter_t[W];
        __builtin_memcpy(enter_t, &enter, sizeof(fw));
%(visit)s
    }
    %(finish)s
"""

# A node's hit children in a closest-hit query.
CLOSEST_VISIT = r'''
        // The leaves among the hit children are tested at once, the inner ones visited near to
        // far (pushed far first); a stack entry whose box starts beyond the reach of the
        // closest hit so far (TIE_SLACK) is dropped.
        int inner[W];
        float inner_t[W];
        int inner_count = 0;
        while (lanes) {
            const int c = __builtin_ctz(lanes);
            lanes &= lanes - 1;
            const int child = link[c];
            if (child >= 0) {
                prefetch(child);
                int at = inner_count++;  // insertion by entry distance, nearest first
                while (at > 0 && inner_t[at - 1] > enter_t[c]) {
                    inner[at] = inner[at - 1];
                    inner_t[at] = inner_t[at - 1];
                    --at;
                }
                inner[at] = child;
                inner_t[at] = enter_t[c];
                continue;
            }
            const int first = -child - 1;
            const int last = first + link[W + c];
            for (int b = first; b < last; ++b) {
                fb tri_t, tri_u, tri_v;
                unsigned hits = watertight(blocks + b * BLOCK_FLOATS, best, true, tri_t, tri_u,
                                           tri_v);
                if (!hits)
                    continue;
                int lane = __builtin_ctz(hits);  // the nearest, the first of equals
                for (hits &= hits - 1; hits; hits &= hits - 1) {
                    const int other = __builtin_ctz(hits);
                    if (tri_t[other] < tri_t[lane])
                        lane = other;
                }
                const int slot = b * B + lane;  // the lowest slot wins a tie in t
                if (tri_t[lane] < best || (found && slot < hit_slot)) {
                    best = tri_t[lane];
                    reach = best + best * %(slack)s;
                    found = true;
                    hit_slot = slot;
                    u = tri_u[lane];
                    v = tri_v[lane];
                }
            }
        }
        if (top + inner_count > %(stack)d) {
            overflow = 1;  // cannot happen for a tree of at most MAX_DEPTH levels
            break;
        }
        if (inner_count > 0) {
            for (int c = inner_count - 1; c > 0; --c) {
                stack_node[top] = inner[c];
                stack_t[top] = inner_t[c];
                ++top;
            }
            if (inner_t[0] <= reach) {
                node = inner[0];
                continue;
            }
        }
        bool next = false;
        while (top > 0) {
            --top;
            if (stack_t[top] <= reach) {
                node = stack_node[top];
                next = true;
                break;
            }
        }
        if (!next)
            break;'''

# A node's hit children in an any-hit query: the leaves tested at once (the first hit ends
# the query), the inner children visited in slot order.
ANY_VISIT = r'''
        int inner[W];
        int inner_count = 0;
        while (lanes) {
            const int c = __builtin_ctz(lanes);
            lanes &= lanes - 1;
            const int child = link[c];
            if (child >= 0) {
                prefetch(child);
                inner[inner_count++] = child;
                continue;
            }
            const int first = -child - 1;
            const int last = first + link[W + c];
            for (int b = first; b < last; ++b) {
                fb tri_t, tri_u, tri_v;
                if (watertight(blocks + b * BLOCK_FLOATS, best, false, tri_t, tri_u, tri_v))
                    return %(found)s;
            }
        }
        if (top + inner_count > %(stack)d) {
            overflow = 1;  // cannot happen for a tree of at most MAX_DEPTH levels
            break;
        }
        if (inner_count > 0) {
            for (int c = inner_count - 1; c > 0; --c)
                stack_node[top++] = inner[c];
            node = inner[0];
            continue;
        }
        if (top == 0)
            break;
        node = stack_node[--top];'''

_SIZES = {"stack": STACK_SIZE, "width": WIDTH, "slots": NODE_SLOTS, "block": BLOCK,
          "block_floats": BLOCK_FLOATS}

_CLOSEST = (_TRAVERSE + _WALK) % (_SIZES | {
    "declare": f"bool found = false;\n    int hit_slot = 0;\n"
               f"    float reach = t_max + t_max * {_SLACK};",
    "limit": "reach",
    "visit": CLOSEST_VISIT % {"stack": STACK_SIZE, "slack": _SLACK},
    "finish": """t = best;
    if (found) {
        row = rows.data[hit_slot];
        const float* c = blocks + (hit_slot / B) * BLOCK_FLOATS + hit_slot % B;
        const vec3 p(c[0], c[B], c[2 * B]);
        normal = normalize(cross(vec3(c[3 * B], c[4 * B], c[5 * B]) - p,
                                 vec3(c[6 * B], c[7 * B], c[8 * B]) - p));
    }
    return found ? 1 : 0;""",
})

_ANY = (_TRAVERSE + _WALK) % (_SIZES | {
    "declare": "", "limit": "best",
    "visit": ANY_VISIT % {"stack": STACK_SIZE, "found": "1"},
    "finish": "return 0;",
})

# The any-hit query led by a hint: the subtree of the parent of the node where the last ray of
# the same key found its occluder is walked first (its root's box tests are those the whole
# walk would make there, and every ancestor's box holds its children's, so it answers yes
# only where the whole walk would); then, if it found nothing, the whole tree. The parent's
# subtree rather than the node's: on bench/'s stage it leads 6% more shadow rays per second,
# and the grandparent's 4% fewer than the parent's.
_ANY_HINTED = _TRAVERSE % _SIZES + """
    auto occluder_from = [&](int root) -> int {""" + _WALK % (_SIZES | {
    "declare": "", "limit": "best",
    "visit": ANY_VISIT % {"stack": STACK_SIZE, "found": "node"},
    "finish": "return -1;"}) + """
    };
    int* hint = hints.data + (key & (hints.shape[0] - 1));
    const int start = __atomic_load_n(hint, __ATOMIC_RELAXED);
    if (start > 0 && occluder_from(start) >= 0)
        return 1;
    const int at = occluder_from(root);
    const int next = at > 0 ? parents.data[at] : 0;
    if (next != start)
        __atomic_store_n(hint, next, __ATOMIC_RELAXED);
    return at >= 0 ? 1 : 0;
"""


# What both packet queries share: the rays' set-up and what they have in common (shear axes,
# near planes).
_PACKET_RAYS = r"""
    const int P = %(packet)d, STACK = %(stack)d;
    typedef float fp __attribute__((ext_vector_type(%(packet)d)));
    typedef int ip __attribute__((ext_vector_type(%(packet)d)));
    typedef bool bp __attribute__((ext_vector_type(%(packet)d)));
    typedef %(mask)s packet_bits;
    const fw zero = 0.0f;
    const float inf = __builtin_inff();
    const unsigned active = unsigned(lanes) & ((1u << P) - 1);
    if (!active)
        return 0;
    // Each ray's set-up, as in _RAY, for the rays at once (the lanes not traced copy a traced
    // ray's, never reported): the same floats, as a division is correctly rounded and a
    // comparison or choice exact in every lane.
    fp ox, oy, oz, dx, dy, dz, best;
    if (active == (1u << P) - 1) {
        // A full packet: its rays' vectors read as they lie (x y z x y z ...), then sorted
        // by axis (gathers are slower).
        static_assert(P == 8, "the shuffles sort 8 rays");
        auto axes = [&](const vec3* v, fp& x, fp& y, fp& z) {
            fp a, b, c;
            __builtin_memcpy(&a, v, sizeof(fp));
            __builtin_memcpy(&b, (const float*)v + P, sizeof(fp));
            __builtin_memcpy(&c, (const float*)v + 2 * P, sizeof(fp));
            x = __builtin_shufflevector(__builtin_shufflevector(a, b, 0, 3, 6, 9, 12, 15, -1, -1),
                                        c, 0, 1, 2, 3, 4, 5, 10, 13);
            y = __builtin_shufflevector(__builtin_shufflevector(a, b, 1, 4, 7, 10, 13, -1, -1, -1),
                                        c, 0, 1, 2, 3, 4, 8, 11, 14);
            z = __builtin_shufflevector(__builtin_shufflevector(a, b, 2, 5, 8, 11, 14, -1, -1, -1),
                                        c, 0, 1, 2, 3, 4, 9, 12, 15);
        };
        axes(origins.data + first, ox, oy, oz);
        axes(directions.data + first, dx, dy, dz);
        __builtin_memcpy(&best, t_max.data + first, sizeof(fp));
    } else {
        const int spare = __builtin_ctz(active);
        for (int r = 0; r < P; ++r) {
            const int i = first + (((active >> r) & 1) ? r : spare);
            const vec3 origin = origins.data[i], direction = directions.data[i];
            ox[r] = origin[0]; oy[r] = origin[1]; oz[r] = origin[2];
            dx[r] = direction[0]; dy[r] = direction[1]; dz[r] = direction[2];
            best[r] = t_max.data[i];
        }
    }
    const fp tiny = 1.0e-20f;  // mesh_query_ray_safe_dir's for a zero component
    const fp rx = 1.0f / (dx == 0.0f ? tiny : dx), ry = 1.0f / (dy == 0.0f ? tiny : dy);
    const fp rz = 1.0f / (dz == 0.0f ? tiny : dz);
    // The shear axes: kz the largest |direction| (max_dim: the first of equals), then the
    // next two, swapped where the direction along kz is negative.
    auto magnitude = [](fp x) -> fp {
        return __builtin_bit_cast(fp, __builtin_bit_cast(ip, x) & 0x7fffffff);
    };
    const fp adx = magnitude(dx), ady = magnitude(dy), adz = magnitude(dz);
    const ip y_larger = ady > adx;
    const ip kzv = adz > (y_larger ? ady : adx) ? (ip)2 : (y_larger & 1);
    auto pick = [](ip k, fp x, fp y, fp z) -> fp { return k == 0 ? x : (k == 1 ? y : z); };
    const fp dkz = pick(kzv, dx, dy, dz);
    const ip next_x = kzv == 2 ? (ip)0 : kzv + 1;
    const ip next_y = next_x == 2 ? (ip)0 : next_x + 1;
    const ip kxv = dkz < 0.0f ? next_y : next_x, kyv = dkz < 0.0f ? next_x : next_y;
    const fp sx = pick(kxv, dx, dy, dz) / dkz, sy = pick(kyv, dx, dy, dz) / dkz;
    const fp sz = 1.0f / dkz;
    const fp okx = pick(kxv, ox, oy, oz), oky = pick(kyv, ox, oy, oz);
    const fp okz = pick(kzv, ox, oy, oz);
    int near_x[P], near_y[P], near_z[P];
    int kx[P], ky[P], kz[P];
    const ip near_xv = rx >= 0.0f ? (ip)0 : (ip)W;
    const ip near_yv = ry >= 0.0f ? (ip)(2 * W) : (ip)(3 * W);
    const ip near_zv = rz >= 0.0f ? (ip)(4 * W) : (ip)(5 * W);
    __builtin_memcpy(near_x, &near_xv, sizeof(ip));
    __builtin_memcpy(near_y, &near_yv, sizeof(ip));
    __builtin_memcpy(near_z, &near_zv, sizeof(ip));
    __builtin_memcpy(kx, &kxv, sizeof(ip));
    __builtin_memcpy(ky, &kyv, sizeof(ip));
    __builtin_memcpy(kz, &kzv, sizeof(ip));
    ip ray_bit;
    for (int r = 0; r < P; ++r)
        ray_bit[r] = 1 << r;
    // Whether every ray has the same shear axes (a camera's neighbouring pixels nearly
    // always): then a leaf is tested one triangle at a time for all its rays at once.
    const int ax = kx[0], ay = ky[0], az = kz[0];
    const bool same_axes = !__builtin_reduce_or((kxv != ax) | (kyv != ay) | (kzv != az));
    // The rays' near planes the same on every axis.
    const bool same_signs = !__builtin_reduce_or((near_xv != near_x[0]) | (near_yv != near_y[0])
                                                 | (near_zv != near_z[0]));
    auto bits = [](iw m) -> unsigned {  // a child's lane as bit
        typedef bool bw __attribute__((ext_vector_type(%(width)d)));
        return __builtin_bit_cast(unsigned char, __builtin_convertvector(m, bw));
    };
    auto ray_bits = [](ip m) -> unsigned {  // a ray's lane as bit
        return __builtin_bit_cast(packet_bits, __builtin_convertvector(m, bp));
    };
    auto lanes_of = [&](unsigned m) -> ip { return (ray_bit & (int)m) != 0; };
    // A leaf's blocks (child c of the node whose links are `link`) asked for at once: the
    // leaves of a node are tested once all are on their way.
    auto prefetch_leaf = [&](const int* link, int c) {
        const char* line = (const char*)(blocks + (-link[c] - 1) * BLOCK_FLOATS);
        for (int k = 0; k < link[W + c] * BLOCK_FLOATS * 4; k += 64)
            __builtin_prefetch(line + k);
    };
    // Triangle j of a leaf block against every ray at once (`woop` over rays, their shear
    // axes the same: ax, ay, az): the rays that hit it in [0, limit) (or [0, limit] if
    // `inclusive`), with their t and barycentrics.
    auto triangle_rays = [&](const float* block, int j, fp limit, bool inclusive, fp& t,
                             fp& u, fp& v) -> ip {
        auto corner = [&](int row) -> fp { return block[row * B + j]; };
        return woop(corner(ax), corner(ay), corner(az), corner(3 + ax), corner(3 + ay),
                    corner(3 + az), corner(6 + ax), corner(6 + ay), corner(6 + az), okx, oky,
                    okz, sx, sy, sz, limit, inclusive, t, u, v);
    };
"""

_PACKET_SIZES = {"packet": PACKET, "stack": STACK_SIZE, "width": WIDTH, "slack": _SLACK,
                 "leaf_rays": LEAF_RAYS, "all_rays": ALL_RAYS,
                 "mask": {8: "unsigned char", 16: "unsigned short"}[PACKET]}

# Most rays, one way: every lane tested (straight code), the rays not traced masked.
_ALL_LANES = r"""
#pragma unroll
            for (int r = 0; r < P; ++r)
                test_ray(r, lx, fx, ly, fy, lz, fz, (iw)(-(int)((rays >> r) & 1)));"""

# A node's boxes tested for the packet's rays `rays`, each ray up to its `limit`; when
# `coherent_when` holds (the rays' near planes the same on every axis), by `coherent`.
_PACKET_NODE = r"""
        // The node's boxes, the single-ray query's slab test (the same floats); per child,
        // the rays that hit it (bit r of lane c) and the nearest of their entries.
        iw child_rays = 0;
        fw nearest = inf;
        // Ray r's test of the node's children at once, their planes near and far for it.
        auto test_ray = [&](int r, fw lx, fw fx, fw ly, fw fy, fw lz, fw fz, iw traced) {
            const fw Ox = ox[r], Oy = oy[r], Oz = oz[r];
            const fw Rx = rx[r], Ry = ry[r], Rz = rz[r];
            const fw enter = larger(larger((lx - Ox) * Rx, (ly - Oy) * Ry),
                                    larger((lz - Oz) * Rz, zero));
            const fw leave = smaller(smaller((fx - Ox) * Rx, (fy - Oy) * Ry),
                                     smaller((fz - Oz) * Rz, (fw)%(limit)s[r]));
            const iw hit = (enter <= leave) & traced;
            child_rays |= hit & (iw)(1 << r);
            nearest = hit ? smaller(nearest, enter) : nearest;
        };
        if (%(coherent_when)s) {
            fw lx, fx, ly, fy, lz, fz;  // the planes near and far for every ray
            __builtin_memcpy(&lx, box + near_x[0], sizeof(fw));
            __builtin_memcpy(&fx, box + (near_x[0] ^ W), sizeof(fw));
            __builtin_memcpy(&ly, box + near_y[0], sizeof(fw));
            __builtin_memcpy(&fy, box + (near_y[0] ^ W), sizeof(fw));
            __builtin_memcpy(&lz, box + near_z[0], sizeof(fw));
            __builtin_memcpy(&fz, box + (near_z[0] ^ W), sizeof(fw));
%(coherent)s
        } else {  // few rays, or rays going different ways: each its own planes
            for (unsigned m = rays; m; m &= m - 1) {
                const int r = __builtin_ctz(m);
                fw lx, fx, ly, fy, lz, fz;
                __builtin_memcpy(&lx, box + near_x[r], sizeof(fw));
                __builtin_memcpy(&fx, box + (near_x[r] ^ W), sizeof(fw));
                __builtin_memcpy(&ly, box + near_y[r], sizeof(fw));
                __builtin_memcpy(&fy, box + (near_y[r] ^ W), sizeof(fw));
                __builtin_memcpy(&lz, box + near_z[r], sizeof(fw));
                __builtin_memcpy(&fz, box + (near_z[r] ^ W), sizeof(fw));
                test_ray(r, lx, fx, ly, fy, lz, fz, (iw)(-1));
            }
        }
"""

# Rays going one way: the children some ray of the packet may hit, by one interval test over
# the packet's bounds (_PACKET_BOUNDS), then only those children's boxes tested, for all the
# rays at once, each ray's slab test the single-ray query's (the same floats). The interval
# test never drops a child a ray hits: rounding is monotonic, so a rounded difference or
# product is monotonic in each operand (a product in one operand while the other keeps its
# sign, as every ray's reciprocal direction has the same sign on an axis here); computed with
# the same operations from the extreme origins and reciprocals, the bound's entry into a box
# is no later than any ray's, and its exit no earlier.
_CANDIDATES = r"""
            const fw enter_bound = larger(
                larger(smaller((lx - near_o[0]) * r_lo[0], (lx - near_o[0]) * r_hi[0]),
                       smaller((ly - near_o[1]) * r_lo[1], (ly - near_o[1]) * r_hi[1])),
                larger(smaller((lz - near_o[2]) * r_lo[2], (lz - near_o[2]) * r_hi[2]), zero));
            const fw leave_bound = smaller(
                smaller(larger((fx - far_o[0]) * r_lo[0], (fx - far_o[0]) * r_hi[0]),
                        larger((fy - far_o[1]) * r_lo[1], (fy - far_o[1]) * r_hi[1])),
                smaller(larger((fz - far_o[2]) * r_lo[2], (fz - far_o[2]) * r_hi[2]),
                        (fw)t_bound));
            const ip traced = lanes_of(rays);
            for (unsigned maybe = bits(enter_bound <= leave_bound); maybe; maybe &= maybe - 1) {
                const int c = __builtin_ctz(maybe);
                auto plane = [&](int at) -> fp { return box[at + c]; };  // from the node
                const fp enter = most(most((plane(near_x[0]) - ox) * rx,
                                           (plane(near_y[0]) - oy) * ry),
                                      most((plane(near_z[0]) - oz) * rz, (fp)0.0f));
                const fp leave = least(least((plane(near_x[0] ^ W) - ox) * rx,
                                             (plane(near_y[0] ^ W) - oy) * ry),
                                       least((plane(near_z[0] ^ W) - oz) * rz, best));
                child_rays[c] = int(ray_bits((enter <= leave) & traced));
            }"""

# The packet's bounds for `_CANDIDATES` (the lanes not traced are copies of traced ones): per
# axis, the origin that enters a box's near plane last and the one that leaves its far plane
# last, the least and most reciprocal direction; the longest range.
_PACKET_BOUNDS = r"""
    auto most = [](fp a, fp b) -> fp { return a > b ? a : b; };  // `larger`, over rays
    auto least = [](fp a, fp b) -> fp { return a < b ? a : b; };
    float near_o[3], far_o[3], r_lo[3], r_hi[3];
    {
        const fp o3[3] = {ox, oy, oz}, r3[3] = {rx, ry, rz};
        for (int a = 0; a < 3; ++a) {
            const float o_min = __builtin_reduce_min(o3[a]);
            const float o_max = __builtin_reduce_max(o3[a]);
            const bool positive = r3[a][0] >= 0.0f;
            near_o[a] = positive ? o_max : o_min;
            far_o[a] = positive ? o_min : o_max;
            r_lo[a] = __builtin_reduce_min(r3[a]);
            r_hi[a] = __builtin_reduce_max(r3[a]);
        }
    }
    const float t_bound = __builtin_reduce_max(best);
"""

# The closest-hit query for a packet of up to PACKET coherent rays (neighbouring camera
# pixels): the tree is walked once for the packet, each node's boxes loaded once and tested
# ray by ray as `wide_closest` tests them (the same floats), a child taking the mask of the
# rays that hit it, visited near to far by the nearest entry among its rays; a stack entry
# keeps that entry and drops the rays that found a hit nearer since. A leaf's blocks are
# asked for before its node's leaves are tested; a leaf is tested ray by ray with the block
# test, or, reached by LEAF_RAYS rays or more of the same shear axes, triangle by triangle for
# all of them at once (`woop` over rays): either way every (ray, triangle) t, u, v is
# `wide_closest`'s. Among triangles at exactly the same t the lowest slot wins in both
# queries, and both let through boxes up to TIE_SLACK beyond the best t, so that the winner
# does not depend on the visiting order.
_CLOSEST_PACKET = _SHARED % _SIZES + (_PACKET_RAYS + r"""
    fp hit_u = 0.0f, hit_v = 0.0f;
    fp reach = best + best * %(slack)s;
    ip hit_slot = 0, found = 0;
    int stack_node[STACK];
    unsigned stack_rays[STACK];
    float stack_t[STACK];  // the nearest entry distance of its rays
    int top = 0;
    int node = root;
    unsigned rays = active;
    while (true) {
        const float* box = all + node * SLOTS;
        const int* link = (const int*)(box + 6 * W);
%(node)s
        int inner[W], inner_lane[W];
        float inner_t[W];
        int inner_count = 0;
        unsigned leaf_lanes = 0;
        for (unsigned l = bits(child_rays != 0); l; l &= l - 1) {
            const int c = __builtin_ctz(l);
            const int child = link[c];
            if (child >= 0) {
                prefetch(child);
                int at = inner_count++;  // insertion by the rays' nearest entry, nearest first
                while (at > 0 && inner_t[at - 1] > nearest[c]) {
                    inner[at] = inner[at - 1];
                    inner_lane[at] = inner_lane[at - 1];
                    inner_t[at] = inner_t[at - 1];
                    --at;
                }
                inner[at] = child;
                inner_lane[at] = c;
                inner_t[at] = nearest[c];
                continue;
            }
            leaf_lanes |= 1u << c;
            prefetch_leaf(link, c);
        }
        for (unsigned l = leaf_lanes; l; l &= l - 1) {
            const int c = __builtin_ctz(l);
            const int child = link[c];
            // A leaf: its rays test its blocks; the lowest slot wins a tie in t (the nearest
            // and the first of equals, then against the best so far).
            const int first_block = -child - 1;
            const int last = first_block + link[W + c];
            const unsigned leaf_rays = unsigned(child_rays[c]);
            if (same_axes && __builtin_popcount(leaf_rays) >= %(leaf_rays)d) {
                // Many rays: triangle by triangle, the rays at once.
                const ip traced = lanes_of(leaf_rays);
                for (int b = first_block; b < last; ++b) {
                    const float* block = blocks + b * BLOCK_FLOATS;
                    for (int j = 0; j < B; ++j) {
                        fp tri_t, tri_u, tri_v;
                        const ip hit = triangle_rays(block, j, best, true, tri_t, tri_u, tri_v);
                        const int slot = b * B + j;
                        const ip take = hit & traced
                                        & ((tri_t < best) | (found & (slot < hit_slot)));
                        if (!__builtin_reduce_or(take))
                            continue;
                        best = take ? tri_t : best;
                        hit_u = take ? tri_u : hit_u;
                        hit_v = take ? tri_v : hit_v;
                        hit_slot = take ? (ip)slot : hit_slot;
                        found |= take;
                    }
                }
                reach = best + best * %(slack)s;
                continue;
            }
            for (unsigned m = leaf_rays; m; m &= m - 1) {
                const int r = __builtin_ctz(m);
                for (int b = first_block; b < last; ++b) {
                    fb tri_t, tri_u, tri_v;
                    unsigned hits = watertight_ray(blocks + b * BLOCK_FLOATS, best[r], true,
                                                   kx[r], ky[r], kz[r], okx[r], oky[r],
                                                   okz[r], sx[r], sy[r], sz[r], tri_t, tri_u,
                                                   tri_v);
                    if (!hits)
                        continue;
                    int lane = __builtin_ctz(hits);
                    for (hits &= hits - 1; hits; hits &= hits - 1) {
                        const int other = __builtin_ctz(hits);
                        if (tri_t[other] < tri_t[lane])
                            lane = other;
                    }
                    const int slot = b * B + lane;
                    if (tri_t[lane] < best[r] || (found[r] && slot < hit_slot[r])) {
                        best[r] = tri_t[lane];
                        reach[r] = best[r] + best[r] * %(slack)s;
                        found[r] = -1;
                        hit_slot[r] = slot;
                        hit_u[r] = tri_u[lane];
                        hit_v[r] = tri_v[lane];
                    }
                }
            }
        }
        if (top + inner_count > STACK) {
            overflow = 1;  // cannot happen for a tree of at most MAX_DEPTH levels
            break;
        }
        // A child's rays that enter its box beyond their reach now are dropped.
        auto still = [&](unsigned m, float e) -> unsigned { return m & ray_bits(e <= reach); };
        for (int k = inner_count - 1; k > 0; --k) {
            const int c = inner_lane[k];
            stack_node[top] = inner[k];
            stack_rays[top] = unsigned(child_rays[c]);
            stack_t[top] = inner_t[k];
            ++top;
        }
        if (inner_count > 0) {
            const int c = inner_lane[0];
            rays = still(unsigned(child_rays[c]), inner_t[0]);
            if (rays) {
                node = inner[0];
                continue;
            }
        }
        bool next = false;
        while (top > 0) {
            --top;
            rays = still(stack_rays[top], stack_t[top]);
            if (rays) {
                node = stack_node[top];
                next = true;
                break;
            }
        }
        if (!next)
            break;
    }
    const unsigned found_bits = ray_bits(found) & active;
    for (unsigned m = active; m; m &= m - 1) {
        const int r = __builtin_ctz(m);
        const int i = first + r;
        t_out.data[i] = best[r];
        found_out.data[i] = (found_bits >> r) & 1;
        if ((found_bits >> r) & 1) {
            const int slot = hit_slot[r];
            u_out.data[i] = hit_u[r];
            v_out.data[i] = hit_v[r];
            row_out.data[i] = rows.data[slot];
            if (normal_out.shape[0] == 0)
                continue;
            const float* c = blocks + (slot / B) * BLOCK_FLOATS + slot %% B;
            const vec3 p(c[0], c[B], c[2 * B]);
            normal_out.data[i] = normalize(cross(vec3(c[3 * B], c[4 * B], c[5 * B]) - p,
                                                 vec3(c[6 * B], c[7 * B], c[8 * B]) - p));
        }
    }
    return int(found_bits);
""") % (_PACKET_SIZES | {"node": _PACKET_NODE % {
    "limit": "reach", "coherent_when": f"same_signs && __builtin_popcount(rays) >= {ALL_RAYS}",
    "coherent": _ALL_LANES}})


# The any-hit query for a packet of up to PACKET rays (the shadow rays of neighbouring pixels
# towards one light): the tree is walked once for the packet, each node's boxes loaded once and
# tested for each ray as `wide_any` tests them (the same floats, each ray up to its t_max; for
# rays going one way, only the children the packet's bounds may hit: _CANDIDATES), a child
# taking the mask of the rays that hit it, the inner children visited in slot order as
# `wide_any` visits them (near first by the rays' nearest entry traced 9% fewer of bench/'s
# shadow rays a second, far first 1% fewer). A leaf is tested ray by ray with the block test or, reached by
# LEAF_RAYS rays or more of the same shear axes, triangle by triangle for all of them at once
# (`woop` over rays): every (ray, triangle) answer is `wide_any`'s. A ray found occluded leaves
# the packet at once (a stack entry's rays are those it was pushed with, less the ones found
# occluded since); the walk ends when none is left. Whether a ray is occluded does not depend
# on the order of the walk (any triangle hit in [0, t_max) answers yes, and each ray enters
# every box its single-ray query enters), so each ray's answer is `wide_any`'s. Led by a hint
# as `wide_any_hinted`: the hint's subtree first for all the rays, then the whole tree for those
# it did not find occluded, the hint then the parent of the node where the whole tree's walk
# found its last occluder (0 if it found none).
_ANY_PACKET = _SHARED % _SIZES + (_PACKET_RAYS + _PACKET_BOUNDS + r"""
    unsigned occluded = 0;
    bool full = false;  // the stack ran out
    int stack_node[STACK];
    unsigned stack_rays[STACK];
    // The walk from node `start` for the rays `rays`, but for the subtree of node `walked`:
    // adds those it finds occluded to `occluded`; returns the node where it found the last of
    // them (the parent of its leaf), or -1 for none.
    auto occluders_from = [&](int start, unsigned rays, int walked) -> int {
        int found_at = -1;
        int top = 0;
        int node = start;
        while (true) {
            const float* box = all + node * SLOTS;
            const int* link = (const int*)(box + 6 * W);
%(node)s
            int inner[W], inner_lane[W];
            int inner_count = 0;
            unsigned leaf_lanes = 0;
            for (unsigned l = bits(child_rays != 0); l; l &= l - 1) {
                const int c = __builtin_ctz(l);
                const int child = link[c];
                if (child >= 0) {
                    if (child == walked)
                        continue;
                    prefetch(child);
                    inner[inner_count] = child;
                    inner_lane[inner_count++] = c;
                    continue;
                }
                leaf_lanes |= 1u << c;
                prefetch_leaf(link, c);
            }
            for (unsigned l = leaf_lanes; l; l &= l - 1) {
                const int c = __builtin_ctz(l);
                const int first_block = -link[c] - 1;
                const int last = first_block + link[W + c];
                const unsigned leaf_rays = unsigned(child_rays[c]) & ~occluded;
                if (!leaf_rays)
                    continue;
                unsigned blocked = 0;
                if (same_axes && __builtin_popcount(leaf_rays) >= %(leaf_rays)d) {
                    // Many rays: triangle by triangle, the rays not yet occluded at once.
                    ip open = lanes_of(leaf_rays);
                    for (int b = first_block; b < last && __builtin_reduce_or(open); ++b) {
                        const float* block = blocks + b * BLOCK_FLOATS;
                        for (int j = 0; j < B; ++j) {
                            fp tri_t, tri_u, tri_v;
                            const ip hit = triangle_rays(block, j, best, false, tri_t, tri_u,
                                                         tri_v) & open;
                            if (__builtin_reduce_or(hit))
                                open &= ~hit;
                        }
                    }
                    blocked = leaf_rays & ~ray_bits(open);
                } else {
                    for (unsigned m = leaf_rays; m; m &= m - 1) {
                        const int r = __builtin_ctz(m);
                        for (int b = first_block; b < last; ++b) {
                            fb tri_t, tri_u, tri_v;
                            if (watertight_ray(blocks + b * BLOCK_FLOATS, best[r], false, kx[r],
                                               ky[r], kz[r], okx[r], oky[r], okz[r], sx[r],
                                               sy[r], sz[r], tri_t, tri_u, tri_v)) {
                                blocked |= 1u << r;
                                break;
                            }
                        }
                    }
                }
                if (blocked) {
                    occluded |= blocked;
                    found_at = node;
                }
            }
            if (!(active & ~occluded))
                return found_at;  // every ray occluded
            if (top + inner_count > STACK) {
                full = true;  // cannot happen for a tree of at most MAX_DEPTH levels
                return found_at;
            }
            for (int k = inner_count - 1; k > 0; --k) {
                stack_node[top] = inner[k];
                stack_rays[top++] = unsigned(child_rays[inner_lane[k]]);
            }
            if (inner_count > 0) {
                rays = unsigned(child_rays[inner_lane[0]]) & ~occluded;
                if (rays) {
                    node = inner[0];
                    continue;
                }
            }
            bool next = false;
            while (top > 0) {
                --top;
                rays = stack_rays[top] & ~occluded;
                if (rays) {
                    node = stack_node[top];
                    next = true;
                    break;
                }
            }
            if (!next)
                return found_at;
        }
    };
    int* hint = hints.data + (key & (hints.shape[0] - 1));
    const int start = __atomic_load_n(hint, __ATOMIC_RELAXED);
    // The hint's subtree for every ray, then the rest of the tree for those left: the rays
    // that walk it have walked the hint's subtree whole (and found nothing there).
    if (start > 0)
        occluders_from(start, active, -1);
    const unsigned rest = active & ~occluded;
    if (rest && !full) {
        const int walked = start > 0 ? start : -1;
        const int at = walked == root ? -1 : occluders_from(root, rest, walked);
        const int next = at > 0 ? parents.data[at] : 0;
        if (next != start && !full)
            __atomic_store_n(hint, next, __ATOMIC_RELAXED);
    }
    if (full)
        overflow = 1;
    return int(occluded);
""") % (_PACKET_SIZES | {"node": _PACKET_NODE % {
    "limit": "best", "coherent_when": "same_signs", "coherent": _CANDIDATES}})


@wp.func_native(_CLOSEST)
def wide_closest(nodes: wp.array(dtype=wp.float32), triangles: wp.array(dtype=wp.float32),
                 rows: wp.array(dtype=wp.int32), root: int, origin: wp.vec3,
                 direction: wp.vec3, t_max: float, t: wp.ref[float],
                 u: wp.ref[float], v: wp.ref[float], normal: wp.ref[wp.vec3],
                 row: wp.ref[int], overflow: wp.ref[int]) -> int:
    """Closest triangle along the ray in [0, t_max) in the tree from node `root`: 1 and its
    t, barycentrics (as `wp.mesh_query_ray`'s), unit geometric normal and row (`rows` of its
    slot); or 0. `overflow` is set when the stack ran out (the answer is then incomplete)."""
    ...


@wp.func_native(_ANY)
def wide_any(nodes: wp.array(dtype=wp.float32), triangles: wp.array(dtype=wp.float32),
             root: int, origin: wp.vec3, direction: wp.vec3, t_max: float,
             overflow: wp.ref[int]) -> int:
    """1 if a triangle lies along the ray in [0, t_max), else 0 (`overflow` as above)."""
    ...


@wp.func_native(_ANY_HINTED)
def wide_any_hinted(nodes: wp.array(dtype=wp.float32), triangles: wp.array(dtype=wp.float32),
                    root: int, parents: wp.array(dtype=wp.int32),
                    hints: wp.array(dtype=wp.int32), key: int, origin: wp.vec3,
                    direction: wp.vec3, t_max: float, overflow: wp.ref[int]) -> int:
    """`wide_any`, led by `hints[key]` (the length of `hints` a power of 2; `key` wraps):
    the parent of the node where the last occluded ray of that key found its occluder
    (`parents`, `WideBvh.parents`), 0 for none."""
    ...


@wp.func_native(_CLOSEST_PACKET)
def wide_closest_packet(nodes: wp.array(dtype=wp.float32), triangles: wp.array(dtype=wp.float32),
                        rows: wp.array(dtype=wp.int32), root: int,
                        origins: wp.array(dtype=wp.vec3), directions: wp.array(dtype=wp.vec3),
                        first: int, lanes: int, t_max: wp.array(dtype=float),
                        found_out: wp.array(dtype=wp.int32), t_out: wp.array(dtype=float),
                        u_out: wp.array(dtype=float), v_out: wp.array(dtype=float),
                        normal_out: wp.array(dtype=wp.vec3), row_out: wp.array(dtype=wp.int32),
                        overflow: wp.ref[int]) -> int:
    """`wide_closest` for the rays `first + k` of `origins`, `directions` and `t_max` whose
    bit k (k < PACKET) is set in `lanes`, traced together (coherent rays gain): each one's
    found (1 or 0) and t (its t_max if none) at index `first + k` of the outputs, its u, v,
    unit normal (not if `normal_out` is empty) and row there where found, bit for bit
    `wide_closest`'s; the lanes not set are neither read nor written. Returns the found rays
    as bits; `overflow` as `wide_closest`'s (then every lane's answer is incomplete)."""
    ...


@wp.func_native(_ANY_PACKET)
def wide_any_packet(nodes: wp.array(dtype=wp.float32), triangles: wp.array(dtype=wp.float32),
                    root: int, parents: wp.array(dtype=wp.int32),
                    hints: wp.array(dtype=wp.int32), key: int,
                    origins: wp.array(dtype=wp.vec3), directions: wp.array(dtype=wp.vec3),
                    first: int, lanes: int, t_max: wp.array(dtype=float),
                    overflow: wp.ref[int]) -> int:
    """`wide_any_hinted` for the rays `first + k` of `origins`, `directions` and `t_max` whose
    bit k (k < PACKET) is set in `lanes`, traced together (coherent rays gain: the shadow rays
    of neighbouring pixels towards one light), led by `hints[key]`: the occluded rays as
    bits, each ray's bit `wide_any`'s answer; the lanes not set are neither read nor written.
    The hint then names the parent of the node where the walk of the whole tree (for the rays
    the hint's subtree did not find occluded) found its last occluder, 0 where it found none,
    and is left as it was where the hint's subtree found every ray occluded. `overflow` is set
    when the stack ran out (then the answers are incomplete)."""
    ...


@wp.struct
class WideHit:
    found: int
    t: float
    u: float
    v: float
    normal: wp.vec3  # unit geometric normal
    row: int         # `rows` of the hit's slot
    overflow: int    # 1: the stack ran out, the rest is incomplete


@wp.func
def wide_hit(nodes: wp.array(dtype=wp.float32), triangles: wp.array(dtype=wp.float32),
             rows: wp.array(dtype=wp.int32), root: int, origin: wp.vec3, direction: wp.vec3,
             t_max: float) -> WideHit:
    """`wide_closest` as one value."""
    t = float(0.0)
    u = float(0.0)
    v = float(0.0)
    normal = wp.vec3()
    row = int(-1)
    overflow = int(0)
    h = WideHit()
    h.found = wide_closest(nodes, triangles, rows, root, origin, direction, t_max, t, u, v,
                           normal, row, overflow)
    h.t = t
    h.u = u
    h.v = v
    h.normal = normal
    h.row = row
    h.overflow = overflow
    return h


def capacity(triangles: int) -> int:
    """Nodes enough for a tree over `triangles`: every node has at least 2 children, the
    nodes but the root are children, and there are at most `triangles` leaves, so
    2·nodes <= nodes − 1 + leaves. (Mostly full nodes make it about a third of that.)"""
    return max(triangles, 1)


class WideBvh:
    """Wide nodes for the parts of one triangle set (one `wp.Mesh` each, built at once), in
    one array: node 0 is a top node over the parts' roots when there are several, so that a
    ray walks one tree, nearest part first. Links and leaf slots are absolute; `rows` maps a
    slot to the caller's triangle row."""

    def __init__(self, meshes: list[wp.Mesh], part_rows: list[np.ndarray]):
        self.meshes = meshes
        triangles = [len(r) for r in part_rows]
        sizes = [capacity(n) for n in triangles]
        self.base = (1 + np.cumsum([0] + sizes[:-1])).astype(np.int32)
        # A leaf of n triangles takes ceil(n / BLOCK) <= n blocks.
        self.block_base = np.cumsum([0] + triangles[:-1]).astype(np.int32)
        self.root = 0 if len(meshes) > 1 else 1
        if len(meshes) > WIDTH:
            raise ValueError(f"at most {WIDTH} parts, not {len(meshes)}")
        self.root_width = WIDTH // max(len(meshes), 1)
        # Sized for the worst case; pages never written are never resident.
        self.nodes = wp.empty((1 + int(sum(sizes))) * NODE_SLOTS, dtype=wp.float32,
                              device=DEVICE)
        self.triangles = wp.empty(max(int(sum(triangles)), 1) * BLOCK_FLOATS, dtype=wp.float32,
                                  device=DEVICE)
        self.rows = wp.empty(max(int(sum(triangles)), 1) * BLOCK, dtype=wp.int32, device=DEVICE)
        self._part_rows = [wp.array(np.ascontiguousarray(r, np.int32), dtype=wp.int32,
                                    device=DEVICE) for r in part_rows]
        self._scratch = wp.empty(int(sum(sizes)) + 1, dtype=wp.int32, device=DEVICE)
        self._info = [wp.zeros(4, dtype=wp.int32, device=DEVICE) for _ in meshes]
        self._triangles = triangles
        # Per key of `wide_any_hinted`, a node of this tree (0: none); each node's parent.
        self.hints = wp.zeros(HINTS, dtype=wp.int32, device=DEVICE)
        self.parents = wp.zeros(len(self.nodes) // NODE_SLOTS, dtype=wp.int32, device=DEVICE)
        self.node_count = [0] * len(meshes)
        self.depth = [0] * len(meshes)
        self.block_count = [0] * len(meshes)

    def collapse(self, part: int) -> None:
        """(Re)build part `part`'s nodes from its mesh's BVH (after a build or a refit); then
        `join` the parts."""
        binary = 2 * max(self._triangles[part], 1)  # a binary tree over n leaves: 2n − 1 nodes
        wp.launch(_collapse_kernel, 1, inputs=[
            self.meshes[part].id, self.nodes, self._scratch, self.parents, int(self.base[part]),
            self.root_width,
            self.triangles, self.rows, self._part_rows[part], int(self.block_base[part]),
            wp.empty(binary, dtype=wp.int32, device=DEVICE),
            wp.empty(binary * WIDTH, dtype=wp.float32, device=DEVICE),
            wp.empty(binary * WIDTH, dtype=wp.int8, device=DEVICE), binary,
            self._info[part]], device=DEVICE)
        self.hints.zero_()  # the nodes they name are rewritten
        info = [int(x) for x in self._info[part].numpy()]
        if info[3]:
            raise RuntimeError(f"part {part}'s BVH has more than {binary} nodes")
        self.node_count[part], self.depth[part], self.block_count[part] = info[:3]

    def join(self) -> None:
        """Node 0 over the parts: it takes over their roots' children (each root was opened
        to `root_width` children only), so the top level is one full node of tight boxes, not
        a node over the parts' bounds (a half that holds a large ground overlaps the other)."""
        if len(self.meshes) < 2:
            return
        nodes = self.nodes.numpy()
        top = nodes[:NODE_SLOTS]
        boxes = top[:6 * WIDTH].reshape(6, WIDTH)
        links = top[6 * WIDTH:].view(np.int32).reshape(2, WIDTH)
        boxes[0::2], boxes[1::2] = np.inf, -np.inf  # empty slots
        links[0], links[1] = -1, 0
        width = self.root_width
        for k, base in enumerate(self.base):
            root = nodes[base * NODE_SLOTS:(base + 1) * NODE_SLOTS]
            lanes = slice(k * width, (k + 1) * width)
            boxes[:, lanes] = root[:6 * WIDTH].reshape(6, WIDTH)[:, :width]
            links[:, lanes] = root[6 * WIDTH:].view(np.int32).reshape(2, WIDTH)[:, :width]

    @property
    def usable(self) -> bool:
        """Whether the tree fits the traversal's stack."""
        return all(d + 1 <= MAX_DEPTH for d in self.depth)
