"""How good is a method's score? Precision-recall and calibration over positives and negatives.

Every row of a method that reports a score is one sample: its label is 1 when the pair is a
positive AND the pose is right (RE < 5 deg and TE < 2 m, the row's ``registered``), else 0 (a
wrong pose on a positive, and every negative pair). A row without a score (the method failed, or
stopped before it could score) counts as score 0: no answer is no confidence.

* Precision-recall: one point per distinct score threshold t (accept score >= t), from the highest
  score down; AUC-PR is the average precision sum_k (R_k - R_{k-1}) P_k (R_0 = 0), the step-wise
  area sklearn's ``average_precision_score`` computes. None when no sample is right.
* Reliability: ``bins`` equal-width bins over [0, 1] (bin b holds scores in [b/B, (b+1)/B), the
  last also 1.0); per bin the mean score, the share right and the count; ECE =
  sum_b (n_b / N) |share right_b - mean score_b|. For a fitness (not a probability) the ECE says
  how far it is from being read as one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from uppnet_runtime.errors import UppnetError


@dataclass(frozen=True)
class ScoreParams:
    """bins: reliability-diagram bins over [0, 1]."""

    bins: int = 10


def labelled_scores(rows: Sequence[dict]) -> tuple[np.ndarray, np.ndarray, int]:
    """(scores (N,) float64, labels (N,) bool, rows without a score) of ``rows`` (module
    docstring: a missing score counts as 0, a label is "positive and pose right")."""
    scores = np.array([float(r["score"]) if r.get("score") is not None else 0.0 for r in rows],
                      dtype=np.float64)
    labels = np.array([bool(r.get("registered")) and not r.get("negative") for r in rows], dtype=bool)
    return scores, labels, sum(1 for r in rows if r.get("score") is None)


def _checked(scores: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    labels = np.asarray(labels, dtype=bool).reshape(-1)
    if scores.shape != labels.shape:
        raise UppnetError(f"scores and labels differ in length: {scores.size} and {labels.size}")
    if not np.all(np.isfinite(scores)):
        raise UppnetError("scores must be finite")
    return scores, labels


def precision_recall(scores: np.ndarray, labels: np.ndarray) -> dict:
    """{"thresholds", "precision", "recall"} (lists, highest threshold first): accepting the
    samples with score >= threshold. Empty lists for no samples; recall None without positives."""
    scores, labels = _checked(scores, labels)
    if scores.size == 0:
        return {"thresholds": [], "precision": [], "recall": []}
    order = np.argsort(-scores, kind="stable")
    ordered, hits = scores[order], labels[order]
    last_of_each = np.r_[np.nonzero(np.diff(ordered))[0], ordered.size - 1]  # end of each tie run
    true_positives = np.cumsum(hits)[last_of_each].astype(np.float64)
    accepted = (last_of_each + 1).astype(np.float64)
    positives = float(labels.sum())
    recall = (true_positives / positives).tolist() if positives else [None] * accepted.size
    return {"thresholds": ordered[last_of_each].tolist(),
            "precision": (true_positives / accepted).tolist(), "recall": recall}


def average_precision(scores: np.ndarray, labels: np.ndarray) -> float | None:
    """AUC-PR as average precision (module docstring); None without a right sample."""
    curve = precision_recall(scores, labels)
    if not curve["recall"] or curve["recall"][0] is None:
        return None
    recall = np.r_[0.0, np.asarray(curve["recall"], dtype=np.float64)]
    return float(np.sum(np.diff(recall) * np.asarray(curve["precision"], dtype=np.float64)))


def reliability(scores: np.ndarray, labels: np.ndarray, bins: int = ScoreParams.bins) -> dict:
    """The reliability diagram: per bin "lower", "upper", "count", "mean_score" and "right"
    (share right; None for an empty bin), and "ece" (None for no samples).

    Raises:
        UppnetError: a score outside [0, 1], or bins < 1.
    """
    scores, labels = _checked(scores, labels)
    if bins < 1:
        raise UppnetError(f"reliability needs at least one bin, got {bins}")
    if scores.size and (scores.min() < 0.0 or scores.max() > 1.0):
        raise UppnetError(f"reliability needs scores in [0, 1], got [{scores.min():g}, {scores.max():g}]")
    which = np.minimum(np.floor(scores * bins).astype(np.int64), bins - 1)
    table, gap = [], 0.0
    for b in range(bins):
        members = which == b
        count = int(members.sum())
        mean_score = float(scores[members].mean()) if count else None
        right = float(labels[members].mean()) if count else None
        if count:
            gap += count * abs(right - mean_score)
        table.append({"lower": b / bins, "upper": (b + 1) / bins, "count": count,
                      "mean_score": mean_score, "right": right})
    return {"bins": table, "ece": float(gap / scores.size) if scores.size else None}


def score_summary(rows: Sequence[dict], params: ScoreParams = ScoreParams()) -> dict | None:
    """AUC-PR, ECE, the curve and the diagram of the rows of one method; None when none of the
    rows carries a score (the method reports none)."""
    if not any(r.get("score") is not None for r in rows):
        return None
    scores, labels, unscored = labelled_scores(rows)
    diagram = reliability(scores, labels, params.bins)
    return {"num_samples": int(scores.size), "num_unscored": unscored,
            "num_right": int(labels.sum()), "num_negatives": sum(1 for r in rows if r.get("negative")),
            "ap": average_precision(scores, labels), "ece": diagram["ece"],
            "curve": precision_recall(scores, labels), "reliability": diagram["bins"]}
