"""Batch relocalisation: ``uppnet-infer MAP SCAN [SCAN ...] --poses poses.txt [--json out.jsonl]``.

The model is loaded once and the map prepared once (``Registrar.index_map``, or
``Registrar.cached_map_index`` with ``--map-cache``); every scan is then registered against that
MapCache, with a tqdm progress bar on stderr (shown when stderr is a terminal).

Outputs (each written to a hidden partial file while the batch runs and renamed at the end):

* ``--poses FILE``: KITTI odometry format, one line per scan in the order given: the 12 values of
  the 3 x 4 matrix [R | t] (scan -> map), row-major, space-separated. A scan that is **not
  registered**, or that could not be read, gets a line of 12 ``nan``, so line i is always scan i
  and no unchecked pose is ever passed on as if it were a result; the coarse estimate and the
  reason are in the ``--json`` lines.
* ``--json FILE``: JSON lines, one object per scan: the single-scan summary (transformation,
  registered, reason, inliers, timings, coarse transformation, refinement, ...) plus ``index`` and
  ``scan``; a scan that could not be read has ``registered: false``, ``transformation: null`` and
  ``error`` (the one-line message).

Exit status of a batch: 0 when every scan was registered, 1 when all scans were read but at least
one was not registered, 2 when any input was bad (a bad map, model or argument stops the batch at
once; an unreadable scan is reported on stderr and in the outputs, and the other scans still run).
"""

from __future__ import annotations

import argparse
import json
import sys
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from uppnet_runtime.atomic import atomic_write
from uppnet_runtime.errors import EXIT_BAD_INPUT, UppnetError, naming_the_file

EXIT_REGISTERED = 0
EXIT_NOT_REGISTERED = 1
POSE_ROWS = 3  # KITTI poses: the top 3 rows of the 4 x 4 transform
NOT_REGISTERED_POSE = np.full((POSE_ROWS, 4), np.nan)


def pose_line(transform: np.ndarray | None) -> str:
    """One KITTI poses line: the (3, 4) top of ``transform`` (4, 4), row-major, 17 significant
    digits (exact float64 round trip); ``None`` gives 12 ``nan``."""
    rows = NOT_REGISTERED_POSE if transform is None else np.asarray(transform)[:POSE_ROWS]
    return " ".join(f"{value:.17g}" for value in rows.reshape(-1)) + "\n"


def result_summary(outcome, transform: np.ndarray, scale: float, map_path: Path,
                   scan_path: Path, model_dir: Path, map_cache: Path | None) -> dict:
    """The JSON summary of one registration (``uppnet-infer --json``).

    Args:
        outcome: the RegistrationOutcome. transform: (4, 4) the answer in the clouds' own units.
        scale: the factor the clouds were multiplied by before the network (``--voxel``).
        map_path, scan_path, model_dir, map_cache: recorded as given.
    """
    from uppnet_runtime.se3 import scale_transform

    result = outcome.result
    summary = result.to_json_dict()
    summary["transformation"] = np.asarray(transform, dtype=np.float64).tolist()
    summary.update({
        "map": str(map_path), "scan": str(scan_path), "model": str(model_dir), "scale": scale,
        "coarse_transformation": scale_transform(outcome.coarse_transformation,
                                                 1.0 / scale).tolist(),
        "refinement": None if outcome.refinement is None else outcome.refinement.to_dict(),
        "map_cache": None if map_cache is None else str(map_cache),
        "submaps_tried": outcome.submaps_tried,
        "pose_source": getattr(outcome, "source", "matching"),
    })
    retrieval = getattr(outcome, "retrieval", None)
    if retrieval is not None:
        summary["retrieval"] = {"half_size": retrieval.half_size,
                                "query_half_size": retrieval.query_half_size,
                                "retrieved": retrieval.retrieved.tolist(),
                                "similarities": retrieval.similarities.tolist()}
    return summary


def _progress(scans: list[Path]):
    from tqdm import tqdm

    return tqdm(scans, desc="uppnet-infer", unit="scan", file=sys.stderr, disable=None,
                dynamic_ncols=True)


def scaled_sensor_origin(args: argparse.Namespace, scale: float) -> np.ndarray | None:
    """``--sensor-origin`` in the scaled scan's units (None: the check is off)."""
    origin = getattr(args, "sensor_origin", (0.0, 0.0, 0.0))
    return None if origin is None else np.asarray(origin, np.float64) * scale


@dataclass(frozen=True, eq=False)
class MapSide:
    """The map the scans are registered against: a map index, a map cache, or (one scan, no
    cache) the map's points, scaled (``points``, prepared inside the registration) and as read
    (``raw_points``)."""

    index: object | None = None
    cache: object | None = None
    points: np.ndarray | None = None
    raw_points: np.ndarray | None = None


def open_map_side(registrar, args: argparse.Namespace, scale: float, scans: int) -> MapSide:
    """The MapSide of ``args.map`` (``--index``, ``--map-cache``, or the file itself; prepared
    once here when several ``scans`` will use it)."""
    from uppnet_runtime.io import read_point_cloud

    level = registrar.settings.geometry.level
    if getattr(args, "index", None) is not None:
        return MapSide(index=registrar.open_index(args.map, args.index, scale=scale, level=level))
    if args.map_cache is not None:
        return MapSide(cache=registrar.cached_map_index(args.map, args.map_cache, scale=scale,
                                                        level=level))
    with naming_the_file({"map": args.map}):
        raw = read_point_cloud(args.map, dtype=np.float64)
        if scans == 1:
            return MapSide(points=raw * scale, raw_points=raw)
        return MapSide(cache=registrar.index_map(
            raw * scale, with_normals=registrar.settings.refinement.enabled, level=level))


def register_scan(registrar, map_side: MapSide, scan: np.ndarray, args: argparse.Namespace,
                  scale: float):
    """The RegistrationOutcome of one scan (caller units, (Q, 3)) against ``map_side``, under
    the Registrar's settings and the scan's own options of ``args`` (gravity, sensor origin)."""
    return registrar.register_detailed(
        map_side.points, scan * scale, map_cache=map_side.cache, map_index=map_side.index,
        gravity=args.gravity, retrieval_topn=getattr(args, "retrieval_topn", None),
        sensor_origin=scaled_sensor_origin(args, scale))


def run_batch(args: argparse.Namespace, registrar) -> int:
    """Register every scan of ``args.scans`` against ``args.map`` (see the module docstring).

    ``args`` carries the parsed ``uppnet-infer`` options; ``registrar`` is the loaded
    Registrar. Returns the batch exit status.
    """
    from uppnet_runtime.io import read_point_cloud

    scale = 1.0 if args.voxel is None else registrar.config.geometry.voxel / args.voxel
    map_side = open_map_side(registrar, args, scale, scans=len(args.scans))
    bad_scans = not_registered = 0
    with ExitStack() as outputs:
        poses = outputs.enter_context(atomic_write(args.poses, "w")) if args.poses else None
        lines = outputs.enter_context(atomic_write(args.json, "w")) if args.json else None
        progress = _progress(list(args.scans))
        for index, scan_path in enumerate(progress):
            try:
                scan = read_point_cloud(scan_path, dtype=np.float64)
                with naming_the_file({"query": scan_path}):
                    outcome = register_scan(registrar, map_side, scan, args, scale)
            except UppnetError as exc:
                bad_scans += 1
                _write_unreadable(progress, poses, lines, index, scan_path, exc)
                continue
            not_registered += not outcome.result.registered
            _write_answer(progress, poses, lines, index, scan_path, outcome, scale, args,
                          registrar)
        progress.close()
    total = len(args.scans)
    print(f"{total - bad_scans - not_registered} of {total} scans registered, {not_registered} "
          f"not registered, {bad_scans} unreadable")
    if bad_scans:
        return EXIT_BAD_INPUT
    return EXIT_NOT_REGISTERED if not_registered else EXIT_REGISTERED


def _write_unreadable(progress, poses, lines, index: int, scan_path: Path, exc: Exception) -> None:
    progress.write(f"error: {exc}", file=sys.stderr)
    if poses is not None:
        poses.write(pose_line(None))
    if lines is not None:
        lines.write(json.dumps({"index": index, "scan": str(scan_path), "registered": False,
                                "transformation": None, "error": str(exc)}) + "\n")


def _write_answer(progress, poses, lines, index: int, scan_path: Path, outcome, scale: float,
                  args: argparse.Namespace, registrar) -> None:
    from uppnet_runtime.se3 import scale_transform

    result = outcome.result
    transform = scale_transform(result.transformation, 1.0 / scale)
    progress.write(f"{scan_path}: {'registered' if result.registered else 'NOT registered'}"
                   f" ({result.reason}); inliers {result.inlier_count}, "
                   f"t = {np.array2string(transform[:3, 3], precision=3)}")
    if poses is not None:
        poses.write(pose_line(transform if result.registered else None))
    if lines is not None:
        summary = result_summary(outcome, transform, scale, args.map, scan_path,
                                 registrar.model_dir, args.map_cache)
        summary["index"] = index
        lines.write(json.dumps(summary) + "\n")
