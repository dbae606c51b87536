"""Batch relocalisation: ``uppnet-infer MAP SCAN [SCAN ...] --poses poses.txt [--json out.jsonl]``.

The model is loaded once and the map prepared once per scale the scans are processed at
(``Registrar.index_map``, or ``Registrar.cached_map_index`` with ``--map-cache``; a scan's scale
comes from its extent, ``uppnet_runtime.scales``); every scan is then registered against that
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


def result_summary(outcome, transform: np.ndarray, base: float, map_path: Path,
                   scan_path: Path, registrar, map_cache: Path | None) -> dict:
    """The JSON summary of one registration (``uppnet-infer --json``).

    Args:
        outcome: the RegistrationOutcome of ``register_scan`` (``outcome.scale``: the scale the
            clouds were processed at). transform: (4, 4) the answer in the clouds' own units.
        base: the factor ``--voxel`` gives (1 without). registrar: the Registrar (its model
            folder and voxel are recorded). map_path, scan_path, map_cache: recorded as given
            (the map cache as the file of the scan's scale).
    """
    from uppnet_runtime.scales import scaled_cache_path
    from uppnet_runtime.se3 import scale_transform

    result, choice = outcome.result, outcome.scale
    summary = result.to_json_dict()
    summary["transformation"] = np.asarray(transform, dtype=np.float64).tolist()
    summary.update({
        "map": str(map_path), "scan": str(scan_path), "model": str(registrar.model_dir),
        "precision": getattr(registrar.blocks, "precision", "float32"),
        "providers": list(getattr(registrar.blocks, "providers", ())),
        "scale": choice.scale,
        "scale_choice": choice.summary(registrar.config.geometry.voxel, base),
        "coarse_transformation": scale_transform(outcome.coarse_transformation,
                                                 1.0 / choice.scale).tolist(),
        "refinement": None if outcome.refinement is None else outcome.refinement.to_dict(),
        "map_cache": None if map_cache is None
        else str(scaled_cache_path(map_cache, choice.scale / base)),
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


def base_scale(registrar, args: argparse.Namespace) -> float:
    """The factor that brings the clouds' units to the model's (``--voxel``; 1 without)."""
    return 1.0 if args.voxel is None else registrar.config.geometry.voxel / args.voxel


@dataclass(frozen=True, eq=False)
class MapSide:
    """The map at one scale: a map index, a map cache, or (one scan, no cache) the map's
    points, scaled (``points``, prepared inside the registration) and as read
    (``raw_points``)."""

    index: object | None = None
    cache: object | None = None
    points: np.ndarray | None = None
    raw_points: np.ndarray | None = None


class MapSides:
    """The map the scans of ``args`` are registered against, opened once per scale they are
    processed at (``uppnet_runtime.scales``): ``--index`` (its one scale), ``--map-cache``
    (one cache file per scale, ``scales.scaled_cache_path``), or the file itself (prepared
    once per scale when several ``scans`` will use it)."""

    def __init__(self, registrar, args: argparse.Namespace, scans: int):
        from uppnet_runtime.scales import MapScales

        self.registrar, self.args, self.scans = registrar, args, scans
        self.base = base_scale(registrar, args)
        self.model_voxel = registrar.config.geometry.voxel
        self.sides = MapScales(self._open)

    def choose(self, scan: np.ndarray):
        """The ScaleChoice of ``scan`` (caller units): the ladder's by its extent, unless
        ``--voxel``, an index or a settings without a ladder fix it."""
        from uppnet_runtime.scales import fixed_scale

        ladder = self.registrar.settings.geometry.scales
        if getattr(self.args, "index", None) is not None:
            return self._index_choice(scan, ladder)
        if self.args.voxel is not None or ladder is None:
            return fixed_scale(scan, self.base, "--voxel" if self.args.voxel is not None
                               else "fixed", model_voxel=self.model_voxel)
        return ladder.choose(scan, self.base, self.model_voxel)

    def _index_choice(self, scan: np.ndarray, ladder):
        """With ``--index``: the ladder's choice when an index of its factor lies beside the
        given one (``uppnet-index --scales``), else the index's own scale (noting the factor
        the scan's extent asked for)."""
        from uppnet_runtime.map_index import is_index_folder
        from uppnet_runtime.scales import ScaleChoice, fixed_scale, scaled_cache_path

        if ladder is None:
            return fixed_scale(scan, self.base, "index", model_voxel=self.model_voxel)
        choice = ladder.choose(scan, self.base, self.model_voxel)
        if choice.factor == 1.0 or is_index_folder(scaled_cache_path(self.args.index,
                                                                      choice.factor)):
            return choice
        return ScaleChoice(scale=self.base, factor=1.0, extent=choice.extent, chosen_by="index",
                           wanted_factor=choice.factor)

    def at(self, scale: float) -> MapSide:
        """The MapSide at ``scale`` (opened now on its first need)."""
        return self.sides.at(scale)

    def _open(self, scale: float) -> MapSide:
        from uppnet_runtime.io import read_point_cloud
        from uppnet_runtime.scales import scaled_cache_path

        registrar, args = self.registrar, self.args
        level = registrar.settings.geometry.level
        if getattr(args, "index", None) is not None:
            path = scaled_cache_path(args.index, scale / self.base)
            return MapSide(index=registrar.open_index(args.map, path, scale=scale, level=level))
        if args.map_cache is not None:
            path = scaled_cache_path(args.map_cache, scale / self.base)
            return MapSide(cache=registrar.cached_map_index(args.map, path, scale=scale,
                                                            level=level))
        with naming_the_file({"map": args.map}):
            raw = read_point_cloud(args.map, dtype=np.float64)
            if self.scans == 1:
                return MapSide(points=raw * scale, raw_points=raw)
            return MapSide(cache=registrar.index_map(
                raw * scale, with_normals=registrar.settings.refinement.enabled, level=level))


def register_scan(registrar, map_sides: MapSides, scan: np.ndarray, args: argparse.Namespace):
    """The RegistrationOutcome of one scan (caller units, (Q, 3)) against ``map_sides`` at the
    scan's scale (``outcome.scale``), under the Registrar's settings and the scan's own options
    of ``args`` (gravity, sensor origin); its transformations are in the scaled units
    (``caller_transform`` brings them back)."""
    from dataclasses import replace

    choice = map_sides.choose(scan)
    map_side = map_sides.at(choice.scale)
    outcome = registrar.register_detailed(
        map_side.points, scan * choice.scale, map_cache=map_side.cache, map_index=map_side.index,
        gravity=args.gravity, retrieval_topn=getattr(args, "retrieval_topn", None),
        sensor_origin=scaled_sensor_origin(args, choice.scale), scale_factor=choice.factor)
    return replace(outcome, scale=choice)


def caller_transform(outcome) -> np.ndarray:
    """The outcome's (4, 4) query -> map transformation in the caller's units."""
    from uppnet_runtime.se3 import scale_transform

    return scale_transform(outcome.result.transformation, 1.0 / outcome.scale.scale)


def run_batch(args: argparse.Namespace, registrar) -> int:
    """Register every scan of ``args.scans`` against ``args.map`` (see the module docstring).

    ``args`` carries the parsed ``uppnet-infer`` options; ``registrar`` is the loaded
    Registrar. Returns the batch exit status.
    """
    from uppnet_runtime.io import read_point_cloud

    map_sides = MapSides(registrar, args, scans=len(args.scans))
    bad_scans = not_registered = 0
    with ExitStack() as outputs:
        poses = outputs.enter_context(atomic_write(args.poses, "w")) if args.poses else None
        lines = outputs.enter_context(atomic_write(args.json, "w")) if args.json else None
        progress = _progress(list(args.scans))
        for index, scan_path in enumerate(progress):
            try:
                scan = read_point_cloud(scan_path, dtype=np.float64)
                with naming_the_file({"query": scan_path}):
                    outcome = register_scan(registrar, map_sides, scan, args)
            except UppnetError as exc:
                bad_scans += 1
                _write_unreadable(progress, poses, lines, index, scan_path, exc)
                continue
            not_registered += not outcome.result.registered
            _write_answer(progress, poses, lines, index, scan_path, outcome, args, registrar)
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


def _write_answer(progress, poses, lines, index: int, scan_path: Path, outcome,
                  args: argparse.Namespace, registrar) -> None:
    result = outcome.result
    transform = caller_transform(outcome)
    progress.write(f"{scan_path}: {'registered' if result.registered else 'NOT registered'}"
                   f" ({result.reason}); inliers {result.inlier_count}, "
                   f"t = {np.array2string(transform[:3, 3], precision=3)}")
    if poses is not None:
        poses.write(pose_line(transform if result.registered else None))
    if lines is not None:
        summary = result_summary(outcome, transform, base_scale(registrar, args), args.map,
                                 scan_path, registrar, args.map_cache)
        summary["index"] = index
        lines.write(json.dumps(summary) + "\n")
