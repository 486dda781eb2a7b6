"""Analytic gprims read from USD: each type's attributes become a shape kind and its params
(`warpshade.shapes`), its axis a rotation folded into world_from_object.

Every shape's object space has its axis along Z. A prim's `axis` X or Y is the cyclic
permutation that takes object (x, y, z) to prim (z, x, y) or (y, z, x) (as USD's mesh
generators do), so a cone's apex stays at +height/2 on its axis and a Plane's width and
length fall where the schema says.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from pxr import UsdGeom

from ..scene import (SHAPE_CAPSULE, SHAPE_CUBE, SHAPE_CYLINDER, SHAPE_PLANE, SHAPE_SPHERE,
                     box_corners)
from .geometry import fail


@dataclasses.dataclass
class ShapePart:
    kind: int
    world_from_object: np.ndarray  # (4, 4) float64, column convention, axis folded in
    params: tuple                  # 4 floats, the shape's object-space dimensions
    material: int
    double_sided: bool
    instance: int = -1


# prim_from_object for each axis token: object Z onto the prim's axis.
_AXES = {
    "Z": np.eye(4),
    "X": np.array([[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]], np.float64),
    "Y": np.array([[0, 1, 0, 0], [0, 0, 1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], np.float64),
}


def _value(prim, name: str, time, positive: bool = True) -> float:
    """A finite positive (or, `positive=False`, non-negative) number attribute."""
    value = prim.GetAttribute(name).Get(time)
    ok = value is not None and np.isfinite(value) and (value > 0 if positive else value >= 0)
    if not ok:
        fail(prim, name, f"{value!r} is not a {'positive' if positive else 'non-negative'} "
                         "finite number")
    return float(value)


def _sphere(prim, time):
    return SHAPE_SPHERE, (_value(prim, "radius", time),)


def _cube(prim, time):
    return SHAPE_CUBE, (0.5 * _value(prim, "size", time),)


def _cylinder(prim, time):
    r = _value(prim, "radius", time)
    return SHAPE_CYLINDER, (r, r, 0.5 * _value(prim, "height", time))


def _cone(prim, time):
    return SHAPE_CYLINDER, (_value(prim, "radius", time), 0.0, 0.5 * _value(prim, "height", time))


def _cylinder_1(prim, time):
    bottom = _value(prim, "radiusBottom", time, positive=False)
    top = _value(prim, "radiusTop", time, positive=False)
    if bottom == 0 and top == 0:
        fail(prim, "radiusTop", "radiusTop and radiusBottom are both 0")
    return SHAPE_CYLINDER, (bottom, top, 0.5 * _value(prim, "height", time))


def _capsule_hull(bottom: float, top: float, half: float):
    """A capsule, or the larger sphere (moved along the spine) when it holds the other."""
    if abs(bottom - top) >= 2.0 * half:
        return (SHAPE_SPHERE, (bottom,), -half) if bottom > top else (SHAPE_SPHERE, (top,), half)
    return SHAPE_CAPSULE, (bottom, top, half)


def _capsule(prim, time):
    r = _value(prim, "radius", time)
    return _capsule_hull(r, r, 0.5 * _value(prim, "height", time, positive=False))


def _capsule_1(prim, time):
    bottom = _value(prim, "radiusBottom", time, positive=False)
    top = _value(prim, "radiusTop", time, positive=False)
    if bottom == 0 and top == 0:
        fail(prim, "radiusTop", "radiusTop and radiusBottom are both 0")
    return _capsule_hull(bottom, top, 0.5 * _value(prim, "height", time, positive=False))


def _plane(prim, time):
    # width lies along object x for axis Z, along object y for X and Y (see the module's top).
    half_width = 0.5 * _value(prim, "width", time)
    half_length = 0.5 * _value(prim, "length", time)
    if prim.GetAttribute("axis").Get(time) == "Z":
        return SHAPE_PLANE, (half_width, half_length)
    return SHAPE_PLANE, (half_length, half_width)


# The analytic gprim types and their readers: (kind, params) from the prim's attributes, or
# (kind, params, offset) for a shape whose origin lies `offset` along the prim's spine.
READERS = {
    UsdGeom.Sphere: _sphere,
    UsdGeom.Cube: _cube,
    UsdGeom.Cylinder: _cylinder,
    UsdGeom.Cone: _cone,
    UsdGeom.Cylinder_1: _cylinder_1,
    UsdGeom.Capsule: _capsule,
    UsdGeom.Capsule_1: _capsule_1,
    UsdGeom.Plane: _plane,
}
SHAPE_TYPES = tuple(READERS)


def read_shape(prim, time, world_from_object: np.ndarray, material_row: int) -> ShapePart:
    """An analytic gprim (one of SHAPE_TYPES) at its world placement. Raises SceneError naming
    the attribute for a dimension that is not a positive finite number or an unknown axis."""
    reader = next(r for t, r in READERS.items() if prim.IsA(t))
    kind, params, *offset = reader(prim, time)
    prim_from_object = np.eye(4)
    axis_attr = prim.GetAttribute("axis")
    if axis_attr:
        axis = axis_attr.Get(time)
        if axis not in _AXES:
            fail(prim, "axis", f"{axis!r} is not X, Y or Z")
        prim_from_object = _AXES[axis].copy()
    if offset:
        prim_from_object[:3, 3] = prim_from_object[:3, 2] * offset[0]
    return ShapePart(kind=kind, world_from_object=world_from_object @ prim_from_object,
                     params=tuple(params) + (0.0,) * (4 - len(params)), material=material_row,
                     double_sided=bool(UsdGeom.Gprim(prim).GetDoubleSidedAttr().Get(time)))


def shape_world_bounds(part: ShapePart) -> tuple[np.ndarray, np.ndarray]:
    """World AABB of the shape's object-space box through its matrix (it encloses the shape
    under any affine transform)."""
    from ..shapes import object_bounds  # with its Warp functions: only a stage with shapes

    lower, upper = object_bounds(part.kind, part.params)
    corners = box_corners(lower, upper)
    world = corners @ part.world_from_object[:3, :3].T + part.world_from_object[:3, 3]
    return world.min(axis=0), world.max(axis=0)
