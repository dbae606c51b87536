"""``uppnet-data 3dmatch`` and ``uppnet-data scannet``: pair indexes of the real indoor datasets.

    uppnet-data 3dmatch ROOT --out DIR [--benchmark 3DMatch|3DLoMatch] [--gt-root GT] [--scenes S ...]
    uppnet-data scannet ROOT --out DIR [--scenes SCENE ...] [--frame-step 50] [--frames-root F]
                        [--min-depth 0.3] [--max-depth 5] [--query-voxel 0] [--map vertices|faces]

Each adds its subparser to ``uppnet-data`` (``add_3dmatch_parser`` / ``add_scannet_parser``) with
its handler as ``args.run_reader``; the layouts and conventions are in ``uppnet.data.threedmatch``
and ``uppnet.data.scannet``.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_3dmatch_parser(sub) -> argparse.ArgumentParser:
    """The ``3dmatch`` subcommand: index the pairs of a 3DMatch / 3DLoMatch benchmark."""
    from uppnet.data.threedmatch import BENCHMARKS, OVERLAP_RADIUS, STATS_VOXEL

    parser = sub.add_parser("3dmatch", help="pair index of 3DMatch / 3DLoMatch benchmark scenes (cloud_bin_*.ply, "
                                            "gt.log, gt.info); points at the original fragments")
    parser.add_argument("root", type=Path, help="a folder of scene folders (or one scene folder) with cloud_bin_*.ply")
    parser.add_argument("--out", type=Path, required=True, help="folder for pairs.jsonl and build.json")
    parser.add_argument("--benchmark", choices=BENCHMARKS, default="3DMatch",
                        help="the pair list: 3DMatch (overlap > 30%%) or 3DLoMatch (10-30%%) (default 3DMatch)")
    parser.add_argument("--gt-root", type=Path, default=None,
                        help="benchmark folder with <scene>/gt.log, gt.info (e.g. Predator's configs/benchmarks/"
                             "3DLoMatch); default: looked for beside the scenes")
    parser.add_argument("--scenes", nargs="+", default=None, help="only these scenes (default: all found)")
    parser.add_argument("--stats-voxel", type=float, default=STATS_VOXEL,
                        help=f"voxel (m) of the pair statistics (default {STATS_VOXEL})")
    parser.add_argument("--overlap-radius", type=float, default=OVERLAP_RADIUS,
                        help=f"overlap radius (m) where gt_overlap.log has no value (default {OVERLAP_RADIUS})")
    parser.set_defaults(run_reader=_run_3dmatch)
    return parser


def _run_3dmatch(args: argparse.Namespace) -> int:
    from uppnet.data.threedmatch import IndoorStats, build_3dmatch_index
    from uppnet_runtime.errors import UppnetError

    if not (args.stats_voxel > 0 and args.overlap_radius > 0):
        raise UppnetError("--stats-voxel and --overlap-radius must be positive")
    index = build_3dmatch_index(args.root, args.out, args.benchmark, args.gt_root, args.scenes,
                                IndoorStats(args.stats_voxel, args.overlap_radius))
    print(f"{args.benchmark}: {index} ({_count_lines(index)} pairs)")
    return 0


def add_scannet_parser(sub) -> argparse.ArgumentParser:
    """The ``scannet`` subcommand: frame-vs-scene pairs of exported ScanNet scenes."""
    from uppnet.data.scannet import MAP_SAMPLINGS, ScanNetSettings

    defaults = ScanNetSettings()
    parser = sub.add_parser("scannet", help="frame-vs-scene pairs of ScanNet scenes (the _vh_clean_2.ply mesh as "
                                            "the map, one exported depth frame as the query)")
    parser.add_argument("root", type=Path, help="a folder of scene folders such as scene0000_00 (or one scene folder)")
    parser.add_argument("--out", type=Path, required=True,
                        help="folder for pairs.jsonl, build.json, skipped.json and queries/<scene>/<frame>.npy")
    parser.add_argument("--scenes", nargs="+", default=None, help="only these scenes (default: all found)")
    parser.add_argument("--frame-step", type=int, default=defaults.frame_step,
                        help=f"every K-th exported depth frame becomes a query (default {defaults.frame_step})")
    parser.add_argument("--frames-root", type=Path, default=None,
                        help="where the exported frames are, as FRAMES_ROOT/<scene>/{depth,pose,intrinsic} "
                             "(default: in the scene folder, or its exported/ or frames/)")
    parser.add_argument("--min-depth", type=float, default=defaults.min_depth, help="metres (default %(default)s)")
    parser.add_argument("--max-depth", type=float, default=defaults.max_depth, help="metres (default %(default)s)")
    parser.add_argument("--depth-scale", type=float, default=defaults.depth_scale,
                        help="raw depth units per metre (default %(default)s: millimetres)")
    parser.add_argument("--query-voxel", type=float, default=defaults.query_voxel,
                        help="voxel (m) the queries are thinned to; 0 keeps every valid pixel (default)")
    parser.add_argument("--min-points", type=int, default=defaults.min_points,
                        help="skip frames with fewer valid points (default %(default)s)")
    parser.add_argument("--map", dest="map_sampling", choices=MAP_SAMPLINGS, default=defaults.map_sampling,
                        help="the map: the mesh's vertices (default; the original file) or points sampled on its "
                             "faces (written to OUT/maps/<scene>.npy)")
    parser.add_argument("--map-density", type=float, default=defaults.map_density,
                        help="points per square metre for --map faces (default %(default)s)")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="seed of the face sampling")
    parser.set_defaults(run_reader=_run_scannet)
    return parser


def _run_scannet(args: argparse.Namespace) -> int:
    from uppnet.data.scannet import ScanNetSettings, build_scannet_index

    settings = ScanNetSettings(frame_step=args.frame_step, min_depth=args.min_depth, max_depth=args.max_depth,
                               depth_scale=args.depth_scale, query_voxel=args.query_voxel,
                               min_points=args.min_points, map_sampling=args.map_sampling,
                               map_density=args.map_density, seed=args.seed)
    index = build_scannet_index(args.root, args.out, args.scenes, settings, args.frames_root)
    print(f"scannet: {index} ({_count_lines(index)} pairs)")
    return 0


def _count_lines(path: Path) -> int:
    with open(path) as handle:
        return sum(1 for line in handle if line.strip())
