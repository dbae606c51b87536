"""Register indoor pairs with a checkpoint (torch reference pipeline, as `uppnet-train evaluate`)
and score them with the indoor protocol (uppnet_runtime.metrics_indoor): RMSE of the ground-truth
correspondences under the estimate (registered when < 0.2 m) and IR at 0.1 m, beside RE / TE.
The registration and the scoring are uppnet.bench.indoor's (TorchLearnedProposalMethod,
indoor_ground_truth, score_indoor), which `uppnet-bench indoor` runs as its uppnet_torch_learned row.

    python scripts/eval_indoor_pairs.py --checkpoint runs/indoor-wip/checkpoint-00000399.pt \
        --index data/indoor-scannet/val/pairs.jsonl --limit 8 --json results/indoor/wip-val8.json
    python scripts/eval_indoor_pairs.py --outdoor-at-config configs/train_indoor.toml ...

--outdoor-at-config: instead of a checkpoint, the training config's init_weights (the shipped
outdoor weights) at its [model] (the indoor voxel): the indoor model's step 0, its counterpart
(uppnet.bench.indoor.outdoor_weights_at_config; `uppnet-bench indoor` runs it as its
uppnet_torch_learned_outdoor row).
Pairs are taken evenly spread over the index's positives (always the same ones for a limit).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from uppnet.bench.indoor import (IndoorProtocol, TorchLearnedProposalMethod, indoor_ground_truth,
                                 outdoor_weights_at_config, score_indoor)
from uppnet.checkpoint import load_model_from_checkpoint
from uppnet.data.pairs import load_pairs
from uppnet.train import spread_selection
from uppnet_runtime.io import portable_path
from uppnet_runtime.metrics import rotation_error_deg, translation_error


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", help="checkpoint or released weights (.pt)")
    source.add_argument("--outdoor-at-config", help="training TOML: its init_weights at its [model]")
    parser.add_argument("--index", required=True)
    parser.add_argument("--limit", type=int, default=0, help="this many pairs spread over the index (0: all)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0, help="RANSAC seed")
    parser.add_argument("--json", help="write the summary and every pair here")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)

    if args.checkpoint:
        model, config, _ = load_model_from_checkpoint(args.checkpoint)
        label = args.checkpoint
    else:
        model, config, weights = outdoor_weights_at_config(args.outdoor_at_config)
        label = f"{portable_path(weights)} at voxel {config.geometry.voxel}"

    method = TorchLearnedProposalMethod(model, config, {"model": label})
    protocol = IndoorProtocol()
    records = load_pairs(args.index, include_negatives=False)
    if args.limit:
        records = spread_selection(records, args.limit)
    rows = []
    for record in records:
        map_points, query_points = record.load_map(), record.load_query()
        T_gt = np.asarray(record.T, dtype=np.float64)
        started = time.perf_counter()
        result = method.register(map_points, query_points, seed=args.seed)
        seconds = time.perf_counter() - started
        gt_points = indoor_ground_truth(map_points, query_points, T_gt, protocol)
        metrics = score_indoor(result, T_gt, gt_points, params=protocol)
        correspondences = 0 if result.correspondences is None else int(result.correspondences[0].shape[0])
        row = dict(sequence=record.sequence, query_frame=record.query_frame, overlap=record.overlap,
                   registered=bool(metrics.registered), pipeline_registered=bool(result.accepted),
                   rmse=float(metrics.rmse), inlier_ratio=float(metrics.inlier_ratio or 0.0),
                   correspondences=correspondences,
                   rotation_error_deg=float(rotation_error_deg(result.transformation, T_gt)),
                   translation_error=float(translation_error(result.transformation, T_gt)),
                   num_submaps=int(result.extra["num_submaps"]), seconds=seconds,
                   reason=str(result.extra["reason"]))
        rows.append(row)
        print(f"{record.sequence} {record.query_frame:6d}  RMSE {row['rmse']:8.3f} m  IR {row['inlier_ratio']:.3f}  "
              f"RE {row['rotation_error_deg']:7.2f} deg  TE {row['translation_error']:6.3f} m  "
              f"{'ok' if row['registered'] else '--'}  pipeline {'accepted' if row['pipeline_registered'] else 'refused'}  "
              f"{row['num_submaps']} submaps  {seconds:.1f} s", flush=True)

    summary = dict(model=label, index=str(args.index), pairs=len(rows),
                   RR=float(np.mean([r["registered"] for r in rows])),
                   IR=float(np.mean([r["inlier_ratio"] for r in rows])),
                   FMR=float(np.mean([r["inlier_ratio"] > 0.05 for r in rows])),
                   accepted=float(np.mean([r["pipeline_registered"] for r in rows])),
                   accepted_and_right=float(np.mean([r["pipeline_registered"] and r["registered"] for r in rows])),
                   median_rotation_error_deg=float(np.median([r["rotation_error_deg"] for r in rows])),
                   median_seconds=float(np.median([r["seconds"] for r in rows])),
                   protocol=f"RMSE < {protocol.rmse_threshold} m (ground-truth correspondences within "
                            f"{protocol.gt_radius} m), IR at {protocol.inlier_threshold} m, torch reference "
                            "pipeline, no ICP")
    print(f"{label}: {len(rows)} pairs  RR {100 * summary['RR']:.1f}%  IR {100 * summary['IR']:.1f}%  "
          f"FMR {100 * summary['FMR']:.1f}%  accepted {100 * summary['accepted']:.1f}%  "
          f"median RE {summary['median_rotation_error_deg']:.1f} deg")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(dict(summary=summary, pairs=rows), indent=1,
                                              default=lambda v: None if isinstance(v, float) and not math.isfinite(v) else v) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
