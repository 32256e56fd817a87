r"""Yaw-only rigid-body helpers for poses ``(x, y, z, yaw)`` (roll = pitch = 0).

With :math:`c = \cos\psi,\ s = \sin\psi` the rotation is

.. math::
    R(\psi) = \begin{pmatrix} c & -s & 0 \\ s & c & 0 \\ 0 & 0 & 1 \end{pmatrix},\qquad
    \frac{dR}{d\psi} = R\,\hat J,\qquad
    \hat J = \begin{pmatrix} 0 & -1 & 0 \\ 1 & 0 & 0 \\ 0 & 0 & 0 \end{pmatrix},

so for a body vector :math:`a`, :math:`\partial (R a)/\partial\psi = R \hat J a = (-(Ra)_y, (Ra)_x,
0)` and for a world vector :math:`v`, :math:`\partial (R^T v)/\partial\psi = -\hat J R^T v =
((R^Tv)_y, -(R^Tv)_x, 0)`. The factors (:mod:`amber_loc.pgo.factors`) use these identities.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["wrap_angle", "TWO_PI"]

TWO_PI = 2.0 * math.pi


def wrap_angle(a: Tensor) -> Tensor:
    """Wrap angles to ``[-pi, pi)``; the derivative is 1 everywhere except at the cut."""
    return torch.remainder(a + math.pi, TWO_PI) - math.pi
