r"""Batched Levenberg-Marquardt / Gauss-Newton over the free poses of B pose graphs.

Problem ``b`` has poses :math:`x_b \in \mathbb{R}^{M \times 4}` and cost
:math:`F_b(x) = \tfrac12 \sum_{\text{factors}} \sum_k w_k\,\rho(\|r_k(x)\|^2)`
(:mod:`amber_loc.pgo.factors`, :mod:`amber_loc.pgo.losses`). Each iteration:

1. Linearize every factor (:meth:`~amber_loc.pgo.factors.Factor.packed`); rows are whitened
   and scaled by the IRLS weight :math:`\sqrt{w_k\rho'_k}`. Rows touching two free poses are
   scattered into a dense transposed Jacobian :math:`[\tilde J\ \tilde r]^T` (B, 4M + 2, R2)
   whose extra columns are a *trash* column (Jacobians w.r.t. fixed poses and the world frame,
   dropped) and the residual; one batched product gives their :math:`H = \tilde J^T\tilde J`,
   :math:`g = \tilde J^T \tilde r` and :math:`\tilde r^T \tilde r`. Rows touching one free pose
   (priors, extrinsics, tag-anchor ranges, ranges to fixed robots) only add 4x4 diagonal blocks,
   summed per pose by a one-hot product. Fixed poses have zero rows and columns in :math:`H`;
   an identity block is added there, so their step is 0. With ``M >= 10`` poses
   (:func:`_grid`), the dense product is replaced by a sparse assembly: pair rows are grouped
   by pose pair (per problem where the problems' rows differ, e.g. one view per robot), each
   pair's :math:`[J_i\ J_j]^T[J_i\ J_j\ r]` (8 x 9) is summed over its rows and scattered
   into :math:`H` and :math:`g` (about 72 products per row instead of :math:`(4M + 2)^2`).
2. Damped system (Marquardt scaling with a floor): :math:`(H + \lambda\,\mathrm{diag}(\max(
   \mathrm{diag}\,H, d_{\min})))\,\delta = -g`, solved by batched Cholesky. If a factorization
   fails (not positive definite in floating point) :math:`\lambda` of that problem is raised
   x10 (up to 5 times; Gauss-Newton borrows ``init_lambda`` for that step); if it still fails the
   step is 0 and is rejected.
3. Trial :math:`x' = x + \delta` (yaw is a plain coordinate: every residual is
   :math:`2\pi`-periodic in yaw and the prior wraps its difference, so iterates need no wrapping;
   the returned free yaws are wrapped to :math:`[-\pi, \pi)`). The trial is linearized at once
   (its cost comes with it) and kept for the next iteration if accepted.
4. Accept iff :math:`F(x') < F(x)` (Gauss-Newton: always, when finite). Gain ratio
   :math:`\varrho = (F(x) - F(x'))/(\tfrac12\delta^T(\lambda D\delta - g))`. Nielsen's rule:
   accepted :math:`\lambda \leftarrow \lambda\max(\tfrac13, 1 - (2\varrho - 1)^3),\ \nu = 2`;
   rejected :math:`\lambda \leftarrow \lambda\nu,\ \nu \leftarrow 2\nu`; clamped to
   ``[min_lambda, max_lambda]``.
5. Problem ``b`` converges when an accepted step lowers the cost by at most ``tol`` relative,
   or :math:`\|\delta\|_\infty \le` ``step_tol`` :math:`(\|x\|_\infty +` ``step_tol``:math:`)`, or
   :math:`\|g\|_\infty \le` ``grad_tol``, or it has no free pose; tolerances are floored at a
   few machine epsilons of the dtype. A problem whose :math:`\lambda` reaches ``max_lambda``
   stops, unconverged. Converged and stopped problems are frozen; the loop ends when none is
   active or after ``max_iterations``. This per-problem bookkeeping runs on small host (NumPy)
   arrays, which is cheaper than a dozen more torch ops per iteration; in float32 the floors
   (about 5e-7) usually end a converged problem through the step test.

Covariance: the marginal covariance of each free pose is the 4x4 diagonal block of
:math:`H^{-1}` (the full inverse of the undamped Gauss-Newton Hessian at the returned poses,
restricted to free poses; not the inverse of the diagonal block, which would ignore the
coupling). Fixed poses get zeros; problems whose :math:`H` is singular get NaN blocks.

Performance: per iteration one linearization (about 50 torch kernels for priors plus ranges,
one batched product or the grouped pair assembly), one batched Cholesky factorization and solve,
and NumPy bookkeeping on one host copy;
nothing loops over robots or factors' rows in Python. The arithmetic is tiny, so run it with
``torch.set_num_threads(1)`` on small or shared machines: intra-op threads only add
synchronization (on a loaded 2-core box, 2 threads made a 16-robot solve 5-15x slower).

Gradients: with ``differentiable=True`` the iterations run under autograd and stay in the graph
(unrolled), so a loss on the result differentiates w.r.t. the factors' measurements, means,
sigmas, sqrt-informations and offsets and the initial poses. Accept/reject decisions and
:math:`\lambda` are treated as constants. Otherwise the solve runs under ``torch.no_grad`` and
reuses its Jacobian buffer.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from amber_env.checked import Checked, choice, flag, num

from ._checks import check_finite, check_float, check_shape, check_tensor
from .factors import Factor
from .geometry import wrap_angle
from .joint_prior import JointPrior

__all__ = ["LMOptions", "PGOResult", "solve_pgo", "total_cost"]

Method = Literal["lm", "gauss_newton"]


@dataclass(frozen=True)
class LMOptions(Checked):
    """Solver options (validated; every bad value raises ``ValueError``).

    ``method``: ``"lm"`` (Levenberg-Marquardt) or ``"gauss_newton"`` (lambda = 0, every finite
    step accepted). ``covariance``: compute the marginal covariances (one extra Cholesky and
    inverse); ``joint_covariance``: return the whole inverse too (``PGOResult.joint_covariance``).
    """

    max_iterations: int = num(10, 0, integer=True)
    tol: float = num(1e-8, 0.0, finite=True)
    step_tol: float = num(1e-10, 0.0, finite=True)
    grad_tol: float = num(1e-10, 0.0, finite=True)
    init_lambda: float = num(1e-3, 0.0, lo_open=True, finite=True)
    min_lambda: float = num(1e-12, 0.0, lo_open=True, finite=True)
    max_lambda: float = num(1e12, 0.0, lo_open=True, finite=True)
    min_diagonal: float = num(1e-6, 0.0, lo_open=True, finite=True)
    method: Method = choice("lm", "lm", "gauss_newton")
    covariance: bool = flag(True)
    joint_covariance: bool = flag(False)

    def _check(self) -> None:
        if not self.min_lambda <= self.init_lambda <= self.max_lambda:
            raise ValueError(f"LMOptions.init_lambda={self.init_lambda!r} is not allowed with "
                             f"min_lambda={self.min_lambda!r}, max_lambda={self.max_lambda!r}; "
                             "allowed min_lambda <= init_lambda <= max_lambda")
        if self.joint_covariance and not self.covariance:
            raise ValueError("LMOptions.joint_covariance=True is not allowed with "
                             "covariance=False; allowed only with covariance=True")


@dataclass(frozen=True)
class PGOResult:
    """Solution of a batch of pose graphs.

    Shapes: ``x`` (B, M, 4) with free yaws wrapped to [-pi, pi); ``cost`` (B,) final cost;
    ``iterations`` (B,) int64 iterations each problem ran; ``converged`` (B,) bool;
    ``covariance`` (B, M, 4, 4) marginal covariances (zeros for fixed poses, NaN where H is
    singular, zeros everywhere when not requested); ``cost_history`` (T + 1, B), cost before the
    first and after every iteration run (T <= max_iterations); ``joint_covariance`` (B, 4M, 4M),
    the whole :math:`H^{-1}` (pose major, zero rows and columns for fixed poses, NaN where H is
    singular) with ``LMOptions(joint_covariance=True)``, else None.
    """

    x: Tensor
    cost: Tensor
    iterations: Tensor
    converged: Tensor
    covariance: Tensor
    cost_history: Tensor
    joint_covariance: Tensor | None = None

    def __repr__(self) -> str:
        b = int(self.x.shape[0])
        conv = int(self.converged.sum())
        mean_cost = float(self.cost.mean()) if b else float("nan")
        return (f"PGOResult(batch={b}, poses={int(self.x.shape[1])}, converged={conv}/{b}, "
                f"mean_cost={mean_cost:.6g}, max_iterations={int(self.cost_history.shape[0]) - 1})")


def total_cost(x: Tensor, factors: Sequence[Factor]) -> Tensor:
    """:math:`F(x)` per problem, (B,), for poses ``x`` (B, M, 4)."""
    cost = x.new_zeros(x.shape[0])
    for f in factors:
        cost = cost + f.cost(x)
    return cost


# ----------------------------------------------------------------------------------------------
# Linear system assembly
# ----------------------------------------------------------------------------------------------


@dataclass
class _Group:
    """One factor with its rows ordered ``[pair rows (k2) | single rows (k1)]`` and the
    per-solve constants to place them (see :class:`_System`). Packed columns follow
    :meth:`Factor.packed`: column ``e * K + k``."""

    factor: Factor
    k2: int
    k1: int
    gather_index: Tensor  # (B, 4, arity * K) into the component-major poses + world frame
    pair_cols: Tensor  # (B, 4 * arity + 1, dim * k2) rows of the transposed pair Jacobian
    pair_row0: int
    single_rows: Tensor | None  # (B, 5, dim * k1): free slot's 4 entries + residual (arity 2)
    single_pose: Tensor  # (B, dim * k1) pose of each single column (M: no free pose)
    scale: Tensor | None  # (B, 1, dim * K) sqrt(weight) when not all 1 (trivial loss only)
    grid: tuple[int, int] | None = None  # (p, P): pair rows as a (slot, key) grid, see _grid
    grid_index: Tensor | None = None  # (B, 72 * P) into [H (n * n) | g (n)], flattened


@dataclass
class _Linearization:
    h: Tensor  # (B, n, n) undamped, identity on fixed variables
    g: Tensor  # (B, n), the gradient J^T W r
    cost: Tensor  # (B,)


def _order_rows(f: Factor, is_pair: Tensor) -> tuple[Factor, int]:
    """Reorder rows so each problem's pair rows come first (padding with inactive rows where
    problems differ); returns the factor and the number of pair slots k2."""
    b, k = is_pair.shape
    n_pair = is_pair.sum(1)
    k2 = int(n_pair.max()) if b and k else 0
    if bool(is_pair[:, :k2].all()) and not bool(is_pair[:, k2:].any()):
        return f, k2
    order = torch.argsort((~is_pair).to(torch.int8), dim=1, stable=True)
    k1 = int((k - n_pair).max())
    pos2 = torch.arange(k2, device=order.device).expand(b, k2)
    pos1 = n_pair.unsqueeze(1) + torch.arange(k1, device=order.device)
    pos = torch.cat((pos2, pos1), dim=1)
    valid = torch.cat((pos2 < n_pair.unsqueeze(1), pos1 < k), dim=1)
    index = order.gather(1, pos.clamp(max=k - 1))
    return f.select_rows(index, valid), k2


def _split(t: Tensor, d: int, k: int, k2: int) -> tuple[Tensor, Tensor]:
    """Split packed columns (B, C, d * K) into the pair part (B, C, d * k2) and the single part
    (B, C, d * (K - k2)), each component-major."""
    if k2 == 0 or k2 == k:
        return (t, t[..., :0]) if k2 else (t[..., :0], t)
    if d == 1:
        return t[..., :k2], t[..., k2:]
    v = t.reshape(t.shape[0], t.shape[1], d, k)
    return (v[..., :k2].reshape(t.shape[0], t.shape[1], d * k2),
            v[..., k2:].reshape(t.shape[0], t.shape[1], d * (k - k2)))


_GRID_MIN_POSES = 10  # below, the dense product is cheaper


def _grid(f: Factor, free: Tensor, k2: int) -> tuple[Factor, int, int, Tensor] | None:
    """Pair rows (the first ``k2``, both slots free) of a factor as a grid of keys ``q < P``
    (ordered pose pairs) with ``p`` rows each: the ``t``-th row of key ``q`` is row
    ``q * p + t`` (keys with fewer rows are padded with inactive rows). Returns the factor
    (reordered only where needed: often the given order already is a grid; pair rows first,
    then the single rows) with ``p``, ``P`` and the pose pair of every key (B, P, 2), or None
    when the problems differ or padding would more than double the rows (problems whose rows
    differ, e.g. every robot's own view, get their own keys from :func:`_grid_batched`)."""
    b, k = f.indices.shape[:2]
    if b > 1 and not _same_rows(f, free):
        return None  # (rows that differ per problem: _grid_batched, before _order_rows)
    ij = f.indices[0, :k2]
    key = ij[:, 0] * (int(ij.max()) + 1) + ij[:, 1]
    key_np = key.cpu().numpy()  # host: cheaper for these few small checks
    starts = np.flatnonzero(np.concatenate(([True], key_np[1:] != key_np[:-1])))
    runs = np.diff(np.append(starts, k2))
    if (runs == runs[0]).all() and np.unique(key_np).size == starts.size:
        p0 = int(runs[0])  # already a grid: consecutive equal runs
        return f, p0, int(starts.size), ij[::p0].unsqueeze(0).expand(b, -1, -1)
    uniq, inverse, counts = torch.unique(key, return_inverse=True, return_counts=True)
    q, p = int(uniq.numel()), int(counts.max())
    if p * q > 2 * k2:
        return None
    order = torch.argsort(inverse, stable=True)  # rows of each key, consecutive
    start = torch.cumsum(counts, 0) - counts
    t = torch.arange(p, device=key.device)
    valid = t < counts[:, None]  # (P, p)
    pos = order[torch.where(valid, start[:, None] + t, start[:, None])]  # (P, p) row indices
    index = torch.cat((pos.reshape(-1), torch.arange(k2, k, device=key.device)))
    valid_all = torch.cat((valid.reshape(-1), torch.ones(k - k2, dtype=torch.bool,
                                                          device=key.device)))
    keys = ij[pos[:, 0]].unsqueeze(0).expand(b, -1, -1)
    return f.select_rows(index.expand(b, -1), valid_all.expand(b, -1)), p, q, keys


def _same_rows(f: Factor, free: Tensor) -> bool:
    """Every problem has the rows of the first (indices, free slots, activity)."""
    return bool((f.indices == f.indices[:1]).all()) and bool((free == free[:1]).all()) and \
        bool((f.active == f.active[:1]).all())


def _grid_batched(f: Factor, free: Tensor) -> tuple[Factor, int, int, Tensor] | None:
    """:func:`_order_rows` and :func:`_grid` in one row selection for problems whose rows
    differ: per problem, its active pair rows (both slots free) grouped by key (ordered pose
    pair), ``P`` the most keys and ``p`` the most rows of a key over all problems (missing keys
    and rows are inactive padding, key pose pair (0, 1): their zero contributions change
    nothing; inactive pair rows are dropped, they contribute nothing either), then its single
    rows in order, padded to the most of any problem. Returns the factor, ``p``, ``P`` and the
    keys' pose pairs (B, P, 2), or None where padding would more than double the pair rows.
    Host NumPy, once per solve."""
    b, k = f.indices.shape[:2]
    ind = f.indices.cpu().numpy()
    is_pair = free.all(-1).cpu().numpy()
    use = is_pair & f.active.cpu().numpy()
    n_use = use.sum(1)
    if not n_use.any():
        return None
    big = np.iinfo(np.int64).max
    key = np.where(use, ind[..., 0] * (int(ind.max()) + 1) + ind[..., 1], big)
    order = np.argsort(key, axis=1, kind="stable")
    sk = np.take_along_axis(key, order, 1)
    su = np.take_along_axis(use, order, 1)
    new = su & np.concatenate((np.ones((b, 1), bool), sk[:, 1:] != sk[:, :-1]), axis=1)
    kid = np.cumsum(new, axis=1) - 1
    col = np.arange(k)
    pos_in = col - np.maximum.accumulate(np.where(new, col, 0), axis=1)
    q, p = int(new.sum(1).max()), int(pos_in[su].max()) + 1
    if p * q > 2 * int(n_use.max()):
        return None
    bb, tt = np.nonzero(su)
    index = np.zeros((b, q, p), np.int64)
    valid = np.zeros((b, q, p), bool)
    index[bb, kid[bb, tt], pos_in[bb, tt]] = order[bb, tt]
    valid[bb, kid[bb, tt], pos_in[bb, tt]] = True
    keys = np.zeros((b, q, 2), np.int64)
    keys[..., 1] = 1
    keys[bb, kid[bb, tt]] = ind[bb, order[bb, tt]]
    single = ~is_pair
    n_single = single.sum(1)
    k1 = int(n_single.max())
    s_index = np.argsort(is_pair, axis=1, kind="stable")[:, :k1]  # single rows first, in order
    s_valid = np.arange(k1) < n_single[:, None]
    dev = f.indices.device
    index_all = torch.from_numpy(np.concatenate((index.reshape(b, q * p), s_index), 1)).to(dev)
    valid_all = torch.from_numpy(np.concatenate((valid.reshape(b, q * p), s_valid), 1)).to(dev)
    return f.select_rows(index_all, valid_all), p, q, torch.from_numpy(keys).to(dev)


def _grid_gram(pair: Tensor, d: int, p: int, q: int) -> Tensor:
    r"""Per key of a pair grid ``[J_i | J_j | r]`` (B, 9, d * P * p) (see :func:`_grid`; column
    ``(e * P + q) * p + t``): the sums over its rows of :math:`[J_i\ J_j]^T [J_i\ J_j\ r]`, as
    (B, 72 * P) in the order (8, 9, P), or for B = 1 (one batched product over the keys: fewest
    ops) in the order (P, 8, 9). For B > 1 the rows are first made slot-major (one copy), so
    that the accumulation reads contiguous slices."""
    b = pair.shape[0]
    if b == 1:
        w = pair.reshape(9, d, q, p).permute(2, 0, 1, 3).reshape(q, 9, d * p)
        return torch.bmm(w[:, :8], w.transpose(1, 2)).reshape(1, 72 * q)
    v = pair.reshape(b, 9, d, q, p).transpose(3, 4).contiguous()  # (B, 9, d, p, P)
    acc: Tensor | None = None
    for e in range(d):
        for t in range(p):
            a, c = v[:, :8, None, e, t], v[:, None, :, e, t]
            acc = a * c if acc is None else acc.addcmul_(a, c)
    assert acc is not None
    return acc.reshape(b, 72 * q)


class _System:
    r"""Assembles :math:`H`, :math:`g` and the cost of all factors at poses ``x``.

    Rows touching two free poses (*pair rows*) are scattered into a dense transposed Jacobian
    (B, 4M + 2, R2) (pose columns, a trash column for fixed/world slots, the residual) and reduced
    by one batched product. Rows touching one free pose (priors, extrinsics, tag-anchor ranges,
    ranges to a fixed robot; *single rows*) only feed diagonal blocks: their outer products
    :math:`J^T[J\ r]` are summed per pose by a one-hot matrix product, so the dense product is
    not spent on them. All per-row arithmetic is component-major (rows along the last, contiguous
    dimension), which keeps torch's elementwise kernels vectorized.
    """

    def __init__(self, x0: Tensor, fixed: Tensor, factors: Sequence[Factor],
                 reuse_buffer: bool) -> None:
        b, m = int(x0.shape[0]), int(x0.shape[1])
        self.b, self.m, self.n = b, m, 4 * m
        dev, dt = x0.device, x0.dtype
        fixed_ext = torch.cat((fixed, torch.ones(b, 1, dtype=torch.bool, device=dev)), dim=1)
        self.groups: list[_Group] = []
        pair_rows, poses = 0, []
        for f in factors:
            a, d = f.arity, f.dim
            free = self._free_slots(f, fixed_ext)
            grid = None
            if a == 2 and m >= _GRID_MIN_POSES and b > 1 and not _same_rows(f, free):
                grid = _grid_batched(f, free)  # per problem keys, rows ordered at once
            if grid is None:
                ordered, k2 = _order_rows(f, free.all(-1) if a == 2 else
                                          torch.zeros_like(free[..., 0]))
                if ordered is not f:
                    f, free = ordered, self._free_slots(ordered, fixed_ext)
                grid = _grid(f, free, k2) if a == 2 and k2 and m >= _GRID_MIN_POSES else None
            if grid is not None:
                f, k2 = grid[0], grid[1] * grid[2]
                free = self._free_slots(f, fixed_ext)
            k = f.num_rows
            k1 = k - k2
            idx = torch.where(f.indices < 0, m, f.indices)  # (B, K, A)
            if k2 and grid is None:  # rows of the dense transposed pair Jacobian
                cols = torch.where(free[:, :k2].unsqueeze(-1), 4 * idx[:, :k2].unsqueeze(-1) +
                                   torch.arange(4, device=dev), self.n)  # (B, k2, A, 4)
                cols = torch.cat((cols.reshape(b, k2, 4 * a), torch.full(
                    (b, k2, 1), self.n + 1, dtype=cols.dtype, device=dev)),
                    dim=-1).transpose(1, 2)  # (B, 4A + 1, k2)
                pair_cols = cols.unsqueeze(2).expand(b, 4 * a + 1, d, k2).reshape(
                    b, 4 * a + 1, d * k2).contiguous()
            else:
                pair_cols = torch.zeros(b, 4 * a + 1, 0, dtype=torch.long, device=dev)
            slot = free[:, k2:].long().argmax(-1)  # free slot of single rows (0 if none)
            has = free[:, k2:].any(-1)
            pose = torch.where(has, idx[:, k2:].gather(2, slot.unsqueeze(-1)).squeeze(-1), m)
            single_rows = None
            if a == 2:
                sr = torch.cat((4 * slot.unsqueeze(1) + torch.arange(4, device=dev)[:, None],
                                torch.full((b, 1, k1), 8, dtype=torch.long, device=dev)), dim=1)
                single_rows = sr.unsqueeze(2).expand(b, 5, d, k1).reshape(b, 5, d * k1)
            single_pose = pose.unsqueeze(1).expand(b, d, k1).reshape(b, d * k1)
            scale = None
            if f.loss.is_trivial and not bool((f.weight == 1).all()):
                scale = torch.sqrt(f.weight).repeat(1, d).unsqueeze(1)
            gather_index = idx.transpose(1, 2).reshape(b, 1, a * k).expand(b, 4, a * k)
            group = _Group(f, k2, k1, gather_index, pair_cols, pair_rows, single_rows,
                           single_pose, scale)
            if grid is not None:
                p, q, keys = grid[1], grid[2], grid[3]
                i, j = keys[..., 0], keys[..., 1]  # (B, P); key q: the rows q * p + t, t < p
                comp = torch.arange(4, device=dev)[:, None]
                rows = torch.cat((4 * i[:, None] + comp, 4 * j[:, None] + comp), 1)  # (B, 8, P)
                cols = torch.cat((rows, torch.full((b, 1, q), -1, dtype=rows.dtype, device=dev)),
                                 1)
                flat = torch.where(cols[:, None] >= 0, rows[:, :, None] * self.n + cols[:, None],
                                   self.n * self.n + rows[:, :, None])  # (B, 8, 9, P)
                if b == 1:
                    flat = flat.permute(0, 3, 1, 2)  # the order of _grid_gram for B = 1
                group.grid, group.grid_index = (p, q), flat.reshape(b, 72 * q).contiguous()
            else:
                pair_rows += k2 * d
            self.groups.append(group)
            poses.append(single_pose)
        self.pair_rows = pair_rows
        single_pose_all = torch.cat(poses, 1) if poses else \
            torch.zeros(b, 0, dtype=torch.long, device=dev)
        self.single_count = int(single_pose_all.shape[1])
        self.onehot = torch.zeros(b, self.single_count, m + 1, dtype=dt, device=dev).scatter_(
            2, single_pose_all.unsqueeze(-1), 1.0)
        self.fixed_eye = torch.diag_embed(fixed.to(dt).repeat_interleave(4, dim=1)) \
            if bool(fixed.any()) else None
        self.world = x0.new_zeros(b, 1, 4)
        self.buffer = x0.new_zeros(b, self.n + 2, pair_rows) if reuse_buffer and pair_rows \
            else None

    @staticmethod
    def _free_slots(f: Factor, fixed_ext: Tensor) -> Tensor:
        """(B, K, arity) bool: slot touches a free pose (world frame and fixed poses do not)."""
        b, k, a = f.indices.shape
        m = fixed_ext.shape[1] - 1
        idx = torch.where(f.indices < 0, m, f.indices).reshape(b, k * a)
        return ~fixed_ext.gather(1, idx).reshape(b, k, a)

    def linearize(self, x: Tensor) -> _Linearization:
        b, m, n = self.b, self.m, self.n
        x_cm = torch.cat((x, self.world), dim=1).transpose(1, 2).contiguous()  # (B, 4, M+1)
        jt = None
        if self.pair_rows:
            jt = self.buffer if self.buffer is not None else \
                x.new_zeros(b, n + 2, self.pair_rows)
        singles: list[Tensor] = []
        extra: Tensor | None = None
        hg: Tensor | None = None
        rr_grid: Tensor | None = None
        for grp in self.groups:
            f = grp.factor
            k, d = f.num_rows, f.dim
            src = f.packed_poses(x_cm, grp.gather_index)  # (B, 4A + 1, d * K)
            scale = grp.scale
            if not f.loss.is_trivial:
                s = src[:, -1].reshape(b, d, k).square().sum(1)
                rho, drho = f.loss.evaluate(s)
                wd = f.weight * drho
                pos = wd > 0
                sw = torch.where(pos, torch.sqrt(torch.where(pos, wd, 1.0)), 0.0)
                scale = sw.repeat(1, d).unsqueeze(1)
                term = 0.5 * (f.weight * rho - wd * s).sum(-1)
                extra = term if extra is None else extra + term
            if scale is not None:
                src = src * scale
            pair, single = _split(src, d, k, grp.k2)
            if grp.grid is not None:
                p, q = grp.grid
                if hg is None:
                    hg = x.new_zeros(b, n * n + n)
                assert grp.grid_index is not None
                hg.scatter_add_(1, grp.grid_index, _grid_gram(pair, d, p, q))
                grid_rr = pair[:, 8].square().sum(-1)
                rr_grid = grid_rr if rr_grid is None else rr_grid + grid_rr
            elif grp.k2:
                assert jt is not None
                jt.narrow(2, grp.pair_row0, grp.k2 * d).scatter_(1, grp.pair_cols, pair)
            if grp.k1:
                singles.append(single if grp.single_rows is None else
                               single.gather(1, grp.single_rows))
        if jt is not None:
            gram = torch.bmm(jt, jt.transpose(1, 2))
            h, g, rr = gram[:, :n, :n], gram[:, :n, n + 1], gram[:, n + 1, n + 1]
            if hg is not None:
                h = h + hg[:, :n * n].view(b, n, n)
                g = g + hg[:, n * n:]
        elif hg is not None:
            h, g = hg[:, :n * n].view(b, n, n), hg[:, n * n:]
            rr = x.new_zeros(b)
        else:
            h, g, rr = x.new_zeros(b, n, n), x.new_zeros(b, n), x.new_zeros(b)
        if rr_grid is not None:
            rr = rr + rr_grid
        if singles:
            s_all = torch.cat(singles, dim=2) if len(singles) > 1 else singles[0]  # (B, 5, S)
            outer = (s_all[:, :4, None, :] * s_all[:, None, :, :]).reshape(b, 20, self.single_count)
            per_pose = torch.bmm(outer, self.onehot).reshape(b, 4, 5, m + 1)
            if m:
                h.reshape(b, m, 4, m, 4).diagonal(dim1=1, dim2=3).add_(per_pose[:, :, :4, :m])
                g = g + per_pose[:, :, 4, :m].transpose(1, 2).reshape(b, n)
            rr = rr + s_all[:, 4].square().sum(-1)
        if self.fixed_eye is not None:
            h = h + self.fixed_eye
        cost = 0.5 * rr if extra is None else 0.5 * rr + extra
        return _Linearization(h, g, cost)


# ----------------------------------------------------------------------------------------------
# Solver
# ----------------------------------------------------------------------------------------------


def _check_inputs(x0: Tensor, fixed: Tensor | None, factors: Sequence[Factor],
                  options: LMOptions) -> Tensor:
    check_tensor("x0", x0)
    check_float("x0", x0)
    if x0.dim() != 3 or x0.shape[-1] != 4:
        raise ValueError(f"x0 has shape {tuple(x0.shape)}; expected (B, M, 4) poses "
                         "(x, y, z, yaw)")
    check_finite("x0", x0)
    b, m = int(x0.shape[0]), int(x0.shape[1])
    if fixed is None:
        fixed = torch.zeros(b, m, dtype=torch.bool, device=x0.device)
    check_tensor("fixed", fixed)
    if fixed.dtype != torch.bool:
        raise ValueError(f"fixed has dtype {fixed.dtype}; expected torch.bool")
    check_shape("fixed", fixed, (b, m))
    if not isinstance(options, LMOptions):
        raise ValueError(f"options must be an LMOptions; got {type(options).__name__}")
    for n, f in enumerate(factors):
        if not isinstance(f, Factor):
            raise ValueError(f"factors[{n}] is a {type(f).__name__}; expected a Factor")
        if f.batch_size != b:
            raise ValueError(f"factors[{n}] ({type(f).__name__}) has batch size {f.batch_size}; "
                             f"x0 has {b}")
        if f.dtype != x0.dtype:
            raise ValueError(f"factors[{n}] ({type(f).__name__}) has dtype {f.dtype}; x0 has "
                             f"{x0.dtype}")
        top = f.max_index()
        if top >= m:
            raise ValueError(f"factors[{n}] ({type(f).__name__}) uses pose index {top}; x0 has "
                             f"M = {m} poses (indices 0..{m - 1}, or -1 for the world frame)")
    return fixed


def _np(t: Tensor) -> np.ndarray:
    """Host float64 view/copy of a small bookkeeping tensor."""
    t = t.detach()
    if t.device.type != "cpu":
        t = t.cpu()
    return t.numpy().astype(np.float64, copy=False)


def _damped_step(lin: _Linearization, lam: np.ndarray, options: LMOptions
                 ) -> tuple[Tensor, Tensor, np.ndarray]:
    """Solve :math:`(H + \\lambda D)\\,\\delta' = g` (the step is :math:`-\\delta'`).

    Returns (delta', D, ok); ``lam`` is raised in place for problems whose factorization failed.
    """
    h = lin.h
    diag = h.diagonal(dim1=1, dim2=2)
    dmp = diag.clamp_min(options.min_diagonal)

    def damped(lam_: np.ndarray) -> Tensor:
        if not lam_.any():
            return h
        lam_t = torch.from_numpy(lam_).to(dtype=h.dtype, device=h.device).unsqueeze(-1)
        return torch.diagonal_scatter(h, torch.addcmul(diag, lam_t, dmp), 0, 1, 2)

    chol, info = torch.linalg.cholesky_ex(damped(lam))
    ok = info.cpu().numpy() == 0
    if not ok.all():
        with torch.no_grad():
            for _ in range(5):
                bad = ~ok
                lam[bad] = np.maximum(lam[bad] * 10.0, options.init_lambda)
                ok = torch.linalg.cholesky_ex(damped(lam))[1].cpu().numpy() == 0
                if ok.all():
                    break
        ok_t = torch.from_numpy(ok).to(h.device)
        eye = torch.eye(h.shape[-1], dtype=h.dtype, device=h.device)
        chol = torch.linalg.cholesky_ex(torch.where(ok_t[:, None, None], damped(lam), eye))[0]
        delta = torch.cholesky_solve(lin.g.unsqueeze(-1), chol).squeeze(-1)
        return torch.where(ok_t.unsqueeze(-1), delta, 0.0), dmp, ok
    return torch.cholesky_solve(lin.g.unsqueeze(-1), chol).squeeze(-1), dmp, ok


def _select(mask: Tensor, new: _Linearization, old: _Linearization) -> _Linearization:
    return _Linearization(torch.where(mask[:, None, None], new.h, old.h),
                          torch.where(mask[:, None], new.g, old.g),
                          torch.where(mask, new.cost, old.cost))


def _marginals(h: Tensor, fixed: Tensor, joint: bool = False) -> tuple[Tensor, Tensor | None]:
    """Diagonal 4x4 blocks of :math:`H^{-1}` (B, M, 4, 4); zeros for fixed, NaN if singular;
    with ``joint`` also the whole inverse (B, 4M, 4M), fixed rows and columns zeroed."""
    b, n = h.shape[0], h.shape[1]
    m = n // 4
    chol, info = torch.linalg.cholesky_ex(h)
    ok = info == 0
    if not bool(ok.all()):
        eye = torch.eye(n, dtype=h.dtype, device=h.device)
        chol = torch.linalg.cholesky_ex(torch.where(ok[:, None, None], h, eye))[0]
    inv = torch.cholesky_inverse(chol)
    blocks = inv.reshape(b, m, 4, m, 4).diagonal(dim1=1, dim2=3).permute(0, 3, 1, 2)
    blocks = torch.where(fixed[:, :, None, None], 0.0, blocks)
    blocks = torch.where(ok[:, None, None, None], blocks, float("nan"))
    if not joint:
        return blocks, None
    free = (~fixed).to(h.dtype).repeat_interleave(4, dim=1)
    full = inv * free[:, :, None] * free[:, None, :]
    return blocks, torch.where(ok[:, None, None], full, float("nan"))


def _wrap_free(x: Tensor, fixed: Tensor) -> Tensor:
    wrapped = torch.cat((x[..., :3], wrap_angle(x[..., 3:])), dim=-1)
    return torch.where(fixed.unsqueeze(-1), x, wrapped)


NUMPY_MAX_BATCH = 4
NUMPY_MAX_BATCH_SPARSE = 4096
NUMPY_DTYPES = (torch.float32, torch.float64)
"""Non-differentiable CPU solves of at most :func:`numpy_max_batch` problems in one of
``NUMPY_DTYPES`` run on the NumPy backend (:mod:`amber_loc.pgo.np_backend`: the same algorithm,
2-3x faster at B = 1 where torch's per-op overhead dominates). With its dense Gram product it is
about even with torch at B = 4 and 16 robots, so larger batches go to torch
(``NUMPY_MAX_BATCH``); where numba is installed its sparse products with fused range rows
(:mod:`amber_loc.pgo.np_gram`, float64) make it faster at every batch size measured (16 views
of 16 robots: 2.3x the torch solve), and float64 batches up to ``NUMPY_MAX_BATCH_SPARSE`` go
there (float32 ones, without the fused rows, were about even with torch at B = 64). Near the
float64 noise floor (tight tolerances) the backends' last steps differ by summation-order
rounding (~1.5e-9 in poses), so a NumPy solve and a torch solve of the same problem agree to
~1e-8, not bit for bit."""


def numpy_max_batch(dtype: torch.dtype = torch.float64) -> int:
    """The largest batch of ``dtype`` a non-differentiable CPU solve sends to the NumPy
    backend."""
    from . import np_backend, np_gram  # (np_backend imports this module)

    sparse = np_gram.COMPILED and np_backend.SPARSE_GRAM and dtype == torch.float64
    return NUMPY_MAX_BATCH_SPARSE if sparse else NUMPY_MAX_BATCH


def solve_pgo(x0: Tensor, factors: Sequence[Factor], fixed: Tensor | None = None,
              options: LMOptions | None = None, differentiable: bool = False,
              joint_prior: JointPrior | None = None) -> PGOResult:
    """Minimize the factors' cost over the free poses of every problem (see module doc).

    Shapes: ``x0`` (B, M, 4) initial poses (finite); ``fixed`` (B, M) bool, True = held constant
    (None: all free); every factor has batch size B and the dtype of ``x0``; ``joint_prior``
    (:class:`~amber_loc.pgo.joint_prior.JointPrior`) adds a dense Gaussian prior on poses
    ``0 .. K-1``.
    """
    options = options if options is not None else LMOptions()
    fixed = _check_inputs(x0, fixed, list(factors), options)
    _check_joint_prior(joint_prior, x0)
    if not differentiable and x0.dtype in NUMPY_DTYPES and \
            int(x0.shape[0]) <= numpy_max_batch(x0.dtype):
        from . import np_backend  # (imports this module)

        if np_backend.supports(x0, factors):  # small CPU solves: NumPy has less per-op overhead
            return np_backend.solve_numpy(x0, list(factors), fixed, options, joint_prior)
    grad_mode = torch.enable_grad() if differentiable else torch.no_grad()
    with grad_mode:
        return _solve(x0, list(factors), fixed, options, differentiable, joint_prior)


def _check_joint_prior(prior: JointPrior | None, x0: Tensor) -> None:
    if prior is None:
        return
    if not isinstance(prior, JointPrior):
        raise ValueError(f"joint_prior must be a JointPrior or None; got {type(prior).__name__}")
    if prior.batch_size != int(x0.shape[0]) or prior.mean.dtype != x0.dtype:
        raise ValueError(f"joint_prior has batch {prior.batch_size} and dtype {prior.mean.dtype};"
                         f" x0 has {int(x0.shape[0])} and {x0.dtype}")
    if prior.num_poses > int(x0.shape[1]):
        raise ValueError(f"joint_prior covers {prior.num_poses} poses; x0 has only "
                         f"{int(x0.shape[1])}")


def _with_joint_prior(system: _System, prior: JointPrior | None, fixed: Tensor):
    """``system.linearize``, plus the joint prior's terms when there is one."""
    if prior is None:
        return system.linearize
    info = prior.masked(fixed)

    def linearize(x: Tensor) -> _Linearization:
        lin = system.linearize(x)
        return _Linearization(*prior.add_to(x, info, lin.h, lin.g, lin.cost))
    return linearize


def _solve(x0: Tensor, factors: list[Factor], fixed: Tensor, options: LMOptions,
           differentiable: bool, joint_prior: JointPrior | None = None) -> PGOResult:
    b, m = int(x0.shape[0]), int(x0.shape[1])
    dev = x0.device
    eps = float(torch.finfo(x0.dtype).eps)
    tol, step_tol = max(options.tol, 4 * eps), max(options.step_tol, 4 * eps)
    lm = options.method == "lm"
    system = _System(x0, fixed, factors, reuse_buffer=not differentiable)
    linearize = _with_joint_prior(system, joint_prior, fixed)
    x = x0
    lin = linearize(x)
    history = [lin.cost]
    cost = _np(lin.cost).copy()
    converged = ~(~fixed).any(dim=1).cpu().numpy()
    if m:
        converged |= np.abs(_np(lin.g)).max(1) <= options.grad_tol
    active = ~converged
    lam = np.full(b, options.init_lambda if lm else 0.0)
    nu = np.full(b, 2.0)
    iterations = np.zeros(b, dtype=np.int64)
    for _ in range(options.max_iterations):
        if not active.any():
            break
        lam_used = lam.copy() if lm else np.zeros(b)
        delta, dmp, ok = _damped_step(lin, lam_used, options)
        x_new = x - delta.reshape(b, m, 4)
        new = linearize(x_new)
        n = 4 * m  # one host copy of everything the bookkeeping reads
        host = _np(torch.cat([t.detach().reshape(b, -1) for t in (
            new.cost, delta, x, dmp, lin.g, new.g)], dim=1))
        new_cost, d_np = host[:, 0], host[:, 1:1 + n]
        x_np, dmp_np = host[:, 1 + n:1 + 2 * n], host[:, 1 + 2 * n:1 + 3 * n]
        g_old, g_new = host[:, 1 + 3 * n:1 + 4 * n], host[:, 1 + 4 * n:]
        actual = cost - new_cost
        if lm:
            accept = ok & active & (actual > 0)
        else:
            accept = ok & active & np.isfinite(new_cost)
        iterations += active
        x_scale = np.abs(x_np).max(1, initial=0.0)
        small_step = np.abs(d_np).max(1) <= step_tol * (x_scale + step_tol)
        small_decrease = accept & (actual <= tol * np.abs(cost))
        if lm:  # predicted decrease 0.5 d'(lambda D d' + g), from the old g
            pred = 0.5 * (lam_used * (dmp_np * d_np * d_np).sum(1) + (g_old * d_np).sum(1))
        if accept.all():
            x, lin = x_new, new
        elif accept.any() and not differentiable:  # overwrite the (fresh) trial's rejects
            rej = torch.from_numpy(np.flatnonzero(~accept)).to(dev)
            x_new[rej], new.h[rej], new.g[rej], new.cost[rej] = \
                x[rej], lin.h[rej], lin.g[rej], lin.cost[rej]
            x, lin = x_new, new
        elif accept.any():
            mask = torch.from_numpy(accept).to(dev)
            x = torch.where(mask[:, None, None], x_new, x)
            lin = _select(mask, new, lin)
        cost = np.where(accept, new_cost, cost)
        small_grad = np.abs(np.where(accept[:, None], g_new, g_old)).max(
            1, initial=0.0) <= options.grad_tol
        converged |= active & (small_step | small_decrease | small_grad)
        active &= ~converged
        if lm:
            lam, nu = _update_lambda(lam_used, nu, accept, active, actual, pred, options)
            active &= lam < options.max_lambda
        history.append(lin.cost)
    x_out = _wrap_free(x, fixed)
    joint = None
    if options.covariance and m > 0:
        cov, joint = _marginals(lin.h, fixed, options.joint_covariance)
    else:
        cov = x0.new_zeros(b, m, 4, 4)
        if options.joint_covariance:
            joint = x0.new_zeros(b, 4 * m, 4 * m)
    return PGOResult(x_out, lin.cost, torch.from_numpy(iterations).to(dev),
                     torch.from_numpy(converged).to(dev), cov, torch.stack(history), joint)


def _update_lambda(lam: np.ndarray, nu: np.ndarray, accept: np.ndarray, active: np.ndarray,
                   actual: np.ndarray, pred: np.ndarray, options: LMOptions
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Nielsen's damping update (see module doc)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        rho = np.where(pred > 0, actual / np.where(pred > 0, pred, 1.0), 1.0)
    shrink = np.maximum(1.0 - (2.0 * rho - 1.0) ** 3, 1.0 / 3.0)
    lam_new = np.where(accept, lam * shrink, np.where(active, lam * nu, lam))
    nu_new = np.where(accept, 2.0, np.where(active, nu * 2.0, nu))
    return np.clip(lam_new, options.min_lambda, options.max_lambda), nu_new
