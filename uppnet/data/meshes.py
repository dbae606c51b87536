"""Triangle-mesh primitives as plain NumPy arrays, collected into one mesh with per-triangle materials.

Every builder returns ``(vertices (V,3) float64, triangles (F,3) int64)`` in world coordinates;
``MeshBuilder`` concatenates them and remembers the material of each triangle, so the LiDAR
simulator can look up a hit's material from the primitive id open3d returns.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

# The 12 triangles of a unit box whose 8 corners are indexed by bits (x, y, z); outward winding.
_BOX_TRIANGLES = np.array(
    [[0, 2, 3], [0, 3, 1],  # z = 0 (bottom)
     [4, 5, 7], [4, 7, 6],  # z = 1 (top)
     [0, 1, 5], [0, 5, 4],  # y = 0
     [2, 6, 7], [2, 7, 3],  # y = 1
     [0, 4, 6], [0, 6, 2],  # x = 0
     [1, 3, 7], [1, 7, 5]],  # x = 1
    dtype=np.int64)
_BOX_CORNERS = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], dtype=np.float64)


def boxes(centers_xy: np.ndarray, sizes: np.ndarray, z_ranges: np.ndarray,
          yaws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """n upright boxes at once.

    centers_xy: (n,2) footprint centres; sizes: (n,2) footprint (length along yaw, width);
    z_ranges: (n,2) bottom and top heights; yaws: (n,) rotation about z (rad).
    Returns vertices (8n,3) float64 and triangles (12n,3) int64.
    """
    centers_xy, sizes, z_ranges = (np.asarray(a, dtype=np.float64).reshape(-1, 2)
                                   for a in (centers_xy, sizes, z_ranges))
    yaws = np.asarray(yaws, dtype=np.float64).reshape(-1)
    n = len(centers_xy)
    local = (_BOX_CORNERS[None, :, :2] - 0.5) * sizes[:, None, :]  # (n,8,2)
    c, s = np.cos(yaws)[:, None], np.sin(yaws)[:, None]
    x = local[..., 0] * c - local[..., 1] * s + centers_xy[:, None, 0]
    y = local[..., 0] * s + local[..., 1] * c + centers_xy[:, None, 1]
    z = z_ranges[:, None, 0] + _BOX_CORNERS[None, :, 2] * (z_ranges[:, None, 1] - z_ranges[:, None, 0])
    vertices = np.stack([x, y, z], -1).reshape(-1, 3)
    triangles = (_BOX_TRIANGLES[None] + 8 * np.arange(n)[:, None, None]).reshape(-1, 3)
    return vertices, triangles


def cylinder(center_xy: np.ndarray, radius: float, z_range: tuple[float, float],
             segments: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """An upright closed prism with ``segments`` sides approximating a cylinder.

    Returns vertices (2*segments+2, 3) float64 and triangles (4*segments, 3) int64.
    """
    angles = np.arange(segments) * (2.0 * np.pi / segments)
    ring = np.stack([center_xy[0] + radius * np.cos(angles), center_xy[1] + radius * np.sin(angles)], 1)
    bottom = np.column_stack([ring, np.full(segments, z_range[0])])
    top = np.column_stack([ring, np.full(segments, z_range[1])])
    caps = np.array([[center_xy[0], center_xy[1], z_range[0]], [center_xy[0], center_xy[1], z_range[1]]])
    vertices = np.vstack([bottom, top, caps])
    i = np.arange(segments)
    j = (i + 1) % segments
    sides = np.vstack([np.stack([i, j, j + segments], 1), np.stack([i, j + segments, i + segments], 1)])
    bottom_cap = np.stack([np.full(segments, 2 * segments), j, i], 1)
    top_cap = np.stack([np.full(segments, 2 * segments + 1), i + segments, j + segments], 1)
    return vertices, np.vstack([sides, bottom_cap, top_cap]).astype(np.int64)


def _unit_icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit sphere from a subdivided icosahedron: vertices (V,3) float64, triangles (F,3) int64."""
    phi = (1.0 + 5.0 ** 0.5) / 2.0
    v = [[-1, phi, 0], [1, phi, 0], [-1, -phi, 0], [1, -phi, 0], [0, -1, phi], [0, 1, phi],
         [0, -1, -phi], [0, 1, -phi], [phi, 0, -1], [phi, 0, 1], [-phi, 0, -1], [-phi, 0, 1]]
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9],
         [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]
    vertices = [np.array(p, dtype=np.float64) / np.linalg.norm(p) for p in v]
    faces = f
    for _ in range(subdivisions):
        midpoint_index: dict[tuple[int, int], int] = {}

        def midpoint(a: int, b: int) -> int:
            key = (min(a, b), max(a, b))
            if key not in midpoint_index:
                m = vertices[a] + vertices[b]
                vertices.append(m / np.linalg.norm(m))
                midpoint_index[key] = len(vertices) - 1
            return midpoint_index[key]

        new_faces = []
        for a, b, c in faces:
            ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
            new_faces += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        faces = new_faces
    return np.array(vertices), np.array(faces, dtype=np.int64)


_ICOSPHERE = _unit_icosphere(1)


def ellipsoid(center: np.ndarray, radii: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """A low-poly ellipsoid (80 triangles) centred at ``center`` (3,) with semi-axes ``radii``."""
    vertices, triangles = _ICOSPHERE
    return vertices * np.asarray(radii) + np.asarray(center), triangles.copy()


def scattered_triangles(rng: np.random.Generator, points: np.ndarray,
                        size: float) -> tuple[np.ndarray, np.ndarray]:
    """One small, randomly oriented triangle around each of ``points`` (n,3): leaves and twigs.

    Each corner lies ``size`` metres from its point in a random direction, so a cloud of them
    scatters LiDAR returns through a volume like foliage instead of a closed surface.
    Returns vertices (3n,3) float64 and triangles (n,3) int64.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    corners = rng.normal(size=(len(points), 3, 3))
    corners *= size / np.linalg.norm(corners, axis=2, keepdims=True)
    vertices = (points[:, None, :] + corners).reshape(-1, 3)
    return vertices, np.arange(3 * len(points), dtype=np.int64).reshape(-1, 3)


def sample_in_ellipsoids(rng: np.random.Generator, centers: np.ndarray, radii: np.ndarray,
                         counts: np.ndarray) -> np.ndarray:
    """Uniform points inside ellipsoids: centers (n,3), semi-axes radii (n,3), counts (n,) ->
    (sum(counts), 3) float64, the points of ellipsoid 0 first."""
    owner = np.repeat(np.arange(len(centers)), np.asarray(counts, dtype=np.int64))
    direction = rng.normal(size=(len(owner), 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    radius = rng.random(len(owner)) ** (1.0 / 3.0)
    return np.asarray(centers)[owner] + direction * radius[:, None] * np.asarray(radii)[owner]


def sample_in_boxes(rng: np.random.Generator, centers_xy: np.ndarray, sizes: np.ndarray,
                    z_ranges: np.ndarray, yaws: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Uniform points inside upright boxes (arguments as ``boxes`` plus counts (n,)):
    (sum(counts), 3) float64."""
    owner = np.repeat(np.arange(len(centers_xy)), np.asarray(counts, dtype=np.int64))
    u = rng.random((len(owner), 3)) - 0.5
    sizes, z_ranges = np.asarray(sizes)[owner], np.asarray(z_ranges)[owner]
    local_x, local_y = u[:, 0] * sizes[:, 0], u[:, 1] * sizes[:, 1]
    c, s = np.cos(np.asarray(yaws)[owner]), np.sin(np.asarray(yaws)[owner])
    xy = np.asarray(centers_xy)[owner]
    z = z_ranges[:, 0] + (u[:, 2] + 0.5) * (z_ranges[:, 1] - z_ranges[:, 0])
    return np.column_stack([xy[:, 0] + local_x * c - local_y * s, xy[:, 1] + local_x * s + local_y * c, z])


def cylinders(centers_xy: np.ndarray, radii: np.ndarray, z_ranges: np.ndarray,
              segments: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """n upright prisms at once (see ``cylinder``): centers_xy (n,2), radii (n,), z_ranges (n,2).

    Returns vertices (n*(2*segments+2), 3) float64 and triangles (n*4*segments, 3) int64.
    """
    parts = [cylinder(c, float(r), (float(z[0]), float(z[1])), segments)
             for c, r, z in zip(np.asarray(centers_xy).reshape(-1, 2), np.ravel(radii),
                                np.asarray(z_ranges).reshape(-1, 2))]
    if not parts:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    per = len(parts[0][0])
    return (np.vstack([v for v, _ in parts]),
            np.vstack([t + i * per for i, (_, t) in enumerate(parts)]))


def swept_profile(polyline_xy: np.ndarray, profile: np.ndarray,
                  height_at: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Sweep a closed cross-section along a 2D polyline, following the terrain.

    polyline_xy: (K,2) points along the path (K >= 2).
    profile: (P,2) cross-section corners as (lateral offset to the left, height above terrain),
        in order around the section.
    height_at: terrain height function, (n,) x, (n,) y -> (n,) z; every vertex follows it.
    Returns vertices (K*P, 3) float64 and triangles (2*(K-1)*P, 3) int64 (open ends).
    """
    tangent = np.gradient(polyline_xy, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    left = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
    xy = polyline_xy[:, None, :] + profile[None, :, 0, None] * left[:, None, :]  # (K,P,2)
    ground = height_at(xy[..., 0].ravel(), xy[..., 1].ravel()).reshape(xy.shape[:2])
    z = ground + profile[None, :, 1]
    vertices = np.concatenate([xy, z[..., None]], axis=2).reshape(-1, 3)
    k_count, p_count = len(polyline_xy), len(profile)
    k = np.arange(k_count - 1)[:, None]
    p = np.arange(p_count)[None, :]
    a = k * p_count + p
    b = k * p_count + (p + 1) % p_count
    c = a + p_count
    d = b + p_count
    triangles = np.concatenate([np.stack([a, b, d], -1), np.stack([a, d, c], -1)], axis=1)
    return vertices, triangles.reshape(-1, 3).astype(np.int64)


def height_grid(x_range: tuple[float, float], y_range: tuple[float, float], step: float,
                height_at: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """A regular terrain grid: vertices (nx*ny, 3) float64, triangles (2*(nx-1)*(ny-1), 3) int64."""
    xs = np.arange(x_range[0], x_range[1] + 0.5 * step, step)
    ys = np.arange(y_range[0], y_range[1] + 0.5 * step, step)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    vertices = np.column_stack([gx.ravel(), gy.ravel(), height_at(gx.ravel(), gy.ravel())])
    nx, ny = len(xs), len(ys)
    i, j = np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), indexing="ij")
    v00 = (i * ny + j).ravel()
    v10 = v00 + ny
    v01 = v00 + 1
    v11 = v10 + 1
    triangles = np.vstack([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
    return vertices, triangles.astype(np.int64)


@dataclass
class MeshBuilder:
    """Accumulates primitives into one triangle soup with a material id per triangle."""

    _vertices: list = field(default_factory=list)
    _triangles: list = field(default_factory=list)
    _materials: list = field(default_factory=list)
    _count: int = 0

    def add(self, mesh: tuple[np.ndarray, np.ndarray], material: int) -> None:
        vertices, triangles = mesh
        self._vertices.append(vertices)
        self._triangles.append(triangles + self._count)
        self._materials.append(np.full(len(triangles), material, dtype=np.int32))
        self._count += len(vertices)

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Returns vertices (V,3) float32, triangles (F,3) uint32 and materials (F,) int32."""
        return (np.vstack(self._vertices).astype(np.float32),
                np.vstack(self._triangles).astype(np.uint32),
                np.concatenate(self._materials))


def raycasting_scene(vertices: np.ndarray, triangles: np.ndarray):
    """An open3d RaycastingScene holding a mesh ((V, 3) float32 vertices, (T, 3) int32 triangle
    indices) as one geometry: a hit's primitive id is its triangle's index."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(vertices)
    mesh.triangle.indices = o3d.core.Tensor(triangles)
    scene.add_triangles(mesh)
    return scene
