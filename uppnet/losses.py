"""The three matching losses (paper Sec. 3.6 and appendix "Loss").

All three have the form of the appendix,

    L = - sum_{i,j} Zhat(i, j) log Zbar(i, j) / sum_{i,j} Zhat(i, j),

with Zbar the Sinkhorn assignment (slack row and column included) and Zhat the ground truth
(``uppnet.sample`` builds every Zhat):

* L_p, point level, on the sampled patch pairs (one sum over all of them): Zhat binary,
  Zhat(a, b) = 1 when |x_a - T y_b| < point_positive_radius; a real row (column) without any
  positive gets 1 in the slack column (row), as CoFiNet / GeoTransformer do.
* L_g, super point level, on the ground-truth best submap (rows = its super points, columns = the
  query's): Zhat_g(i', j') = min(r(i', j'), r(j', i')), slack column 1 - r(i'), slack row
  1 - r(j'), the overlap ratios of the appendix (groups = full nearest-super-point groups,
  distance tau_g = overlap_threshold); r(j') is measured against the submap's points.
* L_s, submap level, "calculated in a similar way": the same construction with the submaps as the
  rows and the whole query as the single column. Scores -beta d^GD_s (``SubmapProposal.scores``),
  a learned slack z_s, log Sinkhorn on the (S+1) x 2 matrix, and
      Zhat_s(s, query) = min(r(S_s, Y), r(Y, S_s)),   Zhat_s(s, slack) = 1 - r(S_s, Y),
      Zhat_s(slack, query) = 1 - r(Y),               Zhat_s(slack, slack) = 0,
  where r(S_s, Y) is the fraction of the submap's points with a transformed query point within
  tau_g, r(Y, S_s) the fraction of the query's points with a submap point within tau_g, and r(Y)
  the fraction of the query's points with any map point within tau_g. The submaps are the ones
  the training step sends through the attention (the best one plus random others).

The total is L = L_s + lambda_g L_g + lambda_p L_p.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class LossTerms:
    """total, submap (L_s), super_point (L_g), point (L_p): 0-d float tensors."""

    total: torch.Tensor
    submap: torch.Tensor
    super_point: torch.Tensor
    point: torch.Tensor

    def as_floats(self) -> dict[str, float]:
        return {"total": float(self.total.detach()), "submap": float(self.submap.detach()),
                "super_point": float(self.super_point.detach()), "point": float(self.point.detach())}


def soft_label_nll(log_assignment: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """-sum(labels * log_assignment) / sum(labels).

    log_assignment: (..., M+1, N+1) from ``uppnet.sinkhorn.log_sinkhorn`` (-inf where masked).
    labels: same shape, >= 0, zero wherever log_assignment is -inf.
    Returns a 0-d tensor; 0 (still attached to the graph) when the labels sum to 0.
    """
    masked = torch.isneginf(log_assignment)  # only -inf is excluded: a NaN still shows
    safe = torch.where(masked, torch.zeros_like(log_assignment), log_assignment)
    weights = torch.where(masked, torch.zeros_like(labels), labels)
    total = weights.sum()
    return -(weights * safe).sum() / torch.clamp(total, min=torch.finfo(safe.dtype).tiny)
