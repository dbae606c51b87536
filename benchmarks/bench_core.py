"""Core benchmark of the torch-free runtime: geometry, matching and pose stages on fixed inputs.

Stages (all inputs synthetic and seeded, so every machine times the same work):
  voxel_subsample    1,000,000 points uniform in 200 x 200 x 10 m, voxel 1.0 m
  radius_neighbors   the subsampled cloud against itself, radius 2.5 m, limit 32
  log_sinkhorn       8 x 300 x 300 float32 scores, 100 iterations
  structured_filter  2,000 correspondences (30% inliers; 35% repeated structure at
                     -12/-6/+6/+12 m along x; 35% random), coherence rule, tau 1 m
  ransac_rigid       5,000 correspondences, 95% outliers, default RansacCriteria
  ransac_scored      the same with matching scores that favour the inliers (inliers uniform in
                     [0.2, 1], outliers in [0, 0.6]): minimal sets drawn by score
  structured_4000    4,000 correspondences drawn as for structured_filter (the runtime's
                     largest set per level), one worker and --threads workers (rows
                     structured_4000_w1 / _wN), against the float64 two-``cdist`` computation the
                     runtime used before (structured_4000_cdist64; checks: kept masks equal)
  patch_sinkhorn     1,740 point-patch pairs (32 x 32 float32 scores, prefix masks of 1-32 valid
                     rows / columns), the matching stages' criteria (tolerance, at most 100,
                     cropped); the checks give the fixed 100 uncropped iterations' median too

Each stage runs ``--repeats`` times; the table gives the median and the minimum wall time. The JSON
(default results/bench_core-<host>.json) holds machine info, the git commit, the settings, the
timings and a few check values (point counts, recovered pose errors) that show the work was real.

Usage: python benchmarks/bench_core.py [--threads 1] [--repeats 5] [--output PATH]
"""

from __future__ import annotations

import argparse
import os
import sys


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="threads for BLAS/OpenMP and cKDTree (default 1)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per stage (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic inputs (default 0)")
    parser.add_argument("--output", default=None, help="JSON path (default results/bench_core-<host>.json)")
    return parser.parse_args(argv)


ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None:
    # Thread pools are sized when numpy / scipy load: pin them before the imports below.
    for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
        os.environ[_name] = str(ARGS.threads)

import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
from dataclasses import asdict, dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from scipy.spatial.distance import cdist  # noqa: E402

from uppnet_runtime.correspondences import CompatibilityCriteria, structured_filter  # noqa: E402
from uppnet_runtime.matches import MatchingCriteria  # noqa: E402
from uppnet_runtime.provenance import git_commit, machine_info  # noqa: E402
from uppnet_runtime.neighbors import radius_neighbors  # noqa: E402
from uppnet_runtime.ransac import RansacCriteria, ransac_rigid  # noqa: E402
from uppnet_runtime.sinkhorn import SinkhornCriteria, log_sinkhorn  # noqa: E402
from uppnet_runtime.subsample import voxel_subsample  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class BenchSettings:
    """The fixed workload (change it only together with the numbers it produced)."""

    cloud_points: int = 1_000_000
    cloud_extent: tuple[float, float, float] = (200.0, 200.0, 10.0)
    voxel: float = 1.0
    neighbor_radius: float = 2.5
    neighbor_limit: int = 32
    sinkhorn_batch: int = 8
    sinkhorn_size: int = 300
    sinkhorn_iterations: int = 100
    sinkhorn_slack: float = 1.0
    patch_pairs: int = 1740
    patch_size: int = 32
    patch_score_scale: float = 2.0
    filter_correspondences: int = 2000
    filter_inlier_fraction: float = 0.3
    filter_repeat_shift: float = 6.0
    filter_tau: float = 1.0
    filter_large_correspondences: int = 4000
    ransac_correspondences: int = 5000
    ransac_outlier_fraction: float = 0.95
    correspondence_extent: tuple[float, float, float] = (60.0, 60.0, 5.0)
    correspondence_noise: float = 0.025
    inlier_score_range: tuple[float, float] = (0.2, 1.0)
    outlier_score_range: tuple[float, float] = (0.0, 0.6)


def rotation_about_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def synthetic_correspondences(rng: np.random.Generator, count: int, inlier_fraction: float,
                              repeat_shifts: np.ndarray, settings: BenchSettings):
    """src (K, 3), dst (K, 3), T (4, 4). The first round(K * inlier_fraction) are inliers (T p +
    noise). With repeat shifts, half of the outliers match shifted copies of the scene (repeated
    structure, cycling through the shifts) and half match random scene points; without, all
    outliers are random."""
    extent = np.asarray(settings.correspondence_extent)
    rotation, translation = rotation_about_z(rng.uniform(-np.pi, np.pi)), rng.uniform(-20.0, 20.0, 3)
    src = rng.uniform(0.0, 1.0, size=(count, 3)) * extent
    matched = src.copy()
    num_inliers = round(count * inlier_fraction)
    outliers = np.arange(num_inliers, count)
    num_repeated = len(outliers) // 2 if len(repeat_shifts) else 0
    repeated, random = outliers[:num_repeated], outliers[num_repeated:]
    if num_repeated:
        matched[repeated] += repeat_shifts[np.arange(num_repeated) % len(repeat_shifts)]
    matched[random] = rng.uniform(0.0, 1.0, size=(len(random), 3)) * extent
    dst = matched @ rotation.T + translation + rng.normal(0.0, settings.correspondence_noise, size=(count, 3))
    transform = np.eye(4)
    transform[:3, :3], transform[:3, 3] = rotation, translation
    return src, dst, transform


def _true_inliers(src: np.ndarray, dst: np.ndarray, transform: np.ndarray,
                  threshold: float) -> np.ndarray:
    """(K,) bool: |T src - dst| < threshold under the true transform."""
    residual = src @ transform[:3, :3].T + transform[:3, 3] - dst
    return np.linalg.norm(residual, axis=1) < threshold


def _pose_checks(result, expected: np.ndarray) -> dict:
    """Hypotheses drawn, inliers and the pose errors of a RansacResult against the truth."""
    cosine = (np.trace(result.transformation[:3, :3].T @ expected[:3, :3]) - 1.0) / 2.0
    return {"iterations": result.iterations, "inlier_count": result.inlier_count,
            "rotation_error_deg": float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))),
            "translation_error_m": float(np.linalg.norm(result.transformation[:3, 3] -
                                                        expected[:3, 3]))}


def time_stage(function, repeats: int) -> tuple[list[float], object]:
    seconds, output = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        output = function()
        seconds.append(time.perf_counter() - start)
    return seconds, output


def run(args: argparse.Namespace) -> dict:
    settings = BenchSettings()
    rng = np.random.default_rng(args.seed)
    stages: dict[str, dict] = {}

    cloud = (rng.uniform(0.0, 1.0, size=(settings.cloud_points, 3)) * np.asarray(settings.cloud_extent)).astype(np.float32)
    seconds, level0 = time_stage(lambda: voxel_subsample(cloud, settings.voxel), args.repeats)
    stages["voxel_subsample"] = {"seconds": seconds, "checks": {"input_points": len(cloud),
                                                                "output_points": len(level0)}}

    seconds, neighbors = time_stage(
        lambda: radius_neighbors(level0, level0, settings.neighbor_radius, settings.neighbor_limit,
                                 workers=args.threads), args.repeats)
    filled = neighbors < len(level0)
    stages["radius_neighbors"] = {"seconds": seconds, "checks": {
        "queries": len(level0), "mean_neighbors": float(filled.sum(axis=1).mean()),
        "full_rows_fraction": float(filled.all(axis=1).mean())}}

    scores = rng.normal(size=(settings.sinkhorn_batch, settings.sinkhorn_size, settings.sinkhorn_size)).astype(np.float32)
    seconds, log_assignment = time_stage(
        lambda: log_sinkhorn(scores, settings.sinkhorn_slack, settings.sinkhorn_iterations), args.repeats)
    row_sums = np.exp(log_assignment[:, :-1].astype(np.float64)).sum(axis=2)
    stages["log_sinkhorn"] = {"seconds": seconds, "checks": {
        "shape": list(log_assignment.shape), "max_row_sum_error": float(np.abs(row_sums - 1.0).max())}}

    shifts = np.array([[-2.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]) * settings.filter_repeat_shift
    src, dst, _ = synthetic_correspondences(rng, settings.filter_correspondences, settings.filter_inlier_fraction,
                                            shifts, settings)
    seconds, keep = time_stage(lambda: structured_filter(src, dst, settings.filter_tau), args.repeats)
    num_inliers = round(settings.filter_correspondences * settings.filter_inlier_fraction)
    stages["structured_filter"] = {"seconds": seconds, "checks": {
        "kept": int(keep.sum()), "inliers_kept_fraction": float(keep[:num_inliers].mean()),
        "outliers_removed_fraction": float((~keep[num_inliers:]).mean())}}

    src, dst, expected = synthetic_correspondences(rng, settings.ransac_correspondences,
                                                   1.0 - settings.ransac_outlier_fraction, np.zeros((0, 3)), settings)
    criteria = RansacCriteria()
    seconds, result = time_stage(lambda: ransac_rigid(src, dst, criteria), args.repeats)
    stages["ransac_rigid"] = {"seconds": seconds, "checks": {**_pose_checks(result, expected),
                                                             "criteria": asdict(criteria)}}

    inliers = np.zeros(len(src), dtype=bool)
    inliers[_true_inliers(src, dst, expected, criteria.threshold)] = True
    scores = np.where(inliers, rng.uniform(*settings.inlier_score_range, len(src)),
                      rng.uniform(*settings.outlier_score_range, len(src)))
    seconds, result = time_stage(lambda: ransac_rigid(src, dst, criteria, scores=scores),
                                 args.repeats)
    stages["ransac_scored"] = {"seconds": seconds, "checks": _pose_checks(result, expected)}

    # the stages added later draw their inputs last, so the ones above keep their inputs
    size = settings.patch_size
    patch_scores = (rng.normal(size=(settings.patch_pairs, size, size)) *
                    settings.patch_score_scale).astype(np.float32)
    row_mask = np.arange(size)[None] < rng.integers(1, size + 1, settings.patch_pairs)[:, None]
    col_mask = np.arange(size)[None] < rng.integers(1, size + 1, settings.patch_pairs)[:, None]
    sinkhorn_criteria = MatchingCriteria().sinkhorn
    seconds, log_assignment = time_stage(
        lambda: log_sinkhorn(patch_scores, settings.sinkhorn_slack, settings.sinkhorn_iterations,
                             row_mask, col_mask, criteria=sinkhorn_criteria), args.repeats)
    fixed_seconds, fixed = time_stage(
        lambda: log_sinkhorn(patch_scores, settings.sinkhorn_slack, settings.sinkhorn_iterations,
                             row_mask, col_mask, criteria=SinkhornCriteria(crop_step=0)),
        args.repeats)
    stages["patch_sinkhorn"] = {"seconds": seconds, "checks": {
        "shape": list(log_assignment.shape), "tolerance": sinkhorn_criteria.tolerance,
        "fixed_median_s": statistics.median(fixed_seconds),
        "max_probability_change_vs_fixed": float(np.abs(
            np.exp(log_assignment.astype(np.float64)) - np.exp(fixed.astype(np.float64))).max())}}

    src, dst, _ = synthetic_correspondences(rng, settings.filter_large_correspondences,
                                            settings.filter_inlier_fraction, shifts, settings)
    seconds, reference = time_stage(lambda: cdist64_structured_filter(src, dst, settings.filter_tau),
                                    args.repeats)
    stages["structured_4000_cdist64"] = {"seconds": seconds, "checks": {"kept": int(reference.sum())}}
    for workers in sorted({1, max(1, args.threads)}):
        criteria = CompatibilityCriteria(workers=workers)
        seconds, keep = time_stage(
            lambda: structured_filter(src, dst, settings.filter_tau, criteria=criteria), args.repeats)
        stages[f"structured_4000_w{workers}"] = {"seconds": seconds, "checks": {
            "kept": int(keep.sum()), "differs_from_cdist64": int((keep != reference).sum())}}

    for stage in stages.values():
        stage["median_s"] = statistics.median(stage["seconds"])
        stage["min_s"] = min(stage["seconds"])
    return {
        "benchmark": "bench_core",
        "created_unix": time.time(),
        "git_commit": git_commit(),
        "machine": machine_info(),
        "threads": args.threads,
        "repeats": args.repeats,
        "seed": args.seed,
        "settings": asdict(settings),
        "stages": stages,
    }


def cdist64_structured_filter(src: np.ndarray, dst: np.ndarray, tau: float,
                              chunk_rows: int = 1024) -> np.ndarray:
    """The coherence rule as the runtime computed it before its float32 products (commit
    f527bea): float64 ``cdist`` blocks of 1,024 rows on and right of the diagonal, mirrored, one
    thread (a baseline for the timing)."""
    count = len(src)
    compatible = np.empty((count, count), dtype=bool)
    for start in range(0, count, chunk_rows):
        stop = min(start + chunk_rows, count)
        change = cdist(src[start:stop], src[start:])
        change -= cdist(dst[start:stop], dst[start:])
        np.abs(change, out=change)
        np.less(change, tau, out=compatible[start:stop, start:])
        compatible[stop:, start:stop] = compatible[start:stop, stop:].T
    np.fill_diagonal(compatible, True)
    degree = compatible.sum(axis=0).astype(np.float32)
    totals = np.concatenate([compatible[a:a + chunk_rows].astype(np.float32) @ degree
                             for a in range(0, count, chunk_rows)]).astype(np.float64)
    totals = np.rint(totals).astype(np.int64)
    return count * totals >= totals.sum()


def print_table(report: dict) -> None:
    print(f"bench_core  threads={report['threads']}  repeats={report['repeats']}  "
          f"commit={(report['git_commit'] or 'unknown')[:12]}  cpu={report['machine']['cpu_model']}")
    print(f"{'stage':<20}{'median (s)':>12}{'min (s)':>12}  checks")
    for name, stage in report["stages"].items():
        checks = {k: v for k, v in stage["checks"].items() if k != "criteria"}
        text = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in checks.items())
        print(f"{name:<20}{stage['median_s']:>12.4f}{stage['min_s']:>12.4f}  {text}")


def main(args: argparse.Namespace) -> int:
    if args.threads < 1 or args.repeats < 1:
        print("error: --threads and --repeats must be >= 1", file=sys.stderr)
        return 2
    report = run(args)
    print_table(report)
    output = Path(args.output) if args.output else REPO / "results" / f"bench_core-{report['machine']['host']}.json"
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(report, indent=2) + "\n")
    print(f"saved {output}")
    return 0


if __name__ == "__main__":
    sys.exit(main(ARGS))
