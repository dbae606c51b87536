"""How well the place ranking puts the best submap first, against ``PlaceConfig.overlap_reach``.

For every pair (evenly spaced, ``--limit`` per index) the map is prepared once, the query's
tiling and ground-truth overlaps are those of the benchmark's proposal recall
(``uppnet.bench.proposal``: min(r_map, r_query) within one voxel), and the submaps are ranked by
the Registrar's place ranking once per reach (``--reaches``, metres; 0 = the query's share of
each submap alone, the ranking before the map's share came in). No registration runs. Prints
and writes (default results/place_overlap_reach.json, with the machine and commit) the recall
of the best submap and of a half-overlap submap at 1 / 3 / 5 per index and reach.

Usage: python benchmarks/place_overlap_reach.py --index PAIRS.jsonl [--index ...] [--limit 100]
       [--reaches 0,1.5,2,3,4] [--model-dir models/uppnet-default] [--output PATH]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
KS = (1, 3, 5)


def main() -> int:
    from uppnet.bench.evaluate import evenly_spaced
    from uppnet.bench.proposal import ProposalParams, proposal_ranks, rank_proposal, \
        recall_at, submap_overlaps
    from uppnet.data.pairs import load_pairs
    from uppnet_runtime.io import portable_path
    from uppnet_runtime.pipeline import Registrar
    from uppnet_runtime.provenance import git_commit, machine_info
    from uppnet_runtime.places import PlaceConfig

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--index", action="append", required=True)
    parser.add_argument("--limit", type=int, default=100)
    parser.add_argument("--reaches", default="0,1.5,2,3,4")
    parser.add_argument("--model-dir", default=str(REPO / "models" / "uppnet-default"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--output", default=str(REPO / "results" / "place_overlap_reach.json"))
    args = parser.parse_args()
    reaches = [float(value) for value in args.reaches.split(",")]
    registrar = Registrar(args.model_dir, threads=args.threads)
    base = registrar.places or PlaceConfig()
    params = ProposalParams()
    document = {"machine": machine_info(), "git_commit": git_commit(),
                "model_dir": portable_path(args.model_dir), "limit": args.limit, "indexes": {}}
    for index in args.index:
        pairs = evenly_spaced(load_pairs(index), args.limit)
        ranks: dict[float, list[tuple[int, int]]] = {reach: [] for reach in reaches}
        cache, cache_key = None, None
        for pair in pairs:
            if str(pair.map) != cache_key:
                cache, cache_key = registrar.index_map(pair.load_map()), str(pair.map)
            query = pair.load_query().astype(np.float64)
            ranking = rank_proposal(registrar, cache, query)
            overlap = submap_overlaps(ranking, pair.T, params.overlap_radius * ranking.voxel)
            for reach in reaches:
                registrar.places = replace(base, overlap_reach=reach)
                distances = registrar.place_ranking(cache, ranking.query, ranking.submaps)
                if distances is None:          # no place in any submap: the learned proposal
                    distances = ranking.distances
                ranks[reach].append(proposal_ranks(distances, overlap, params.overlap_fraction))
            registrar.places = base
        rows = {}
        for reach in reaches:
            best = recall_at((r[0] for r in ranks[reach]), KS)
            half = recall_at((r[1] for r in ranks[reach]), KS)
            rows[str(reach)] = {"best": best, "half": half}
            print(f"{Path(index).parent.name} reach {reach:g} m: best@1/3/5 "
                  + " / ".join(f"{100 * best[k]:.0f}" for k in KS) + "%, half@1/3/5 "
                  + " / ".join(f"{100 * half[k]:.0f}" for k in KS) + f"% ({len(pairs)} pairs)",
                  flush=True)
        document["indexes"][portable_path(index)] = {"pairs": len(pairs), "reaches": rows}
    output = Path(args.output)
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(document, indent=1) + "\n")
    print(f"wrote {output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
