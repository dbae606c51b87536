"""Where the default levelling's enclosure test falls on indoor and outdoor clouds.

``uppnet_runtime.local_frame.enclosure_ratio``: the inliers of the largest plane parallel to a
cloud's dominant plane and beyond it (a ceiling over a floor, a corridor's far wall), as a share
of the dominant plane's. The default levelling takes a horizontal plane's up side from the
cloud's own z at or above ``ceiling_enclosure_ratio``, and leaves a cloud whose plane is a wall as
it is at or above ``wall_enclosure_ratio``; "changed" counts the clouds whose levelling differs
from the off-plane rule alone (the levelling before the enclosure test). For each index
(``PATH:VOXEL``: the processing voxel its clouds get, 1.0 for vehicle scans at the model's scale,
0.5 for scans the scale ladder doubles) the query scans and maps are measured, centred as the
pipeline centres them; ``--real`` adds the frames of the KITTI excerpt, whole and cropped to
10-30 m. Prints the ratio's percentiles and the changed count, writes JSON.

    python scripts/enclosure_ratios.py --real \
        --index data/handheld/local/test/pairs.jsonl:0.5 --index data/handheld/building/test/pairs.jsonl:0.5 \
        --index data/generalisation/index/val/pairs.jsonl:1.0 \
        --index data/generalisation/index/test-industrial/pairs.jsonl:1.0 \
        --index data/grid/r300_h10/test/pairs.jsonl:1.0 --out results/short_range/enclosure-ratios.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from uppnet.bench.locations import kitti_excerpt
from uppnet.data.pairs import load_pairs
from uppnet_runtime.io import read_kitti_bin
from uppnet_runtime.local_frame import (LevellingCriteria, bounding_box_centre, enclosure_ratio,
                                        largest_plane, levelling_rotation, plane_sample)
from uppnet_runtime.provenance import write_measurement

PERCENTILES = (0, 10, 50, 90, 100)
REAL_RADII = (None, 30.0, 20.0, 15.0, 10.0)   # None: the whole scan
OFF_PLANE_RULE = LevellingCriteria(wall_enclosure_ratio=None, ceiling_enclosure_ratio=None,
                                   upright_rival_share=None)


def ratio_of(points: np.ndarray, voxel: float, criteria: LevellingCriteria) -> tuple[float, bool]:
    """(enclosure ratio, whether the levelling differs from the off-plane rule's)."""
    points = np.asarray(points[:, :3], np.float64)
    points = points - bounding_box_centre(points)
    sample, rng = plane_sample(points, voxel, criteria)
    plane = largest_plane(sample, rng, voxel, criteria)
    ratio = 0.0 if plane is None else enclosure_ratio(sample, rng, plane, voxel, criteria)
    changed = not np.array_equal(levelling_rotation(points, voxel, criteria),
                                 levelling_rotation(points, voxel, OFF_PLANE_RULE))
    return ratio, changed


def summary(found: list[tuple[float, bool]]) -> dict:
    values = np.asarray([ratio for ratio, _ in found])
    return {"clouds": int(values.size), "changed": int(sum(changed for _, changed in found)),
            "percentiles": {str(p): round(float(np.percentile(values, p)), 3) for p in PERCENTILES}}


def real_ratios(criteria: LevellingCriteria) -> list[tuple[float, bool]]:
    """The excerpt's frames whole (voxel 1.0) and cropped to each radius about the sensor (voxel
    0.5 below 20 m, the scale ladder's factor 2)."""
    values = []
    for path in sorted((kitti_excerpt() / "sequences").glob("*/velodyne/*.bin")):
        points = read_kitti_bin(path)[:, :3]
        for radius in REAL_RADII:
            crop = points if radius is None else points[np.linalg.norm(points[:, :2], axis=1) < radius]
            values.append(ratio_of(crop, 1.0 if radius is None or radius >= 20.0 else 0.5, criteria))
    return values


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--index", action="append", default=[], metavar="PATH:VOXEL")
    parser.add_argument("--real", action="store_true", help="also the KITTI excerpt's frames")
    parser.add_argument("--limit", type=int, default=None, help="at most this many pairs per index")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    criteria = LevellingCriteria()
    rows = {}
    for spec in args.index:
        path, voxel = spec.rsplit(":", 1)
        values = {"query": [], "map": []}
        for i, pair in enumerate(load_pairs(Path(path))):
            if args.limit is not None and i >= args.limit:
                break
            values["query"].append(ratio_of(pair.load_query(), float(voxel), criteria))
            values["map"].append(ratio_of(pair.load_map(), float(voxel), criteria))
        for role, found in values.items():
            rows[f"{path} ({role}, voxel {voxel})"] = summary(found)
    if args.real:
        rows["KITTI excerpt (whole and 10-30 m crops)"] = summary(real_ratios(criteria))
    print(f"ceiling_enclosure_ratio {criteria.ceiling_enclosure_ratio}, wall_enclosure_ratio "
          f"{criteria.wall_enclosure_ratio}")
    for name, row in rows.items():
        print(f"{name}: levelling changed for {row['changed']} of {row['clouds']}; ratio percentiles "
              + " ".join(f"p{p}={v}" for p, v in row["percentiles"].items()))
    write_measurement(args.out, {"ceiling_enclosure_ratio": criteria.ceiling_enclosure_ratio,
                                 "wall_enclosure_ratio": criteria.wall_enclosure_ratio, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
