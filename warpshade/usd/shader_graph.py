"""UsdShade networks as warpshade reads them (docs/contract.md, "Materials", "Textures"): what
drives a shader input, followed through Material interfaces and NodeGraph outputs to any depth
(UsdShade's `GetValueProducingAttributes`), and the nodes a material input may come from:
`UsdUVTexture` (its st through any chain of `UsdTransform2d`) and `UsdPrimvarReader_*`.

A connected input ignores its own authored value: when its connection leads to an interface
input without a value, the input takes its default.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
from pxr import UsdShade

TEXTURE_ID = "UsdUVTexture"
TRANSFORM_2D_ID = "UsdTransform2d"
PRIMVAR_READER_PREFIX = "UsdPrimvarReader_"
# The readers whose result is a number or a vector of up to four numbers.
PRIMVAR_READER_TYPES = {"float", "float2", "float3", "float4", "int", "normal", "point",
                        "vector"}
IDENTITY_2D = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0))  # st' = rows · (s, t, 1)


@dataclasses.dataclass(frozen=True)
class Node:
    """The output `output` of shader `shader` drives the input."""

    shader: UsdShade.Shader
    output: str

    @property
    def id(self) -> str:
        return str(self.shader.GetShaderId() or "")


@dataclasses.dataclass(frozen=True)
class PrimvarReader:
    """A `UsdPrimvarReader_*`: the gprim's primvar `name`, else `fallback` (4 floats)."""

    name: str
    fallback: tuple


@dataclasses.dataclass(frozen=True)
class TextureNode:
    """A `UsdUVTexture` output read at st = st_from_reader · (reader's st, 1)."""

    shader: UsdShade.Shader
    output: str
    st: PrimvarReader
    st_from_reader: tuple  # two rows of three floats


class Unsupported(Exception):
    """A node warpshade does not evaluate (its id in the message)."""


def driver(shader_input, time):
    """What drives a shader input: ("value", v) for a value (None: unauthored, use the
    default), or ("node", Node) for a shader output."""
    if not shader_input:
        return "value", None
    sources = shader_input.GetValueProducingAttributes()
    if not sources:
        return "value", None
    attr = sources[0]
    name, kind = UsdShade.Utils.GetBaseNameAndType(attr.GetName())
    if kind == UsdShade.AttributeType.Output:
        return "node", Node(UsdShade.Shader(attr.GetPrim()), name)
    if attr.GetPath() == shader_input.GetAttr().GetPath() and shader_input.HasConnectedSource():
        return "value", None  # connected to an interface without a value: not its own value
    return "value", attr.Get(time)


def value(shader_input, time, default):
    """The input's value through interfaces, or `default` (unauthored, or driven by a node)."""
    kind, v = driver(shader_input, time)
    return default if kind == "node" or v is None else v


def _floats4(v, default=(0.0, 0.0, 0.0, 0.0)) -> tuple:
    if v is None:
        return tuple(default)
    flat = np.atleast_1d(np.asarray(v, np.float64)).ravel().tolist()
    return tuple((flat + [0.0, 0.0, 0.0, 0.0])[:4])


def primvar_reader(node: Node, time) -> PrimvarReader:
    """A primvar reader node, or raise Unsupported."""
    kind = node.id[len(PRIMVAR_READER_PREFIX):] if node.id.startswith(PRIMVAR_READER_PREFIX) \
        else None
    if kind not in PRIMVAR_READER_TYPES:
        raise Unsupported(node.id or "a shader without an id")
    name = value(node.shader.GetInput("varname"), time, "")
    return PrimvarReader(name=str(name), fallback=_floats4(
        value(node.shader.GetInput("fallback"), time, None)))


def _transform_2d(node: Node, time) -> tuple:
    """UsdTransform2d as two rows: scale, then rotate (degrees, counter-clockwise), then
    translate."""
    get = lambda name, default: value(node.shader.GetInput(name), time, default)  # noqa: E731
    sx, sy = (float(c) for c in get("scale", (1.0, 1.0)))
    tx, ty = (float(c) for c in get("translation", (0.0, 0.0)))
    angle = math.radians(float(get("rotation", 0.0)))
    c, s = math.cos(angle), math.sin(angle)
    return ((c * sx, -s * sy, tx), (s * sx, c * sy, ty))


def compose_2d(outer: tuple, inner: tuple) -> tuple:
    """outer ∘ inner of two 2×3 affine rows."""
    a, b = np.vstack([outer, (0, 0, 1)]), np.vstack([inner, (0, 0, 1)])
    return tuple(tuple(float(x) for x in row) for row in (a @ b)[:2])


def st_source(texture: UsdShade.Shader, time) -> tuple[PrimvarReader, tuple]:
    """The st a texture reads: (its primvar reader, st_from_reader), following UsdTransform2d
    nodes to any depth. An unconnected st is a constant: a reader of no primvar whose
    fallback is that st (default (0, 0)). Raises Unsupported for other nodes."""
    transform = IDENTITY_2D
    shader_input = texture.GetInput("st")
    for _ in range(64):  # a cycle of transforms is not a network USD composes
        kind, v = driver(shader_input, time)
        if kind == "value":
            return PrimvarReader(name="", fallback=_floats4(v)), transform
        if v.id != TRANSFORM_2D_ID:
            return primvar_reader(v, time), transform
        transform = compose_2d(transform, _transform_2d(v, time))
        shader_input = v.shader.GetInput("in")
    raise Unsupported(f"{TRANSFORM_2D_ID} chain deeper than 64")


def source(node: Node, time):
    """A node driving a material input as a TextureNode or a PrimvarReader; raises
    Unsupported for any other node."""
    if node.id == TEXTURE_ID:
        reader, transform = st_source(node.shader, time)
        return TextureNode(node.shader, node.output, reader, transform)
    return primvar_reader(node, time)
