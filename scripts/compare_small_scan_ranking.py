"""How far down the submap ranking the right submap of a small scan lies, by ranking (issue 30).

For cropped queries of a pair index (``uppnet.bench.radius.cropped_pairs``: each query cut to the
radius around its sensor, turned by a random yaw and moved, the truth following), every submap of
the query's tiling is ranked at the scale the runtime picks for the scan (``ScaleLadder``) by
  * ``places``: the place ranking with the polar prefilter (``PlaceConfig`` with
    ``dense_query_radius`` 0: the ranking before the dense search, and the runtime's at
    factor 2),
  * ``dense_places``: the dense top-down search of a small scan (``PlaceConfig()``, here at
    every factor; the runtime keeps it to ``dense_max_factor``),
  * ``finer_places``: the polar ranking with every length halved (cell 1, radius 60, stride 4
    model units: at a scan's factor 2, a 0.5 m raster and a place every 2 m),
  * ``learned``: the learned proposal (attention + GeM distances over every submap),
and the rank of the submap of largest true overlap is recorded (``uppnet.bench.proposal``; 1 is
best). The search tries ``SearchPolicy``'s budget of submaps (9 by default), so a rank above it
cannot register.

Usage: python scripts/compare_small_scan_ranking.py --index PAIRS.jsonl --radii 10,15 --limit 24
       [--model models/uppnet-default] [--out results/short_range/small_scan_ranking.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from pathlib import Path

import numpy as np

from uppnet.bench.evaluate import pairs_from_index
from uppnet.bench.proposal import proposal_row, rank_proposal
from uppnet.bench.radius import cropped_pairs
from uppnet_runtime.io import portable_path
from uppnet_runtime.pipeline import Registrar
from uppnet_runtime.places import PlaceConfig
from uppnet_runtime.provenance import git_commit, machine_info
from uppnet_runtime.scales import ScaleLadder

REPO = Path(__file__).resolve().parents[1]


def all_rankings() -> dict[str, PlaceConfig | None]:
    base = PlaceConfig()
    polar = dataclasses.replace(base, dense_query_radius=0.0)
    finer = dataclasses.replace(polar, cell=base.cell / 2, radius=base.radius / 2,
                                place_stride=base.place_stride / 2,
                                align_reach=base.align_reach / 2,
                                overlap_reach=base.overlap_reach / 2)
    return {"places": polar, "dense_places": base, "finer_places": finer, "learned": None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--index", type=Path, required=True)
    parser.add_argument("--radii", default="10,15")
    parser.add_argument("--limit", type=int, default=24)
    parser.add_argument("--model", type=Path, default=REPO / "models" / "uppnet-default")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rankings", default=",".join(all_rankings()),
                        help="comma-separated, of: " + ", ".join(all_rankings()))
    parser.add_argument("--out", type=Path,
                        default=REPO / "results" / "short_range" / "small_scan_ranking.json")
    args = parser.parse_args()
    chosen_rankings = {name: all_rankings()[name] for name in args.rankings.split(",")}
    registrar = Registrar(args.model, threads=args.threads)
    budget = registrar.search.max_submaps
    pairs = [p for p in pairs_from_index(args.index, args.limit) if not p.negative]
    rows = []
    for radius in (float(r) for r in args.radii.split(",")):
        cache_key, cache = None, None
        for pair in cropped_pairs(pairs, radius):
            query = np.asarray(pair.load_query(), dtype=np.float64)
            choice = ScaleLadder().choose(query)
            if cache_key != (pair.map_key, choice.scale):
                cache_key = (pair.map_key, choice.scale)
                cache = registrar.index_map(np.asarray(pair.load_map(), np.float64) * choice.scale)
            row = {"radius": radius, "pair": pair.pair_id, "factor": choice.factor}
            for name, config in chosen_rankings.items():
                registrar.places = config
                start = time.perf_counter()
                ranking = rank_proposal(registrar, cache, query * choice.scale, scale=choice.scale)
                row[name] = {"best_rank": proposal_row(ranking, pair.T, None)["best_rank"],
                             "seconds": time.perf_counter() - start}
            rows.append(row)
            print(json.dumps(row), flush=True)
    summary = {}
    for radius in dict.fromkeys(row["radius"] for row in rows):
        chosen = [row for row in rows if row["radius"] == radius]
        summary[f"{radius:g}"] = {
            name: {"within_budget": sum(1 for r in chosen if 0 < r[name]["best_rank"] <= budget),
                   "pairs": len(chosen),
                   "median_rank": statistics.median(r[name]["best_rank"] for r in chosen),
                   "median_seconds": statistics.median(r[name]["seconds"] for r in chosen)}
            for name in chosen_rankings}
    report = {"script": "scripts/compare_small_scan_ranking.py", "machine": machine_info(),
              "git_commit": git_commit(REPO), "index": portable_path(args.index),
              "model": portable_path(args.model), "limit": args.limit, "budget": budget,
              "summary": summary, "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    for radius, by_name in summary.items():
        print(f"{radius} m: " + "; ".join(f"{name} {v['within_budget']} of {v['pairs']} within "
                                          f"{budget} (median rank {v['median_rank']:g})"
                                          for name, v in by_name.items()))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
