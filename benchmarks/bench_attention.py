"""Attention benchmark: how the per-submap attention graph's time depends on how it is called.

The runtime attends the query with every submap, one onnxruntime call per submap on its real
members (``uppnet_runtime.submap_proposal.attention_per_submap``). This script times, on one
pair's tiling (the query's first self-attention done once beforehand, as the runtime does):

  per_submap_2t        one call per submap, a session with 2 intra-op threads (the runtime)
  per_submap_1t        the same on 1 thread (how far the graph scales with threads)
  batched_K            submaps sorted by size, K per call, padded to the largest (K = 2, 4, all)
  concurrent_2x1t      two calls at a time from two Python threads, 1 intra-op thread each

Each mode runs ``--repeats`` times (median and minimum in the JSON, with the machine and commit).
The speed issue asked whether batching the submaps is faster; this is the measurement.

Usage: python benchmarks/bench_attention.py [--model DIR] [--map FILE --scan FILE] [--repeats 3]
       [--output PATH]        (default results/bench_attention-<host>.json)
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import onnxruntime

from uppnet_runtime.io import portable_path, read_point_cloud
from uppnet_runtime.onnx_blocks import session_options
from uppnet_runtime.pipeline import Registrar
from uppnet_runtime.prepared_cloud import gather_padded
from uppnet_runtime.provenance import git_commit, machine_info
from uppnet_runtime.submap_proposal import tile_for_query

REPO = Path(__file__).resolve().parents[1]
BATCH_SIZES = (2, 4, 0)           # 0 = every submap in one call


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=REPO / "models" / "uppnet-default")
    parser.add_argument("--map", type=Path, default=REPO / "examples" / "map.ply")
    parser.add_argument("--scan", type=Path, default=REPO / "examples" / "scan.bin")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--output", type=Path, default=None)
    return parser.parse_args(argv)


def attention_inputs(registrar: Registrar, map_points: np.ndarray, scan: np.ndarray):
    """The attended query (Q', C), the map's super point features (M, C) and the tiling."""
    config = registrar.config
    cache = registrar.index_map(np.asarray(map_points, np.float64), with_normals=False)
    query_cloud = registrar.prepare_query(scan).cloud
    submaps = tile_for_query(cache.cloud, query_cloud, config.matching)
    attended = registrar.blocks.query_attention(query_cloud.computed.super_features)
    return attended, cache.cloud.computed.super_features, submaps


def feeds(attended, features, submaps, groups: list[np.ndarray]) -> list[dict]:
    """One feed per group of submap indices, padded to the group's largest submap."""
    out = []
    for group in groups:
        width = int(submaps.counts[group].max())
        out.append({"attended_query": attended,
                    "submap_features": gather_padded(features, submaps.members[group, :width]),
                    "submap_mask": submaps.mask[group, :width]})
    return out


def timed(run, repeats: int) -> dict:
    run()                                           # warm-up
    seconds = []
    for _ in range(repeats):
        started = time.perf_counter()
        run()
        seconds.append(time.perf_counter() - started)
    return {"seconds": seconds, "median_s": statistics.median(seconds), "min_s": min(seconds)}


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    registrar = Registrar(args.model, threads=2)
    attended, features, submaps = attention_inputs(registrar, read_point_cloud(args.map),
                                                   read_point_cloud(args.scan))
    graph = str(registrar.manifest.model_dir / "attention.onnx")
    sessions = {threads: onnxruntime.InferenceSession(graph, session_options(threads),
                                                      providers=["CPUExecutionProvider"])
                for threads in (1, 2)}
    singles = feeds(attended, features, submaps,
                    [np.array([s]) for s in range(submaps.num_submaps)])
    by_size = np.argsort(submaps.counts, kind="stable")
    modes = {
        "per_submap_2t": lambda: [sessions[2].run(None, f) for f in singles],
        "per_submap_1t": lambda: [sessions[1].run(None, f) for f in singles],
    }
    for size in BATCH_SIZES:
        step = size or submaps.num_submaps
        batched = feeds(attended, features, submaps,
                        [by_size[i:i + step] for i in range(0, submaps.num_submaps, step)])
        modes[f"batched_{size or 'all'}"] = (lambda batch: lambda: [sessions[2].run(None, f)
                                                                    for f in batch])(batched)
    with ThreadPoolExecutor(2) as pool:
        modes["concurrent_2x1t"] = lambda: list(pool.map(
            lambda f: sessions[1].run(None, f), singles))
        results = {name: timed(run, args.repeats) for name, run in modes.items()}
    report = {"benchmark": "bench_attention", "machine": machine_info(),
              "git_commit": git_commit(), "onnxruntime": onnxruntime.__version__,
              "settings": {"model": portable_path(args.model), "map": portable_path(args.map),
                           "scan": portable_path(args.scan), "repeats": args.repeats,
                           "submaps": submaps.num_submaps,
                           "members": submaps.counts.tolist(),
                           "query_super_points": int(attended.shape[0])},
              "modes": results}
    output = args.output or REPO / "results" / f"bench_attention-{socket.gethostname()}.json"
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(report, indent=2) + "\n")
    print(f"{submaps.num_submaps} submaps ({int(submaps.counts.sum())} members), "
          f"{attended.shape[0]} query super points")
    for name, result in results.items():
        print(f"{name:18s} median {result['median_s']:.3f} s  min {result['min_s']:.3f} s")
    print(f"wrote {output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
