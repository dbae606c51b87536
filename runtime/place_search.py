"""Dense top-down search for a small scan: every cell and every yaw of the map's raster.

A scan that sees 10-20 m fills only the inner rings of the polar place descriptor
(``uppnet_runtime.places``), so the polar score ties most places and the few it passes to the
alignment are mostly look-alikes (``scripts/compare_small_scan_ranking.py``). For such a scan the
alignment score itself is cheap to evaluate everywhere: it is a correlation of the map's
structure raster with a kernel made of the query's cells, one kernel per yaw, computed by FFT.

For yaw theta, a query structure cell at offset (u, v) cells from its sensor adds
``1 / K`` at kernel offset round(R(theta) (u, v)) and a free-ground cell ``-free_weight / F``
(K, F: the query's structure and free-ground cell counts); the correlation of the kernel with
the map's structure raster at cell (a, b) is then exactly ``align_on``'s score of a sensor at
the centre of cell (a, b) turned by theta, with no shift (a test checks it). The best yaw per
cell is kept, the sensor is allowed only where a place could stand (within ``align_reach`` of a
map place), and the best local maxima, at least ``place_stride`` apart, become the candidate
places that the usual alignment then refines (``MapPlaces.best_aligned``).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["DenseSearch", "dense_candidates", "query_kernel_offsets", "uses_dense_search"]


def uses_dense_search(query_structure_xy: np.ndarray, raster_shape: tuple[int, int],
                      config) -> bool:
    """Whether a query of structure cells (K, 2) (offsets from its sensor, model units) is
    searched densely on a map raster of ``raster_shape`` under ``config`` (a PlaceConfig): it
    is small (the ``dense_radius_quantile`` of its structure cells' distances within
    ``dense_query_radius``) and the map's raster is within ``dense_max_cells`` (the search's
    cost grows with both)."""
    if config.dense_query_radius <= 0 or query_structure_xy.shape[0] == 0:
        return False
    if raster_shape[0] * raster_shape[1] > config.dense_max_cells:
        return False
    distance = np.hypot(query_structure_xy[:, 0], query_structure_xy[:, 1])
    return float(np.quantile(distance, config.dense_radius_quantile)) <= config.dense_query_radius


def query_kernel_offsets(cells_xy: np.ndarray, yaw: float, cell: float) -> np.ndarray:
    """(K, 2) int64 raster offsets of query cells (K, 2) (model units from the sensor) turned
    by ``yaw``, as ``align_on`` looks them up from a sensor at a cell's centre."""
    c, s = math.cos(yaw), math.sin(yaw)
    u, v = cells_xy[:, 0] / cell, cells_xy[:, 1] / cell
    return np.stack([np.floor(c * u - s * v + 0.5), np.floor(s * u + c * v + 0.5)],
                    axis=1).astype(np.int64)


class DenseSearch:
    """The FFT of one map's structure raster (H, W) bool, padded for queries of up to
    ``reach_cells`` cells, and the cells a sensor may stand on (``allowed`` (H, W) bool)."""

    def __init__(self, structure: np.ndarray, allowed: np.ndarray, reach_cells: int):
        from scipy import fft

        height, width = structure.shape
        self.shape = (height, width)
        self.size = (fft.next_fast_len(height + reach_cells + 1),
                     fft.next_fast_len(width + reach_cells + 1))
        self.reach_cells = int(reach_cells)
        self.spectrum = fft.rfft2(np.asarray(structure, dtype=np.float32), s=self.size)
        self.allowed = np.asarray(allowed, dtype=bool)

    def scores(self, terms: list[tuple[np.ndarray, float]], yaws: np.ndarray, cell: float,
               threads: int = 1, batch: int = 16) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) float32 best score over ``yaws`` (Y,) rad of a sensor at each cell's centre,
        and (H, W) int64 the index of the best yaw; ``terms``: (cells (K, 2) model units,
        weight per cell) pairs (the query's structure and free ground)."""
        from scipy import fft

        height, width = self.shape
        best = np.full(self.shape, -np.inf, dtype=np.float32)
        best_yaw = np.zeros(self.shape, dtype=np.int64)
        for start in range(0, yaws.size, batch):
            chunk = yaws[start:start + batch]
            kernels = np.zeros((chunk.size,) + self.size, dtype=np.float32)
            for b, yaw in enumerate(chunk):
                for cells_xy, weight in terms:
                    offsets = query_kernel_offsets(cells_xy, float(yaw), cell)
                    np.add.at(kernels[b], (offsets[:, 0] % self.size[0],
                                           offsets[:, 1] % self.size[1]), weight)
            # correlation: sum_d kernel[d] structure[x + d] = irfft(S conj(K))
            product = self.spectrum[None] * np.conj(fft.rfft2(kernels, workers=threads))
            values = fft.irfft2(product, s=self.size, workers=threads)[:, :height, :width]
            chunk_best = values.argmax(axis=0)
            chunk_value = np.take_along_axis(values, chunk_best[None], axis=0)[0]
            better = chunk_value > best
            best[better] = chunk_value[better]
            best_yaw[better] = start + chunk_best[better]
        best[~self.allowed] = -np.inf
        return best, best_yaw


def dense_candidates(best: np.ndarray, count: int, separation: int) -> np.ndarray:
    """(M, 2) int64 raster cells of the ``count`` best local maxima of ``best`` (H, W) (-inf:
    not allowed), each the best within ``separation`` cells (Chebyshev) of it, best first."""
    from scipy.ndimage import maximum_filter

    finite = np.isfinite(best)
    if not finite.any() or count <= 0:
        return np.zeros((0, 2), dtype=np.int64)
    filled = np.where(finite, best, np.float32(-1e30))
    peaks = finite & (filled >= maximum_filter(filled, size=2 * separation + 1,
                                               mode="constant", cval=-1e30))
    cells = np.argwhere(peaks)
    order = np.argsort(-filled[peaks], kind="stable")
    chosen: list[np.ndarray] = []
    for cell in cells[order]:                    # plateaus give neighbouring peaks: keep one
        if all(np.max(np.abs(cell - other)) > separation for other in chosen):
            chosen.append(cell)
            if len(chosen) == count:
                break
    return np.asarray(chosen, dtype=np.int64).reshape(-1, 2)
