"""Regenerate the quickstart pair: examples/map.ply, examples/scan.bin and examples/scan_gt.json.

    python examples/make_example.py [--out examples]

Deterministic: simulates 100 HDL-64E frames of sequence "00" (seed 0) in a temporary KITTI root,
builds the KITTI-UPP pairs with range 100 / hop 10 (map voxelised at 0.3 m, stored as PLY), and
keeps the pair whose query is nearest the middle of the map. The map is then moved into a
"survey" frame (turned by MAP_YAW_DEG about z and shifted by MAP_OFFSET), as a map built by another
vehicle would be, so the scan's pose in it is far from the identity: there is no initial guess to
lean on. ``scan_gt.json`` holds the 4x4 T (query -> map) and where the pair came from.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np

from uppnet.data.kitti import KittiSequence
from uppnet.data.kitti_upp import UppCriteria, build_sequence_pairs
from uppnet.data.synth import synthesize_sequence
from uppnet_runtime.io import read_point_cloud, write_point_cloud
from uppnet_runtime.se3 import make_transform, rotation_about_z, transform_points

FRAMES = 100
SEED = 0
SENSOR = "hdl64"
CRITERIA = UppCriteria(range_=100, hop=10, map_voxel=0.3, map_format="ply")
MAP_YAW_DEG = 125.0
MAP_OFFSET = (310.0, -145.0, 12.0)


def make_example(out: Path) -> Path:
    """Write map.ply, scan.bin and scan_gt.json into ``out``; returns the JSON path."""
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as temp:
        root = Path(temp) / "sim"
        synthesize_sequence(root, "00", FRAMES, SENSOR, SEED)
        records = build_sequence_pairs(KittiSequence(root, "00"), Path(temp) / "upp", CRITERIA)
        middle = FRAMES // 2
        record = min(records, key=lambda r: abs(r.query_frame - middle))
        survey = make_transform(rotation_about_z(np.deg2rad(MAP_YAW_DEG)), np.asarray(MAP_OFFSET))
        map_points, map_intensity = read_point_cloud(record.map, return_intensity=True)
        write_point_cloud(out / "map.ply", transform_points(survey, map_points).astype(np.float32),
                          intensity=map_intensity)
        shutil.copyfile(record.query, out / "scan.bin")
        transform = survey @ record.T
    gt = {"T": [[float(v) for v in row] for row in transform],
          "convention": "map ~= T @ scan (T takes scan/sensor coordinates into map coordinates)",
          "map": "map.ply", "query": "scan.bin", "rho_s": record.rho_s, "rho_p": record.rho_p,
          "overlap": record.overlap,
          "provenance": {"generator": "examples/make_example.py", "simulator": "uppnet.data.synth",
                         "sensor": SENSOR, "seed": SEED, "sequence": "00", "frames": FRAMES,
                         "query_frame": record.query_frame, "map_frames": list(record.map_frames),
                         "range": CRITERIA.range_, "hop": CRITERIA.hop, "map_voxel": CRITERIA.map_voxel,
                         "map_frame": "Velodyne frame of map frame 0, turned by map_yaw_deg about "
                                      "z and shifted by map_offset",
                         "map_yaw_deg": MAP_YAW_DEG, "map_offset": list(MAP_OFFSET)}}
    path = out / "scan_gt.json"
    path.write_text(json.dumps(gt, indent=1) + "\n")
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    print(make_example(parser.parse_args().out))


if __name__ == "__main__":
    main()
