r"""NumPy backend of :func:`~amber_loc.pgo.solver.solve_pgo` for small, non-differentiable solves.

The same algorithm as :mod:`amber_loc.pgo.solver` (IRLS robust weights, Marquardt-scaled damping
with a floor, Nielsen's update, Cholesky with a lambda raise on failure, the same convergence
tests and bookkeeping, marginal covariances from :math:`H^{-1}`), but on host NumPy arrays: at
batch 1 the torch solver is bound by per-op overhead (about 5 us a kernel), while NumPy ops on
arrays this small cost about 1 us.

Per solve each factor's tensors are converted to NumPy once (in the dtype of ``x0``) and the
flat positions of its rows in a dense whitened Jacobian ``[J | trash | r]`` (B, R, 4M + 2) are
precomputed (the positions never change, so the buffer is never cleared: every iteration writes
the same entries). Per iteration every factor type is linearized by a few vectorized ops,
written into the buffer with one fancy assignment, and one (batched) product gives
:math:`H = J^T J`, :math:`g = J^T r` and :math:`r^T r`. Where numba is installed
(:mod:`amber_loc.pgo.np_gram`) the rows skip the buffer: each row adds its own
:math:`(4A)^2` products to H (``SPARSE_GRAM``), and range rows, the most numerous, are
linearized and added in one compiled pass (float64); at 16 views of 16 robots that takes one
linearization from ~4 ms (torch) to ~1.3 ms (development measurement, line profiler) with the
same results to rounding. The damped systems are factored and solved per problem by LAPACK
``potrf``/``potrs``.

:func:`supports` says whether a problem can run here (CPU tensors and the factor types below);
otherwise the caller uses the torch path.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from scipy.linalg import get_lapack_funcs
from torch import Tensor

from . import np_gram
from .factors import (
    BearingFactor,
    Factor,
    PointFactor,
    PosePrior,
    RangeFactor,
    RelativePositionFactor,
)
from .geometry import TWO_PI
from .joint_prior import JointPrior, add_numpy, host_arrays
from .losses import RobustLoss
from .solver import LMOptions, PGOResult

__all__ = ["solve_numpy", "supports"]

_THREAD_FUNCS: list[tuple[Any, Any]] | None = None


def _openblas_threads() -> list[tuple[Any, Any]]:
    """(get, set) thread-count functions of every loaded OpenBLAS (numpy's and scipy's), found
    once; empty where none is found (other BLAS, other platforms)."""
    global _THREAD_FUNCS
    if _THREAD_FUNCS is not None:
        return _THREAD_FUNCS
    funcs: list[tuple[Any, Any]] = []
    try:
        import ctypes

        with open("/proc/self/maps") as fh:
            paths = sorted({ln.split()[-1] for ln in fh if "openblas" in ln.lower()})
        for path in paths:
            lib = ctypes.CDLL(path)
            for suffix in ("", "64_"):
                for prefix in ("scipy_openblas", "openblas"):
                    get = getattr(lib, f"{prefix}_get_num_threads{suffix}", None)
                    put = getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
                    if get is not None and put is not None:
                        get.restype = ctypes.c_int
                        put.argtypes = [ctypes.c_int]
                        funcs.append((get, put))
                        break
                else:
                    continue
                break
    except (OSError, ValueError):
        funcs = []
    _THREAD_FUNCS = funcs
    return funcs

# rows touching one free pose as per-pose blocks instead of dense rows: measured slower on the
# benchmark (the product saved is smaller than the extra ops), kept off
_SPLIT_SINGLE = False
# H, g from the rows' own entries (np_gram, compiled) instead of one dense product; module
# switch for tests and benchmarks (used only where numba is installed)
SPARSE_GRAM = True
_SUPPORTED = (PosePrior, PointFactor, RangeFactor, BearingFactor, RelativePositionFactor)
_NP_DTYPES = {torch.float32: np.float32, torch.float64: np.float64}


def supports(x0: Tensor, factors: Sequence[Factor]) -> bool:
    """True if :func:`solve_numpy` handles this problem (CPU, float32/64, B >= 1, the factor
    types of :mod:`amber_loc.pgo.factors`; subclasses fall back to torch)."""
    if x0.device.type != "cpu" or x0.dtype not in _NP_DTYPES or x0.shape[0] == 0:
        return False
    return all(type(f) in _SUPPORTED for f in factors)


def _host(t: Tensor, dt: Any) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().numpy(), dtype=dt)


def _offset_terms(off: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``R a = c A1 + s A2 + A3`` and ``d(R a)/dyaw = c A2 - s A1``."""
    z = np.zeros_like(off[..., 0])
    a1 = np.stack((off[..., 0], off[..., 1], z), axis=-1)
    a2 = np.stack((-off[..., 1], off[..., 0], z), axis=-1)
    a3 = np.stack((z, z, off[..., 2]), axis=-1)
    return a1, a2, a3


def _rot_t(c: np.ndarray, s: np.ndarray) -> np.ndarray:
    """R(yaw)^T (..., 3, 3) from c, s (...)."""
    z, o = np.zeros_like(c), np.ones_like(c)
    return np.stack((c, s, z, -s, c, z, z, z, o), axis=-1).reshape(c.shape + (3, 3))


class _Whiten:
    def __init__(self, w: Any, dt: Any) -> None:
        self.diag = None if w.diag is None else _host(w.diag, dt)  # (B, K, d)
        self.full = None if w.full is None else _host(w.full, dt)  # (B, K, d, d)

    def residual(self, e: np.ndarray) -> np.ndarray:
        if self.diag is not None:
            return e * self.diag
        assert self.full is not None
        return np.matmul(self.full, e[..., None])[..., 0]

    def jacobian(self, j: np.ndarray) -> np.ndarray:
        if self.diag is not None:
            return j * self.diag[..., None]
        assert self.full is not None
        return np.matmul(self.full, j)

    def matrix(self) -> np.ndarray:
        if self.diag is not None:
            d = self.diag
            out = np.zeros(d.shape + (d.shape[-1],), dtype=d.dtype)
            idx = np.arange(d.shape[-1])
            out[..., idx, idx] = d
            return out
        assert self.full is not None
        return self.full


def _loss_eval(loss: RobustLoss, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d2 = loss.scale * loss.scale
    if loss.kind == "huber":
        inlier = s <= d2
        root = np.sqrt(np.where(inlier, s.dtype.type(d2), s))
        rho = np.where(inlier, s, 2.0 * loss.scale * root - d2).astype(s.dtype, copy=False)
        return rho, np.where(inlier, s.dtype.type(1.0), loss.scale / root).astype(s.dtype,
                                                                                copy=False)
    t = s / s.dtype.type(d2)
    return (d2 * np.log1p(t)).astype(s.dtype, copy=False), (1.0 / (1.0 + t)).astype(s.dtype,
                                                                                 copy=False)


Lin = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


def _linearizer(f: Factor, dt: Any) -> Lin:
    """``lin(P)``: whitened residual (B, K, d) and Jacobian (B, K, d, A, 4) at gathered poses
    ``P`` (B, K, A, 4) (the world frame is a zero pose)."""
    if isinstance(f, PosePrior):
        mean = _host(f.mean, dt)
        wp = _Whiten(f.whitening, dt)
        jac = wp.matrix()[:, :, :, None, :]
        yaw = np.array([0.0, 0.0, 0.0, 1.0 / TWO_PI], dtype=dt)
        period = np.array([0.0, 0.0, 0.0, TWO_PI], dtype=dt)
        half = dt(0.5)

        def lin_prior(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            e = p[:, :, 0] - mean
            turns = np.floor(half + e * yaw)
            e = e - period * turns
            return wp.residual(e), jac
        return lin_prior
    if isinstance(f, PointFactor):
        meas = _host(f.measured, dt)
        a1, a2, a3 = _offset_terms(_host(f.offset, dt))
        wpt = _Whiten(f.whitening, dt)
        b, k = f.batch_size, f.num_rows
        jac0 = np.zeros((b, k, 3, 4), dtype=dt)
        jac0[..., [0, 1, 2], [0, 1, 2]] = 1.0

        def lin_point(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            q = p[:, :, 0]
            yw = q[..., 3:]
            c, s = np.cos(yw), np.sin(yw)
            w = q[..., :3] + a3 + c * a1 + s * a2
            jac0[..., 3] = c * a2 - s * a1
            r = wpt.residual(w - meas)
            return r, wpt.jacobian(jac0)[:, :, :, None, :]
        return lin_point
    if isinstance(f, RangeFactor):
        raise AssertionError("RangeFactor has its own row writer (_range_rows)")
    if isinstance(f, BearingFactor):
        u = _host(f.measured, dt)
        cam = _host(f.camera, dt)
        t1, t2, t3 = _offset_terms(np.stack((cam, _host(f.target, dt)), axis=2))
        isig = _host(f.inv_sigma, dt)  # (B, K, 1)
        z = np.zeros_like(u[..., 0])
        ucross = np.stack((z, -u[..., 2], u[..., 1], u[..., 2], z, -u[..., 0],
                           -u[..., 1], u[..., 0], z), axis=-1).reshape(u.shape + (3,))
        eye = np.eye(3, dtype=dt)
        cross = f.residual_kind == "cross"

        def lin_bearing(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            yw = p[..., 3:]
            c, s = np.cos(yw), np.sin(yw)
            w = p[..., :3] + t3 + c * t1 + s * t2
            dw = c * t2 - s * t1
            rt = _rot_t(c[:, :, 0, 0], s[:, :, 0, 0])
            vb = np.matmul(rt, (w[:, :, 1] - w[:, :, 0])[..., None])[..., 0]
            n = np.sqrt((vb * vb).sum(-1, keepdims=True))
            ok = n > 1e-12
            n_safe = np.where(ok, n, dt(1.0))
            v = vb / n_safe
            proj = np.where(ok[..., None], (eye - v[..., :, None] * v[..., None, :])
                            / n_safe[..., None], dt(0.0))
            if cross:
                r = np.cross(u, v)
                proj = np.matmul(ucross, proj)
            else:
                r = v - u
            q = vb + cam
            rhs = np.empty(vb.shape[:2] + (3, 5), dtype=dt)
            rhs[..., :3] = rt
            rhs[..., 0, 3], rhs[..., 1, 3], rhs[..., 2, 3] = q[..., 1], -q[..., 0], 0.0
            rhs[..., 4] = np.matmul(rt, dw[:, :, 1][..., None])[..., 0]
            cols = np.matmul(proj, rhs)
            jac = np.empty(vb.shape[:2] + (3, 2, 4), dtype=dt)
            jac[..., 0, :3] = -cols[..., :3]
            jac[..., 0, 3] = cols[..., 3]
            jac[..., 1, :3] = cols[..., :3]
            jac[..., 1, 3] = cols[..., 4]
            return r * isig, jac * isig[..., None, None]
        return lin_bearing
    if isinstance(f, RelativePositionFactor):
        zm = _host(f.measured, dt)
        wr = _Whiten(f.whitening, dt)

        def lin_rel(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            yw = p[:, :, 0, 3]
            rt = _rot_t(np.cos(yw), np.sin(yw))
            v = np.matmul(rt, (p[:, :, 1, :3] - p[:, :, 0, :3])[..., None])[..., 0]
            jac = np.zeros(v.shape[:2] + (3, 8), dtype=dt)
            jac[..., :3] = -rt
            jac[..., 0, 3], jac[..., 1, 3] = v[..., 1], -v[..., 0]
            jac[..., 4:7] = rt
            r = wr.residual(v - zm)
            jac = wr.jacobian(jac)
            return r, jac.reshape(jac.shape[:-1] + (2, 4))
        return lin_rel
    raise NotImplementedError(type(f).__name__)


def _range_consts(f: RangeFactor, dt: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A range factor's per-row constants on the host: the body offsets of both ends (B, 2K,
    3) (end ``a * K + k``), 1 / sigma and -measured / sigma (B, K)."""
    off = np.concatenate((_host(f.a, dt), _host(f.b, dt)), axis=1)
    isig = _host(f.inv_sigma, dt)[..., 0]
    return off, isig, np.ascontiguousarray(-(_host(f.measured, dt) * isig))


def _range_rows(f: RangeFactor, dt: Any) -> Lin:
    """Component-major :class:`RangeFactor` rows: ``rows(p)`` with ``p`` (B, 5, 2K) the
    ``(x, y, z, cos yaw, sin yaw)`` of the pose of each end (end ``a * K + k``) gives the residual
    (B, K, 1) and ``[J_i | J_j | r]`` (B, K, 1, 9)."""
    k = f.num_rows
    off, isig, neg = _range_consts(f, dt)
    a1, a2, a3 = (np.ascontiguousarray(t.transpose(0, 2, 1)) for t in _offset_terms(off))
    a1xy, a2xy = a1[:, :2], a2[:, :2]  # (B, 2, 2K); the yaw derivative has no z
    tiny = dt(np.finfo(dt).tiny)

    def rows(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, s = p[:, 3:4], p[:, 4:5]  # (B, 1, 2K) cos, sin of the ends' yaws
        w = p[:, :3] + a3 + c * a1 + s * a2  # (B, 3, 2K)
        dw = c * a2xy - s * a1xy  # (B, 2, 2K)
        d = w[..., :k] - w[..., k:]  # (B, 3, K)
        dist = np.sqrt(np.maximum((d * d).sum(1), tiny))  # (B, K)
        r = neg + dist * isig
        u = d * (isig / dist)[:, None]
        vals = np.empty((p.shape[0], k, 9), dtype=p.dtype)
        ut = u.transpose(0, 2, 1)
        vals[..., :3] = ut
        np.negative(ut, out=vals[..., 4:7])
        vals[..., 3] = (u[:, :2] * dw[..., :k]).sum(1)
        vals[..., 7] = -(u[:, :2] * dw[..., k:]).sum(1)
        vals[..., 8] = r
        return r[..., None], vals[:, :, None, :]
    return rows


class _NpFactor:
    """One factor's per-solve constants. Rows touching two free poses (and rows touching none)
    are *dense* rows, written into the Jacobian buffer; rows touching exactly one free pose
    (priors, extrinsics, ranges to anchors or fixed poses) are *single* rows, which only feed
    4x4 diagonal blocks: their outer products are summed per pose by a one-hot product instead
    of widening the dense one. The split needs the same free slots in every problem (else every
    row is dense)."""

    def __init__(self, f: Factor, colpose: np.ndarray, m: int, dt: Any) -> None:
        b, k, a, d = f.batch_size, f.num_rows, f.arity, f.dim
        n = 4 * m
        idx = f.indices.detach().cpu().numpy()
        self.idx = np.where(idx < 0, m, idx)  # (B, K, A)
        self.bidx = np.arange(b)[:, None, None]
        self.range: Any = None
        self.lin: Lin | None = None
        # range rows for np_gram.range_gram: end poses, offsets, 1 / sigma, -measured / sigma
        self.fused: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        if isinstance(f, RangeFactor):
            self.range = _range_rows(f, dt)
            end = self.idx.transpose(0, 2, 1).reshape(b, 1, a * k)  # pose of end a * K + k
            if dt is np.float64:  # (float32 stays on the generic rows: numba would promote)
                self.fused = (np.ascontiguousarray(end[:, 0], dtype=np.int64),
                              *_range_consts(f, dt))
            # flat positions in the (B, 5, M + 1) pose table (np.take beats fancy indexing)
            self.take_cm = ((np.arange(b)[:, None, None] * 5 + np.arange(5)[:, None]) * (m + 1)
                            + end).ravel()
        else:
            self.lin = _linearizer(f, dt)
            self.take_x = ((np.arange(b)[:, None, None, None] * (m + 1) + self.idx[..., None]) * 4
                           + np.arange(4)).ravel()  # into the (B, M + 1, 4) poses
        self.weight = _host(f.weight, dt)
        self.loss = f.loss
        self.sqrt_w = None if bool((self.weight == 1).all()) else \
            np.sqrt(self.weight)[:, :, None, None]
        self.shape = (b, k, d, 4 * a)
        cols = colpose[self.bidx, self.idx]  # (B, K, A, 4)
        single = np.zeros(k, dtype=bool)
        free = cols[..., 0] != n if _SPLIT_SINGLE else None  # (B, K, A)
        if free is not None and (b == 1 or bool((free == free[:1]).all())):
            single = free[0].sum(-1) == 1
        self.all_dense = not single.any()
        self.dense_idx = _rows(np.flatnonzero(~single))
        kd = k - int(single.sum())
        self.dense_rows = d * kd
        self.cols = (cols if self.all_dense else cols[:, self.dense_idx]).reshape(
            b, kd, 1, 4 * a)
        # single rows, grouped by their free slot: (slot, rows, one-hot (B, M, rows * d), the
        # columns of [J_slot | r] in J_slot^T [J | r])
        self.singles: list[tuple[int, Any, np.ndarray, np.ndarray]] = []
        if free is not None and single.any():
            slot_all = free[0].argmax(-1)  # (K,)
            for slot in range(a):
                s_idx = np.flatnonzero(single & (slot_all == slot))
                if not s_idx.size:
                    continue
                ks = s_idx.size
                pose = self.idx[:, s_idx, slot]  # (B, Ks)
                onehot = np.zeros((b, m, ks, d), dtype=dt)
                onehot[np.arange(b)[:, None], pose, np.arange(ks)] = 1.0
                pick = np.append(4 * slot + np.arange(4), 4 * a)
                self.singles.append((slot, _rows(s_idx), onehot.reshape(b, m, ks * d), pick))

    def place(self, row0: int, rows_total: int, n: int) -> None:
        """Flat buffer positions of the dense rows, which start at row ``row0``."""
        b, kd = self.cols.shape[0], self.cols.shape[1]
        d, a4 = self.shape[2], self.shape[3]
        w = n + 2
        base = (np.arange(b)[:, None, None, None] * (rows_total * w)
                + (row0 + np.arange(kd * d).reshape(1, kd, d, 1)) * w)  # (B, kd, d, 1)
        flat = np.empty((b, kd, d, a4 + 1), dtype=np.intp)
        np.add(base, self.cols, out=flat[..., :a4])
        np.add(base, n + 1, out=flat[..., a4:])
        self.flat = flat.ravel()

    def values(self, xe: np.ndarray, xe_cm: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
        """The robust cost correction (B,) (None: trivial loss) and the scaled rows ``[J | r]``
        (B, K, d, 4A + 1)."""
        if self.range is not None:
            b = xe_cm.shape[0]
            r, vals = self.range(xe_cm.reshape(-1).take(self.take_cm).reshape(b, 5, -1))
        else:
            assert self.lin is not None
            r, jac = self.lin(xe.reshape(-1).take(self.take_x).reshape(self.idx.shape + (4,)))
            vals = np.concatenate((np.broadcast_to(jac.reshape(self.shape[:3] + (-1,)),
                                                   self.shape), r[..., None]), axis=-1)
        extra = None
        scale: np.ndarray | None = self.sqrt_w
        if not self.loss.is_trivial:
            s = (r * r).sum(-1)
            rho, drho = _loss_eval(self.loss, s)
            wd = self.weight * drho
            pos = wd > 0
            sw = np.where(pos, np.sqrt(np.where(pos, wd, 1.0)), 0.0).astype(r.dtype, copy=False)
            scale = sw[:, :, None, None]
            extra = 0.5 * (self.weight * rho - wd * s).sum(-1)
        if scale is not None:
            vals = vals * scale
        return extra, vals

    def write(self, xe: np.ndarray, xe_cm: np.ndarray, buf: np.ndarray
              ) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """Write the scaled dense rows into ``buf`` (flat); return the robust cost correction
        (B,) and the single rows' per-pose sums of ``J^T [J r]`` (B, M, 20) and ``r^T r``."""
        extra, vals = self.values(xe, xe_cm)
        if self.all_dense:
            buf[self.flat] = vals.ravel()
            return extra, None, None
        if self.dense_rows:
            buf[self.flat] = vals[:, self.dense_idx].ravel()
        b, c = vals.shape[0], vals.shape[-1]
        per_pose = rr = None
        for slot, rows, onehot, pick in self.singles:
            vs = vals[:, rows].reshape(b, -1, c)  # (B, Ks * d, 4A + 1)
            outer = (vs[:, :, 4 * slot:4 * slot + 4, None] * vs[:, :, None, :]).reshape(
                b, vs.shape[1], 4 * c)
            pp = np.matmul(onehot, outer).reshape(b, -1, 4, c)[..., pick]  # (B, M, 4, 5)
            rs = (vs[..., -1] * vs[..., -1]).sum(-1)
            per_pose = pp if per_pose is None else per_pose + pp
            rr = rs if rr is None else rr + rs
        return extra, per_pose, rr


def _rows(idx: np.ndarray) -> Any:
    """``idx`` (sorted row indices) as a slice where they are consecutive (a view, no copy)."""
    if idx.size and idx[-1] - idx[0] + 1 == idx.size:
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


class _NpSystem:
    def __init__(self, b: int, m: int, fixed: np.ndarray, factors: Sequence[Factor],
                 dt: Any) -> None:
        self.b, self.m, self.n = b, m, 4 * m
        n = self.n
        self.dt = dt
        # column of each pose component in the Jacobian buffer (fixed poses, world: trash n)
        colpose = np.where(np.concatenate((fixed, np.ones((b, 1), dtype=bool)), axis=1)[..., None],
                           n, np.arange(4 * (m + 1)).reshape(1, m + 1, 4))
        self.groups = [_NpFactor(f, colpose, m, dt) for f in factors]
        # compiled sparse products (np_gram) where numba is installed and every row is dense
        self.sparse = SPARSE_GRAM and np_gram.COMPILED and all(g.all_dense for g in self.groups)
        if self.sparse:
            self.sparse_cols = [grp.cols.reshape(grp.cols.shape[:2] + (grp.cols.shape[3],))
                                .astype(np.int64) for grp in self.groups]
        total = sum(grp.dense_rows for grp in self.groups)
        row0 = 0
        for grp in self.groups if not self.sparse else ():  # buffer positions (dense product)
            grp.place(row0, total, n)
            row0 += grp.dense_rows
        self.rows = total
        self.buf = np.zeros((b, 0 if self.sparse else total, n + 2), dtype=dt)
        self.buf_flat = self.buf.reshape(-1)
        self.world = np.zeros((b, 1, 4), dtype=dt)
        self.any_range = any(g.range is not None for g in self.groups)
        fix4 = np.repeat(fixed, 4, axis=1)
        self.fixed_diag = np.flatnonzero(fix4.ravel()) if fix4.any() else None
        blk = 4 * np.arange(m)[:, None, None]
        self.block_pos = ((blk + np.arange(4)[:, None]) * n + blk + np.arange(4)).ravel()

    def linearize(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        b, n = self.b, self.n
        xe = np.concatenate((x, self.world), axis=1)
        xe_cm = xe
        if self.any_range:  # component-major (x, y, z, cos yaw, sin yaw) of every pose
            xe_cm = np.empty((b, 5, self.m + 1), dtype=self.dt)
            xe_cm[:, :3] = xe[..., :3].transpose(0, 2, 1)
            np.cos(xe[..., 3], out=xe_cm[:, 3])
            np.sin(xe[..., 3], out=xe_cm[:, 4])
        if self.sparse:
            return self._linearize_sparse(xe, xe_cm)
        extra = per_pose = rr_single = None
        for grp in self.groups:
            e, pp, rs = grp.write(xe, xe_cm, self.buf_flat)
            if e is not None:
                extra = e if extra is None else extra + e
            if pp is not None:
                per_pose = pp if per_pose is None else per_pose + pp
                rr_single = rs if rr_single is None else rr_single + rs
        if self.rows:
            if b == 1:
                j0 = self.buf[0]
                gram = (j0.T @ j0)[None]
            else:  # per problem: J^T J of a 2-D array is one BLAS syrk (batched matmul is not)
                gram = np.stack([jk.T @ jk for jk in self.buf])
            h = np.ascontiguousarray(gram[:, :n, :n])
            g = gram[:, :n, n + 1].copy()
            rr = gram[:, n + 1, n + 1]
        else:
            h = np.zeros((b, n, n), dtype=self.dt)
            g = np.zeros((b, n), dtype=self.dt)
            rr = np.zeros(b, dtype=self.dt)
        if per_pose is not None:
            pp4 = per_pose
            h.reshape(b, n * n)[:, self.block_pos] += pp4[..., :4].reshape(b, 16 * self.m)
            g = g + pp4[..., 4].reshape(b, n)
            rr = rr + rr_single
        return self._finish(h, g, rr, extra)

    def _finish(self, h: np.ndarray, g: np.ndarray, rr: np.ndarray, extra: np.ndarray | None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit diagonal for fixed poses, and the cost from r^T r and the robust correction."""
        if self.fixed_diag is not None:
            bi, vi = np.divmod(self.fixed_diag, self.n)
            h[bi, vi, vi] += 1.0
        cost = 0.5 * rr if extra is None else 0.5 * rr + extra
        return h, g, cost.astype(self.dt, copy=False)

    def _linearize_sparse(self, xe: np.ndarray, xe_cm: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`linearize` with :func:`~amber_loc.pgo.np_gram.gram_rows` instead of the
        dense buffer and its product."""
        b, n = self.b, self.n
        h = np.zeros((b, n, n), dtype=self.dt)
        g = np.zeros((b, n), dtype=self.dt)
        rr = np.zeros(b, dtype=self.dt)
        extra = None
        for grp, cols in zip(self.groups, self.sparse_cols, strict=True):
            e: np.ndarray | None
            if grp.fused is not None:  # linearized and accumulated in one compiled pass
                ends, off, isig, neg = grp.fused
                acc = np.zeros(b, dtype=self.dt)
                np_gram.range_gram(xe_cm, ends, off, isig, neg, grp.weight, grp.loss,
                                   grp.sqrt_w is not None, cols, h, g, rr, acc)
                e = None if grp.loss.is_trivial else acc
            else:
                e, vals = grp.values(xe, xe_cm)
                np_gram.gram_rows(vals, cols, h, g, rr)
            if e is not None:
                extra = e if extra is None else extra + e
        return self._finish(h, g, rr, extra)


def _damped_step(h: np.ndarray, g: np.ndarray, diag: np.ndarray, dmp: np.ndarray, lam: float,
                 init_lambda: float, potrf: Any, potrs: Any) -> tuple[np.ndarray | None, float]:
    """One problem: solve (H + lam D) d' = g (D = ``dmp``, H's diagonal ``diag``). If potrf
    fails, lam is raised to max(10 lam, init_lambda) up to 5 times. Returns (d' or None when
    every factorization failed, the lam used)."""
    n = g.shape[0]
    for attempt in range(6):
        if attempt:
            lam = max(lam * 10.0, init_lambda)
        a = h
        if lam:
            a = h.copy()
            a.flat[::n + 1] = diag + h.dtype.type(lam) * dmp
        c, info = potrf(a, lower=1, clean=0)
        if info == 0:
            return potrs(c, g, lower=1)[0], lam
    return None, lam


def _marginals(h: np.ndarray, fixed: np.ndarray, potrf: Any, potrs: Any, joint: bool = False
               ) -> tuple[np.ndarray, np.ndarray | None]:
    """As :func:`~amber_loc.pgo.solver._marginals`: blocks (B, M, 4, 4) and, with ``joint``,
    the whole inverse (B, 4M, 4M) with fixed rows and columns zeroed."""
    b, n = h.shape[0], h.shape[1]
    m = n // 4
    out = np.empty((b, m, 4, 4), dtype=h.dtype)
    full = np.zeros((b, n, n), dtype=h.dtype) if joint else None
    eye = np.eye(n, dtype=h.dtype)
    for k in range(b):
        c, info = potrf(h[k], lower=1, clean=0)
        if info != 0:  # singular: NaN blocks (fixed poses included)
            out[k] = np.nan
            if full is not None:
                full[k] = np.nan
            continue
        inv = potrs(c, eye, lower=1)[0]
        out[k] = inv.reshape(m, 4, m, 4).diagonal(axis1=0, axis2=2).transpose(2, 0, 1)
        out[k][fixed[k]] = 0.0
        if full is not None:
            free = np.repeat(~fixed[k], 4)
            full[k] = inv * free[:, None] * free[None, :]
    return out, full


def solve_numpy(x0: Tensor, factors: Sequence[Factor], fixed: Tensor,
                options: LMOptions, joint_prior: JointPrior | None = None) -> PGOResult:
    """:func:`~amber_loc.pgo.solver.solve_pgo` (non-differentiable) in NumPy; inputs already
    checked (``fixed`` a (B, M) bool tensor). Results are tensors in ``x0``'s dtype.

    OpenBLAS runs single-threaded during the call (restored afterwards): its threads only add
    synchronization on matrices this small (a 64 x 64 inverse took 30x longer with 2 threads)."""
    funcs = _openblas_threads()
    old = [get() for get, _ in funcs]
    for _, put in funcs:
        put(1)
    try:
        return _solve(x0, factors, fixed, options, joint_prior)
    finally:
        for (_, put), n in zip(funcs, old, strict=True):
            put(n)


def _with_joint_prior(system: _NpSystem, prior: JointPrior | None, fixed: Tensor, dt: Any):
    """``system.linearize``, plus the joint prior's terms when there is one."""
    if prior is None:
        return system.linearize
    mean, info = host_arrays(prior, fixed, dt)

    def linearize(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        h, g, cost = system.linearize(x)
        cost = np.array(cost, dtype=dt)
        add_numpy(x, mean, info, h, g, cost)
        return h, g, cost
    return linearize


def _solve(x0: Tensor, factors: Sequence[Factor], fixed: Tensor,
           options: LMOptions, joint_prior: JointPrior | None = None) -> PGOResult:
    tdt = x0.dtype
    dt = _NP_DTYPES[tdt]
    b, m = int(x0.shape[0]), int(x0.shape[1])
    n = 4 * m
    eps = float(torch.finfo(tdt).eps)
    tol, step_tol = max(options.tol, 4 * eps), max(options.step_tol, 4 * eps)
    lm = options.method == "lm"
    fixed_np = fixed.detach().cpu().numpy().astype(bool)
    potrf, potrs = get_lapack_funcs(("potrf", "potrs"), dtype=dt)
    system = _NpSystem(b, m, fixed_np, list(factors), dt)
    linearize = _with_joint_prior(system, joint_prior, fixed, dt)
    x = _host(x0, dt)
    h, g, lc = linearize(x)
    history = [lc]
    cost = [float(v) for v in lc]
    converged = [not bool((~fixed_np[k]).any()) for k in range(b)]
    if m:
        gmax = np.abs(g).max(1)
        converged = [c or bool(gmax[k] <= options.grad_tol) for k, c in enumerate(converged)]
    active = [not c for c in converged]
    lam = [options.init_lambda if lm else 0.0] * b
    nu = [2.0] * b
    iterations = [0] * b
    lo_lam, hi_lam = options.min_lambda, options.max_lambda
    f64 = np.float64
    for _ in range(options.max_iterations):
        if not any(active):
            break
        diag = np.diagonal(h, axis1=1, axis2=2)
        dmp = np.maximum(diag, np.asarray(options.min_diagonal, dtype=dt))
        delta = np.zeros((b, n), dtype=dt)
        ok = [False] * b
        lam_used = list(lam) if lm else [0.0] * b
        for k in range(b):  # problems no longer active keep a zero step (never accepted)
            if active[k]:
                d_k, lam_used[k] = _damped_step(h[k], g[k], diag[k], dmp[k], lam_used[k],
                                                options.init_lambda, potrf, potrs)
                if d_k is not None:
                    delta[k], ok[k] = d_k, True
        x_new = x - delta.reshape(b, m, 4)
        h_new, g_new, c_new = linearize(x_new)
        accept = [False] * b
        for k in range(b):
            if not active[k]:
                continue
            new_cost = float(c_new[k])
            actual = cost[k] - new_cost
            acc = ok[k] and (actual > 0 if lm else math.isfinite(new_cost))
            accept[k] = acc
            iterations[k] += 1
            d_k = delta[k].astype(f64)
            x_scale = float(np.abs(x[k]).max()) if m else 0.0
            small_step = float(np.abs(d_k).max()) <= step_tol * (x_scale + step_tol)
            small_decrease = acc and actual <= tol * abs(cost[k])
            g_k = (g_new if acc else g)[k]
            small_grad = float(np.abs(g_k).max()) <= options.grad_tol
            if acc:
                cost[k] = new_cost
            if small_step or small_decrease or small_grad:
                converged[k], active[k] = True, False
            if lm:  # Nielsen (as solver._update_lambda); predicted decrease from the old g
                lam_k, nu_k = lam_used[k], nu[k]
                pred = 0.5 * (lam_k * float(dmp[k].astype(f64) @ (d_k * d_k))
                              + float(g[k].astype(f64) @ d_k))
                if acc:
                    rho = actual / pred if pred > 0 else 1.0
                    t = 2.0 * rho - 1.0
                    lam_k, nu_k = lam_k * max(1.0 - t * t * t, 1.0 / 3.0), 2.0
                elif active[k]:
                    lam_k, nu_k = lam_k * nu_k, nu_k * 2.0
                lam[k], nu[k] = min(max(lam_k, lo_lam), hi_lam), nu_k
                if active[k] and not lam[k] < hi_lam:
                    active[k] = False
        if all(accept):
            x, h, g, lc = x_new, h_new, g_new, c_new
        elif any(accept):
            mask = np.array(accept)
            x = np.where(mask[:, None, None], x_new, x)
            h = np.where(mask[:, None, None], h_new, h)
            g = np.where(mask[:, None], g_new, g)
            lc = np.where(mask, c_new, lc)
        history.append(lc)
    # free yaws wrapped to [-pi, pi) (as geometry.wrap_angle)
    yaw = np.remainder(x[..., 3] + math.pi, TWO_PI) - math.pi
    x_out = np.array(x, dtype=dt)
    x_out[..., 3] = np.where(fixed_np, x[..., 3], yaw)
    joint = None
    if options.covariance and m > 0:
        blocks, full = _marginals(h, fixed_np, potrf, potrs, options.joint_covariance)
        cov = torch.from_numpy(blocks).to(tdt)
        joint = None if full is None else torch.from_numpy(full).to(tdt)
    else:
        cov = torch.zeros(b, m, 4, 4, dtype=tdt)
        if options.joint_covariance:
            joint = torch.zeros(b, 4 * m, 4 * m, dtype=tdt)
    return PGOResult(torch.from_numpy(x_out), torch.from_numpy(np.asarray(lc, dtype=dt)).to(tdt),
                     torch.tensor(iterations, dtype=torch.int64),
                     torch.tensor(converged, dtype=torch.bool),
                     cov, torch.from_numpy(np.stack(history).astype(dt, copy=False)).to(tdt),
                     joint)
