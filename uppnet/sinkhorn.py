"""Torch twin of ``uppnet_runtime.sinkhorn.log_sinkhorn``: same signature, same marginals, same
log-space iteration order, differentiable (the learned slack score may be a tensor).

    u <- log mu - logsumexp_j(C_ij + v_j),     v <- log nu - logsumexp_i(C_ij + u_i)

Inside the iterations, masked entries and massless potentials use a large finite negative number
instead of -inf (exp of it is exactly 0, so the values are those of the NumPy version), which keeps
every gradient finite. The result has -inf exactly where the NumPy version has: masked rows and
columns, and a slack row or column without mass. See the runtime module for the marginals.

``grad_iterations`` (a keyword the NumPy version does not need) bounds how many of the final
iterations autograd tracks: the earlier ones run without recording, which leaves the forward
values unchanged and cuts the backward cost and memory of large matrices (truncated
backpropagation through the iterations). None tracks all of them.
"""

from __future__ import annotations

import torch

#: Finite stand-in for -inf inside the iterations.
NEGATIVE = -1e9


def log_sinkhorn(scores: torch.Tensor, slack: float | torch.Tensor, iterations: int,
                 row_mask: torch.Tensor | None = None, col_mask: torch.Tensor | None = None,
                 grad_iterations: int | None = None) -> torch.Tensor:
    """Log assignment matrices of a batch of score matrices, with a slack row and column.

    scores: (B, M, N) float32 or float64. slack: the score z of the appended row and column
        (float or 0-d tensor). iterations: (row, column) normalisation pairs, >= 0.
    row_mask: (B, M) bool, True = real row; None = all valid. col_mask: (B, N) bool likewise.
    grad_iterations: see the module docstring (None = all).
    Returns (B, M+1, N+1) in the dtype of ``scores``: log assignment with the 1/(m+n)
    normalisation removed (a valid row of exp(result) sums to 1); -inf at every entry of a masked
    row or column, and in a slack row or column without mass (no valid columns or rows), as in the
    NumPy version.
    """
    batch, rows, cols = scores.shape
    dtype, device = scores.dtype, scores.device
    if row_mask is None:
        row_mask = torch.ones(batch, rows, dtype=torch.bool, device=device)
    if col_mask is None:
        col_mask = torch.ones(batch, cols, dtype=torch.bool, device=device)
    always = torch.ones(batch, 1, dtype=torch.bool, device=device)
    row_valid = torch.cat([row_mask, always], dim=1)                              # (B, M+1)
    col_valid = torch.cat([col_mask, always], dim=1)                              # (B, N+1)
    entry_valid = row_valid.unsqueeze(2) & col_valid.unsqueeze(1)                 # (B, M+1, N+1)

    slack = slack.to(device=device, dtype=dtype) if isinstance(slack, torch.Tensor) \
        else torch.tensor(float(slack), dtype=dtype, device=device)
    couplings = torch.cat([scores, slack.expand(batch, rows, 1)], dim=2)
    couplings = torch.cat([couplings, slack.expand(batch, 1, cols + 1)], dim=1)
    couplings = torch.where(entry_valid, couplings, torch.full_like(couplings, NEGATIVE))

    valid_rows = row_mask.sum(dim=1).to(dtype)                                    # (B,) m
    valid_cols = col_mask.sum(dim=1).to(dtype)                                    # (B,) n
    total = valid_rows + valid_cols
    log_norm = -torch.log(torch.where(total > 0, total, torch.ones_like(total)))  # (B,)
    fill = torch.full_like(scores[:, :, 0], NEGATIVE)
    log_mu = torch.cat([torch.where(row_mask, log_norm.unsqueeze(1).expand(batch, rows), fill),
                        (torch.log(torch.clamp(valid_cols, min=1.0)) + log_norm).unsqueeze(1)], dim=1)
    fill = torch.full_like(scores[:, 0, :], NEGATIVE)
    log_nu = torch.cat([torch.where(col_mask, log_norm.unsqueeze(1).expand(batch, cols), fill),
                        (torch.log(torch.clamp(valid_rows, min=1.0)) + log_norm).unsqueeze(1)], dim=1)
    row_has_mass = torch.cat([row_mask, (valid_cols > 0).unsqueeze(1)], dim=1)   # (B, M+1)
    col_has_mass = torch.cat([col_mask, (valid_rows > 0).unsqueeze(1)], dim=1)   # (B, N+1)
    row_fill = torch.full_like(log_mu, NEGATIVE)
    col_fill = torch.full_like(log_nu, NEGATIVE)

    def step(u: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        u = torch.where(row_has_mass, log_mu - torch.logsumexp(couplings + v.unsqueeze(1), dim=2),
                        row_fill)
        v = torch.where(col_has_mass, log_nu - torch.logsumexp(couplings + u.unsqueeze(2), dim=1),
                        col_fill)
        return u, v

    u = torch.where(row_has_mass, torch.zeros_like(log_mu), row_fill)
    v = torch.where(col_has_mass, torch.zeros_like(log_nu), col_fill)
    iterations = int(iterations)
    tracked = iterations if grad_iterations is None else min(max(int(grad_iterations), 0), iterations)
    if tracked < iterations:
        with torch.no_grad():
            for _ in range(iterations - tracked):
                u, v = step(u, v)
        u, v = u.detach(), v.detach()
    for _ in range(tracked):
        u, v = step(u, v)

    log_assignment = couplings + u.unsqueeze(2) + v.unsqueeze(1) - log_norm[:, None, None]
    finite = entry_valid & row_has_mass.unsqueeze(2) & col_has_mass.unsqueeze(1)
    return torch.where(finite, log_assignment, torch.full_like(log_assignment, float("-inf")))
