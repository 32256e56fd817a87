"""Synthetic multi-robot UWB pose graphs with known truth (benchmark and tests).

Each of M robots carries ``tags`` UWB tags at fixed body offsets; ``anchors`` anchors sit at the
corners of a box (``arena`` x ``arena`` x ``height``, the top corners shifted so that no two share
a horizontal position). Factors, all in one :class:`~amber_loc.pgo.factors.RangeFactor` plus one
:class:`~amber_loc.pgo.factors.PosePrior`:

* every tag-tag range between different robots and every tag-anchor range (anchors are world
  points, ``j = -1``), Gaussian noise ``range_sigma``; a fraction ``outlier_fraction`` of rows gets
  an extra positive error uniform in ``outlier_range`` (NLOS-like);
* a pose prior per robot: truth plus Gaussian noise (``prior_sigma_xyz``, ``prior_sigma_yaw``),
  used with those sigmas; the initial estimate is the prior mean.

With anchors every robot is observable, so no pose is fixed (``fixed`` is all False); with
``anchors=0`` robot 0 is fixed at its true pose as the reference (gauge).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .factors import Factor, PosePrior, RangeFactor
from .geometry import wrap_angle
from .losses import RobustLoss

__all__ = ["SyntheticProblems", "make_range_problems", "DEFAULT_TAG_OFFSETS"]

DEFAULT_TAG_OFFSETS = ((0.20, 0.10, 0.05), (-0.20, -0.10, 0.00), (0.0, 0.25, 0.10),
                       (0.0, -0.25, -0.05))


@dataclass(frozen=True)
class SyntheticProblems:
    """A batch of problems: ``truth``, ``x0`` (B, M, 4), ``fixed`` (B, M), ``factors``
    ([prior, ranges]), ``outlier`` (B, K) bool marking the corrupted range rows."""

    truth: Tensor
    x0: Tensor
    fixed: Tensor
    factors: list[Factor]
    outlier: Tensor

    def __repr__(self) -> str:
        b, m = self.truth.shape[:2]
        return f"SyntheticProblems(batch={b}, robots={m}, factors={self.factors})"


def _range_layout(m: int, tags: int, anchors: int) -> tuple[np.ndarray, ...]:
    """Row structure: (i, j, tag index on i, tag index on j or anchor index)."""
    rows = [(r1, r2, t1, t2) for r1 in range(m) for r2 in range(r1 + 1, m)
            for t1 in range(tags) for t2 in range(tags)]
    rows += [(r1, -1, t1, a) for r1 in range(m) for t1 in range(tags) for a in range(anchors)]
    table = np.asarray(rows, dtype=np.int64).reshape(-1, 4)
    return tuple(table[:, c] for c in range(4))


def make_range_problems(batch: int, robots: int, tags: int = 2, anchors: int = 8,
                        range_sigma: float = 0.05, prior_sigma_xyz: float = 0.3,
                        prior_sigma_yaw: float = 0.1, outlier_fraction: float = 0.0,
                        outlier_range: tuple[float, float] = (1.0, 4.0),
                        range_loss: RobustLoss | None = None, arena: float = 10.0,
                        height: float = 3.0, seed: int = 0,
                        dtype: torch.dtype = torch.float64) -> SyntheticProblems:
    """``batch`` problems with ``robots`` robots each (see module doc)."""
    if not 1 <= tags <= len(DEFAULT_TAG_OFFSETS):
        raise ValueError(f"tags must be in 1..{len(DEFAULT_TAG_OFFSETS)}; got {tags}")
    rng = np.random.default_rng(seed)
    b, m = batch, robots
    pos = np.concatenate([rng.uniform(1.0, arena - 1.0, (b, m, 2)),
                          rng.uniform(0.5, height - 0.5, (b, m, 1))], axis=-1)
    truth = np.concatenate([pos, rng.uniform(-np.pi, np.pi, (b, m, 1))], axis=-1)
    corners = np.array([[x, y, z] for z in (0.2, height) for x in (0.0, arena)
                        for y in (0.0, arena)], dtype=np.float64)
    corners[4:, :2] = corners[4:, :2] * 0.8 + 0.1 * arena
    anchor_pos = corners[:anchors] if anchors <= 8 else np.concatenate(
        [corners, rng.uniform(0, arena, (anchors - 8, 3))])
    offsets = np.asarray(DEFAULT_TAG_OFFSETS[:tags])
    i, j, ta, tb = _range_layout(m, tags, anchors)
    k = len(i)
    to = lambda a: torch.as_tensor(np.array(a), dtype=dtype)  # noqa: E731
    t_truth = to(truth)
    a_off = np.broadcast_to(offsets[ta], (b, k, 3))
    b_off = np.where((j >= 0)[:, None], offsets[tb % tags], anchor_pos[tb % max(anchors, 1)]
                     if anchors else 0.0)
    b_off = np.broadcast_to(b_off, (b, k, 3))
    ii = torch.as_tensor(np.broadcast_to(i, (b, k)).copy())
    jj = torch.as_tensor(np.broadcast_to(j, (b, k)).copy())
    probe = RangeFactor(ii, jj, torch.zeros(b, k, dtype=dtype), 1.0, to(a_off), to(b_off))
    true_dist = probe.residual(probe.gather(t_truth))[..., 0].numpy()
    noise = rng.normal(0.0, range_sigma, (b, k))
    outlier = rng.random((b, k)) < outlier_fraction
    noise = noise + outlier * rng.uniform(*outlier_range, (b, k))
    ranges = RangeFactor(ii, jj, to(true_dist + noise), range_sigma, to(a_off), to(b_off),
                         loss=range_loss)
    sig = np.array([prior_sigma_xyz] * 3 + [prior_sigma_yaw])
    mean = truth + rng.normal(0.0, 1.0, (b, m, 4)) * sig
    t_mean = to(mean)
    t_mean = torch.cat((t_mean[..., :3], wrap_angle(t_mean[..., 3:])), dim=-1)
    fixed = torch.zeros(b, m, dtype=torch.bool)
    if anchors == 0:
        fixed[:, 0] = True
        t_mean[:, 0] = t_truth[:, 0]
    prior = PosePrior(torch.arange(m).expand(b, m), t_mean, to(np.broadcast_to(sig, (b, m, 4))))
    return SyntheticProblems(t_truth, t_mean.clone(), fixed, [prior, ranges],
                             torch.as_tensor(outlier))
