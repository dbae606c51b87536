"""A/B benchmark of the matching stages: this checkout against a baseline checkout, on the same
machine in the same run, on the example pair and on simulated pairs, with the accuracy of both.

Each round runs one child process per checkout (alternating which goes first, so slow phases of a
loaded machine hit both): the child imports ``uppnet_runtime`` from its checkout (a path shim in
front of the installed package), builds the map cache of every pair once, then registers the
query ``--repeats`` times with the cache (``Registrar.register``, ICP off), and once more through
``register_sides`` with a profile stopwatch when the checkout has one (the sub-stages). The JSON
holds every run; the table gives per pair and checkout the median stage seconds, and the
accuracy: rotation / translation error against the ground truth (simulated pairs) and against the
baseline's transform (every pair).

Pairs: examples/map.ply + examples/scan.bin, and ``uppnet.data.synthetic_pair(seed, range_=100,
hop=10, sensor="hdl64")`` for each ``--synthetic`` seed (generated once, kept in ``--pairs-dir``);
with ``--negatives`` also queries against the maps of other places, which must come out "not
registered" (the table marks a wrong decision).

Usage: python benchmarks/bench_speed.py --baseline ../wt-base [--threads 2] [--rounds 3]
       [--repeats 2] [--synthetic 0 1 2] [--negatives] [--pairs-dir DIR] [--output PATH]
Default output: results/bench_speed-<host>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = {"uppnet_runtime": "runtime", "uppnet": "uppnet"}


@dataclass(frozen=True)
class PairSettings:
    """The simulated pairs (``uppnet.data.synthetic_pair``) and the accuracy bounds reported."""

    range_: int = 100
    hop: int = 10
    sensor: str = "hdl64"
    max_rotation_error_deg: float = 5.0
    max_translation_error_m: float = 2.0


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, help="the baseline checkout (repository root)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=3, help="child processes per checkout")
    parser.add_argument("--repeats", type=int, default=2, help="timed registrations per child")
    parser.add_argument("--synthetic", type=int, nargs="*", default=[0, 1, 2])
    parser.add_argument("--pairs-dir", type=Path, default=Path(tempfile.gettempdir()) / "uppnet-pairs")
    parser.add_argument("--negatives", action="store_true",
                        help="also register queries against maps of other places (must fail)")
    parser.add_argument("--model", type=Path, default=REPO / "models" / "uppnet-default")
    parser.add_argument("--seed", type=int, default=0, help="RANSAC seed")
    parser.add_argument("--output", type=Path, default=None)
    parser.add_argument("--worker", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--pairs-file", type=Path, default=None, help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def import_from(root: Path) -> None:
    """Make ``import uppnet_runtime`` / ``import uppnet`` load ``root``'s folders (links in a
    temporary folder put first on sys.path, ahead of the installed editable finder)."""
    shim = Path(tempfile.mkdtemp(prefix="uppnet-shim-"))
    for package, folder in PACKAGES.items():
        (shim / package).symlink_to(Path(root).resolve() / folder, target_is_directory=True)
    sys.path.insert(0, str(shim))


# --- pairs -----------------------------------------------------------------------------------
def pair_files(args: argparse.Namespace, settings: PairSettings) -> list[dict]:
    """The pairs as {name, map, query, truth, negative}: map / query = (file, key) with key None
    for a point cloud file or the array's name in a .npz; truth = (file, key) or None. The
    simulated pairs are written to ``--pairs-dir`` when missing. Negatives: the example map
    with the first simulated query, and each simulated map with the next seed's query."""
    example = {"map": (str(REPO / "examples" / "map.ply"), None),
               "query": (str(REPO / "examples" / "scan.bin"), None)}
    pairs = [{"name": "example", **example, "truth": None, "negative": False}]
    args.pairs_dir.mkdir(parents=True, exist_ok=True)
    simulated = []
    for seed in args.synthetic:
        path = args.pairs_dir / f"seed{seed}-range{settings.range_}-hop{settings.hop}-{settings.sensor}.npz"
        if not path.exists():
            import numpy as np

            from uppnet.data import synthetic_pair

            map_points, query, truth = synthetic_pair(seed, range_=settings.range_,
                                                      hop=settings.hop, sensor=settings.sensor)
            np.savez(path, map=map_points, query=query, truth=truth)
        simulated.append((seed, str(path)))
        pairs.append({"name": f"synthetic-{seed}", "map": (str(path), "map"),
                      "query": (str(path), "query"), "truth": (str(path), "truth"),
                      "negative": False})
    if args.negatives and simulated:
        pairs.append({"name": f"negative-example-{simulated[0][0]}", "map": example["map"],
                      "query": (simulated[0][1], "query"), "truth": None, "negative": True})
        for (seed, path), (other, other_path) in zip(simulated, simulated[1:]):
            pairs.append({"name": f"negative-{seed}-{other}", "map": (path, "map"),
                          "query": (other_path, "query"), "truth": None, "negative": True})
    return pairs


def _load(source):
    import numpy as np

    from uppnet_runtime.io import read_point_cloud

    path, key = source
    return read_point_cloud(path) if key is None else np.load(path)[key]


def load_pair(pair: dict):
    """(map (N, 3), query (Q, 3), truth (4, 4) or None)."""
    truth = None if pair["truth"] is None else _load(pair["truth"])
    return _load(pair["map"]), _load(pair["query"]), truth


# --- the worker (one checkout, one child process) -----------------------------------------------
def worker(args: argparse.Namespace) -> dict:
    import inspect

    import numpy as np

    from bench_runtime import median_timings, prepared_query
    from uppnet_runtime.pipeline import Registrar
    from uppnet_runtime.registration import register_sides
    from uppnet_runtime.timing import Stopwatch

    registrar = Registrar(args.model, threads=args.threads)
    profiled = "profile" in inspect.signature(register_sides).parameters
    answers = {}
    for pair in json.loads(args.pairs_file.read_text()):
        map_points, query, _ = load_pair(pair)
        cache = registrar.index_map(map_points, with_normals=False)
        runs, result = [], None
        for _ in range(args.repeats):
            result = registrar.register(None, query, seed=args.seed, refine=False, map_cache=cache)
            runs.append(dict(result.timings))
        profile = None
        if profiled:
            stopwatch, parts = Stopwatch(), Stopwatch()
            from uppnet_runtime.search import SearchPolicy

            register_sides(registrar.blocks, cache.cloud, prepared_query(registrar, query)[0],
                           registrar.config, SearchPolicy(seed=args.seed), stopwatch=stopwatch,
                           profile=parts)
            profile = {**stopwatch.timings, **parts.timings}
        answers[pair["name"]] = {
            "runs": runs, "medians": median_timings(runs), "profile": profile,
            "transformation": np.asarray(result.transformation).tolist(),
            "inlier_count": int(result.inlier_count), "registered": bool(result.registered),
            "num_correspondences": int(result.num_correspondences)}
    return answers


def run_worker(root: Path, args: argparse.Namespace, pairs_file: Path) -> dict:
    command = [sys.executable, str(Path(__file__).resolve()), "--worker", str(root.resolve()),
               "--pairs-file", str(pairs_file), "--threads", str(args.threads),
               "--repeats", str(args.repeats), "--model", str(args.model.resolve()),
               "--seed", str(args.seed)]
    env = {**os.environ, **{name: str(args.threads) for name in
                            ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}}
    completed = subprocess.run(command, capture_output=True, text=True, cwd=REPO, env=env,
                               check=False)
    if completed.returncode != 0:
        raise SystemExit(f"bench_speed: the worker for {root} failed:\n{completed.stderr[-4000:]}")
    return json.loads(completed.stdout.strip().splitlines()[-1])


# --- the parent --------------------------------------------------------------------------------
def errors(estimate, reference) -> tuple[float, float]:
    """(rotation error in degrees, translation error in m) of two (4, 4) transforms."""
    import numpy as np

    from uppnet_runtime.metrics import rotation_error_deg, translation_error

    estimate, reference = np.asarray(estimate), np.asarray(reference)
    return (rotation_error_deg(estimate[:3, :3], reference[:3, :3]),
            translation_error(estimate[:3, 3], reference[:3, 3]))


def summarise(rounds: dict[str, list[dict]], pairs: list[dict], settings: PairSettings) -> dict:
    """Per pair and checkout: the median of every stage over all rounds and repeats, the median
    profile, and the accuracy (of the last round's transform)."""
    summary = {}
    for pair in pairs:
        name = pair["name"]
        truth = load_pair(pair)[2]
        entry = {}
        for label, answers in rounds.items():
            runs = [run for answer in answers for run in answer[name]["runs"]]
            profiles = [answer[name]["profile"] for answer in answers if answer[name]["profile"]]
            last = answers[-1][name]
            stages = sorted({stage for run in runs for stage in run})
            parts = sorted({stage for run in profiles for stage in run})
            entry[label] = {
                "medians": {s: statistics.median(r[s] for r in runs if s in r) for s in stages},
                "profile": {s: statistics.median(r[s] for r in profiles if s in r) for s in parts},
                "transformation": last["transformation"], "inlier_count": last["inlier_count"],
                "num_correspondences": last["num_correspondences"],
                "registered": last["registered"]}
            if truth is not None:
                rotation, translation = errors(last["transformation"], truth)
                entry[label]["truth_errors"] = {
                    "rotation_deg": rotation, "translation_m": translation,
                    "correct": rotation < settings.max_rotation_error_deg and
                    translation < settings.max_translation_error_m}
        rotation, translation = errors(entry["current"]["transformation"],
                                       entry["baseline"]["transformation"])
        entry["current_vs_baseline"] = {"rotation_deg": rotation, "translation_m": translation}
        entry["negative"] = pair["negative"]
        summary[name] = entry
    return summary


STAGES = ("attention", "super_matching", "point_matching", "ransac", "total")


def print_summary(summary: dict) -> None:
    print(f"{'pair':14s}{'checkout':10s}" + "".join(f"{s:>15s}" for s in STAGES) +
          f"{'RE deg':>9s}{'TE m':>8s}{'K':>6s}{'inl':>6s}")
    for name, entry in summary.items():
        for label in ("baseline", "current"):
            side = entry[label]
            errs = side.get("truth_errors")
            print(f"{name:14s}{label:10s}" + "".join(
                f"{side['medians'].get(s, float('nan')):15.3f}" for s in STAGES) +
                (f"{errs['rotation_deg']:9.2f}{errs['translation_m']:8.2f}" if errs else
                 f"{'-':>9s}{'-':>8s}") +
                f"{side['num_correspondences']:6d}{side['inlier_count']:6d}" +
                ("  registered" if side["registered"] else "  not registered") +
                ("  WRONG" if side["registered"] == entry["negative"] else ""))
        diff = entry["current_vs_baseline"]
        print(f"{'':14s}current vs baseline: {diff['rotation_deg']:.3f} deg, "
              f"{diff['translation_m']:.3f} m")
    parts = sorted({p for entry in summary.values() for p in entry["current"]["profile"]} |
                   {p for entry in summary.values() for p in entry["baseline"]["profile"]})
    parts = [p for p in parts if "." in p]
    if parts:
        print(f"\n{'sub-stage (median over pairs)':32s}{'baseline':>10s}{'current':>10s}")
        for part in parts:
            values = {label: [e[label]["profile"][part] for e in summary.values()
                              if part in e[label]["profile"]] for label in ("baseline", "current")}
            print(f"{part:32s}" + "".join(
                f"{statistics.median(v):10.3f}" if v else f"{'-':>10s}" for v in values.values()))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.worker is not None:
        import_from(args.worker)
        sys.path.insert(1, str(Path(__file__).resolve().parent))
        print(json.dumps(worker(args)))
        return 0
    if args.baseline is None:
        raise SystemExit("bench_speed: --baseline ROOT is required")
    settings = PairSettings()
    pairs = pair_files(args, settings)
    rounds: dict[str, list[dict]] = {"baseline": [], "current": []}
    roots = {"baseline": args.baseline, "current": REPO}
    with tempfile.TemporaryDirectory(prefix="uppnet-bench-speed-") as temporary:
        pairs_file = Path(temporary) / "pairs.json"
        pairs_file.write_text(json.dumps(pairs))
        for round_index in range(args.rounds):
            order = ("baseline", "current") if round_index % 2 == 0 else ("current", "baseline")
            for label in order:
                rounds[label].append(run_worker(roots[label], args, pairs_file))
                print(f"round {round_index + 1}/{args.rounds}: {label} done", file=sys.stderr)
    summary = summarise(rounds, pairs, settings)
    from uppnet_runtime.io import portable_path
    from uppnet_runtime.provenance import git_commit, machine_info

    report = {"benchmark": "bench_speed", "machine": machine_info(),
              "commits": {"baseline": git_commit(args.baseline), "current": git_commit()},
              "settings": {"threads": args.threads, "rounds": args.rounds,
                           "repeats": args.repeats, "seed": args.seed, "model": portable_path(args.model),
                           "pairs": [p["name"] for p in pairs], **asdict(settings)},
              "load_average": os.getloadavg(), "summary": summary, "rounds": rounds}
    output = args.output or REPO / "results" / f"bench_speed-{socket.gethostname()}.json"
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(report, indent=2) + "\n")
    print_summary(summary)
    print(f"wrote {output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
