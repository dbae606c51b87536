"""`uppnet-train calibrate`: fit the confidence of an exported model on validation pairs.

    uppnet-train calibrate --model models/uppnet-default \
        --positives VAL/pairs.jsonl --negatives VAL_NEGATIVES/pairs.jsonl \
        [--limit-positives 60] [--limit-negatives 60] [--max-false-accept 0.01] [--threads 2]
        [--evidence results/calibration/evidence.jsonl] [--report results/calibration/report.json]

Every pair is registered with the exported model (``uppnet_runtime.pipeline.Registrar``, one map
preparation per map file) over the adaptive search's whole budget, and the evidence
(``uppnet_runtime.verification.Evidence``) of every round's winner is kept in an evidence file
(JSON lines, resumable: pairs already there are not registered again). A pose is a positive
example when the pair is a positive pair and the pose is right (RE < 5 deg, TE < 2 m); negative
pairs and wrong poses are negative examples. A logistic regression on every round's evidence gives
the confidence. The threshold is the least one (>= 0.5) at which the adaptive search, replayed on
the recorded rounds by the runtime's rule (``SearchPolicy``: it stops at the first registered
round whose confidence reaches ``stop_confidence`` and answers with the registered round of
highest confidence), accepts
a wrong pose on at most ``--max-false-accept`` of the pairs that can end wrong (negative pairs and
positive pairs with a wrong round). The result (``Calibration``, with what it was
fitted on, the ROC AUC of every evidence item and the medians on the positives) is written into
the model folder as ``calibration.json`` and recorded by sha256 in its manifest.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from uppnet.data.pairs import load_pairs
from uppnet_runtime import metrics
from uppnet_runtime.atomic import write_text_atomic
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.io import portable_path
from uppnet_runtime.search import SearchPolicy, run_search
from uppnet_runtime.verification import (FEATURE_NAMES, FEATURE_NAMES_EXTENT, FEATURE_NAMES_PLACES,
                                         FEATURE_NAMES_V1,
                                         WORSE_WHEN_HIGHER, Calibration, Evidence,
                                         evidence_features, fit_logistic)

RIGHT_ROTATION_DEG = 5.0
RIGHT_TRANSLATION_M = 2.0   # for the shipped model's 1 m voxel; scaled with a model's voxel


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
    parser.add_argument("--proposal", choices=("places", "learned"), default="places",
                        help="the submap ranking the evidence is collected with (as "
                             "uppnet-infer --proposal; default places)")
    parser.add_argument("--crop-radii", default="",
                        help="also every positive and negative of --limit-crops, its query "
                             "cropped to each of these radii (m) around its sensor, e.g. 10,15,20 "
                             "(short-range scans; each is registered at its own scale)")
    parser.add_argument("--limit-crops", type=int, default=20,
                        help="positives and negatives cropped per radius (each; default 20)")
    return parser


@dataclass(frozen=True, eq=False)
class CroppedRecord:
    """A pair whose query is cropped to ``radius`` (ground-plane distance) around its sensor
    (the origin of the query's frame): a short-range scan of the same place; its evidence key
    names the radius."""

    record: object
    radius: float

    @property
    def map(self):
        return self.record.map

    @property
    def query(self) -> str:
        return f"{portable_path(self.record.query)}#r{self.radius:g}"

    @property
    def negative(self) -> bool:
        return self.record.negative

    @property
    def T(self):
        return self.record.T

    def load_map(self) -> np.ndarray:
        return self.record.load_map()

    def load_query(self) -> np.ndarray:
        points = np.asarray(self.record.load_query())
        return points[np.linalg.norm(points[:, :2], axis=1) <= self.radius]


def cropped_records(positives: list, negatives: list, radii_text: str, limit: int) -> list:
    """The CroppedRecords of ``--crop-radii`` (``limit`` positives and negatives per radius)."""
    try:
        radii = [float(r) for r in radii_text.split(",") if r.strip()]
    except ValueError:
        raise UppnetError(f"--crop-radii must be numbers like 10,15,20, got {radii_text!r}") \
            from None
    if any(r <= 0 for r in radii):
        raise UppnetError(f"--crop-radii must be positive, got {radii_text!r}")
    return [CroppedRecord(record, radius) for radius in radii
            for record in spread(positives, limit) + spread(negatives, limit)]


def spread(records: list, limit: int) -> list:
    """``limit`` records spread evenly over the list (all when it holds fewer)."""
    if limit <= 0 or len(records) <= limit:
        return list(records)
    return [records[int(i)] for i in np.linspace(0, len(records) - 1, limit).round()]


def pose_is_right(transformation: np.ndarray, truth: np.ndarray, model_voxel: float = 1.0) -> bool:
    """RE < 5 deg and TE < 2 m, the translation bound scaled by the model's voxel (m) over the
    shipped 1 m: 0.1 m for an indoor model at 0.05 m, about the indoor protocol's 0.2 m RMSE."""
    return (metrics.rotation_error_deg(transformation[:3, :3], truth[:3, :3]) < RIGHT_ROTATION_DEG
            and metrics.translation_error(transformation[:3, 3], truth[:3, 3])
            < RIGHT_TRANSLATION_M * model_voxel)


def evidence_key(map_path: str | Path, query_path: str | Path, negative: bool) -> str:
    """The evidence file's key of a pair: both paths relative to the current folder (the form
    every output records, so a checkout with the data beside it on another machine finds the
    same keys), and whether the pair is a negative."""
    return f"{portable_path(map_path)}|{portable_path(query_path)}|{int(bool(negative))}"


def _portable_key(key: str) -> str:
    """A key as ``evidence_key`` writes it (files written before it hold absolute paths)."""
    map_path, query_path, negative = key.rsplit("|", 2)
    return evidence_key(map_path, query_path, negative == "1")


def collect_evidence(registrar, records: list, evidence_file: Path) -> list[dict]:
    """Register every record (skipping those already in ``evidence_file``); returns one row per
    record: {"key", "negative", "right", "evidence", "rounds": [{"tried", "right", "evidence"}]}
    ("right" / "evidence": the last round's; "key": ``evidence_key``)."""
    done: dict[str, dict] = {}
    if evidence_file.is_file():
        for line in evidence_file.read_text().splitlines():
            if line.strip():
                row = json.loads(line)
                done[_portable_key(row["key"])] = row
    evidence_file.parent.mkdir(parents=True, exist_ok=True)
    rows, caches = [], {}
    records = sorted(records, key=lambda r: str(r.map))       # one map preparation per map
    with open(evidence_file, "a") as handle:
        for record in tqdm(records, desc="calibrate", unit="pair"):
            key = evidence_key(record.map, record.query, record.negative)
            if key not in done:
                done[key] = _evaluate(registrar, record, key, caches)
                handle.write(json.dumps(done[key]) + "\n")
                handle.flush()
            rows.append(done[key])
    return rows


def _evaluate(registrar, record, key: str, caches: dict) -> dict:
    """One record's row, registered at the scale its query's extent asks for (the map side
    prepared once per map and scale, ``uppnet_runtime.scales.MapScales``)."""
    from uppnet_runtime.scales import MapScales, ScaleLadder
    from uppnet_runtime.se3 import scale_transform

    if record.map not in caches:
        caches.clear()                                   # one map in memory at a time
        points = np.asarray(record.load_map(), dtype=np.float64)
        caches[record.map] = MapScales(lambda scale: registrar.index_map(points * scale))
    query = np.asarray(record.load_query(), dtype=np.float64)
    ladder = registrar.settings.geometry.scales or ScaleLadder(factors=(1.0,))
    choice = ladder.choose(query, model_voxel=registrar.config.geometry.voxel)
    try:
        outcome = registrar.register_detailed(
            None, query * choice.scale, map_cache=caches[record.map].at(choice.scale),
            search=replace(registrar.search, stop_when_registered=False),
            scale_factor=choice.factor)
    except UppnetError as exc:
        return {"key": key, "negative": record.negative, "right": False, "evidence": None,
                "error": str(exc), "rounds": [], "scale": choice.scale}
    rounds = [{"tried": r.tried, "source": r.source,
               "right": bool((not record.negative) and pose_is_right(
                   scale_transform(r.transformation, 1.0 / choice.scale), record.T,
                   registrar.config.geometry.voxel)),
               "evidence": r.evidence.get("winner"),
               "transformation": np.asarray(r.transformation).round(6).tolist()}
              for r in outcome.rounds]
    if not rounds:            # refused before matching (a scan that cannot fix the pose)
        return {"key": key, "negative": bool(record.negative), "right": False,
                "evidence": None, "refused": outcome.result.reason, "rounds": [],
                "scale": choice.scale}
    return {"key": key, "negative": bool(record.negative), "right": rounds[-1]["right"],
            "evidence": rounds[-1]["evidence"], "rounds": rounds, "scale": choice.scale}


def record_rounds(row: dict) -> list[tuple[Evidence, bool, bool]]:
    """(evidence, right, fallback) of every decided round of an evidence row, in order (rows
    written before rounds were recorded: their one answer). fallback: a round the runtime only
    tries when no earlier round registered (source "places", the aligned place's pose)."""
    rounds = row.get("rounds") or [{"evidence": row["evidence"], "right": row["right"]}]
    fields = Evidence.__dataclass_fields__      # a registered round's twin fitness is not one
    return [(Evidence(**{k: v for k, v in r["evidence"].items() if k in fields}),
             bool(r["right"]), r.get("source") == "places")
            for r in rounds if r["evidence"] is not None]


def replay_search(rounds: list[tuple], threshold: float,
                  stop_confidence: float | None = None) -> tuple[bool, bool]:
    """(accepted, right) of the adaptive search on one pair's (confidence, right) rounds, by the
    runtime's rule (``SearchPolicy.stops`` / ``answer``): a round clearing ``threshold`` is
    registered; the search ends at the first registered round with at least
    ``stop_confidence`` (None: the first registered one) and answers with the registered round
    of highest confidence. A round may carry a third item, fallback: it is only reached when
    no earlier round registered (the runtime's place-pose rounds)."""
    accepted, right, _ = replay_rounds(rounds, threshold, stop_confidence)
    return accepted, right


@dataclass(frozen=True)
class ReplayedRound:
    """A recorded round as the search's policy reads it (``uppnet_runtime.search.Decision``)."""

    registered: bool
    confidence: float
    source: str
    right: bool


def replay_rounds(rounds: list[tuple], threshold: float,
                  stop_confidence: float | None = None) -> tuple[bool, bool, int]:
    """``replay_search`` and the number of rounds the search decided (0 for no rounds): the
    recorded rounds go through the runtime's own ``run_search`` under its ``SearchPolicy``."""
    replayed = [ReplayedRound(confidence >= threshold, confidence,
                              "places" if fallback and fallback[0] else "matching", right)
                for confidence, right, *fallback in rounds]
    if not replayed:
        return False, False, 0
    decided, best = run_search(SearchPolicy(stop_confidence=stop_confidence),
                               [r for r in replayed if r.source == "matching"],
                               [r for r in replayed if r.source == "places"])
    answer = decided[best]
    return answer.registered, answer.registered and answer.right, len(decided)


def search_threshold(records: list[list[tuple[float, bool]]], max_false_accept: float,
                     floor: float = 0.5,
                     stop_confidence: float | None = SearchPolicy().stop_confidence
                     ) -> tuple[float, int, int]:
    """The least threshold (>= ``floor``) at which the replayed search accepts a wrong pose on at
    most ``max_false_accept`` of the pairs that can end wrong; returns (threshold, false
    accepts, pairs that can end wrong)."""
    can_end_wrong = sum(1 for rounds in records if any(not item[1] for item in rounds))
    allowed = int(math.floor(max_false_accept * can_end_wrong))
    values = sorted({item[0] for rounds in records for item in rounds if item[0] >= floor})
    for threshold in [floor] + [float(np.nextafter(c, 2.0)) for c in values]:
        false_accepts = sum(1 for rounds in records
                            if replay_search(rounds, threshold, stop_confidence) == (True, False))
        if false_accepts <= allowed:
            return min(threshold, 1.0), false_accepts, can_end_wrong
    return 1.0, 0, can_end_wrong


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
                    l2: float = 1.0, min_inliers: int = 0,
                    stop_confidence: float | None = SearchPolicy().stop_confidence
                    ) -> Calibration:
    """The Calibration of evidence rows (module docstring); ``min_inliers``: the runtime's
    precondition (``PoseConfig.min_inliers``): a round with fewer inliers is never accepted;
    ``stop_confidence``: the adaptive search's (``SearchPolicy``), for the replay."""
    usable = [row for row in rows if row["evidence"] is not None]
    per_record = [record_rounds(row) for row in usable]
    examples = [example for rounds in per_record for example in rounds]
    evidence = [e for e, _, _ in examples]
    labels = np.array([right for _, right, _ in examples], dtype=bool)
    # the free-space and place features only when every round has them (older evidence files
    # do not)
    names = FEATURE_NAMES if all(e.free_space_violations is not None for e in evidence) \
        else FEATURE_NAMES_V1
    if names == FEATURE_NAMES and all(e.place_score is not None for e in evidence):
        names = FEATURE_NAMES_PLACES
        if all(e.extent is not None for e in evidence):
            names = FEATURE_NAMES_EXTENT
    features = np.array([evidence_features(e, names) for e in evidence])
    weights, bias = fit_logistic(features, labels.astype(np.float64), l2=l2)
    ranges = tuple((float(a), float(b)) for a, b in zip(features.min(axis=0), features.max(axis=0)))
    draft = Calibration(tuple(float(w) for w in weights), bias, 0.5, feature_names=names,
                        feature_ranges=ranges)
    confidences = np.array([draft.confidence(e) for e in evidence])
    replayed = [[(draft.confidence(e) if e.inlier_count >= min_inliers else 0.0, right,
                  fallback) for e, right, fallback in rounds] for rounds in per_record]
    threshold, false_accepts, can_end_wrong = search_threshold(
        replayed, max_false_accept, stop_confidence=stop_confidence)
    replays = [replay_rounds(rounds, threshold, stop_confidence) for rounds in replayed]
    outcomes = [(accepted, right) for accepted, right, _ in replays]
    stops = [(row.get("rounds") or [])[decided - 1]["tried"]
             if accepted and len(row.get("rounds") or []) >= decided else None
             for row, (accepted, _, decided) in zip(usable, replays)]
    names = [name for name in [*Evidence.__dataclass_fields__, "free_space_percent"]
             if all(getattr(e, name) is not None for e in evidence)]
    auc = {name: roc_auc([getattr(e, name) * (-1 if name in WORSE_WHEN_HIGHER else 1)
                          for e in evidence], labels) for name in names}
    fitted_on = dict(sources, l2=l2, positives=int(labels.sum()), negatives=int((~labels).sum()),
                     pairs=len(usable), rounds=len(examples),
                     negative_pairs=int(sum(row["negative"] for row in usable)),
                     positive_pairs=int(sum(not row["negative"] for row in usable)),
                     wrong_poses=int(sum((not right) for row, rounds in zip(usable, per_record)
                                         if not row["negative"] for _, right, _ in rounds)),
                     unusable=len(rows) - len(usable), max_false_accept=max_false_accept,
                     pairs_that_can_end_wrong=can_end_wrong, false_accepts=false_accepts,
                     stop_confidence=stop_confidence,
                     accepted_positives=int(sum(o == (True, True) for o in outcomes)),
                     positive_pairs_with_a_right_round=int(sum(
                         any(right for _, right, _ in rounds) for rounds in per_record)),
                     median_submaps_at_acceptance=(float(np.median([t for t in stops if t]))
                                                   if any(stops) else None),
                     roc_auc=auc, roc_auc_confidence=roc_auc(confidences, labels),
                     positive_medians={name: float(np.median([getattr(e, name) for e, good in
                                                              zip(evidence, labels) if good]))
                                       for name in names})
    return Calibration(draft.weights, bias, threshold, feature_names=draft.feature_names,
                       fitted_on=fitted_on, feature_ranges=ranges)


def calibrate_command(argv: list[str]) -> int:
    from uppnet_runtime.pipeline import Registrar

    args = _parser().parse_args(argv)
    # the model's runtime defaults (runtime.json), so that the replayed search is the one the
    # runtime runs with this model
    registrar = Registrar(args.model, threads=args.threads)
    registrar.settings = registrar.settings.with_place_ranking(args.proposal == "places")
    registrar.manifest = _without_calibration(registrar.manifest)
    registrar.calibration = None
    positives = spread([r for r in load_pairs(args.positives) if not r.negative],
                       args.limit_positives)
    negatives = spread([r for r in load_pairs(args.negatives) if r.negative], args.limit_negatives)
    evidence_file = args.evidence or args.model.parent / f"{args.model.name}.evidence.jsonl"
    crops = cropped_records(positives, negatives, args.crop_radii, args.limit_crops)
    rows = collect_evidence(registrar, positives + negatives + crops, evidence_file)
    calibration = fit_calibration(rows, args.max_false_accept, {
        "positives_index": portable_path(args.positives),
        "negatives_index": portable_path(args.negatives),
        "submap_ranking": args.proposal,
        "command": "uppnet-train calibrate " + " ".join(
            portable_path(a) if Path(a).is_absolute() else a for a in argv)}, l2=args.l2,
        min_inliers=registrar.config.pose.min_inliers,
        stop_confidence=registrar.search.stop_confidence)
    manifest = registrar.manifest.with_calibration(calibration)
    manifest.save(args.model)
    report = calibration.to_dict()
    if args.report is not None:
        write_text_atomic(args.report, json.dumps(report, indent=2) + "\n")
    fitted = calibration.fitted_on
    print(f"calibration: threshold {calibration.threshold:.3f}; {fitted['pairs']} pairs "
          f"({fitted['positive_pairs']} positive, {fitted['negative_pairs']} negative), "
          f"{fitted['rounds']} rounds ({fitted['positives']} right poses, {fitted['negatives']} "
          f"negatives); replayed search: false accepts {fitted['false_accepts']} of "
          f"{fitted['pairs_that_can_end_wrong']}, right poses accepted "
          f"{fitted['accepted_positives']} of {fitted['positive_pairs_with_a_right_round']} "
          f"pairs with a right round; AUC {fitted['roc_auc']}")
    return 0


def _without_calibration(manifest):
    """The manifest without its calibration: evidence does not depend on it, and the fit must not
    see the old threshold's decisions."""
    return replace(manifest, calibration=None, calibration_file=None)
