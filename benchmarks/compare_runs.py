"""Compare the answers of two ``uppnet-bench run`` outputs pair by pair: the same poses and the
same decisions? For refactorings that must not change a number.

    python benchmarks/compare_runs.py results/bench/before results/bench/after \
        [--methods uppnet_onnx] [--atol 1e-9] [--out results/compare.json]
        [--before-commit SHA] [--after-commit SHA]

Each folder holds the ``pairs.jsonl`` that ``uppnet-bench run --out`` writes (or name a rows
file, such as ``uppnet-bench grid``'s ``<cell>/uppnet_onnx.jsonl``). Pairs are matched
by (method, pair_id, query_frame, negative); for every pair found in both, it compares the
transformation (largest absolute difference of the 4 x 4 entries), the decision (``accepted``),
the confidence (``score``), the number of correspondences and the submaps tried. Prints a
summary and the pairs that differ; exit 0 when every shared pair agrees within ``--atol`` and
no pair is missing on either side, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from uppnet_runtime.provenance import git_commit, machine_info

KEY_FIELDS = ("method", "pair_id", "query_frame", "negative")


def rows_file(path: Path) -> Path:
    """A run's rows: ``path`` itself when it is a file (e.g. a grid cell's ``uppnet_onnx.jsonl``),
    else its ``pairs.jsonl``."""
    return path if path.is_file() else path / "pairs.jsonl"


def load_rows(folder: Path, methods: set[str] | None) -> dict[tuple, dict]:
    rows = {}
    for line in rows_file(folder).read_text().splitlines():
        if not line.strip():
            continue
        row = json.loads(line)
        if methods is None or row.get("method") in methods:
            rows[tuple(row.get(name) for name in KEY_FIELDS)] = row
    return rows


def _largest_difference(a, b) -> float:
    if a is None or b is None:
        return 0.0 if a is None and b is None else math.inf
    return max(abs(float(x) - float(y)) for row_a, row_b in zip(a, b)
               for x, y in zip(row_a, row_b))


def compare_row(before: dict, after: dict, atol: float) -> list[str]:
    """The differences of one pair, as short texts (empty: the same answer)."""
    problems = []
    pose = _largest_difference(before.get("transformation"), after.get("transformation"))
    if pose > atol:
        problems.append(f"transformation differs by {pose:.3g}")
    for name in ("accepted", "error", "num_correspondences"):
        if before.get(name) != after.get(name):
            problems.append(f"{name} {before.get(name)!r} -> {after.get(name)!r}")
    score_a, score_b = before.get("score"), after.get("score")
    if (score_a is None) != (score_b is None) or \
            (score_a is not None and abs(float(score_a) - float(score_b)) > atol):
        problems.append(f"score {score_a!r} -> {score_b!r}")
    tried_a = (before.get("extra") or {}).get("submaps_tried", before.get("submaps_tried"))
    tried_b = (after.get("extra") or {}).get("submaps_tried", after.get("submaps_tried"))
    if tried_a != tried_b:
        problems.append(f"submaps_tried {tried_a!r} -> {tried_b!r}")
    return problems


def compare(before_dir: Path, after_dir: Path, methods: set[str] | None, atol: float) -> dict:
    before, after = load_rows(before_dir, methods), load_rows(after_dir, methods)
    shared = sorted(set(before) & set(after), key=str)
    differing = {}
    for key in shared:
        problems = compare_row(before[key], after[key], atol)
        if problems:
            differing["|".join(map(str, key))] = problems
    accepted = {side: sum(bool(rows[k].get("accepted")) for k in shared)
                for side, rows in (("before", before), ("after", after))}
    return {"before": before_dir.name, "after": after_dir.name, "atol": atol,
            "shared_pairs": len(shared), "only_before": len(set(before) - set(after)),
            "only_after": len(set(after) - set(before)), "accepted": accepted,
            "differing": differing}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    parser.add_argument("--methods", default=None, help="comma-separated (default: all)")
    parser.add_argument("--atol", type=float, default=1e-9)
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--before-commit", default=None, help="the commit the first run used")
    parser.add_argument("--after-commit", default=None, help="the commit the second run used")
    args = parser.parse_args(argv)
    for folder in (args.before, args.after):
        if not rows_file(folder).is_file():
            print(f"error: {folder}: no pairs.jsonl (the --out folder of uppnet-bench run, or "
                  "a rows file such as a grid cell's uppnet_onnx.jsonl)", file=sys.stderr)
            return 2
    methods = None if args.methods is None else set(args.methods.split(","))
    report = compare(args.before, args.after, methods, args.atol)
    report.update(before_commit=args.before_commit, after_commit=args.after_commit,
                  machine=machine_info(), compared_by=git_commit())
    print(f"{report['shared_pairs']} pairs in both, {report['only_before']} only before, "
          f"{report['only_after']} only after; accepted {report['accepted']['before']} -> "
          f"{report['accepted']['after']}; {len(report['differing'])} differ (atol "
          f"{args.atol:g})")
    for key, problems in report["differing"].items():
        print(f"  {key}: {'; '.join(problems)}")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1) + "\n")
    same = not report["differing"] and not report["only_before"] and not report["only_after"]
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
