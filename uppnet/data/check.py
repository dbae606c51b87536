"""Ground-truth check of a pair index: every query moved by its T must lie on its map.

A pair passes when the median nearest-map-point distance of the moved query is below
``max_median`` both over all query points and over its structure points (points more than
``structure_height`` above the lowest 5% of the scan, i.e. off the ground). The second median
catches transforms that slide the scan along the road, which ground points alone would not notice.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from uppnet.data.pairs import PairRecord, load_pairs
from uppnet_runtime.se3 import transform_points


@dataclass(frozen=True)
class PairCheck:
    """Result of one pair: medians in metres (all points, structure points) and the verdict."""

    query: str
    median_all: float
    median_structure: float
    passed: bool


def alignment_medians(map_points: np.ndarray, query_points: np.ndarray, transform: np.ndarray,
                      structure_height: float = 0.5, map_tree: cKDTree | None = None) -> tuple[float, float]:
    """Median NN distance (all, structure) of query (M,3) moved by transform (4,4) onto map (N,3)."""
    tree = map_tree if map_tree is not None else cKDTree(map_points)
    distance, _ = tree.query(transform_points(transform, query_points))
    ground = np.percentile(query_points[:, 2], 5.0)
    structure = query_points[:, 2] > ground + structure_height
    median_structure = float(np.median(distance[structure])) if structure.any() else float("inf")
    return float(np.median(distance)), median_structure


def check_pair(record: PairRecord, max_median: float = 0.2, map_tree: cKDTree | None = None) -> PairCheck:
    """Check one pair of an index."""
    all_points, structure = alignment_medians(record.load_map(), record.load_query(), record.T,
                                              map_tree=map_tree)
    return PairCheck(str(record.query), all_points, structure, all_points < max_median and structure < max_median)


@dataclass(frozen=True)
class CheckReport:
    index: Path
    checks: tuple[PairCheck, ...]
    max_median: float

    @property
    def all_passed(self) -> bool:
        return all(c.passed for c in self.checks)

    def summary(self) -> str:
        medians = np.array([[c.median_all, c.median_structure] for c in self.checks])
        failed = [c for c in self.checks if not c.passed]
        text = (f"{self.index}: {len(self.checks) - len(failed)}/{len(self.checks)} pairs pass "
                f"(median NN < {self.max_median} m); worst medians all {medians[:, 0].max():.3f} m, "
                f"structure {medians[:, 1].max():.3f} m")
        return text + "".join(f"\nFAILED {c.query}: {c.median_all:.3f} / {c.median_structure:.3f} m" for c in failed)


def check_index(index_path: str | Path, max_median: float = 0.2, progress: bool = True) -> CheckReport:
    """Check every pair of ``index_path`` (maps are loaded once per map file)."""
    records = load_pairs(index_path)
    checks, trees = [], {}
    for record in tqdm(records, desc="check", unit="pair", disable=not progress):
        if record.map not in trees:
            trees = {record.map: cKDTree(record.load_map())}
        checks.append(check_pair(record, max_median, trees[record.map]))
    return CheckReport(Path(index_path), tuple(checks), max_median)
