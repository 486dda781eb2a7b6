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

# Light kinds (see `lights`).
LIGHT_POINT = 0
LIGHT_DISTANT = 1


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
    uvs: np.ndarray = None       # (U, 2) float32 texture coordinates (st)
    uv_index: np.ndarray = None  # (T, 3) int32 into uvs
    colors: np.ndarray = None       # (C, 3) float32 displayColor values
    color_index: np.ndarray = None  # (T, 3) int32 into colors
    mesh_count: int = None  # rows [0, mesh_count) form the flat BVH; the rest are prototypes'

    def __post_init__(self):
        if self.uvs is None:
            self.uvs = np.zeros((1, 2), np.float32)
        if self.uv_index is None:
            self.uv_index = np.zeros((len(self.indices), 3), np.int32)
        if self.colors is None:
            self.colors = np.full((1, 3), 0.18, np.float32)
        if self.color_index is None:
            self.color_index = np.zeros((len(self.indices), 3), np.int32)
        if self.mesh_count is None:
            self.mesh_count = len(self.indices)  # every face is flat shaded (no normal interpolation needed)

    @property
    def count(self) -> int:
        return len(self.indices)


@dataclasses.dataclass
class Shapes:
    """Analytic gprims: kind (S,) int32; object_from_world (S, 4, 4) float32; size (S,) float32
    (sphere radius or cube half edge); material, double_sided, prim (S,) int32; world bounds
    lower/upper (S, 3) float32."""

    kind: np.ndarray
    object_from_world: np.ndarray
    size: np.ndarray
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


@dataclasses.dataclass
class Materials:
    """Phong coefficients per material: ambient, diffuse, specular (M, 3) float32 (RGB) and
    shininess (M,) float32. Index 0 is never special; every gprim names its own row."""

    ambient: np.ndarray
    diffuse: np.ndarray
    specular: np.ndarray
    shininess: np.ndarray
    texture: np.ndarray = None        # (M,) int32 diffuse texture index, −1 for none
    diffuse_scale: np.ndarray = None  # (M,) float32: md = scale · texture (1 − metallic)
    vertex_color: np.ndarray = None   # (M,) int32 1: ma = md = the mesh's displayColor there

    def __post_init__(self):
        if self.texture is None:
            self.texture = np.full(len(self.shininess), -1, np.int32)
        if self.diffuse_scale is None:
            self.diffuse_scale = np.ones(len(self.shininess), np.float32)
        if self.vertex_color is None:
            self.vertex_color = np.zeros(len(self.shininess), np.int32)

    @property
    def has_specular(self) -> bool:
        return bool(np.any(self.specular != 0.0))


@dataclasses.dataclass
class Textures:
    """Diffuse textures, all texels in one array: texture k is texels[offset[k]:][:w·h], row 0
    at the top; wrap (K, 2) modes for s and t (0 repeat, 1 clamp, 2 mirror, 3 black); the
    sample is scale · texel + bias; channel −1 uses RGB, 0/1/2 one channel as grey."""

    texels: np.ndarray
    offset: np.ndarray
    width: np.ndarray
    height: np.ndarray
    wrap: np.ndarray
    scale: np.ndarray
    bias: np.ndarray
    channel: np.ndarray

    @property
    def count(self) -> int:
        return len(self.offset)


@dataclasses.dataclass
class Lights:
    """kind (K,) int32 (LIGHT_POINT / LIGHT_DISTANT); vector (K, 3) float32: a point light's
    world position or a distant light's unit direction *towards* the light; intensity (K, 3)
    float32 = color · intensity · 2^exposure; shadowed (K,) int32 0/1; ambient (3,) float32
    (the dome lights' sum, Ia)."""

    kind: np.ndarray
    vector: np.ndarray
    intensity: np.ndarray
    shadowed: np.ndarray
    ambient: np.ndarray
    prim_paths: list[str]

    @property
    def count(self) -> int:
        return len(self.kind)


@dataclasses.dataclass
class Camera:
    """A pinhole or orthographic camera. world_from_camera (4, 4) float64 column convention;
    apertures and focal length in the same unit (only their ratios matter for perspective;
    orthographic apertures are tenths of a scene unit, as in USD)."""

    path: str
    world_from_camera: np.ndarray
    horizontal_aperture: float
    vertical_aperture: float
    focal_length: float
    orthographic: bool = False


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
    notes: list[str] = dataclasses.field(default_factory=list)  # what was decided for the user

    @property
    def extent(self) -> float:
        """Diagonal of the world bounds: the scale ray offsets are measured against."""
        lower, upper = self.bounds
        return float(np.linalg.norm(np.asarray(upper, np.float64) - lower))
