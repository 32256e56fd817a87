r"""Compiled loops of the range-odometry fit (:mod:`.range_odometry`).

:func:`refine_starts` is :func:`.range_odometry.refine_numpy` (every grid start multilaterated,
then Gauss-Newton with Huber weights on :math:`(g, \psi)`) and :func:`hit_counts` the bearing
count of :func:`.range_odometry.bearing_hits_numpy`, written as loops over (pair, start,
frame) that numba compiles (:data:`COMPILED`). The NumPy versions build (J, M, W, 3)
Jacobians and (J, M, W, K) azimuth errors and spend most of their time allocating them: at 8
robots a check of every view's pairs (56 pairs, 36 starts, 50 frames) took ~150 ms, about a
third of the PGO tracker's time in the loop. The loops give the same numbers up to rounding
(the 3x3 systems are solved by Cholesky instead of LAPACK's LU), tested against the NumPy
versions in ``tests/test_range_odometry_kernels.py``; without numba the NumPy versions run.

Shapes: ``a``, ``b`` (J, W) complex tracks; ``r`` (J, W) ranges (NaN: none); ``grid`` (M,)
start headings; returns ``g`` (J, M) complex, ``psi`` and ``cost`` (J, M).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..pgo.np_gram import COMPILED, jit

__all__ = ["refine_starts", "hit_counts", "COMPILED"]


def _multilaterate(ar: np.ndarray, ai: np.ndarray, br: np.ndarray, bi: np.ndarray,
                   r: np.ndarray, ok: np.ndarray, cos_m: float, sin_m: float
                   ) -> tuple[float, float]:
    """Start position g of one pair at one start heading: the virtual anchors
    ``c = a - e^{i psi} b`` multilaterated (differenced linear least squares)."""
    w_n = ar.shape[0]
    cnt, cmr, cmi, qm = 0.0, 0.0, 0.0, 0.0
    for w in range(w_n):
        if ok[w]:
            cr = ar[w] - (cos_m * br[w] - sin_m * bi[w])
            ci = ai[w] - (cos_m * bi[w] + sin_m * br[w])
            cnt += 1.0
            cmr += cr
            cmi += ci
            qm += r[w] * r[w] - (cr * cr + ci * ci)
    n = max(cnt, 1.0)
    cmr, cmi, qm = cmr / n, cmi / n, qm / n
    m11, m12, m22, v1, v2 = 0.0, 0.0, 0.0, 0.0, 0.0
    for w in range(w_n):
        if ok[w]:
            cr = ar[w] - (cos_m * br[w] - sin_m * bi[w])
            ci = ai[w] - (cos_m * bi[w] + sin_m * br[w])
            ax, ay = 2.0 * (cr - cmr), 2.0 * (ci - cmi)
            dq = r[w] * r[w] - (cr * cr + ci * ci) - qm
            m11 += ax * ax
            m12 += ax * ay
            m22 += ay * ay
            v1 -= ax * dq
            v2 -= ay * dq
    det = m11 * m22 - m12 * m12 + 1e-9
    return (m22 * v1 - m12 * v2) / det, (m11 * v2 - m12 * v1) / det


def _residual(gr: float, gi: float, cp: float, sp: float, ar: float, ai: float, br: float,
              bi: float, r: float) -> tuple[float, float, float, float]:
    """Residual |g + e^{i psi} b - a| - r of one frame and its gradient in (x, y, psi)."""
    rbr, rbi = cp * br - sp * bi, cp * bi + sp * br
    dr, di = gr + rbr - ar, gi + rbi - ai
    dist = max(math.sqrt(dr * dr + di * di), 1e-6)
    ur, ui = dr / dist, di / dist
    # Re(conj(u) * i e^{i psi} b) with i e^{i psi} b = -rbi + i rbr
    return dist - r, ur, ui, ur * -rbi + ui * rbr


def _solve3(h00: float, h10: float, h20: float, h11: float, h21: float, h22: float,
            v0: float, v1: float, v2: float) -> tuple[float, float, float]:
    """x with h x = v for a symmetric positive definite 3x3 ``h`` given by its lower
    triangle (Cholesky)."""
    l00 = math.sqrt(h00)
    l10, l20 = h10 / l00, h20 / l00
    l11 = math.sqrt(h11 - l10 * l10)
    l21 = (h21 - l20 * l10) / l11
    l22 = math.sqrt(h22 - l20 * l20 - l21 * l21)
    y0 = v0 / l00
    y1 = (v1 - l10 * y0) / l11
    y2 = (v2 - l20 * y0 - l21 * y1) / l22
    x2 = y2 / l22
    x1 = (y1 - l21 * x2) / l11
    return (y0 - l10 * x1 - l20 * x2) / l00, x1, x2


def _gauss_newton(ar: np.ndarray, ai: np.ndarray, br: np.ndarray, bi: np.ndarray,
                  r: np.ndarray, ok: np.ndarray, gr: float, gi: float, psi: float,
                  huber: float, iterations: int) -> tuple[float, float, float, float]:
    """``iterations`` Huber-weighted Gauss-Newton steps on (g, psi) of one pair and start;
    returns g (real, imaginary), psi and the mean Huber cost at the end."""
    for _ in range(iterations):
        h00 = h10 = h20 = h11 = h21 = h22 = v0 = v1 = v2 = 0.0
        cp, sp = math.cos(psi), math.sin(psi)
        for w in range(ar.shape[0]):
            if not ok[w]:
                continue
            e, jx, jy, jp = _residual(gr, gi, cp, sp, ar[w], ai[w], br[w], bi[w], r[w])
            hw = 1.0 if abs(e) <= huber else huber / max(abs(e), 1e-12)
            v0 -= hw * jx * e
            v1 -= hw * jy * e
            v2 -= hw * jp * e
            h00 += hw * jx * jx
            h10 += hw * jy * jx
            h20 += hw * jp * jx
            h11 += hw * jy * jy
            h21 += hw * jp * jy
            h22 += hw * jp * jp
        sx, sy, sp_ = _solve3(h00 + 1e-6, h10, h20, h11 + 1e-6, h21, h22 + 1e-6, v0, v1, v2)
        gr, gi = gr + sx, gi + sy
        psi = math.atan2(math.sin(psi + sp_), math.cos(psi + sp_))
    cp, sp = math.cos(psi), math.sin(psi)
    loss, cnt = 0.0, 0
    for w in range(ar.shape[0]):
        if ok[w]:
            e = abs(_residual(gr, gi, cp, sp, ar[w], ai[w], br[w], bi[w], r[w])[0])
            loss += 0.5 * e * e if e <= huber else huber * (e - 0.5 * huber)
            cnt += 1
    return gr, gi, psi, loss / max(cnt, 1)


def _refine_loops(ar: np.ndarray, ai: np.ndarray, br: np.ndarray, bi: np.ndarray,
                  r: np.ndarray, ok: np.ndarray, grid: np.ndarray, huber: float,
                  iterations: int, out: np.ndarray) -> None:
    """Every (pair, start) of :func:`refine_starts` into ``out`` (J, M, 4): g real,
    g imaginary, psi, cost."""
    for j in range(ar.shape[0]):
        for m in range(grid.shape[0]):
            cos_m, sin_m = math.cos(grid[m]), math.sin(grid[m])
            gr, gi = _multilaterate(ar[j], ai[j], br[j], bi[j], r[j], ok[j], cos_m, sin_m)
            res = _gauss_newton(ar[j], ai[j], br[j], bi[j], r[j], ok[j], gr, gi, grid[m],
                                huber, iterations)
            for c in range(4):
                out[j, m, c] = res[c]


def _nearest(az: float, dets: np.ndarray) -> float:
    """Smallest wrapped angle (rad) between ``az`` and the detections ``dets`` (K,) (NaN:
    none; inf when there are none)."""
    best = math.inf
    for k in range(dets.shape[0]):
        x = dets[k]
        if x == x:  # not NaN
            d = az - x  # wrapped to [-pi, pi] (az and x are within a few turns)
            while d > math.pi:
                d -= 2.0 * math.pi
            while d < -math.pi:
                d += 2.0 * math.pi
            best = min(best, abs(d))
    return best


def _hit_loops(gr: np.ndarray, gi: np.ndarray, psi: np.ndarray, ar: np.ndarray,
               ai: np.ndarray, ya: np.ndarray, br: np.ndarray, bi: np.ndarray,
               yb: np.ndarray, det_ref: np.ndarray, det: np.ndarray, tol: float,
               out: np.ndarray) -> None:
    """Bearing hits (J, M) of :func:`hit_counts` into ``out``."""
    for j in range(gr.shape[0]):
        for m in range(gr.shape[1]):
            cp, sp = math.cos(psi[j, m]), math.sin(psi[j, m])
            count = 0
            for w in range(ar.shape[1]):
                dr = gr[j, m] + cp * br[j, w] - sp * bi[j, w] - ar[j, w]
                di = gi[j, m] + cp * bi[j, w] + sp * br[j, w] - ai[j, w]
                az_ij = math.atan2(di, dr) - ya[j, w]
                az_ji = math.atan2(-di, -dr) - (psi[j, m] + yb[j, w])
                if _nearest(az_ij, det_ref[j, w]) <= tol:
                    count += 1
                if _nearest(az_ji, det[j, w]) <= tol:
                    count += 1
            out[j, m] = count


_REFINE: Any = None
_HITS: Any = None
if COMPILED:
    _multilaterate = jit(_multilaterate)  # the kernels call these by their global names
    _residual = jit(_residual)
    _solve3 = jit(_solve3)
    _gauss_newton = jit(_gauss_newton)
    _nearest = jit(_nearest)
    _REFINE = jit(_refine_loops)
    _HITS = jit(_hit_loops)


def refine_starts(a: np.ndarray, b: np.ndarray, r: np.ndarray, grid: np.ndarray, huber: float,
                  iterations: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """g (J, M) complex, psi and cost (J, M) of every grid start of every pair, refined
    (:func:`.range_odometry.refine_numpy`'s first three outputs). Needs numba."""
    assert _REFINE is not None, "refine_starts needs numba (COMPILED)"
    a, b = np.asarray(a, complex), np.asarray(b, complex)
    ok = np.isfinite(r)
    out = np.empty((a.shape[0], grid.shape[0], 4))
    _REFINE(np.ascontiguousarray(a.real), np.ascontiguousarray(a.imag),
            np.ascontiguousarray(b.real), np.ascontiguousarray(b.imag),
            np.ascontiguousarray(np.where(ok, r, 0.0), dtype=float), ok,
            np.ascontiguousarray(grid, dtype=float), float(huber), int(iterations), out)
    return out[..., 0] + 1j * out[..., 1], out[..., 2], out[..., 3]


def hit_counts(g: np.ndarray, psi: np.ndarray, a: np.ndarray, ya: np.ndarray, b: np.ndarray,
               yb: np.ndarray, det_ref: np.ndarray, det: np.ndarray, tol: float
               ) -> np.ndarray:
    """(J, M) bearing hits (:func:`.range_odometry.bearing_hits_numpy`). Needs numba."""
    assert _HITS is not None, "hit_counts needs numba (COMPILED)"
    c = np.ascontiguousarray
    out = np.empty(g.shape, np.int64)
    _HITS(c(g.real, dtype=float), c(g.imag, dtype=float), c(psi, dtype=float),
          c(a.real, dtype=float), c(a.imag, dtype=float), c(ya, dtype=float),
          c(b.real, dtype=float), c(b.imag, dtype=float), c(yb, dtype=float),
          c(det_ref, dtype=float), c(det, dtype=float), float(tol), out)
    return out
