"""What RANSAC's guided search (``RansacCriteria.guided_candidates``) changes, pair by pair.

Each query of an index is cropped to ``--radius`` around its sensor and moved by a random yaw and
offset, as ``uppnet-bench radius`` does (``uppnet.bench.radius.cropped_pairs``, seed 0), scaled as
the runtime scales it (``ScaleLadder``), and registered twice against the cached map with the
shipped model: with the guided search off (0, the default) and with ``--guided`` candidates.
Per arm: right poses (RE < 5 deg and TE < 2 m, accepted or not), accepted and right, wrong poses
accepted, negatives accepted, the median seconds of a query, and the RANSAC calls whose
independent draws missed their bound (those the guided search runs for). Prints a line per pair
and the summary; writes JSON.

    python scripts/guided_ransac.py --index data/handheld/local/test/pairs-half.jsonl \
        --index data/handheld/local/test-negatives/pairs-half.jsonl --radius 30 \
        --out results/short_range/guided-ransac-handheld-local.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from pathlib import Path

import numpy as np

import uppnet_runtime.pose as pose
from uppnet.bench.evaluate import pairs_from_index
from uppnet.bench.radius import cropped_pairs
from uppnet_runtime.metrics import is_registered
from uppnet_runtime.pipeline import Registrar
from uppnet_runtime.provenance import write_measurement
from uppnet_runtime.scales import ScaleLadder
from uppnet_runtime.se3 import scale_transform

REPO = Path(__file__).resolve().parents[1]


class GuidedSwitch:
    """Sets ``guided_candidates`` of every RANSAC the pipeline runs and counts the calls whose
    independent draws ended short of their bound."""

    def __init__(self):
        self.guided, self.calls, self.missed = 0, 0, 0
        self._criteria, self._ransac = pose.ransac_criteria, pose.ransac_rigid
        pose.ransac_criteria, pose.ransac_rigid = self.criteria, self.ransac

    def criteria(self, config, seed=0):
        return dataclasses.replace(self._criteria(config, seed), guided_candidates=self.guided)

    def ransac(self, src, dst, criteria, *args, **kwargs):
        result = self._ransac(src, dst, criteria, *args, **kwargs)
        self.calls += 1
        self.missed += result.iterations >= criteria.max_iterations
        return result


def register(registrar: Registrar, cache, pair, choice) -> tuple[np.ndarray, bool, float]:
    """(the query -> map pose in the pair's units, accepted, seconds) of one cropped pair."""
    query = np.asarray(pair.load_query(), np.float64) * choice.scale
    origin = None if pair.sensor_origin is None else np.asarray(pair.sensor_origin) * choice.scale
    start = time.perf_counter()
    outcome = registrar.register_detailed(None, query, map_cache=cache, seed=0,
                                          sensor_origin=origin, scale_factor=choice.factor)
    seconds = time.perf_counter() - start
    return (scale_transform(outcome.result.transformation, 1.0 / choice.scale),
            bool(outcome.result.registered), seconds)


def summary(rows: list[dict], arm: str) -> dict:
    positives = [row[arm] for row in rows if not row["negative"]]
    negatives = [row[arm] for row in rows if row["negative"]]
    return {"positives": len(positives), "negatives": len(negatives),
            "right": sum(r["right"] for r in positives),
            "accepted_right": sum(r["right"] and r["accepted"] for r in positives),
            "wrong_accepted": sum(not r["right"] and r["accepted"] for r in positives),
            "negatives_accepted": sum(r["accepted"] for r in negatives),
            "median_seconds": statistics.median(r["seconds"] for r in positives + negatives),
            "calls": sum(r["calls"] for r in positives + negatives),
            "calls_short_of_bound": sum(r["missed"] for r in positives + negatives)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--index", type=Path, action="append", required=True)
    parser.add_argument("--radius", type=float, default=30.0)
    parser.add_argument("--limit", type=int, default=None)
    parser.add_argument("--guided", type=int, default=64)
    parser.add_argument("--arms", default="off,guided",
                        help="which arms to run: off (guided_candidates 0), guided (--guided)")
    parser.add_argument("--model", type=Path, default=REPO / "models" / "uppnet-default")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    switch = GuidedSwitch()
    registrar = Registrar(args.model, threads=args.threads)
    arms = {arm: {"off": 0, "guided": args.guided}[arm] for arm in args.arms.split(",")}
    rows, cache_key, cache = [], None, None
    for index in args.index:
        for pair in cropped_pairs(pairs_from_index(index, args.limit), args.radius):
            choice = ScaleLadder().choose(np.asarray(pair.load_query(), np.float64))
            if cache_key != (pair.map_key, choice.scale):
                cache_key = (pair.map_key, choice.scale)
                cache = registrar.index_map(np.asarray(pair.load_map(), np.float64) * choice.scale)
            row = {"pair": pair.pair_id, "index": str(index), "negative": bool(pair.negative)}
            for arm, guided in arms.items():
                switch.guided, switch.calls, switch.missed = guided, 0, 0
                transform, accepted, seconds = register(registrar, cache, pair, choice)
                right = pair.T is not None and is_registered(transform, np.asarray(pair.T))
                row[arm] = {"right": bool(right), "accepted": accepted,
                            "seconds": round(seconds, 3), "calls": switch.calls,
                            "missed": switch.missed}
            rows.append(row)
            print(json.dumps(row), flush=True)
    report = {"script": "scripts/guided_ransac.py", "indexes": [str(i) for i in args.index],
              "radius": args.radius, "guided_candidates": args.guided,
              "summary": {arm: summary(rows, arm) for arm in arms}, "rows": rows}
    write_measurement(args.out, report)
    print(json.dumps(report["summary"], indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
