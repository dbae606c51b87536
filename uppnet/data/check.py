"""Ground-truth check of a pair index: every query moved by its T must lie on its map.

A pair passes when the median nearest-map-point distance of the moved query is below
``max_median`` both over all query points and over its structure points (points more than
``structure_height`` above the lowest 5% of the moved scan in the map's z-up frame, i.e. off the
ground; a scan in a camera frame is split the same way). The second median
catches transforms that slide the scan along the road, which ground points alone would not notice.
Only the query points the map covers count: those whose 2 m ground-plane column holds map points and
that lie at most ``coverage_margin`` above the highest of them. A query from another sensor (a
VLP-16 looking 15 deg up, on a map of HDL-64E scans that look 2 deg up) sees tree tops and upper
facades that are in no map; a pair also fails when less than ``min_covered`` of the query is covered
(a T that moves the scan off the map).

Negative pairs (``"negative": true``, no T) are verified instead: both clouds must load and hold
points, and a negative with a ``T_reference`` (the true relative pose of a far query of the same
sequence) must overlap its map at most ``max_negative_overlap`` under it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from uppnet.data.pairs import PairRecord, load_pairs
from uppnet_runtime.se3 import transform_points

MAX_NEGATIVE_OVERLAP = 0.05


@dataclass(frozen=True)
class CoverageConfig:
    """cell: ground-plane column size (m); margin: metres above the column's highest map point
    that still count as covered; min_covered: least covered share of the query for a pass."""

    cell: float = 2.0
    margin: float = 0.5
    min_covered: float = 0.5


def covered_by_map(map_points: np.ndarray, moved_query: np.ndarray, config: CoverageConfig = CoverageConfig()) -> np.ndarray:
    """(M,) bool: which moved query points (M,3) the map (N,3) covers (see the module docstring)."""
    def keys(points: np.ndarray) -> np.ndarray:
        cells = np.floor(points[:, :2] / config.cell).astype(np.int64)
        return cells[:, 0] * (1 << 32) + cells[:, 1]

    columns, column_of = np.unique(keys(map_points), return_inverse=True)
    top = np.full(len(columns), -np.inf)
    np.maximum.at(top, column_of.ravel(), map_points[:, 2].astype(np.float64))
    query_keys = keys(moved_query)
    slot = np.clip(np.searchsorted(columns, query_keys), 0, len(columns) - 1)
    return (columns[slot] == query_keys) & (moved_query[:, 2] <= top[slot] + config.margin)


@dataclass(frozen=True)
class PairCheck:
    """Result of one pair: medians in metres (all points, structure points) and the verdict; for a
    negative pair the medians are nan and ``overlap`` is its overlap under ``T_reference`` (nan
    when it has none)."""

    query: str
    median_all: float
    median_structure: float
    passed: bool
    negative: bool = False
    overlap: float = float("nan")
    covered: float = float("nan")


def alignment_medians(map_points: np.ndarray, query_points: np.ndarray, transform: np.ndarray,
                      structure_height: float = 0.5, map_tree: cKDTree | None = None,
                      coverage: CoverageConfig | None = None) -> tuple[float, float]:
    """Median NN distance (all, structure) of query (M,3) moved by transform (4,4) onto map (N,3).

    coverage: count only the query points the map covers (``covered_by_map``); None: all points.
    """
    tree = map_tree if map_tree is not None else cKDTree(map_points)
    moved = transform_points(transform, query_points)
    # heights in the map's frame (z up), so a query in a camera frame (any orientation) is
    # split into ground and structure like a levelled LiDAR scan
    ground = np.percentile(moved[:, 2], 5.0)
    structure = moved[:, 2] > ground + structure_height
    if coverage is not None:
        covered = covered_by_map(map_points, moved, coverage)
        moved, structure = moved[covered], structure[covered]
        if not len(moved):
            return float("inf"), float("inf")
    distance, _ = tree.query(moved)
    median_structure = float(np.median(distance[structure])) if structure.any() else float("inf")
    return float(np.median(distance)), median_structure


def check_pair(record: PairRecord, max_median: float = 0.2, map_tree: cKDTree | None = None,
               coverage: CoverageConfig = CoverageConfig()) -> PairCheck:
    """Check one pair of an index (medians over the query points its map covers)."""
    map_points, query = record.load_map(), record.load_query()
    covered = float(np.mean(covered_by_map(map_points, transform_points(record.T, query), coverage)))
    all_points, structure = alignment_medians(map_points, query, record.T, map_tree=map_tree, coverage=coverage)
    passed = all_points < max_median and structure < max_median and covered >= coverage.min_covered
    return PairCheck(str(record.query), all_points, structure, passed, covered=covered)


def check_negative(record: PairRecord, map_tree: cKDTree, max_overlap: float = MAX_NEGATIVE_OVERLAP) -> PairCheck:
    """Verify one negative pair: both clouds hold points; overlap under ``T_reference`` (if any)
    at most ``max_overlap`` (query voxelised at the map voxel, map point within 1 m)."""
    from uppnet.data.negatives import NegativeConfig, overlap_under

    query = record.load_query()
    overlap = float("nan")
    passed = len(query) > 0 and map_tree.n > 0
    if passed and record.extra.get("T_reference") is not None:
        reference = np.asarray(record.extra["T_reference"], dtype=np.float64)
        overlap = overlap_under(map_tree, query, reference, float(record.extra.get("map_voxel", 0.2)),
                                NegativeConfig().overlap_radius)
        passed = overlap <= max_overlap
    return PairCheck(str(record.query), float("nan"), float("nan"), passed, negative=True, overlap=overlap)


@dataclass(frozen=True)
class CheckReport:
    index: Path
    checks: tuple[PairCheck, ...]
    max_median: float

    @property
    def all_passed(self) -> bool:
        return all(c.passed for c in self.checks)

    def summary(self) -> str:
        positives = [c for c in self.checks if not c.negative]
        negatives = [c for c in self.checks if c.negative]
        parts = []
        if positives:
            medians = np.array([[c.median_all, c.median_structure] for c in positives])
            passed = sum(c.passed for c in positives)
            covered = min(c.covered for c in positives)
            parts.append(f"{passed}/{len(positives)} pairs pass (median NN < {self.max_median} m); worst medians "
                         f"all {medians[:, 0].max():.3f} m, structure {medians[:, 1].max():.3f} m; least covered "
                         f"{100 * covered:.0f}%")
        if negatives:
            overlaps = [c.overlap for c in negatives if np.isfinite(c.overlap)]
            worst = f", worst overlap under the reference pose {max(overlaps):.3f}" if overlaps else ""
            parts.append(f"{sum(c.passed for c in negatives)}/{len(negatives)} negatives verified{worst}")
        failed = "".join(f"\nFAILED {c.query}: " + (f"negative, overlap {c.overlap:.3f}" if c.negative else
                                                    f"{c.median_all:.3f} / {c.median_structure:.3f} m, "
                                                    f"{100 * c.covered:.0f}% covered")
                         for c in self.checks if not c.passed)
        return f"{self.index}: " + "; ".join(parts) + failed


def check_index(index_path: str | Path, max_median: float = 0.2, progress: bool = True,
                max_negative_overlap: float = MAX_NEGATIVE_OVERLAP) -> CheckReport:
    """Check every pair of ``index_path`` (maps are loaded once per run of pairs sharing a map)."""
    records = load_pairs(index_path)
    checks, trees = [], {}
    for record in tqdm(records, desc="check", unit="pair", disable=not progress):
        if record.map not in trees:
            trees = {record.map: cKDTree(record.load_map())}
        if record.negative:
            checks.append(check_negative(record, trees[record.map], max_negative_overlap))
        else:
            checks.append(check_pair(record, max_median, trees[record.map]))
    return CheckReport(Path(index_path), tuple(checks), max_median)
