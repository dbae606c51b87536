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


import numpy as np

from levelling_clouds import clouds_parser, measured_clouds
from uppnet_runtime.local_frame import (LevellingCriteria, bounding_box_centre, enclosure_ratio,
                                        largest_plane, levelling_rotation, plane_sample)
from uppnet_runtime.provenance import write_measurement

PERCENTILES = (0, 10, 50, 90, 100)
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


def main() -> int:
    args = clouds_parser(__doc__.splitlines()[0]).parse_args()
    criteria = LevellingCriteria()
    found: dict[str, list[tuple[float, bool]]] = {}
    for name, points, voxel in measured_clouds(args.index, args.real, args.limit):
        found.setdefault(name, []).append(ratio_of(points, voxel, criteria))
    rows = {name: summary(values) for name, values in found.items()}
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
