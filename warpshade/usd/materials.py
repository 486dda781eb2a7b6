"""Materials: UsdShade bindings resolved to the Phong coefficients (ma, md, ms, mh).

The mapping (docs/contract.md, "Materials"):
- ``WarpshadePhong``: inputs ambient, diffuse, specular (color3f) and shininess (float).
- ``UsdPreviewSurface``: r = clamp(roughness, 0.05, 1), mh = 2/r⁴ − 2, ma = diffuseColor;
  specular workflow md = diffuseColor, ms = specularColor; metallic workflow
  md = diffuseColor·(1 − metallic), ms = 0.04·(1 − metallic) + diffuseColor·metallic.
- no material (or a surface of another kind): ma = md = displayColor[0], ms = 0.
"""
from __future__ import annotations

import numpy as np
from pxr import UsdGeom, UsdShade

from ..errors import SceneError
from .diagnostics import Diagnostics
from .textures import TextureTable

PHONG_ID = "WarpshadePhong"
PREVIEW_ID = "UsdPreviewSurface"
RENDER_CONTEXT = "warpshade"  # outputs:warpshade:surface wins over outputs:surface

# Roughness is clamped away from 0 so that mh = 2/r⁴ − 2 stays finite (≤ 319998).
MIN_ROUGHNESS = 0.05
# Reflectance at normal incidence of a dielectric in the metallic workflow.
DIELECTRIC_F0 = 0.04
GREY = (0.18, 0.18, 0.18)

PHONG_DEFAULTS = {"ambient": (0.0, 0.0, 0.0), "diffuse": GREY, "specular": (0.0, 0.0, 0.0),
                  "shininess": 1.0}
PREVIEW_DEFAULTS = {"diffuseColor": GREY, "specularColor": (0.0, 0.0, 0.0), "roughness": 0.5,
                    "metallic": 0.0, "useSpecularWorkflow": 0}


def phong_from_preview_surface(diffuse_color, specular_color, roughness, metallic,
                               use_specular_workflow):
    """UsdPreviewSurface inputs → (ma, md, ms, mh), as float64 arrays / float."""
    dc = np.asarray(diffuse_color, np.float64)
    r = min(max(float(roughness), MIN_ROUGHNESS), 1.0)
    mh = 2.0 / r**4 - 2.0
    if int(use_specular_workflow) == 1:
        md, ms = dc, np.asarray(specular_color, np.float64)
    else:
        m = float(metallic)
        md = dc * (1.0 - m)
        ms = DIELECTRIC_F0 * (1.0 - m) + dc * m
    return dc, md, ms, mh


class MaterialTable:
    """Rows of Phong coefficients, one per distinct material (or display colour) in the stage."""

    def __init__(self, time, diagnostics: Diagnostics):
        self._time = time
        self._diag = diagnostics
        self._rows: list[tuple] = []
        self._index: dict = {}
        self.textures = TextureTable(time, diagnostics)
        self._texture: list[int] = []        # per row: diffuse texture index, −1 none
        self._diffuse_scale: list[float] = []
        self._vertex_color: list[int] = []   # per row: ma = md from the mesh's displayColor
        self.uv_primvar: dict[int, str] = {}  # row → the st primvar its texture reads

    def _add(self, key, ma, md, ms, mh, texture: int = -1, diffuse_scale: float = 1.0,
             uv_primvar: str | None = None, vertex_color: bool = False) -> int:
        if key not in self._index:
            path = key[1] if key[0] == "material" else None
            for name, value in (("ambient", ma), ("diffuse", md), ("specular", ms),
                                ("shininess", mh)):
                if not np.all(np.isfinite(np.asarray(value, np.float64))):
                    raise SceneError(f"{name} {np.asarray(value).tolist()!r} is not finite",
                                     prim=path)
            if mh < 0:
                # max(0, R·V)^mh with mh < 0 is infinite where R·V = 0; no shininess is below 0.
                self._diag.warn("negative shininess is clamped to 0", path or "")
                mh = 0.0
            self._index[key] = len(self._rows)
            self._rows.append((np.asarray(ma, np.float32), np.asarray(md, np.float32),
                               np.asarray(ms, np.float32), np.float32(mh)))
            self._texture.append(texture)
            self._diffuse_scale.append(diffuse_scale)
            self._vertex_color.append(int(vertex_color))
            if uv_primvar is not None:
                self.uv_primvar[self._index[key]] = uv_primvar
        return self._index[key]

    def for_prim(self, prim, varying_colors: bool = True) -> int:
        """Row for a gprim or GeomSubset prim: its bound material, else its display colour."""
        # UsdShade's full resolution rules: direct and collection bindings, bindMaterialAs
        # strength, the "full" (final render) purpose falling back to all-purpose bindings.
        material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial(
            UsdShade.Tokens.full)
        if material:
            row = self._material_row(material)
            if row is not None:
                return row
        return self.display_color_row(prim, varying_colors)

    def display_color_row(self, prim, varying: bool = True) -> int:
        """The displayColor row: its constant colour, or — for a mesh whose displayColor is
        uniform, vertex, varying or faceVarying — the shared row whose ma = md come from the
        mesh's interpolated colours (`vertex_color_row`)."""
        color = GREY
        gprim = UsdGeom.Gprim(prim)
        if gprim:
            primvar = gprim.GetDisplayColorPrimvar()
            values = primvar.ComputeFlattened(self._time)
            if values is not None and len(values) > 0:
                if (varying and len(values) > 1 and prim.IsA(UsdGeom.Mesh)
                        and primvar.GetInterpolation() != UsdGeom.Tokens.constant):
                    return self.vertex_color_row
                color = tuple(float(c) for c in values[0])
        return self._add(("displayColor", color), color, color, (0.0, 0.0, 0.0), 0.0)

    @property
    def vertex_color_row(self) -> int:
        key = ("displayColor", "interpolated")
        if key not in self._index:
            self._add(key, GREY, GREY, (0.0, 0.0, 0.0), 0.0, vertex_color=True)
        return self._index[key]

    def _material_row(self, material) -> int | None:
        key = ("material", str(material.GetPath()))
        if key in self._index:
            return self._index[key]
        shader, _, _ = material.ComputeSurfaceSource(RENDER_CONTEXT)
        shader_id = shader.GetShaderId() if shader else None
        if shader_id == PHONG_ID:
            v = self._inputs(material, shader, PHONG_DEFAULTS)
            return self._add(key, v["ambient"], v["diffuse"], v["specular"], v["shininess"])
        if shader_id == PREVIEW_ID:
            texture, uv = self._diffuse_texture(material, shader)
            v = self._inputs(material, shader, PREVIEW_DEFAULTS,
                             textured={"diffuseColor"} if texture is not None else set())
            ma, md, ms, mh = phong_from_preview_surface(
                v["diffuseColor"], v["specularColor"], v["roughness"], v["metallic"],
                v["useSpecularWorkflow"])
            if texture is None:
                return self._add(key, ma, md, ms, mh)
            # ma = md / (1 − metallic) = the texture; ms keeps the authored diffuseColor.
            scale = 1.0 if int(v["useSpecularWorkflow"]) == 1 else 1.0 - float(v["metallic"])
            return self._add(key, ma, md, ms, mh, texture=texture, diffuse_scale=scale,
                             uv_primvar=uv)
        what = f"surface shader {shader_id!r}" if shader else "no surface shader"
        self._diag.warn(f"material with {what} uses displayColor instead",
                        str(material.GetPath()))
        self._index[key] = None
        return None

    def _diffuse_texture(self, material, shader):
        """(texture index, st primvar name) when diffuseColor comes from a UsdUVTexture whose
        st comes from a UsdPrimvarReader_float2, else (None, None)."""
        diffuse = shader.GetInput("diffuseColor")
        if not diffuse:
            return None, None
        sources = diffuse.GetValueProducingAttributes()
        if not sources or UsdShade.Utils.GetBaseNameAndType(sources[0].GetName())[1] \
                != UsdShade.AttributeType.Output:
            return None, None
        texture = UsdShade.Shader(sources[0].GetPrim())
        if texture.GetShaderId() != "UsdUVTexture":
            return None, None
        st = texture.GetInput("st")
        readers = st.GetValueProducingAttributes() if st else []
        uv = "st"
        if readers and UsdShade.Utils.GetBaseNameAndType(readers[0].GetName())[1] \
                == UsdShade.AttributeType.Output:
            reader = UsdShade.Shader(readers[0].GetPrim())
            varname = reader.GetInput("varname")
            if varname and varname.Get(self._time):
                uv = str(varname.Get(self._time))
        output = UsdShade.Utils.GetBaseNameAndType(sources[0].GetName())[0]
        index = self.textures.add(texture, output, str(material.GetPath()))
        return (index, uv) if index is not None else (None, None)

    def _inputs(self, material, shader, defaults: dict, textured=frozenset()) -> dict:
        """Resolve each input's value: interface connections are followed; an input driven by
        another shader keeps its own authored value or the default, with a warning (unless it
        is a texture warpshade samples: `textured`)."""
        values = {}
        for name, default in defaults.items():
            value = None
            shader_input = shader.GetInput(name)
            if shader_input:
                sources = shader_input.GetValueProducingAttributes()
                attr = sources[0] if sources else None
                if attr is not None and UsdShade.Utils.GetBaseNameAndType(attr.GetName())[1] \
                        == UsdShade.AttributeType.Output:
                    if name not in textured:
                        self._diag.warn("inputs driven by shaders other than a diffuseColor "
                                        "texture use their authored value or default",
                                        f"{material.GetPath()} ({name})")
                    value = shader_input.GetAttr().Get(self._time)
                elif attr is not None:
                    value = attr.Get(self._time)
            values[name] = default if value is None else value
        return values

    def texture_arrays(self):
        """(texture (M,) int32, diffuse_scale (M,) float32, vertex_color (M,) int32), at least
        one row."""
        if not self._rows:
            return np.full(1, -1, np.int32), np.ones(1, np.float32), np.zeros(1, np.int32)
        return (np.asarray(self._texture, np.int32),
                np.asarray(self._diffuse_scale, np.float32),
                np.asarray(self._vertex_color, np.int32))

    def arrays(self):
        """(ambient, diffuse, specular, shininess) as float32 arrays, at least one row."""
        rows = self._rows or [(np.full(3, GREY[0], np.float32),) * 2
                              + (np.zeros(3, np.float32), np.float32(0.0))]
        ma, md, ms, mh = zip(*rows)
        return (np.stack(ma).reshape(-1, 3), np.stack(md).reshape(-1, 3),
                np.stack(ms).reshape(-1, 3), np.asarray(mh, np.float32))
