r"""Robust losses, applied per factor row as IRLS weights.

A factor row :math:`k` has a whitened residual :math:`r_k` (already multiplied by its
sqrt-information) and squared norm :math:`s_k = \|r_k\|^2`. The total cost is

.. math::  F(x) = \tfrac12 \sum_k w_k\, \rho(s_k),

with :math:`w_k \ge 0` the row weight (0 = masked). The losses, with scale :math:`\delta` in
whitened units (i.e. in sigmas):

* ``none``:   :math:`\rho(s) = s`, :math:`\rho'(s) = 1`;
* ``huber``:  :math:`\rho(s) = s` for :math:`s \le \delta^2`, else :math:`2\delta\sqrt{s} -
  \delta^2`; :math:`\rho'(s) = \min(1, \delta/\sqrt{s})`;
* ``cauchy``: :math:`\rho(s) = \delta^2 \log(1 + s/\delta^2)`, :math:`\rho'(s) = 1/(1 +
  s/\delta^2)`.

These equal ``scipy.optimize.least_squares``'s ``loss`` with ``f_scale = delta`` for scalar
residuals. The Gauss-Newton model used by the solver is iteratively reweighted least squares
(IRLS): each row is scaled by :math:`\sqrt{w_k \rho'(s_k)}`, i.e. :math:`H = \sum_k w_k\rho'_k
J_k^T J_k`, :math:`g = \sum_k w_k \rho'_k J_k^T r_k`. The gradient :math:`g` is the exact gradient
of :math:`F`; :math:`H` drops the :math:`2\rho'' (J^T r)(J^T r)^T` term (Triggs' first-order
correction is not used), which keeps :math:`H` positive semi-definite.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

__all__ = ["RobustLoss", "LossKind"]

LossKind = Literal["none", "huber", "cauchy"]
_KINDS = ("none", "huber", "cauchy")


@dataclass(frozen=True)
class RobustLoss:
    """A robust loss :math:`\\rho(s)` of the squared whitened residual norm (see module doc).

    ``kind`` is ``"none"``, ``"huber"`` or ``"cauchy"``; ``scale`` (> 0, in sigmas) is where the
    loss stops being quadratic (ignored for ``"none"``).
    """

    kind: LossKind = "none"
    scale: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise ValueError(f"RobustLoss.kind is {self.kind!r}; expected one of {_KINDS}")
        if not (isinstance(self.scale, (int, float)) and 0 < self.scale < float("inf")):
            raise ValueError(f"RobustLoss.scale must be a positive finite float; got "
                             f"{self.scale!r}")

    @property
    def is_trivial(self) -> bool:
        """True for plain least squares (``rho(s) = s``)."""
        return self.kind == "none"

    def rho(self, s: Tensor) -> Tensor:
        """:math:`\\rho(s)` for squared norms ``s >= 0`` (any shape)."""
        return self.evaluate(s)[0]

    def weight(self, s: Tensor) -> Tensor:
        """The IRLS weight :math:`\\rho'(s)` (in (0, 1])."""
        return self.evaluate(s)[1]

    def evaluate(self, s: Tensor) -> tuple[Tensor, Tensor]:
        """``(rho(s), rho'(s))``; NaN-free for every ``s >= 0``, gradients included."""
        d2 = self.scale * self.scale
        if self.kind == "none":
            return s, torch.ones_like(s)
        if self.kind == "huber":
            inlier = s <= d2
            root = torch.sqrt(torch.where(inlier, torch.full_like(s, d2), s))
            rho = torch.where(inlier, s, 2.0 * self.scale * root - d2)
            return rho, torch.where(inlier, torch.ones_like(s), self.scale / root)
        t = s / d2
        return d2 * torch.log1p(t), 1.0 / (1.0 + t)

    def __repr__(self) -> str:
        if self.kind == "none":
            return "RobustLoss('none')"
        return f"RobustLoss({self.kind!r}, scale={self.scale:g})"
