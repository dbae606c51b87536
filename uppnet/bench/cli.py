"""``uppnet-bench``: the paper's evaluation, classical baselines, latency, scaling and plots.

    uppnet-bench run      [--index PAIRS.jsonl ...] [--methods a,b] [--limit N] [--out DIR] ...
    uppnet-bench scaling  [--index PAIRS.jsonl] [--methods bev,fpfh_ransac] [--tiles 1,2,4] ...
    uppnet-bench report   [--out DIR]        (tables, JSON, Markdown, plots from DIR/pairs.jsonl)
    uppnet-bench methods                     (the registry, with availability)

``run`` appends every finished (method, index, pair) to DIR/pairs.jsonl and skips those already
there, so an interrupted run resumes; then it writes DIR/summary.json, DIR/results.md and
DIR/recall_vs_imbalance.png and prints the table.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys
from pathlib import Path

from uppnet_runtime.errors import UppnetError

REPO = Path(__file__).resolve().parents[2]
DEFAULT_OUT = Path("results/bench")
# The test split at range 300 / hop 10, where the data tools write it.
DEFAULT_INDEX_CANDIDATES = (REPO / "data" / "kitti-upp" / "test" / "pairs.jsonl",
                            REPO.parent / "data" / "kitti-upp" / "test" / "pairs.jsonl")
DEFAULT_REAL_EXCERPT = REPO.parent / "shared" / "data" / "kitti-odometry-00-excerpt"
DEFAULT_MODEL_DIR = REPO / "models" / "uppnet-default"   # the shipped, exported model
DEFAULT_CHECKPOINT = REPO / "models" / "uppnet-default.pt"  # the checkpoint it was exported from
THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="uppnet-bench", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)

    def common(sub: argparse.ArgumentParser) -> None:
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
                         help="override a method parameter, e.g. fpfh_ransac.max_iteration=4000000")
        sub.add_argument("--seed", type=int, default=0)
        sub.add_argument("--threads", type=int, default=1,
                         help="threads for open3d / scipy (default 1)")
        sub.add_argument("--out", type=Path, default=DEFAULT_OUT)
        sub.add_argument("--no-progress", action="store_true")

    run = commands.add_parser("run", help="accuracy and latency tables")
    common(run)
    run.add_argument("--real", type=Path, default=None, metavar="KITTI_ROOT",
                     help=f"real KITTI excerpt for the real-data row (default {DEFAULT_REAL_EXCERPT})")
    run.add_argument("--no-real", action="store_true", help="skip the real-data row")
    run.add_argument("--no-cache", action="store_true",
                     help="never reuse a method's map work (latency cold only)")
    run.add_argument("--fresh", action="store_true",
                     help="discard earlier results in --out instead of resuming")

    scaling = commands.add_parser("scaling", help="time and memory against map size")
    common(scaling)
    scaling.add_argument("--tiles", default="1,2,4", help="map tiles per step (default 1,2,4)")
    scaling.add_argument("--repeats", type=int, default=1)

    report = commands.add_parser("report", help="rewrite tables and plots from --out/pairs.jsonl")
    report.add_argument("--out", type=Path, default=DEFAULT_OUT)
    report.add_argument("--readme", type=Path, default=None,
                        help="also splice results.md into this README between its result markers")

    commands.add_parser("methods", help="list the methods and whether they can run here")
    return parser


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
            if field_name in {f for f in current.__dataclass_fields__}:
                setattr(method, attribute, replace_param(current, field_name, value))
                break
        else:
            raise UppnetError(f"method {name} has no parameter {field_name!r}")


def _threaded(method, threads: int) -> None:
    """Give the methods' own worker settings the --threads value."""
    import dataclasses

    for attribute in getattr(method, "parameter_sets", lambda: {})().values():
        current = getattr(method, attribute)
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
    sources = MethodSources(checkpoint=checkpoint, model_dir=model_dir)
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


def _run(args) -> int:
    from uppnet.bench import report
    from uppnet.bench.evaluate import (RESULTS_FILE, ResultStore, aggregate, pairs_from_index,
                                       run_benchmark, runtime_ratios)
    from uppnet.bench.methods import METHODS, CLASSICAL_METHODS

    methods, skipped = _build_methods(args, ",".join(METHODS))
    if not methods:
        raise UppnetError("no method can run (see the messages above)")
    index_paths = _index_paths(args.index)
    pairs = []
    for path in index_paths:
        pairs.extend(pairs_from_index(path, args.limit, args.range_, args.hop))
    indexes = [str(p.resolve()) for p in index_paths]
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
            print(f"real-data row skipped: no excerpt at {root}", file=sys.stderr)
    if not pairs:
        raise UppnetError("no pairs: give --index PAIRS.jsonl (no default test split found at "
                          f"{DEFAULT_INDEX_CANDIDATES[0]} or {DEFAULT_INDEX_CANDIDATES[1]})")
    results_path = args.out / RESULTS_FILE
    if args.fresh and results_path.exists():
        results_path.unlink()
    store = ResultStore(results_path)
    run_benchmark(methods, pairs, store, seed=args.seed, use_map_cache=not args.no_cache,
                  progress=not args.no_progress)
    wanted = {(m.name, p.index, p.pair_id) for m in methods for p in pairs}
    rows = [r for r in store.rows if (r["method"], r["index"], r["pair_id"]) in wanted]
    order = list(CLASSICAL_METHODS) + [m for m in METHODS if m not in CLASSICAL_METHODS]
    table = aggregate(rows, order)
    ratios = runtime_ratios(rows)
    settings = _settings(args, methods, indexes)
    settings["map_cache"] = not args.no_cache
    report.write_summary(args.out, table, settings, ratios, skipped)
    report.plot_recall_vs_imbalance(table, rows, args.out / "recall_vs_imbalance.png")
    print(report.format_table(table))
    for ratio in ratios:
        print(f"ONNX / torch eager median latency: {ratio['ratio']:.2f} "
              f"({ratio['num_pairs']} pairs, {Path(ratio['index']).parent.name})")
    print(f"wrote {args.out / 'summary.json'}, {args.out / 'results.md'}, "
          f"{args.out / 'recall_vs_imbalance.png'}")
    return 0


def _scaling(args) -> int:
    from uppnet.bench import report
    from uppnet.bench.evaluate import _jsonable, pairs_from_index
    from uppnet.bench.scaling import ScalingParams, format_scaling, run_scaling

    methods, skipped = _build_methods(args, "bev,fpfh_ransac")
    if not methods:
        raise UppnetError("no method can run (see the messages above)")
    index_paths = _index_paths(args.index)
    if not index_paths:
        raise UppnetError("scaling needs --index PAIRS.jsonl (no default test split found)")
    pairs = pairs_from_index(index_paths[0], None, args.range_, args.hop)
    try:
        tiles = tuple(int(t) for t in args.tiles.split(",") if t.strip())
    except ValueError:
        raise UppnetError(f"--tiles must be integers like 1,2,4, got {args.tiles!r}") from None
    if not tiles or min(tiles) < 1:
        raise UppnetError(f"--tiles must be positive integers, got {args.tiles!r}")
    params = ScalingParams(tiles=tuple(sorted(set(tiles))), repeats=max(1, args.repeats))
    scaling = run_scaling(methods, pairs, params, seed=args.seed, progress=not args.no_progress)
    document = {"machine": report.machine_info(), "git_commit": report.git_commit(),
                "settings": _settings(args, methods, [str(index_paths[0].resolve())]),
                "skipped_methods": skipped, "scaling": scaling}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "scaling.json").write_text(json.dumps(_jsonable(document), indent=2) + "\n")
    report.plot_scaling(scaling, args.out / "time_vs_map_size.png")
    print(format_scaling(scaling))
    print(f"wrote {args.out / 'scaling.json'}, {args.out / 'time_vs_map_size.png'}")
    return 0


def _report(args) -> int:
    from uppnet.bench import report
    from uppnet.bench.evaluate import RESULTS_FILE, ResultStore, aggregate, runtime_ratios
    from uppnet.bench.methods import CLASSICAL_METHODS, METHODS

    path = args.out / RESULTS_FILE
    if not path.is_file():
        raise UppnetError("no benchmark results here (run `uppnet-bench run` first)", path)
    rows = ResultStore(path).rows
    if not rows:
        raise UppnetError("the results file holds no rows", path)
    order = list(CLASSICAL_METHODS) + [m for m in METHODS if m not in CLASSICAL_METHODS]
    table = aggregate(rows, order)
    ratios = runtime_ratios(rows)
    previous = {}
    summary = args.out / "summary.json"
    if summary.is_file():
        try:
            previous = json.loads(summary.read_text()).get("settings", {})
        except json.JSONDecodeError:
            previous = {}
    report.write_summary(args.out, table, previous or {"command": "report"}, ratios)
    report.plot_recall_vs_imbalance(table, rows, args.out / "recall_vs_imbalance.png")
    print(report.format_table(table))
    if args.readme is not None:
        report.splice_into_readme(args.readme, (args.out / "results.md").read_text())
        print(f"updated {args.readme}")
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


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if getattr(args, "threads", None) is not None:
            _set_threads(args.threads)
        handler = {"run": _run, "scaling": _scaling, "report": _report, "methods": _methods}
        return handler[args.command](args)
    except UppnetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished pairs are kept; run the same command again to resume",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
