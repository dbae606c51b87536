"""Fit the degeneracy rule (``PoseConfig.min_constraint``) on short-range scans.

    python scripts/fit_degeneracy.py [--index data/generalisation/index/val/pairs.jsonl]
        [--real ../shared/data/kitti-odometry-00-excerpt] [--radii 5,10,15,20,30] [--limit 12]
        [--out results/short_range/degeneracy.json]

The runtime refuses a scan before any matching when its normals leave a translation direction
unconstrained (``uppnet_runtime.verification.translation_constraint`` below ``min_constraint``).
The rule must refuse what truly cannot fix the pose and let everything else reach matching. This
script measures, at the scale each scan is processed at (``uppnet_runtime.scales``):

* the constraint of real and simulated scans cropped to each radius; every scan below the
  current threshold is registered with the rule off, to see whether its pose was fixable
  (right: RE < 5 deg, TE < 2 m);
* the constraint of clouds that cannot fix the pose (built here, with sensor-like noise): a
  plane, a straight corridor (floor and two walls), a street canyon without objects (road,
  kerbs and two facades), a tunnel (floor, walls, ceiling).

The fitted threshold is ``safety`` x the largest constraint of the degenerate clouds; the report
lists how many right poses each candidate threshold would refuse.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from uppnet.bench.evaluate import pairs_from_index
from uppnet.bench.radius import cropped_pairs
from uppnet.bench.real import RealPairParams, excerpt_available, real_pairs
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.metrics import rotation_error_deg
from uppnet_runtime.pipeline import Registrar
from uppnet_runtime.provenance import git_commit
from uppnet_runtime.refine import map_normals
from uppnet_runtime.se3 import scale_transform
from uppnet_runtime.verification import translation_constraint


def degenerate_clouds(seed: int = 0) -> dict[str, np.ndarray]:
    """Clouds whose geometry cannot fix a translation (metres, z up, 2 cm noise)."""
    rng = np.random.default_rng(seed)

    def sheet(count, corner, u, v):
        a, b = rng.uniform(size=(2, count, 1))
        return np.asarray(corner) + a * np.asarray(u) + b * np.asarray(v)

    along = (40.0, 0.0, 0.0)
    clouds = {
        "plane": sheet(40000, (-20, -20, 0), (40, 0, 0), (0, 40, 0)),
        "corridor": np.concatenate([sheet(15000, (-12, -1.5, 0), (24, 0, 0), (0, 3.0, 0)),
                                    sheet(10000, (-12, -1.5, 0), (24, 0, 0), (0, 0, 2.8)),
                                    sheet(10000, (-12, 1.5, 0), (24, 0, 0), (0, 0, 2.8))]),
        "street_canyon": np.concatenate([
            sheet(30000, (-20, -8, 0), along, (0, 16, 0)),
            sheet(4000, (-20, -5, 0), along, (0, 0, 0.15)),
            sheet(4000, (-20, 5, 0), along, (0, 0, 0.15)),
            sheet(15000, (-20, -8, 0), along, (0, 0, 12)),
            sheet(15000, (-20, 8, 0), along, (0, 0, 12))]),
        "tunnel": np.concatenate([sheet(15000, (-20, -4, 0), along, (0, 8, 0)),
                                  sheet(15000, (-20, -4, 5), along, (0, 8, 0)),
                                  sheet(8000, (-20, -4, 0), along, (0, 0, 5)),
                                  sheet(8000, (-20, 4, 0), along, (0, 0, 5))]),
    }
    return {name: cloud + rng.normal(scale=0.02, size=cloud.shape) for name, cloud in clouds.items()}


def constraint_at_scale(registrar: Registrar, points: np.ndarray) -> tuple[float, float]:
    """(constraint, scale) of a cloud at the scale the runtime would process it at."""
    choice = registrar.settings.geometry.scales.choose(points)
    query = registrar.prepare_query(points * choice.scale, sensor_origin=None)
    value, _ = translation_constraint(map_normals(query.points, registrar.config, registrar.icp))
    return value, choice.scale


def scan_rows(registrar: Registrar, pairs: list, current: float) -> list[dict]:
    """One row per pair: its constraint and, when the current rule refuses it, whether the pose
    is fixable (registered with the rule off: the Registrar's model config swapped for the
    call, a measurement-only change of its private field)."""
    rows, caches = [], {}
    unchecked = replace(registrar.config, pose=replace(registrar.config.pose, min_constraint=0.0))
    for pair in pairs:
        query = np.asarray(pair.load_query(), dtype=np.float64)
        row = {"pair": pair.pair_id, "index": pair.index, "radius": pair.labels["crop_radius"],
               "points": int(query.shape[0])}
        try:
            value, scale = constraint_at_scale(registrar, query)
        except UppnetError as exc:           # too few points: not a scan the rule decides on
            rows.append(dict(row, unusable=str(exc)))
            print(json.dumps(rows[-1]), flush=True)
            continue
        row.update(scale=scale, constraint=value)
        if value < current:
            key = (pair.map_key, scale)
            if key not in caches:
                caches.clear()
                caches[key] = registrar.index_map(np.asarray(pair.load_map(), np.float64) * scale)
            checked, registrar._config = registrar.config, unchecked
            try:
                outcome = registrar.register_detailed(
                    None, query * scale, map_cache=caches[key],
                    sensor_origin=None if pair.sensor_origin is None
                    else np.asarray(pair.sensor_origin) * scale)
            finally:
                registrar._config = checked
            estimate = scale_transform(outcome.result.transformation, 1.0 / scale)
            row["right"] = bool(rotation_error_deg(estimate[:3, :3], pair.T[:3, :3]) < 5.0 and
                                np.linalg.norm(estimate[:3, 3] - pair.T[:3, 3]) < 2.0)
            row["accepted"] = bool(outcome.result.registered)
        rows.append(row)
        print(json.dumps(row), flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--index", action="append", default=[], help="simulated pairs.jsonl")
    parser.add_argument("--real", type=Path, default=Path("../shared/data/kitti-odometry-00-excerpt"))
    parser.add_argument("--radii", default="5,10,15,20,30")
    parser.add_argument("--limit", type=int, default=12, help="pairs per simulated index")
    parser.add_argument("--safety", type=float, default=1.5)
    parser.add_argument("--model", type=Path, default=Path("models/uppnet-default"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("results/short_range/degeneracy.json"))
    args = parser.parse_args(argv)
    radii = [float(r) for r in args.radii.split(",")]
    registrar = Registrar(args.model, threads=args.threads)
    current = registrar.config.pose.min_constraint
    degenerate = {name: constraint_at_scale(registrar, cloud)[0]
                  for name, cloud in degenerate_clouds().items()}
    print(json.dumps({"degenerate": degenerate}), flush=True)
    simulated = [p for path in args.index for p in pairs_from_index(path, args.limit)
                 if not p.negative]
    pairs = []
    for radius in radii:
        if excerpt_available(args.real):
            pairs += [replace(p, labels={"crop_radius": radius}) for p in
                      real_pairs(args.real, RealPairParams(crop_radius=radius))]
        pairs += cropped_pairs(simulated, radius)
    rows = scan_rows(registrar, pairs, current)
    fitted = args.safety * max(degenerate.values())
    candidates = sorted({current, fitted, 0.01, 0.005, 0.002})
    refused_right = {f"{c:g}": sum(1 for r in rows if r.get("constraint", 1.0) < c and
                                   r.get("right")) for c in candidates}
    document = {"machine": {"node": platform.node(), "python": sys.version.split()[0]},
                "git_commit": git_commit(), "command": " ".join(["scripts/fit_degeneracy.py"] +
                                                               (argv or sys.argv[1:])),
                "current_min_constraint": current, "degenerate": degenerate,
                "safety": args.safety, "fitted_min_constraint": fitted,
                "right_poses_refused_by_threshold": refused_right,
                "scans": len(rows), "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(document, indent=2) + "\n")
    print(f"degenerate clouds: {degenerate}\nfitted min_constraint {fitted:.4f} (current "
          f"{current}); right poses a threshold refuses: {refused_right}\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
