"""``uppnet-data indoor ...``: indoor scenes, their splits, ScanNet-style pairs and 3DMatch-style fragments.

    uppnet-data indoor scenes --out ROOT --style modern --layouts flat office studio --scenes 6 --frames 600 --seed 0
    uppnet-data indoor split --root ROOT --holdout-style loft [--ratio 12 2 5]
    uppnet-data indoor scannet-pairs --root ROOT --out OUT --split test [--negatives 100]
    uppnet-data indoor fragments --root ROOT --out OUT --split test [--frames-per-fragment 50]
    uppnet-data indoor handheld --root KITTI_ROOT --sequences 00 01 --style modern --frames 1500 --seed 0
"""

from __future__ import annotations

import argparse
from pathlib import Path


def _add_scene_selection(parser: argparse.ArgumentParser) -> None:
    """--root, --out and the scenes a pair builder reads (a split's, or named ones)."""
    parser.add_argument("--root", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--split", default="all", help="train, val, test (from ROOT/splits.json) or all")
    parser.add_argument("--scenes", nargs="+", default=None, help="these scenes instead of a split's")


def add_parser(sub) -> None:
    from uppnet.data.indoor.camera import DepthCamera
    from uppnet.data.indoor.fragments import FragmentCriteria
    from uppnet.data.indoor.handheld_lidar import HandheldLidarConfig
    from uppnet.data.indoor.scenes import DEFAULT_RATIO
    from uppnet.data.indoor.styles import LAYOUTS, STYLES
    from uppnet.data.indoor.unbalanced import ScanNetCriteria

    indoor = sub.add_parser("indoor", help="indoor scenes (flats, offices) seen by a handheld depth camera, "
                                           "buildings by a handheld LiDAR, ScanNet-style and 3DMatch-style pairs")
    commands = indoor.add_subparsers(dest="indoor_command", required=True)
    camera = DepthCamera()
    scenes = commands.add_parser("scenes", help="simulate scenes in ScanNet's exported layout (resumable)")
    scenes.add_argument("--out", type=Path, required=True, help="scenes root (ROOT/scenes/NAME/...)")
    scenes.add_argument("--style", choices=list(STYLES), default="modern")
    scenes.add_argument("--layouts", nargs="+", choices=list(LAYOUTS), default=list(LAYOUTS),
                        help="floor plan kinds, taken in turn (default: all)")
    scenes.add_argument("--scenes", type=int, default=1, help="how many scenes of this style")
    scenes.add_argument("--start", type=int, default=0, help="number of the first scene (names STYLE_LAYOUT_NNN)")
    scenes.add_argument("--frames", type=int, default=600, help="depth frames per scene (10 per second)")
    scenes.add_argument("--seed", type=int, default=0)
    scenes.add_argument("--width", type=int, default=camera.width)
    scenes.add_argument("--height", type=int, default=camera.height)
    scenes.add_argument("--holes", type=float, default=camera.holes, help="mean random holes per depth image")
    scenes.add_argument("--threads", type=int, default=1, help="ray-casting threads (0 = all cores)")

    split = commands.add_parser("split", help="train / val / test by scene (ROOT/splits.json)")
    split.add_argument("--root", type=Path, required=True)
    split.add_argument("--holdout-style", default=None, help="every scene of this style is test, and only those")
    split.add_argument("--ratio", type=int, nargs=3, default=list(DEFAULT_RATIO), metavar=("TRAIN", "VAL", "TEST"))
    split.add_argument("--seed", type=int, default=0)

    s = ScanNetCriteria()
    pairs = commands.add_parser("scannet-pairs", help="one depth frame against its scene's fused reconstruction")
    _add_scene_selection(pairs)
    pairs.add_argument("--map-voxel", type=float, default=s.map_voxel)
    pairs.add_argument("--map-max-depth", type=float, default=s.map_max_depth)
    pairs.add_argument("--query-every", type=int, default=s.query_every)
    pairs.add_argument("--query-voxel", type=float, default=s.query_voxel)
    pairs.add_argument("--min-valid", type=float, default=s.min_valid, help="least share of valid pixels of a query")
    pairs.add_argument("--negatives", type=int, default=0, metavar="N",
                       help="also N negatives (a frame of another scene) in OUT/<split>-negatives/pairs.jsonl")
    pairs.add_argument("--seed", type=int, default=0, help="seed of the negatives")

    f = FragmentCriteria()
    frag = commands.add_parser("fragments", help="3DMatch-style fragments, pairs by overlap (3dmatch / 3dlomatch)")
    _add_scene_selection(frag)
    frag.add_argument("--frames-per-fragment", type=int, default=f.frames_per_fragment)
    frag.add_argument("--voxel", type=float, default=f.voxel, help="fragment resolution (m)")
    frag.add_argument("--max-depth", type=float, default=f.max_depth)

    h = HandheldLidarConfig()
    hand = commands.add_parser("handheld", help="a handheld 16-beam LiDAR walked through a building floor, "
                                                "as KITTI sequences (pairs: uppnet-data kitti-upp)")
    hand.add_argument("--root", type=Path, required=True, help="KITTI root (ROOT/sequences/NN, ROOT/poses)")
    hand.add_argument("--sequences", nargs="+", default=["00"], help="sequence names, one building each")
    hand.add_argument("--style", choices=list(STYLES), default="modern")
    hand.add_argument("--frames", type=int, default=1500, help="scans per sequence (10 per second)")
    hand.add_argument("--seed", type=int, default=0)
    hand.add_argument("--tilt-scale", type=float, default=h.tilt_scale,
                      help="share of a hand-held camera's pitch the LiDAR takes (0: held level)")
    hand.add_argument("--threads", type=int, default=1, help="ray-casting threads (0 = all cores)")


def run(args: argparse.Namespace) -> int:
    command = args.indoor_command
    if command == "scenes":
        from uppnet.data.indoor.camera import DepthCamera
        from uppnet.data.indoor.scenes import write_scenes

        camera = DepthCamera().scaled(args.width, args.height)
        camera = DepthCamera(**{**camera.__dict__, "holes": args.holes})
        for scene in write_scenes(args.out, args.style, args.layouts, args.scenes, args.frames, args.seed, args.start,
                                  camera, threads=args.threads):
            print(scene.folder)
        return 0
    if command == "split":
        import json

        from uppnet.data.indoor.scenes import write_splits

        path = write_splits(args.root, tuple(args.ratio), args.holdout_style, args.seed)
        info = json.loads(path.read_text())
        print(f"{path}: train {len(info['train'])}, val {len(info['val'])}, test {len(info['test'])} scenes")
        return 0
    if command == "scannet-pairs":
        from uppnet.data.indoor.unbalanced import ScanNetCriteria, build_scannet_split
        from uppnet_runtime.errors import UppnetError

        criteria = ScanNetCriteria(map_voxel=args.map_voxel, map_max_depth=args.map_max_depth,
                                   query_every=args.query_every, query_voxel=args.query_voxel, min_valid=args.min_valid)
        index = build_scannet_split(args.root, args.out, args.split, criteria, args.scenes)
        print(f"{args.split}: {index} ({sum(1 for _ in open(index))} pairs)")
        if args.negatives > 0:
            from uppnet.data.negatives import NegativeConfig, build_negatives
            from uppnet.data.pairs import load_pairs

            if len({r.sequence for r in load_pairs(index)}) < 2:
                raise UppnetError("negatives need pairs of at least two scenes (a frame of another flat)", index)
            negatives = build_negatives(index, args.out / f"{args.split}-negatives",
                                        NegativeConfig(count=args.negatives, seed=args.seed, shares=(1.0, 0.0, 0.0)))
            print(f"{args.split} negatives: {negatives}")
        return 0
    if command == "handheld":
        from uppnet.data.indoor.handheld_lidar import HandheldLidarConfig, write_building_walk

        config = HandheldLidarConfig(tilt_scale=args.tilt_scale)
        for name in args.sequences:
            sequence = write_building_walk(args.root, name, args.style, args.frames, args.seed, config, args.threads)
            print(sequence.folder)
        return 0
    from uppnet.data.indoor.fragments import FragmentCriteria, build_fragment_split

    criteria = FragmentCriteria(frames_per_fragment=args.frames_per_fragment, voxel=args.voxel, max_depth=args.max_depth)
    for kind, index in build_fragment_split(args.root, args.out, args.split, criteria, args.scenes).items():
        print(f"{args.split} {kind}: {index} ({sum(1 for _ in open(index))} pairs)")
    return 0
