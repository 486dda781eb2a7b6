"""The walk's parts packed into the `Scene`'s arrays: every mesh's triangles in one table
(world meshes first, then instanced prototypes), the instances' matrices and bounds, the
analytic shapes; all moved to camera-relative space (minus `origin`, in float64, before the
cast to float32)."""
from __future__ import annotations

import numpy as np

from ..scene import (Instances, Shapes, Triangles, box_corners, corners_at_first_entry,
                     point_bounds)
from .shapes import shape_world_bounds


def shape_boxes(shape_parts) -> list[tuple[np.ndarray, np.ndarray]]:
    """World AABB (lower, upper) of every analytic shape (`shapes.shape_world_bounds`), for
    `world_bounds` and `shape_arrays`."""
    return [shape_world_bounds(part) for part, _ in shape_parts]


def world_bounds(mesh_parts, boxes=()):
    """(lower, upper) over every mesh part and further (lower, upper) pairs (the shapes',
    instances', round cones')."""
    mesh_boxes = [point_bounds(p.points) for p in mesh_parts]
    lows = [low for low, _ in mesh_boxes] + [low for low, _ in boxes]
    highs = [high for _, high in mesh_boxes] + [high for _, high in boxes]
    if not lows:  # nothing to draw: an empty box at the origin
        return np.zeros(3), np.zeros(3)
    return np.min(lows, axis=0), np.max(highs, axis=0)


def instance_bounds(proto_parts, instances) -> list[tuple[np.ndarray, np.ndarray]]:
    """World AABB of every instance: its prototype's box corners through its matrix."""
    corners = []
    for p in proto_parts:
        low, high = point_bounds(p.points)
        corners.append(box_corners(low, high))
    bounds = []
    for proto, world_from_stage, _ in instances:
        world = corners[proto] @ world_from_stage[:3, :3].T + world_from_stage[:3, 3]
        bounds.append((world.min(axis=0), world.max(axis=0)))
    return bounds


def instance_arrays(mesh_parts, proto_parts, instances, bounds, origin) -> Instances:
    """The two-level instances' arrays; `bounds` are their world boxes (`instance_bounds`)."""
    moved = np.eye(4)
    moved[:3, 3] = -origin
    tri_counts = [len(p.indices) for p in proto_parts]
    first_row = sum(len(p.indices) for p in mesh_parts)
    n = len(instances)
    return Instances(
        points=[p.points.astype(np.float32) for p in proto_parts],
        indices=[p.indices.astype(np.int32) for p in proto_parts],
        tri_base=(first_row + np.concatenate([[0], np.cumsum(tri_counts)[:-1]])).astype(np.int32)
        if proto_parts else np.zeros(0, np.int32),
        proto=np.array([i[0] for i in instances], np.int32),
        object_from_world=np.array([np.linalg.inv(moved @ i[1]) for i in instances],
                                   np.float32).reshape(n, 4, 4),
        instance=np.array([i[2] for i in instances], np.int32),
        lower=(np.array([b[0] for b in bounds]).reshape(n, 3) - origin).astype(np.float32),
        upper=(np.array([b[1] for b in bounds]).reshape(n, 3) - origin).astype(np.float32),
    )


def concatenate_meshes(parts, part_prims, origin, mesh_count=None,
                       primvar_slots: int = 0) -> Triangles:
    """All mesh parts' triangle attributes in one table. The first `mesh_count` parts are
    world-space meshes (their points, moved to camera-relative space, form the one flat BVH);
    the rest are instanced prototypes, whose points live in `Instances`. `primvar_slots`: how
    many primvars material sources read (`MaterialTable.primvar_slots`)."""
    if not parts:
        return Triangles(points=np.zeros((0, 3), np.float32), indices=np.zeros((0, 3), np.int32),
                         normals=np.zeros((0, 3), np.float32),
                         normal_index=np.zeros((0, 3), np.int32),
                         material=np.zeros(0, np.int32), double_sided=np.zeros(0, np.int32),
                         prim=np.zeros(0, np.int32), instance=np.zeros(0, np.int32),
                         flat=True)
    mesh_count = len(parts) if mesh_count is None else mesh_count
    world_parts = parts[:mesh_count]
    offsets = np.cumsum([0] + [len(p.points) for p in world_parts])
    normal_offsets = np.cumsum([0] + [len(p.normals) for p in parts])
    triangles = [len(p.indices) for p in parts]
    return Triangles(
        # Camera-relative in float64, then float32 (each part written into its rows).
        points=_stacked([p.points for p in world_parts], [-origin] * mesh_count, np.float32),
        indices=_stacked([p.indices for p in parts], list(offsets[:-1]) + [0] * (
            len(parts) - mesh_count), np.int32),
        mesh_count=int(sum(len(p.indices) for p in world_parts)),
        normals=np.concatenate([p.normals for p in parts], dtype=np.float32),
        normal_index=_stacked([p.normal_index for p in parts], normal_offsets[:-1], np.int32),
        material=np.concatenate([p.face_material for p in parts], dtype=np.int32),
        double_sided=np.repeat(np.array([int(p.double_sided) for p in parts], np.int32),
                               triangles),
        prim=np.repeat(np.asarray(part_prims, np.int32), triangles),
        instance=np.repeat(np.array([p.instance for p in parts], np.int32), triangles),
        flat=all(p.flat for p in parts),
        **_color_arrays(parts),
        **_primvar_arrays(parts, primvar_slots),
    )


def _stacked(arrays, offsets, dtype) -> np.ndarray:
    """(N, 3) arrays one after the other, each plus its offset, in `dtype`: what
    np.concatenate of each `a + offset` gives, each sum written straight into its rows (no
    array in between). Index offsets are added in `dtype` (int32: the same sums as in
    int64, cast); float offsets in float64, as a float64 `a + offset` rounds to `dtype`."""
    out = np.empty((sum(len(a) for a in arrays), 3), dtype)
    start = 0
    for a, offset in zip(arrays, offsets):
        if out.dtype.kind in "iu":
            offset = out.dtype.type(offset)
        np.add(a, offset, out=out[start:start + len(a)], casting="unsafe")
        start += len(a)
    return out


def _primvar_arrays(parts, slots: int) -> dict:
    """Concatenated primvar values with per-triangle, per-slot corner indices (−1 where a
    mesh lacks the slot's primvar)."""
    values = [np.zeros((1, 4), np.float32)]
    index = np.full((sum(len(p.indices) for p in parts), slots, 3), -1, np.int32)
    offset, first = 1, 0
    for p in parts:
        for slot, (v, i) in p.primvars.items():
            values.append(v)
            index[first:first + len(p.indices), slot] = i + offset
            offset += len(v)
        first += len(p.indices)
    return {"primvars": np.concatenate(values).astype(np.float32), "primvar_index": index}


def _color_arrays(parts) -> dict:
    """Concatenated displayColor values with per-corner indices; meshes without them point at
    a first placeholder entry."""
    out = {}
    for values_name, index_name, placeholder in (("colors", "color_index", (0.18,) * 3),):
        if all(getattr(p, values_name) is None for p in parts):
            out[values_name] = np.asarray([placeholder], np.float32)
            out[index_name] = corners_at_first_entry(sum(len(p.indices) for p in parts))
            continue
        values = [np.asarray([placeholder], np.float32)]
        indices, offset = [], 1
        for p in parts:
            if getattr(p, values_name) is None:
                indices.append(np.zeros((len(p.indices), 3), np.int32))
            else:
                values.append(getattr(p, values_name))
                indices.append(getattr(p, index_name) + offset)
                offset += len(getattr(p, values_name))
        out[values_name] = np.concatenate(values).astype(np.float32)
        out[index_name] = np.concatenate(indices).astype(np.int32)
    return out


def shape_arrays(parts, boxes, origin) -> Shapes:
    """The analytic shapes' arrays; `boxes` are their world boxes (`shape_boxes`)."""
    n = len(parts)
    bounds = [np.asarray(box) - origin for box in boxes]
    moved = np.eye(4)
    moved[:3, 3] = -origin
    return Shapes(
        kind=np.array([p.kind for p, _ in parts], np.int32),
        object_from_world=np.array([np.linalg.inv(moved @ p.world_from_object)
                                    for p, _ in parts], np.float32).reshape(n, 4, 4),
        params=np.array([p.params for p, _ in parts], np.float32).reshape(n, 4),
        material=np.array([p.material for p, _ in parts], np.int32),
        double_sided=np.array([int(p.double_sided) for p, _ in parts], np.int32),
        prim=np.array([i for _, i in parts], np.int32),
        instance=np.array([p.instance for p, _ in parts], np.int32),
        lower=np.array([b[0] for b in bounds], np.float32).reshape(n, 3),
        upper=np.array([b[1] for b in bounds], np.float32).reshape(n, 3),
    )
