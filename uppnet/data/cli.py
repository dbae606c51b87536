"""``uppnet-data``: simulate KITTI-layout LiDAR sequences, build KITTI-UPP pairs, check an index.

    uppnet-data synth --root DIR --sequences 00 01 --frames 1000 --sensor hdl64 --seed 0 [--style suburban]
    uppnet-data kitti-upp --root DIR --range 300 --hop 10 --split train --out OUT [--map-root DIR2]
    uppnet-data kitti-pairwise --root DIR --out OUT [--split test] [--min-distance 10] [--refine-gt]
    uppnet-data negatives --index OUT/val/pairs.jsonl --count 120 --out OUT/val-negatives
    uppnet-data merge --out ALL/train.jsonl OUT1/train/pairs.jsonl OUT2/train/pairs.jsonl
    uppnet-data check OUT/test/pairs.jsonl
    uppnet-data grid --root DIR --out GRID [--cells all|300x10,500x25] [--yaw-seed 0]
    uppnet-data stats --root DIR --sequences 00 --frames 0 10 20
    uppnet-data 3dmatch ROOT --out DIR [--benchmark 3DMatch|3DLoMatch] [--gt-root GT]
    uppnet-data scannet ROOT --out DIR [--scenes scene0000_00 ...] [--frame-step 50]
    uppnet-data indoor scenes|split|scannet-pairs|fragments|handheld ...   (uppnet.data.indoor.cli)

Outputs are resumable: a finished file is never rebuilt. Bad input prints ``error: ...`` and
exits with code 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from uppnet_runtime.errors import run_command


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="uppnet-data", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    _add_synth_parser(sub)
    _add_kitti_upp_parser(sub)
    _add_kitti_pairwise_parser(sub)
    _add_pair_parsers(sub)
    _add_stats_parser(sub)
    _add_grid_parser(sub)

    from uppnet.data.indoor.cli import add_parser as add_indoor_parser

    add_indoor_parser(sub)
    _add_check_parser(sub)

    from uppnet.data.reader_commands import add_3dmatch_parser, add_scannet_parser

    add_3dmatch_parser(sub)
    add_scannet_parser(sub)
    return parser


def _add_synth_parser(sub) -> None:
    """``uppnet-data synth``: simulate LiDAR sequences."""
    from uppnet.data.lidar import REALISM, SENSORS
    from uppnet.data.styles import CLUTTER_LEVELS, STYLES

    synth = sub.add_parser("synth", help="simulate LiDAR sequences in KITTI layout")
    synth.add_argument("--root", type=Path, required=True)
    synth.add_argument("--sequences", nargs="+", default=["00"])
    synth.add_argument("--frames", type=int, default=1000)
    synth.add_argument("--sensor", choices=sorted(SENSORS), default="hdl64")
    synth.add_argument("--seed", type=int, default=0)
    synth.add_argument("--threads", type=int, default=1, help="ray-casting threads (0 = all cores)")
    synth.add_argument("--blocks", type=int, nargs=2, default=None, metavar=("NX", "NY"),
                       help="world size in street blocks (default: the style's, urban 9 9, about 1.2 x 1.2 km)")
    synth.add_argument("--style", choices=list(STYLES), default="urban", help="kind of place (default urban)")
    synth.add_argument("--clutter", choices=list(CLUTTER_LEVELS), default="style",
                       help="vegetation and clutter: the style's own (default), none, or modest")
    synth.add_argument("--realism", choices=list(REALISM), default=None,
                       help="sensor effects: ego shadow, usable range, far dropout (default: off for urban, "
                            "kitti for the other styles)")


def _add_kitti_upp_parser(sub) -> None:
    """``uppnet-data kitti-upp``: map/query pairs from a KITTI-layout root."""
    from uppnet.data.kitti_upp import SPLITS, UppCriteria

    defaults = UppCriteria()
    upp = sub.add_parser("kitti-upp", help="build KITTI-UPP map/query pairs from a KITTI-layout root")
    upp.add_argument("--root", type=Path, required=True)
    upp.add_argument("--range", dest="range_", type=int, default=300)
    upp.add_argument("--hop", type=int, default=10)
    upp.add_argument("--split", choices=[*SPLITS, "all"], default="all")
    upp.add_argument("--out", type=Path, required=True)
    upp.add_argument("--map-voxel", type=float, default=defaults.map_voxel)
    upp.add_argument("--map-format", choices=["npy", "ply"], default=defaults.map_format)
    upp.add_argument("--min-query-distance", type=float, default=defaults.min_query_distance)
    upp.add_argument("--workers", type=int, default=1, help="sequences built in parallel processes")
    upp.add_argument("--sequences", nargs="+", default=None,
                     help="override the split's sequences (default: the KITTI split)")
    upp.add_argument("--map-root", type=Path, default=None,
                     help="take the maps from this root (the same sequences simulated with another sensor)")
    upp.add_argument("--negatives", type=int, default=0, metavar="N",
                     help="also write N negative pairs per split into OUT/<split>-negatives/pairs.jsonl")


def _add_kitti_pairwise_parser(sub) -> None:
    """``uppnet-data kitti-pairwise``: the balanced scan-vs-scan pairs of the KITTI odometry protocol."""
    from uppnet.data.kitti_pairwise import PairwiseCriteria
    from uppnet.data.kitti_upp import SPLITS

    defaults = PairwiseCriteria()
    pairwise = sub.add_parser("kitti-pairwise", help="scan-vs-scan pairs at least 10 m apart (the KITTI "
                                                     "odometry pairwise protocol of FCGF and its successors)")
    pairwise.add_argument("--root", type=Path, required=True, help="KITTI-layout root (real or simulated)")
    pairwise.add_argument("--out", type=Path, required=True, help="writes OUT/<split>/pairs.jsonl")
    pairwise.add_argument("--split", choices=list(SPLITS), default="test",
                          help="the KITTI split's sequences (default test: 08 09 10)")
    pairwise.add_argument("--sequences", nargs="+", default=None, help="override the split's sequences")
    pairwise.add_argument("--min-distance", type=float, default=defaults.min_distance,
                          help="metres between the two scans' sensor positions (default %(default)s)")
    pairwise.add_argument("--map-voxel", type=float, default=defaults.map_voxel,
                          help="voxel (m) of the pair statistics and of --refine-gt (default %(default)s)")
    pairwise.add_argument("--refine-gt", action="store_true",
                          help="refine each ground truth by ICP (real KITTI poses; simulated ones are exact)")


def _add_pair_parsers(sub) -> None:
    """``uppnet-data negatives`` and ``merge``: more pairs for an index, one index from several."""
    from uppnet.data.negatives import NegativeConfig

    negative_defaults = NegativeConfig()
    neg = sub.add_parser("negatives", help="negative pairs (query of no place in its map) for an index")
    neg.add_argument("--index", type=Path, required=True, help="a positive pairs.jsonl whose maps are used")
    neg.add_argument("--out", type=Path, required=True, help="folder for the negatives' pairs.jsonl")
    neg.add_argument("--count", type=int, default=negative_defaults.count)
    neg.add_argument("--seed", type=int, default=negative_defaults.seed)
    neg.add_argument("--shares", type=float, nargs=3, default=list(negative_defaults.shares),
                     metavar=("OTHER", "FAR", "CLUTTER"),
                     help="shares of other-sequence, far same-sequence and clutter negatives "
                          "(default %(default)s; 1 0 0: only scans of another sequence)")
    neg.add_argument("--root", type=Path, nargs="+", default=None,
                     help="the KITTI root(s) of the index (default: those in its build.json / merge.json)")

    merge = sub.add_parser("merge", help="one index from several (paths rewritten, sources in merge.json)")
    merge.add_argument("--out", type=Path, required=True, help="the merged pairs.jsonl")
    merge.add_argument("indexes", type=Path, nargs="+")


def _add_stats_parser(sub) -> None:
    """``uppnet-data stats``: ground share and scattering of scans."""
    stats = sub.add_parser("stats", help="ground share and scattering of scans (compare sim with real)")
    stats.add_argument("--root", type=Path, required=True)
    stats.add_argument("--sequences", nargs="+", default=["00"])
    stats.add_argument("--frames", type=int, nargs="+", default=[0])


def _add_grid_parser(sub) -> None:
    """``uppnet-data grid``: the range x hop grid of test splits."""
    from uppnet.data.grid import DEFAULT_YAW_SEED

    grid = sub.add_parser("grid", help="the paper's range x hop grid of test splits, queries turned "
                                       "by a seeded random yaw about the map's vertical")
    grid.add_argument("--root", type=Path, required=True, help="KITTI root with sequences 08-10")
    grid.add_argument("--out", type=Path, required=True,
                      help="grid folder: OUT/r<R>_h<H>/test (upright) and test-yaw (turned)")
    grid.add_argument("--cells", default="all",
                      help="comma list RANGExHOP (e.g. 300x10,500x25) or 'all': ranges 100-400 x "
                           "hops 25, 10, 5, 1 and 500x25 (default)")
    grid.add_argument("--yaw-seed", type=int, default=DEFAULT_YAW_SEED)
    grid.add_argument("--workers", type=int, default=1, help="sequences built in parallel processes")
    grid.add_argument("--sequences", nargs="+", default=None,
                      help="override the test sequences (default 08 09 10)")


def _add_check_parser(sub) -> None:
    """``uppnet-data check``: every pair's ground truth."""
    check = sub.add_parser("check", help="verify every pair's ground truth (query moved by T lies on its map)")
    check.add_argument("index", type=Path)
    check.add_argument("--max-median", type=float, default=0.2)


def _run(args: argparse.Namespace) -> int:
    if getattr(args, "run_reader", None) is not None:  # 3dmatch, scannet (uppnet.data.reader_commands)
        return args.run_reader(args)
    if args.command == "indoor":
        from uppnet.data.indoor.cli import run as run_indoor

        return run_indoor(args)
    if args.command == "synth":
        from uppnet.data.styles import DEFAULT_REALISM, world_config
        from uppnet.data.synth import synthesize_sequence

        default_world = args.style == "urban" and args.clutter == "style" and args.blocks is None
        world = None if default_world else world_config(args.style, args.blocks, args.clutter)
        realism = args.realism or DEFAULT_REALISM[args.style]
        for name in args.sequences:
            synthesize_sequence(args.root, name, args.frames, args.sensor, args.seed, world, threads=args.threads,
                                realism=realism, clutter=args.clutter)
        return 0
    if args.command == "kitti-upp":
        from uppnet.data.kitti_upp import SPLITS, UppCriteria, build_split

        criteria = UppCriteria(range_=args.range_, hop=args.hop, map_voxel=args.map_voxel,
                               map_format=args.map_format, min_query_distance=args.min_query_distance)
        splits = list(SPLITS) if args.split == "all" else [args.split]
        for split in splits:
            index = build_split(args.root, args.out, split, criteria, sequences=args.sequences,
                                workers=args.workers, map_root=args.map_root)
            print(f"{split}: {index}")
            if args.negatives > 0:
                from uppnet.data.negatives import NegativeConfig, build_negatives

                negatives = build_negatives(index, args.out / f"{split}-negatives", NegativeConfig(count=args.negatives))
                print(f"{split} negatives: {negatives}")
        return 0
    if args.command == "kitti-pairwise":
        from uppnet.data.kitti_pairwise import PairwiseCriteria, build_pairwise_split

        criteria = PairwiseCriteria(min_distance=args.min_distance, map_voxel=args.map_voxel,
                                    refine_ground_truth=args.refine_gt)
        index = build_pairwise_split(args.root, args.out, args.split, criteria, sequences=args.sequences)
        print(f"{index} ({sum(1 for _ in open(index))} pairs)")
        return 0
    if args.command == "negatives":
        from uppnet.data.negatives import NegativeConfig, build_negatives

        config = NegativeConfig(count=args.count, seed=args.seed, shares=tuple(args.shares))
        print(build_negatives(args.index, args.out, config, root=args.root))
        return 0
    if args.command == "grid":
        from uppnet.data.grid import build_grid, parse_cells

        cells = parse_cells(args.cells)
        for cell, index in zip(cells, build_grid(args.root, args.out, cells, args.yaw_seed,
                                                 workers=args.workers, sequences=args.sequences)):
            print(f"{cell.name}: {index} ({sum(1 for _ in open(index))} pairs)")
        return 0
    if args.command == "merge":
        from uppnet.data.pairs import merge_indexes

        print(merge_indexes(args.indexes, args.out))
        return 0
    if args.command == "stats":
        from uppnet.data.scan_stats import sequence_statistics

        for name in args.sequences:
            print(sequence_statistics(args.root, name, args.frames).summary())
        return 0
    from uppnet.data.check import check_index

    report = check_index(args.index, max_median=args.max_median)
    print(report.summary())
    return 0 if report.all_passed else 1


def main(argv: list[str] | None = None) -> int:
    return run_command(_run, _parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
