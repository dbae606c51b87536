"""``uppnet-bench city``: registration against city-scale maps of one simulated world.

For every world size (street blocks; ``uppnet.bench.city_world``) the survey map and its query
scans are made (or reused), the map index is built in a child process (its seconds, size on
disk and peak resident memory), and the queries run with ``--index`` in another child process
(one model load, one index open; per query the wall time, RE / TE against the ground truth, the
retrieval's rank of the true submap; the query peak resident memory is the largest of the
queries' own peaks, each from the kernel's high-water mark reset before the call, so the
benchmark's ground-truth work after each query is not in it).

The true submap of a query is the submap of the tiling the query used with the largest overlap
with the query's voxelised points under the ground truth, min(r_map, r_query) within one voxel
(``true_submap_overlaps``: the definition of the training's submap labels and of the proposal
recall of ``uppnet-bench run``; ties: the first). Retrieval recall@N = share of queries whose
true submap is among the N retrieved; "recall_half@N" counts a submap of at least half the true
one's overlap. Each row also keeps ``count_rank``, the rank of the submap holding the most of the
query's points (the definition before, which ties every submap that holds the whole scan).

Writes ``OUT/city.json`` (machine, commit, settings, one row per map) and ``OUT/city.png``.
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

RECALL_AT = (1, 3, 5, 10, 24, 50)


@dataclass(frozen=True)
class CityParams:
    """sizes: world sizes in blocks (NX = NY). queries: query scans per map. topn: the
    retrieval's N (None: the index config's). topk: submaps matched (None: the model's
    ``submap_topk``). tile_size: index tile edge (m). poolings: extra
    descriptor poolings whose recall is measured beside the index's own (no registration)."""

    sizes: tuple[int, ...] = (3, 7)
    queries: int = 12
    topn: int | None = None
    tile_size: float = 256.0
    threads: int = 1
    poolings: tuple[str, ...] = ()
    seed: int = 0
    topk: int | None = None


def _peak_rss_mib() -> float:
    """This process's peak resident memory (MiB): the kernel's VmHWM, which belongs to the
    process's own address space. ``ru_maxrss`` is the fallback only: Linux carries it across
    exec, so a child forked from a parent that had just simulated a city reported the parent's
    peak (3,378 MiB for the 4.30 km^2 queries)."""
    from uppnet.bench.evaluate import proc_status_kb

    high_water = proc_status_kb("VmHWM")
    if high_water is not None:
        return high_water / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _child(args: list[str]) -> dict:
    """Run this module as a child process; returns the JSON it prints last."""
    completed = subprocess.run([sys.executable, "-m", "uppnet.bench.city", *args],
                               capture_output=True, text=True)
    if completed.returncode != 0:
        raise RuntimeError(f"city child {args[0]} failed:\n{completed.stderr[-3000:]}")
    return json.loads(completed.stdout.strip().splitlines()[-1])


def index_child(map_file: str, index_path: str, model_dir: str, threads: int,
                tile_size: float) -> dict:
    """Build the index (child process): seconds, bytes, peak RSS (MiB), counts."""
    from dataclasses import replace

    from uppnet_runtime.map_index import IndexConfig
    from uppnet_runtime.pipeline import Registrar

    registrar = Registrar(model_dir, threads=threads)
    started = time.perf_counter()
    index = registrar.build_index(map_file, index_path, replace(IndexConfig(), tile_size=tile_size))
    return {"seconds": time.perf_counter() - started, "bytes": index.size_bytes(),
            "peak_rss_mib": _peak_rss_mib(), "num_points": index.meta["num_points"],
            "num_super_points": index.meta["num_super_points"], "tiles": index.meta["tiles"],
            "tilings": index.meta["tilings"]}


def _query_in_index(index, world_points: np.ndarray, voxel: float) -> np.ndarray:
    """(Q', 3) float64 the query's points (world coordinates, (Q, 3)) voxelised in the index's
    local frame."""
    from uppnet_runtime.subsample import voxel_subsample

    local = voxel_subsample(index.frame.to_local(world_points).astype(np.float32), voxel)
    return np.asarray(local, dtype=np.float64)


def _counts_in(submaps, local: np.ndarray) -> np.ndarray:
    from scipy.spatial import cKDTree

    tree = cKDTree(local[:, :2])
    return np.asarray(tree.query_ball_point(submaps.centers, r=submaps.half_size, p=np.inf,
                                            return_length=True), dtype=np.int64)


def true_submap_counts(index, tiling: int, world_points: np.ndarray, voxel: float) -> np.ndarray:
    """(S,) int64: per submap of ``tiling`` the query's voxelised points (world coordinates,
    (Q, 3)) inside its x-y square, in the index's local frame."""
    return _counts_in(index.tiling(tiling), _query_in_index(index, world_points, voxel))


def true_submap_overlaps(index, tiling: int, world_points: np.ndarray, voxel: float
                         ) -> tuple[np.ndarray, np.ndarray]:
    """((S,) float64 overlap, (S,) int64 count) per submap of ``tiling``: min(r_map, r_query)
    within one ``voxel`` of the query's voxelised points (world coordinates, (Q, 3)) against the
    index's level-0 points of the submap (``uppnet.bench.proposal.overlaps_of_members``), and
    ``true_submap_counts``; the overlap is 0 where the count is."""
    from uppnet.bench.proposal import overlaps_of_members

    local = _query_in_index(index, world_points, voxel)
    submaps = index.tiling(tiling)
    counts = _counts_in(submaps, local)
    overlap = np.zeros(counts.shape[0], dtype=np.float64)
    touched = np.flatnonzero(counts > 0)
    if touched.size == 0:
        return overlap, counts
    members, mask = submaps.members[touched], submaps.mask[touched]
    super_ids = np.unique(members[mask])
    point_ids = index.points_of(super_ids)
    points = np.asarray(index.array("points")[point_ids], dtype=np.float64)
    assignment = np.searchsorted(super_ids, np.asarray(index.array("assignment")[point_ids]))
    matrix = np.zeros((touched.size, super_ids.size), dtype=bool)
    rows = np.repeat(np.arange(touched.size), mask.sum(axis=1))
    matrix[rows, np.searchsorted(super_ids, members[mask])] = True
    overlap[touched] = overlaps_of_members(local, points, assignment, matrix, float(voxel))
    return overlap, counts


def query_child(city_dir: str, index_path: str, model_dir: str, threads: int, limit: int,
                topn: int | None, poolings: list[str], topk: int | None = None) -> dict:
    """Run the city's queries against the index (child process): per-query rows and peak RSS."""
    from uppnet.bench.evaluate import PeakMemory
    from uppnet_runtime.metrics import rotation_error_deg, translation_error
    from uppnet_runtime.pipeline import Registrar
    from uppnet_runtime.retrieval import RetrievalConfig, descriptor_of, rank_by_descriptor

    city = json.loads((Path(city_dir) / "city.json").read_text())
    registrar = Registrar(model_dir, threads=threads)
    started = time.perf_counter()
    index = registrar.open_index(Path(city_dir) / "map.npy", index_path)
    open_seconds = time.perf_counter() - started
    rss_after_open = _peak_rss_mib()
    rows = []
    pooled_descriptors: dict = {}
    for query in city["queries"][:limit]:
        scan = np.load(Path(city_dir) / query["file"]).astype(np.float64)
        truth = np.asarray(query["T"], dtype=np.float64)
        with PeakMemory() as memory:
            started = time.perf_counter()
            outcome = registrar.register_detailed(None, scan, map_index=index,
                                                  retrieval_topn=topn, topk=topk)
            seconds = time.perf_counter() - started
        result, retrieval = outcome.result, outcome.retrieval
        transform = np.asarray(result.transformation)
        re = rotation_error_deg(transform[:3, :3], truth[:3, :3])
        te = translation_error(transform[:3, 3], truth[:3, 3])
        world = scan @ truth[:3, :3].T + truth[:3, 3]
        overlap, counts = true_submap_overlaps(index, retrieval.tiling, world,
                                               registrar.config.geometry.voxel)
        best = int(np.argmax(overlap))
        scores = retrieval.scores
        rank = int(np.sum(scores > scores[best]))
        half_rank = int(min(np.sum(scores > scores[s]) for s in np.flatnonzero(
            overlap >= 0.5 * overlap[best])))
        count_rank = int(np.sum(scores > scores[int(np.argmax(counts))]))
        row = {"query": query["file"], "seconds": seconds, "re_deg": re, "te_m": te,
               "right": bool(re < 5.0 and te < 2.0), "registered": bool(result.registered),
               "submaps": int(scores.size), "half_size": retrieval.half_size,
               "query_half_size": retrieval.query_half_size, "true_rank": rank,
               "half_rank": half_rank, "count_rank": count_rank,
               "true_overlap": float(overlap[best]), "chosen_submap": int(result.submap_index),
               "true_submap": best, "timings": result.timings,
               "peak_rss_mib": memory.peak_mb, "memory_source": memory.source}
        if poolings:
            cloud = registrar.prepare_query(scan).cloud
            supers = cloud.computed.super_features
            row["pooling_ranks"] = {}
            for pooling in poolings:
                setting = RetrievalConfig(pooling=pooling)
                key = (pooling, retrieval.tiling)
                if key not in pooled_descriptors:
                    tiling = index.tiling(retrieval.tiling)
                    features = index.array("super_features")
                    pooled_descriptors[key] = np.stack([
                        descriptor_of(np.asarray(features[m[k]]), setting)
                        for m, k in zip(tiling.members, tiling.mask)])
                _, similarity = rank_by_descriptor(pooled_descriptors[key],
                                                   descriptor_of(supers, setting))
                row["pooling_ranks"][pooling] = int(np.sum(similarity > similarity[best]))
        rows.append(row)
    # the largest peak of one registration (the ground truth and the pooling checks after each
    # query are the benchmark's own work)
    peaks = [row["peak_rss_mib"] for row in rows if np.isfinite(row["peak_rss_mib"])]
    return {"rows": rows, "peak_rss_mib": max(peaks) if peaks else _peak_rss_mib(),
            "rss_after_open_mib": rss_after_open, "open_seconds": open_seconds}


def summarise(rows: list[dict], topn: int) -> dict:
    """RR, recall@N, time and pose error summaries of one map's query rows."""
    ranks = np.array([row["true_rank"] for row in rows])
    halves = np.array([row["half_rank"] for row in rows])
    seconds = np.array([row["seconds"] for row in rows])
    right = [row for row in rows if row["right"]]
    summary = {"queries": len(rows), "rr": float(np.mean([row["right"] for row in rows])),
               "registered": float(np.mean([row["registered"] for row in rows])),
               "recall_at": {str(n): float(np.mean(ranks < n)) for n in RECALL_AT},
               "recall_half_at": {str(n): float(np.mean(halves < n)) for n in RECALL_AT},
               "recall_at_topn": float(np.mean(ranks < topn)),
               "query_seconds_median": float(np.median(seconds)),
               "query_seconds_p90": float(np.quantile(seconds, 0.9)),
               "re_deg_mean": float(np.mean([r["re_deg"] for r in right])) if right else None,
               "te_m_mean": float(np.mean([r["te_m"] for r in right])) if right else None,
               "submaps": int(rows[0]["submaps"]) if rows else 0}
    if rows and "pooling_ranks" in rows[0]:
        summary["pooling_recall_at"] = {
            pooling: {str(n): float(np.mean([r["pooling_ranks"][pooling] < n for r in rows]))
                      for n in RECALL_AT} for pooling in rows[0]["pooling_ranks"]}
    return summary


def run_city(params: CityParams, data_root: Path, out: Path, model_dir: Path,
             progress: bool = True, fresh: bool = False) -> dict:
    """Every size of ``params``: the city, its index, its queries; returns the JSON document."""
    from uppnet.bench.city_world import CityConfig, make_city
    from uppnet_runtime.map_index import load_index
    from uppnet_runtime.provenance import git_commit, machine_info

    commit = git_commit()
    topn = params.topn
    if topn is None:
        from uppnet_runtime.retrieval import RetrievalConfig

        topn = RetrievalConfig().retrieval_topn
    settings = {**asdict(params), "topn": topn}
    done = _earlier_maps(out / "city.json", settings, fresh)
    maps = []
    for blocks in params.sizes:
        if blocks in done:
            maps.append(done[blocks])
            continue
        folder = data_root / f"city-{blocks}x{blocks}"
        started = time.perf_counter()
        city = make_city(folder, CityConfig(blocks=(blocks, blocks), queries=params.queries,
                                            seed=params.seed), progress=progress)
        city_seconds = time.perf_counter() - started
        index_path = folder / f"map-tile{params.tile_size:g}.uppidx"
        record = index_path.with_name(index_path.name + ".build.json")
        if (index_path / "index.json").is_file() and record.is_file():
            built = {**json.loads(record.read_text()), "reused": True}
            built["bytes"] = load_index(index_path).size_bytes()
        else:
            built = _child(["index", str(folder / "map.npy"), str(index_path), str(model_dir),
                            str(params.threads), str(params.tile_size)])
            record.write_text(json.dumps(built) + "\n")
        queried = _child(["query", str(folder), str(index_path), str(model_dir),
                          str(params.threads), str(params.queries),
                          str(topn), ",".join(params.poolings),
                          "none" if params.topk is None else str(params.topk)])
        maps.append({"blocks": blocks, "git_commit": commit, "area_km2": city["map_area_km2"],
                     "map_points": city["map_points"], "drive_length_m": city["drive_length_m"],
                     "survey_scans": city["survey_scans"], "city_seconds": city_seconds,
                     "city_build_seconds": city["build_seconds"], "index": built,
                     "query_peak_rss_mib": queried["peak_rss_mib"],
                     "rss_after_index_open_mib": queried["rss_after_open_mib"],
                     "index_open_seconds": queried["open_seconds"],
                     "summary": summarise(queried["rows"], topn), "rows": queried["rows"]})
        if progress:
            print(format_map_row(maps[-1]), flush=True)
    document = {"machine": machine_info(), "git_commit": commit, "settings": settings,
                "maps": maps}
    out.mkdir(parents=True, exist_ok=True)
    (out / "city.json").write_text(json.dumps(document, indent=1) + "\n")
    (out / "city.md").write_text(format_markdown(document))
    plot_city(maps, out / "city.png")
    return document


def _earlier_maps(path: Path, settings: dict, fresh: bool) -> dict:
    """Map rows of an earlier ``city.json`` with the same settings (other sizes allowed), by
    block count: a run with one more size reuses them (each row records the commit that made
    it). ``fresh``: none."""
    if fresh or not path.is_file():
        return {}
    earlier = json.loads(path.read_text())
    same = {key: value for key, value in earlier.get("settings", {}).items() if key != "sizes"}
    wanted = {key: value for key, value in json.loads(json.dumps(settings)).items()
              if key != "sizes"}
    if same != wanted:
        return {}
    return {entry["blocks"]: {**entry, "git_commit": entry.get("git_commit",
                                                              earlier.get("git_commit"))}
            for entry in earlier.get("maps", [])}


def format_markdown(document: dict) -> str:
    """The rows of ``city.json`` as a Markdown table."""
    topn = document["settings"]["topn"]
    machine = document["machine"]
    lines = [f"Machine: {machine.get('cpu_model', '')} ({machine.get('usable_cores', '')}"
             f" cores); commit `{document['git_commit']}`; threads "
             f"{document['settings']['threads']}; retrieval top {topn}.", "",
             "| blocks | map km^2 | map points | queries | RR (%) | recall@3 / 5 / 24 (%) | "
             "submaps | query median / p90 (s) | query peak RSS (MiB) | index build (s) | "
             "index size (MiB) | index build peak RSS (MiB) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for entry in document["maps"]:
        summary, index = entry["summary"], entry["index"]
        recall = " / ".join(f"{100 * summary['recall_at'][n]:.0f}" for n in ("3", "5", "24"))
        lines.append(
            f"| {entry['blocks']}x{entry['blocks']} | {entry['area_km2']:.2f} | "
            f"{entry['map_points']} | {summary['queries']} | {100 * summary['rr']:.1f} | "
            f"{recall} | "
            f"{summary['submaps']} | {summary['query_seconds_median']:.1f} / "
            f"{summary['query_seconds_p90']:.1f} | {entry['query_peak_rss_mib']:.0f} | "
            f"{index['seconds']:.0f} | {index['bytes'] / 2**20:.0f} | "
            f"{index.get('peak_rss_mib', float('nan')):.0f} |")
    return "\n".join(lines) + "\n"


def format_map_row(entry: dict) -> str:
    summary, index = entry["summary"], entry["index"]
    return (f"{entry['blocks']}x{entry['blocks']} blocks, {entry['area_km2']:.2f} km^2: "
            f"RR {100 * summary['rr']:.1f}% of {summary['queries']}, recall@"
            + ", ".join(f"{n} {100 * v:.0f}%" for n, v in summary["recall_at"].items())
            + f"; query median {summary['query_seconds_median']:.2f} s, peak RSS "
            f"{entry['query_peak_rss_mib']:.0f} MiB; index {index['seconds']:.0f} s, "
            f"{index['bytes'] / 2**20:.0f} MiB, {summary['submaps']} submaps at the queries' size")


def plot_city(maps: list[dict], path: Path) -> None:
    """RR and recall against area, time, memory and the index's cost against area (PNG)."""
    from uppnet.bench.report import agg_pyplot, save_figure

    plt = agg_pyplot()
    area = [entry["area_km2"] for entry in maps]
    figure, axes = plt.subplots(1, 4, figsize=(16, 3.6))
    axes[0].plot(area, [100 * e["summary"]["rr"] for e in maps], "o-", label="RR")
    for n in ("5", "24"):
        axes[0].plot(area, [100 * e["summary"]["recall_at"][n] for e in maps], "s--",
                     label=f"retrieval recall@{n}")
    axes[0].set_ylabel("%"), axes[0].legend(fontsize=8), axes[0].set_ylim(0, 105)
    axes[1].plot(area, [e["summary"]["query_seconds_median"] for e in maps], "o-", label="median")
    axes[1].plot(area, [e["summary"]["query_seconds_p90"] for e in maps], "s--", label="p90")
    axes[1].set_ylabel("query time with the index (s)"), axes[1].legend(fontsize=8)
    axes[1].set_ylim(bottom=0)
    axes[2].plot(area, [e["query_peak_rss_mib"] for e in maps], "o-", label="query process")
    axes[2].plot(area, [e["index"].get("peak_rss_mib", np.nan) for e in maps], "s--",
                 label="index build")
    axes[2].set_ylabel("peak RSS (MiB)"), axes[2].legend(fontsize=8), axes[2].set_ylim(bottom=0)
    axes[3].plot(area, [e["index"]["seconds"] for e in maps], "o-", label="build (s)")
    axes[3].plot(area, [e["index"]["bytes"] / 2**20 for e in maps], "s--", label="size (MiB)")
    axes[3].legend(fontsize=8), axes[3].set_ylim(bottom=0)
    for axis in axes:
        axis.set_xscale("log")
        axis.set_xticks(area, [f"{value:.2f}" for value in area])
        axis.minorticks_off()
        axis.set_xlabel("map area (km$^2$)")
        axis.grid(alpha=0.3)
    save_figure(figure, path, dpi=90)


def _main(argv: list[str]) -> int:
    kind = argv[0]
    if kind == "index":
        result = index_child(argv[1], argv[2], argv[3], int(argv[4]), float(argv[5]))
    elif kind == "query":
        topn = None if argv[6] == "none" else int(argv[6])
        poolings = [p for p in argv[7].split(",") if p] if len(argv) > 7 else []
        topk = int(argv[8]) if len(argv) > 8 and argv[8] != "none" else None
        result = query_child(argv[1], argv[2], argv[3], int(argv[4]), int(argv[5]), topn,
                             poolings, topk)
    else:
        raise SystemExit(f"unknown child {kind}")
    print(json.dumps(result, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
