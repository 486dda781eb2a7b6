"""The renderer's view of a stage at one time: flat NumPy arrays, no USD types.

`usd` builds a `Scene` from a stage; the Warp side (`accel`, `render`) only reads it. Matrices
here are column-vector convention (``p_world = world_from_object @ [p, 1]``). "World" here means
camera-relative world space: world coordinates minus `Scene.origin` (the camera position, kept
in float64), so float32 keeps its precision however far the scene is from the USD origin.
"""
from __future__ import annotations

import dataclasses

import numpy as np

# Shape kinds of the analytic gprims (see `shapes`).
SHAPE_SPHERE = 0
SHAPE_CUBE = 1
SHAPE_CYLINDER = 2  # a cylinder, cone or truncated cone (UsdGeom Cylinder, Cone, Cylinder_1)
SHAPE_CAPSULE = 3   # two spheres and their tangent cone (UsdGeom Capsule, Capsule_1)
SHAPE_PLANE = 4

# Light kinds (see `lights`). Classic mode uses the first two only; physical mode (docs/contract.md,
# "Physical light units") all six.
LIGHT_POINT = 0
LIGHT_DISTANT = 1
LIGHT_SPHERE = 2
LIGHT_RECT = 3
LIGHT_DISK = 4
LIGHT_CYLINDER = 5
# What gates a light's samples (`Lights.gate` bits; docs/contract.md, "Light shaping"): the
# half-space a one-sided emitter faces (classic rect and disk lights), UsdLux.ShapingAPI.
GATE_SIDE = 1
GATE_SHAPING = 2


def point_bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) corners of the box around (N, 3) `points` (N > 0), in their dtype. Taken
    column by column: NumPy's axis-0 reduction over three interleaved columns is some 50×
    slower (60 ms against 1 ms on a million points), and the result is the same."""
    columns = [points[:, k] for k in range(points.shape[1])]
    return (np.array([c.min() for c in columns], points.dtype),
            np.array([c.max() for c in columns], points.dtype))


# Corner n of a box as np.meshgrid's "xy" order lists them: x from bit 1, y from bit 2, z from
# bit 0 of n (0: lower, 1: upper).
_CORNERS = np.array([[(n >> 1) & 1, (n >> 2) & 1, n & 1] for n in range(8)])


def box_corners(lower, upper) -> np.ndarray:
    """The (8, 3) corners of the box (lower, upper), in the order and dtype of
    `np.array(np.meshgrid(*zip(lower, upper))).reshape(3, -1).T` (a tenth of its time)."""
    return np.array([lower, upper])[_CORNERS, [0, 1, 2]]


def corners_at_first_entry(count: int) -> np.ndarray:
    """A (count, 3) index with every corner at entry 0, as a read-only broadcast view (no
    memory for a million triangles that have no such attribute)."""
    return np.broadcast_to(np.zeros((1, 3), np.int32), (count, 3))


@dataclasses.dataclass
class Triangles:
    """Every rendered mesh face, fan-triangulated, world space, counter-clockwise front.

    points (P, 3) float32; indices (T, 3) int32 into points; normals (Q, 3) float32 unit
    shading normals, corner c of triangle t using normals[normal_index[t, c]] (flat faces point
    all three corners at their face normal);
    material (T,) int32 into `Materials`; double_sided (T,) int32 0/1; prim (T,) int32 into
    `Scene.prim_paths`.
    """

    points: np.ndarray
    indices: np.ndarray
    normals: np.ndarray
    normal_index: np.ndarray
    material: np.ndarray
    double_sided: np.ndarray
    prim: np.ndarray
    instance: np.ndarray  # (T,) int32 PointInstancer instance index, -1 outside instancers
    flat: bool
    primvars: np.ndarray = None       # (V, 4) float32 primvar values material sources read
    primvar_index: np.ndarray = None  # (T, K, 3) int32 per primvar slot, −1 where absent
    colors: np.ndarray = None       # (C, 3) float32 displayColor values
    color_index: np.ndarray = None  # (T, 3) int32 into colors
    mesh_count: int = None  # rows [0, mesh_count) form the flat BVH; the rest are prototypes'

    def __post_init__(self):
        if self.primvars is None:
            self.primvars = np.zeros((1, 4), np.float32)
        if self.primvar_index is None:
            self.primvar_index = np.zeros((len(self.indices), 0, 3), np.int32)
        if self.colors is None:
            self.colors = np.full((1, 3), 0.18, np.float32)
        if self.color_index is None:
            self.color_index = corners_at_first_entry(len(self.indices))
        if self.mesh_count is None:
            self.mesh_count = len(self.indices)  # every face is flat shaded (no normal interpolation needed)

    @property
    def count(self) -> int:
        return len(self.indices)


@dataclasses.dataclass
class Shapes:
    """Analytic gprims: kind (S,) int32; object_from_world (S, 4, 4) float32, the shape's
    object space having its axis along Z; params (S, 4) float32, the shape's dimensions in
    object space (each shape file says which); material, double_sided, prim (S,) int32; world
    bounds lower/upper (S, 3) float32."""

    kind: np.ndarray
    object_from_world: np.ndarray
    params: np.ndarray
    material: np.ndarray
    double_sided: np.ndarray
    prim: np.ndarray
    instance: np.ndarray
    lower: np.ndarray
    upper: np.ndarray

    @property
    def count(self) -> int:
        return len(self.kind)


@dataclasses.dataclass
class RoundCones:
    """Points and curve pieces (see `round_cones`), camera-relative world space: end centres
    p0, p1 (N, 3) float32 and radii r0, r1 (N,) float32 (a point has p1 = p0, r1 = r0, and
    may share their arrays); displayColor at each end c0, c1 (N, 3) float32; material, prim,
    instance (N,) int32 as for `Shapes`."""

    p0: np.ndarray
    p1: np.ndarray
    r0: np.ndarray
    r1: np.ndarray
    c0: np.ndarray
    c1: np.ndarray
    material: np.ndarray
    prim: np.ndarray
    instance: np.ndarray

    @property
    def count(self) -> int:
        return len(self.r0)

    @classmethod
    def empty(cls) -> "RoundCones":
        v, s, i = np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.zeros(0, np.int32)
        return cls(p0=v, p1=v, r0=s, r1=s, c0=v, c1=v, material=i, prim=i, instance=i)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World boxes (N, 3) lower, upper, one float32 step outward so that rounding never
        cuts a silhouette."""
        lower = self.p0 - self.r0[:, None]
        upper = self.p0 + self.r0[:, None]
        if self.p1 is not self.p0:
            np.minimum(lower, self.p1 - self.r1[:, None], out=lower)
            np.maximum(upper, self.p1 + self.r1[:, None], out=upper)
        return (np.nextafter(lower, np.float32(-np.inf)),
                np.nextafter(upper, np.float32(np.inf)))


@dataclasses.dataclass
class Instances:
    """Two-level instancing: prototype meshes kept once (points (P_k, 3) and local indices
    (T_k, 3) per prototype k, their triangle attributes at rows tri_base[k] + face of
    `Triangles`), placed by instances: proto (I,) int32, object_from_world (I, 4, 4) float32,
    instance (I,) int32 PointInstancer index, world bounds lower/upper (I, 3)."""

    points: list
    indices: list
    tri_base: np.ndarray
    proto: np.ndarray
    object_from_world: np.ndarray
    instance: np.ndarray
    lower: np.ndarray
    upper: np.ndarray

    @property
    def count(self) -> int:
        return len(self.proto)


# The UsdPreviewSurface inputs a texture or primvar reader may drive (the columns of
# Materials.input_value / input_source).
INPUT_DIFFUSE, INPUT_SPECULAR, INPUT_ROUGHNESS, INPUT_METALLIC, INPUT_OPACITY = range(5)
INPUT_COUNT = 5


@dataclasses.dataclass
class Materials:
    """Phong coefficients per material: ambient, diffuse, specular (M, 3) float32 (RGB) and
    shininess (M,) float32. Index 0 is never special; every gprim names its own row.

    Inputs that vary over a surface (UsdPreviewSurface, docs/contract.md "Textures"):
    input_value (M, 5, 4) each input's value where it is constant or its source gives none;
    input_source (M, 5) int32 the source driving it, −1 none; specular_workflow (M,) int32;
    opacity_threshold (M,) float32 (> 0: a cut-out). A source k reads primvar slot
    source_slot[k] (−1 none: source_fallback[k]) of the hit's triangle and, when
    source_texture[k] ≥ 0, samples that texture at st = source_st[k] · (value.xy, 1);
    source_channel[k] ≥ 0 reads one channel as grey.
    """

    ambient: np.ndarray
    diffuse: np.ndarray
    specular: np.ndarray
    shininess: np.ndarray
    vertex_color: np.ndarray = None   # (M,) int32 1: ma = md = the mesh's displayColor there
    input_value: np.ndarray = None
    input_source: np.ndarray = None
    specular_workflow: np.ndarray = None
    opacity_threshold: np.ndarray = None
    source_texture: np.ndarray = None
    source_slot: np.ndarray = None
    source_channel: np.ndarray = None
    source_fallback: np.ndarray = None
    source_st: np.ndarray = None

    def __post_init__(self):
        count = len(self.shininess)
        defaults = {"vertex_color": np.zeros(count, np.int32),
                    "input_value": np.zeros((count, INPUT_COUNT, 4), np.float32),
                    "input_source": np.full((count, INPUT_COUNT), -1, np.int32),
                    "specular_workflow": np.zeros(count, np.int32),
                    "opacity_threshold": np.zeros(count, np.float32),
                    "source_texture": np.zeros(0, np.int32),
                    "source_slot": np.zeros(0, np.int32),
                    "source_channel": np.zeros(0, np.int32),
                    "source_fallback": np.zeros((0, 4), np.float32),
                    "source_st": np.zeros((0, 2, 3), np.float32)}
        for name, default in defaults.items():
            if getattr(self, name) is None:
                setattr(self, name, default)

    @property
    def has_specular(self) -> bool:
        return bool(np.any(self.specular != 0.0) or np.any(self.varying))

    @property
    def varying(self) -> np.ndarray:
        """(M,) bool: some shading input (not opacity) comes from a source."""
        return (self.input_source[:, :INPUT_OPACITY] >= 0).any(axis=1)

    @property
    def cutouts(self) -> bool:
        """Some material is a cut-out (opacityThreshold > 0)."""
        return bool(np.any(self.opacity_threshold > 0.0))


@dataclasses.dataclass
class Textures:
    """Textures, all texels in one array: texture k is texels[offset[k]:][:w·h] (RGBA), row 0
    at the top; wrap (K, 2) modes for s and t (0 repeat, 1 clamp, 2 mirror, 3 black); the
    sample is scale · texel + bias (K, 4)."""

    texels: np.ndarray
    offset: np.ndarray
    width: np.ndarray
    height: np.ndarray
    wrap: np.ndarray
    scale: np.ndarray
    bias: np.ndarray

    @property
    def count(self) -> int:
        return len(self.offset)


@dataclasses.dataclass
class Lights:
    """kind (K,) int32 (LIGHT_POINT / LIGHT_DISTANT, and in physical mode LIGHT_SPHERE /
    LIGHT_RECT / LIGHT_DISK); vector (K, 3) float32: a positional light's world position
    (centre) or a distant light's unit direction *towards* the light; shadowed (K,) int32 0/1;
    ambient (3,) float32 (the dome lights' sum, Ia).

    intensity (K, 3) float32: classic mode, Is = color · intensity · 2^exposure. Physical mode
    (`physical`): a point light's radiant intensity I (irradiance I·cosθ/d²); a distant light
    of angle 0 its irradiance E⊥ on a surface facing it; otherwise the emitted radiance L
    (after normalize). The physical arrays, zero in classic mode:
    axis_u, axis_v (K, 3): a rect's world edge vectors (width, height); a disk's world
        semi-axes (radius along local X, Y); a distant light's unit tangents (L, u, v
        orthonormal); a cylinder's world length vector (local X) and radial semi-axis (local Y);
    axis_w (K, 3): a cylinder's radial semi-axis along local Z;
    normal (K, 3): the unit direction a rect or disk emits along (its world −Z side);
    size (K,): a sphere's world radius; a distant light's cos(angle/2); a rect's or disk's world
        area;
    samples (K,) int32: light samples per shaded point (1 for point and angle-0 distant
        lights; `light_samples`, the setting in effect, for the others).
    Gates, in both units (docs/contract.md, "Light shaping"):
    gate (K,) int32: GATE_SIDE | GATE_SHAPING bits, 0 where nothing gates the light;
    axis (K, 3): the unit world direction the light emits along (its −Z axis);
    shaping (K, 3): θ_cutoff, θ_smoothStart (radians) and focus of ShapingAPI;
    focus_tint (K, 3).
    """

    kind: np.ndarray
    vector: np.ndarray
    intensity: np.ndarray
    shadowed: np.ndarray
    ambient: np.ndarray
    prim_paths: list[str]
    physical: bool = False
    axis_u: np.ndarray = None
    axis_v: np.ndarray = None
    normal: np.ndarray = None
    size: np.ndarray = None
    samples: np.ndarray = None
    light_samples: int = 1
    axis_w: np.ndarray = None
    gate: np.ndarray = None
    axis: np.ndarray = None
    shaping: np.ndarray = None
    focus_tint: np.ndarray = None

    def __post_init__(self):
        count = len(self.kind)
        for name in ("axis_u", "axis_v", "axis_w", "normal", "axis", "shaping", "focus_tint"):
            if getattr(self, name) is None:
                setattr(self, name, np.zeros((count, 3), np.float32))
        if self.gate is None:
            self.gate = np.zeros(count, np.int32)
        if self.size is None:
            self.size = np.zeros(count, np.float32)
        if self.samples is None:
            self.samples = np.ones(count, np.int32)

    @property
    def count(self) -> int:
        return len(self.kind)

    @property
    def gated(self) -> bool:
        """Whether some light's samples are gated (the kernels then compile the gate in)."""
        return bool(self.gate.any())

    @property
    def shadow_rays(self) -> int:
        """Shadow rays per camera ray at most: the light samples of every shadowed light."""
        return int((self.shadowed.astype(np.int64) * self.samples).sum())


@dataclasses.dataclass
class Camera:
    """A pinhole or orthographic camera. world_from_camera (4, 4) float64 column convention;
    apertures, their offsets (the window's centre) and focal length in the same unit (only
    their ratios matter for perspective; orthographic apertures are tenths of a scene unit, as
    in USD)."""

    path: str
    world_from_camera: np.ndarray
    horizontal_aperture: float
    vertical_aperture: float
    focal_length: float
    orthographic: bool = False
    horizontal_aperture_offset: float = 0.0
    vertical_aperture_offset: float = 0.0
    # Camera rays see depths (along the view axis, camera space) in [near, far], and points
    # where every clipping plane (a, b, c, d) has a·x + b·y + c·z + d ≥ 0 (camera space).
    clipping_range: tuple[float, float] = (0.0, float("inf"))
    clipping_planes: np.ndarray = dataclasses.field(
        default_factory=lambda: np.zeros((0, 4), np.float32))


@dataclasses.dataclass
class Scene:
    triangles: Triangles
    shapes: Shapes
    materials: Materials
    lights: Lights
    camera: Camera
    resolution: tuple[int, int]
    prim_paths: list[str]
    bounds: tuple[np.ndarray, np.ndarray]  # lower, upper of everything rendered
    origin: np.ndarray                     # world position of the camera-relative origin
    time: float
    textures: Textures = None
    instances: Instances = None
    round_cones: RoundCones = None  # Points and BasisCurves
    semantics: object = None  # usd.semantics.Semantics, when the semantic AOV is asked for
    notes: list[str] = dataclasses.field(default_factory=list)  # what was decided for the user

    @property
    def extent(self) -> float:
        """Diagonal of the world bounds: the scale ray offsets are measured against."""
        lower, upper = self.bounds
        return float(np.linalg.norm(np.asarray(upper, np.float64) - lower))
