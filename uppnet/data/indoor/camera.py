"""A handheld depth camera (Kinect / PrimeSense class) simulated by ray casting.

Camera frame as in ScanNet and OpenCV: x right, y down, z forward (the viewing direction); a
pixel (u, v) (column, row) looks along ((u - cx) / fx, (v - cy) / fy, 1), and the depth image holds
z, not the range. ``render_depth`` casts one ray per pixel from a camera-to-world pose and applies
what such sensors do (parameters in ``DepthCamera``):

* returns only between ``min_depth`` and ``max_depth`` (0.3-5 m): too close or too far is missing;
* axial noise growing with depth squared: sigma(z) = base + quadratic * (z - offset)^2 (the
  Kinect model of Nguyen et al. 2012: 1.2 mm + 1.9 mm * (z - 0.4 m)^2, about 4 cm at 5 m);
* missing pixels where the surface is seen at a grazing angle (the loss grows from
  ``grazing_start_deg`` to certain at ``grazing_end_deg`` of incidence), on far returns (growing
  as the square of the depth beyond ``far_start`` times the range), on dark surfaces far away
  (``IR_REFLECTIVITY``), on glass and mirrors, at depth discontinuities (the projector's shadow and
  mixed pixels at an object's silhouette), and at random;
* optional random holes (``holes`` ellipses per frame on average, as from sunlight or a
  reflective patch);
* depth quantised to ``depth_unit`` (1 mm, as the 16-bit PNGs of ScanNet hold it).

Every random draw has a fixed size per frame, so a frame's noise depends only on its generator.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from uppnet.data.indoor.materials import IR_REFLECTIVITY, NO_RETURN
from uppnet_runtime.errors import UppnetError


@dataclass(frozen=True)
class DepthCamera:
    width: int = 640
    height: int = 480
    hfov_deg: float = 58.0
    vfov_deg: float = 45.0
    min_depth: float = 0.3
    max_depth: float = 5.0
    noise_base: float = 0.0012
    noise_quadratic: float = 0.0019
    noise_offset: float = 0.4
    grazing_start_deg: float = 70.0
    grazing_end_deg: float = 86.0
    far_start: float = 0.7
    far_dropout: float = 0.4
    dark_dropout: float = 0.6
    edge_jump: float = 0.06            # relative depth step to a neighbour that makes an edge pixel
    edge_dropout: float = 0.5
    random_dropout: float = 0.005
    holes: float = 0.0
    hole_radius_px: tuple[float, float] = (0.01, 0.05)   # as fractions of the image width
    depth_unit: float = 0.001

    def __post_init__(self) -> None:
        if self.width < 2 or self.height < 2:
            raise UppnetError(f"camera resolution must be at least 2 x 2, got {self.width} x {self.height}")
        if not 1.0 < self.hfov_deg < 170.0 or not 1.0 < self.vfov_deg < 170.0:
            raise UppnetError("camera field of view must lie between 1 and 170 degrees")
        if not 0.0 < self.min_depth < self.max_depth:
            raise UppnetError(f"need 0 < min depth < max depth, got {self.min_depth}, {self.max_depth}")
        if self.holes < 0:
            raise UppnetError(f"holes per frame must be >= 0, got {self.holes}")

    @property
    def fx(self) -> float:
        return self.width / 2.0 / np.tan(np.deg2rad(self.hfov_deg) / 2.0)

    @property
    def fy(self) -> float:
        return self.height / 2.0 / np.tan(np.deg2rad(self.vfov_deg) / 2.0)

    @property
    def cx(self) -> float:
        return (self.width - 1) / 2.0

    @property
    def cy(self) -> float:
        return (self.height - 1) / 2.0

    def intrinsics(self) -> np.ndarray:
        """The 4x4 intrinsic matrix as ScanNet writes it (intrinsic_depth.txt)."""
        matrix = np.eye(4)
        matrix[0, 0], matrix[1, 1], matrix[0, 2], matrix[1, 2] = self.fx, self.fy, self.cx, self.cy
        return matrix

    def pixel_rays(self) -> np.ndarray:
        """Per-pixel directions with z = 1, row-major (v, then u): (H*W, 3) float64."""
        u, v = np.meshgrid(np.arange(self.width), np.arange(self.height))
        return np.column_stack([((u - self.cx) / self.fx).ravel(), ((v - self.cy) / self.fy).ravel(),
                                np.ones(u.size)])

    def sigma(self, depth: np.ndarray) -> np.ndarray:
        """Axial noise std (m) at depth ``depth``."""
        return self.noise_base + self.noise_quadratic * (np.asarray(depth) - self.noise_offset) ** 2

    def scaled(self, width: int, height: int) -> "DepthCamera":
        """The same camera at another resolution (same field of view)."""
        return replace(self, width=int(width), height=int(height))


def render_depth(scene, materials: np.ndarray, camera: DepthCamera, pose: np.ndarray, rng: np.random.Generator,
                 threads: int = 1) -> np.ndarray:
    """One depth image (H, W) float32 in metres, 0 where missing, from camera-to-world ``pose`` (4,4).

    scene: an open3d RaycastingScene whose primitive ids index ``materials`` (F,) (IndoorMaterial).
    """
    import open3d as o3d

    local = camera.pixel_rays()
    directions = local @ np.asarray(pose)[:3, :3].T
    rays = np.empty((len(local), 6), dtype=np.float32)
    rays[:, :3] = np.asarray(pose)[:3, 3]
    rays[:, 3:] = directions
    hits = scene.cast_rays(o3d.core.Tensor(rays), nthreads=threads)
    depth = hits["t_hit"].numpy().astype(np.float64)          # t along a z = 1 ray is the depth
    hit = np.isfinite(depth)
    primitive = np.where(hit, hits["primitive_ids"].numpy(), 0).astype(np.int64)
    material = np.asarray(materials)[np.clip(primitive, 0, len(materials) - 1)]
    normal = hits["primitive_normals"].numpy().astype(np.float64)
    cos_incidence = np.abs((normal * directions).sum(1)) / np.linalg.norm(directions, axis=1)
    incidence = np.degrees(np.arccos(np.clip(cos_incidence, 0.0, 1.0)))
    z = np.where(hit, depth, 0.0)

    span = max(camera.grazing_end_deg - camera.grazing_start_deg, 1e-6)
    p_grazing = np.clip((incidence - camera.grazing_start_deg) / span, 0.0, 1.0)
    far = camera.far_start * camera.max_depth
    p_far = camera.far_dropout * np.clip((z - far) / max(camera.max_depth - far, 1e-6), 0.0, 1.0) ** 2
    p_dark = camera.dark_dropout * (1.0 - IR_REFLECTIVITY[material]) * (z / camera.max_depth) ** 2
    p_keep = (1.0 - p_grazing) * (1.0 - p_far) * (1.0 - p_dark) * (1.0 - camera.random_dropout)
    p_keep = np.where(NO_RETURN[material], 0.02, p_keep)
    keep = hit & (z >= camera.min_depth) & (z <= camera.max_depth)
    draws = rng.random(len(z))
    keep &= draws < p_keep

    image = z.reshape(camera.height, camera.width)
    edge = _edges(image, camera.edge_jump).ravel()
    keep &= ~(edge & (rng.random(len(z)) < camera.edge_dropout))
    measured = z + rng.normal(0.0, 1.0, len(z)) * camera.sigma(z)
    keep &= (measured >= camera.min_depth) & (measured <= camera.max_depth)
    out = np.where(keep, np.round(measured / camera.depth_unit) * camera.depth_unit, 0.0)
    out = out.reshape(camera.height, camera.width)
    _punch_holes(out, rng, camera)
    return out.astype(np.float32)


def _edges(image: np.ndarray, jump: float) -> np.ndarray:
    """Pixels (H, W) bool whose depth differs from a 4-neighbour's by more than ``jump`` times
    the nearer of the two (missing neighbours count as far)."""
    far = np.where(image > 0.0, image, 1e3)
    edge = np.zeros(image.shape, dtype=bool)
    for axis in (0, 1):
        a = np.take(far, np.arange(far.shape[axis] - 1), axis=axis)
        b = np.take(far, np.arange(1, far.shape[axis]), axis=axis)
        step = np.abs(a - b) > jump * np.minimum(a, b)
        # the farther pixel of a step is the one the projector's shadow or a mixed return spoils
        first = step & (a >= b)
        second = step & (b > a)
        lead = [slice(None)] * 2
        lead[axis] = slice(0, far.shape[axis] - 1)
        trail = [slice(None)] * 2
        trail[axis] = slice(1, far.shape[axis])
        edge[tuple(lead)] |= first
        edge[tuple(trail)] |= second
    return edge


def _punch_holes(image: np.ndarray, rng: np.random.Generator, camera: DepthCamera) -> None:
    count = int(rng.poisson(camera.holes)) if camera.holes > 0 else 0
    if not count:
        return
    rows, cols = np.mgrid[0:camera.height, 0:camera.width]
    for _ in range(count):
        cu, cv = rng.uniform(0, camera.width), rng.uniform(0, camera.height)
        ru, rv = rng.uniform(*camera.hole_radius_px, 2) * camera.width
        angle = rng.uniform(0.0, np.pi)
        du, dv = cols - cu, rows - cv
        a = (du * np.cos(angle) + dv * np.sin(angle)) / ru
        b = (-du * np.sin(angle) + dv * np.cos(angle)) / rv
        image[a * a + b * b <= 1.0] = 0.0


def backproject(depth: np.ndarray, camera: DepthCamera, max_depth: float | None = None) -> np.ndarray:
    """Points (N,3) float32 in the camera frame of the valid pixels of ``depth`` (H, W), row-major;
    max_depth: keep only pixels at most this deep."""
    depth = np.asarray(depth, dtype=np.float64)
    if depth.shape != (camera.height, camera.width):
        raise UppnetError(f"depth image is {depth.shape[1]} x {depth.shape[0]}, the camera "
                          f"{camera.width} x {camera.height}")
    z = depth.ravel()
    valid = z > 0.0
    if max_depth is not None:
        valid &= z <= max_depth
    rays = camera.pixel_rays()[valid]
    return (rays * z[valid, None]).astype(np.float32)
