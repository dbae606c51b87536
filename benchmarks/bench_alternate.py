"""Cached query time, this tree against an earlier commit, alternated in the same minutes.

    python benchmarks/bench_alternate.py [--radius 10 | --index PAIRS.jsonl --limit 10]
        [--against 4a19020] [--rounds 2] [--threads 2] [--out results/.../alternate.json]

The machine's speed drifts by tens of percent over an hour, so two trees are only compared in
the same minutes: each round runs one worker process per tree, one after the other. A worker
registers the pairs (the real KITTI excerpt's frames cropped to ``--radius`` around the sensor,
``uppnet.bench.radius.real_radius_pairs``, or the first ``--limit`` pairs of ``--index``; each
query at the scale the runtime picks for it) against map caches prepared first, once each as a
warm-up and then twice, and reports the median over the pairs of each pair's faster time, and
each pair's answer (transformation, confidence), so that the output also says whether both trees
answered alike. ``--against`` checks the commit out
into a temporary git worktree; its ``runtime/`` and ``uppnet/`` packages are put on the worker's
path in place of the installed ones.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
EXCERPT = REPO.parent / "shared" / "data" / "kitti-odometry-00-excerpt"


def _pairs(radius: float, index: str | None, limit: int) -> list:
    from uppnet.bench.evaluate import pairs_from_index
    from uppnet.bench.radius import real_radius_pairs

    if index:
        return [p for p in pairs_from_index(index, limit) if not p.negative]
    return real_radius_pairs(EXCERPT, radius)


def worker(radius: float, index: str | None, limit: int, threads: int, model: Path) -> dict:
    """Time this process's packages on the pairs (module docstring)."""
    import numpy as np

    import uppnet_runtime
    from uppnet_runtime.malloc_arenas import limit_malloc_arenas
    from uppnet_runtime.pipeline import Registrar
    from uppnet_runtime.scales import ScaleLadder

    limit_malloc_arenas()
    registrar = Registrar(model, threads=threads)
    items, caches = [], {}
    for pair in _pairs(radius, index, limit):
        scan = np.asarray(pair.load_query(), dtype=np.float64)
        choice = ScaleLadder().choose(scan, model_voxel=registrar.config.geometry.voxel)
        key = (pair.map_key, choice.scale)
        if key not in caches:
            caches[key] = registrar.index_map(np.asarray(pair.load_map(), np.float64) * choice.scale)
        items.append((pair.pair_id, caches[key], scan * choice.scale, choice.factor))
    rows = []
    for pair_id, cache, scan, factor in items:
        registrar.register_detailed(None, scan, map_cache=cache, scale_factor=factor)   # warm-up
        outcomes = [registrar.register_detailed(None, scan, map_cache=cache, scale_factor=factor)
                    for _ in range(2)]
        result = outcomes[-1].result
        rows.append({"pair": pair_id, "seconds": min(o.result.timings["total"] for o in outcomes),
                     "registered": bool(result.registered), "confidence": result.confidence,
                     "transformation": np.asarray(result.transformation).tolist()})
    package = Path(uppnet_runtime.__file__).resolve().parent
    return {"median_s": float(np.median([r["seconds"] for r in rows])),
            "runtime_package": "this checkout" if package == REPO / "runtime"
            else "a worktree of the earlier commit", "pairs": rows}


def _run_worker(args, python_path: str | None, cwd: Path) -> dict:
    env = dict(os.environ)
    if python_path is not None:
        env["PYTHONPATH"] = python_path
    command = [sys.executable, str(Path(__file__).resolve()), "--worker", "--radius",
               str(args.radius), "--limit", str(args.limit), "--threads", str(args.threads),
               "--model", str(args.model)] + (["--index", str(args.index)] if args.index else [])
    done = subprocess.run(command, env=env, cwd=cwd, capture_output=True, text=True)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise SystemExit(f"bench_alternate: a worker failed ({cwd}): {last}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _earlier_tree(commit: str, folder: Path) -> Path:
    """A worktree of ``commit`` under ``folder`` and a folder that puts its packages first on a
    path (their installed names pointing at its ``runtime/`` and ``uppnet/``)."""
    tree = folder / "tree"
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "-f", str(tree), commit],
                   check=True, capture_output=True)
    packages = folder / "packages"
    packages.mkdir()
    (packages / "uppnet_runtime").symlink_to(tree / "runtime")
    (packages / "uppnet").symlink_to(tree / "uppnet")
    return packages


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--radius", type=float, default=10.0,
                        help="crop radius of the real excerpt's frames (m; without --index)")
    parser.add_argument("--index", type=Path, default=None, help="pairs.jsonl instead of the real crops")
    parser.add_argument("--limit", type=int, default=10, help="pairs of --index")
    parser.add_argument("--against", default=None, help="an earlier commit to alternate with")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--model", type=Path, default=REPO / "models" / "uppnet-default")
    parser.add_argument("--out", type=Path, default=None, help="the report (JSON; required)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(worker(args.radius, args.index, args.limit, args.threads, args.model)))
        return 0
    if args.out is None:
        parser.error("--out is required")
    if args.index is None and not EXCERPT.is_dir():
        print(f"bench_alternate: the real excerpt is missing: {EXCERPT}", file=sys.stderr)
        return 2
    if args.index is not None and not args.index.is_file():
        print(f"bench_alternate: {args.index}: no such pair index", file=sys.stderr)
        return 2
    args.index = None if args.index is None else args.index.resolve()   # workers run elsewhere
    from uppnet_runtime.io import portable_path
    from uppnet_runtime.provenance import git_commit, machine_info

    runs = {"this tree": [], args.against: []} if args.against else {"this tree": []}
    with tempfile.TemporaryDirectory() as scratch:
        earlier = _earlier_tree(args.against, Path(scratch)) if args.against else None
        try:
            for number in range(args.rounds):
                for name in runs:
                    here = name == "this tree"
                    run = _run_worker(args, None if here else str(earlier), REPO if here else earlier)
                    runs[name].append(run)
                    print(f"round {number + 1}: {name}: median {run['median_s']:.3f} s "
                          f"({run['runtime_package']})", flush=True)
        finally:
            if earlier is not None:
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force",
                                str(earlier.parent / "tree")], check=False, capture_output=True)
    answers = [[(p["transformation"], p["confidence"]) for p in run["pairs"]]
               for name in runs for run in runs[name]]
    report = {"script": "benchmarks/bench_alternate.py", "machine": machine_info(),
              "git_commit": git_commit(REPO), "threads": args.threads,
              "pairs": portable_path(args.index) if args.index
              else f"real excerpt cropped to {args.radius:g} m",
              "against": args.against, "medians_s": {n: [r["median_s"] for r in v] for n, v in runs.items()},
              "same_answers": all(a == answers[0] for a in answers), "runs": runs}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"same answers in every run: {report['same_answers']}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
