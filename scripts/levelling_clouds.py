"""The clouds the levelling measurements run on (``enclosure_ratios.py``, ``structure_levelling.py``).

``measured_clouds`` yields (row name, points (N, 3) float64, processing voxel) for the query scans
and the maps of each index (``PATH:VOXEL``: the voxel its clouds are processed at, 1.0 for
vehicle scans at the model's scale, 0.5 for scans the scale ladder doubles) and, with ``real``,
the frames of the KITTI excerpt whole (voxel 1.0) and cropped to 10-30 m about the sensor
(voxel 0.5 below 20 m, the ladder's factor 2).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Iterator

import numpy as np

from uppnet.bench.locations import kitti_excerpt
from uppnet.data.pairs import load_pairs
from uppnet_runtime.io import read_kitti_bin

REAL_RADII = (None, 30.0, 20.0, 15.0, 10.0)   # None: the whole scan
REAL_ROW = "KITTI excerpt (whole and 10-30 m crops)"


def measured_clouds(specs: list[str], real: bool, limit: int | None = None
                    ) -> Iterator[tuple[str, np.ndarray, float]]:
    """(row name, points, voxel) of every cloud measured, at most ``limit`` pairs per index."""
    for spec in specs:
        path, voxel = spec.rsplit(":", 1)
        for i, pair in enumerate(load_pairs(Path(path))):
            if limit is not None and i >= limit:
                break
            for role, cloud in (("query", pair.load_query()), ("map", pair.load_map())):
                yield (f"{path} ({role}, voxel {voxel})", np.asarray(cloud[:, :3], np.float64),
                       float(voxel))
    if not real:
        return
    for path in sorted((kitti_excerpt() / "sequences").glob("*/velodyne/*.bin")):
        points = read_kitti_bin(path)[:, :3].astype(np.float64)
        for radius in REAL_RADII:
            crop = points if radius is None else points[np.linalg.norm(points[:, :2], axis=1) < radius]
            yield REAL_ROW, crop, 1.0 if radius is None or radius >= 20.0 else 0.5


def clouds_parser(description: str) -> argparse.ArgumentParser:
    """The measurements' shared options: --index PATH:VOXEL (repeatable), --real, --limit, --out."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--index", action="append", default=[], metavar="PATH:VOXEL")
    parser.add_argument("--real", action="store_true", help="also the KITTI excerpt's frames")
    parser.add_argument("--limit", type=int, default=None, help="at most this many pairs per index")
    parser.add_argument("--out", type=Path, required=True)
    return parser
