"""Acceleration structures and ray queries, intersection only: the world triangles' BVH (one
`wp.Mesh`, or several parts built at once, traced through their 8-wide collapse), a `wp.Bvh`
over the world bounds of the analytic shapes, and a `wp.Bvh` over two-level instances of
prototype meshes.

Two queries, two names (pbrt's Intersect / IntersectP): `closest_hit` for camera rays, which
returns a `Hit` (t, kind, primitive, barycentrics: what the surface record is made from, see
`surface`), and `occluded` (any hit, stops at the first occluder) for shadow rays. Both are
generated per scene feature set, so a scene without triangles or without shapes never tests
them (nor, without shapes, loads their module).
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import os

import numpy as np
import warp as wp

from .runtime import DEVICE
from .round_cones import RoundConeData, RoundConeTree, intersect_piece
from .scene import Scene, point_bounds
from .wide_bvh import WideBvh, WideHit, wide_any_hinted, wide_hit

# cuBQL builds the blob of bench/ in 0.20 s against SAH's 0.52 s, and through the 8-wide
# nodes its tree traces within 2% of SAH's (bench/accuracy.py compares the builders).
BVH_CONSTRUCTOR = "cubql"
BVH_LEAF_SIZE = 4  # triangles per leaf at most (cuBQL's own default, 0, means 1)
# From this many world triangles on, they are split into parts (halves, halved again while
# each part keeps PART_MIN_TRIANGLES, up to MAX_PARTS: by centroid, along the longest side)
# whose BVHs are built at once on the machine's cores and joined under one wide top node. The
# split depends on the mesh alone, so the image does not depend on the machine.
SPLIT_MIN_TRIANGLES = 1 << 18
PART_MIN_TRIANGLES = 1 << 18
# At most WIDTH (wide_bvh.py): the top node takes over the parts' roots' children. Two on the
# two-core machines measured: four parts of bench/'s blob (1.3 M and 5 M triangles) built in
# the same CPU time as two and traced 2-3% slower; more parts pay where more cores build them.
MAX_PARTS = 2


@wp.struct
class GeometryData:
    meshes: wp.array(dtype=wp.uint64)         # 1 to MAX_PARTS parts of the world triangles
    mesh_rows: wp.array(dtype=wp.int32)       # per part, its faces' triangle rows, concatenated
    mesh_row_base: wp.array(dtype=wp.int32)   # where each part's rows start
    split_axis: int                           # 2 parts: part 0 holds the lower centroids
    split_value: float
    wide: int                                 # 1: query the 8-wide BVH (wide_bvh.py)
    wide_root: int
    wide_nodes: wp.array(dtype=wp.float32)
    wide_triangles: wp.array(dtype=wp.float32)  # the triangles' corners in leaf order
    wide_rows: wp.array(dtype=wp.int32)       # per leaf slot, its triangle row
    wide_parents: wp.array(dtype=wp.int32)    # per wide node, its parent
    wide_hints: wp.array(dtype=wp.int32)      # the shadow rays' hints (wide_any_hinted)
    shape_bvh: wp.uint64
    shape_kind: wp.array(dtype=wp.int32)
    shape_object_from_world: wp.array(dtype=wp.mat44)
    shape_params: wp.array(dtype=wp.vec4)
    instance_bvh: wp.uint64                          # over the instances' world bounds
    instance_mesh: wp.array(dtype=wp.uint64)         # its prototype's wp.Mesh
    instance_object_from_world: wp.array(dtype=wp.mat44)
    instance_tri_base: wp.array(dtype=wp.int32)      # first attribute row of its prototype
    round_cones: RoundConeData                       # Points and BasisCurves (round_cones.py)


# What a hit is on (Hit.kind).
HIT_TRIANGLE = 0
HIT_SHAPE = 1
HIT_ROUND_CONE = 2


@wp.struct
class Hit:
    found: int
    t: float
    kind: int          # HIT_TRIANGLE or HIT_SHAPE
    primitive: int     # a triangle's attribute row (`Triangles`), a shape's or round cone's index
    instance: int      # the two-level instance of a prototype's triangle, −1 for world geometry
    u: float           # barycentrics (wp.mesh_eval_position's): p = u·p0 + v·p1 + (1−u−v)·p2
    v: float


@wp.func
def no_hit(t_max: float) -> Hit:
    """No surface in (0, t_max)."""
    hit = Hit()
    hit.found = 0
    hit.t = t_max
    hit.instance = -1
    return hit


@wp.func
def triangle_hit(row: int, instance: int, t: float, u: float, v: float) -> Hit:
    hit = Hit()
    hit.found = 1
    hit.t = t
    hit.kind = HIT_TRIANGLE
    hit.primitive = row
    hit.instance = instance
    hit.u = u
    hit.v = v
    return hit


@dataclasses.dataclass(frozen=True)
class TraceFeatures:
    """What the tracer must test; each flag is a compile-time constant of the kernels."""

    triangles: bool
    shapes: bool
    smooth: bool  # some triangles carry interpolated normals
    instances: bool = False  # two-level instanced prototype meshes
    round_cones: bool = False  # Points and BasisCurves

    @property
    def triangles_only(self) -> bool:
        """World triangles and nothing else: `closest_hit` is then the wide BVH's query
        alone (or wp.Mesh's where the tree is too deep), which `wide_closest_packet` answers
        alike."""
        return self.triangles and not (self.shapes or self.instances or self.round_cones)


class Geometry:
    """Owns the Warp arrays and BVHs for a scene's geometry (keep it alive while tracing)."""

    def __init__(self, scene: Scene, bvh_constructor: str = BVH_CONSTRUCTOR):
        self.bvh_constructor = bvh_constructor
        self.data = GeometryData()
        self.meshes: list[wp.Mesh] = []
        self._indices_host = None
        self._points_host = None
        self._round_cones = RoundConeTree()
        self.update(scene)

    def update(self, scene: Scene) -> str:
        """Take the geometry of `scene` (the next frame of the same stage, say). The triangle
        BVH is kept when the triangles are the same, refitted when only points moved, and
        rebuilt when the topology changed. Returns "built", "kept", "refit" or "rebuilt"."""
        tris, shapes, instances = scene.triangles, scene.shapes, scene.instances
        has_instances = instances is not None and instances.count > 0
        features = TraceFeatures(triangles=tris.mesh_count > 0, shapes=shapes.count > 0,
                                 smooth=tris.count > 0 and not tris.flat,
                                 instances=has_instances,
                                 round_cones=scene.round_cones is not None
                                 and scene.round_cones.count > 0)
        data = self.data
        arr = device_array
        flat_indices = tris.indices[:tris.mesh_count]
        same_topology = bool(self.meshes) and np.array_equal(self._indices_host, flat_indices)
        if same_topology and np.array_equal(self._points_host, tris.points):
            action = "kept"
        elif same_topology:
            self._points.assign(tris.points)
            _in_parallel([mesh.refit for mesh in self.meshes])
            self._collapse_wide()
            action = "refit"
        else:
            action = "rebuilt" if self._indices_host is not None else "built"
            self._build_meshes(tris.points, flat_indices)
        self._indices_host, self._points_host = flat_indices, tris.points
        if shapes.count:  # a BVH over a few boxes: rebuilt every time, it costs microseconds
            self._lower = arr(shapes.lower, wp.vec3)
            self._upper = arr(shapes.upper, wp.vec3)
            self.shape_bvh = wp.Bvh(self._lower, self._upper)
            data.shape_bvh = self.shape_bvh.id
        data.shape_kind = arr(shapes.kind, wp.int32)
        data.shape_object_from_world = arr(shapes.object_from_world, wp.mat44)
        data.shape_params = arr(shapes.params, wp.vec4)
        self._update_instances(instances if has_instances else None)
        self._round_cones.update(scene.round_cones)
        data.round_cones = self._round_cones.data
        self.features = features
        return action

    def _build_meshes(self, points: np.ndarray, indices: np.ndarray) -> None:
        """The world triangles' BVHs: one, or parts (`_parts`) built at once on threads."""
        data = self.data
        self.meshes = []
        self._points = wp.array(points, dtype=wp.vec3, device=DEVICE)
        rows = [np.arange(len(indices), dtype=np.int32)]
        data.split_axis, data.split_value = 0, 0.0
        if len(indices) >= SPLIT_MIN_TRIANGLES:
            rows, data.split_axis, data.split_value = _parts(points, indices)
        self._part_indices = [None] * len(rows)  # the meshes point into these arrays

        def build(k: int) -> wp.Mesh:
            # Gathering a part's corners runs here too: NumPy's take releases the GIL (and
            # copies whole rows, over twice as fast as indexing with an array).
            part = indices if len(rows) == 1 else np.take(indices, rows[k], axis=0)
            self._part_indices[k] = device_array(part, wp.int32)
            return wp.Mesh(points=self._points, indices=self._part_indices[k],
                           bvh_constructor=self.bvh_constructor, bvh_leaf_size=BVH_LEAF_SIZE)

        if len(indices):
            self.meshes = _in_parallel([lambda k=k: build(k) for k in range(len(rows))])
        self._wide = WideBvh(self.meshes, rows if self.meshes else [])
        data.wide_root = self._wide.root
        data.wide_nodes = self._wide.nodes
        data.wide_triangles = self._wide.triangles
        data.wide_rows = self._wide.rows
        data.wide_parents = self._wide.parents
        data.wide_hints = self._wide.hints
        self._collapse_wide()
        data.meshes = wp.array(np.array([m.id for m in self.meshes], np.uint64), dtype=wp.uint64,
                               device=DEVICE)
        data.mesh_rows = device_array(np.concatenate(rows), wp.int32)
        data.mesh_row_base = wp.array(np.cumsum([0] + [len(r) for r in rows[:-1]],
                                                dtype=np.int32), dtype=wp.int32, device=DEVICE)

    def _collapse_wide(self) -> None:
        """The 8-wide BVH from the parts' binary ones (their collapses run at once)."""
        _in_parallel([lambda part=part: self._wide.collapse(part)
                      for part in range(len(self.meshes))])
        self._wide.join()
        self.data.wide = 1 if self.meshes and self._wide.usable else 0

    def _update_instances(self, instances) -> None:
        """One wp.Mesh per prototype (kept while its triangles stay the same) and a wp.Bvh
        over the instances' world bounds."""
        data = self.data
        arr = lambda a, dtype: wp.array(a, dtype=dtype, device=DEVICE)  # noqa: E731
        if instances is None:
            data.instance_mesh = arr(np.zeros(0, np.uint64), wp.uint64)
            data.instance_object_from_world = arr(np.zeros((0, 4, 4), np.float32), wp.mat44)
            data.instance_tri_base = arr(np.zeros(0, np.int32), wp.int32)
            return
        kept = getattr(self, "_prototypes", {})
        self._prototypes = {}
        new = {}  # the prototypes to build, at once on threads
        for points, indices in zip(instances.points, instances.indices):
            key = (points.tobytes(), indices.tobytes())
            if key in kept:
                self._prototypes[key] = kept[key]
            elif key not in new:
                new[key] = (wp.array(points, dtype=wp.vec3, device=DEVICE),
                            wp.array(indices.ravel(), dtype=wp.int32, device=DEVICE))
        built = _in_parallel([lambda p=p, i=i: wp.Mesh(points=p, indices=i,
                                                       bvh_constructor=self.bvh_constructor,
                                                       bvh_leaf_size=BVH_LEAF_SIZE)
                              for p, i in new.values()])
        for (key, (p, i)), mesh in zip(new.items(), built):
            self._prototypes[key] = (mesh, p, i)  # the arrays must live as long as the mesh
        meshes = [self._prototypes[(p.tobytes(), i.tobytes())][0]
                  for p, i in zip(instances.points, instances.indices)]
        data.instance_mesh = arr(np.array([meshes[q].id for q in instances.proto], np.uint64),
                                 wp.uint64)
        data.instance_object_from_world = arr(instances.object_from_world, wp.mat44)
        data.instance_tri_base = arr(instances.tri_base[instances.proto], wp.int32)
        self._instance_lower = arr(instances.lower, wp.vec3)
        self._instance_upper = arr(instances.upper, wp.vec3)
        self.instance_bvh = wp.Bvh(self._instance_lower, self._instance_upper)
        data.instance_bvh = self.instance_bvh.id


def device_array(a: np.ndarray, dtype) -> wp.array:
    """`a` as a Warp array of `dtype` (multi-column arrays flattened for scalar dtypes). On
    the CPU device a contiguous array is shared, not copied; an index array broadcast from
    one row (every corner at entry 0, no mesh has the attribute) becomes zeros: on the CPU
    NumPy's (calloc: pages the operating system maps as zeros when first read, none written
    here, where wp.zeros writes every byte)."""
    if dtype == wp.int32 and a.ndim > 1 and a.size and a.strides[0] == 0 and not a[0].any():
        a = np.zeros(a.size, np.int32)
    if dtype == wp.int32 or dtype == wp.float32:
        a = a.reshape(-1)
    return wp.array(np.ascontiguousarray(a), dtype=dtype, device=DEVICE,
                    copy=DEVICE != "cpu")


def _halves(points: np.ndarray, indices: np.ndarray, box=None):
    """Triangle rows split at the median centroid along the longest extent of `box` (lower,
    upper; default: the points' box): ([rows below, rows above], axis, split value)."""
    lo, hi = point_bounds(points) if box is None else box
    axis = int(np.argmax(hi - lo))
    # Three times the centroid, summed corner by corner in the points' dtype, in one array
    # (the column taken out of the interleaved points once, for the gathers).
    column = np.ascontiguousarray(points[:, axis])
    centroid = np.take(column, indices[:, 0])
    centroid += np.take(column, indices[:, 1])
    centroid += np.take(column, indices[:, 2])
    half = len(centroid) // 2
    split = np.partition(centroid, half)[half]
    below = centroid < split
    if not below.any() or below.all():  # all centroids equal along the axis
        below = np.arange(len(centroid)) < half
    rows = np.arange(len(centroid), dtype=np.int32)
    return [rows[below], rows[~below]], axis, float(split) / 3.0


def _parts(points: np.ndarray, indices: np.ndarray):
    """Triangle rows split by `_halves`, each part halved again (along the longest side of its
    share of the points' box, as a k-d tree cuts it) while the parts keep PART_MIN_TRIANGLES,
    up to MAX_PARTS: ([rows of each part], axis, value of the first split), the lower side
    of each split first."""
    rows, axis, value = _halves(points, indices)
    lo, hi = point_bounds(points)
    boxes = _cut((lo, hi), axis, value)
    while len(rows) * 2 <= MAX_PARTS and min(map(len, rows)) >= 2 * PART_MIN_TRIANGLES:
        split_rows, split_boxes = [], []
        for r, box in zip(rows, boxes):
            (below, above), a, v = _halves(points, indices[r], box)
            split_rows += [r[below], r[above]]
            split_boxes += _cut(box, a, v)
        rows, boxes = split_rows, split_boxes
    return rows, axis, value


def _cut(box, axis: int, value: float) -> list:
    """The two boxes `box` is cut into by the plane at `value` across `axis`."""
    (lo, hi), at = box, np.arange(3) == axis
    return [(lo, np.where(at, value, hi)), (np.where(at, value, lo), hi)]


def _in_parallel(calls: list) -> list:
    """Run native Warp builds (they release the GIL) on a thread per core at most; results in
    order, the same whatever the number of threads."""
    if len(calls) <= 1:
        return [call() for call in calls]
    threads = min(len(calls), len(os.sched_getaffinity(0)))
    with concurrent.futures.ThreadPoolExecutor(threads) as pool:
        return list(pool.map(lambda call: call(), calls))


@wp.func
def mesh_closest(g: GeometryData, origin: wp.vec3, direction: wp.vec3, t_max: float) -> WideHit:
    """Closest world triangle along the ray in [0, t_max): the 8-wide BVH, or the parts'
    `wp.mesh_query_ray` where that is not in use (`row` is the triangle's row)."""
    h = WideHit()
    h.overflow = 1
    if g.wide != 0:
        h = wide_hit(g.wide_nodes, g.wide_triangles, g.wide_rows, g.wide_root, origin,
                     direction, t_max)
    if h.overflow != 0:
        h.found = 0
        h.t = t_max
        parts = g.meshes.shape[0]
        first = int(0)
        if parts == 2 and origin[g.split_axis] > g.split_value:
            first = 1  # the half on the origin's side first: the other then culls early
        for k in range(parts):
            part = (first + k) % parts
            q = wp.mesh_query_ray(g.meshes[part], origin, direction, h.t)
            if q.result:
                h.found = 1
                h.t = q.t
                h.u = q.u
                h.v = q.v
                h.normal = q.normal
                h.row = g.mesh_rows[g.mesh_row_base[part] + q.face]
    return h


@wp.func
def mesh_occluded(g: GeometryData, origin: wp.vec3, direction: wp.vec3, t_max: float,
                  key: int) -> bool:
    """Whether a world triangle lies along the ray in [0, t_max); `key` names the rays this
    one is likely occluded alike with (`occluded`)."""
    if g.wide != 0:
        overflow = int(0)
        hit = wide_any_hinted(g.wide_nodes, g.wide_triangles, g.wide_root, g.wide_parents,
                              g.wide_hints, key, origin, direction, t_max, overflow)
        if overflow == 0:
            return hit != 0
    for part in range(g.meshes.shape[0]):
        if wp.mesh_query_ray_anyhit(g.meshes[part], origin, direction, t_max):
            return True
    return False


def make_queries(features: TraceFeatures):
    """Build (closest_hit, occluded) Warp functions specialised for `features`."""
    TRIANGLES, SHAPES, INSTANCES = features.triangles, features.shapes, features.instances
    ROUND_CONES = features.round_cones
    # The analytic shapes' functions load with the first kernel that traces shapes. Without
    # them the name stays unbound: Warp compiles no untaken `wp.static` branch and leaves a
    # name bound to nothing out of the kernel's hash.
    if SHAPES:
        from .shapes import intersect_shape

    @wp.func
    def analytic_hit(kind: int, primitive: int, t: float) -> Hit:
        """A hit on a shape or a round cone: world geometry, no barycentrics."""
        hit = triangle_hit(primitive, -1, t, 0.0, 0.0)
        hit.kind = kind
        return hit

    @wp.func
    def closest_hit(g: GeometryData, origin: wp.vec3, direction: wp.vec3, t_max: float) -> Hit:
        """Closest surface along the ray in (0, t_max); hit.found = 0 if none."""
        hit = no_hit(t_max)
        if wp.static(TRIANGLES):
            mq = mesh_closest(g, origin, direction, hit.t)
            if mq.found != 0:
                hit = triangle_hit(mq.row, -1, mq.t, mq.u, mq.v)
        if wp.static(INSTANCES):
            # Two levels: the instances' boxes, then the ray in the prototype's own space (the
            # direction is not normalized there, so t stays the world distance).
            iq = wp.bvh_query_ray(g.instance_bvh, origin, direction)
            inst = int(0)
            while wp.bvh_query_next(iq, inst, hit.t):
                m = g.instance_object_from_world[inst]
                q = wp.mesh_query_ray(g.instance_mesh[inst], wp.transform_point(m, origin),
                                      wp.transform_vector(m, direction), hit.t)
                if q.result:
                    hit = triangle_hit(g.instance_tri_base[inst] + q.face, inst, q.t, q.u, q.v)
        if wp.static(SHAPES):
            query = wp.bvh_query_ray(g.shape_bvh, origin, direction)
            index = int(0)
            while wp.bvh_query_next(query, index, hit.t):
                t = intersect_shape(g.shape_kind[index], g.shape_object_from_world[index],
                                    g.shape_params[index], origin, direction, 0.0, hit.t)
                if t < hit.t:
                    hit = analytic_hit(HIT_SHAPE, index, t)
        if wp.static(ROUND_CONES):
            query = wp.bvh_query_ray(g.round_cones.bvh, origin, direction)
            index = int(0)
            while wp.bvh_query_next(query, index, hit.t):
                t = intersect_piece(g.round_cones, index, origin, direction, 0.0, hit.t)
                if t < hit.t:
                    hit = analytic_hit(HIT_ROUND_CONE, index, t)
        return hit

    @wp.func
    def occluded(g: GeometryData, origin: wp.vec3, direction: wp.vec3, t_max: float,
                 key: int) -> bool:
        """Whether any surface lies along the ray in (0, t_max). `key` is a hint only (the
        answer does not depend on it): rays of one key, traced one after the other, are
        expected to be blocked by the same few triangles (the shadow rays of one light from
        neighbouring pixels), so the triangles' query looks first where the last one of that
        key was blocked."""
        if wp.static(TRIANGLES):
            if mesh_occluded(g, origin, direction, t_max, key):
                return True
        if wp.static(INSTANCES):
            iq = wp.bvh_query_ray(g.instance_bvh, origin, direction)
            inst = int(0)
            while wp.bvh_query_next(iq, inst, t_max):
                m = g.instance_object_from_world[inst]
                if wp.mesh_query_ray_anyhit(g.instance_mesh[inst], wp.transform_point(m, origin),
                                            wp.transform_vector(m, direction), t_max):
                    return True
        if wp.static(SHAPES):
            query = wp.bvh_query_ray(g.shape_bvh, origin, direction)
            index = int(0)
            while wp.bvh_query_next(query, index, t_max):
                if intersect_shape(g.shape_kind[index], g.shape_object_from_world[index],
                                   g.shape_params[index], origin, direction, 0.0, t_max) < t_max:
                    return True
        if wp.static(ROUND_CONES):
            query = wp.bvh_query_ray(g.round_cones.bvh, origin, direction)
            index = int(0)
            while wp.bvh_query_next(query, index, t_max):
                if intersect_piece(g.round_cones, index, origin, direction, 0.0, t_max) < t_max:
                    return True
        return False

    return closest_hit, occluded
