"""Kernel point dispositions for rigid KPConv, from a seeded repulsion optimisation.

One kernel point sits at the centre; the other K - 1 start at seeded random positions in the unit
ball and move by gradient descent on the energy

    E = sum_{i < j} 1 / |k_i - k_j|   +   (attraction / 2) sum_i |k_i|^2

(mutual repulsion, plus a weak pull towards the centre so the points do not all settle on the
sphere), with every point projected back into the unit ball after each step. The centre point
stays fixed. Finally the disposition is scaled so its farthest point lies on the unit sphere.
NumPy float64 throughout; the same seed gives the same points.
"""

from __future__ import annotations

import numpy as np

from uppnet_runtime.errors import UppnetError


def optimise_kernel_points(num_points: int, seed: int = 0, iterations: int = 500,
                           attraction: float = 1.0, step: float = 0.02) -> np.ndarray:
    """Kernel points in the unit ball.

    Args:
        num_points: K >= 1 (K = 1 gives only the centre).
        seed: seed of the random start.
        iterations: gradient steps.
        attraction: weight of the pull towards the centre (relative to the repulsion).
        step: largest displacement of a point per step (the gradient is clipped to it).

    Returns:
        (K, 3) float64; row 0 is the origin, the farthest point has norm 1.
    """
    if num_points < 1:
        raise UppnetError(f"kernel points: need at least one point, got {num_points}")
    rng = np.random.default_rng(seed)
    points = np.zeros((num_points, 3))
    if num_points == 1:
        return points
    start = rng.normal(size=(num_points - 1, 3))
    radii = rng.uniform(0.5, 1.0, size=(num_points - 1, 1))
    points[1:] = start / np.linalg.norm(start, axis=1, keepdims=True) * radii
    for iteration in range(iterations):
        offsets = points[:, None, :] - points[None, :, :]              # (K, K, 3)
        distances = np.linalg.norm(offsets, axis=2)
        np.fill_diagonal(distances, np.inf)
        repulsion = (offsets / distances[:, :, None] ** 3).sum(axis=1)  # -dE/dk of the 1/d terms
        gradient = attraction * points - repulsion
        norms = np.linalg.norm(gradient, axis=1, keepdims=True)
        decay = 1.0 - iteration / iterations
        move = -gradient / np.maximum(norms, 1e-12) * np.minimum(norms, 1.0) * step * decay
        move[0] = 0.0
        points = points + move
        lengths = np.linalg.norm(points, axis=1, keepdims=True)
        points = np.where(lengths > 1.0, points / np.maximum(lengths, 1e-12), points)
    points[1:] /= np.linalg.norm(points[1:], axis=1).max()
    return points
