"""Scale-out benchmark: scans per second of the batch on Ray against a simulated city's index.

On this machine, against one city index (``uppnet.bench.city_world``: a survey map of
``--blocks`` x ``--blocks`` street blocks and its query scans; built or reused under ``--data``,
the index built once by ``Registrar.build_index``):

  single     the single-process batch, 1 thread (``batch.MapSides`` + ``batch.register_scan``
             per scan, as ``uppnet-infer`` runs it): seconds per scan
  ray_1x1    ``uppnet-infer --ray`` with 1 worker of 1 thread (``ray_batch.DistributedBatch``)
  ray_2x1    the same with 2 workers of 1 thread
  plain_2    the machine's own ceiling, no Ray: two single-process batches of 1 thread at once
             (separate processes, each over every scan); their scans per second together
             against one alone is what two workers could reach on these cores at best

Scans per second of a Ray run are its steady rate: the answers after each worker's first (which
includes its start and model load) over the time they took. Ray's overhead per scan is measured
two ways: across runs (ray_1x1's seconds per scan minus single's) and within ray_1x1 (the
driver's seconds per answer minus the worker's own registration time, which leaves the call,
the result's transport, the scan's sha256 and the journal); a no-op actor call's round trip and
the driver's ceiling (answers per second it can take: no-op calls through ``WorkerPool`` plus a
journal line written and synced per answer) bound it. From the measured per-scan cost, the 2
workers' parallel efficiency and the driver's ceiling, the scans per second of N machines of
``--cores`` workers each are projected on paper (also with a core per worker: the 2 workers'
measured efficiency is that of this machine, shared with other jobs; ``cores_received``, the
workers' CPU seconds per wall second, says how much of the 2 cores they got).

With ``--index-blocks N`` (default 3) it also builds that city's index twice, in one process of
1 thread and with its tiles on 2 Ray workers of 1 thread (``ray_index.ray_tiles``): the
seconds of the whole build and of its tile stage, and whether every array is equal.

Writes ``--out``/scale_out.json (machine, commit, load averages before and after, settings, every
run's per-scan times) and prints a summary. Other jobs on the machine change the numbers: the
load averages are recorded for that reason.

Usage: python benchmarks/bench_scale_out.py [--blocks 3] [--queries 16] [--data data/scale-out]
       [--out results/scale_out] [--model DIR] [--cores 2] [--index-blocks 3]
"""

from __future__ import annotations

import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_name] = "1"        # one thread everywhere, as each worker has

import argparse  # noqa: E402
import io  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from contextlib import contextmanager, redirect_stdout  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from uppnet_runtime.io import portable_path  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
PROJECTED_MACHINES = (1, 2, 4, 8, 16, 32, 64)
SCANS_PER_DAY = 100_000        # the fleet


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--blocks", type=int, default=3, help="city size in street blocks")
    parser.add_argument("--queries", type=int, default=16, help="query scans per run")
    parser.add_argument("--data", type=Path, default=REPO / "data" / "scale-out")
    parser.add_argument("--out", type=Path, default=REPO / "results" / "scale_out")
    parser.add_argument("--model", type=Path, default=REPO / "models" / "uppnet-default")
    parser.add_argument("--cores", type=int, default=2,
                        help="workers of 1 thread per machine in the projection")
    parser.add_argument("--index-blocks", type=int, default=3,
                        help="also build this city's index (--index-tile-size tiles) in one "
                             "process of 1 thread and on Ray with 2 workers of 1 thread (0: no)")
    parser.add_argument("--index-tile-size", type=float, default=128.0)
    return parser.parse_args(argv)


def _timed(runner, clock: dict):
    """A tile runner that records the seconds from its start to its last tile in ``clock``."""
    def run(levels, tiles):
        started = time.perf_counter()
        yield from runner(levels, tiles)
        clock["tile_seconds"] = time.perf_counter() - started
    return run


def index_builds(ray, data: Path, blocks: int, tile_size: float, model: Path,
                 scratch: Path) -> dict:
    """The index of a city built in one process of 1 thread and with its tiles on 2 Ray workers
    of 1 thread: total and tile-stage seconds, and whether every array is equal."""
    from dataclasses import replace

    from uppnet.bench.city_world import CityConfig, make_city
    from uppnet_runtime.ray_index import ray_tiles
    from uppnet_runtime.index_build import build_index, local_tiles
    from uppnet_runtime.io import read_point_cloud
    from uppnet_runtime.map_index import IndexConfig
    from uppnet_runtime.pipeline import Registrar

    folder = data / f"city-{blocks}x{blocks}"
    make_city(folder, CityConfig(blocks=(blocks, blocks), queries=16), progress=False)
    points = read_point_cloud(folder / "map.npy", dtype=np.float64)
    config = replace(IndexConfig(), tile_size=tile_size)
    registrar = Registrar(model, threads=1)
    builds = {}
    for name in ("single_1t", "ray_2x1"):
        clock: dict = {}
        runner = local_tiles(registrar) if name == "single_1t" else \
            ray_tiles(ray, registrar, model, 2, 1, {})
        started = time.perf_counter()
        index = build_index(registrar, points, scratch / f"{name}.uppidx", config,
                            tile_runner=_timed(runner, clock))
        builds[name] = {"seconds": time.perf_counter() - started,
                        "tile_seconds": clock["tile_seconds"], "tiles": index.meta["tiles"]}
    arrays = sorted(p.name for p in (scratch / "single_1t.uppidx").glob("*.npy"))
    equal = all(np.array_equal(np.load(scratch / "single_1t.uppidx" / name),
                               np.load(scratch / "ray_2x1.uppidx" / name)) for name in arrays)
    return {"blocks": blocks, "tile_size": tile_size, "builds": builds, "arrays": len(arrays),
            "arrays_equal": equal,
            "tile_speedup": builds["single_1t"]["tile_seconds"] / builds["ray_2x1"]["tile_seconds"],
            "total_speedup": builds["single_1t"]["seconds"] / builds["ray_2x1"]["seconds"]}


def city_index(data: Path, blocks: int, queries: int, model: Path) -> tuple[Path, Path, list]:
    """(map file, index folder, query scan files) of the city, built when missing."""
    from uppnet.bench.city_world import CityConfig, make_city
    from uppnet_runtime.map_index import is_index_folder
    from uppnet_runtime.pipeline import Registrar

    folder = data / f"city-{blocks}x{blocks}"
    city = make_city(folder, CityConfig(blocks=(blocks, blocks), queries=queries),
                     progress=False)
    index = folder / "map.uppidx"
    if not is_index_folder(index):
        Registrar(model, threads=2).build_index(folder / "map.npy", index)
    scans = [folder / query["file"] for query in city["queries"][:queries]]
    return folder / "map.npy", index, scans, city


def infer_args(map_file: Path, index: Path, scans: list, out: Path, model: Path, *extra: str):
    from uppnet_runtime import cli

    args = cli.build_parser().parse_args(
        [str(map_file), *map(str, scans), "--index", str(index), "--model", str(model),
         "--threads", "1", "--poses", str(out / "poses.txt"), "--json", str(out / "lines.jsonl"),
         *extra])
    args.scan = args.scans[0]
    return args


def cpu_ticks() -> tuple[int, int]:
    """(steal, total) ticks of every CPU since boot (/proc/stat; (0, 0) where there is none):
    the share a run's span lost to the hypervisor's other guests is its steal over its total."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    except OSError:
        return 0, 0
    ticks = [int(value) for value in fields[:8]]
    return (ticks[7] if len(ticks) > 7 else 0), sum(ticks)


class StealMeter:
    """The share of CPU time stolen by the hypervisor over each named span (``span(name)``)."""

    def __init__(self):
        self.shares: dict[str, float] = {}

    @contextmanager
    def span(self, name: str):
        steal, total = cpu_ticks()
        try:
            yield
        finally:
            steal_after, total_after = cpu_ticks()
            elapsed = total_after - total
            self.shares[name] = (steal_after - steal) / elapsed if elapsed > 0 else 0.0


def single_process(args) -> dict:
    """The single-process batch, scan by scan: seconds per scan (reading included)."""
    from uppnet_runtime import cli
    from uppnet_runtime.batch import MapSides, caller_transform, pose_line, register_scan
    from uppnet_runtime.io import read_point_cloud
    from uppnet_runtime.pipeline import Registrar

    registrar = Registrar(args.model, cli.runtime_config(args), threads=1)
    map_sides = MapSides(registrar, args, scans=len(args.scans))
    seconds, lines = [], []
    for scan_path in args.scans:
        started = time.perf_counter()
        scan = read_point_cloud(scan_path, dtype=np.float64)
        outcome = register_scan(registrar, map_sides, scan, args)
        seconds.append(time.perf_counter() - started)
        result = outcome.result
        lines.append(pose_line(caller_transform(outcome) if result.registered else None))
    return {"seconds": seconds, "poses": lines,
            "registered": sum(line.split()[0] != "nan" for line in lines)}


def plain_processes(args, processes: int = 2) -> dict:
    """``processes`` single-process batches at once, in separate processes without Ray: each
    one's seconds per scan while the others run."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=processes, mp_context=context) as pool:
        runs = list(pool.map(single_process, [args] * processes))
    per_scan = [statistics.mean(run["seconds"][1:]) for run in runs]
    return {"processes": processes, "seconds_per_scan": per_scan,
            "scans_per_second": sum(1.0 / seconds for seconds in per_scan),
            "poses": [run["poses"] for run in runs]}


def ray_run(args) -> dict:
    """One ``DistributedBatch``: the time of each answer and the workers' own seconds."""
    from uppnet_runtime.batch import pose_line
    from uppnet_runtime.ray_batch import DistributedBatch

    arrivals, worker_seconds, cpu_seconds, sha_seconds = [], [], [], []

    def arrived(batch, index, summary):
        arrivals.append(time.perf_counter())
        worker_seconds.append(summary["worker"]["seconds"])
        cpu_seconds.append(summary["worker"]["cpu_seconds"])
        sha_seconds.append(summary["worker"]["sha256_seconds"] or 0.0)

    batch = DistributedBatch(args, on_answer=arrived)
    started = time.perf_counter()
    with redirect_stdout(io.StringIO()):
        status = batch.run()
    wall = time.perf_counter() - started
    lines = [json.loads(line) for line in Path(args.json).read_text().splitlines()]
    poses = [pose_line(np.asarray(line["transformation"]) if line["registered"] else None)
             for line in lines]
    workers = args.workers
    steady = arrivals[workers - 1:]
    span = steady[-1] - steady[0]
    rate = (len(steady) - 1) / span if len(steady) > 1 else float("nan")
    # the CPU the workers got over the steady span: their CPU seconds per wall second
    cores = sum(cpu_seconds[workers:]) / span if len(steady) > 1 else float("nan")
    return {"workers": workers, "threads": args.worker_threads, "exit": status,
            "wall_seconds": wall, "answers_after_start_s": [t - started for t in arrivals],
            "worker_seconds": worker_seconds, "worker_cpu_seconds": cpu_seconds,
            "sha256_seconds": sha_seconds, "steady_scans_per_second": rate,
            "cores_received": cores, "poses": poses, "workers_lost": batch.pool.lost}


class Echo:
    """A no-op actor for the dispatch's own cost."""

    def open(self) -> dict:
        return {"pid": os.getpid()}

    def echo(self, index: int, payload: str) -> dict:
        return {"index": index, "payload": payload}


def dispatch_costs(ray, folder: Path, calls: int = 300) -> dict:
    """The round trip of one no-op actor call (sequential), the answers per second the
    driver takes from 2 no-op actors through WorkerPool, and one journal line's write + fsync."""
    from uppnet_runtime.ray_pool import WorkerPool

    payload = "x" * 5000        # about one JSON summary
    remote = ray.remote(Echo).options(num_cpus=1)
    actor = remote.remote()
    ray.get(actor.open.remote())
    trips = []
    for index in range(calls):
        started = time.perf_counter()
        ray.get(actor.echo.remote(index, payload))
        trips.append(time.perf_counter() - started)
    ray.kill(actor)
    pool = WorkerPool(ray, lambda: remote.remote(), 2)
    pool.start()
    started = time.perf_counter()
    count = sum(1 for _ in pool.run([(i, (i, payload)) for i in range(calls)], "echo"))
    pool_rate = count / (time.perf_counter() - started)
    pool.close()
    journal = folder / "journal-probe.jsonl"
    syncs = []
    with open(journal, "a", encoding="utf-8") as out:
        for index in range(100):
            started = time.perf_counter()
            out.write(json.dumps({"index": index, "payload": payload}) + "\n")
            out.flush()
            os.fsync(out.fileno())
            syncs.append(time.perf_counter() - started)
    journal.unlink()
    fsync = statistics.median(syncs)
    return {"round_trip_s_median": statistics.median(trips),
            "pool_answers_per_second": pool_rate, "journal_line_s_median": fsync,
            "driver_ceiling_scans_per_second": 1.0 / (1.0 / pool_rate + fsync)}


def projection(per_scan: float, efficiency: float, cores: int, ceiling: float) -> list[dict]:
    """Scans per second of N machines of ``cores`` 1-thread workers: N * cores * efficiency /
    per_scan, at most the driver's ceiling; and scans per day."""
    rows = []
    for machines in PROJECTED_MACHINES:
        ideal = machines * cores * efficiency / per_scan
        rate = min(ideal, ceiling)
        rows.append({"machines": machines, "workers": machines * cores,
                     "scans_per_second": rate, "scans_per_day": rate * 86400,
                     "driver_bound": ideal > ceiling})
    return rows


def summarise(single: dict, plain: dict, runs: dict, steal_shares: dict, queries: int) -> dict:
    """The summary of the runs: rates, speedups, Ray's overhead, the CPU received."""
    steady_single = single["seconds"][1:]          # the first scan warms the index's pages
    single_per_scan = statistics.mean(steady_single)
    one, two = runs["ray_1x1"], runs["ray_2x1"]
    ray_per_scan = 1.0 / one["steady_scans_per_second"]
    worker_own = statistics.mean(one["worker_seconds"][1:])
    sha = statistics.mean(one["sha256_seconds"][1:])
    # what Ray mode adds per scan within the 1-worker run: the driver's time per answer minus
    # the worker's registration (its call time less the sha256, which Ray mode adds)
    within = ray_per_scan - (worker_own - sha)
    across = ray_per_scan - single_per_scan
    speedup = two["steady_scans_per_second"] / one["steady_scans_per_second"]
    same = one["poses"] == single["poses"] == two["poses"]
    plain_speedup = plain["scans_per_second"] * single_per_scan
    return {
        "single_seconds_per_scan": single_per_scan,
        "single_scans_per_second": 1.0 / single_per_scan,
        "ray_1x1_scans_per_second": one["steady_scans_per_second"],
        "ray_2x1_scans_per_second": two["steady_scans_per_second"],
        "speedup_2_workers": speedup, "target_speedup": 1.8,
        # the machine's ceiling: two plain processes at once against one alone, and the share
        # of it the 2 Ray workers reached
        "plain_2_processes_scans_per_second": plain["scans_per_second"],
        "plain_2_processes_speedup": plain_speedup,
        "speedup_share_of_plain_ceiling": speedup / plain_speedup,
        "ray_overhead_within_run_s": within,
        "ray_overhead_within_run_pct": 100.0 * within / single_per_scan,
        "ray_overhead_across_runs_s": across,
        "ray_overhead_across_runs_pct": 100.0 * across / single_per_scan,
        "sha256_seconds_per_scan": sha, "target_overhead_pct": 5.0,
        "ray_1x1_cores_received": one["cores_received"],
        "ray_2x1_cores_received": two["cores_received"],
        # the speedup the CPU the workers got explains: 1.0 when the 2 workers did as much per
        # core they received as the 1 worker did
        "speedup_per_core_received": speedup * one["cores_received"] / two["cores_received"],
        "worker_cpu_seconds_per_scan_1x1": statistics.mean(one["worker_cpu_seconds"][1:]),
        "worker_cpu_seconds_per_scan_2x1": statistics.mean(two["worker_cpu_seconds"][2:]),
        # the share of the CPU the hypervisor gave other guests during each run (noise)
        "steal_share": steal_shares,
        "same_poses_as_single_process": same and all(
            poses == single["poses"] for poses in plain["poses"]),
        "registered": single["registered"], "queries": queries,
    }


def main(argv: list[str] | None = None) -> int:
    import ray

    from uppnet_runtime.provenance import git_commit, machine_info

    options = parse_args(argv)
    load_before = os.getloadavg()
    map_file, index, scans, city = city_index(options.data, options.blocks, options.queries,
                                              options.model)
    print(f"city {options.blocks}x{options.blocks} blocks ({city['map_area_km2']:.2f} km^2), "
          f"{len(scans)} queries, index {index}", flush=True)
    with tempfile.TemporaryDirectory(dir=options.data) as scratch:
        scratch = Path(scratch)
        folders = {name: scratch / name for name in ("single", "ray1", "ray2")}
        for folder in folders.values():
            folder.mkdir()
        steal = StealMeter()
        with steal.span("single"):
            single = single_process(infer_args(map_file, index, scans, folders["single"],
                                               options.model))
        print(f"single process: {statistics.median(single['seconds']):.2f} s per scan (median)",
              flush=True)
        with steal.span("plain_2"):
            plain = plain_processes(infer_args(map_file, index, scans, folders["single"],
                                               options.model))
        print(f"2 plain processes at once: {plain['scans_per_second']:.3f} scans/s together",
              flush=True)
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
                 logging_level=logging.WARNING)
        try:
            runs = {}
            for name, workers in (("ray_1x1", 1), ("ray_2x1", 2)):
                folder = folders["ray1" if workers == 1 else "ray2"]
                with steal.span(name):
                    runs[name] = ray_run(infer_args(map_file, index, scans, folder,
                                                    options.model, "--ray", "--workers",
                                                    str(workers), "--worker-threads", "1"))
                print(f"{name}: {runs[name]['steady_scans_per_second']:.3f} scans/s "
                      f"(wall {runs[name]['wall_seconds']:.1f} s, the workers got "
                      f"{runs[name]['cores_received']:.2f} cores)", flush=True)
            dispatch = dispatch_costs(ray, scratch)
            indexes = None
            if options.index_blocks:
                indexes = index_builds(ray, options.data, options.index_blocks,
                                       options.index_tile_size, options.model, scratch)
                print(f"index of {options.index_blocks}x{options.index_blocks} blocks: tiles "
                      f"{indexes['tile_speedup']:.2f}x, whole build "
                      f"{indexes['total_speedup']:.2f}x faster on 2 Ray workers; arrays equal: "
                      f"{indexes['arrays_equal']}", flush=True)
        finally:
            ray.shutdown()
    load_after = os.getloadavg()

    summary = summarise(single, plain, runs, steal.shares, len(scans))
    ray_per_scan = 1.0 / summary["ray_1x1_scans_per_second"]
    efficiency = summary["speedup_2_workers"] / 2.0
    document = {
        "benchmark": "bench_scale_out", "machine": machine_info(), "git_commit": git_commit(),
        "ray": ray.__version__, "load_average_before": list(load_before),
        "load_average_after": list(load_after),
        "settings": {"blocks": options.blocks, "queries": len(scans),
                     "area_km2": city["map_area_km2"], "map_points": city["map_points"],
                     "index": portable_path(index), "threads_per_worker": 1, "projection_cores": options.cores},
        "summary": summary, "dispatch": dispatch, "index_build": indexes,
        # on paper: N machines of --cores 1-thread workers, each scan costing what it cost one
        # worker here; at the 2 workers' efficiency measured here, and with a core per worker
        "projection_measured_efficiency": projection(
            ray_per_scan, efficiency, options.cores, dispatch["driver_ceiling_scans_per_second"]),
        "projection_core_per_worker": projection(
            ray_per_scan, 1.0, options.cores, dispatch["driver_ceiling_scans_per_second"]),
        "machines_for_scans_per_day": {
            "scans_per_day": SCANS_PER_DAY,
            "measured_efficiency": int(np.ceil(SCANS_PER_DAY / 86400 * ray_per_scan
                                               / (options.cores * efficiency))),
            "core_per_worker": int(np.ceil(SCANS_PER_DAY / 86400 * ray_per_scan
                                           / options.cores))},
        "single": {k: v for k, v in single.items() if k != "poses"},
        "plain_2": {k: v for k, v in plain.items() if k != "poses"},
        "runs": {name: {k: v for k, v in run.items() if k != "poses"}
                 for name, run in runs.items()},
    }
    options.out.mkdir(parents=True, exist_ok=True)
    path = options.out / "scale_out.json"
    path.write_text(json.dumps(document, indent=1) + "\n")
    print(json.dumps(summary, indent=1))
    print(f"load average before {load_before[0]:.2f}, after {load_after[0]:.2f} "
          f"({os.cpu_count()} cores); wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
