"""Cost of training, read from a run's metrics log (``metrics.csv`` written by ``uppnet-train``).

Prints and saves (JSON, default results/training_cost.json) the median / p90 seconds per step
(optimiser step alone and with data preparation), the peak resident memory, the steps and the wall
time of the run, with the machine and the commit. Steps that ran while validation or other jobs
shared the machine are included as they were logged; the median is the robust number.

Usage: python benchmarks/training_cost.py runs/default [--output results/training_cost.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from uppnet.train import read_metrics
from uppnet_runtime.io import portable_path
from uppnet_runtime.provenance import git_commit, machine_info

REPO = Path(__file__).resolve().parents[1]


def summarise(rows: list[dict]) -> dict:
    steps = [row for row in rows if row.get("step_s") is not None]
    if not steps:
        raise SystemExit("error: the metrics log holds no step rows")
    step_s = np.array([row["step_s"] for row in steps])
    with_data = step_s + np.array([row.get("data_s") or 0.0 for row in steps])
    validations = [row for row in rows if row.get("val_rr") is not None]
    return {
        "steps": int(steps[-1]["step"]), "rows": len(steps),
        "wall_s": float(steps[-1]["time_s"]),
        "step_s": {"median": float(np.median(step_s)), "p90": float(np.percentile(step_s, 90))},
        "step_with_data_s": {"median": float(np.median(with_data)), "p90": float(np.percentile(with_data, 90))},
        "steps_per_s": float(1.0 / np.median(with_data)) if np.median(with_data) > 0 else float("nan"),
        "peak_rss_mb": float(max(row.get("max_rss_mb") or 0.0 for row in steps)),
        "last_losses": {key: steps[-1][key] for key in ("total", "submap", "super_point", "point")},
        "validations": [{key: row.get(key) for key in ("step", "val_pairs", "val_rr", "val_re", "val_te",
                                                       "val_ir", "val_recall_best_at_1", "val_recall_best_at_3",
                                                       "val_recall_best_at_5", "val_recall_half_at_1",
                                                       "val_recall_half_at_3", "val_recall_half_at_5")}
                        for row in validations],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path, help="output folder of uppnet-train (holds metrics.csv)")
    parser.add_argument("--output", type=Path, default=REPO / "results" / "training_cost.json")
    args = parser.parse_args(argv)
    metrics = args.run_dir / "metrics.csv"
    if not metrics.is_file():
        print(f"error: {metrics}: no metrics log", file=sys.stderr)
        return 2
    summary = summarise(read_metrics(metrics))
    document = {"benchmark": "training_cost", "created_unix": time.time(), "run_dir": portable_path(args.run_dir),
                "git_commit": git_commit(), "machine": machine_info(), **summary}
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(document, indent=2) + "\n")
    print(f"training cost over {summary['rows']} steps (last step {summary['steps']}, {summary['wall_s'] / 60:.1f} min):")
    print(f"  s/step median {summary['step_s']['median']:.2f} (p90 {summary['step_s']['p90']:.2f}); "
          f"with data {summary['step_with_data_s']['median']:.2f} (p90 {summary['step_with_data_s']['p90']:.2f}); "
          f"{summary['steps_per_s']:.4f} steps/s")
    print(f"  peak RSS {summary['peak_rss_mb']:.0f} MB")
    for row in summary["validations"]:
        print(f"  validation at step {row['step']}: RR {row['val_rr']} RE {row['val_re']} TE {row['val_te']} "
              f"IR {row['val_ir']} proposal recall@1/3/5 best {row['val_recall_best_at_1']}/"
              f"{row['val_recall_best_at_3']}/{row['val_recall_best_at_5']} half "
              f"{row['val_recall_half_at_1']}/{row['val_recall_half_at_3']}/{row['val_recall_half_at_5']}")
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
