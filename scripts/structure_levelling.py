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


import numpy as np

from levelling_clouds import clouds_parser, measured_clouds
from uppnet_runtime.local_frame import UP, LevellingCriteria, bounding_box_centre, levelling_rotation
from uppnet_runtime.provenance import write_measurement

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


def main() -> int:
    args = clouds_parser(__doc__.splitlines()[0]).parse_args()
    turns: dict[str, list[float]] = {}
    for name, points, voxel in measured_clouds(args.index, args.real, args.limit):
        turns.setdefault(name, []).append(turn_of(points, voxel))
    rows = {name: summary(found) for name, found in turns.items()}
    for name, row in rows.items():
        print(f"{name}: levelling changed for {row['changed']} of {row['clouds']}; turns (deg) "
              f"{row['turn_deg_of_changed']}")
    write_measurement(args.out, {"criteria": "LevellingCriteria() against structure_band_deg None",
                                 "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
