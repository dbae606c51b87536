"""A seeded road network: a jittered grid of junctions joined by straight road segments.

Some grid edges are removed at random (never leaving a dead end or a disconnected part), so the
network has T junctions, crossings and turns of varied angles.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RoadNetwork:
    """nodes: (K,2) float64 junction positions (m); edges: (E,2) int64 node index pairs."""

    nodes: np.ndarray
    edges: np.ndarray

    def neighbors(self, node: int) -> list[int]:
        """Nodes joined to ``node`` by a road, in edge order."""
        out = []
        for a, b in self.edges:
            if a == node:
                out.append(int(b))
            elif b == node:
                out.append(int(a))
        return out

    def segment_distance(self, points_xy: np.ndarray) -> np.ndarray:
        """Distance of each point (N,2) to the nearest road axis: (N,) float64."""
        a = self.nodes[self.edges[:, 0]]
        b = self.nodes[self.edges[:, 1]]
        best = np.full(len(points_xy), np.inf)
        for start in range(0, len(points_xy), 65536):
            p = points_xy[start:start + 65536, None, :]
            ab = b - a
            t = np.clip(((p - a) * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
            d = np.linalg.norm(p - (a + t[..., None] * ab), axis=-1)
            best[start:start + 65536] = d.min(axis=1)
        return best


def _connected(num_nodes: int, edges: list[tuple[int, int]]) -> bool:
    adjacency: list[list[int]] = [[] for _ in range(num_nodes)]
    for a, b in edges:
        adjacency[a].append(b)
        adjacency[b].append(a)
    seen = {0}
    queue = deque([0])
    while queue:
        for n in adjacency[queue.popleft()]:
            if n not in seen:
                seen.add(n)
                queue.append(n)
    return len(seen) == num_nodes


def make_road_network(rng: np.random.Generator, blocks: tuple[int, int], spacing: float,
                      jitter: float, drop_fraction: float) -> RoadNetwork:
    """Jittered grid with (blocks[0]+1) x (blocks[1]+1) junctions ``spacing`` metres apart.

    jitter: max offset (m) of each junction from its grid position; drop_fraction: share of the
    grid's edges to try removing (kept when removal would leave a node of degree < 2 or split the
    network).
    """
    nx, ny = blocks[0] + 1, blocks[1] + 1
    gx, gy = np.meshgrid(np.arange(nx) * spacing, np.arange(ny) * spacing, indexing="ij")
    nodes = np.column_stack([gx.ravel(), gy.ravel()])
    nodes = nodes + rng.uniform(-jitter, jitter, nodes.shape)
    index = np.arange(nx * ny).reshape(nx, ny)
    edges = [(int(index[i, j]), int(index[i + 1, j])) for i in range(nx - 1) for j in range(ny)]
    edges += [(int(index[i, j]), int(index[i, j + 1])) for i in range(nx) for j in range(ny - 1)]
    degree = np.zeros(nx * ny, dtype=int)
    for a, b in edges:
        degree[a] += 1
        degree[b] += 1
    alive = np.ones(len(edges), dtype=bool)
    for k in rng.permutation(len(edges))[: int(drop_fraction * len(edges))]:
        a, b = edges[k]
        if degree[a] <= 2 or degree[b] <= 2:
            continue
        alive[k] = False
        if _connected(nx * ny, [e for e, keep in zip(edges, alive) if keep]):
            degree[a] -= 1
            degree[b] -= 1
        else:
            alive[k] = True
    kept = np.array([e for e, keep in zip(edges, alive) if keep], dtype=np.int64)
    return RoadNetwork(nodes=nodes, edges=kept)
