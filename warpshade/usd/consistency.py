"""What makes a prim's data inconsistent before it is read (docs/contract.md, "Broken parts and
USD's diagnostics"): an authored attribute whose value is of another kind than its schema's (or,
for a shader input, its shader definition's) type, and an xformOpOrder op whose value is of a
type the op cannot use. Such a prim is a broken part: skipped with one warning naming it.
The walk asks only when reading a gprim, an instancer or a material failed (`READ_ERRORS`; see
`stage._Traversal._broken`), and before reading a light or a camera.

Kinds, not exact types: a `float` radius where the schema says `double`, or `int` face counts,
read as the same numbers and are not broken; a string where a number belongs, an array where a
scalar belongs, or a 2-vector where a 3-vector belongs are."""
from __future__ import annotations

from pxr import Sdf, Sdr, Tf, Usd, UsdGeom, UsdShade

from .opening import first_line

# Scalar C++ types that read as one number.
_NUMBERS = {"bool", "int", "unsigned int", "unsigned char", "int64_t", "uint64_t", "long",
            "unsigned long", "float", "double", "GfHalf"}
_TEXT = {"std::string", "TfToken"}
# Attributes read that no schema declares, with the type they must have.
_READ_PRIMVARS = {"primvars:widths": "float[]"}
# Attributes whose reader has its own rule for a value of the wrong type: normals that are not
# 3-vectors are ignored (the mesh is drawn with its computed normals, warned).
_READER_RULES = {"normals", "primvars:normals"}
# What reading a prim or shader of the wrong types raises: USD's errors, and Python's on a
# value of another type than a reader takes. The readers ask this module which are the stage's.
READ_ERRORS = (Tf.ErrorException, TypeError, ValueError, IndexError)
_RESET_XFORM_STACK = "!resetXformStack!"
_INVERSE = "!invert!"


def type_kind(type_name) -> tuple[bool, str]:
    """(is an array, what one element is): "number", "text", "vec3", "matrix4", "quat", ..."""
    cpp = type_name.scalarType.cppTypeName
    if cpp in _NUMBERS:
        kind = "number"
    elif cpp in _TEXT:
        kind = "text"
    elif cpp.startswith(("GfVec", "GfMatrix")):
        kind = cpp[2:-1].lower()  # GfVec3f → vec3, GfMatrix4d → matrix4
    elif cpp.startswith("GfQuat"):
        kind = "quat"
    else:
        kind = cpp
    return bool(type_name.isArray), kind


def _mismatch(attr, expected) -> str | None:
    # The strongest spec's type: the attribute's own GetTypeName() answers the schema's. Both
    # are found again by name (an unknown name is an empty type, never read further).
    specs = attr.GetPropertyStack(Usd.TimeCode.Default())
    authored = str(specs[0].typeName) if specs else str(attr.GetTypeName())
    authored_type, expected_type = (Sdf.ValueTypeNames.Find(str(t)) for t in (authored,
                                                                             expected))
    if authored_type and type_kind(authored_type) == type_kind(expected_type):
        return None
    return f"{attr.GetName()} (authored as {authored}, its type is {expected})"


def prim_problem(prim, time) -> str | None:
    """What is inconsistent in `prim`'s own data ("attribute (why)"), or None.

    Checks every authored attribute its schemas (typed and applied) declare, the primvars the
    readers use, and the value of each op its xformOpOrder names."""
    definition = prim.GetPrimDefinition()
    for attr in prim.GetAuthoredAttributes():
        name = attr.GetName()
        if name in _READER_RULES:
            continue
        declared = definition.GetAttributeDefinition(name)
        expected = declared.GetTypeName() if declared else None
        if expected is None and name in _READ_PRIMVARS:
            expected = Sdf.ValueTypeNames.Find(_READ_PRIMVARS[name])
        problem = _mismatch(attr, expected) if expected else None
        if problem:
            return problem
    if prim.IsA(UsdGeom.Xformable):
        return _xform_op_problem(prim, time)
    return None


def _xform_op_problem(prim, time) -> str | None:
    """The first op xformOpOrder names whose value is of a type the op cannot use (USD raises
    an error computing the transform). An op named without an attribute or value is not one:
    USD leaves it out of the transform with a warning, and so does every renderer on USD."""
    order = UsdGeom.Xformable(prim).GetXformOpOrderAttr().Get(time) or []
    for entry in order:
        if entry == _RESET_XFORM_STACK:
            continue
        inverse = entry.startswith(_INVERSE)
        name = entry[len(_INVERSE):] if inverse else entry
        attr = prim.GetAttribute(name)
        if not attr or not attr.HasValue():
            continue
        try:
            UsdGeom.XformOp(attr, inverse).GetOpTransform(time)
        except Tf.ErrorException as error:
            return f"{name} ({first_line(error)})"
    return None


def shader_problem(shader: UsdShade.Shader) -> str | None:
    """An authored input of `shader` whose type is not its shader definition's (Sdr), or None.
    Shaders Sdr does not know are not checked here."""
    node = Sdr.Registry().GetShaderNodeByIdentifier(shader.GetShaderId() or "")
    if not node:
        return None
    for shader_input in shader.GetInputs(onlyAuthored=True):
        definition = node.GetShaderInput(shader_input.GetBaseName())
        if definition is None:
            continue
        problem = _mismatch(shader_input.GetAttr(), definition.GetTypeAsSdfType().GetSdfType())
        if problem:
            return problem
    return None


def material_problem(material: UsdShade.Material) -> str | None:
    """"/shader.input (why)" for the first shader under `material` with an input of the wrong
    type (`shader_problem`), or None."""
    for prim in Usd.PrimRange(material.GetPrim()):
        shader = UsdShade.Shader(prim)
        problem = shader_problem(shader) if shader else None
        if problem is not None:
            return f"{prim.GetPath()}.{problem}"
    return None
