r"""Yaw-only rigid-body helpers for poses ``(x, y, z, yaw)`` (roll = pitch = 0).

With :math:`c = \cos\psi,\ s = \sin\psi` the rotation is

.. math::
    R(\psi) = \begin{pmatrix} c & -s & 0 \\ s & c & 0 \\ 0 & 0 & 1 \end{pmatrix},\qquad
    \frac{dR}{d\psi} = R\,\hat J,\qquad
    \hat J = \begin{pmatrix} 0 & -1 & 0 \\ 1 & 0 & 0 \\ 0 & 0 & 0 \end{pmatrix},

so for a body vector :math:`a`, :math:`\partial (R a)/\partial\psi = R \hat J a = (-(Ra)_y, (Ra)_x,
0)` and for a world vector :math:`v`, :math:`\partial (R^T v)/\partial\psi = -\hat J R^T v =
((R^Tv)_y, -(R^Tv)_x, 0)`. All functions broadcast over leading dimensions and keep dtype.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["wrap_angle", "rotate", "rotate_inverse", "perp", "TWO_PI"]

TWO_PI = 2.0 * math.pi


def wrap_angle(a: Tensor) -> Tensor:
    """Wrap angles to ``[-pi, pi)``; the derivative is 1 everywhere except at the cut."""
    return torch.remainder(a + math.pi, TWO_PI) - math.pi


def perp(v: Tensor) -> Tensor:
    r""":math:`\hat J v = (-v_y, v_x, 0)` for (..., 3) vectors."""
    return torch.stack((-v[..., 1], v[..., 0], torch.zeros_like(v[..., 0])), dim=-1)


def rotate(c: Tensor, s: Tensor, a: Tensor) -> Tensor:
    """:math:`R(psi) a` with ``c, s`` (...,) the cosine/sine of yaw and ``a`` (..., 3)."""
    return torch.stack((c * a[..., 0] - s * a[..., 1], s * a[..., 0] + c * a[..., 1], a[..., 2]),
                       dim=-1)


def rotate_inverse(c: Tensor, s: Tensor, v: Tensor) -> Tensor:
    """:math:`R(psi)^T v` with ``c, s`` (...,) and ``v`` (..., 3)."""
    return torch.stack((c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1], v[..., 2]),
                       dim=-1)
