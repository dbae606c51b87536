"""`uppnet-infer MAP SCAN [SCAN ...]`: register scans against a map with an exported UPPNet (no torch).

    uppnet-infer MAP SCAN [SCAN ...] [--model DIR] [--json OUT] [--poses POSES.txt]
                 [--save-aligned OUT.ply] [--plot CHECK.png] [--voxel V] [--topk K]
                 [--max-submaps N]
                 [--no-submap] [--no-structured] [--no-refine] [--seed S] [--threads N]
                 [--map-cache FILE | --index FILE.uppidx] [--gravity GX,GY,GZ] [--assume-upright]
                 [--min-confidence C] [--ray [ADDRESS] [--workers N] [--worker-threads T]]

MAP and SCAN: .ply .pcd .xyz .las .laz .bin .npy (uppnet_runtime.io.read_point_cloud).

--model: a model folder (manifest.json + ONNX graphs). Default: $UPPNET_MODEL_DIR when set, else
    the shipped ``uppnet-default`` installed as package data of ``uppnet_models`` (the
    repository's ``models/`` folder; uppnet_runtime.model_location).
--poses FILE: KITTI-format poses, one 3x4 row-major line per scan (12 ``nan`` for a scan that is
    not registered; uppnet_runtime.batch).
--plot FILE.png: a top-down check picture of the answer (one scan; needs matplotlib;
    uppnet_runtime.plot).
--voxel V: the voxel size, in the clouds' own units, that matches the model's training voxel
    (manifest config ``voxel``). Both clouds are scaled by ``config.geometry.voxel / V`` before the
    network sees them and the translation is scaled back, so clouds in other units or of another
    resolution can use the same model; it fixes the scale for every scan. Default: the clouds
    are in the model's units and each scan's scale is chosen from its extent (``--scales``).
--scales F1,F2,...: the factors a scan's scale is chosen from (default 1,2): a scan that spans
    fewer than the ladder's ``min_extent`` model voxels is processed at the smallest factor that
    brings it there (a 10 m scan at twice the model's scale), the map prepared once per factor
    used (with --map-cache, one cache file per factor beside FILE: ``FILE.x2.npz``); ``1``
    keeps every scan at the model's scale; the answer names the scale (uppnet_runtime.scales).
--map-cache FILE: the map's pyramid and backbone features (uppnet_runtime.pipeline.MapCache).
    When FILE exists and was built from these map bytes with this model it is reused; when it is
    a stale cache it is rebuilt and rewritten; a file that is not a map cache is refused.
--index FILE.uppidx: a prepared map index (``uppnet-index MAP --out FILE``; uppnet_runtime.
    map_index): the scan's descriptor retrieves the index's best submaps (``--retrieval-topn N``;
    default the index's setting) and only those are attended and matched. An index built by another model, from other map bytes, or with
    another --voxel / --assume-upright is refused with one line naming it; never written.
--gravity GX,GY,GZ: the scan's gravity (pointing down, scan coordinates), e.g. from an IMU; by
    default both clouds are levelled by their dominant plane (uppnet_runtime.local_frame).
--assume-upright: no levelling (both clouds' z axes point up). --max-tilt DEG: level by the
    largest plane within DEG of the clouds' z (a handheld or tilted-mount sensor; indoors the
    largest plane is often a wall or the ceiling); a map cache or index records it.
--sensor-origin X,Y,Z|none: where the scanner stood in scan coordinates (default 0,0,0, a LiDAR
    scan's own frame); the verification counts map points the pose puts in the scan's free
    space. 'none' (a cloud merged from several scans) skips that check.
--topk K / --max-submaps N: by default the ranked submaps are searched adaptively (the model's
    ``submap_topk`` first, then 3 more per round until an answer is registered with at least
    the stop confidence, at most N; the answer is the registered round of highest confidence);
    ``--topk K`` matches exactly the K best (uppnet_runtime.search.SearchPolicy).
--stop-confidence S: the confidence that ends the adaptive search (default 0.95; 0 ends it at
    the first registered answer).
--min-confidence C: register when the calibrated confidence reaches C (default: the threshold
    the model's calibration chose for <= 1% false accepts on its validation negatives).

--ray [ADDRESS]: the batch on a Ray cluster (the extra uppnet[ray]; needs --index or
    --map-cache on a path every worker reads): one worker per --worker-threads CPUs (or
    --workers N), the same answers in scan order, a rerun with the same outputs resumes
    (uppnet_runtime.ray_batch). Without Ray installed: one error line, exit 2.

One SCAN: prints the 4x4 transform (query -> map) and a summary; --json writes one JSON object.
Exit status: 0 registered, 1 not registered, 2 bad input or bad model (one ``error:`` line on
stderr, no traceback). Several SCANs (a batch, uppnet_runtime.batch): one model load and one map
preparation, a progress bar, one line per scan; --json writes JSON lines (one object per scan);
exit 0 when all were registered, 1 when some were not, 2 when any input was bad. Only the files
named by --json, --poses, --save-aligned, --plot and --map-cache are written, never over an input.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from uppnet_runtime.arguments import (CommandParser, add_levelling_options, add_ray_options,
                                      check_ray_options, gravity_vector, levelling_of,
                                      positive_float, positive_int, scale_factors, sensor_origin,
                                      unit_interval)
from uppnet_runtime.atomic import write_text_atomic
from uppnet_runtime.batch import EXIT_NOT_REGISTERED, EXIT_REGISTERED
from uppnet_runtime.errors import UppnetError, naming_the_file, run_command
from uppnet_runtime.malloc_arenas import limit_malloc_arenas
from uppnet_runtime.model_location import (DEFAULT_MODEL_NAME, MODEL_DIR_VARIABLE,  # noqa: F401
                                           add_model_options, default_model_dir,
                                           registrar_from_args)
from uppnet_runtime.scales import ScaleLadder
from uppnet_runtime.search import SearchPolicy


def build_parser() -> argparse.ArgumentParser:
    parser = CommandParser(prog="uppnet-infer",
                           description="Register a small scan against a large map (UPPNet, ONNX "
                                       "runtime). Exit 0 registered, 1 not registered, 2 bad input.")
    parser.add_argument("map", type=Path, help="map point cloud (.ply .pcd .xyz .bin .npy)")
    parser.add_argument("scans", type=Path, nargs="+", metavar="SCAN",
                        help="query scan(s) (.ply .pcd .xyz .las .laz .bin .npy); several: a "
                             "batch against one prepared map")
    add_model_options(parser)
    _output_options(parser)
    _search_options(parser)
    _scan_options(parser)
    _map_options(parser)
    add_ray_options(parser, "register the scans")
    return parser


def _output_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", type=Path, default=None,
                        help="write the result as JSON here (JSON lines, one per scan, for "
                             "several scans)")
    parser.add_argument("--poses", type=Path, default=None,
                        help="write KITTI-format poses here: one 3x4 row-major line per scan, "
                             "12 nan when not registered")
    parser.add_argument("--plot", type=Path, default=None,
                        help="write a top-down check picture (.png; one scan; needs matplotlib)")
    parser.add_argument("--save-aligned", type=Path, default=None,
                        help="write the scan moved into map coordinates (.ply or .npy)")


def _search_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--topk", type=positive_int, default=None,
                        help="match exactly the K best-ranked submaps (the fixed mode, for "
                             "ablations; default: the adaptive search)")
    parser.add_argument("--first-submaps", type=positive_int, default=None,
                        help="submaps the adaptive search matches in its first round (default: "
                             f"the model's, else {SearchPolicy().first}), before the next ones in "
                             f"rounds of {SearchPolicy().step} while the answer is not registered")
    parser.add_argument("--max-submaps", type=positive_int, default=None,
                        help="the adaptive search's budget: at most this many submaps (default: "
                             f"the model's, else {SearchPolicy().max_submaps})")
    parser.add_argument("--stop-confidence", type=unit_interval, default=None,
                        help="the adaptive search ends at a registered answer with at least this "
                             "confidence, else goes on and keeps the most confident one "
                             f"(default: the model's, else {SearchPolicy().stop_confidence}; 0: "
                             "the first registered answer)")
    parser.add_argument("--proposal", choices=("places", "learned"), default="places",
                        help="how the submaps are ranked: by their top-down place match with the "
                             "scan (default; attends only the submaps it tries) or by the "
                             "paper's learned cross-attention proposal over every submap")
    parser.add_argument("--no-submap", action="store_true",
                        help="match against the whole map (no submap proposal)")
    parser.add_argument("--no-structured", action="store_true",
                        help="skip structured matching")
    parser.add_argument("--no-refine", action="store_true",
                        help="skip the final point-to-plane ICP")
    parser.add_argument("--seed", type=int, default=0, help="RANSAC seed")
    parser.add_argument("--min-confidence", type=unit_interval, default=None,
                        help="register when the calibrated confidence reaches this (default: "
                             "the model's threshold; needs a calibrated model)")


def _scan_options(parser: CommandParser) -> None:
    parser.add_argument("--voxel", type=positive_float, default=None,
                        help="voxel size of the clouds' units matching the model's voxel "
                             "(default: the model's)")
    parser.add_argument("--scales", type=scale_factors, default=ScaleLadder().factors,
                        metavar="F1,F2,...",
                        help="scale factors a scan's scale is chosen from by its extent (default "
                             "1,2; 1: the model's scale for every scan; --voxel fixes it)")
    parser.add_vector_argument("--gravity", type=gravity_vector, default=None, metavar="GX,GY,GZ",
                        help="gravity in scan coordinates (pointing down, e.g. from an IMU); "
                             "levels the scan instead of its dominant plane")
    parser.add_vector_argument("--sensor-origin", type=sensor_origin, default=(0.0, 0.0, 0.0),
                        metavar="X,Y,Z|none",
                        help="where the scanner stood, in scan coordinates, for the "
                             "verification's free-space check (default: the origin, as in a "
                             "LiDAR scan; 'none' for a cloud merged from several scans)")
    add_levelling_options(parser, "the clouds")
    parser.add_argument("--threads", type=positive_int, default=None,
                        help="threads (default: all cores)")


def _map_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--map-cache", type=Path, default=None,
                        help="map cache file to reuse or create")
    parser.add_argument("--index", type=Path, default=None,
                        help="prepared map index (uppnet-index MAP --out FILE) to query")
    parser.add_argument("--retrieval-topn", type=positive_int, default=None,
                        help="with --index: submaps the retrieval keeps (default: the index's)")


def runtime_config(args: argparse.Namespace, base=None):
    """The RuntimeConfig of the parsed options (one field per option) over ``base`` (a
    Registrar's ``model_settings``: the model's runtime defaults; None: the plain defaults),
    which keeps the fields of the search options not given."""
    from dataclasses import replace

    from uppnet_runtime.settings import GeometrySettings, RuntimeConfig

    base = RuntimeConfig() if base is None else base
    given = {name: value for name, value in (("first", args.first_submaps),
                                             ("max_submaps", args.max_submaps),
                                             ("stop_confidence", args.stop_confidence))
             if value is not None}
    search = base.search.replace(topk=args.topk, use_submaps=not args.no_submap,
                                 use_structured=not args.no_structured, seed=args.seed, **given)
    geometry = GeometrySettings(level=levelling_of(args),
                                scales=ScaleLadder(factors=args.scales))
    verification = base.verification if args.min_confidence is None else \
        replace(base.verification, min_confidence=args.min_confidence)
    return base.with_place_ranking(args.proposal == "places").replace(
        geometry=geometry, search=search, verification=verification,
        refinement=replace(base.refinement, enabled=not args.no_refine))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.scan = args.scans[0]
    limit_malloc_arenas()   # before onnxruntime and the beside thread exist
    return run_command(_run, args)


OUTPUT_FLAGS = (("json", "--json"), ("poses", "--poses"), ("save_aligned", "--save-aligned"),
                ("plot", "--plot"), ("map_cache", "--map-cache"))


def _check_outputs(args: argparse.Namespace) -> None:
    inputs = {path.resolve(): "SCAN" for path in args.scans}
    inputs[args.map.resolve()] = "MAP"
    named = [(getattr(args, name).resolve(), flag) for name, flag in OUTPUT_FLAGS
             if getattr(args, name) is not None]
    for path, flag in named:
        if path in inputs:
            raise UppnetError(f"{flag} would overwrite the {inputs[path]} input", path)
        if path.is_dir():
            raise UppnetError(f"{flag} names a folder", path)
    if args.index is not None and args.map_cache is not None:
        raise UppnetError("--index and --map-cache exclude each other", args.index)
    if args.index is not None and args.no_submap:
        raise UppnetError("--index always proposes submaps; it excludes --no-submap", args.index)
    if args.index is not None and args.index.resolve() in {p for p, _ in named}:
        raise UppnetError("--index names an output file", args.index)
    if len({path for path, _ in named}) != len(named):
        raise UppnetError(", ".join(flag for _, flag in OUTPUT_FLAGS) + " must name different files")
    if args.save_aligned is not None and args.save_aligned.suffix.lower() not in (".ply", ".npy"):
        raise UppnetError("--save-aligned must end in .ply or .npy", args.save_aligned)
    check_ray_options(args)
    if len(args.scans) > 1 or args.ray is not None:
        for name, flag in (("save_aligned", "--save-aligned"), ("plot", "--plot")):
            if getattr(args, name) is not None:
                raise UppnetError(f"{flag} takes one SCAN without --ray" if args.ray is not None
                                  else f"{flag} takes one SCAN, {len(args.scans)} were given")
    if args.plot is not None:
        from uppnet_runtime.plot import PLOT_SUFFIX, require_matplotlib

        if args.plot.suffix.lower() != PLOT_SUFFIX:
            raise UppnetError(f"--plot must end in {PLOT_SUFFIX}", args.plot)
        require_matplotlib()


def _check_inputs(args: argparse.Namespace) -> None:
    """Every input file exists (before the model loads): one line naming the first missing one."""
    for path, what in [(args.map, "map")] + [(scan, "scan") for scan in args.scans]:
        if not path.is_file():
            raise UppnetError(f"{what} file not found", path)


def _run(args: argparse.Namespace) -> int:
    """One scan: a batch of one (``uppnet_runtime.batch``), with the one-scan outputs."""
    from uppnet_runtime.batch import MapSides, caller_transform, register_scan, run_batch
    from uppnet_runtime.io import read_point_cloud

    _check_outputs(args)
    _check_inputs(args)
    if args.ray is not None:
        from uppnet_runtime.ray_batch import run_distributed

        return run_distributed(args)
    registrar = registrar_from_args(args, threads=args.threads)
    registrar.settings = runtime_config(args, registrar.settings)
    if len(args.scans) > 1:
        return run_batch(args, registrar)
    scan = read_point_cloud(args.scan, dtype=np.float64)
    map_sides = MapSides(registrar, args, scans=1)
    with naming_the_file({"map": args.map, "query": args.scan}):
        outcome = register_scan(registrar, map_sides, scan, args)
    transform = caller_transform(outcome)
    print(outcome.scale.describe(registrar.config.geometry.voxel, map_sides.base))
    _print_answer(outcome, transform)
    _write_one_scan_outputs(args, registrar, outcome, transform, scan,
                            map_sides.at(outcome.scale.scale), map_sides.base)
    return EXIT_REGISTERED if outcome.result.registered else EXIT_NOT_REGISTERED


def _print_answer(outcome, transform: np.ndarray) -> None:
    result = outcome.result
    print("transform (query -> map):")
    for row in transform:
        print("  " + " ".join(f"{value: .6f}" for value in row))
    print(result.reason)
    print(f"inliers {result.inlier_count} of {result.num_correspondences} correspondences "
          f"(ratio {result.inlier_ratio:.3f}), submap {result.submap_index} "
          f"({outcome.submaps_tried} submap{'' if outcome.submaps_tried == 1 else 's'} matched)")
    if result.levelling:
        print(f"levelling: scan turned {result.levelling['query_turned_deg']:.1f} deg, map "
              f"{result.levelling['map_turned_deg']:.1f} deg (0: left as it is)")
    if outcome.refinement is not None:
        refinement = outcome.refinement
        print(f"refine (point-to-plane ICP): fitness {refinement.fitness_before:.3f} -> "
              f"{refinement.fitness_after:.3f}, rmse {refinement.rmse_before:.3f} -> "
              f"{refinement.rmse_after:.3f}, {'accepted' if refinement.accepted else 'rejected'}")
    stages = {name: seconds for name, seconds in result.timings.items() if name != "total"}
    total = result.timings.get("total", sum(stages.values()))
    print(f"time {total:.2f} s (" + ", ".join(f"{name} {seconds:.2f}"
                                             for name, seconds in stages.items()) + ")")


def _write_one_scan_outputs(args: argparse.Namespace, registrar, outcome, transform: np.ndarray,
                            scan: np.ndarray, map_side, base: float) -> None:
    from uppnet_runtime.batch import pose_line, result_summary
    from uppnet_runtime.io import read_point_cloud, write_point_cloud

    result = outcome.result
    if args.json is not None:
        summary = result_summary(outcome, transform, base, args.map, args.scan, registrar,
                                 args.map_cache)
        write_text_atomic(args.json, json.dumps(summary, indent=2) + "\n")
    if args.poses is not None:
        write_text_atomic(args.poses, pose_line(transform if result.registered else None))
    if args.save_aligned is not None:
        aligned = scan.astype(np.float64) @ transform[:3, :3].T + transform[:3, 3]
        write_point_cloud(args.save_aligned, aligned)
    if args.plot is not None:
        from uppnet_runtime.plot import render_check_plot

        map_points = read_point_cloud(args.map) if map_side.raw_points is None \
            else map_side.raw_points
        render_check_plot(args.plot, map_points, scan, transform, result, outcome.refinement,
                          scan_name=args.scan.name)


if __name__ == "__main__":
    sys.exit(main())
