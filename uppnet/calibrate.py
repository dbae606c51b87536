"""`uppnet-train calibrate`: fit the confidence of an exported model on validation pairs.

    uppnet-train calibrate --model models/uppnet-default \
        --positives VAL/pairs.jsonl --negatives VAL_NEGATIVES/pairs.jsonl \
        [--limit-positives 60] [--limit-negatives 60] [--max-false-accept 0.01] [--threads 2]
        [--evidence results/calibration/evidence.jsonl] [--report results/calibration/report.json]

Every pair is registered with the exported model (``uppnet_runtime.pipeline.Registrar``, one map
preparation per map file) and its evidence (``uppnet_runtime.verification.Evidence``) is kept in
an evidence file (JSON lines, resumable: pairs already there are not registered again). A pose is a
positive example when the pair is a positive pair and the pose is right (RE < 5 deg, TE < 2 m);
negative pairs and wrong poses are negative examples. A logistic regression on the evidence
features gives the confidence; the threshold is the least one (>= 0.5) that accepts at most
``--max-false-accept`` of the negative examples. The result (``Calibration``, with what it was
fitted on, the ROC AUC of every evidence item and the medians on the positives) is written into
the model folder as ``calibration.json`` and recorded by sha256 in its manifest.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from uppnet.data.pairs import load_pairs
from uppnet_runtime import metrics
from uppnet_runtime.atomic import write_text_atomic
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io import portable_path
from uppnet_runtime.verification import (Calibration, Evidence, acceptance_threshold,
                                         evidence_features, fit_logistic)

RIGHT_ROTATION_DEG = 5.0
RIGHT_TRANSLATION_M = 2.0


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="uppnet-train calibrate",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True, help="exported model folder")
    parser.add_argument("--positives", type=Path, required=True, help="val pairs.jsonl")
    parser.add_argument("--negatives", type=Path, required=True, help="negative pairs.jsonl")
    parser.add_argument("--limit-positives", type=int, default=60)
    parser.add_argument("--limit-negatives", type=int, default=60)
    parser.add_argument("--max-false-accept", type=float, default=0.01)
    parser.add_argument("--l2", type=float, default=1.0,
                        help="ridge penalty on the standardised features (larger: flatter, "
                             "better-behaved confidences; 1.0 kept every weight's sign sensible "
                             "on the validation evidence)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--evidence", type=Path, default=None,
                        help="evidence JSON lines (default: <model>/../<model>.evidence.jsonl)")
    parser.add_argument("--report", type=Path, default=None, help="also write the report here")
    return parser


def spread(records: list, limit: int) -> list:
    """``limit`` records spread evenly over the list (all when it holds fewer)."""
    if limit <= 0 or len(records) <= limit:
        return list(records)
    return [records[int(i)] for i in np.linspace(0, len(records) - 1, limit).round()]


def pose_is_right(transformation: np.ndarray, truth: np.ndarray) -> bool:
    return (metrics.rotation_error_deg(transformation[:3, :3], truth[:3, :3]) < RIGHT_ROTATION_DEG
            and metrics.translation_error(transformation[:3, 3], truth[:3, 3]) < RIGHT_TRANSLATION_M)


def collect_evidence(registrar, records: list, evidence_file: Path) -> list[dict]:
    """Register every record (skipping those already in ``evidence_file``); returns one row per
    record: {"key", "negative", "right", "evidence"}."""
    done: dict[str, dict] = {}
    if evidence_file.is_file():
        for line in evidence_file.read_text().splitlines():
            if line.strip():
                row = json.loads(line)
                done[row["key"]] = row
    evidence_file.parent.mkdir(parents=True, exist_ok=True)
    rows, caches = [], {}
    records = sorted(records, key=lambda r: str(r.map))       # one map preparation per map
    with open(evidence_file, "a") as handle:
        for record in tqdm(records, desc="calibrate", unit="pair"):
            key = f"{record.map}|{record.query}|{int(record.negative)}"
            if key not in done:
                done[key] = _evaluate(registrar, record, key, caches)
                handle.write(json.dumps(done[key]) + "\n")
                handle.flush()
            rows.append(done[key])
    return rows


def _evaluate(registrar, record, key: str, caches: dict) -> dict:
    if record.map not in caches:
        caches.clear()                                   # one map in memory at a time
        caches[record.map] = registrar.index_map(record.load_map())
    try:
        result = registrar.register(None, record.load_query(), map_cache=caches[record.map])
    except UppnetError as exc:
        return {"key": key, "negative": record.negative, "right": False, "evidence": None,
                "error": str(exc)}
    right = (not record.negative) and pose_is_right(result.transformation, record.T)
    return {"key": key, "negative": bool(record.negative), "right": bool(right),
            "evidence": result.evidence.get("winner")}


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (ties count half); NaN without both classes."""
    scores, labels = np.asarray(scores, np.float64), np.asarray(labels, bool)
    positive, negative = scores[labels], scores[~labels]
    if positive.size == 0 or negative.size == 0:
        return math.nan
    greater = (positive[:, None] > negative[None, :]).mean()
    ties = (positive[:, None] == negative[None, :]).mean()
    return float(greater + 0.5 * ties)


def fit_calibration(rows: list[dict], max_false_accept: float, sources: dict,
                    l2: float = 1.0) -> Calibration:
    """The Calibration of evidence rows (module docstring)."""
    usable = [row for row in rows if row["evidence"] is not None]
    evidence = [Evidence(**row["evidence"]) for row in usable]
    labels = np.array([row["right"] for row in usable], dtype=bool)
    features = np.array([evidence_features(e) for e in evidence])
    weights, bias = fit_logistic(features, labels.astype(np.float64), l2=l2)
    draft = Calibration(tuple(float(w) for w in weights), bias, 0.5)
    confidences = np.array([draft.confidence(e) for e in evidence])
    threshold = acceptance_threshold(confidences[~labels], max_false_accept)
    accepted = confidences >= threshold
    names = list(Evidence.__dataclass_fields__)
    auc = {name: roc_auc([getattr(e, name) * (-1 if name == "rmse" else 1) for e in evidence],
                         labels) for name in names}
    fitted_on = dict(sources, l2=l2, positives=int(labels.sum()), negatives=int((~labels).sum()),
                     negative_pairs=int(sum(row["negative"] for row in usable)),
                     wrong_poses=int(sum((not row["negative"]) and not row["right"]
                                         for row in usable)),
                     unusable=len(rows) - len(usable), max_false_accept=max_false_accept,
                     false_accepts=int((accepted & ~labels).sum()),
                     accepted_positives=int((accepted & labels).sum()),
                     roc_auc=auc, roc_auc_confidence=roc_auc(confidences, labels),
                     positive_medians={name: float(np.median([getattr(e, name) for e, good in
                                                              zip(evidence, labels) if good]))
                                       for name in names})
    return Calibration(draft.weights, bias, threshold, fitted_on=fitted_on)


def calibrate_command(argv: list[str]) -> int:
    from uppnet_runtime.pipeline import Registrar

    args = _parser().parse_args(argv)
    registrar = Registrar(args.model, threads=args.threads)
    registrar.manifest = _without_calibration(registrar.manifest)
    positives = spread([r for r in load_pairs(args.positives) if not r.negative],
                       args.limit_positives)
    negatives = spread([r for r in load_pairs(args.negatives) if r.negative], args.limit_negatives)
    evidence_file = args.evidence or args.model.parent / f"{args.model.name}.evidence.jsonl"
    rows = collect_evidence(registrar, positives + negatives, evidence_file)
    calibration = fit_calibration(rows, args.max_false_accept, {
        "positives_index": portable_path(args.positives),
        "negatives_index": portable_path(args.negatives),
        "command": "uppnet-train calibrate " + " ".join(
            portable_path(a) if Path(a).is_absolute() else a for a in argv)}, l2=args.l2)
    manifest = registrar.manifest.with_calibration(calibration)
    manifest.save(args.model)
    report = calibration.to_dict()
    if args.report is not None:
        write_text_atomic(args.report, json.dumps(report, indent=2) + "\n")
    fitted = calibration.fitted_on
    print(f"calibration: threshold {calibration.threshold:.3f}; {fitted['positives']} right poses, "
          f"{fitted['negatives']} negatives ({fitted['negative_pairs']} negative pairs, "
          f"{fitted['wrong_poses']} wrong poses); false accepts {fitted['false_accepts']}, "
          f"accepted right poses {fitted['accepted_positives']}; AUC {fitted['roc_auc']}")
    return 0


def _without_calibration(manifest):
    """The manifest without its calibration: evidence does not depend on it, and the fit must not
    see the old threshold's decisions."""
    from dataclasses import replace
    return replace(manifest, calibration=None, calibration_file=None)
