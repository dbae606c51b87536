"""Where the levelling's upright-structure check (``local_frame.structure_up``) turns a cloud.

For each index (``PATH:VOXEL``: the processing voxel its clouds get, 1.0 for vehicle scans at the
model's scale, 0.5 for scans the scale ladder doubles) the query scans and maps are levelled as
the pipeline levels them (centred on their bounding box), with the default criteria and with the
check off (``structure_band_deg`` None: the plane's up axis). "changed" counts the clouds whose
levelling differs; the turn is the angle between the two up axes (0 where unchanged). ``--real``
adds the frames of the KITTI excerpt, whole and cropped to 10-30 m. Prints a line per row and
writes JSON; the handheld world's errors against its true up are ``scripts/handheld_levelling.py``'s.

    python scripts/structure_levelling.py --real \
        --index DATA/generalisation/index/val/pairs.jsonl:1.0 \
        --index DATA/generalisation/index/test-industrial/pairs.jsonl:1.0 \
        --index DATA/grid/r300_h10/test/pairs.jsonl:1.0 --out results/short_range/structure-levelling.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from uppnet.bench.locations import kitti_excerpt
from uppnet.data.pairs import load_pairs
from uppnet_runtime.io import read_kitti_bin
from uppnet_runtime.local_frame import UP, LevellingCriteria, bounding_box_centre, levelling_rotation
from uppnet_runtime.provenance import write_measurement

REAL_RADII = (None, 30.0, 20.0, 15.0, 10.0)   # None: the whole scan
PLANE_ONLY = LevellingCriteria(structure_band_deg=None)


def turn_of(points: np.ndarray, voxel: float) -> float:
    """Degrees between the up axes of the default levelling and of the plane alone (0.0 where the
    two rotations are equal)."""
    points = np.asarray(points[:, :3], np.float64)
    points = points - bounding_box_centre(points)
    with_structure = levelling_rotation(points, voxel)
    plane_only = levelling_rotation(points, voxel, PLANE_ONLY)
    if np.array_equal(with_structure, plane_only):
        return 0.0
    cosine = (with_structure.T @ UP) @ (plane_only.T @ UP)
    return max(float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))), 1e-6)


def summary(turns: list[float]) -> dict:
    values = np.asarray(turns)
    changed = values[values > 0.0]
    return {"clouds": int(values.size), "changed": int(changed.size),
            "turn_deg_of_changed": [round(float(v), 2) for v in np.sort(changed)]}


def real_turns() -> list[float]:
    """The excerpt's frames whole (voxel 1.0) and cropped to each radius about the sensor (voxel
    0.5 below 20 m, the scale ladder's factor 2)."""
    turns = []
    for path in sorted((kitti_excerpt() / "sequences").glob("*/velodyne/*.bin")):
        points = read_kitti_bin(path)[:, :3]
        for radius in REAL_RADII:
            crop = points if radius is None else points[np.linalg.norm(points[:, :2], axis=1) < radius]
            turns.append(turn_of(crop, 1.0 if radius is None or radius >= 20.0 else 0.5))
    return turns


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--index", action="append", default=[], metavar="PATH:VOXEL")
    parser.add_argument("--real", action="store_true", help="also the KITTI excerpt's frames")
    parser.add_argument("--limit", type=int, default=None, help="at most this many pairs per index")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    rows = {}
    for spec in args.index:
        path, voxel = spec.rsplit(":", 1)
        turns = {"query": [], "map": []}
        for i, pair in enumerate(load_pairs(Path(path))):
            if args.limit is not None and i >= args.limit:
                break
            turns["query"].append(turn_of(pair.load_query(), float(voxel)))
            turns["map"].append(turn_of(pair.load_map(), float(voxel)))
        for role, found in turns.items():
            rows[f"{path} ({role}, voxel {voxel})"] = summary(found)
    if args.real:
        rows["KITTI excerpt (whole and 10-30 m crops)"] = summary(real_turns())
    for name, row in rows.items():
        print(f"{name}: levelling changed for {row['changed']} of {row['clouds']}; turns (deg) "
              f"{row['turn_deg_of_changed']}")
    write_measurement(args.out, {"criteria": "LevellingCriteria() against structure_band_deg None",
                                 "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
