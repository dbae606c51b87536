"""Evaluate a model on index pairs with the torch reference pipeline (the paper's metrics).

Per pair: RE (deg), TE (m), IR of the final correspondences, and whether the pair counts as
registered: the pipeline reported a registration AND RE < 5 deg AND TE < 2 m (a pose the pipeline
itself declined never counts). The summary gives RR, RE and TE averaged over the registered pairs,
IR averaged over all pairs, and the mean rho_s / rho_p of the pairs, as the paper reports them.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Callable, Sequence

import numpy as np
import torch

from uppnet.pipeline import register_reference
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.metrics import evaluate_registration


@dataclass(frozen=True)
class PairEvaluation:
    """The outcome of one registered pair.

    pipeline_registered: the pipeline's own verdict (enough evidence); registered: that verdict
    and RE / TE within the KITTI thresholds. seconds: wall time of ``register_reference``.
    """

    sequence: str
    query_frame: int
    registered: bool
    pipeline_registered: bool
    rotation_error_deg: float
    translation_error: float
    inlier_ratio: float
    inlier_count: int
    correspondences: int
    reason: str
    rho_s: float
    rho_p: float
    seconds: float


@dataclass(frozen=True)
class EvaluationSummary:
    """RR in [0, 1]; RE (deg) / TE (m) over registered pairs (NaN if none); IR in [0, 1]."""

    num_pairs: int
    registration_recall: float
    rotation_error_deg: float
    translation_error: float
    inlier_ratio: float
    rho_s: float
    rho_p: float
    seconds_per_pair: float

    def as_dict(self) -> dict:
        return asdict(self)


def evaluate_record(model, record, config: ModelConfig, seed: int = 0) -> PairEvaluation:
    """Register one ``PairRecord`` with ``register_reference`` (model in eval mode, no grad)."""
    map_points = record.load_map()
    query_points = record.load_query()
    T_gt = np.asarray(record.T, dtype=np.float64)
    was_training = model.training
    model.eval()
    started = time.perf_counter()
    try:
        with torch.no_grad():
            result = register_reference(model, map_points, query_points, config, seed=seed)
    finally:
        model.train(was_training)
    seconds = time.perf_counter() - started
    src, dst = result.correspondences
    metrics = evaluate_registration(result.transformation, T_gt, src, dst)
    return PairEvaluation(
        sequence=str(record.sequence),
        query_frame=int(record.query_frame),
        registered=bool(result.registered and metrics.registered),
        pipeline_registered=bool(result.registered),
        rotation_error_deg=metrics.rotation_error_deg,
        translation_error=metrics.translation_error,
        inlier_ratio=float(metrics.inlier_ratio),
        inlier_count=int(result.inlier_count),
        correspondences=int(np.asarray(src).shape[0]),
        reason=str(result.reason),
        rho_s=float(record.rho_s),
        rho_p=float(record.rho_p),
        seconds=seconds,
    )


def evaluate_records(model, records: Sequence, config: ModelConfig, seed: int = 0,
                     on_pair: Callable[[int, PairEvaluation], None] | None = None) -> list[PairEvaluation]:
    """``evaluate_record`` over ``records`` in order; ``on_pair(i, row)`` is called after each."""
    rows = []
    for i, record in enumerate(records):
        row = evaluate_record(model, record, config, seed=seed)
        rows.append(row)
        if on_pair is not None:
            on_pair(i, row)
    return rows


def summarize(rows: Sequence[PairEvaluation]) -> EvaluationSummary:
    """The benchmark row of ``rows`` (at least one)."""
    if not rows:
        raise ValueError("summarize needs at least one evaluated pair")
    registered = [row for row in rows if row.registered]
    return EvaluationSummary(
        num_pairs=len(rows),
        registration_recall=len(registered) / len(rows),
        rotation_error_deg=float(np.mean([r.rotation_error_deg for r in registered])) if registered else math.nan,
        translation_error=float(np.mean([r.translation_error for r in registered])) if registered else math.nan,
        inlier_ratio=float(np.mean([r.inlier_ratio for r in rows])),
        rho_s=float(np.mean([r.rho_s for r in rows])),
        rho_p=float(np.mean([r.rho_p for r in rows])),
        seconds_per_pair=float(np.mean([r.seconds for r in rows])),
    )


def format_summary(summary: EvaluationSummary) -> str:
    """One human-readable line: pairs, RR %, RE deg, TE m, IR %, rho_s, rho_p, s/pair."""
    return (f"pairs {summary.num_pairs}  RR {100 * summary.registration_recall:.1f}%  "
            f"RE {summary.rotation_error_deg:.3f} deg  TE {summary.translation_error:.3f} m  "
            f"IR {100 * summary.inlier_ratio:.1f}%  rho_s {summary.rho_s:.2f}  "
            f"rho_p {summary.rho_p:.2f}  {summary.seconds_per_pair:.1f} s/pair")
