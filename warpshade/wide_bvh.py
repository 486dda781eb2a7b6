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
`wp.mesh_query_ray`; only which of two triangles at exactly the same t is reported may differ.
Closest-hit queries visit children near to far; any-hit queries in slot order (sorting costs
more than it saves there); the renderer's shadow rays first walk the subtree where the last
shadow ray of the same light was blocked (`wide_any_hinted`). `wp.Mesh` stays the reference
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


# The traversal, shared by the closest-hit and any-hit queries (each visits the children its
# own way: CLOSEST_VISIT, ANY_VISIT): the ray's set-up, the block test and a node's box test.
_TRAVERSE = """
    using namespace wp;
    const int W = %(width)d, SLOTS = %(slots)d, BLOCK_FLOATS = %(block_floats)d;
    typedef float fw __attribute__((ext_vector_type(%(width)d)));
    typedef int iw __attribute__((ext_vector_type(%(width)d)));
    const float* all = nodes.data;
    const float* blocks = triangles.data;
    const vec3 d = mesh_query_ray_safe_dir(direction);
    const float rx = 1.0f / d[0], ry = 1.0f / d[1], rz = 1.0f / d[2];
    const int near_x = rx >= 0.0f ? 0 : W, near_y = ry >= 0.0f ? 2 * W : 3 * W;
    const int near_z = rz >= 0.0f ? 4 * W : 5 * W;
    const int far_x = near_x ^ W, far_y = near_y ^ W, far_z = near_z ^ W;
    const fw ox = origin[0], oy = origin[1], oz = origin[2];
    const fw irx = rx, iry = ry, irz = rz;
    const fw zero = 0.0f;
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
    // A block's BLOCK triangles at once, lane by lane the same operations (so the same
    // floats): the lanes that hit in [0, best) as bits, with their t and barycentrics.
    typedef float fb __attribute__((ext_vector_type(%(block)d)));
    typedef int ib __attribute__((ext_vector_type(%(block)d)));
    typedef bool bb __attribute__((ext_vector_type(%(block)d)));
    const int B = %(block)d;
    const fb okx = origin[kx], oky = origin[ky], okz = origin[kz];
    const fb skx = Sx, sky = Sy, skz = Sz;
    auto lane_row = [](const float* block, int r) -> fb {
        fb x;
        __builtin_memcpy(&x, block + r * B, sizeof(fb));
        return x;
    };
    auto diff_products = [](fb a, fb b, fb c, fb d) -> fb {  // wp::diff_product per lane
        const fb cd = c * d;
        const fb diff = __builtin_elementwise_fma(a, b, -cd);
        const fb error = __builtin_elementwise_fma(-c, d, cd);
        return diff + error;
    };
    auto watertight = [&](const float* block, float best, fb& t, fb& u, fb& v) -> unsigned {
        const fb az = lane_row(block, kz) - okz, bz = lane_row(block, 3 + kz) - okz;
        const fb cz = lane_row(block, 6 + kz) - okz;
        const fb Ax = (lane_row(block, kx) - okx) - skx * az;
        const fb Ay = (lane_row(block, ky) - oky) - sky * az;
        const fb Bx = (lane_row(block, 3 + kx) - okx) - skx * bz;
        const fb By = (lane_row(block, 3 + ky) - oky) - sky * bz;
        const fb Cx = (lane_row(block, 6 + kx) - okx) - skx * cz;
        const fb Cy = (lane_row(block, 6 + ky) - oky) - sky * cz;
        fb U = diff_products(Cx, By, Cy, Bx);
        fb V = diff_products(Ax, Cy, Ay, Cx);
        fb W = diff_products(Bx, Ay, By, Ax);
        const ib zero = (U == 0.0f) | (V == 0.0f) | (W == 0.0f);
        if (__builtin_reduce_or(zero)) {  // on an edge or vertex: again in double precision
            for (int lane = 0; lane < B; ++lane) {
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
        const ib outside = ((U < 0.0f) | (V < 0.0f) | (W < 0.0f))
                           & ((U > 0.0f) | (V > 0.0f) | (W > 0.0f));
        const fb det = U + V + W;
        const fb T = U * (skz * az) + V * (skz * bz) + W * (skz * cz);
        // xorf(T, sign_mask(det)) < 0: T and det of opposite signs, the hit behind the ray.
        const ib signed_t = __builtin_bit_cast(ib, T)
                            ^ (__builtin_bit_cast(ib, det) & (ib)(int)0x80000000);
        const ib behind = __builtin_bit_cast(fb, signed_t) < 0.0f;
        const fb rcp_det = 1.0f / det;
        t = T * rcp_det;
        u = U * rcp_det;
        v = V * rcp_det;
        const ib hit = ~outside & (det != 0.0f) & ~behind & (t < best) & (t >= 0.0f);
        return __builtin_bit_cast(unsigned char, __builtin_convertvector(hit, bb))
               & ((1u << B) - 1);
    };
"""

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
        // The slabs, the ray's [0, best) range folded in: enter == best is let through (a
        // box visited for nothing, never a box missed).
        const fw enter = larger(larger((lx - ox) * irx, (ly - oy) * iry),
                                larger((lz - oz) * irz, zero));
        const fw leave = smaller(smaller((fx - ox) * irx, (fy - oy) * iry),
                                 smaller((fz - oz) * irz, (fw)best));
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
        // far (pushed far first); a stack entry whose box starts beyond the closest hit so far
        // is dropped.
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
                unsigned hits = watertight(blocks + b * BLOCK_FLOATS, best, tri_t, tri_u, tri_v);
                if (!hits)
                    continue;
                int lane = __builtin_ctz(hits);  // the nearest, the first of equals
                for (hits &= hits - 1; hits; hits &= hits - 1) {
                    const int other = __builtin_ctz(hits);
                    if (tri_t[other] < tri_t[lane])
                        lane = other;
                }
                best = tri_t[lane];
                found = true;
                hit_slot = b * B + lane;
                u = tri_u[lane];
                v = tri_v[lane];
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
            if (inner_t[0] < best) {
                node = inner[0];
                continue;
            }
        }
        bool next = false;
        while (top > 0) {
            --top;
            if (stack_t[top] < best) {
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
                if (watertight(blocks + b * BLOCK_FLOATS, best, tri_t, tri_u, tri_v))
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
    "declare": "bool found = false;\n    int hit_slot = 0;",
    "visit": CLOSEST_VISIT % {"stack": STACK_SIZE},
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
    "declare": "", "visit": ANY_VISIT % {"stack": STACK_SIZE, "found": "1"},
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
    "declare": "", "visit": ANY_VISIT % {"stack": STACK_SIZE, "found": "node"},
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
