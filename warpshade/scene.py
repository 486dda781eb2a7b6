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
    flat: bool  # every face is flat shaded (no normal interpolation needed)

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
class Materials:
    """Phong coefficients per material: ambient, diffuse, specular (M, 3) float32 (RGB) and
    shininess (M,) float32. Index 0 is never special; every gprim names its own row."""

    ambient: np.ndarray
    diffuse: np.ndarray
    specular: np.ndarray
    shininess: np.ndarray

    @property
    def has_specular(self) -> bool:
        return bool(np.any(self.specular != 0.0))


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
    notes: list[str] = dataclasses.field(default_factory=list)  # what was decided for the user

    @property
    def extent(self) -> float:
        """Diagonal of the world bounds: the scale ray offsets are measured against."""
        lower, upper = self.bounds
        return float(np.linalg.norm(np.asarray(upper, np.float64) - lower))
