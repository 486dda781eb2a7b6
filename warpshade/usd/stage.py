"""Reading an open stage, at one time, into a `Scene`: the walk over its prims (instance
proxies, PointInstancers and native instances included), the camera chosen, the lights
resolved, then the parts packed into arrays (`scene_arrays`). Opening a stage is `opening`.

(Over 400 lines on purpose: the walk's readers of gprims, instancers, native instances and prim ids
share one traversal's state and are read together.)"""
from __future__ import annotations

import dataclasses

import numpy as np
from pxr import Sdf, Tf, Usd, UsdGeom, UsdRender, UsdShade

from ..errors import SceneError
from ..scene import Camera, Scene
from ..settings import DEFAULT_LIGHT_SAMPLES, DEFAULT_LIGHT_UNITS, RenderSettings
from . import camera as cameras
from .consistency import READ_ERRORS, prim_problem
from .diagnostics import Diagnostics, log, usd_diagnostics
from .geometry import MeshPart, read_mesh, transform_part
from .lights import LightCollector, is_light
from .materials import MaterialTable
from .opening import first_line
from .round_cones import move_part, pack
from .scene_arrays import (concatenate_meshes, instance_arrays, instance_bounds, shape_arrays,
                           shape_boxes, world_bounds)
from .semantics import SemanticLabels
from .shapes import SHAPE_TYPES, read_shape

# The one warning for every prim skipped for its inconsistent data (docs/contract.md).
BROKEN_PRIMS = "prims with inconsistent data are skipped"
# Gprims drawn as round cones (round_cones.py); their readers (`points`, `curves`) load with
# the first one met, as the readers of tet meshes (`tet_meshes`) and skinned meshes
# (`skinning`) do: a stage of plain meshes never loads them.
ROUND_CONE_TYPES = (UsdGeom.Points, UsdGeom.BasisCurves)
# UsdSkel's schemas, named: `prim.IsA(UsdSkel.Root)` would load UsdSkel for every stage.
SKEL_ROOT, SKEL_BINDING_API = "SkelRoot", "SkelBindingAPI"
# A prototype used at least this often is kept once and placed per instance (two levels);
# below it, instances are flattened into the one world-space BVH.
TWO_LEVEL_MIN_USES = 2


def list_cameras(stage) -> list[str]:
    """Paths of every camera in the stage (instance proxies included), in traversal order."""
    return [str(p.GetPath()) for p in Usd.PrimRange(stage.GetPseudoRoot(),
                                                     Usd.TraverseInstanceProxies())
            if p.IsA(UsdGeom.Camera)]


def resolve_camera(stage, name: str) -> str:
    """A camera given by path, or by its prim name when that names exactly one camera."""
    if name.startswith("/"):
        return name
    layer = stage.GetRootLayer().identifier
    paths = list_cameras(stage)
    matches = [p for p in paths if p.rsplit("/", 1)[-1] == name]
    if len(matches) == 1:
        return matches[0]
    known = ", ".join(paths) or "none"
    if not matches:
        raise SceneError(f"--camera: no camera named {name!r} (cameras: {known})", layer=layer)
    raise SceneError(f"--camera: {len(matches)} cameras are named {name!r}: "
                     f"{', '.join(matches)}; give the path", layer=layer)


def render_time(stage, settings: RenderSettings) -> Usd.TimeCode:
    if settings.time is not None:
        return Usd.TimeCode(settings.time)
    if stage.HasAuthoredTimeCodeRange():
        return Usd.TimeCode(stage.GetStartTimeCode())
    return Usd.TimeCode.EarliestTime()


def load_scene(stage: Usd.Stage, settings: RenderSettings, camera_relative: bool = True,
               origin=None, log_warnings: bool = True) -> Scene:
    """Read everything the renderer needs from `stage` at the settings' time.

    Raises SceneError (naming the layer, prim and attribute) when the stage cannot be rendered
    as asked: an unknown or broken `--camera`, an error USD raises outside any one prim's read.
    A prim with inconsistent data (an attribute of the wrong type, an xformOpOrder naming an
    op without a usable value, a USD error while reading it) is skipped with a warning. Warnings for what the model does not cover
    are logged on the "warpshade" logger and kept in `Scene.notes`. `camera_relative=False`
    keeps plain world coordinates (only the stability report uses it, to show the difference);
    `origin` fixes the camera-relative origin (frames of one sequence share the first frame's,
    so that static geometry stays bit-identical while the camera moves). With
    `log_warnings=False` the warnings are only kept in `Scene.notes` (a sequence logs each once)."""
    try:
        with usd_diagnostics() as usd_warnings:  # value reads, late composition
            scene = _load_scene(stage, settings, camera_relative, origin)
    except Tf.ErrorException as error:
        raise SceneError(f"USD error: {first_line(error)}",
                         layer=stage.GetRootLayer().identifier) from None
    scene.notes.extend(usd_warnings)
    if log_warnings:
        for line in scene.notes:
            log.warning(line)
    return scene


def _load_scene(stage: Usd.Stage, settings: RenderSettings, camera_relative: bool,
                origin) -> Scene:
    time = render_time(stage, settings)
    layer = stage.GetRootLayer().identifier
    diag = Diagnostics()
    walk = _Traversal(stage, time, settings, diag)
    walk.visit(stage.GetPseudoRoot())
    if not walk.mesh_parts and not walk.shape_parts and not walk.instances \
            and not walk.round_parts:
        # An empty frame (A = 0 everywhere), as husk and usdrecord render one.
        diag.warn(f"nothing to draw at time {_time_text(time)}: the frame is empty")

    instance_boxes = instance_bounds(walk.proto_parts, walk.instances)
    shapes_boxes = shape_boxes(walk.shape_parts)
    lower, upper = world_bounds(walk.mesh_parts, shapes_boxes + instance_boxes
                                + [p.bounds() for p, _ in walk.round_parts])
    render_settings = cameras.find_render_settings(stage, walk.settings_prims)
    resolution = (settings.resolution or cameras.settings_resolution(render_settings, time)
                  or cameras.DEFAULT_RESOLUTION)
    pixel_aspect, policy = cameras.settings_conform(render_settings, time)
    camera = cameras.conform(
        _choose_camera(stage, settings, render_settings, walk.cameras, time, walk.xforms,
                       (lower, upper), resolution, diag),
        resolution, settings.pixel_aspect or pixel_aspect, settings.conform_policy or policy)
    # Light units and samples: flags over the render settings' warpshade: attributes.
    walk.lights.resolve(
        settings.light_units or cameras.settings_light_units(render_settings, time)
        or DEFAULT_LIGHT_UNITS,
        settings.light_samples or cameras.settings_light_samples(render_settings, time)
        or DEFAULT_LIGHT_SAMPLES)
    if not walk.lights.kind and not walk.lights.ambient.any():
        if settings.default_light:
            # A stage without lights gets a headlight, as usdview and usdrecord give one.
            walk.lights.add_headlight(camera.world_from_camera[:3, 2])
            diag.warn("no lights in the stage: a headlight (a distant light along the view, "
                      "intensity 1) lights it; --no-default-light turns it off")
        else:
            diag.warn("no lights (and no DomeLight ambient): every pixel is black, A marks "
                      "the hits")
    # Camera-relative space: everything moves by −(camera position) in float64 before it is
    # cast to float32, so a scene far from the world origin keeps its float32 precision.
    if origin is None:
        origin = camera.world_from_camera[:3, 3].copy() if camera_relative else np.zeros(3)
    origin = np.asarray(origin, np.float64)
    camera.world_from_camera = camera.world_from_camera.copy()
    camera.world_from_camera[:3, 3] -= origin
    return Scene(triangles=concatenate_meshes(walk.mesh_parts + walk.proto_parts,
                                              walk.part_prims + walk.proto_prims, origin,
                                              mesh_count=len(walk.mesh_parts),
                                              primvar_slots=len(walk.materials.primvar_slots)),
                 instances=instance_arrays(walk.mesh_parts, walk.proto_parts, walk.instances,
                                           instance_boxes, origin),
                 shapes=shape_arrays(walk.shape_parts, shapes_boxes, origin),
                 round_cones=pack(walk.round_parts, origin),
                 materials=walk.materials.build(),
                 textures=walk.materials.textures.build(),
                 lights=walk.lights.build(origin), camera=camera, resolution=resolution,
                 prim_paths=walk.prim_paths, bounds=(lower - origin, upper - origin),
                 origin=origin, time=None if time.IsEarliestTime() else time.GetValue(),
                 semantics=walk.semantics.build(len(walk.prim_paths)),
                 notes=diag.lines())


class _Traversal:
    """Walks the stage (instance proxies included) collecting gprims, lights and cameras.

    Inside a PointInstancer's prototypes, `to_world` is the 4×4 that takes the stage's own
    world placement of a prototype prim to one instance's world placement; each prototype gprim
    is read once and transformed per instance."""

    def __init__(self, stage, time, settings: RenderSettings, diag: Diagnostics):
        self.stage, self.time, self.diag = stage, time, diag
        self.purposes = set(settings.purposes or _included_purposes(stage, time)
                            or ("default", "render"))
        self.xforms = UsdGeom.XformCache(time)
        self.materials = MaterialTable(time, diag)
        self.lights = LightCollector(time, settings.shadows, diag)
        self._skinning = None  # `skinning()`: made at the first SkelRoot or bound mesh
        self.semantics = SemanticLabels(settings, time, diag)  # read if the AOV is asked for
        self.mesh_parts, self.shape_parts, self.prim_paths, self.part_prims = [], [], [], []
        self.round_parts = []  # (RoundConePart, prim index): Points and BasisCurves
        self.cameras, self.settings_prims = [], []
        self._read_parts: dict = {}
        self._prim_index: dict[str, int] = {}
        # Two-level instancing: prototype meshes (at their stage placement) and instances
        # (prototype, world_from_stage 4×4, instance id).
        self.proto_parts, self.proto_prims, self.instances = [], [], []
        self._proto_index: dict[str, int] = {}
        self._proto_meshes: dict = {}
        self._proto_uses: dict[str, int] = {}
        self._types: dict[str, tuple[bool, bool, str]] = {}  # `_type_facts` by type name

    def skinning(self):
        """The walk's `skinning.Skinning`, made on first use."""
        if self._skinning is None:
            from .skinning import Skinning

            self._skinning = Skinning(self.time, self.xforms, self.diag)
        return self._skinning

    def world(self, prim) -> np.ndarray:
        return np.array(self.xforms.GetLocalToWorldTransform(prim), np.float64).T

    def visit(self, root, to_world: np.ndarray | None = None, instance: int = -1) -> None:
        """Walk `root`'s subtree; inside a PointInstancer `instance` is the instance index."""
        iterator = iter(Usd.PrimRange(root, Usd.TraverseInstanceProxies()))
        for prim in iterator:
            try:
                self._visit_prim(prim, iterator, to_world, instance)
            except READ_ERRORS as error:
                if not self._broken(prim, error):
                    raise
                iterator.PruneChildren()  # what lies below it: placed or hidden by it

    def _broken(self, prim, error: Exception) -> bool:
        """Whether `error`, raised while reading `prim`, comes from the prim's inconsistent
        data (an attribute of the wrong type, an op USD cannot use, a USD error): then it is a
        broken part, skipped with one warning. Found only when a read fails, so a stage of
        consistent prims pays nothing for it. Any other error is not a stage's fault."""
        problem = prim_problem(prim, self.time)
        if problem is not None:
            self.diag.warn(BROKEN_PRIMS, f"{prim.GetPath()}.{problem}")
            return True
        if not isinstance(error, Tf.ErrorException):
            return False
        # A USD error: of an Xform above it (an op of the wrong type) when one has a problem.
        above = prim.GetParent()
        while above and not above.IsPseudoRoot():
            problem = prim_problem(above, self.time)
            if problem is not None:
                self.diag.warn(BROKEN_PRIMS, f"{above.GetPath()}.{problem}")
                return True
            above = above.GetParent()
        self.diag.warn(BROKEN_PRIMS, f"{prim.GetPath()} (USD error: {first_line(error)})")
        return True

    def _consistent(self, prim) -> bool:
        """For prims read after the walk (cameras, lights; few): whether their data is
        consistent, else warned as a broken part."""
        problem = prim_problem(prim, self.time)
        if problem is not None:
            self.diag.warn(BROKEN_PRIMS, f"{prim.GetPath()}.{problem}")
        return problem is None

    def _visit_prim(self, prim, iterator, to_world, instance) -> None:
        is_imageable, skel_root, kind = self._type_facts(prim)
        if is_imageable:
            imageable = UsdGeom.Imageable(prim)
            if imageable.GetVisibilityAttr().Get(self.time) == UsdGeom.Tokens.invisible:
                iterator.PruneChildren()  # invisibility is inherited
                return
            if imageable.ComputePurpose() not in self.purposes:
                iterator.PruneChildren()  # so is a guide or proxy purpose
                return
        if skel_root:
            self.skinning().add_root(prim)  # its skinned meshes are posed as they are read
        if prim.IsInstance() and to_world is None and self._native_instance(prim):
            iterator.PruneChildren()  # drawn by two levels
        elif kind == "instancer":
            self._instancer(prim, to_world)
            iterator.PruneChildren()  # prototypes render only through the instancer
        elif kind == "gprim":
            self._gprim(prim, to_world, instance)
        elif kind == "round cones":
            self._round_cones(prim, to_world, instance)
        elif kind == "unsupported":
            self.diag.warn(f"unsupported prim type {prim.GetTypeName()} is not rendered",
                           str(prim.GetPath()))
        elif to_world is not None:
            return  # cameras, lights and settings inside prototypes are not instanced
        elif kind == "camera":
            if self._consistent(prim):
                self.cameras.append(prim)
        elif is_light(prim):  # an applied API schema: the prim's own, not its type's
            if self._consistent(prim):
                self.lights.add(prim, self.world(prim))
        elif kind == "render settings":
            self.settings_prims.append(prim)

    def _type_facts(self, prim) -> tuple[bool, bool, str]:
        """What the prim's type makes it, for `_visit_prim`: (Imageable, SkelRoot, kind), the
        kind "instancer", "gprim" (a mesh, tet mesh or analytic shape), "round cones",
        "unsupported" (another Gprim), "camera", "render settings" or "". `IsA` depends on the
        type alone, so each type name is looked up once per walk (a stage's many Xforms and
        Scopes went through some twenty `IsA` each)."""
        type_name = prim.GetTypeName()
        facts = self._types.get(type_name)
        if facts is None:
            if prim.IsA(UsdGeom.PointInstancer):
                kind = "instancer"
            elif prim.IsA(UsdGeom.Mesh) or prim.IsA(UsdGeom.TetMesh) \
                    or any(prim.IsA(t) for t in SHAPE_TYPES):
                kind = "gprim"
            elif any(prim.IsA(t) for t in ROUND_CONE_TYPES):
                kind = "round cones"
            elif prim.IsA(UsdGeom.Gprim):
                kind = "unsupported"
            elif prim.IsA(UsdGeom.Camera):
                kind = "camera"
            elif prim.IsA(UsdRender.Settings):
                kind = "render settings"
            else:
                kind = ""
            facts = self._types[type_name] = (prim.IsA(UsdGeom.Imageable), prim.IsA(SKEL_ROOT),
                                               kind)
        return facts

    def _read(self, prim, rows: tuple[int, ...]):
        """The gprim read at its own world placement with its material rows (`_material_rows`),
        cached for instancing."""
        key = (str(prim.GetPath()), rows)
        if key not in self._read_parts:
            try:
                self._read_parts[key] = self._placed_gprim(prim, rows)
            except READ_ERRORS as error:
                if not self._broken(prim, error):
                    raise
                self._read_parts[key] = None
        return self._read_parts[key]

    def _placed_gprim(self, prim, rows):
        world = self.world(prim)
        if abs(np.linalg.det(world[:3, :3])) < np.finfo(np.float64).tiny:
            self.diag.warn("gprims with a non-invertible (zero-scale) transform are skipped",
                           str(prim.GetPath()))
            return None
        return self._read_gprim(prim, world, rows)

    def _read_gprim(self, prim, world, rows):
        """The gprim's part, or None (skipped with one warning naming it and the attribute)
        when its data is inconsistent."""
        try:
            if prim.IsA(UsdGeom.Mesh):
                # Skinned: a target of a SkelRoot met, or bound (its root is found above it);
                # a stage with neither never makes a `Skinning`.
                posed = None
                if self._skinning is not None or prim.HasAPI(SKEL_BINDING_API):
                    posed = self.skinning().pose(prim, world)
                if posed is not None:
                    world = posed.world_from_object
                row, subset_rows = rows[0], rows[1:]
                subsets = [(np.asarray(s.GetIndicesAttr().Get(self.time) or [], np.int64), r)
                           for s, r in zip(UsdShade.MaterialBindingAPI(prim)
                                           .GetMaterialBindSubsets(), subset_rows)]
                slots = set().union(*(self.materials.row_slots.get(r, set())
                                      for r in [row] + [r for _, r in subsets]))
                primvars = {slot: name for name, slot in self.materials.primvar_slots.items()
                            if slot in slots}
                colors = any(self.materials.interpolates_display_color(r)
                             for r in [row] + [r for _, r in subsets])
                part = read_mesh(prim, self.time, world, row, subsets, self.diag, primvars,
                                 colors, posed)
                return part if part is not None and len(part.indices) else None
            if prim.IsA(UsdGeom.TetMesh):
                from .tet_meshes import read_tet_mesh

                return read_tet_mesh(prim, self.time, world, rows[0], self.diag)
            return read_shape(prim, self.time, world, rows[0])
        except SceneError as error:
            self.diag.warn("gprims with inconsistent data are skipped",
                           f"{error.where} ({error.reason})")
            return None

    def _material_rows(self, prim, binding_prim) -> tuple[int, ...]:
        """The material rows of a gprim and of its materialBind subsets, resolved on
        `binding_prim` (the same prim, or an instance proxy that may carry its own bindings)."""
        if not prim.IsA(UsdGeom.Mesh):
            return (self.materials.without_corners(
                self.materials.for_prim(binding_prim, varying_colors=False), binding_prim),)
        subsets = UsdShade.MaterialBindingAPI(binding_prim).GetMaterialBindSubsets()
        return (self.materials.for_prim(binding_prim),
                *(self.materials.for_prim(s.GetPrim()) for s in subsets))

    def _gprim(self, prim, to_world, instance: int) -> None:
        part = self._read(prim, self._material_rows(prim, prim))
        if part is None:
            return
        if to_world is not None:
            part = transform_part(part, to_world)
        part = dataclasses.replace(part, instance=instance)
        index = self._prim_id(prim)
        if isinstance(part, MeshPart):
            self.mesh_parts.append(part)
            self.part_prims.append(index)
        else:
            self.shape_parts.append((part, index))

    def _prim_id(self, prim, drawn_as=None) -> int:
        """The gprim's index into prim_paths (instances of one prototype share it); its
        semantic label is read on `drawn_as` (an instance proxy of it) when given."""
        path = str(prim.GetPath())
        if path not in self._prim_index:
            self._prim_index[path] = len(self.prim_paths)
            self.prim_paths.append(path)
        self.semantics.note(self._prim_index[path], drawn_as or prim)
        return self._prim_index[path]

    def _round_cones(self, prim, to_world, instance: int) -> None:
        """A Points or BasisCurves prim: read once at its own placement, moved per instance."""
        row = self.materials.for_prim(prim)
        key = ("round cones", str(prim.GetPath()), row)
        if key not in self._read_parts:
            if prim.IsA(UsdGeom.Points):
                from .points import read_points as read
            else:
                from .curves import read_basis_curves as read
            self._read_parts[key] = read(prim, self.time, self.world(prim), row,
                                         self.materials.interpolates_display_color(row), self.diag)
        part = self._read_parts[key]
        if part is None:
            return
        if to_world is not None:
            part = move_part(part, to_world)
        part = dataclasses.replace(part, instance=instance)
        self.round_parts.append((part, self._prim_id(prim)))

    def _instancer(self, prim, to_world) -> None:
        """Flatten a UsdGeom.PointInstancer: every visible instance of every prototype."""
        instancer = UsdGeom.PointInstancer(prim)
        path = str(prim.GetPath())
        prototypes = [self.stage.GetPrimAtPath(p)
                      for p in instancer.GetPrototypesRel().GetForwardedTargets()]
        indices = instancer.GetProtoIndicesAttr().Get(self.time)
        if not prototypes or indices is None or len(indices) == 0:
            return
        indices = np.asarray(indices, np.int64)
        skipped = "PointInstancers with inconsistent data are skipped"
        if indices.min() < 0 or indices.max() >= len(prototypes):
            bad = int(indices[(indices < 0) | (indices >= len(prototypes))][0])
            self.diag.warn(skipped, f"{path}.protoIndices (index {bad} out of range, "
                                    f"{len(prototypes)} prototypes)")
            return
        transforms = instancer.ComputeInstanceTransformsAtTime(
            self.time, self.time, UsdGeom.PointInstancer.IncludeProtoXform,
            UsdGeom.PointInstancer.IgnoreMask)
        if len(transforms) != len(indices):
            positions = instancer.GetPositionsAttr().Get(self.time)
            self.diag.warn(skipped, f"{path}.positions ({len(positions or [])} positions for "
                                    f"{len(indices)} protoIndices)")
            return
        mask = instancer.ComputeMaskAtTime(self.time)
        instancer_world = self.world(prim) if to_world is None else to_world @ self.world(prim)
        proto_from_world = [np.linalg.inv(self.world(p)) if p else None for p in prototypes]
        # Two levels where a prototype is meshes only and is used more than once: its meshes
        # are kept once, placed per instance by a matrix (one BVH per prototype mesh, one over
        # the instances); anything else is flattened.
        uses = np.bincount(indices, minlength=len(prototypes))
        shared = [bool(p) and uses[q] >= TWO_LEVEL_MIN_USES and self._meshes_only(p)
                  for q, p in enumerate(prototypes)]
        for k, (proto_index, instance) in enumerate(zip(indices, transforms)):
            if len(mask) and not mask[k]:
                continue  # invisibleIds / inactiveIds
            proto = prototypes[proto_index]
            if not proto:
                continue
            world_from_stage = (instancer_world @ np.array(instance, np.float64).T
                                @ proto_from_world[proto_index])
            if shared[proto_index]:
                for mesh_prim in self._meshes_only(proto):
                    self._instance_mesh(mesh_prim, world_from_stage, k)
            else:
                self.visit(proto, world_from_stage, instance=k)

    def _meshes_only(self, root) -> list | None:
        """The rendered Mesh prims under `root` when it holds nothing else that renders
        (no shapes, no nested instancers), else None. Cached per prototype."""
        key = str(root.GetPath())
        if key not in self._proto_meshes:
            meshes = []
            iterator = iter(Usd.PrimRange(root, Usd.TraverseInstanceProxies()))
            for prim in iterator:
                if prim.IsA(UsdGeom.Imageable):
                    imageable = UsdGeom.Imageable(prim)
                    if (imageable.GetVisibilityAttr().Get(self.time) == UsdGeom.Tokens.invisible
                            or imageable.ComputePurpose() not in self.purposes):
                        iterator.PruneChildren()
                        continue
                if prim.IsA(UsdGeom.Mesh):
                    meshes.append(prim)
                elif prim.IsA(UsdGeom.Gprim) or prim.IsA(UsdGeom.PointInstancer):
                    meshes = None
                    break
            self._proto_meshes[key] = meshes or None
        return self._proto_meshes[key]

    def _instance_mesh(self, prim, world_from_stage: np.ndarray, instance: int,
                       binding_prim=None) -> None:
        # Materials are resolved on `binding_prim` (an instance proxy of this prototype prim)
        # when given.
        rows = self._material_rows(prim, binding_prim or prim)
        part = self._read(prim, rows)
        if part is None:
            return
        index = self._prim_id(prim, binding_prim)
        key = (str(prim.GetPath()), rows)
        if key not in self._proto_index:  # one prototype per mesh and material assignment
            self._proto_index[key] = len(self.proto_parts)
            self.proto_parts.append(part)
            self.proto_prims.append(index)
        self.instances.append((self._proto_index[key], world_from_stage, instance))

    def _uses(self, proto) -> int:
        """How many native instances share the prototype `proto` (counted once per prototype:
        listing them per instance costs quadratic time on a stage of many instances)."""
        key = str(proto.GetPath())
        if key not in self._proto_uses:
            self._proto_uses[key] = len(proto.GetInstances())
        return self._proto_uses[key]

    def _native_instance(self, prim) -> bool:
        """Two levels for an instanceable prim whose prototype is meshes only and is shared by
        several instances: its meshes are placed by the instance's transform. False when the
        instance should be flattened instead."""
        proto = prim.GetPrototype()
        if not proto or self._uses(proto) < TWO_LEVEL_MIN_USES:
            return False
        meshes = self._meshes_only(proto)
        if not meshes or any(m.HasAPI(SKEL_BINDING_API) for m in meshes):
            return False  # skinned meshes are posed per instance, through its proxies
        world = self.world(prim)  # prototype prims are placed relative to the prototype root
        for mesh_prim in meshes:
            proxy = self.stage.GetPrimAtPath(prim.GetPath().AppendPath(
                mesh_prim.GetPath().MakeRelativePath(proto.GetPath())))
            self._instance_mesh(mesh_prim, world, -1, binding_prim=proxy)
        return True


def _included_purposes(stage, time) -> tuple[str, ...]:
    """The includedPurposes of the stage's render settings named by renderSettingsPrimPath."""
    path = stage.GetMetadata("renderSettingsPrimPath")
    prim = stage.GetPrimAtPath(path) if path and Sdf.Path.IsValidPathString(path) else None
    if not prim or not prim.IsA(UsdRender.Settings):
        return ()
    attr = UsdRender.Settings(prim).GetIncludedPurposesAttr()
    return tuple(str(p) for p in attr.Get(time)) if attr.HasAuthoredValue() else ()


def _time_text(time) -> str:
    return "earliest" if time.IsEarliestTime() else f"{time.GetValue():g}"


def _choose_camera(stage, settings, render_settings, camera_prims, time, xforms, bounds,
                   resolution, diag) -> Camera:
    def read(path, source):
        prim = stage.GetPrimAtPath(path) if Sdf.Path.IsValidPathString(path) else None
        problem = prim_problem(prim, time) if prim else None
        if problem is not None:  # only --camera gets here with one: the others were skipped
            raise SceneError(f"{source} names a camera with inconsistent data: {problem}",
                             layer=stage.GetRootLayer().identifier, prim=path)
        world = (np.array(xforms.GetLocalToWorldTransform(prim), np.float64).T
                 if prim and prim.IsA(UsdGeom.Xformable) else np.eye(4))
        return cameras.read_camera(stage, path, time, world, source)

    if settings.camera:
        return read(resolve_camera(stage, settings.camera), "--camera")
    path = cameras.settings_camera_path(render_settings)
    if path:
        prim = stage.GetPrimAtPath(path)
        broken = bool(prim) and prim_problem(prim, time) is not None
        if prim and prim.IsA(UsdGeom.Camera) and not broken:
            return read(path, f"{render_settings.GetPath()}.camera")
        # A render settings prim naming no camera, or a broken one: as if it named none.
        what = ("a camera with inconsistent data (skipped)" if broken
                else f"a {prim.GetTypeName() or 'typeless prim'}" if prim else "no prim")
        diag.warn(f"{render_settings.GetPath()}.camera names {path}, {what}; the stage is "
                  "rendered as if it named no camera")
    if camera_prims:
        chosen = str(camera_prims[0].GetPath())
        if len(camera_prims) > 1:
            diag.warn(f"several cameras and no render settings camera; using {chosen} "
                      "(choose with --camera)")
        return read(chosen, "camera")
    up_axis = UsdGeom.GetStageUpAxis(stage)
    diag.warn(f"no camera in the stage: framing the scene's bounds from the "
              f"{'-Y' if up_axis == UsdGeom.Tokens.z else '+Z'} side ({up_axis}-up)")
    return cameras.framing_camera(*bounds, resolution, up_axis)
