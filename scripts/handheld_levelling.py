"""How well the runtime's levelling finds gravity on the handheld building world's clouds.

For every pair of the given KITTI-UPP indexes built from ``uppnet-data indoor handheld``
sequences, the query scan and the map are levelled as the pipeline levels them
(``uppnet_runtime.local_frame.levelling_rotation`` at the processing voxel of ladder factor 2,
the one these scans get) with the default criteria (the largest plane) and with tilt priors
(``LevellingCriteria.max_tilt_deg``), and without the upright-structure check
(``structure_band_deg`` None); the error is the angle between the levelled up axis and
the true one (from the walk's simulated poses). Prints a table and writes JSON.

    python scripts/handheld_levelling.py --index data/handheld/local/test/pairs.jsonl \
        --index data/handheld/building/test/pairs.jsonl --out results/short_range/handheld-levelling.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from uppnet.data.indoor.handheld_lidar import lidar_walk
from uppnet.data.indoor.world import IndoorConfig, build_indoor_world
from uppnet.data.pairs import load_pairs
from uppnet_runtime.local_frame import UP, LevellingCriteria, levelling_rotation
from uppnet_runtime.provenance import write_measurement

THRESHOLDS_DEG = (5.0, 150.0)   # right within 5 deg; upside down beyond 150


def world_poses(root: Path, name: str) -> np.ndarray:
    """Sensor-to-world poses of sequence ``name`` of a handheld root, simulated again."""
    info = json.loads((root / "sequences" / name / "synth.json").read_text())
    world = build_indoor_world(IndoorConfig(info["world_seed"], info["style"], info["layout"]))
    return lidar_walk(world, info["frames"], info["world_seed"])


def level_error(points: np.ndarray, up: np.ndarray, voxel: float, criteria: LevellingCriteria) -> float:
    points = np.asarray(points[:, :3], np.float64)
    rotation = levelling_rotation(points - points.mean(axis=0), voxel, criteria)
    return float(np.degrees(np.arccos(np.clip((rotation @ up)[2], -1.0, 1.0))))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--index", type=Path, action="append", required=True)
    parser.add_argument("--root", type=Path, default=Path("data/handheld/kitti"), help="the sequences' KITTI root")
    parser.add_argument("--voxel", type=float, default=0.5, help="processing voxel (m): ladder factor 2")
    parser.add_argument("--max-tilt", type=float, nargs="*", default=[30.0, 40.0, 60.0])
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    variants = {"largest plane (default)": LevellingCriteria(),
                "largest plane, no structure check": LevellingCriteria(structure_band_deg=None)}
    variants.update({f"max_tilt_deg {t:g}": LevellingCriteria(max_tilt_deg=t) for t in args.max_tilt})
    poses: dict[str, np.ndarray] = {}
    errors: dict[str, dict[str, list[float]]] = {v: {"query": [], "map": []} for v in variants}
    tilts = []
    for index in args.index:
        for pair in load_pairs(index):
            if pair.sequence not in poses:
                poses[pair.sequence] = world_poses(args.root, pair.sequence)
            walk = poses[pair.sequence]
            for role, cloud, frame in (("query", pair.load_query(), pair.query_frame),
                                       ("map", pair.load_map(), pair.map_frames[0])):
                up = walk[frame][:3, :3].T @ UP
                if role == "query":
                    tilts.append(float(np.degrees(np.arccos(np.clip(up[2], -1.0, 1.0)))))
                for name, criteria in variants.items():
                    errors[name][role].append(level_error(cloud, up, args.voxel, criteria))
    summary = {}
    print(f"{'levelling':<34} {'cloud':<6} {'n':>4} {'within 5 deg':>13} {'upside down':>12} {'median err':>11}")
    for name, roles in errors.items():
        summary[name] = {}
        for role, values in roles.items():
            e = np.asarray(values)
            row = {"clouds": int(len(e)), "within_5_deg": int((e < THRESHOLDS_DEG[0]).sum()),
                   "upside_down": int((e > THRESHOLDS_DEG[1]).sum()), "median_error_deg": float(np.median(e))}
            summary[name][role] = row
            print(f"{name:<34} {role:<6} {row['clouds']:>4} {row['within_5_deg']:>13} {row['upside_down']:>12} "
                  f"{row['median_error_deg']:>11.1f}")
    write_measurement(args.out, {"indexes": [str(i) for i in args.index], "voxel": args.voxel,
                                 "summary": summary,
                                 "query_tilt_deg": {"median": float(np.median(tilts)),
                                                    "max": float(np.max(tilts))}})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
