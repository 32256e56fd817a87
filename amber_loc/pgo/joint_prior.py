r"""A Gaussian prior over several poses of each problem at once (dense information matrix).

:class:`~amber_loc.pgo.factors.PosePrior` whitens each pose on its own, so a recursive tracker
that feeds a solve's marginal covariances back as the next frame's prior drops every
correlation between poses. Where a mode of the whole graph is weakly observed (a robot-frame
view's rotation about its reference, seen through few bearings or one short tag baseline) that
mode's information is counted once per pose and compounds frame after frame, freezing it. A
:class:`JointPrior` keeps the correlations: with stacked errors

.. math::

    e_b = \big(p_{b,k} - \bar p_{b,k},\ \mathrm{wrap}(\psi_{b,k} - \bar\psi_{b,k})\big)_{k < K}
    \in \mathbb{R}^{4K},\qquad F_b \mathrel{+}= \tfrac12\, e_b^\top \Lambda_b\, e_b,

the solver adds :math:`\Lambda_b` to :math:`H`, :math:`\Lambda_b e_b` to :math:`g` and the
quadratic to the cost of every linearization (both backends, differentiable on torch). Its
Jacobian is the identity, so the Gauss-Newton system is exact for this term. Rows and columns of
poses the solve holds fixed are zeroed (a fixed pose stays where it is).

Shapes: ``mean`` (B, K, 4); ``information`` (B, 4K, 4K), symmetric positive semi-definite, pose
major (``[x0, y0, z0, yaw0, x1, ...]``); it applies to poses ``0 .. K-1`` of each problem
(``K <= M``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ._checks import check_finite, check_float, check_shape, check_tensor
from .geometry import TWO_PI, wrap_angle

__all__ = ["JointPrior"]


class JointPrior:
    """Dense Gaussian prior on poses ``0 .. K-1`` of every problem (see module doc).

    Args:
        mean: (B, K, 4) prior poses.
        information: (B, 4K, 4K) information matrix (inverse covariance), symmetric PSD.
    """

    def __init__(self, mean: Tensor, information: Tensor) -> None:
        check_tensor("mean", mean)
        check_float("mean", mean)
        if mean.dim() != 3 or mean.shape[-1] != 4:
            raise ValueError(f"JointPrior mean has shape {tuple(mean.shape)}; expected (B, K, 4)")
        b, k = int(mean.shape[0]), int(mean.shape[1])
        check_tensor("information", information)
        check_float("information", information, mean.dtype)
        check_shape("information", information, (b, 4 * k, 4 * k))
        check_finite("mean", mean)
        check_finite("information", information)
        asym = float((information - information.transpose(1, 2)).abs().max()) if k else 0.0
        scale = float(information.abs().max()) if k else 0.0
        if asym > 1e-9 * max(scale, 1.0):
            raise ValueError(f"JointPrior information is not symmetric (max |L - L^T| = {asym:.3g}"
                             "); pass 0.5 * (L + L^T)")
        self.mean, self.information = mean, information

    @property
    def batch_size(self) -> int:
        return int(self.mean.shape[0])

    @property
    def num_poses(self) -> int:
        return int(self.mean.shape[1])

    def __repr__(self) -> str:
        return f"JointPrior(batch={self.batch_size}, poses={self.num_poses})"

    def masked(self, fixed: Tensor) -> Tensor:
        """The information with rows and columns of ``fixed`` (B, M) poses zeroed, (B, 4K, 4K)."""
        k = self.num_poses
        free = (~fixed[:, :k]).to(self.information.dtype).repeat_interleave(4, dim=1)
        return self.information * free[:, :, None] * free[:, None, :]

    def add_to(self, x: Tensor, info: Tensor, h: Tensor, g: Tensor, cost: Tensor
               ) -> tuple[Tensor, Tensor, Tensor]:
        """torch: (H, g, cost) of poses ``x`` (B, M, 4) plus this prior (``info`` from
        :meth:`masked`); out of place, so autograd sees it."""
        k = self.num_poses
        if k == 0:
            return h, g, cost
        e = _error_t(x[:, :k], self.mean).reshape(x.shape[0], 4 * k)
        le = torch.bmm(info, e.unsqueeze(-1)).squeeze(-1)
        n = h.shape[-1]
        pad = n - 4 * k
        h = h + torch.nn.functional.pad(info, (0, pad, 0, pad))
        g = g + torch.nn.functional.pad(le, (0, pad))
        return h, g, cost + 0.5 * (e * le).sum(-1)


def _error_t(x: Tensor, mean: Tensor) -> Tensor:
    d = x - mean
    return torch.cat((d[..., :3], wrap_angle(d[..., 3:])), dim=-1)


def add_numpy(x: np.ndarray, mean: np.ndarray, info: np.ndarray, h: np.ndarray, g: np.ndarray,
              cost: np.ndarray) -> None:
    """NumPy twin of :meth:`JointPrior.add_to`, in place on ``h``, ``g`` and ``cost``."""
    k = mean.shape[1]
    if k == 0:
        return
    e = x[:, :k] - mean
    e[..., 3] = np.remainder(e[..., 3] + math.pi, TWO_PI) - math.pi  # as wrap_angle
    e = e.reshape(x.shape[0], 4 * k)
    le = np.einsum("bij,bj->bi", info, e)
    h[:, :4 * k, :4 * k] += info
    g[:, :4 * k] += le
    cost += 0.5 * np.einsum("bi,bi->b", e, le)


def host_arrays(prior: JointPrior, fixed: Tensor, dt: Any) -> tuple[np.ndarray, np.ndarray]:
    """(mean, masked information) as host arrays of dtype ``dt`` for the NumPy backend."""
    info = prior.masked(fixed)
    return (np.ascontiguousarray(prior.mean.detach().cpu().numpy(), dtype=dt),
            np.ascontiguousarray(info.detach().cpu().numpy(), dtype=dt))
