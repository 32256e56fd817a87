"""Log-space Sinkhorn partial assignment with a learnable dustbin (SuperGlue style).

A score matrix ``S`` (B, M, N) between M rows (e.g. priors with identity) and N columns (e.g.
anonymous detections) is augmented with a dustbin row and column holding one scalar score
``alpha``; the (M+1) x (N+1) coupling is normalized in log space so that every valid row and
column carries mass 1 and the dustbins absorb the rest (mass N and M), all scaled by
``1 / (M + N)``. The returned log assignment is shifted back by ``log(M + N)`` so that each
valid row and each valid column of ``exp(log_p)`` sums to 1 (dustbin entry included).

Masks (padding) are handled per batch element: masked rows and columns get zero mass and a
score of :data:`NEG` (finite, so no NaN ever appears, even with empty sets: M = 0 and/or N = 0
rows / columns valid). In the output, masked entries are exactly :data:`NEG`.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["NEG", "log_optimal_transport", "mutual_matches"]

NEG = -1.0e4  # log of "zero mass": exp(NEG) == 0 in float32, finite in all arithmetic


def _marginals(row_mask: torch.Tensor, col_mask: torch.Tensor, dtype: torch.dtype
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Log row masses (B, M+1), log column masses (B, N+1) and ``norm`` = -log(M_b + N_b) (B,)."""
    m = row_mask.sum(1).to(dtype)
    n = col_mask.sum(1).to(dtype)
    norm = -torch.log((m + n).clamp(min=1.0))
    neg = torch.full_like(norm, NEG)
    log_mu = torch.where(row_mask, norm[:, None], torch.tensor(NEG, dtype=dtype))
    log_nu = torch.where(col_mask, norm[:, None], torch.tensor(NEG, dtype=dtype))
    bin_mu = torch.where(n > 0, torch.log(n.clamp(min=1.0)) + norm, neg)
    bin_nu = torch.where(m > 0, torch.log(m.clamp(min=1.0)) + norm, neg)
    return torch.cat([log_mu, bin_mu[:, None]], 1), torch.cat([log_nu, bin_nu[:, None]], 1), norm


def log_optimal_transport(scores: torch.Tensor, alpha: torch.Tensor, iters: int,
                          row_mask: torch.Tensor | None = None,
                          col_mask: torch.Tensor | None = None, tol: float = 0.0
                          ) -> torch.Tensor:
    """Differentiable partial assignment.

    Args:
        scores: (B, M, N) similarity scores (any real values).
        alpha: scalar tensor, the dustbin score (learnable).
        iters: Sinkhorn iterations (>= 0).
        row_mask: (B, M) bool, valid rows (None: all valid).
        col_mask: (B, N) bool, valid columns (None: all valid).
        tol: without gradient only: stop early once every row marginal is within this
            relative error (checked every 10 iterations; 0 = always run ``iters``).

    Returns:
        (B, M+1, N+1) log assignment; last row / column are the dustbins. Valid rows and valid
        columns of its exp sum to 1 (up to the Sinkhorn tolerance; columns exactly after the
        last iteration); masked entries hold :data:`NEG`.
    """
    if scores.dim() != 3:
        raise ValueError(f"scores must be (B, M, N), got shape {tuple(scores.shape)}")
    if iters < 0:
        raise ValueError(f"iters={iters} must be >= 0")
    b, m, n = scores.shape
    dev, dt = scores.device, scores.dtype
    rm = torch.ones((b, m), dtype=torch.bool, device=dev) if row_mask is None else row_mask.bool()
    cm = torch.ones((b, n), dtype=torch.bool, device=dev) if col_mask is None else col_mask.bool()
    a = alpha.to(dt).reshape(1, 1, 1)
    coupling = torch.cat([torch.cat([scores, a.expand(b, m, 1)], 2),
                          a.expand(b, 1, n + 1)], 1)
    full_r = torch.cat([rm, torch.ones((b, 1), dtype=torch.bool, device=dev)], 1)
    full_c = torch.cat([cm, torch.ones((b, 1), dtype=torch.bool, device=dev)], 1)
    valid = full_r[:, :, None] & full_c[:, None, :]
    coupling = torch.where(valid, coupling, torch.tensor(NEG, dtype=dt, device=dev))
    log_mu, log_nu, norm = _marginals(rm, cm, dt)
    if torch.is_grad_enabled() and coupling.requires_grad:
        u, v = _log_iterations(coupling, log_mu, log_nu, iters)
    else:
        u, v = _scaling_iterations(coupling, log_mu, log_nu, iters, tol)
    out = coupling + u[:, :, None] + v[:, None, :] - norm[:, None, None]
    return torch.where(valid, out, torch.tensor(NEG, dtype=dt, device=dev))


def _log_iterations(z: torch.Tensor, log_mu: torch.Tensor, log_nu: torch.Tensor, iters: int
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Log-domain potentials (B, M+1), (B, N+1) (differentiable, training)."""
    u = torch.zeros_like(log_mu)
    v = torch.zeros_like(log_nu)
    for _ in range(iters):
        u = log_mu - torch.logsumexp(z + v[:, None, :], 2)
        v = log_nu - torch.logsumexp(z + u[:, :, None], 1)
    return u, v


def _scaling_iterations(z: torch.Tensor, log_mu: torch.Tensor, log_nu: torch.Tensor,
                        iters: int, tol: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """The same potentials by matrix scaling in float64 (inference: two batched mat-vecs per
    iteration instead of two log-sum-exps; scores are shifted by their maximum, so exp stays
    in range for score spreads up to ~600).

    The iterations run in NumPy on preallocated buffers: the problems are small (tens of rows
    and columns), so the per-operation overhead of torch dominated; float64 throughout, same
    updates, same early-stop test (every 10 iterations), so the potentials agree with the
    torch loop to float64 rounding."""
    if z.device.type != "cpu":
        return _scaling_iterations_torch(z, log_mu, log_nu, iters, tol)
    z64 = z.detach().numpy().astype(np.float64)
    shift = z64.max(axis=(1, 2), keepdims=True)
    kern = np.exp(z64 - shift)
    kern_t = np.ascontiguousarray(kern.transpose(0, 2, 1))
    mu = np.exp(log_mu.detach().numpy().astype(np.float64))[:, :, None]
    nu = np.exp(log_nu.detach().numpy().astype(np.float64))[:, :, None]
    a = np.ones_like(mu)
    c = np.ones_like(nu)
    ka = np.empty_like(mu)  # kern @ c
    kc = np.empty_like(nu)  # kern^T @ a
    tiny = 1e-300
    live = mu > 0
    mu_safe = np.maximum(mu, tiny)
    fresh = False  # ka already holds kern @ c for the current c (from the tolerance test)
    for it in range(iters):
        if not fresh:
            np.matmul(kern, c, out=ka)
        fresh = False
        np.maximum(ka, tiny, out=ka)
        np.divide(mu, ka, out=a)
        np.matmul(kern_t, a, out=kc)
        np.maximum(kc, tiny, out=kc)
        np.divide(nu, kc, out=c)
        if tol > 0 and it % 10 == 9:
            np.matmul(kern, c, out=ka)
            fresh = True
            err = np.where(live, np.abs(a * ka - mu) / mu_safe, 0.0)
            if float(err.max()) <= tol:
                break
    u = np.log(np.maximum(a[:, :, 0], tiny)) - shift[:, :, 0]
    v = np.log(np.maximum(c[:, :, 0], tiny))
    if iters == 0:
        u = np.zeros_like(u)
    return (torch.from_numpy(np.maximum(u, NEG)).to(z.dtype),
            torch.from_numpy(np.maximum(v, NEG)).to(z.dtype))


def _scaling_iterations_torch(z: torch.Tensor, log_mu: torch.Tensor, log_nu: torch.Tensor,
                              iters: int, tol: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_scaling_iterations` in torch (non-CPU tensors)."""
    z64 = z.double()
    shift = z64.amax((1, 2), keepdim=True)
    kern = torch.exp(z64 - shift)
    mu, nu = log_mu.double().exp(), log_nu.double().exp()
    a = torch.ones_like(mu)
    c = torch.ones_like(nu)
    tiny = 1e-300
    live = mu > 0
    for it in range(iters):
        a = mu / (kern @ c[:, :, None])[..., 0].clamp(min=tiny)
        c = nu / (kern.transpose(1, 2) @ a[:, :, None])[..., 0].clamp(min=tiny)
        if tol > 0 and it % 10 == 9:
            rows = a * (kern @ c[:, :, None])[..., 0]
            err = torch.where(live, (rows - mu).abs() / mu.clamp(min=tiny), 0.0)
            if float(err.max()) <= tol:
                break
    u = torch.log(a.clamp(min=tiny)) - shift[:, :, 0]
    v = torch.log(c.clamp(min=tiny))
    if iters == 0:
        u = torch.zeros_like(u)
    return u.clamp(min=NEG).to(z.dtype), v.clamp(min=NEG).to(z.dtype)


def mutual_matches(log_p: torch.Tensor, threshold: float) -> torch.Tensor:
    """Mutual nearest matches of a log assignment.

    Args:
        log_p: (B, M+1, N+1) output of :func:`log_optimal_transport`.
        threshold: a match is kept when mutual and its probability ``exp(log_p) > threshold``.

    Returns:
        (B, M) long, the matched column per row, -1 unmatched (for columns, pass
        ``log_p.transpose(1, 2)``: mutual matches are symmetric).
    """
    core = log_p[:, :-1, :-1]
    b, m, n = core.shape
    if m == 0 or n == 0:
        return torch.full((b, m), -1, dtype=torch.long, device=log_p.device)
    best0 = core.max(2)  # per row
    best1 = core.max(1).indices  # per column
    mutual = torch.gather(best1, 1, best0.indices) == torch.arange(m, device=log_p.device)[None]
    keep = mutual & (best0.values.exp() > threshold)
    return torch.where(keep, best0.indices, torch.full_like(best0.indices, -1))
