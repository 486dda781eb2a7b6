"""A 4-wide BVH over a `wp.Mesh`'s triangles, traversed with SIMD box tests.

`wp.Mesh`'s BVH is binary: a ray visits one node per level and tests two boxes there, one
after the other. Collapsing it into 4-wide nodes (each node keeps up to four of the binary
tree's descendants, the largest first, as in Embree's BVH4) halves the levels a ray walks
down, and the four child boxes of a node are tested at once in 4-lane vector registers
(clang vector extensions; Warp compiles CPU kernels with `-march=native`).

The leaves are `wp.Mesh`'s own: the same primitive ranges, tested with the same watertight
ray-triangle test (`wp::intersect_ray_tri_woop`), so a hit's t, barycentrics and normal are
bit for bit those of `wp.mesh_query_ray`; only which of two triangles at exactly the same t
is reported may differ. `wp.Mesh` stays the reference the tests compare against, and the
fallback for a tree too deep for the traversal's stack (`WideBvh.usable`), which never
happens for the builders' depth-limited trees.

Each node is 32 slots of 4 bytes (two cache lines): the children's boxes as
lower x, upper x, lower y, upper y, lower z, upper z (4 floats each), then 4 child links and
4 leaf sizes as int32. A link >= 0 is an inner node's index; a leaf links to -(first + 1),
`first` being its first slot in the BVH's primitive order; an empty slot has an empty box.
"""
from __future__ import annotations

import numpy as np
import warp as wp

from .runtime import DEVICE

NODE_SLOTS = 32
STACK_SIZE = 128  # entries; a node pushes at most 3, so trees up to 42 wide levels fit
MAX_DEPTH = STACK_SIZE // 3

_COLLAPSE = """
    using namespace wp;
    Mesh m = mesh_get(mesh);
    const BVH& bvh = m.bvh;
    float* out = nodes.data + base * 32;
    int* source = scratch.data + base;
    const float inf = __builtin_inff();
    int count = 1;
    int depth = 1;
    int level_end = 1;
    source[0] = *bvh.root;
    for (int k = 0; k < count; ++k) {
        if (k == level_end) {
            depth += 1;
            level_end = count;
        }
        int child[4];
        int n = 1;
        child[0] = source[k];
        while (n < 4) {  // open the largest inner child until there are four
            int widest = -1;
            float widest_area = -1.0f;
            for (int c = 0; c < n; ++c) {
                const BVHPackedNodeHalf lo = bvh.node_lowers[child[c]];
                if (lo.b)
                    continue;
                const BVHPackedNodeHalf hi = bvh.node_uppers[child[c]];
                const float dx = hi.x - lo.x, dy = hi.y - lo.y, dz = hi.z - lo.z;
                const float area = dx * dy + dy * dz + dz * dx;
                if (area > widest_area) {
                    widest_area = area;
                    widest = c;
                }
            }
            if (widest < 0)
                break;
            const int opened = child[widest];
            child[widest] = bvh.node_lowers[opened].i;
            child[n++] = bvh.node_uppers[opened].i;
        }
        float* node = out + k * 32;
        int* link = (int*)(node + 24);
        for (int c = 0; c < 4; ++c) {
            if (c < n) {
                const BVHPackedNodeHalf lo = bvh.node_lowers[child[c]];
                const BVHPackedNodeHalf hi = bvh.node_uppers[child[c]];
                node[c] = lo.x; node[4 + c] = hi.x;
                node[8 + c] = lo.y; node[12 + c] = hi.y;
                node[16 + c] = lo.z; node[20 + c] = hi.z;
                if (lo.b) {
                    link[c] = -int(lo.i) - 1;
                    link[4 + c] = int(hi.i) - int(lo.i);
                } else {
                    link[c] = count;
                    link[4 + c] = 0;
                    source[count++] = child[c];
                }
            } else {
                node[c] = inf; node[4 + c] = -inf;
                node[8 + c] = inf; node[12 + c] = -inf;
                node[16 + c] = inf; node[20 + c] = -inf;
                link[c] = -1;
                link[4 + c] = 0;
            }
        }
    }
    info[0] = count;
    info[1] = depth;
"""


@wp.func_native(_COLLAPSE)
def _collapse(mesh: wp.uint64, nodes: wp.array(dtype=wp.float32), scratch: wp.array(dtype=wp.int32),
              base: int, info: wp.array(dtype=wp.int32)): ...


@wp.kernel
def _collapse_kernel(mesh: wp.uint64, nodes: wp.array(dtype=wp.float32),
                     scratch: wp.array(dtype=wp.int32), base: int, info: wp.array(dtype=wp.int32)):
    _collapse(mesh, nodes, scratch, base, info)


# The traversal, shared by the closest-hit and any-hit queries. Children are visited near to
# far: the leaves among a node's hit children are tested at once, the inner ones pushed far
# first. A stack entry keeps its entry distance and is dropped when a closer hit was found.
_TRAVERSE = """
    using namespace wp;
    typedef float f4 __attribute__((ext_vector_type(4)));
    typedef int i4 __attribute__((ext_vector_type(4)));
    Mesh m = mesh_get(mesh);
    const float* all = nodes.data + base * 32;
    const vec3 d = mesh_query_ray_safe_dir(direction);
    const float rx = 1.0f / d[0], ry = 1.0f / d[1], rz = 1.0f / d[2];
    const int near_x = rx >= 0.0f ? 0 : 4, near_y = ry >= 0.0f ? 8 : 12;
    const int near_z = rz >= 0.0f ? 16 : 20;
    const int far_x = near_x ^ 4, far_y = near_y ^ 4, far_z = near_z ^ 4;
    const f4 ox = origin[0], oy = origin[1], oz = origin[2];
    const f4 irx = rx, iry = ry, irz = rz;
    const f4 zero = 0.0f;
    float best = t_max;
    int stack_node[%(stack)d];
    float stack_t[%(stack)d];
    int top = 0;
    int node = 0;
    %(declare)s
    while (true) {
        const float* box = all + node * 32;
        const int* link = (const int*)(box + 24);
        f4 lx, fx, ly, fy, lz, fz;
        __builtin_memcpy(&lx, box + near_x, 16);
        __builtin_memcpy(&fx, box + far_x, 16);
        __builtin_memcpy(&ly, box + near_y, 16);
        __builtin_memcpy(&fy, box + far_y, 16);
        __builtin_memcpy(&lz, box + near_z, 16);
        __builtin_memcpy(&fz, box + far_z, 16);
        const f4 enter = __builtin_elementwise_max(
            __builtin_elementwise_max((lx - ox) * irx, (ly - oy) * iry), (lz - oz) * irz);
        const f4 leave = __builtin_elementwise_min(
            __builtin_elementwise_min((fx - ox) * irx, (fy - oy) * iry), (fz - oz) * irz);
        const i4 hit = (__builtin_elementwise_max(enter, zero) <= leave) & (enter < best);
        int inner[4];
        float inner_t[4];
        int inner_count = 0;
        for (int c = 0; c < 4; ++c) {
            if (!hit[c])
                continue;
            const int child = link[c];
            if (child >= 0) {
                int at = inner_count++;  // insertion by entry distance, nearest first
                while (at > 0 && inner_t[at - 1] > enter[c]) {
                    inner[at] = inner[at - 1];
                    inner_t[at] = inner_t[at - 1];
                    --at;
                }
                inner[at] = child;
                inner_t[at] = enter[c];
                continue;
            }
            const int first = -child - 1;
            const int last = first + link[4 + c];
            for (int slot = first; slot < last; ++slot) {
                const int face = m.bvh.primitive_indices[slot];
                const vec3 p = m.points[m.indices[face * 3 + 0]];
                const vec3 q = m.points[m.indices[face * 3 + 1]];
                const vec3 r = m.points[m.indices[face * 3 + 2]];
                float tri_t, tri_u, tri_v, tri_sign;
                vec3 n;
                if (intersect_ray_tri_woop(origin, direction, p, q, r, tri_t, tri_u, tri_v,
                                           tri_sign, &n)
                    && tri_t < best && tri_t >= 0.0f) {
                    %(on_hit)s
                }
            }
        }
        if (inner_count > 0 && top + inner_count <= %(stack)d) {
            for (int c = inner_count - 1; c > 0; --c) {
                stack_node[top] = inner[c];
                stack_t[top] = inner_t[c];
                ++top;
            }
            if (inner_t[0] < best) {
                node = inner[0];
                continue;
            }
        } else if (inner_count > 0) {
            overflow = 1;  // cannot happen for a tree of at most MAX_DEPTH levels
            break;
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
            break;
    }
    %(finish)s
"""

_CLOSEST = _TRAVERSE % {
    "stack": STACK_SIZE,
    "declare": "bool found = false;",
    "on_hit": """best = tri_t;
                    found = true;
                    face_out = face;
                    u = tri_u;
                    v = tri_v;
                    normal = n;""",
    "finish": """t = best;
    if (found)
        normal = normalize(normal);
    return found ? 1 : 0;""",
}

_ANY = _TRAVERSE % {
    "stack": STACK_SIZE,
    "declare": "",
    "on_hit": "return 1;",
    "finish": "return 0;",
}


@wp.func_native(_CLOSEST)
def wide_closest(mesh: wp.uint64, nodes: wp.array(dtype=wp.float32), base: int,
                 origin: wp.vec3, direction: wp.vec3, t_max: float, t: wp.ref[float],
                 u: wp.ref[float], v: wp.ref[float], normal: wp.ref[wp.vec3],
                 face_out: wp.ref[int], overflow: wp.ref[int]) -> int:
    """Closest triangle along the ray in [0, t_max): 1 and its t, barycentrics (as
    `wp.mesh_query_ray`'s), unit geometric normal and face; or 0. `overflow` is set when the
    stack ran out (the answer is then incomplete)."""
    ...


@wp.func_native(_ANY)
def wide_any(mesh: wp.uint64, nodes: wp.array(dtype=wp.float32), base: int, origin: wp.vec3,
             direction: wp.vec3, t_max: float, overflow: wp.ref[int]) -> int:
    """1 if a triangle lies along the ray in [0, t_max), else 0 (`overflow` as above)."""
    ...


def capacity(triangles: int) -> int:
    """Nodes enough for a tree over `triangles`: every node has at least 2 children, the
    nodes but the root are children, and there are at most `triangles` leaves, so
    2·nodes <= nodes − 1 + leaves. (Mostly full nodes make it about a third of that.)"""
    return max(triangles, 1)


class WideBvh:
    """4-wide nodes for one or more `wp.Mesh`es, each in its own region of one array."""

    def __init__(self, meshes: list[wp.Mesh], triangles: list[int]):
        self.meshes = meshes
        sizes = [capacity(n) for n in triangles]
        self.base = np.cumsum([0] + sizes[:-1]).astype(np.int32)
        # Sized for the worst case; pages never written are never resident.
        self.nodes = wp.empty(int(sum(sizes)) * NODE_SLOTS, dtype=wp.float32, device=DEVICE)
        self._scratch = wp.empty(int(sum(sizes)), dtype=wp.int32, device=DEVICE)
        self._info = [wp.zeros(2, dtype=wp.int32, device=DEVICE) for _ in meshes]
        self.node_count = [0] * len(meshes)
        self.depth = [0] * len(meshes)

    def collapse(self, part: int) -> None:
        """(Re)build part `part`'s nodes from its mesh's BVH (after a build or a refit)."""
        wp.launch(_collapse_kernel, 1, inputs=[self.meshes[part].id, self.nodes, self._scratch,
                                               int(self.base[part]), self._info[part]],
                  device=DEVICE)
        self.node_count[part], self.depth[part] = (int(x) for x in self._info[part].numpy())

    @property
    def usable(self) -> bool:
        """Whether every part's tree fits the traversal's stack."""
        return all(d <= MAX_DEPTH for d in self.depth)
