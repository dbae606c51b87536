"""Regenerate the quickstart pair: examples/map.ply, examples/scan.bin and examples/scan_gt.json.

    python examples/make_example.py [--out examples]

Deterministic: simulates 100 HDL-64E frames of sequence "00" (seed 0) in a temporary KITTI root,
builds the KITTI-UPP pairs with range 100 / hop 10 (map voxelised at 0.3 m, stored as PLY), and
keeps the pair whose query is nearest the middle of the map. ``scan_gt.json`` holds the 4x4 T
(query -> map) and where the pair came from.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

from uppnet.data.kitti import KittiSequence
from uppnet.data.kitti_upp import UppCriteria, build_sequence_pairs
from uppnet.data.synth import synthesize_sequence

FRAMES = 100
SEED = 0
SENSOR = "hdl64"
CRITERIA = UppCriteria(range_=100, hop=10, map_voxel=0.3, map_format="ply")


def make_example(out: Path) -> Path:
    """Write map.ply, scan.bin and scan_gt.json into ``out``; returns the JSON path."""
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as temp:
        root = Path(temp) / "sim"
        synthesize_sequence(root, "00", FRAMES, SENSOR, SEED)
        records = build_sequence_pairs(KittiSequence(root, "00"), Path(temp) / "upp", CRITERIA)
        middle = FRAMES // 2
        record = min(records, key=lambda r: abs(r.query_frame - middle))
        shutil.copyfile(record.map, out / "map.ply")
        shutil.copyfile(record.query, out / "scan.bin")
    gt = {"T": [[float(v) for v in row] for row in record.T],
          "convention": "map ~= T @ scan (T takes scan/sensor coordinates into map coordinates)",
          "map": "map.ply", "query": "scan.bin", "rho_s": record.rho_s, "rho_p": record.rho_p,
          "overlap": record.overlap,
          "provenance": {"generator": "examples/make_example.py", "simulator": "uppnet.data.synth",
                         "sensor": SENSOR, "seed": SEED, "sequence": "00", "frames": FRAMES,
                         "query_frame": record.query_frame, "map_frames": list(record.map_frames),
                         "range": CRITERIA.range_, "hop": CRITERIA.hop, "map_voxel": CRITERIA.map_voxel,
                         "map_frame": "Velodyne frame of map frame 0"}}
    path = out / "scan_gt.json"
    path.write_text(json.dumps(gt, indent=1) + "\n")
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    print(make_example(parser.parse_args().out))


if __name__ == "__main__":
    main()
