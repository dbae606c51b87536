"""``uppnet-bench``: the paper's evaluation, classical baselines, latency, scaling and plots.

    uppnet-bench run      [--index PAIRS.jsonl ...] [--methods a,b] [--limit N] [--out DIR] ...
    uppnet-bench scaling  [--index PAIRS.jsonl] [--methods bev,fpfh_ransac] [--tiles 1,2,4] ...
    uppnet-bench city     [--blocks 3,7,15] [--queries N] [--topn N] [--data DIR] [--out DIR] ...
    uppnet-bench tilt     [--real KITTI_ROOT] [--angles 0,10,20,30,45,60,90] [--out DIR] ...
    uppnet-bench grid     --grid GRID [--cells all|300x10,...] [--methods a,b] [--limit 50] [--out results/grid]
    uppnet-bench report   [--out DIR]        (tables, JSON, Markdown, plots from DIR/pairs.jsonl)
    uppnet-bench report   --grid results/grid [--readme README.md]   (the grid's tables and figures)
    uppnet-bench indoor   [--index PAIRS.jsonl ...] [--methods a,b] [--voxel V] [--indoor-config TOML]
                          [--out results/indoor/bench]
    uppnet-bench methods                     (the registry, with availability)

``run`` appends every finished (method, index, pair) to DIR/pairs.jsonl and skips those already
there, so an interrupted run resumes; then it writes DIR/summary.json, DIR/results.md,
DIR/recall_vs_imbalance.png and, for the methods with a score, DIR/pr_curve.png and
DIR/reliability.png, and prints the tables. Negative pairs (``uppnet-data negatives``) are given
as one more ``--index``. ``tilt`` tips the real excerpt's queries and writes DIR/tilt.json and
DIR/rr_vs_tilt.png (default DIR results/bench/tilt).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
from pathlib import Path

from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io import portable_path

from uppnet.bench.locations import EXCERPT_VARIABLE, kitti_excerpt, test_split_candidates

REPO = Path(__file__).resolve().parents[2]
DEFAULT_OUT = Path("results/bench")
DEFAULT_TILT_OUT = DEFAULT_OUT / "tilt"
DEFAULT_GRID_OUT = Path("results/grid")
DEFAULT_GRID_METHODS = "uppnet_onnx,fpfh_ransac,fpfh_ransac_icp,fgr,fgr_icp,bev"
DEFAULT_GRID_LIMIT = 50  # the pairs per cell
# The test split at range 300 / hop 10 and the real excerpt: $UPPNET_DATA / $UPPNET_KITTI_EXCERPT
# first, then the folders beside the checkout (uppnet.bench.locations).
DEFAULT_INDEX_CANDIDATES = test_split_candidates()
DEFAULT_REAL_EXCERPT = kitti_excerpt()
DEFAULT_MODEL_DIR = REPO / "models" / "uppnet-default"   # the shipped, exported model
DEFAULT_CHECKPOINT = REPO / "models" / "uppnet-default.pt"  # the checkpoint it was exported from
DEFAULT_INDOOR_CHECKPOINT = REPO / "models" / "uppnet-indoor-wip.pt"  # the indoor WIP weights
DEFAULT_INDOOR_CONFIG = REPO / "configs" / "train_indoor.toml"  # the indoor training config
DEFAULT_INDOOR_OUT = Path("results/indoor/bench")
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="uppnet-bench", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)

    run = commands.add_parser("run", help="accuracy and latency tables")
    _common_arguments(run)
    _run_arguments(run)
    tilt = commands.add_parser("tilt", help="RR against the query's tilt on the real excerpt")
    _tilt_arguments(tilt)
    scaling = commands.add_parser("scaling", help="time and memory against map size")
    _common_arguments(scaling)
    _scaling_arguments(scaling)
    city = commands.add_parser("city", help="city-scale maps of one simulated world: RR, "
                               "retrieval recall, query time and memory against area")
    _city_arguments(city)
    grid = commands.add_parser("grid", help="the methods on the range x hop grid of "
                                            "`uppnet-data grid` (resumable rows per cell and method)")
    _grid_arguments(grid)
    report = commands.add_parser("report", help="rewrite tables and plots from --out/pairs.jsonl "
                                                "(or, with --grid, the grid's)")
    _report_arguments(report)
    radius = commands.add_parser("radius", help="short-range scans: accuracy by crop radius on "
                                                "the real excerpt and simulated pairs")
    _radius_arguments(radius)
    indoor = commands.add_parser("indoor", help="the paper's indoor table: RR, IR, FMR, runtime "
                                                "and memory on ScanNet-, 3DMatch- and "
                                                "3DLoMatch-style pairs")
    _indoor_arguments(indoor)
    commands.add_parser("methods", help="list the methods and whether they can run here")
    return parser


def _common_arguments(sub: argparse.ArgumentParser) -> None:
    """The pair selection, methods and outputs ``run`` and ``scaling`` share."""
    sub.add_argument("--index", action="append", default=None, metavar="PAIRS_JSONL",
                     help="pair index (repeatable, globs allowed; default: the test split "
                          "data/kitti-upp/test/pairs.jsonl when it exists)")
    sub.add_argument("--methods", default=None,
                     help="comma-separated method names (see `uppnet-bench methods`)")
    sub.add_argument("--limit", type=int, default=None,
                     help="at most N pairs per index, evenly spaced over it")
    sub.add_argument("--range", dest="range_", type=int, default=None,
                     help="keep only pairs of this range")
    sub.add_argument("--hop", type=int, default=None, help="keep only pairs of this hop")
    sub.add_argument("--checkpoint", type=Path, default=None,
                     help="training checkpoint for the torch reference rows (default: "
                          "models/uppnet-default.pt when it exists)")
    sub.add_argument("--model-dir", type=Path, default=None,
                     help=f"exported model folder for the ONNX row (default {DEFAULT_MODEL_DIR} "
                          "when it holds a manifest.json)")
    sub.add_argument("--param", action="append", default=[], metavar="METHOD.FIELD=VALUE",
                     help="override a method parameter, e.g. fpfh_ransac.max_iteration=4000000; "
                          "the ONNX row takes its SearchPolicy and VerificationSettings fields "
                          "(uppnet_onnx.max_submaps=3, uppnet_onnx.twin_stride=1)")
    sub.add_argument("--seed", type=int, default=0)
    sub.add_argument("--threads", type=int, default=1,
                     help="threads for open3d / scipy (default 1)")
    sub.add_argument("--out", type=Path, default=DEFAULT_OUT)
    sub.add_argument("--no-progress", action="store_true")


def _run_arguments(sub: argparse.ArgumentParser) -> None:
    """``run``'s own arguments (after the common ones)."""
    sub.add_argument("--real", type=Path, default=None, metavar="KITTI_ROOT",
                     help=f"real KITTI excerpt for the real-data row (default {DEFAULT_REAL_EXCERPT})")
    sub.add_argument("--no-real", action="store_true", help="skip the real-data row")
    sub.add_argument("--no-cache", action="store_true",
                     help="never reuse a method's map work (latency cold only)")
    sub.add_argument("--fresh", action="store_true",
                     help="discard earlier results in --out instead of resuming")
    sub.add_argument("--no-proposal-recall", action="store_true",
                     help="skip the ONNX rows' submap ranking (proposal recall; it reruns the "
                          "query's backbone and attention after each timed call)")


def _tilt_arguments(sub: argparse.ArgumentParser) -> None:
    """``tilt``: the real excerpt tipped by each angle."""
    sub.add_argument("--real", type=Path, default=None, metavar="KITTI_ROOT",
                     help=f"real KITTI excerpt (default {DEFAULT_REAL_EXCERPT}; skipped when "
                          "the default is absent)")
    sub.add_argument("--angles", default=None,
                     help="tilt angles in degrees (default 0,10,20,30,45,60,90)")
    sub.add_argument("--repeats", type=int, default=None,
                     help="random (yaw, axis, offset) draws per frame (default 1)")
    _experiment_arguments(sub, "uppnet_onnx,uppnet_onnx_no_level", DEFAULT_TILT_OUT)


def _radius_arguments(sub: argparse.ArgumentParser) -> None:
    """``radius``: queries cropped to each radius (uppnet.bench.radius)."""
    sub.add_argument("--real", type=Path, default=None, metavar="KITTI_ROOT",
                     help=f"real KITTI excerpt (default {DEFAULT_REAL_EXCERPT} when present)")
    sub.add_argument("--no-real", action="store_true", help="skip the real rows")
    sub.add_argument("--index", action="append", default=None, metavar="PAIRS_JSONL",
                     help="simulated pair index whose queries are cropped (repeatable; its "
                          "negatives also serve as the real rows' other place)")
    sub.add_argument("--limit", type=int, default=None, help="at most N pairs per index")
    sub.add_argument("--radii", default=None, help="crop radii in metres (default 5,10,15,20,30)")
    _experiment_arguments(sub, "uppnet_onnx,fpfh_ransac_icp,bev", DEFAULT_OUT / "radius")


def _experiment_arguments(sub: argparse.ArgumentParser, methods: str, out: Path) -> None:
    """The methods, model, outputs and resumption that ``tilt`` and ``radius`` share
    (``methods``: the default method list; ``out``: the default results folder)."""
    sub.add_argument("--methods", default=None,
                     help=f"comma-separated method names (default {methods})")
    sub.add_argument("--model-dir", type=Path, default=None,
                     help=f"exported model folder (default {DEFAULT_MODEL_DIR})")
    sub.add_argument("--checkpoint", type=Path, default=None,
                     help="training checkpoint, for torch rows named in --methods")
    sub.add_argument("--param", action="append", default=[], metavar="METHOD.FIELD=VALUE")
    sub.add_argument("--seed", type=int, default=0)
    sub.add_argument("--threads", type=int, default=1)
    sub.add_argument("--out", type=Path, default=out)
    sub.add_argument("--fresh", action="store_true",
                     help="discard earlier results in --out instead of resuming")
    sub.add_argument("--no-progress", action="store_true")


def _indoor_arguments(sub: argparse.ArgumentParser) -> None:
    """``indoor``: indoor pair sets, the classical rows at an indoor voxel (uppnet.bench.indoor)."""
    from uppnet.bench.indoor import DEFAULT_METHODS, DEFAULT_SETS, ClassicalIndoorParams

    sub.add_argument("--index", action="append", default=None, metavar="PAIRS_JSONL",
                     help="indoor pair index, one pair set each (repeatable, globs allowed; "
                          f"default: {', '.join(p.as_posix() for p in DEFAULT_SETS)} under the "
                          "data root, those that exist)")
    sub.add_argument("--limit", type=int, default=None,
                     help="at most N pairs per index, evenly spaced over it")
    sub.add_argument("--voxel", type=float, default=ClassicalIndoorParams().voxel,
                     help="the classical rows' voxel (m); their other lengths scale with it "
                          f"(default {ClassicalIndoorParams().voxel:g}, chosen on the val pairs)")
    sub.add_argument("--note", default=None,
                     help="one line recorded with the results (e.g. that the machine was shared)")
    sub.add_argument("--no-cache", action="store_true",
                     help="never reuse a method's map work (latency cold only)")
    sub.add_argument("--indoor-config", type=Path, default=DEFAULT_INDOOR_CONFIG,
                     help="the indoor training config: uppnet_torch_learned_outdoor runs its "
                          "init_weights (the shipped outdoor weights) at its [model] (default "
                          "configs/train_indoor.toml of the checkout)")
    _experiment_arguments(sub, ",".join(DEFAULT_METHODS), DEFAULT_INDOOR_OUT)
    # after the arguments: a parser default set before an argument's own default loses to it
    sub.set_defaults(checkpoint=DEFAULT_INDOOR_CHECKPOINT, no_proposal_recall=True)


def _scaling_arguments(sub: argparse.ArgumentParser) -> None:
    """``scaling``'s own arguments (after the common ones)."""
    sub.add_argument("--tiles", default="1,2,4", help="map tiles per step (default 1,2,4)")
    sub.add_argument("--repeats", type=int, default=1)


def _city_arguments(sub: argparse.ArgumentParser) -> None:
    """``city``: simulated cities, their indexes and queries."""
    sub.add_argument("--blocks", default="3,7", help="world sizes in 130 m street blocks "
                     "(NX = NY; 3 ~ 0.26 km^2, 7 ~ 1.1 km^2, 15 ~ 4.3 km^2 of map; default 3,7)")
    sub.add_argument("--queries", type=int, default=12, help="query scans per map (default 12)")
    sub.add_argument("--topn", type=int, default=None,
                     help="retrieved submaps per query (default: RetrievalConfig's)")
    sub.add_argument("--topk", type=int, default=None,
                     help="submaps matched per query (default: the model's submap_topk)")
    sub.add_argument("--tile-size", type=float, default=256.0, help="index tile edge (m)")
    sub.add_argument("--poolings", default="",
                     help="also measure the retrieval recall of these descriptor poolings "
                          "(comma-separated: mean,gem,max,mean_max)")
    sub.add_argument("--data", type=Path, default=Path("data/city"),
                     help="where the simulated cities and their indexes are kept (reused)")
    sub.add_argument("--model-dir", type=Path, default=None)
    sub.add_argument("--seed", type=int, default=0)
    sub.add_argument("--threads", type=int, default=1)
    sub.add_argument("--out", type=Path, default=DEFAULT_OUT / "city")
    sub.add_argument("--no-progress", action="store_true")
    sub.add_argument("--fresh", action="store_true",
                     help="rerun every size (default: reuse the rows of --out/city.json made "
                          "with the same settings)")


def _grid_arguments(sub: argparse.ArgumentParser) -> None:
    """``grid``: the methods on the cells of ``uppnet-data grid``."""
    sub.add_argument("--grid", type=Path, required=True, metavar="GRID",
                     help="the folder `uppnet-data grid --out` wrote")
    sub.add_argument("--cells", default="all",
                     help="comma list RANGExHOP (e.g. 300x10,500x25) or 'all' (every cell of the "
                          "paper's tables; default)")
    sub.add_argument("--methods", default=DEFAULT_GRID_METHODS,
                     help=f"comma-separated method names (default {DEFAULT_GRID_METHODS}; the "
                          "ablations: uppnet_onnx_no_submap, uppnet_onnx_no_structured, "
                          "uppnet_onnx_count, uppnet_onnx_k1, _k4, _k32)")
    sub.add_argument("--limit", type=int, default=DEFAULT_GRID_LIMIT,
                     help=f"pairs per cell, the first in spread order (default {DEFAULT_GRID_LIMIT})")
    sub.add_argument("--model-dir", type=Path, default=None,
                     help=f"exported model folder (default {DEFAULT_MODEL_DIR})")
    sub.add_argument("--checkpoint", type=Path, default=None,
                     help="training checkpoint, for torch rows named in --methods")
    sub.add_argument("--param", action="append", default=[], metavar="METHOD.FIELD=VALUE")
    sub.add_argument("--proposal-recall", action="store_true",
                     help="also rank every submap after each ONNX call (costs a second "
                          "backbone and attention pass; off by default here)")
    sub.add_argument("--seed", type=int, default=0)
    sub.add_argument("--threads", type=int, default=1)
    sub.add_argument("--out", type=Path, default=DEFAULT_GRID_OUT)
    sub.add_argument("--no-progress", action="store_true")


def _report_arguments(sub: argparse.ArgumentParser) -> None:
    """``report``: the tables and plots again, of a run or of the grid."""
    sub.add_argument("--out", type=Path, default=DEFAULT_OUT)
    sub.add_argument("--grid", type=Path, default=None, metavar="GRID_OUT",
                     help="report the grid runs in this folder (`uppnet-bench grid --out`) "
                          "instead: grid.md, grid.json, rr_vs_rho_p.png, rr_vs_rho_s.png, and "
                          "the README section between the grid markers")
    sub.add_argument("--readme", type=Path, default=None,
                     help="also splice the Markdown into this README between its markers")


def _set_threads(threads: int) -> None:
    if threads < 1:
        raise UppnetError(f"--threads must be >= 1, got {threads}")
    for name in THREAD_VARIABLES:
        os.environ[name] = str(threads)


def _index_paths(values: list[str] | None) -> list[Path]:
    if not values:
        for candidate in DEFAULT_INDEX_CANDIDATES:
            if candidate.is_file():
                return [candidate]
        return []
    paths: list[Path] = []
    for value in values:
        matches = sorted(glob.glob(value)) if any(ch in value for ch in "*?[") else [value]
        if not matches:
            raise UppnetError("no index file matches this pattern", value)
        for match in matches:
            path = Path(match)
            if not path.is_file():
                raise UppnetError("pair index not found", path)
            paths.append(path)
    return paths


def _apply_params(method, overrides: list[str]) -> None:
    """Apply ``METHOD.FIELD=VALUE`` overrides addressed to ``method``."""
    from uppnet.bench.methods import replace_param

    for text in overrides:
        target, _, value = text.partition("=")
        name, _, field_name = target.partition(".")
        if not value or not field_name:
            raise UppnetError(f"--param must look like METHOD.FIELD=VALUE, got {text!r}")
        if name != method.name:
            continue
        sets = getattr(method, "parameter_sets", lambda: {})()
        for attribute in sets.values():
            current = getattr(method, attribute)
            if current is not None and field_name in current.__dataclass_fields__:
                setattr(method, attribute, replace_param(current, field_name, value))
                break
        else:
            raise UppnetError(f"method {name} has no parameter {field_name!r}")


def _threaded(method, threads: int) -> None:
    """Give the methods' own worker settings the --threads value."""
    import dataclasses

    for attribute in getattr(method, "parameter_sets", lambda: {})().values():
        current = getattr(method, attribute)
        if current is None:
            continue
        for field_name in ("fft_workers", "matching_workers"):
            if field_name in current.__dataclass_fields__:
                current = dataclasses.replace(current, **{field_name: threads})
        setattr(method, attribute, current)


def _build_methods(args, default: str) -> tuple[list, dict[str, str]]:
    from uppnet.bench.methods import METHODS, MethodSources, MethodUnavailable, build_method

    names = [n.strip() for n in (args.methods or default).split(",") if n.strip()]
    if names == ["all"]:
        names = list(METHODS)
    model_dir = args.model_dir
    if model_dir is None and (DEFAULT_MODEL_DIR / "manifest.json").is_file():
        model_dir = DEFAULT_MODEL_DIR
    checkpoint = args.checkpoint
    if checkpoint is None and DEFAULT_CHECKPOINT.is_file():
        checkpoint = DEFAULT_CHECKPOINT
    sources = MethodSources(checkpoint=checkpoint, model_dir=model_dir,
                            proposal_recall=not getattr(args, "no_proposal_recall", False))
    methods, skipped = [], {}
    known = set(METHODS)
    for text in args.param:
        if text.partition(".")[0] not in known:
            raise UppnetError(f"--param names an unknown method: {text!r}")
    for name in names:
        try:
            method = build_method(name, sources)
        except MethodUnavailable as exc:
            skipped[name] = str(exc)
            print(f"skipping {name}: {exc}", file=sys.stderr)
            continue
        _threaded(method, args.threads)
        _apply_params(method, args.param)
        methods.append(method)
    return methods, skipped


def _settings(args, methods, indexes: list[str]) -> dict:
    return {"command": args.command, "indexes": indexes, "seed": args.seed, "limit": args.limit,
            "range": args.range_, "hop": args.hop, "threads": args.threads,
            "methods": {m.name: m.params for m in methods}}


def _benchmark_rows(args, methods, pairs, use_map_cache: bool = True) -> list[dict]:
    """Every method on every pair, resumed from ``args.out``'s results file (discarded first
    with ``--fresh``): the rows of these methods and pairs, new and earlier."""
    from uppnet.bench.evaluate import RESULTS_FILE, ResultStore, run_benchmark

    results_path = args.out / RESULTS_FILE
    if args.fresh and results_path.exists():
        results_path.unlink()
    store = ResultStore(results_path)
    run_benchmark(methods, pairs, store, seed=args.seed, use_map_cache=use_map_cache,
                  progress=not args.no_progress)
    wanted = {(m.name, p.index, p.pair_id) for m in methods for p in pairs}
    return [r for r in store.rows if (r["method"], r["index"], r["pair_id"]) in wanted]


def _run(args) -> int:
    from uppnet.bench.evaluate import pairs_from_index
    from uppnet.bench.methods import METHODS
    from uppnet_runtime.provenance import git_commit

    commit = git_commit()  # the code that runs the pairs (the tree may change while it runs)
    methods, skipped = _build_methods(args, ",".join(METHODS))
    if not methods:
        raise UppnetError("no method can run (see the messages above)")
    index_paths = _index_paths(args.index)
    pairs = []
    for path in index_paths:
        pairs.extend(pairs_from_index(path, args.limit, args.range_, args.hop))
    indexes = [portable_path(p) for p in index_paths]
    if not args.no_real:
        from uppnet.bench.real import excerpt_available, real_pairs
        root = args.real if args.real is not None else DEFAULT_REAL_EXCERPT
        if excerpt_available(root):
            real = real_pairs(root, seed=args.seed)
            pairs.extend(real)
            indexes.append(real[0].index)
        elif args.real is not None:
            raise UppnetError("real KITTI excerpt not found", root)
        else:
            print(f"real-data row skipped: no excerpt at {root} (--real or ${EXCERPT_VARIABLE})",
                  file=sys.stderr)
    if not pairs:
        raise UppnetError("no pairs: give --index PAIRS.jsonl (no default test split found at "
                          f"{' or '.join(str(c) for c in DEFAULT_INDEX_CANDIDATES)})")
    rows = _benchmark_rows(args, methods, pairs, use_map_cache=not args.no_cache)
    settings = _settings(args, methods, indexes)
    settings["map_cache"] = not args.no_cache
    settings["proposal_recall"] = not args.no_proposal_recall
    _write_outputs(args.out, rows, settings, skipped, commit)
    return 0


def _write_outputs(out: Path, rows: list[dict], settings: dict, skipped: dict | None = None,
                   commit: str | None = None) -> None:
    """The tables, summary.json, results.md and the plots of ``rows``; prints the tables.
    ``commit``: the git commit when the run started (None: now)."""
    from uppnet.bench import report
    from uppnet.bench.evaluate import aggregate, runtime_ratios, score_curves
    from uppnet.bench.methods import CLASSICAL_METHODS, METHODS

    order = list(CLASSICAL_METHODS) + [m for m in METHODS if m not in CLASSICAL_METHODS]
    table = aggregate(rows, order)
    ratios = runtime_ratios(rows)
    curves = score_curves(rows, order)
    report.write_summary(out, table, settings, ratios, skipped, curves=curves, commit=commit)
    written = [out / "summary.json", out / "results.md",
               report.plot_recall_vs_imbalance(table, rows, out / "recall_vs_imbalance.png")]
    if curves:
        written += [report.plot_precision_recall(curves, out / "pr_curve.png"),
                    report.plot_reliability(curves, out / "reliability.png")]
    print(report.format_table(table, curves))
    for ratio in ratios:
        print(f"ONNX / torch eager median latency: {ratio['ratio']:.2f} "
              f"({ratio['num_pairs']} pairs, {Path(ratio['index']).parent.name})")
    print("wrote " + ", ".join(str(path) for path in written))


def _scaling(args) -> int:
    from uppnet.bench import report
    from uppnet.bench.evaluate import jsonable, pairs_from_index
    from uppnet.bench.scaling import ScalingParams, format_scaling, run_scaling

    methods, skipped = _build_methods(args, "bev,fpfh_ransac")
    if not methods:
        raise UppnetError("no method can run (see the messages above)")
    index_paths = _index_paths(args.index)
    if not index_paths:
        raise UppnetError("scaling needs --index PAIRS.jsonl (no default test split found)")
    pairs = [p for p in pairs_from_index(index_paths[0], None, args.range_, args.hop)
             if not p.negative]  # scaling needs a ground truth
    if not pairs:
        raise UppnetError("scaling needs positive pairs; the index holds only negatives",
                          index_paths[0])
    try:
        tiles = tuple(int(t) for t in args.tiles.split(",") if t.strip())
    except ValueError:
        raise UppnetError(f"--tiles must be integers like 1,2,4, got {args.tiles!r}") from None
    if not tiles or min(tiles) < 1:
        raise UppnetError(f"--tiles must be positive integers, got {args.tiles!r}")
    params = ScalingParams(tiles=tuple(sorted(set(tiles))), repeats=max(1, args.repeats))
    scaling = run_scaling(methods, pairs, params, seed=args.seed, progress=not args.no_progress)
    document = {"machine": report.machine_info(), "git_commit": report.git_commit(),
                "settings": _settings(args, methods, [portable_path(index_paths[0])]),
                "skipped_methods": skipped, "scaling": scaling}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "scaling.json").write_text(json.dumps(jsonable(document), indent=2) + "\n")
    report.plot_scaling(scaling, args.out / "time_vs_map_size.png")
    print(format_scaling(scaling))
    print(f"wrote {args.out / 'scaling.json'}, {args.out / 'time_vs_map_size.png'}")
    return 0


def _grid(args) -> int:
    from uppnet.bench.grid import run_grid
    from uppnet.data.grid import parse_cells
    from uppnet_runtime.provenance import git_commit

    commit = git_commit()
    if args.limit is not None and args.limit < 1:
        raise UppnetError(f"--limit must be >= 1, got {args.limit}")
    cells = parse_cells(args.cells)
    args.no_proposal_recall = not args.proposal_recall
    methods, skipped = _build_methods(args, DEFAULT_GRID_METHODS)
    if not methods:
        raise UppnetError("no method can run (see the messages above)")
    params = {method.name: dict(method.params) for method in methods}  # paths already relative
    settings = {"threads": args.threads, "methods": params, "skipped_methods": skipped,
                "proposal_recall": bool(args.proposal_recall)}
    rows = run_grid(args.grid, args.out, cells, methods, args.limit, seed=args.seed,
                    progress=not args.no_progress, settings=settings, commit=commit)
    print(f"{len(rows)} new rows under {args.out} ({sum(r.get('run_s') or 0.0 for r in rows):.0f} s); "
          f"`uppnet-bench report --grid {args.out}` writes the tables")
    return 0


def _report(args) -> int:
    from uppnet.bench import report
    from uppnet.bench.evaluate import RESULTS_FILE, ResultStore

    if args.grid is not None:
        from uppnet.bench.grid import GRID_MARKDOWN, grid_report

        grid_report(args.grid, args.readme)
        print((args.grid / GRID_MARKDOWN).read_text())
        print(f"wrote {args.grid / GRID_MARKDOWN}, {args.grid / 'grid.json'}, "
              f"{args.grid / 'rr_vs_rho_p.png'}, {args.grid / 'rr_vs_rho_s.png'}"
              + (f"; updated {args.readme}" if args.readme is not None else ""))
        return 0

    path = args.out / RESULTS_FILE
    if not path.is_file():
        raise UppnetError("no benchmark results here (run `uppnet-bench run` first)", path)
    rows = ResultStore(path).rows
    if not rows:
        raise UppnetError("the results file holds no rows", path)
    previous = {}
    summary = args.out / "summary.json"
    if summary.is_file():
        try:
            previous = json.loads(summary.read_text()).get("settings", {})
        except json.JSONDecodeError:
            previous = {}
    _write_outputs(args.out, rows, previous or {"command": "report"})
    if args.readme is not None:
        report.splice_into_readme(args.readme, (args.out / "results.md").read_text())
        print(f"updated {args.readme}")
    return 0


def _tilt(args) -> int:
    import dataclasses

    from uppnet.bench import report
    from uppnet.bench.evaluate import jsonable
    from uppnet.bench.real import RealPairParams, excerpt_available, tilted_pairs
    from uppnet.bench.tilt import DEFAULT_METHODS, TiltParams, format_tilt, summarize_tilt

    root = args.real if args.real is not None else DEFAULT_REAL_EXCERPT
    if not excerpt_available(root):
        if args.real is not None:
            raise UppnetError("real KITTI excerpt not found", root)
        print(f"tilt skipped: no real KITTI excerpt at {root} (--real or ${EXCERPT_VARIABLE})",
              file=sys.stderr)
        return 0
    params = TiltParams()
    if args.angles is not None:
        try:
            angles = tuple(float(a) for a in args.angles.split(",") if a.strip())
        except ValueError:
            raise UppnetError(f"--angles must be numbers like 0,10,20, got {args.angles!r}") from None
        params = TiltParams(angles_deg=angles, repeats=params.repeats)
    if args.repeats is not None:
        params = TiltParams(angles_deg=params.angles_deg, repeats=args.repeats)
    commit = report.git_commit()  # the code that runs the pairs (the tree may change meanwhile)
    methods, skipped = _build_methods(args, ",".join(DEFAULT_METHODS))
    if not methods:
        raise UppnetError("no method can run (see the messages above)")
    pairs = tilted_pairs(root, params.angles_deg, RealPairParams(), seed=args.seed,
                         repeats=params.repeats)
    rows = _benchmark_rows(args, methods, pairs)
    tilt = summarize_tilt(rows, [m.name for m in methods])
    settings = {"command": "tilt", "real": portable_path(root), "seed": args.seed,
                "threads": args.threads, "angles_deg": list(params.angles_deg),
                "repeats": params.repeats, "real_pairs": dataclasses.asdict(RealPairParams()),
                "methods": {m.name: m.params for m in methods}}
    document = {"machine": report.machine_info(), "git_commit": commit,
                "settings": settings, "skipped_methods": skipped, "tilt": tilt}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "tilt.json").write_text(json.dumps(jsonable(document), indent=2) + "\n")
    report.plot_tilt(tilt, args.out / "rr_vs_tilt.png")
    print(format_tilt(tilt))
    print(f"wrote {args.out / 'tilt.json'}, {args.out / 'rr_vs_tilt.png'}")
    return 0


def _radius(args) -> int:
    from uppnet.bench import report
    from uppnet.bench.evaluate import jsonable
    from uppnet.bench.radius import (DEFAULT_METHODS, RadiusParams, format_radius,
                                     markdown_radius, radius_pairs, summarize_radius)

    params = RadiusParams()
    if args.radii is not None:
        try:
            params = RadiusParams(radii=tuple(float(r) for r in args.radii.split(",") if r))
        except ValueError:
            raise UppnetError(f"--radii must be numbers like 5,10,20, got {args.radii!r}") from None
    if args.real is None and not args.no_real:
        args.real = DEFAULT_REAL_EXCERPT
    commit = report.git_commit()
    methods, skipped = _build_methods(args, ",".join(DEFAULT_METHODS))
    if not methods:
        raise UppnetError("no method can run (see the messages above)")
    pairs, sources = radius_pairs(args, params)
    if not pairs:
        raise UppnetError("no pairs: no real excerpt found and no --index given")
    rows = _benchmark_rows(args, methods, pairs)
    table = summarize_radius(rows, [m.name for m in methods])
    document = {"machine": report.machine_info(), "git_commit": commit,
                "settings": {"command": "radius", "sources": sources, "seed": args.seed,
                             "threads": args.threads, "radii": list(params.radii),
                             "limit": args.limit,
                             "methods": {m.name: m.params for m in methods}},
                "skipped_methods": skipped, "radius": table}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "radius.json").write_text(json.dumps(jsonable(document), indent=2) + "\n")
    (args.out / "radius.md").write_text(markdown_radius(table))
    print(format_radius(table))
    print(f"wrote {args.out / 'radius.json'}, {args.out / 'radius.md'}")
    return 0


def _indoor_methods(args, voxel: float) -> tuple[list, dict[str, str]]:
    """The methods of ``indoor``, in --methods order: the registry's (classical lengths scaled
    to ``voxel``, then --param applied) and the indoor command's own rows."""
    from uppnet.bench.indoor import (DEFAULT_METHODS, INDOOR_METHODS, IndoorSources,
                                     scale_classical_lengths)
    from uppnet.bench.methods import MethodUnavailable

    names = [n.strip() for n in (args.methods or ",".join(DEFAULT_METHODS)).split(",") if n.strip()]
    registry = [n for n in names if n not in INDOOR_METHODS]
    built, skipped = ([], {})
    if registry:
        registry_args = argparse.Namespace(**{**vars(args), "methods": ",".join(registry)})
        built, skipped = _build_methods(registry_args, "")
    for method in built:
        scale_classical_lengths(method, voxel)
        _apply_params(method, args.param)
    by_name = {m.name: m for m in built}
    sources = IndoorSources(checkpoint=args.checkpoint, indoor_config=args.indoor_config)
    for name in names:
        if name in INDOOR_METHODS:
            try:
                by_name[name] = INDOOR_METHODS[name][0](sources)
            except MethodUnavailable as exc:
                skipped[name] = str(exc)
                print(f"skipping {name}: {exc}", file=sys.stderr)
    return [by_name[n] for n in names if n in by_name], skipped


def _indoor(args) -> int:
    import dataclasses

    from uppnet.bench import indoor
    from uppnet.bench.evaluate import RESULTS_FILE, ResultStore
    from uppnet.bench.locations import data_candidates
    from uppnet_runtime.provenance import git_commit, machine_info

    commit = git_commit()  # the code that runs the pairs (the tree may change while it runs)
    if args.limit is not None and args.limit < 1:
        raise UppnetError(f"--limit must be >= 1, got {args.limit}")
    if args.index:
        paths = _index_paths(args.index)
    else:
        found = [next((c for c in data_candidates(s) if c.is_file()), None) for s in indoor.DEFAULT_SETS]
        paths = [p for p in found if p is not None]
    if not paths:
        raise UppnetError("no pairs: give --index PAIRS.jsonl (no indoor test set found under the "
                          "data root: " + ", ".join(p.as_posix() for p in indoor.DEFAULT_SETS) + ")")
    methods, skipped = _indoor_methods(args, args.voxel)
    if not methods:
        raise UppnetError("no method can run (see the messages above)")
    pairs = [pair for path in paths for pair in indoor.indoor_pairs(path, args.limit)]
    protocol = indoor.IndoorProtocol()
    settings = {"command": "indoor", "indexes": [portable_path(p) for p in paths],
                "limit": args.limit, "seed": args.seed, "threads": args.threads,
                "map_cache": not args.no_cache, "note": args.note,
                "protocol": dataclasses.asdict(protocol),
                "methods": {m.name: m.params for m in methods}}
    indoor.check_settings(args.out, settings, args.fresh)
    rows = indoor.run_indoor(methods, pairs, ResultStore(args.out / RESULTS_FILE), protocol,
                             seed=args.seed, use_map_cache=not args.no_cache,
                             progress=not args.no_progress)
    table = indoor.indoor_table(rows, settings["indexes"], [m.name for m in methods], protocol)
    written = indoor.write_indoor(args.out, table, {"machine": machine_info(), "git_commit": commit,
                                                    "settings": settings, "skipped_methods": skipped})
    print(indoor.markdown_indoor(table), end="")
    print("wrote " + ", ".join(str(path) for path in written))
    return 0


def _methods(args) -> int:
    from uppnet.bench.methods import METHODS, MethodSources, MethodUnavailable, build_method

    model_dir = DEFAULT_MODEL_DIR if (DEFAULT_MODEL_DIR / "manifest.json").is_file() else None
    checkpoint = DEFAULT_CHECKPOINT if DEFAULT_CHECKPOINT.is_file() else None
    for name, (_, description) in METHODS.items():
        try:
            build_method(name, MethodSources(checkpoint=checkpoint, model_dir=model_dir))
            status = "available"
        except MethodUnavailable as exc:
            status = f"unavailable: {exc}"
        print(f"{name:28s} {description}\n{'':28s} {status}")
    return 0


def _city(args) -> int:
    from uppnet.bench.city import CityParams, run_city

    try:
        sizes = tuple(int(part) for part in args.blocks.split(","))
    except ValueError:
        raise UppnetError(f"--blocks must be integers like 3,7; got {args.blocks!r}") from None
    if not sizes or min(sizes) < 1 or args.queries < 1:
        raise UppnetError("--blocks and --queries must be positive")
    params = CityParams(sizes=sizes, queries=args.queries, topn=args.topn,
                        tile_size=args.tile_size, threads=args.threads, seed=args.seed,
                        topk=args.topk,
                        poolings=tuple(p for p in args.poolings.split(",") if p))
    model_dir = args.model_dir if args.model_dir is not None else DEFAULT_MODEL_DIR
    run_city(params, args.data, args.out, model_dir, progress=not args.no_progress,
             fresh=args.fresh)
    print(f"wrote {args.out / 'city.json'}, {args.out / 'city.png'}")
    return 0


def command_handlers() -> dict:
    """Each subcommand of ``uppnet-bench`` and the function that runs it."""
    return {"run": _run, "scaling": _scaling, "tilt": _tilt, "report": _report, "city": _city,
            "grid": _grid, "methods": _methods, "radius": _radius, "indoor": _indoor}


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if getattr(args, "threads", None) is not None:
            _set_threads(args.threads)
        return command_handlers()[args.command](args)
    except UppnetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished pairs are kept; run the same command again to resume",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
