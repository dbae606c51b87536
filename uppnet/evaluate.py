"""Evaluate a model on index pairs with the torch reference pipeline (the paper's metrics).

Per pair: RE (deg), TE (m), IR of the final correspondences, and whether the pair counts as
registered: the pipeline reported a registration AND RE < 5 deg AND TE < 2 m (a pose the pipeline
itself declined never counts). The summary gives RR, RE and TE averaged over the registered pairs,
IR averaged over all pairs, and the mean rho_s / rho_p of the pairs, as the paper reports them.

Proposal recall (the submap proposal as a first-class number): per pair, the ground-truth overlap
Zhat_s of every submap of the query's tiling (``uppnet.sample.submap_labels``, tau_g of the
supervision config) is compared with the proposal's ranking (ascending descriptor distance). The
row keeps the 1-based rank of the ground-truth best submap and the best rank of any submap whose
overlap is at least ``ProposalRecallSpec.overlap_fraction`` (1/2) of the best's; the summary's
recall@k (k in ``ProposalRecallSpec.ks`` = 1, 3, 5) is the share of pairs with that rank <= k.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Callable, Sequence

import numpy as np
import torch

from uppnet.pipeline import TorchBlocks
from uppnet.sample import overlap_pairs, submap_labels
from uppnet.train_config import SupervisionConfig
from uppnet_runtime.config import ModelConfig
from uppnet_runtime.errors import UppnetError
from uppnet_runtime.metrics import evaluate_registration
from uppnet_runtime.prepared_cloud import prepare_cloud
from uppnet_runtime.registration import PairRegistration, register_sides
from uppnet_runtime.search import SearchPolicy
from uppnet_runtime.se3 import transform_points
from uppnet_runtime.timing import Stopwatch


@dataclass(frozen=True)
class ProposalRecallSpec:
    """What proposal recall counts. ks: the k of recall@k. overlap_fraction: a submap whose
    ground-truth overlap is at least this fraction of the best submap's counts as "good"."""

    ks: tuple[int, ...] = (1, 3, 5)
    overlap_fraction: float = 0.5


RECALL_SPEC = ProposalRecallSpec()
RECALL_COLUMNS = tuple(f"recall_{kind}_at_{k}" for kind in ("best", "half") for k in RECALL_SPEC.ks)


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
    num_submaps: int = 0
    best_submap_rank: int = 0
    half_overlap_rank: int = 0
    best_submap_overlap: float = 0.0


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
    recall_best: tuple[float, ...] = ()
    recall_half: tuple[float, ...] = ()
    recall_ks: tuple[int, ...] = RECALL_SPEC.ks

    def as_dict(self) -> dict:
        values = asdict(self)
        values.update(self.recalls())
        return values

    def recalls(self) -> dict[str, float]:
        """{"recall_best_at_k": ..., "recall_half_at_k": ...} for every k (``RECALL_COLUMNS``)."""
        values = {}
        for kind, recall in (("best", self.recall_best), ("half", self.recall_half)):
            for k, value in zip(self.recall_ks, recall):
                values[f"recall_{kind}_at_{k}"] = value
        return values


def proposal_ranks(distances: np.ndarray, overlap: np.ndarray,
                   spec: ProposalRecallSpec = RECALL_SPEC) -> tuple[int, int]:
    """(rank of the best submap, best rank of a "good" submap), 1-based, of one pair.

    distances: (S,) descriptor distances of the proposal (smaller = proposed earlier; ties by
    submap index, as ``rank_submaps``). overlap: (S,) ground-truth Zhat_s(s, query). A good
    submap has overlap >= spec.overlap_fraction * max(overlap) (the best is always good).
    """
    distances = np.asarray(distances, dtype=np.float64)
    overlap = np.asarray(overlap, dtype=np.float64)
    if distances.ndim != 1 or distances.shape != overlap.shape or distances.size == 0:
        raise UppnetError(f"proposal_ranks: need two (S,) arrays with S >= 1, got {distances.shape} "
                          f"and {overlap.shape}")
    order = np.argsort(distances, kind="stable")
    rank_of = np.empty(order.size, dtype=np.int64)
    rank_of[order] = np.arange(1, order.size + 1)
    best = int(np.argmax(overlap))
    good = overlap >= spec.overlap_fraction * overlap[best]
    return int(rank_of[best]), int(rank_of[good].min())


def recall_at(ranks: Sequence[int], ks: Sequence[int]) -> tuple[float, ...]:
    """Share of ``ranks`` (1-based; 0 = unknown, never counted) that are <= k, for every k."""
    ranks = np.asarray(ranks, dtype=np.int64)
    if ranks.size == 0:
        return tuple(math.nan for _ in ks)
    return tuple(float(np.mean((ranks >= 1) & (ranks <= k))) for k in ks)


def register_with_proposal(model, map_points: np.ndarray, query_points: np.ndarray,
                           config: ModelConfig, seed: int = 0) -> tuple[PairRegistration, dict]:
    """``uppnet.pipeline.register_reference``'s steps, keeping the ``PairRegistration`` (whose
    ``.proposal`` holds the tiling and the distances of every submap) and the prepared clouds.

    Returns (PairRegistration, {"map": PreparedCloud, "query": PreparedCloud, "timings": dict}).
    """
    stopwatch = Stopwatch()
    model.eval()
    blocks = TorchBlocks(model)
    with stopwatch.stage("pyramid"):
        map_cloud = prepare_cloud(map_points, config)
        query_cloud = prepare_cloud(query_points, config)
    with stopwatch.stage("backbone"):
        map_cloud = map_cloud.with_features(blocks.backbone)
        query_cloud = query_cloud.with_features(blocks.backbone)
    pair = register_sides(blocks, map_cloud, query_cloud, config, SearchPolicy(seed=seed),
                          stopwatch=stopwatch)
    return pair, {"map": map_cloud, "query": query_cloud, "timings": stopwatch.finish()}


def tiling_overlaps(map_cloud, query_cloud, submaps, T_gt: np.ndarray, tau: float) -> np.ndarray:
    """(S,) float64 ground-truth Zhat_s(s, query) of every submap of ``submaps`` (the tiling the
    proposal ranked), from the prepared clouds' level-0 points and groups and T_gt (query -> map)."""
    num_map_super = map_cloud.super_points.shape[0]
    query_in_map = transform_points(np.asarray(T_gt, dtype=np.float64),
                                    query_cloud.points.astype(np.float64))
    overlaps = overlap_pairs(map_cloud.points, query_in_map, map_cloud.grouping, query_cloud.grouping,
                             num_map_super, query_cloud.super_points.shape[0], tau)
    labels = submap_labels(overlaps, submaps.member_matrix(num_map_super), query_cloud.points.shape[0])
    return labels[:submaps.num_submaps, 0]


def evaluate_record(model, record, config: ModelConfig, seed: int = 0,
                    supervision: SupervisionConfig = SupervisionConfig()) -> PairEvaluation:
    """Register one ``PairRecord`` with the reference pipeline (model in eval mode, no grad) and
    rank its proposal against the ground-truth submap overlaps (tau = supervision's)."""
    map_points = record.load_map()
    query_points = record.load_query()
    T_gt = np.asarray(record.T, dtype=np.float64)
    was_training = model.training
    model.eval()
    started = time.perf_counter()
    try:
        with torch.no_grad():
            pair, sides = register_with_proposal(model, map_points, query_points, config, seed=seed)
    finally:
        model.train(was_training)
    seconds = time.perf_counter() - started
    result = pair.result(sides["timings"])
    overlap = tiling_overlaps(sides["map"], sides["query"], pair.submaps, T_gt,
                              supervision.overlap_threshold)
    best_rank, half_rank = proposal_ranks(pair.proposal.distances, overlap)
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
        num_submaps=int(pair.submaps.num_submaps),
        best_submap_rank=best_rank,
        half_overlap_rank=half_rank,
        best_submap_overlap=float(overlap.max()),
    )


def evaluate_records(model, records: Sequence, config: ModelConfig, seed: int = 0,
                     on_pair: Callable[[int, PairEvaluation], None] | None = None,
                     supervision: SupervisionConfig = SupervisionConfig()) -> list[PairEvaluation]:
    """``evaluate_record`` over ``records`` in order; ``on_pair(i, row)`` is called after each."""
    rows = []
    for i, record in enumerate(records):
        row = evaluate_record(model, record, config, seed=seed, supervision=supervision)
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
        recall_best=recall_at([r.best_submap_rank for r in rows], RECALL_SPEC.ks),
        recall_half=recall_at([r.half_overlap_rank for r in rows], RECALL_SPEC.ks),
        recall_ks=RECALL_SPEC.ks,
    )


def format_summary(summary: EvaluationSummary) -> str:
    """One human-readable line: pairs, RR %, RE deg, TE m, IR %, proposal recall@k (best / half)
    %, rho_s, rho_p, s/pair."""
    recall = "  ".join(
        f"R@{k} {100 * best:.0f}/{100 * half:.0f}%"
        for k, best, half in zip(summary.recall_ks, summary.recall_best, summary.recall_half))
    return (f"pairs {summary.num_pairs}  RR {100 * summary.registration_recall:.1f}%  "
            f"RE {summary.rotation_error_deg:.3f} deg  TE {summary.translation_error:.3f} m  "
            f"IR {100 * summary.inlier_ratio:.1f}%  proposal (best/half) {recall}  "
            f"rho_s {summary.rho_s:.2f}  "
            f"rho_p {summary.rho_p:.2f}  {summary.seconds_per_pair:.1f} s/pair")
