"""The outcome of one registration, shared by the torch reference and the ONNX pipelines."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _empty_points() -> np.ndarray:
    return np.zeros((0, 3), dtype=np.float64)


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """What a registration returns.

    Attributes:
        transformation: (4, 4) float64, takes query coordinates into map coordinates
            (map ~= T @ query). The identity when nothing could be estimated.
        registered: True when the evidence passed the decision (the calibrated confidence
            clears the model's threshold; without a calibration, enough RANSAC inliers and a high
            enough inlier ratio; ``uppnet_runtime.verification``, ``uppnet_runtime.pose``).
        reason: one line: why the pair is (not) registered.
        inlier_count: RANSAC inliers of the chosen candidate.
        inlier_ratio: inlier_count / num_correspondences of the chosen candidate (0.0 without one).
        submap_index: index (into the pipeline's submap tiling) of the chosen candidate's submap,
            -1 when no candidate exists.
        num_correspondences: point correspondences that went into the chosen candidate's RANSAC.
        timings: stage name -> seconds (wall clock).
        correspondences: (src (K, 3) float64 query points, dst (K, 3) float64 map points), the
            chosen candidate's final point correspondences.
        confidence: the calibrated P(pose right) in [0, 1] (None for a model without calibration).
        evidence: {"winner": Evidence.to_dict(), "runner_up": ... or None} (empty when the
            pipeline stopped before matching).
        levelling: how far each cloud's frame turned it (``local_frame.levelling_report``:
            "query_turned_deg", "map_turned_deg"; 0.0: left as it is), empty when unknown.
    """

    transformation: np.ndarray
    registered: bool
    reason: str
    inlier_count: int = 0
    inlier_ratio: float = 0.0
    submap_index: int = -1
    num_correspondences: int = 0
    timings: dict = field(default_factory=dict)
    correspondences: tuple = field(default_factory=lambda: (_empty_points(), _empty_points()))
    confidence: float | None = None
    evidence: dict = field(default_factory=dict)
    levelling: dict = field(default_factory=dict)

    def to_json_dict(self) -> dict:
        """A JSON-serialisable summary (the correspondences are counted, not listed)."""
        return {
            "transformation": np.asarray(self.transformation, dtype=np.float64).tolist(),
            "registered": bool(self.registered),
            "reason": str(self.reason),
            "inlier_count": int(self.inlier_count),
            "inlier_ratio": float(self.inlier_ratio),
            "submap_index": int(self.submap_index),
            "num_correspondences": int(self.num_correspondences),
            "confidence": None if self.confidence is None else float(self.confidence),
            "evidence": self.evidence,
            "levelling": {str(name): float(value) for name, value in self.levelling.items()},
            "timings": {str(name): float(seconds) for name, seconds in self.timings.items()},
        }
