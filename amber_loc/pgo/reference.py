r"""NumPy reference of the pose-graph residuals (one problem, float64) and a SciPy solver.

Written independently of the torch code from the formulas in :mod:`amber_loc.pgo.factors`, it
is the ground truth of the tests and the baseline of :mod:`amber_loc.pgo.bench`. Factor data are
read once from the torch factors (:meth:`NumpyProblem.from_factors`); rows with mask 0 are
dropped. The variables are the free poses, flattened. Robust losses enter as transformed
residuals :math:`\tilde r_k = r_k \sqrt{w_k\rho(s_k)/s_k}` (:math:`\sqrt{w_k}` at :math:`s_k =
0`), so that :math:`\tfrac12\|\tilde r\|^2` is exactly the robust cost and
``scipy.optimize.least_squares`` minimizes the same function.

An analytic Jacobian is provided for :class:`~amber_loc.pgo.factors.PosePrior` and
:class:`~amber_loc.pgo.factors.RangeFactor` without robust loss (the benchmark's factors);
other problems use finite differences.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from .factors import (
    BearingFactor,
    Factor,
    PointFactor,
    PosePrior,
    RangeFactor,
    RelativePositionFactor,
)

__all__ = ["NumpyProblem", "ScipyResult"]


def _np(t: Any) -> np.ndarray:
    return np.asarray(t.detach().cpu().numpy(), dtype=np.float64)


def _rot(yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    r = np.zeros(yaw.shape + (3, 3))
    r[..., 0, 0], r[..., 0, 1], r[..., 1, 0], r[..., 1, 1], r[..., 2, 2] = c, -s, s, c, 1.0
    return r


def _drot(yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    r = np.zeros(yaw.shape + (3, 3))
    r[..., 0, 0], r[..., 0, 1], r[..., 1, 0], r[..., 1, 1] = -s, -c, c, -s
    return r


def _apply(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("kij,kj->ki", m, v)


def _world(x: np.ndarray, idx: np.ndarray, off: np.ndarray) -> np.ndarray:
    """Point ``off`` on pose ``idx`` (or the world point ``off`` where idx == -1)."""
    xe = np.concatenate([x, np.zeros((1, 4))])
    p = xe[idx]
    return p[:, :3] + _apply(_rot(p[:, 3]), off)


@dataclass
class _Rows:
    kind: str
    data: dict[str, np.ndarray]
    loss_kind: str
    loss_scale: float


@dataclass(frozen=True)
class ScipyResult:
    """``x`` (M, 4) solution, ``cost`` final cost, ``nfev``/``njev`` evaluation counts."""

    x: np.ndarray
    cost: float
    nfev: int
    njev: int


@dataclass
class NumpyProblem:
    """One problem of a batch as NumPy arrays (float64)."""

    x0: np.ndarray  # (M, 4)
    fixed: np.ndarray  # (M,) bool
    rows: list[_Rows] = field(default_factory=list)

    @staticmethod
    def from_factors(factors: Sequence[Factor], b: int, x0: Any, fixed: Any | None = None
                     ) -> NumpyProblem:
        """Problem ``b`` of torch factors; ``x0`` (B, M, 4) and ``fixed`` (B, M) torch tensors."""
        x = _np(x0[b])
        fx = np.zeros(len(x), bool) if fixed is None else fixed[b].cpu().numpy().astype(bool)
        prob = NumpyProblem(x, fx)
        for f in factors:
            act = f.active[b].cpu().numpy()
            d: dict[str, np.ndarray] = {"idx": f.indices[b].cpu().numpy()[act],
                                        "w": _np(f.weight[b])[act]}
            if isinstance(f, PosePrior | PointFactor | RelativePositionFactor):
                d["L"] = _np(f.whitening.matrix()[b])[act]
            if isinstance(f, PosePrior):
                d["mean"] = _np(f.mean[b])[act]
            elif isinstance(f, PointFactor):
                d["m"], d["a"] = _np(f.measured[b])[act], _np(f.offset[b])[act]
            elif isinstance(f, RangeFactor):
                d["d"], d["a"], d["b"] = (_np(f.measured[b])[act], _np(f.a[b])[act],
                                          _np(f.b[b])[act])
                d["isig"] = _np(f.inv_sigma[b, :, 0])[act]
            elif isinstance(f, BearingFactor):
                d["u"], d["c"], d["t"] = (_np(f.measured[b])[act], _np(f.camera[b])[act],
                                          _np(f.target[b])[act])
                d["isig"] = _np(f.inv_sigma[b, :, 0])[act]
                d["cross"] = np.array(f.residual_kind == "cross")
            elif isinstance(f, RelativePositionFactor):
                d["z"] = _np(f.measured[b])[act]
            else:
                raise NotImplementedError(type(f).__name__)
            prob.rows.append(_Rows(type(f).__name__, d, f.loss.kind, f.loss.scale))
        return prob

    # -- variables -------------------------------------------------------------------------

    def pack(self, x: np.ndarray) -> np.ndarray:
        return x[~self.fixed].ravel()

    def unpack(self, v: np.ndarray) -> np.ndarray:
        x = self.x0.copy()
        x[~self.fixed] = v.reshape(-1, 4)
        return x

    # -- residuals -------------------------------------------------------------------------

    @staticmethod
    def _raw(rows: _Rows, x: np.ndarray) -> np.ndarray:
        d = rows.data
        i = d["idx"][:, 0]
        if rows.kind == "PosePrior":
            e = x[i] - d["mean"]
            e[:, 3] = (e[:, 3] + np.pi) % (2 * np.pi) - np.pi
            return _apply(d["L"], e)
        if rows.kind == "PointFactor":
            return _apply(d["L"], _world(x, i, d["a"]) - d["m"])
        j = d["idx"][:, 1]
        if rows.kind == "RangeFactor":
            dist = np.linalg.norm(_world(x, i, d["a"]) - _world(x, j, d["b"]), axis=1)
            return ((dist - d["d"]) * d["isig"])[:, None]
        xe = np.concatenate([x, np.zeros((1, 4))])
        rt = np.swapaxes(_rot(x[i, 3]), 1, 2)
        if rows.kind == "BearingFactor":
            vb = _apply(rt, _world(x, j, d["t"]) - _world(x, i, d["c"]))
            v = vb / np.linalg.norm(vb, axis=1, keepdims=True)
            e = np.cross(d["u"], v) if bool(d["cross"]) else v - d["u"]
            return e * d["isig"][:, None]
        return _apply(d["L"], _apply(rt, xe[j, :3] - x[i, :3]) - d["z"])  # relative position

    def residuals_of(self, x: np.ndarray) -> np.ndarray:
        """Transformed residual vector (robust and weighted) at poses ``x`` (M, 4)."""
        out = []
        for rows in self.rows:
            r = self._raw(rows, x)
            s = (r * r).sum(1)
            d2 = rows.loss_scale ** 2
            if rows.loss_kind == "huber":
                rho = np.where(s <= d2, s, 2 * rows.loss_scale * np.sqrt(s) - d2)
            elif rows.loss_kind == "cauchy":
                rho = d2 * np.log1p(s / d2)
            else:
                rho = s
            ratio = np.where(s > 0, rho / np.where(s > 0, s, 1.0), 1.0)
            out.append((r * np.sqrt(rows.data["w"] * ratio)[:, None]).ravel())
        return np.concatenate(out) if out else np.zeros(0)

    def residuals(self, v: np.ndarray) -> np.ndarray:
        return self.residuals_of(self.unpack(v))

    def cost_of(self, x: np.ndarray) -> float:
        r = self.residuals_of(x)
        return float(0.5 * r @ r)

    # -- analytic Jacobian (priors and ranges, no robust loss) -----------------------------

    def jacobian(self, v: np.ndarray) -> np.ndarray:
        """Dense Jacobian (R, 4 * free) of :meth:`residuals`; priors and ranges only."""
        x = self.unpack(v)
        col = np.full(len(x) + 1, -1)
        col[np.flatnonzero(~self.fixed)] = np.arange(int((~self.fixed).sum()))
        blocks: list[np.ndarray] = []
        for group in self.rows:
            if group.loss_kind != "none" or group.kind not in ("PosePrior", "RangeFactor"):
                raise NotImplementedError(f"no analytic Jacobian for {group.kind} with loss "
                                          f"{group.loss_kind}")
            d = group.data
            sw = np.sqrt(d["w"])
            i = d["idx"][:, 0]
            k = len(i)
            if group.kind == "PosePrior":
                pj = np.zeros((k, 4, len(v)))
                ci = col[i]
                use = np.flatnonzero(ci >= 0)
                cols = 4 * ci[use, None, None] + np.arange(4)[None, None, :]
                pj[use[:, None, None], np.arange(4)[None, :, None], cols] = \
                    d["L"][use] * sw[use, None, None]
                blocks.append(pj.reshape(k * 4, -1))
                continue
            j = d["idx"][:, 1]
            diff = _world(x, i, d["a"]) - _world(x, j, d["b"])
            u = diff / np.maximum(np.linalg.norm(diff, axis=1, keepdims=True), 1e-300)
            xe = np.concatenate([x, np.zeros((1, 4))])
            jac = np.zeros((k, len(v)))
            scale = d["isig"] * sw
            for idx, off, sign in ((i, d["a"], 1.0), (j, d["b"], -1.0)):
                dyaw = (u * _apply(_drot(xe[idx, 3]), off)).sum(1)
                block = sign * np.concatenate([u, dyaw[:, None]], axis=1) * scale[:, None]
                cj = col[np.where(idx < 0, len(x), idx)]
                rows_ok = np.flatnonzero(cj >= 0)
                cols = 4 * cj[rows_ok, None] + np.arange(4)
                jac[rows_ok[:, None], cols] += block[rows_ok]
            blocks.append(jac)
        return np.concatenate(blocks) if blocks else np.zeros((0, len(v)))

    # -- SciPy solve -----------------------------------------------------------------------

    def solve(self, method: str = "lm", analytic_jacobian: bool = False,
              max_nfev: int | None = None, tol: float = 1e-15) -> ScipyResult:
        """``scipy.optimize.least_squares`` from ``x0`` with ftol = xtol = gtol = ``tol``."""
        jac: Any = self.jacobian if analytic_jacobian else "3-point"
        res = least_squares(self.residuals, self.pack(self.x0), jac=jac, method=method,
                            ftol=tol, xtol=tol, gtol=tol, max_nfev=max_nfev)
        x = self.unpack(res.x)
        x[~self.fixed, 3] = (x[~self.fixed, 3] + np.pi) % (2 * np.pi) - np.pi
        return ScipyResult(x, float(res.cost), int(res.nfev), int(res.njev or 0))
