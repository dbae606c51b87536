"""Scaling: registration time and peak memory against map size.

Maps of growing area are built by tiling: the map of a base pair, plus the maps of other pairs
(distinct places), each moved to its own free slot on a row of tiles so that no two overlap. The
query and its ground truth stay those of the base pair (the base tile is not moved), so every
tiled map is a real, larger registration problem with the same answer. Map area is measured as
the number of occupied 1 m x 1 m ground cells. For each method the time (median of repeats) and
the peak resident memory are fitted against the area, in log-log (slope 1 = linear growth) and
linearly (seconds per m^2, with R^2).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from uppnet.bench.evaluate import BenchPair, PeakMemory
from uppnet.bench.methods import Method
from uppnet_runtime.metrics import is_registered

AREA_CELL = 1.0  # metres: the ground cell of the "occupied map area"


@dataclass(frozen=True)
class ScalingParams:
    """tiles: number of map tiles of each scaling step (ascending).
    repeats: registrations per step (median time reported).
    gap: empty space between tiles (m), larger than any query's reach.
    """

    tiles: tuple[int, ...] = (1, 2, 4)
    repeats: int = 1
    gap: float = 200.0


def occupied_area(points: np.ndarray, cell: float = AREA_CELL) -> float:
    """Occupied ground area (m^2) of (N, 3) points: distinct (x, y) cells of side ``cell``."""
    index = np.floor(points[:, :2] / cell).astype(np.int64)
    return float(np.unique(index, axis=0).shape[0]) * cell * cell


def tiled_map(base: np.ndarray, others: Sequence[np.ndarray], gap: float) -> np.ndarray:
    """(N, 3) float32: ``base`` unchanged and every array of ``others`` moved along +x to a slot
    after the previous tile (a ``gap`` apart)."""
    tiles = [np.asarray(base, dtype=np.float32)]
    right = float(base[:, 0].max())
    for other in others:
        other = np.asarray(other, dtype=np.float32)
        shift = right + gap - float(other[:, 0].min())
        moved = other.copy()
        moved[:, 0] += shift
        moved[:, 1] += float(base[:, 1].mean() - other[:, 1].mean())
        tiles.append(moved)
        right = float(moved[:, 0].max())
    return np.concatenate(tiles, axis=0)


def fit_growth(sizes: Sequence[float], values: Sequence[float]) -> dict | None:
    """Fits of ``values`` against ``sizes``: log-log slope (and intercept), linear slope,
    intercept and R^2. None with fewer than two distinct sizes."""
    x = np.asarray(sizes, dtype=np.float64)
    y = np.asarray(values, dtype=np.float64)
    keep = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
    x, y = x[keep], y[keep]
    if np.unique(x).size < 2:
        return None
    log_slope, log_intercept = np.polyfit(np.log(x), np.log(y), 1)
    slope, intercept = np.polyfit(x, y, 1)
    residual = y - (slope * x + intercept)
    total = np.sum((y - y.mean()) ** 2)
    r2 = float(1.0 - np.sum(residual ** 2) / total) if total > 0 else 1.0
    return {"loglog_slope": float(log_slope), "loglog_intercept": float(log_intercept),
            "linear_slope_per_m2": float(slope), "linear_intercept": float(intercept),
            "linear_r2": r2}


def run_scaling(methods: Sequence[Method], pairs: Sequence[BenchPair],
                params: ScalingParams = ScalingParams(), seed: int = 0,
                progress: bool = True) -> dict:
    """Time and memory of each method on maps of ``params.tiles`` tiles.

    The base pair is ``pairs[0]``; the other tiles are the maps of the following pairs with a
    different map (as many as the largest step needs; steps needing more are skipped).
    Returns {"params", "base_pair", "steps": [...], "methods": {name: {"points", "time_fit",
    "memory_fit"}}}.
    """
    from tqdm import tqdm

    if not pairs:
        return {"params": params.__dict__, "steps": [], "methods": {}}
    base = pairs[0]
    base_map = np.asarray(base.load_map(), dtype=np.float32)
    query = np.asarray(base.load_query(), dtype=np.float32)
    extra_maps: list[np.ndarray] = []
    seen = {base.map_key}
    for pair in pairs[1:]:
        if len(extra_maps) + 1 >= max(params.tiles):
            break
        if pair.map_key not in seen:
            seen.add(pair.map_key)
            extra_maps.append(np.asarray(pair.load_map(), dtype=np.float32))
    steps = [t for t in params.tiles if t - 1 <= len(extra_maps)]
    results: dict[str, dict] = {m.name: {"points": []} for m in methods}
    step_info = []
    with tqdm(total=len(steps) * len(methods) * params.repeats, desc="scaling", unit="run",
              disable=not progress, dynamic_ncols=True) as bar:
        for tiles in steps:
            map_points = tiled_map(base_map, extra_maps[:tiles - 1], params.gap)
            area = occupied_area(map_points)
            step_info.append({"tiles": tiles, "map_points": int(map_points.shape[0]),
                              "map_area_m2": area})
            for method in methods:
                times, peaks, flags = [], [], []
                for repeat in range(params.repeats):
                    with PeakMemory() as memory:
                        start = time.perf_counter()
                        result = method.register(map_points, query, seed + repeat)
                        times.append(time.perf_counter() - start)
                    peaks.append(memory.peak_mb)
                    flags.append(is_registered(result.transformation, base.T))
                    bar.update(1)
                results[method.name]["points"].append({
                    "tiles": tiles, "map_points": int(map_points.shape[0]), "map_area_m2": area,
                    "time_median_s": float(np.median(times)), "times_s": times,
                    "peak_rss_mb": float(np.max(peaks)), "registered": bool(all(flags))})
    for entry in results.values():
        area = [p["map_area_m2"] for p in entry["points"]]
        entry["time_fit"] = fit_growth(area, [p["time_median_s"] for p in entry["points"]])
        entry["memory_fit"] = fit_growth(area, [p["peak_rss_mb"] for p in entry["points"]])
    return {"params": {"tiles": list(params.tiles), "repeats": params.repeats, "gap": params.gap},
            "base_pair": {"index": base.index, "pair_id": base.pair_id}, "steps": step_info,
            "methods": results}


def format_scaling(scaling: dict) -> str:
    """Plain-text scaling table."""
    lines = []
    for method, entry in scaling["methods"].items():
        lines.append(f"== scaling: {method}")
        lines.append(f"{'tiles':>5} {'map pts':>9} {'area m2':>9} {'time s':>8} {'peak MiB':>9} reg")
        for p in entry["points"]:
            lines.append(f"{p['tiles']:>5} {p['map_points']:>9} {p['map_area_m2']:>9.0f} "
                         f"{p['time_median_s']:>8.2f} {p['peak_rss_mb']:>9.0f} {int(p['registered'])}")
        for key in ("time_fit", "memory_fit"):
            fit = entry.get(key)
            if fit:
                lines.append(f"  {key}: log-log slope {fit['loglog_slope']:.2f}, linear "
                             f"{fit['linear_slope_per_m2'] * 1e4:.3g} per 10^4 m^2 "
                             f"(R^2 {fit['linear_r2']:.3f})")
        lines.append("")
    return "\n".join(lines)
