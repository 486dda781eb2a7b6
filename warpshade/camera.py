"""Camera rays (docs/contract.md, "Pixels and camera rays").

Pixel (i, j), row 0 at the top, sub-pixel position (sx, sy) in [0, 1)²:
ndc x = 2(i + sx)/W − 1, y = 1 − 2(j + sy)/H. Perspective: direction
(x·hAperture/2/f, y·vAperture/2/f, −1) from the camera origin; orthographic: direction (0, 0, −1)
from (x·hAperture/20, y·vAperture/20, 0). Then the camera's world transform; unit direction.
The ray's valid range (t_min, t_max) is where clippingRange and clippingPlanes let it see.

On the host: the kernel's `CameraData`, and the camera's matrices as OpenEXR headers carry them
(`camera_matrices`, written by `film.exr_attributes`).
"""
from __future__ import annotations

import numpy as np
import warp as wp

from .lights import UNBOUNDED
from .runtime import DEVICE
from .scene import Camera, Scene

# USD gives orthographic apertures in tenths of a scene unit.
ORTHO_APERTURE_UNIT = 0.1


@wp.struct
class CameraData:
    world_from_camera: wp.mat44
    half_width: float   # camera-space x extent at ndc x = 1 (per unit depth, or in units)
    half_height: float
    center_x: float     # the window's centre (the aperture offsets), in the same measure
    center_y: float
    orthographic: int
    near: float         # clippingRange, depths along the view axis (camera space)
    far: float
    planes: wp.array(dtype=wp.vec4)  # clippingPlanes (camera space), usually none


@wp.struct
class Ray:
    origin: wp.vec3
    direction: wp.vec3  # unit length
    t_min: float        # the valid range along the ray: hits at t_min ≤ t < t_max count
    t_max: float


@wp.func
def camera_ray(cam: CameraData, x_ndc: float, y_ndc: float) -> Ray:
    ray = Ray()
    if cam.orthographic != 0:
        origin = wp.vec3(x_ndc * cam.half_width + cam.center_x,
                         y_ndc * cam.half_height + cam.center_y, 0.0)
        direction = wp.vec3(0.0, 0.0, -1.0)
    else:
        origin = wp.vec3(0.0, 0.0, 0.0)
        direction = wp.vec3(x_ndc * cam.half_width + cam.center_x,
                            y_ndc * cam.half_height + cam.center_y, -1.0)
    world_direction = wp.transform_vector(cam.world_from_camera, direction)
    ray.origin = wp.transform_point(cam.world_from_camera, origin)
    ray.direction = wp.normalize(world_direction)
    # Clipping: the camera-space point origin + s·direction is at depth s (direction.z = −1),
    # and at t = s·|world direction| along the unit world ray.
    scale = wp.length(world_direction)
    ray.t_min = cam.near * scale
    ray.t_max = cam.far * scale
    for k in range(cam.planes.shape[0]):
        # Plane k keeps f(s) = (n·origin + d) + s·(n·direction) ≥ 0: a half-line in s.
        plane = cam.planes[k]
        n = wp.vec3(plane[0], plane[1], plane[2])
        at_origin = wp.dot(n, origin) + plane[3]
        slope = wp.dot(n, direction)
        if slope > 0.0:
            ray.t_min = wp.max(ray.t_min, -at_origin / slope * scale)
        elif slope < 0.0:
            ray.t_max = wp.min(ray.t_max, -at_origin / slope * scale)
        elif at_origin < 0.0:
            ray.t_max = 0.0  # parallel to the plane, on its clipped side
    return ray


@wp.func
def pixel_ray(cam: CameraData, width: int, height: int, i: int, j: int, sx: float,
              sy: float) -> Ray:
    """The camera ray through pixel (i, j) of a width × height image (row 0 at the top) at
    sub-pixel position (sx, sy) in [0, 1)²: every camera ray of a frame is made here."""
    x_ndc = 2.0 * (float(i) + sx) / float(width) - 1.0
    y_ndc = 1.0 - 2.0 * (float(j) + sy) / float(height)
    return camera_ray(cam, x_ndc, y_ndc)


def camera_data(camera: Camera) -> CameraData:
    data = CameraData()
    data.world_from_camera = wp.mat44(*np.asarray(camera.world_from_camera, np.float32).ravel())
    scale = ORTHO_APERTURE_UNIT if camera.orthographic else 1.0 / camera.focal_length
    data.half_width = camera.horizontal_aperture * scale / 2.0
    data.half_height = camera.vertical_aperture * scale / 2.0
    data.center_x = camera.horizontal_aperture_offset * scale
    data.center_y = camera.vertical_aperture_offset * scale
    data.orthographic = int(camera.orthographic)
    near, far = camera.clipping_range
    data.near = near
    data.far = min(far, UNBOUNDED)  # an infinite far plane: the renderer's unbounded ray
    data.planes = wp.array(np.asarray(camera.clipping_planes, np.float32).reshape(-1, 4),
                           dtype=wp.vec4, device=DEVICE)
    return data


def camera_matrices(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """OpenEXR's worldToCamera and worldToNDC (Imath row-vector convention, p' = p·M).

    Camera space is USD's (looking down −Z, +Y up). NDC is warpshade's pixel mapping: after the
    divide by w, x and y run from −1 to 1 across the image (y up), as in docs/contract.md."""
    cam = scene.camera
    world_from_camera = cam.world_from_camera.copy()
    world_from_camera[:3, 3] += scene.origin
    camera_from_world = np.linalg.inv(world_from_camera)
    # x_ndc = (x − cx) / (hAperture/2) on the window plane (z = −1 for perspective, the
    # camera's xy plane for orthographic), cx the horizontal aperture offset; y likewise.
    h, v = cam.horizontal_aperture, cam.vertical_aperture
    cx, cy = cam.horizontal_aperture_offset, cam.vertical_aperture_offset
    if cam.orthographic:
        projection = np.diag([20.0 / h, 20.0 / v, 0.0, 1.0])
        projection[0, 3] = -2.0 * cx / h
        projection[1, 3] = -2.0 * cy / v
        projection[2, 3] = 1.0
    else:
        projection = np.zeros((4, 4))
        projection[0, 0] = 2.0 * cam.focal_length / h
        projection[1, 1] = 2.0 * cam.focal_length / v
        projection[0, 2] = 2.0 * cx / h
        projection[1, 2] = 2.0 * cy / v
        projection[2, 3] = 1.0
        projection[3, 2] = -1.0
    # C order: OpenEXR reads the array's memory as rows.
    return (np.ascontiguousarray(camera_from_world.T, dtype=np.float32),
            np.ascontiguousarray((projection @ camera_from_world).T, dtype=np.float32))
