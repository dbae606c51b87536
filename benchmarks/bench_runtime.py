"""Runtime benchmark: the ONNX pipeline (uppnet_runtime.pipeline) against the torch eager reference
(uppnet.pipeline.register_reference) on the same pair, per stage and in total.

Each pipeline runs in its own child process (so each peak RSS is its own, and the ONNX child
never imports torch), ``--repeats`` times per mode; the JSON holds every run and the medians:

  onnx_cold      Registrar.register from the raw map (map pyramid + backbone in the call), ICP off
  onnx_cached    the same with the map cache (Registrar.index_map, built once, timed separately)
  onnx_refined   cached, with the final point-to-plane ICP (its "refine" stage)
  torch          register_reference (eager, no grad); it has no cache and no ICP (--no-torch:
                 skipped)
  bev            the benchmark's BEV correlative search + ICP (uppnet.bench.bev), cold (map and
                 query) and cached (the query against its prepared map) (--no-bev: skipped)

It prints the ratios the speed issue asks for: ONNX cold / torch, ONNX cached / BEV cached and
ONNX cold / BEV cold (``ratios`` in the JSON).

The stage profile (``profile`` in the JSON, the second table) splits the cached pipeline's
matching stages into their parts (``register_sides(..., profile=...)``): super point matching
(scores = the learned block, sinkhorn, topk, cap, structured), point matching (scores, sinkhorn,
topk, dedup = merge and cap, structured) and RANSAC (hypotheses, scoring, refine), with the work
sizes of every proposed submap (super point matches, point matches, RANSAC hypotheses, inliers).

Model: ``--checkpoint`` (a training checkpoint; exported to a temporary model folder unless
``--model`` names its export) or, without one, an untrained UPPNet seeded with ``--model-seed``
(then the timings are those of an untrained model: the matching stages depend on how many
correspondences survive, so report which model was used). Pair: examples/map.ply +
examples/scan.bin (default) or ``--map`` / ``--scan``.

Usage: python benchmarks/bench_runtime.py [--threads 1] [--repeats 3] [--checkpoint CKPT]
       [--model DIR] [--map FILE --scan FILE] [--no-torch] [--output PATH]
Default output: results/bench_runtime-<host>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from uppnet_runtime.io import portable_path
from uppnet_runtime.provenance import git_commit, machine_info

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MAP = REPO / "examples" / "map.ply"
DEFAULT_SCAN = REPO / "examples" / "scan.bin"
ONNX_MODES = ("onnx_cold", "onnx_cached", "onnx_refined")


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="threads of both pipelines (default 1)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per mode (default 3)")
    parser.add_argument("--checkpoint", type=Path, default=None, help="training checkpoint")
    parser.add_argument("--model", type=Path, default=None,
                        help="the checkpoint's exported model folder (default: export it)")
    parser.add_argument("--model-seed", type=int, default=0,
                        help="seed of the untrained model used without --checkpoint")
    parser.add_argument("--map", type=Path, default=DEFAULT_MAP)
    parser.add_argument("--scan", type=Path, default=DEFAULT_SCAN)
    parser.add_argument("--seed", type=int, default=0, help="RANSAC seed")
    parser.add_argument("--output", type=Path, default=None)
    parser.add_argument("--no-torch", action="store_true",
                        help="skip the torch reference (the ONNX modes and the profile only)")
    parser.add_argument("--no-bev", action="store_true", help="skip the BEV baseline")
    parser.add_argument("--worker", choices=("onnx", "torch", "bev"), default=None,
                        help=argparse.SUPPRESS)
    parser.add_argument("--worker-checkpoint", type=Path, default=None, help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def pin_threads(threads: int) -> None:
    """Thread pools are sized when numpy / torch load: pin them before those imports."""
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                 "NUMEXPR_NUM_THREADS"):
        os.environ[name] = str(threads)


def peak_rss_mib() -> float:
    """Peak resident set size of this process (MiB; Linux reports ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def median_timings(runs: list[dict]) -> dict:
    """Median of every stage over the runs: {stage: seconds}."""
    stages = sorted({stage for run in runs for stage in run})
    return {stage: statistics.median(run[stage] for run in runs if stage in run)
            for stage in stages}


def _summary(result) -> dict:
    return {"registered": bool(result.registered), "submap_index": int(result.submap_index),
            "inlier_count": int(result.inlier_count),
            "num_correspondences": int(result.num_correspondences),
            "transformation": [list(map(float, row)) for row in result.transformation]}


# --- workers (child processes) ---------------------------------------------------------------
def onnx_worker(args: argparse.Namespace) -> dict:
    from uppnet_runtime.io import read_point_cloud
    from uppnet_runtime.pipeline import Registrar

    started = time.perf_counter()
    registrar = Registrar(args.model, threads=args.threads)
    load_seconds = time.perf_counter() - started
    map_points, scan = read_point_cloud(args.map), read_point_cloud(args.scan)
    runs: dict[str, list[dict]] = {mode: [] for mode in ONNX_MODES}
    index_seconds, results = [], {}
    for _ in range(args.repeats):
        result = registrar.register(map_points, scan, seed=args.seed, refine=False)
        runs["onnx_cold"].append(dict(result.timings))
        results["onnx_cold"] = result
    for _ in range(args.repeats):
        started = time.perf_counter()
        cache = registrar.index_map(map_points)
        index_seconds.append(time.perf_counter() - started)
    for mode, refine in (("onnx_cached", False), ("onnx_refined", True)):
        for _ in range(args.repeats):
            result = registrar.register(None, scan, seed=args.seed, refine=refine,
                                        map_cache=cache)
            runs[mode].append(dict(result.timings))
            results[mode] = result
    icp_seconds = time_icp(registrar, cache, scan, results["onnx_cached"].transformation,
                           args.repeats)
    return {"load_seconds": load_seconds, "index_map_seconds": index_seconds,
            "icp_seconds": icp_seconds, "runs": runs,
            "profile": stage_profile(registrar, cache, scan, args.seed, args.repeats),
            "medians": {mode: median_timings(r) for mode, r in runs.items()},
            "results": {mode: _summary(r) for mode, r in results.items()},
            "torch_imported": "torch" in sys.modules, "peak_rss_mib": peak_rss_mib()}


def time_icp(registrar, cache, scan, transformation, repeats: int) -> list[float]:
    """Seconds of the final ICP from ``transformation`` (it runs in the pipeline only for a
    registered pair, so it is also timed on its own)."""
    from uppnet_runtime.refine import refine_point_to_plane
    from uppnet_runtime.subsample import voxel_subsample

    query_level0 = voxel_subsample(scan, registrar.config.geometry.voxel)
    seconds = []
    for _ in range(repeats):
        started = time.perf_counter()
        refine_point_to_plane(query_level0, cache.cloud.points, cache.normals,
                              transformation, registrar.config, registrar.icp)
        seconds.append(time.perf_counter() - started)
    return seconds


def prepared_query(registrar, scan):
    """The query's PreparedCloud with features, in the local frame ``Registrar.register`` uses
    (float32 around the bounding-box centre, levelled by the dominant plane)."""
    import numpy as np

    from uppnet_runtime.local_frame import make_frame
    from uppnet_runtime.prepared_cloud import prepare_cloud

    query = np.asarray(scan, dtype=np.float64)
    local = make_frame(query, registrar.config.geometry.voxel, True).to_local(query).astype(
        np.float32)
    return prepare_cloud(local, registrar.config, workers=registrar.threads).with_features(
        registrar.blocks.backbone)


def stage_profile(registrar, cache, scan, seed: int, repeats: int) -> dict:
    """The matching stages and their sub-stages on the cached map, ``repeats`` runs of
    ``register_sides`` with a profile stopwatch: {"runs": [{stage: s}], "medians": {stage: s},
    "work": per proposed submap {submap, super_matches, point_matches, hypotheses, inliers}}."""
    from uppnet_runtime.registration import register_sides
    from uppnet_runtime.super_point_matching import match_super_points
    from uppnet_runtime.timing import Stopwatch

    query_cloud = prepared_query(registrar, scan)
    runs, pair = [], None
    for _ in range(repeats):
        stopwatch, profile = Stopwatch(), Stopwatch()
        pair = register_sides(registrar.blocks, cache.cloud, query_cloud, registrar.config,
                              seed=seed, stopwatch=stopwatch, profile=profile)
        runs.append({**stopwatch.timings, **profile.timings})
    work = []
    for candidate in pair.candidates:
        supers = match_super_points(registrar.blocks, cache.cloud, query_cloud, pair.proposal,
                                    candidate.submap_index, registrar.config.matching)
        work.append({"submap": candidate.submap_index, "super_matches": supers.count,
                     "point_matches": int(candidate.src.shape[0]),
                     "hypotheses": int(candidate.ransac.iterations),
                     "inliers": int(candidate.ransac.inlier_count)})
    return {"runs": runs, "medians": median_timings(runs), "work": work}


def print_profile(profile: dict) -> None:
    """The profile's stage table: each matching stage, then its parts indented."""
    medians = profile["medians"]
    print(f"{'stage (cached, median)':32s}{'seconds':>10s}")
    for stage in ("submaps", "attention", "proposal", "super_matching", "point_matching", "ransac"):
        if stage not in medians:
            continue
        print(f"{stage:32s}{medians[stage]:10.3f}")
        for part in sorted(name for name in medians if name.startswith(stage + ".")):
            print(f"{'  ' + part.split('.', 1)[1]:32s}{medians[part]:10.3f}")
    for entry in profile["work"]:
        print("  submap {submap}: {super_matches} super point matches, {point_matches} point "
              "matches, {hypotheses} RANSAC hypotheses, {inliers} inliers".format(**entry))


def torch_worker(args: argparse.Namespace) -> dict:
    import torch

    from uppnet.pipeline import register_reference
    from uppnet_runtime.io import read_point_cloud

    torch.set_num_threads(args.threads)
    model = load_torch_model(args.worker_checkpoint, args.model_seed)
    map_points, scan = read_point_cloud(args.map), read_point_cloud(args.scan)
    runs, result = [], None
    with torch.no_grad():
        for _ in range(args.repeats):
            result = register_reference(model, map_points, scan, model.config, seed=args.seed)
            runs.append(dict(result.timings))
    return {"runs": {"torch": runs}, "medians": {"torch": median_timings(runs)},
            "results": {"torch": _summary(result)}, "peak_rss_mib": peak_rss_mib()}


def bev_worker(args: argparse.Namespace) -> dict:
    """The BEV baseline on the same pair: cold (prepare the map + register) and cached."""
    from uppnet.bench.bev import BevCorrelativeSearch
    from uppnet_runtime.io import read_point_cloud

    method = BevCorrelativeSearch()
    map_points, scan = read_point_cloud(args.map), read_point_cloud(args.scan)
    cold, cached = [], []
    for _ in range(args.repeats):
        started = time.perf_counter()
        prepared = method.prepare_map(map_points)
        method.register_prepared(prepared, scan, args.seed)
        cold.append({"total": time.perf_counter() - started})
    for _ in range(args.repeats):
        started = time.perf_counter()
        result = method.register_prepared(prepared, scan, args.seed)
        cached.append({"total": time.perf_counter() - started})
    return {"runs": {"bev_cold": cold, "bev_cached": cached},
            "medians": {"bev_cold": median_timings(cold), "bev_cached": median_timings(cached)},
            "transformation": [list(map(float, row)) for row in result.transformation],
            "peak_rss_mib": peak_rss_mib()}


def speed_ratios(medians: dict) -> dict:
    """The speed issue's ratios from the median totals (None where a row was skipped)."""
    def ratio(top: str, bottom: str):
        if top not in medians or bottom not in medians:
            return None
        return medians[top]["total"] / medians[bottom]["total"]
    return {"torch_over_onnx_cold": ratio("torch", "onnx_cold"),
            "onnx_cached_over_bev_cached": ratio("onnx_cached", "bev_cached"),
            "onnx_cold_over_bev_cold": ratio("onnx_cold", "bev_cold")}


def load_torch_model(checkpoint: Path | None, model_seed: int):
    import torch

    from uppnet.checkpoint import load_model_from_checkpoint
    from uppnet.model import UPPNet
    from uppnet_runtime.config import ModelConfig

    if checkpoint is not None:
        return load_model_from_checkpoint(checkpoint)[0]
    torch.manual_seed(model_seed)
    return UPPNet(ModelConfig()).eval()


# --- the parent ------------------------------------------------------------------------------
def onnxruntime_version() -> str:
    import onnxruntime

    return onnxruntime.__version__


def run_worker(kind: str, args: argparse.Namespace, model_dir: Path,
               checkpoint: Path | None) -> dict:
    command = [sys.executable, str(Path(__file__).resolve()), "--worker", kind,
               "--threads", str(args.threads), "--repeats", str(args.repeats),
               "--model", str(model_dir), "--map", str(args.map), "--scan", str(args.scan),
               "--seed", str(args.seed), "--model-seed", str(args.model_seed)]
    if checkpoint is not None:
        command += ["--worker-checkpoint", str(checkpoint)]
    completed = subprocess.run(command, capture_output=True, text=True, cwd=REPO, check=False)
    if completed.returncode != 0:
        raise SystemExit(f"bench: the {kind} worker failed:\n{completed.stderr[-4000:]}")
    return json.loads(completed.stdout.strip().splitlines()[-1])


def export_for_bench(args: argparse.Namespace, folder: Path) -> Path:
    """Export the benchmark's torch model into ``folder`` (the same weights both sides use)."""
    import torch

    from uppnet_export.model_export import export_model
    from uppnet_runtime.manifest import sha256_file

    model = load_torch_model(args.checkpoint, args.model_seed)
    checkpoint = {"file": "untrained", "sha256": "0" * 64} if args.checkpoint is None else \
        {"file": args.checkpoint.name, "sha256": sha256_file(args.checkpoint)}
    with torch.no_grad():
        export_model(model, folder, checkpoint)
    return folder


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    pin_threads(args.threads)
    if args.worker is not None:
        worker = {"onnx": onnx_worker, "torch": torch_worker, "bev": bev_worker}[args.worker]
        print(json.dumps(worker(args)))
        return 0
    with tempfile.TemporaryDirectory(prefix="uppnet-bench-") as temporary:
        model_dir = args.model if args.model is not None else \
            export_for_bench(args, Path(temporary) / "model")
        onnx = run_worker("onnx", args, model_dir, args.checkpoint)
        reference = None if args.no_torch else \
            run_worker("torch", args, model_dir, args.checkpoint)
        bev = None if args.no_bev else run_worker("bev", args, model_dir, None)
    medians = {**onnx["medians"], **({} if reference is None else reference["medians"]),
               **({} if bev is None else bev["medians"])}
    ratios = speed_ratios(medians)
    report = {
        "benchmark": "bench_runtime", "machine": {**machine_info(), "onnxruntime": onnxruntime_version()},
        "git_commit": git_commit(),
        "settings": {"threads": args.threads, "repeats": args.repeats, "map": portable_path(args.map),
                     "scan": portable_path(args.scan), "seed": args.seed,
                     "model": "untrained (seed %d)" % args.model_seed if args.checkpoint is None
                     else portable_path(args.checkpoint)},
        "medians": medians,
        "onnx": {key: onnx[key] for key in ("load_seconds", "index_map_seconds", "icp_seconds",
                                            "runs", "profile",
                                            "results", "torch_imported", "peak_rss_mib")},
        "torch": None if reference is None else
        {key: reference[key] for key in ("runs", "results", "peak_rss_mib")},
        "bev": bev, "ratios": ratios,
    }
    output = args.output or REPO / "results" / f"bench_runtime-{socket.gethostname()}.json"
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(report, indent=2) + "\n")

    stages = [s for s in medians["onnx_cold"] if s != "total"] + ["map_index", "refine", "total"]
    print(f"{'stage':16s}" + "".join(f"{mode:>14s}" for mode in medians))
    for stage in dict.fromkeys(stages):
        print(f"{stage:16s}" + "".join(
            f"{medians[mode][stage]:14.3f}" if stage in medians[mode] else f"{'-':>14s}"
            for mode in medians))
    print(f"index_map median {statistics.median(onnx['index_map_seconds']):.3f} s, ICP median "
          f"{statistics.median(onnx['icp_seconds']):.3f} s, model load "
          f"{onnx['load_seconds']:.3f} s; peak RSS onnx {onnx['peak_rss_mib']:.0f} MiB" +
          ("" if reference is None else f", torch {reference['peak_rss_mib']:.0f} MiB") +
          f"; torch imported by the onnx worker: {onnx['torch_imported']}")
    print_profile(onnx["profile"])
    print("ratios: " + ", ".join(f"{name} {value:.2f}" if value is not None else f"{name} -"
                                 for name, value in ratios.items()))
    print(f"wrote {output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
