"""Materials: UsdShade bindings resolved to the Phong coefficients (ma, md, ms, mh), and the
material inputs that vary over a surface (textures, primvar readers) as sources the kernels
evaluate per hit.

The mapping (docs/contract.md, "Materials"):
- ``WarpshadePhong``: inputs ambient, diffuse, specular (color3f) and shininess (float).
- ``UsdPreviewSurface``: r = clamp(roughness, 0.05, 1), mh = 2/r⁴ − 2, ma = diffuseColor;
  specular workflow md = diffuseColor, ms = specularColor; metallic workflow
  md = diffuseColor·(1 − metallic), ms = 0.04·(1 − metallic) + diffuseColor·metallic.
  diffuseColor, specularColor, roughness, metallic and opacity may each come from a
  UsdUVTexture or a UsdPrimvarReader_* (`shader_graph`); opacityThreshold > 0 makes a cut-out.
- no material (or a surface of another kind): ma = md = displayColor[0], ms = 0.
"""
from __future__ import annotations

import numpy as np
from pxr import UsdGeom, UsdShade

from ..errors import SceneError
from ..materials import DIELECTRIC_F0, MIN_ROUGHNESS
from ..scene import INPUT_COUNT, INPUT_OPACITY, Materials
from .consistency import READ_ERRORS, material_problem
from .diagnostics import Diagnostics
from .shader_graph import (IDENTITY_2D, PrimvarReader, Unsupported, compose_2d, driver,
                           source, value)
from .textures import TextureTable

PHONG_ID = "WarpshadePhong"
PREVIEW_ID = "UsdPreviewSurface"
RENDER_CONTEXT = "warpshade"  # outputs:warpshade:surface wins over outputs:surface

GREY = (0.18, 0.18, 0.18)
# Gprims whose displayColor may vary over them (the others take its first value).
VARYING_COLORS = (UsdGeom.Mesh, UsdGeom.Points, UsdGeom.BasisCurves)

PHONG_DEFAULTS = {"ambient": (0.0, 0.0, 0.0), "diffuse": GREY, "specular": (0.0, 0.0, 0.0),
                  "shininess": 1.0}
# The UsdPreviewSurface inputs a source may drive, in the order of `scene.INPUT_*`.
PREVIEW_INPUTS = {"diffuseColor": GREY, "specularColor": (0.0, 0.0, 0.0), "roughness": 0.5,
                  "metallic": 0.0, "opacity": 1.0}
PREVIEW_CONSTANTS = {"useSpecularWorkflow": 0, "opacityThreshold": 0.0}
# A texture output or primvar reader's result read as one channel (grey), −1 for all.
CHANNELS = {"r": 0, "g": 1, "b": 2, "a": 3}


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


def _vec4(v) -> np.ndarray:
    flat = np.atleast_1d(np.asarray(v, np.float64)).ravel()
    return np.concatenate([flat, np.zeros(4)])[:4] if len(flat) > 1 else np.full(4, flat[0])


def _as_input(v, default):
    """A value in the form of the input's default: a float, or an RGB triple (a float read as
    grey)."""
    flat = np.atleast_1d(np.asarray(v, np.float64)).ravel()
    if isinstance(default, float):
        return float(flat[0])
    return tuple(float(c) for c in (flat[:3] if len(flat) >= 3 else np.full(3, flat[0])))


class MaterialTable:
    """Rows of Phong coefficients, one per distinct material (or display colour) in the stage,
    and the sources (textures, primvar readers) their inputs read."""

    def __init__(self, time, diagnostics: Diagnostics):
        self._time = time
        self._diag = diagnostics
        self._rows: list[tuple] = []
        self._index: dict = {}
        self.textures = TextureTable(time, diagnostics)
        self._vertex_color: list[int] = []   # per row: ma = md from the mesh's displayColor
        self._inputs: list[tuple] = []       # per row: (values (5, 4), sources (5,), workflow,
        #                                       threshold)
        self._sources: list[tuple] = []      # (texture, slot, channel, fallback, st rows)
        self._source_index: dict = {}
        self.primvar_slots: dict[str, int] = {}  # primvar name → slot, in first-use order
        self.row_slots: dict[int, set[int]] = {}  # row → the slots its sources read
        self._preview: dict[int, tuple] = {}  # UsdPreviewSurface row → what made it

    def _add(self, key, ma, md, ms, mh, vertex_color: bool = False, inputs=None,
             slots=frozenset()) -> int:
        """The row of `key`, added with these coefficients (ambient, diffuse, specular,
        shininess) when new."""
        if key not in self._index:
            path = key[1] if key[0] == "material" else None
            for name, v in (("ambient", ma), ("diffuse", md), ("specular", ms),
                            ("shininess", mh)):
                if not np.all(np.isfinite(np.asarray(v, np.float64))):
                    raise SceneError(f"{name} {np.asarray(v).tolist()!r} is not finite",
                                     prim=path)
            if mh < 0:
                # max(0, R·V)^mh with mh < 0 is infinite where R·V = 0; no shininess is below 0.
                self._diag.warn("negative shininess is clamped to 0", path or "")
                mh = 0.0
            self._index[key] = len(self._rows)
            self._rows.append((np.asarray(ma, np.float32), np.asarray(md, np.float32),
                               np.asarray(ms, np.float32), np.float32(mh)))
            self._vertex_color.append(int(vertex_color))
            self._inputs.append(inputs or (np.zeros((INPUT_COUNT, 4)),
                                           (-1,) * INPUT_COUNT, 0, 0.0))
            if slots:
                self.row_slots[self._index[key]] = set(slots)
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
                if (varying and len(values) > 1 and any(prim.IsA(t) for t in VARYING_COLORS)
                        and primvar.GetInterpolation() != UsdGeom.Tokens.constant):
                    return self.vertex_color_row
                color = tuple(float(c) for c in values[0])
        return self._add(("displayColor", color), color, color, (0.0, 0.0, 0.0), 0.0)

    def interpolates_display_color(self, row: int) -> bool:
        """Whether row's ma = md come from the gprim's interpolated displayColor."""
        return bool(self._vertex_color[row])

    @property
    def vertex_color_row(self) -> int:
        """The shared row of interpolated displayColors, added when first asked for: only a
        gprim whose colours interpolate asks (a scene with the row renders with textured
        kernels; `interpolates_display_color` tells a row without adding it)."""
        key = ("displayColor", "interpolated")
        if key not in self._index:
            self._add(key, GREY, GREY, (0.0, 0.0, 0.0), 0.0, vertex_color=True)
        return self._index[key]

    def _material_row(self, material) -> int | None:
        key = ("material", str(material.GetPath()))
        if key in self._index:
            return self._index[key]
        try:
            return self._surface_row(key, material)
        except READ_ERRORS:
            # Diagnosed only when reading failed: a shader input of the wrong type.
            problem = material_problem(material)
            if problem is None:
                raise
            self._diag.warn("materials with inconsistent data are not used (their gprims take "
                            "displayColor)", problem)
            self._index[key] = None
            return None

    def _surface_row(self, key, material) -> int | None:
        shader, _, _ = material.ComputeSurfaceSource(RENDER_CONTEXT)
        shader_id = shader.GetShaderId() if shader else None
        if shader_id == PHONG_ID:
            v = {name: self._constant(material, shader, name, default)
                 for name, default in PHONG_DEFAULTS.items()}
            return self._add(key, v["ambient"], v["diffuse"], v["specular"], v["shininess"])
        if shader_id == PREVIEW_ID:
            return self._preview_row(key, material, shader)
        what = (f"surface shader {shader_id or 'without an id'}" if shader
                else "no surface shader")
        self._diag.warn(f"material with {what} uses displayColor instead",
                        str(material.GetPath()))
        self._index[key] = None
        return None

    def _preview_row(self, key, material, shader) -> int:
        """A UsdPreviewSurface row: its constant coefficients, and a source per input that a
        texture or primvar reader drives."""
        path = str(material.GetPath())
        values, sources = {}, []
        for name, default in PREVIEW_INPUTS.items():
            kind, v = driver(shader.GetInput(name), self._time)
            index = -1
            if kind == "node":
                index, fallback = self._source(path, name, v)
                # Where the source cannot be read: its fallback, or the input's own value.
                v = fallback if fallback is not None else shader.GetInput(name).GetAttr().Get(
                    self._time)
            values[name] = _as_input(default if v is None else v, default)
            sources.append(index)
        constants = {name: self._constant(material, shader, name, default)
                     for name, default in PREVIEW_CONSTANTS.items()}
        threshold = float(constants["opacityThreshold"])
        opacity = float(np.ravel(values["opacity"])[0])
        if threshold <= 0.0 and (opacity < 1.0 or sources[INPUT_OPACITY] >= 0):
            self._diag.warn("partial opacity without opacityThreshold renders opaque (no "
                            "transparency)", path)
        if threshold <= 0.0:
            sources[INPUT_OPACITY] = -1  # not a cut-out: opacity is never read
        return self._add_preview(key, values, sources,
                                 int(int(constants["useSpecularWorkflow"]) == 1), threshold)

    def _add_preview(self, key, values: dict, sources: list, workflow: int,
                     threshold: float) -> int:
        ma, md, ms, mh = phong_from_preview_surface(
            values["diffuseColor"], values["specularColor"], values["roughness"],
            values["metallic"], workflow)
        inputs = (np.stack([_vec4(values[name]) for name in PREVIEW_INPUTS]), tuple(sources),
                  workflow, threshold)
        slots = {self._sources[k][1] for k in sources if k >= 0 and self._sources[k][1] >= 0}
        row = self._add(key, ma, md, ms, mh, inputs=inputs, slots=slots)
        self._preview[row] = (key, values, sources, workflow, threshold)
        return row

    def without_corners(self, row: int, prim) -> int:
        """The row for a gprim without per-corner primvars (an analytic shape): its material's
        primvar readers read the prim's primvar once (its first value, any interpolation),
        else their fallback, as constants."""
        if row not in self._preview:
            return row
        key, values, sources, workflow, threshold = self._preview[row]
        names = {slot: name for name, slot in self.primvar_slots.items()}
        values, sources, changed = dict(values), list(sources), []
        for i, (name, default) in enumerate(PREVIEW_INPUTS.items()):
            k = sources[i]
            if k < 0 or self._sources[k][0] >= 0 or self._sources[k][1] < 0:
                continue  # constant, a texture (sampled at its st fallback), or no primvar
            _, slot, channel, fallback, _ = self._sources[k]
            primvar = UsdGeom.PrimvarsAPI(prim).GetPrimvar(names[slot])
            found = primvar.ComputeFlattened(self._time) if primvar and primvar.HasValue() \
                else None
            v = _vec4(found[0]) if found is not None and len(found) else np.asarray(fallback)
            values[name] = _as_input(v[channel] if channel >= 0 else v, default)
            sources[i] = -1
            changed.append((name, values[name]))
        if not changed:
            return row
        return self._add_preview(key + ("constant primvars", tuple(changed)), values, sources,
                                 workflow, threshold)

    def _source(self, path: str, name: str, node):
        """(source index, fallback value or None) for the node driving input `name`; index −1
        where it cannot be read (warned)."""
        try:
            found = source(node, self._time)
        except Unsupported as unsupported:
            self._diag.warn("inputs driven by shaders warpshade does not evaluate use their "
                            "authored value or default", f"{path} ({name}: {unsupported})")
            return -1, None
        channel = CHANNELS.get(node.output, -1)
        if isinstance(found, PrimvarReader):
            if node.id.endswith(("_float", "_int")):
                channel = 0  # one number: grey where a colour reads it
            return self._add_source(-1, found, channel, IDENTITY_2D), None
        fallback = value(node.shader.GetInput("fallback"), self._time, None)
        added = self.textures.add(node.shader, f"{path} {name}")
        if added is None:
            if fallback is None:
                return -1, None
            return -1, _vec4(fallback)[channel] if channel >= 0 else _vec4(fallback)[:3]
        texture, atlas_from_st = added
        return self._add_source(texture, found.st, channel,
                                compose_2d(atlas_from_st, found.st_from_reader)), None

    def _add_source(self, texture: int, reader: PrimvarReader, channel: int, st_rows) -> int:
        slot = -1
        if reader.name:
            slot = self.primvar_slots.setdefault(reader.name, len(self.primvar_slots))
        key = (texture, slot, channel, reader.fallback, tuple(map(tuple, st_rows)))
        if key not in self._source_index:
            self._source_index[key] = len(self._sources)
            self._sources.append(key)
        return self._source_index[key]

    def _constant(self, material, shader, name: str, default):
        """An input that is not evaluated per hit: its value through interfaces, or its own
        value or default where a node drives it (warned)."""
        kind, v = driver(shader.GetInput(name), self._time)
        if kind == "node":
            self._diag.warn("inputs driven by shaders warpshade does not evaluate use their "
                            "authored value or default", f"{material.GetPath()} ({name})")
            v = shader.GetInput(name).GetAttr().Get(self._time)
        return default if v is None else v

    def build(self) -> Materials:
        """The Materials arrays, at least one row."""
        rows = self._rows or [(np.full(3, GREY[0], np.float32),) * 2
                              + (np.zeros(3, np.float32), np.float32(0.0))]
        ma, md, ms, mh = zip(*rows)
        inputs = self._inputs or [(np.zeros((INPUT_COUNT, 4)), (-1,) * INPUT_COUNT, 0, 0.0)]
        values, sources, workflow, threshold = zip(*inputs)
        texture, slot, channel, fallback, st = (zip(*self._sources) if self._sources
                                                else ((),) * 5)
        return Materials(
            ambient=np.stack(ma).reshape(-1, 3), diffuse=np.stack(md).reshape(-1, 3),
            specular=np.stack(ms).reshape(-1, 3), shininess=np.asarray(mh, np.float32),
            vertex_color=np.asarray(self._vertex_color or [0], np.int32),
            input_value=np.asarray(values, np.float32).reshape(-1, INPUT_COUNT, 4),
            input_source=np.asarray(sources, np.int32).reshape(-1, INPUT_COUNT),
            specular_workflow=np.asarray(workflow, np.int32),
            opacity_threshold=np.asarray(threshold, np.float32),
            source_texture=np.asarray(texture, np.int32),
            source_slot=np.asarray(slot, np.int32),
            source_channel=np.asarray(channel, np.int32),
            source_fallback=np.asarray(fallback, np.float32).reshape(-1, 4),
            source_st=np.asarray(st, np.float32).reshape(-1, 2, 3))
