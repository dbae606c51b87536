"""`uppnet-infer MAP SCAN`: register a scan against a map with an exported UPPNet (no torch).

    uppnet-infer MAP SCAN [--model DIR] [--json OUT] [--save-aligned OUT.ply] [--voxel V]
                 [--topk K] [--no-submap] [--no-structured] [--no-refine] [--seed S]
                 [--threads N] [--map-cache FILE]

MAP and SCAN: .ply .pcd .xyz .bin .npy (uppnet_runtime.io.read_point_cloud).

--model: a model folder (manifest.json + ONNX graphs). Default: $UPPNET_MODEL_DIR when set, else
    the shipped ``models/uppnet-default`` of the repository this package is installed from
    (``<repo>/models/uppnet-default``, found relative to this file).
--voxel V: the voxel size, in the clouds' own units, that matches the model's training voxel
    (manifest config ``voxel``). Both clouds are scaled by ``config.geometry.voxel / V`` before the
    network sees them and the translation is scaled back, so clouds in other units or of another
    resolution can use the same model. Default: the model's voxel (no scaling).
--map-cache FILE: the map's pyramid and backbone features (uppnet_runtime.pipeline.MapCache).
    When FILE exists and was built from these map bytes with this model it is reused; when it is
    a stale cache it is rebuilt and rewritten; a file that is not a map cache is refused.

Prints the 4x4 transform (query -> map) and a summary. Exit status: 0 registered, 1 not
registered, 2 bad input or bad model (one ``error:`` line on stderr, no traceback). Only the
files named by --json, --save-aligned and --map-cache are written, and never over MAP or SCAN.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

from uppnet_runtime.errors import EXIT_BAD_INPUT, UppnetError, run_command

EXIT_REGISTERED = 0
EXIT_NOT_REGISTERED = 1

MODEL_DIR_VARIABLE = "UPPNET_MODEL_DIR"
DEFAULT_MODEL_NAME = "uppnet-default"


def default_model_dir() -> Path:
    """$UPPNET_MODEL_DIR, else ``<repository>/models/uppnet-default`` beside this package."""
    override = os.environ.get(MODEL_DIR_VARIABLE)
    if override:
        return Path(override)
    return Path(__file__).resolve().parent.parent / "models" / DEFAULT_MODEL_NAME


class _Parser(argparse.ArgumentParser):
    """argparse that reports errors as one ``error:`` line and exit status 2."""

    def error(self, message: str):
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_BAD_INPUT)


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _positive_float(text: str) -> float:
    value = float(text)
    if not np.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="uppnet-infer",
                     description="Register a small scan against a large map (UPPNet, ONNX "
                                 "runtime). Exit 0 registered, 1 not registered, 2 bad input.")
    parser.add_argument("map", type=Path, help="map point cloud (.ply .pcd .xyz .bin .npy)")
    parser.add_argument("scan", type=Path, help="query scan (.ply .pcd .xyz .bin .npy)")
    parser.add_argument("--model", type=Path, default=None,
                        help="model folder (default: $UPPNET_MODEL_DIR or the shipped "
                             "models/uppnet-default)")
    parser.add_argument("--json", type=Path, default=None, help="write the result as JSON here")
    parser.add_argument("--save-aligned", type=Path, default=None,
                        help="write the scan moved into map coordinates (.ply or .npy)")
    parser.add_argument("--voxel", type=_positive_float, default=None,
                        help="voxel size of the clouds' units matching the model's voxel "
                             "(default: the model's)")
    parser.add_argument("--topk", type=_positive_int, default=None,
                        help="submaps to match (default: the model's submap_topk)")
    parser.add_argument("--no-submap", action="store_true",
                        help="match against the whole map (no submap proposal)")
    parser.add_argument("--no-structured", action="store_true",
                        help="skip structured matching")
    parser.add_argument("--no-refine", action="store_true",
                        help="skip the final point-to-plane ICP")
    parser.add_argument("--seed", type=int, default=0, help="RANSAC seed")
    parser.add_argument("--threads", type=_positive_int, default=None,
                        help="threads (default: all cores)")
    parser.add_argument("--map-cache", type=Path, default=None,
                        help="map cache file to reuse or create")
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_command(_run, build_parser().parse_args(argv))


def _check_outputs(args: argparse.Namespace) -> None:
    inputs = {args.map.resolve(): "MAP", args.scan.resolve(): "SCAN"}
    outputs = [(args.json, "--json"), (args.save_aligned, "--save-aligned"),
               (args.map_cache, "--map-cache")]
    named = [(path.resolve(), flag) for path, flag in outputs if path is not None]
    for path, flag in named:
        if path in inputs:
            raise UppnetError(f"{flag} would overwrite the {inputs[path]} input", path)
        if path.is_dir():
            raise UppnetError(f"{flag} names a folder", path)
    if len({path for path, _ in named}) != len(named):
        raise UppnetError("--json, --save-aligned and --map-cache must name different files")
    if args.save_aligned is not None and args.save_aligned.suffix.lower() not in (".ply", ".npy"):
        raise UppnetError("--save-aligned must end in .ply or .npy", args.save_aligned)


def _run(args: argparse.Namespace) -> int:
    from uppnet_runtime.io import read_point_cloud, write_point_cloud
    from uppnet_runtime.pipeline import Registrar, scale_transform

    _check_outputs(args)
    for path, what in ((args.map, "map"), (args.scan, "scan")):
        if not path.is_file():
            raise UppnetError(f"{what} file not found", path)
    registrar = Registrar(args.model if args.model is not None else default_model_dir(),
                          threads=args.threads)
    config = registrar.config
    scale = 1.0 if args.voxel is None else config.geometry.voxel / args.voxel

    scan = read_point_cloud(args.scan)
    cache = None
    map_points = None
    if args.map_cache is not None:
        cache = registrar.cached_map_index(args.map, args.map_cache, scale=scale)
    else:
        map_points = read_point_cloud(args.map)
    outcome = registrar.register_detailed(
        None if map_points is None else map_points * np.float32(scale), scan * np.float32(scale),
        seed=args.seed, topk=args.topk, use_submaps=not args.no_submap,
        use_structured=not args.no_structured, refine=not args.no_refine, map_cache=cache)
    result = outcome.result
    transform = scale_transform(result.transformation, 1.0 / scale)

    print("transform (query -> map):")
    for row in transform:
        print("  " + " ".join(f"{value: .6f}" for value in row))
    print(result.reason)
    print(f"inliers {result.inlier_count} of {result.num_correspondences} correspondences "
          f"(ratio {result.inlier_ratio:.3f}), submap {result.submap_index}")
    if outcome.refinement is not None:
        refinement = outcome.refinement
        print(f"refine (point-to-plane ICP): fitness {refinement.fitness_before:.3f} -> "
              f"{refinement.fitness_after:.3f}, rmse {refinement.rmse_before:.3f} -> "
              f"{refinement.rmse_after:.3f}, {'accepted' if refinement.accepted else 'rejected'}")
    stages = {name: seconds for name, seconds in result.timings.items() if name != "total"}
    total = result.timings.get("total", sum(stages.values()))
    print(f"time {total:.2f} s (" + ", ".join(f"{name} {seconds:.2f}"
                                             for name, seconds in stages.items()) + ")")

    if args.json is not None:
        summary = result.to_json_dict()
        summary["transformation"] = transform.tolist()
        summary.update({
            "map": str(args.map), "scan": str(args.scan), "model": str(registrar.model_dir),
            "scale": scale,
            "coarse_transformation": scale_transform(outcome.coarse_transformation,
                                                     1.0 / scale).tolist(),
            "refinement": None if outcome.refinement is None else outcome.refinement.to_dict(),
            "map_cache": None if args.map_cache is None else str(args.map_cache),
        })
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=2) + "\n")
    if args.save_aligned is not None:
        aligned = scan.astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]
        write_point_cloud(args.save_aligned, aligned)
    return EXIT_REGISTERED if result.registered else EXIT_NOT_REGISTERED


if __name__ == "__main__":
    sys.exit(main())
