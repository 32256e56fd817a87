r"""Sparse Gauss-Newton products of whitened factor rows for the NumPy backend.

Each factor row touches at most ``A`` poses; its whitened values ``[J | r]`` occupy ``4A``
columns of the system (one per pose component; fixed poses and the world frame map to a column
``>= n``, which is dropped) and the residual. :func:`gram_rows` adds, per problem,

.. math:: H \mathrel{+}= \sum_k J_k^T J_k,\qquad g \mathrel{+}= \sum_k J_k^T r_k,\qquad
          \rho \mathrel{+}= \sum_k r_k^T r_k

touching only the ``(4A)^2`` entries each row reaches, instead of one dense product of the
whole (rows x 4M) Jacobian (which at 16 views of 16 robots spends most of its flops on zeros).
Compiled with numba where it is installed (:data:`COMPILED`); otherwise the same loops would be
slow Python, so :mod:`amber_loc.pgo.np_backend` keeps its dense product then. The sums are
those of the dense product in another order: results agree to rounding (~1e-15 relative).

Shapes: ``vals`` (B, K, d, C + 1) with C = 4A (the last entry the residual), ``cols`` (B, K, C)
integer columns, ``h`` (B, n, n), ``g`` (B, n), ``rr`` (B,), all accumulated in place.

Also here: :func:`range_gram`, range rows (the most numerous) linearized, robust-weighted and
accumulated in one pass, and :func:`row_blocks`, per-row 4x4 blocks summed per index in row
order (EGAT's Gauss-Newton input hint, :mod:`amber_loc.nn.egat_graph`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["gram_rows", "range_gram", "row_blocks", "COMPILED", "jit"]


def _add_row(vals: np.ndarray, cols: np.ndarray, b: int, k: int, h: np.ndarray,
             g: np.ndarray) -> float:
    """One row ``vals`` (C + 1,) at columns ``cols[b, k]`` (C,) into problem ``b`` of ``h``
    and ``g``; returns its r^2."""
    c_n, n = cols.shape[2], h.shape[1]
    res = vals[c_n]
    for p in range(c_n):
        ip = cols[b, k, p]
        if ip >= n:
            continue
        vp = vals[p]
        g[b, ip] += vp * res
        for q in range(c_n):
            iq = cols[b, k, q]
            if iq < n:
                h[b, ip, iq] += vp * vals[q]
    return res * res


def _gram_rows(vals: np.ndarray, cols: np.ndarray, h: np.ndarray, g: np.ndarray,
               rr: np.ndarray) -> None:  # pragma: no cover - compiled (tested via py_func)
    b_n, k_n, d_n = vals.shape[:3]
    for b in range(b_n):
        for k in range(k_n):
            for e in range(d_n):
                rr[b] += _add_row(vals[b, k, e], cols, b, k, h, g)


def _range_gram(pose: np.ndarray, ends: np.ndarray, off: np.ndarray, isig: np.ndarray,
                neg: np.ndarray, weight: np.ndarray, kind: int, scale: float, use_w: bool,
                tiny: float, cols: np.ndarray, h: np.ndarray, g: np.ndarray, rr: np.ndarray,
                extra: np.ndarray) -> None:  # pragma: no cover - compiled (tested via py_func)
    b_n, k2 = ends.shape
    k_n = k2 // 2
    vals = np.empty(9, dtype=h.dtype)
    dwx = np.empty(2, dtype=h.dtype)
    dwy = np.empty(2, dtype=h.dtype)
    wx = np.empty(2, dtype=h.dtype)
    wy = np.empty(2, dtype=h.dtype)
    wz = np.empty(2, dtype=h.dtype)
    d2 = scale * scale
    for b in range(b_n):
        for k in range(k_n):
            for end in range(2):  # world point and yaw derivative of each end
                e = end * k_n + k
                q = ends[b, e]
                c, sn = pose[b, 3, q], pose[b, 4, q]
                ox, oy, oz = off[b, e, 0], off[b, e, 1], off[b, e, 2]
                wx[end] = pose[b, 0, q] + c * ox + sn * -oy
                wy[end] = pose[b, 1, q] + c * oy + sn * ox
                wz[end] = pose[b, 2, q] + oz
                dwx[end] = c * -oy - sn * ox
                dwy[end] = c * ox - sn * oy
            dx, dy, dz = wx[0] - wx[1], wy[0] - wy[1], wz[0] - wz[1]
            dist = np.sqrt(max(dx * dx + dy * dy + dz * dz, tiny))
            r = neg[b, k] + dist * isig[b, k]
            t = isig[b, k] / dist
            ux, uy, uz = dx * t, dy * t, dz * t
            vals[0], vals[1], vals[2] = ux, uy, uz
            vals[3] = ux * dwx[0] + uy * dwy[0]
            vals[4], vals[5], vals[6] = -ux, -uy, -uz
            vals[7] = -(ux * dwx[1] + uy * dwy[1])
            vals[8] = r
            w = weight[b, k]
            sc = 1.0
            if kind == 0:
                if use_w:
                    sc = np.sqrt(w)
            else:
                s2 = r * r
                if kind == 1:  # huber
                    if s2 <= d2:
                        rho, drho = s2, 1.0
                    else:
                        root = np.sqrt(s2)
                        rho, drho = 2.0 * scale * root - d2, scale / root
                else:  # cauchy
                    tt = s2 / d2
                    rho, drho = d2 * np.log1p(tt), 1.0 / (1.0 + tt)
                wd = w * drho
                sc = np.sqrt(wd) if wd > 0 else 0.0
                extra[b] += 0.5 * (w * rho - wd * s2)
            for p in range(9):
                vals[p] *= sc
            rr[b] += _add_row(vals, cols, b, k, h, g)


def _row_blocks(idx: np.ndarray, jac: np.ndarray, w: np.ndarray, wr: np.ndarray,
                h: np.ndarray, g: np.ndarray) -> None:  # pragma: no cover - compiled
    for r in range(idx.shape[0]):
        t = idx[r]
        for a in range(jac.shape[1]):
            wa = w[r] * jac[r, a]
            for c in range(jac.shape[1]):
                h[t, a, c] += wa * jac[r, c]
            g[t, a] += wr[r] * jac[r, a]


_njit: Any
try:  # an optional accelerator: nothing is compiled until a kernel's first call
    from numba import njit as _njit
except ImportError:  # pragma: no cover - depends on the environment
    _njit = None

COMPILED: bool = _njit is not None
"""True where numba is importable and the kernels run compiled."""


def _jit(fn: Any) -> Any:
    """``fn`` compiled by numba (cached on disk where numba finds a writable cache directory),
    or ``fn`` itself without numba."""
    if _njit is None:  # pragma: no cover - depends on the environment
        return fn
    try:
        return _njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # pragma: no cover - no writable cache location (read-only install)
        return _njit(cache=False, nogil=True)(fn)


jit = _jit
"""numba's ``njit(cache=True, nogil=True)`` (identity without numba), for kernels elsewhere."""

_add_row = _jit(_add_row)  # first: the kernels below call it by this global name
_KERNEL: Any = _jit(_gram_rows)
_RANGE_KERNEL: Any = _jit(_range_gram)
_ROW_BLOCKS_KERNEL: Any = _jit(_row_blocks)
_LOSS_KINDS = {"none": 0, "huber": 1, "cauchy": 2}


def row_blocks(idx: np.ndarray, jac: np.ndarray, w: np.ndarray, wr: np.ndarray, h: np.ndarray,
               g: np.ndarray) -> None:
    """Per row ``r`` (in order): ``h[idx[r]] += (w[r] jac[r]) jac[r]^T`` and ``g[idx[r]] +=
    wr[r] jac[r]``, with ``idx`` (R,), ``jac`` (R, D), ``w``, ``wr`` (R,), ``h`` (P, D, D),
    ``g`` (P, D) float64. The sums run in row order, as ``np.bincount`` of the same terms
    would (bit for bit)."""
    _ROW_BLOCKS_KERNEL(np.ascontiguousarray(idx, dtype=np.int64), np.ascontiguousarray(jac),
                       np.ascontiguousarray(w), np.ascontiguousarray(wr), h, g)


def range_gram(pose: np.ndarray, ends: np.ndarray, off: np.ndarray, isig: np.ndarray,
               neg: np.ndarray, weight: np.ndarray, loss: Any, use_w: bool, cols: np.ndarray,
               h: np.ndarray, g: np.ndarray, rr: np.ndarray, extra: np.ndarray) -> None:
    """Range rows linearized and accumulated in one pass: the rows of
    :func:`amber_loc.pgo.np_backend._range_rows`, robust-weighted as its ``values``, then as
    :func:`gram_rows`. ``pose`` (B, 5, M + 1) the (x, y, z, cos, sin) of every pose (world
    last), ``ends`` (B, 2K) the pose of each row end (end ``a * K + k``), ``off`` (B, 2K, 3)
    their body offsets, ``isig``, ``neg`` (= -measured / sigma), ``weight`` (B, K), ``use_w``
    (trivial loss: scale rows by sqrt(weight)), ``cols`` (B, K, 8); ``extra`` (B,) collects the
    robust cost correction. Used for float64 only: in float32 numba would promote part of
    the arithmetic to float64 (its constants are float64), and the rows would no longer be
    the NumPy backend's to rounding."""
    _RANGE_KERNEL(pose, ends, off, isig, neg, weight, _LOSS_KINDS[loss.kind], float(loss.scale),
                  bool(use_w), float(np.finfo(h.dtype).tiny), cols, h, g, rr, extra)


def gram_rows(vals: np.ndarray, cols: np.ndarray, h: np.ndarray, g: np.ndarray,
              rr: np.ndarray) -> None:
    """Accumulate the rows' :math:`J^T J`, :math:`J^T r` and :math:`r^T r` into ``h``, ``g``,
    ``rr`` (see the module docstring for shapes)."""
    assert vals.ndim == 4 and cols.shape == vals.shape[:2] + (vals.shape[3] - 1,)
    _KERNEL(np.ascontiguousarray(vals), np.ascontiguousarray(cols, dtype=np.int64), h, g, rr)
