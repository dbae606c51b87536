"""`uppnet-index MAP --out MAP.uppidx`: build the prepared map index (uppnet_runtime.map_index).

    uppnet-index MAP --out FILE.uppidx [--model DIR] [--voxel V] [--scales 1,2] [--assume-upright]
                 [--tile-size T] [--max-memory MB] [--half-sizes V1,V2,...] [--threads N]
                 [--no-progress]
                 [--ray [ADDRESS] [--workers N] [--worker-threads T]]

The index (a folder) holds the map's level-0 points and super points, their backbone features,
the groups, the ICP normals, and the submap tilings at the stored half-sizes with one
query-independent descriptor per submap; it records the model's fingerprint and the map file's
sha256, so ``uppnet-infer MAP SCAN --index FILE`` refuses an index of another model or map. The
backbone runs tile by tile (``--tile-size`` metres in the model's units, plus a margin of the
receptive field), with a progress bar; ``--max-memory MB`` makes the tiles smaller (by
steps of sqrt(2)) until the most populated one is estimated to fit beside what the build holds
already, or refuses in one line before any tile runs, and the output line gives the tile edge
chosen and the build's measured peak. FILE is rebuilt when it is an index; anything else there
is never overwritten. ``--ray [ADDRESS]`` (the extra uppnet[ray]) prepares the tiles on the
workers of a Ray cluster (a local one without ADDRESS) and writes the same arrays
(uppnet_runtime.ray_index); ``--threads`` is then this process's share (levels, groups,
places, tilings). ``--scales 1,2`` also builds the map at the other factors of the scale ladder
(``uppnet_runtime.scales``), each a whole index beside FILE (``FILE.x2.uppidx`` for
``map.uppidx``), so that ``uppnet-infer --index FILE`` answers a small scan at the scale its
extent asks for; an index at factor 2 holds 4 times the points and takes about 4 times as long.
Exit 0 built, 2 bad input (one ``error:`` line).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from uppnet_runtime.arguments import (CommandParser, add_levelling_options, add_ray_options,
                                      check_ray_options, levelling_of, positive_float,
                                      positive_int, scale_factors)
from uppnet_runtime.errors import UppnetError, naming_the_file, run_command
from uppnet_runtime.model_location import add_model_options, registrar_from_args


def _half_sizes(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(part) for part in text.split(","))
    except ValueError:
        values = ()
    if not values or any(not math.isfinite(v) or v <= 0 for v in values):
        raise argparse.ArgumentTypeError(f"must be positive numbers v1,v2,...; got {text!r}")
    return values


def build_parser() -> argparse.ArgumentParser:
    from uppnet_runtime.map_index import IndexConfig

    defaults = IndexConfig()
    parser = CommandParser(prog="uppnet-index",
                     description="Build a prepared map index for uppnet-infer --index.")
    parser.add_argument("map", type=Path, help="map point cloud (.ply .pcd .xyz .las .bin .npy)")
    parser.add_argument("--out", type=Path, required=True, help="index to write (a folder, "
                        "conventionally MAP.uppidx)")
    add_model_options(parser)
    parser.add_argument("--voxel", type=positive_float, default=None,
                        help="voxel of the map's units matching the model's (as uppnet-infer)")
    parser.add_argument("--scales", type=scale_factors, default=(1.0,), metavar="1,F2,...",
                        help="scale-ladder factors to build the index at (default 1; 1,2 adds "
                             "FILE.x2 for scans that see 10-15 m, as uppnet-infer --scales)")
    add_levelling_options(parser, "the map")
    parser.add_argument("--tile-size", type=positive_float, default=defaults.tile_size,
                        help=f"tile edge in model units (default {defaults.tile_size:g})")
    parser.add_argument("--max-memory", type=positive_float, default=None, metavar="MB",
                        help="bound (MiB) on the build's memory while the backbone runs on the "
                             "tiles: smaller tiles until the largest fits (default: none)")
    parser.add_argument("--half-sizes", type=_half_sizes, default=defaults.half_sizes,
                        help="submap half-sizes to store (default "
                             f"{','.join(f'{v:g}' for v in defaults.half_sizes)})")
    parser.add_argument("--threads", type=positive_int, default=None,
                        help="threads (default: all cores)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_ray_options(parser, "prepare the backbone tiles")
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_command(_run, build_parser().parse_args(argv))


def _run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from uppnet_runtime.map_index import IndexConfig, check_writable
    from uppnet_runtime.scales import scaled_cache_path

    if not args.map.is_file():
        raise UppnetError("map file not found", args.map)
    if 1.0 not in args.scales:
        raise UppnetError("--scales must hold 1 (the index at --out itself), got "
                          + ",".join(f"{f:g}" for f in args.scales), args.out)
    outputs = {factor: scaled_cache_path(args.out, factor) for factor in args.scales}
    for out in outputs.values():
        if out.resolve() == args.map.resolve():
            raise UppnetError("--out would overwrite the MAP input", out)
        check_writable(out)
    check_ray_options(args)
    if args.ray is not None:
        from uppnet_runtime.ray_pool import require_ray

        require_ray()
    registrar = registrar_from_args(args, threads=args.threads)
    base = 1.0 if args.voxel is None else registrar.config.geometry.voxel / args.voxel
    config = replace(IndexConfig(), tile_size=args.tile_size, half_sizes=args.half_sizes,
                     max_memory_mb=args.max_memory)
    for factor, out in outputs.items():
        _build_one(args, registrar, config.at_factor(factor), out, base * factor)
    return 0


def _build_one(args: argparse.Namespace, registrar, config, out: Path, scale: float) -> None:
    """Build the index of ``args.map`` at ``scale`` into ``out`` and print its one line."""
    started = time.perf_counter()
    stats: dict = {}
    with naming_the_file({"map": args.map}):
        if args.ray is None:
            index = registrar.build_index(args.map, out, config, scale=scale,
                                          level=levelling_of(args),
                                          progress=not args.no_progress)
        else:
            from uppnet_runtime.ray_index import build_index_on_ray

            index = build_index_on_ray(registrar, args.map, out, config, scale,
                                       level=levelling_of(args),
                                       progress=not args.no_progress, address=args.ray,
                                       workers=args.workers, threads=args.worker_threads,
                                       model_dir=args.model, stats=stats)
    meta = index.meta
    tilings = ", ".join(f"v {t['half_size']:g}: {t['submaps']}" for t in meta["tilings"])
    print(f"{out}: scale {scale:g}, {meta['num_points']} points, {meta['num_super_points']} "
          f"super points, {meta['tiles']} tiles, submaps ({tilings}), "
          f"{index.size_bytes() / 2**20:.1f} MiB, {time.perf_counter() - started:.1f} s")
    print(_memory_line(meta))
    if stats:
        print(f"ray: {stats['workers']} workers, {stats['lost']} workers lost, "
              f"{stats['retried']} tiles retried", file=sys.stderr)


def _memory_line(meta: dict) -> str:
    """The tiles' edge and what the build's memory came to (``index.json``'s tile_choice)."""
    choice, peak = meta["tile_choice"], meta.get("build_peak_rss_mb")
    line = f"tiles of {choice['tile_size']:g} units (up to {choice['most_seen']} points each " \
           "with the margin)"
    if choice["max_memory_mb"] is not None:
        line += (f", chosen for --max-memory {choice['max_memory_mb']:g} MiB: "
                 f"{choice['resident_mb']:.0f} MiB held and {choice['outputs_mb']:.0f} MiB of "
                 f"feature arrays before the tiles, estimated peak "
                 f"{choice['estimated_peak_mb']:.0f} MiB")
    if peak is not None:
        line += f"; peak resident memory of this process {peak:.0f} MiB"
    return line


if __name__ == "__main__":
    sys.exit(main())
