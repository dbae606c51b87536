"""Edge benchmark (issue 27): provider x precision x threads, cold and cached, time, peak memory
and RR.

For every execution provider asked for (``--providers``: onnxruntime's CPU provider by default;
one that this onnxruntime lacks is reported as skipped), every precision the model folder holds
(float32, and those ``uppnet-export --precision`` added) and every thread count, one child process (so each peak is its own, and threads are
pinned before NumPy loads) runs the torch-free runtime on the same pairs with ``uppnet-bench``'s
evaluator: per pair the cold latency (map prepared in the call), the cached latency (the prepared
map reused), the peak resident memory of the cold path (map preparation included) and of the
cached query alone, and whether the pose is right and accepted. A second measurement times what
a user waits for: ``uppnet-infer`` as a process on the example pair and ``--process-pairs``
pairs of the first index, from process start to the answer, cold and with a map cache (built by
a first run that is not counted), with each child's peak resident memory.

Usage:
  python benchmarks/bench_edge.py --index data/grid/r300_h10/test-yaw/pairs.jsonl \
      --index data/generalisation/index/test-industrial/pairs.jsonl --limit 10 \
      [--model models/uppnet-default] [--precisions float32,int8] [--threads 1,2] \
      [--providers cpu,openvino] [--out results/edge] [--readme README.md]
  python benchmarks/bench_edge.py --from-json results/edge/edge.json --readme README.md

Writes ``OUT/edge.json`` (every row, the summaries, the machine and commit) and ``OUT/edge.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
README_START = "<!-- EDGE_START -->"
README_END = "<!-- EDGE_END -->"


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, default=REPO / "models" / "uppnet-default")
    parser.add_argument("--index", type=Path, action="append", default=[],
                        help="pairs.jsonl to register (repeatable)")
    parser.add_argument("--limit", type=int, default=10, help="pairs per index, evenly spaced")
    parser.add_argument("--precisions", default=None,
                        help="comma list (default: float32 and every precision of the folder)")
    parser.add_argument("--threads", default="1,2", help="comma list of thread counts")
    parser.add_argument("--providers", default="cpu",
                        help="comma list of onnxruntime execution providers (uppnet-infer "
                             "--provider names: cpu, openvino, cuda, ...)")
    parser.add_argument("--startup-runs", type=int, default=3,
                        help="uppnet-infer processes timed per pair, cold and cached")
    parser.add_argument("--process-pairs", type=int, default=2,
                        help="pairs of the first index also run as uppnet-infer processes, "
                             "beside the example")
    parser.add_argument("--out", type=Path, default=REPO / "results" / "edge")
    parser.add_argument("--readme", type=Path, default=None)
    parser.add_argument("--from-json", type=Path, default=None)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--worker-precision", default="float32", help=argparse.SUPPRESS)
    parser.add_argument("--worker-threads", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--worker-provider", default="cpu", help=argparse.SUPPRESS)
    parser.add_argument("--worker-rows", type=Path, default=None, help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def pin_threads(threads: int) -> None:
    """Size the BLAS / OpenMP pools before NumPy loads."""
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = str(threads)


def worker(args: argparse.Namespace) -> None:
    """One (precision, threads) run over every index; rows appended to --worker-rows."""
    pin_threads(args.worker_threads)
    from uppnet_runtime.malloc_arenas import limit_malloc_arenas

    limit_malloc_arenas()       # as uppnet-infer's process has it
    from uppnet.bench.evaluate import ResultStore, pairs_from_index, run_benchmark
    from uppnet.bench.methods import OnnxRuntimeMethod

    method = OnnxRuntimeMethod(args.model, precision=args.worker_precision,
                               threads=args.worker_threads, provider=args.worker_provider,
                               name=f"uppnet_{args.worker_precision}_t{args.worker_threads}")
    store = ResultStore(args.worker_rows)
    pairs = [pair for index in args.index for pair in pairs_from_index(index, args.limit)]
    run_benchmark([method], pairs, store, progress=False)
    stage_file = args.worker_rows.with_suffix(".stages.json")
    stages = {**stage_memory(method.registrar, pairs[0]),
              "providers": list(method.registrar.blocks.providers)}
    stage_file.write_text(json.dumps(stages, indent=2))


def stage_memory(registrar, pair) -> dict:
    """Peak RSS per stage (``uppnet_runtime.timing.StagePeaks``) of one pair's cold query (the
    map prepared in the call) and cached query (the prepared map reused), in this process."""
    import numpy as np

    from uppnet_runtime.timing import StagePeaks

    map_points = np.asarray(pair.load_map(), dtype=np.float32)
    scan = np.asarray(pair.load_query(), dtype=np.float32)
    with StagePeaks() as cold:
        registrar.register(map_points, scan)
    cache = registrar.index_map(map_points)
    del map_points
    with StagePeaks() as cached:
        registrar.register(None, scan, map_cache=cache)
    return {"pair": pair.pair_id, "available": cold.available,
            "cold_mb": cold.peaks_mb, "cached_mb": cached.peaks_mb}


def run_worker(args: argparse.Namespace, provider: str, precision: str, threads: int,
               rows: Path) -> list[dict]:
    command = [sys.executable, str(Path(__file__).resolve()), "--worker", "--model",
               str(args.model), "--limit", str(args.limit), "--worker-precision", precision,
               "--worker-threads", str(threads), "--worker-provider", provider,
               "--worker-rows", str(rows)]
    for index in args.index:
        command += ["--index", str(index)]
    completed = subprocess.run(command, capture_output=True, text=True, check=False)
    if completed.returncode != 0:
        raise SystemExit(f"bench_edge: the {precision} x {threads} worker failed:\n"
                         f"{completed.stderr[-3000:]}")
    return [json.loads(line) for line in rows.read_text().splitlines() if line.strip()], \
        json.loads(rows.with_suffix(".stages.json").read_text())


def timed_child(command: list[str], env: dict | None = None) -> tuple[float, float, int]:
    """(wall seconds from start to exit, the child's peak RSS in MiB, exit code)."""
    start = time.perf_counter()
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               env=env)
    _, status, usage = os.wait4(process.pid, 0)
    wall = time.perf_counter() - start
    process.returncode = os.waitstatus_to_exitcode(status)
    return wall, usage.ru_maxrss / 1024.0, process.returncode


def child_environment(pycache: Path) -> dict:
    """This process's environment for a timed ``uppnet-infer`` child, with Python's bytecode
    written to and read from ``pycache`` (``PYTHONPYCACHEPREFIX``) even where
    ``PYTHONDONTWRITEBYTECODE`` is set: a wheel install compiles its modules when installed, so a
    user's process does not compile the runtime's ~60 modules (about 0.1 s) at every start; the
    source tree is left without ``__pycache__`` folders."""
    env = {name: value for name, value in os.environ.items()
           if name != "PYTHONDONTWRITEBYTECODE"}
    env["PYTHONPYCACHEPREFIX"] = str(pycache)
    return env


def process_runs(args: argparse.Namespace, provider: str, precision: str, threads: int,
                 pair: tuple[Path, Path]) -> dict:
    """What a user waits for: ``uppnet-infer MAP SCAN`` as a process, from its start to the
    answer, cold (no map cache: the map prepared in the call) and cached (``--map-cache``, built
    by a first run that is not counted), ``--startup-runs`` times each; the child's peak RSS.
    The children keep compiled bytecode (``child_environment``), as an installed package has."""
    from uppnet_runtime.io import portable_path

    map_path, scan_path = pair
    command = [sys.executable, "-m", "uppnet_runtime.cli", str(map_path), str(scan_path),
               "--model", str(args.model), "--precision", precision, "--threads", str(threads),
               "--provider", provider]
    with tempfile.TemporaryDirectory() as scratch:
        env = child_environment(Path(scratch) / "pycache")
        cache = ["--map-cache", str(Path(scratch) / "map.cache.npz")]
        timed_child(command + cache, env)       # builds the map cache and the bytecode
        cold = [timed_child(command, env) for _ in range(args.startup_runs)]
        cached = [timed_child(command + cache, env) for _ in range(args.startup_runs)]
    return {"map": portable_path(map_path), "scan": portable_path(scan_path),
            "cold_s": [run[0] for run in cold], "cold_median_s": statistics.median(r[0] for r in cold),
            "cold_peak_mb": max(run[1] for run in cold),
            "cached_s": [run[0] for run in cached],
            "cached_median_s": statistics.median(run[0] for run in cached),
            "cached_peak_mb": max(run[1] for run in cached),
            "registered": all(run[2] == 0 for run in cold + cached)}


def process_pairs(args: argparse.Namespace) -> list[tuple[Path, Path]]:
    """The example pair and the first ``--process-pairs`` pairs of the first index."""
    from uppnet.bench.evaluate import evenly_spaced
    from uppnet.data.pairs import load_pairs

    pairs = [(REPO / "examples" / "map.ply", REPO / "examples" / "scan.bin")]
    if args.index and args.process_pairs:
        records = load_pairs(args.index[0], include_negatives=False)
        pairs += [(r.map, r.query) for r in evenly_spaced(records, args.process_pairs)]
    return pairs


def summarize(rows: list[dict]) -> dict:
    from uppnet.bench.evaluate import summarize_rows

    by_index = {}
    for index in dict.fromkeys(row["index"] for row in rows):
        chosen = [row for row in rows if row["index"] == index]
        summary = summarize_rows(chosen)
        cached_peaks = [r["peak_rss_cached_mb"] for r in chosen if r.get("peak_rss_cached_mb")]
        by_index[index] = {
            "pairs": summary["num_pairs"], "rr": summary["rr"],
            "accepted_right": summary["num_accepted_right"],
            "wrong_accepted": sum(1 for r in chosen if r.get("accepted") and
                                  not r.get("registered") and not r.get("negative")),
            "cached_median_s": summary["latency_cached_median_s"],
            "cold_median_s": summary["latency_cold_median_s"],
            "peak_cold_mb": summary["peak_rss_max_mb"],
            "peak_cached_mb": max(cached_peaks) if cached_peaks else None}
    return by_index


def measure(args: argparse.Namespace) -> dict:
    from uppnet_runtime.errors import UppnetError
    from uppnet_runtime.io import portable_path
    from uppnet_runtime.manifest import load_model_dir
    from uppnet_runtime.onnx_blocks import session_providers
    from uppnet_runtime.provenance import git_commit, machine_info

    manifest = load_model_dir(args.model)
    precisions = (args.precisions.split(",") if args.precisions else
                  ["float32", *manifest.precisions])
    threads = [int(t) for t in args.threads.split(",")]
    args.out.mkdir(parents=True, exist_ok=True)
    runs, skipped, user_pairs = [], [], process_pairs(args)
    for provider in args.providers.split(","):
        try:
            session_providers(provider)
        except UppnetError as exc:
            print(f"bench_edge: skipped provider {provider}: {exc}", flush=True)
            skipped.append({"provider": provider, "reason": str(exc)})
            continue
        for precision in precisions:
            for count in threads:
                runs.append(measure_run(args, manifest, provider, precision, count, user_pairs))
    return {"benchmark": "edge", "machine": machine_info(), "git_commit": git_commit(REPO),
            "model": portable_path(args.model), "onnxruntime": onnxruntime_version(),
            "indexes": [str(i) for i in args.index], "limit": args.limit, "runs": runs,
            "skipped_providers": skipped}


def measure_run(args: argparse.Namespace, manifest, provider: str, precision: str,
                threads: int, user_pairs: list) -> dict:
    """One provider x precision x threads: the evaluator's rows (a worker process) and the
    uppnet-infer processes; ``providers`` are the sessions' own, first choice first."""
    from uppnet_runtime.onnx_blocks import session_providers

    rows_path = args.out / f"rows-{provider}-{precision}-t{threads}.jsonl"
    rows_path.unlink(missing_ok=True)
    print(f"bench_edge: {provider}, {precision}, {threads} thread(s) ...", flush=True)
    rows, stages = run_worker(args, provider, precision, threads, rows_path) if args.index \
        else ([], None)
    return {"provider": provider, "precision": precision, "threads": threads,
            "providers": stages["providers"] if stages else session_providers(provider),
            "replaced_blocks": sorted(manifest.precision_graphs(precision)),
            "pairs": summarize(rows) if rows else {}, "stage_peaks": stages,
            "processes": [process_runs(args, provider, precision, threads, pair)
                          for pair in user_pairs]}


def onnxruntime_version() -> str:
    import onnxruntime

    return onnxruntime.__version__


def _seconds(value) -> str:
    return "-" if value is None else f"{value:.2f}"


def _mb(value) -> str:
    return "-" if value is None else f"{value:.0f}"


def ran_on(run: dict) -> str:
    """The provider a run's sessions ran on, short (``CPU``, ``OpenVINO``; older reports: CPU)."""
    first = run.get("providers", ["CPUExecutionProvider"])[0]
    return first.removesuffix("ExecutionProvider")


def markdown(report: dict) -> str:
    lines = ["| provider | precision | threads | pairs | accepted and right / wrong accepted | "
             "cached median (s) | cold median (s) | peak cached (MB) | peak cold (MB) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for run in report["runs"]:
        for index, row in run["pairs"].items():
            lines.append(f"| {ran_on(run)} | {run['precision']} | {run['threads']} | "
                         f"{index} ({row['pairs']}) | "
                         f"{row['accepted_right']} / {row['wrong_accepted']} | "
                         f"{_seconds(row['cached_median_s'])} | {_seconds(row['cold_median_s'])} | "
                         f"{_mb(row['peak_cached_mb'])} | {_mb(row['peak_cold_mb'])} |")
    lines += ["", "uppnet-infer as a process, start to answer (median) and peak RSS (its bytecode "
              "compiled once, as an installed package has it):", "",
              "| provider | precision | threads | blocks replaced | map + scan | cached (s) | "
              "cached peak (MB) | cold (s) | cold peak (MB) | registered |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for run in report["runs"]:
        for proc in run["processes"]:
            lines.append(f"| {ran_on(run)} | {run['precision']} | {run['threads']} | "
                         f"{', '.join(run['replaced_blocks']) or '-'} | {proc['map']} + "
                         f"{Path(proc['scan']).name} | {_seconds(proc['cached_median_s'])} | "
                         f"{_mb(proc['cached_peak_mb'])} | {_seconds(proc['cold_median_s'])} | "
                         f"{_mb(proc['cold_peak_mb'])} | {'yes' if proc['registered'] else 'no'} |")
    lines += _stage_table(report)
    for skipped in report.get("skipped_providers", []):
        lines += ["", f"Provider {skipped['provider']} skipped: {skipped['reason']}"]
    machine = report["machine"]
    lines += ["", f"Machine: {machine.get('cpu_model')}, {machine.get('usable_cores')} cores; "
              f"commit {report['git_commit'][:12]}; model {report['model']}."]
    return "\n".join(lines) + "\n"


def _stage_table(report: dict) -> list[str]:
    """Peak RSS per stage of the first run's stage measurement (cold and cached query)."""
    stages = next((run["stage_peaks"] for run in report["runs"] if run.get("stage_peaks")), None)
    if not stages or not stages.get("available"):
        return []
    run = next(run for run in report["runs"] if run.get("stage_peaks"))
    names = [n for n in dict.fromkeys([*stages["cold_mb"], *stages["cached_mb"]]) if n != "total"]
    lines = ["", f"Peak RSS per stage ({run['precision']}, {run['threads']} thread(s), pair "
             f"{stages['pair']}, in the benchmark's process, MB):", "",
             "| stage | cold query | cached query |", "|---|---|---|"]
    for name in names:
        lines.append(f"| {name} | {_mb(stages['cold_mb'].get(name))} | "
                     f"{_mb(stages['cached_mb'].get(name))} |")
    return lines


def write_readme(readme: Path, section: str) -> None:
    text = readme.read_text()
    if README_START not in text or README_END not in text:
        raise SystemExit(f"bench_edge: {readme} has no {README_START} ... {README_END} markers")
    head, rest = text.split(README_START, 1)
    _, tail = rest.split(README_END, 1)
    readme.write_text(f"{head}{README_START}\n{section}{README_END}{tail}")


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.worker:
        worker(args)
        return
    if args.from_json is not None:
        report = json.loads(args.from_json.read_text())
    else:
        report = measure(args)
        (args.out / "edge.json").write_text(json.dumps(report, indent=2) + "\n")
        (args.out / "edge.md").write_text(markdown(report))
        print(f"wrote {args.out / 'edge.json'} and {args.out / 'edge.md'}")
    print(markdown(report))
    if args.readme is not None:
        write_readme(args.readme, markdown(report))


if __name__ == "__main__":
    main()
