"""Accuracy and speed of the runtime's NumPy/SciPy point-to-plane ICP against open3d's.

Pairs: the example pair (examples/map.ply, examples/scan.bin, ground truth examples/scan_gt.json)
and, when the KITTI excerpt is there ($UPPNET_KITTI_EXCERPT, else ../shared/data/ beside the
checkout), its real pairs (uppnet.bench.real). Both clouds are voxel-subsampled at the model
voxel (the level-0 points the pipeline refines on). Each pair is started from
``--perturbations`` seeded initial poses: the ground truth moved by a rotation of up to
``--max-rotation-deg`` about a random axis through the sensor and a translation of up to
``--max-translation`` m. Both keep the start when the ICP lowered the fitness (the runtime's rule).
Both ICPs get the same points, start, distance, iteration limit and convergence thresholds
(uppnet_runtime.refine.IcpCriteria); each estimates its own map normals (open3d: hybrid
radius/kNN ``estimate_normals``; runtime: ``map_normals``).

Reported per run: rotation / translation error against the ground truth (RE deg, TE m) of the
start and of both results, both fitness / RMSE values, and the wall times (normals, ICP). The JSON
(default results/icp_vs_open3d.json) holds the machine, the commit, the settings, every run and a
summary.

Needs open3d (the ``bench`` extra). Usage:
    python benchmarks/icp_vs_open3d.py [--perturbations 8] [--threads 1] [--output PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Settings:
    """The workload (change it only together with the numbers it produced)."""

    perturbations: int = 8
    max_rotation_deg: float = 3.0
    max_translation: float = 0.6
    seed: int = 0
    threads: int = 1


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    defaults = Settings()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--perturbations", type=int, default=defaults.perturbations)
    parser.add_argument("--max-rotation-deg", type=float, default=defaults.max_rotation_deg)
    parser.add_argument("--max-translation", type=float, default=defaults.max_translation)
    parser.add_argument("--seed", type=int, default=defaults.seed)
    parser.add_argument("--threads", type=int, default=defaults.threads)
    parser.add_argument("--no-real", action="store_true", help="skip the KITTI excerpt pairs")
    parser.add_argument("--output", type=Path, default=REPO / "results" / "icp_vs_open3d.json")
    return parser.parse_args(argv)


def open3d_icp(source, target, initial, config, criteria, threads):
    """The previous runtime ICP (open3d): normals, registration_icp point-to-plane, and the same
    accept rule (keep the start when the fitness dropped)."""
    import numpy as np
    import open3d as o3d

    registration = o3d.pipelines.registration
    started = time.perf_counter()
    target_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target.astype(np.float64)))
    target_cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(
        radius=criteria.normal_radius_voxels * config.geometry.voxel, max_nn=criteria.normal_max_neighbors))
    normals_s = time.perf_counter() - started
    source_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source.astype(np.float64)))
    distance = criteria.distance_voxels * config.geometry.voxel
    started = time.perf_counter()
    before = registration.evaluate_registration(source_cloud, target_cloud, distance, initial)
    result = registration.registration_icp(
        source_cloud, target_cloud, distance, initial,
        registration.TransformationEstimationPointToPlane(),
        registration.ICPConvergenceCriteria(relative_fitness=criteria.relative_fitness,
                                            relative_rmse=criteria.relative_rmse,
                                            max_iteration=criteria.max_iterations))
    kept = np.asarray(result.transformation) if result.fitness >= before.fitness else initial
    return (kept, float(result.fitness), float(result.inlier_rmse), normals_s,
            time.perf_counter() - started)


def runtime_icp(source, target, initial, config, criteria):
    from uppnet_runtime.refine import map_normals, refine_point_to_plane

    started = time.perf_counter()
    normals = map_normals(target, config, criteria)
    normals_s = time.perf_counter() - started
    report = refine_point_to_plane(source, target, normals, initial, config, criteria)
    return (report.transformation, report.fitness_after, report.rmse_after, normals_s,
            report.seconds, report.accepted)


def load_pairs(include_real: bool):
    """[(name, map (N, 3), query (Q, 3), T (4, 4))] of the example pair and the excerpt's pairs."""
    import numpy as np

    from uppnet.bench.locations import kitti_excerpt
    from uppnet_runtime.io import read_point_cloud

    examples = REPO / "examples"
    truth = np.asarray(json.loads((examples / "scan_gt.json").read_text())["T"], dtype=np.float64)
    pairs = [("example", read_point_cloud(examples / "map.ply"),
              read_point_cloud(examples / "scan.bin"), truth)]
    excerpt = kitti_excerpt()  # $UPPNET_KITTI_EXCERPT, else ../shared/data/ beside the checkout
    if include_real:
        from uppnet.bench.real import excerpt_available, real_pairs

        if excerpt_available(excerpt):
            pairs += [(f"kitti-{pair.pair_id}", pair.load_map(), pair.load_query(), pair.T)
                      for pair in real_pairs(excerpt)]
    return pairs


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = str(args.threads)
    import numpy as np

    from uppnet_runtime.config import ModelConfig
    from uppnet_runtime.metrics import rotation_error_deg, translation_error
    from uppnet_runtime.provenance import git_commit, machine_info
    from uppnet_runtime.refine import IcpCriteria
    from uppnet_runtime.se3 import axis_angle_rotation, make_transform
    from uppnet_runtime.subsample import voxel_subsample

    settings = Settings(perturbations=args.perturbations, max_rotation_deg=args.max_rotation_deg,
                        max_translation=args.max_translation, seed=args.seed, threads=args.threads)
    config, criteria = ModelConfig(), IcpCriteria(workers=args.threads)
    rng = np.random.default_rng(settings.seed)

    def errors(transform, truth):
        return (rotation_error_deg(transform[:3, :3], truth[:3, :3]),
                translation_error(transform[:3, 3], truth[:3, 3]))

    runs = []
    for name, map_points, query, truth in load_pairs(not args.no_real):
        target = voxel_subsample(map_points, config.geometry.voxel)
        source = voxel_subsample(query, config.geometry.voxel)
        for k in range(settings.perturbations):
            axis = rng.normal(size=3)
            angle = np.deg2rad(rng.uniform(0, settings.max_rotation_deg))
            direction = rng.normal(size=3)
            shift = direction / np.linalg.norm(direction) * rng.uniform(0, settings.max_translation)
            # rotate about the scan's own origin (the sensor), then shift in map coordinates
            initial = truth @ make_transform(axis_angle_rotation(axis / np.linalg.norm(axis),
                                                                 angle), np.zeros(3))
            initial[:3, 3] += shift
            o_t, o_fit, o_rmse, o_norm_s, o_icp_s = open3d_icp(source, target, initial, config,
                                                               criteria, args.threads)
            r_t, r_fit, r_rmse, r_norm_s, r_icp_s, accepted = runtime_icp(source, target, initial,
                                                                          config, criteria)
            row = {"pair": name, "perturbation": k, "source_points": int(source.shape[0]),
                   "target_points": int(target.shape[0])}
            row["start_re_deg"], row["start_te_m"] = errors(initial, truth)
            row["open3d_re_deg"], row["open3d_te_m"] = errors(o_t, truth)
            row["runtime_re_deg"], row["runtime_te_m"] = errors(r_t, truth)
            row.update({"open3d_fitness": o_fit, "runtime_fitness": r_fit,
                        "open3d_rmse": o_rmse, "runtime_rmse": r_rmse, "runtime_accepted": accepted,
                        "difference_re_deg": errors(r_t, o_t)[0],
                        "difference_te_m": errors(r_t, o_t)[1],
                        "open3d_normals_s": o_norm_s, "open3d_icp_s": o_icp_s,
                        "runtime_normals_s": r_norm_s, "runtime_icp_s": r_icp_s})
            runs.append(row)
            print(f"{name:16s} #{k}: start RE {row['start_re_deg']:.2f} TE {row['start_te_m']:.2f} | "
                  f"open3d RE {row['open3d_re_deg']:.3f} TE {row['open3d_te_m']:.3f} "
                  f"fit {o_fit:.3f} ({o_icp_s:.2f} s) | runtime RE {row['runtime_re_deg']:.3f} "
                  f"TE {row['runtime_te_m']:.3f} fit {r_fit:.3f} ({r_icp_s:.2f} s)", flush=True)

    def summary_of(key):
        values = [row[key] for row in runs]
        return {"median": statistics.median(values), "max": max(values),
                "mean": statistics.fmean(values)}

    keys = ("start_re_deg", "start_te_m", "open3d_re_deg", "open3d_te_m", "runtime_re_deg",
            "runtime_te_m", "difference_re_deg", "difference_te_m", "open3d_fitness",
            "runtime_fitness", "open3d_rmse", "runtime_rmse", "open3d_normals_s", "open3d_icp_s",
            "runtime_normals_s", "runtime_icp_s")
    summary = {key: summary_of(key) for key in keys}
    report = {"benchmark": "icp_vs_open3d", "machine": machine_info(), "commit": git_commit(REPO),
              "settings": asdict(settings), "criteria": asdict(criteria), "voxel": config.geometry.voxel,
              "pairs": sorted({row["pair"] for row in runs}), "runs": runs, "summary": summary}
    args.output.parent.mkdir(parents=True, exist_ok=True)
    from uppnet_runtime.atomic import write_text_atomic

    write_text_atomic(args.output, json.dumps(report, indent=2) + "\n")
    print(f"\n{len(runs)} runs on {len(report['pairs'])} pairs")
    for key in keys:
        print(f"  {key:20s} median {summary[key]['median']:.4f}  max {summary[key]['max']:.4f}")
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
