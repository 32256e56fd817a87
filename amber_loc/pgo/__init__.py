"""Batched, differentiable Levenberg-Marquardt pose-graph optimization in plain torch.

Poses are ``(x, y, z, yaw)`` (B, M, 4); factor types (:mod:`.factors`) give whitened residuals
with analytic Jacobians; :func:`solve_pgo` (:mod:`.solver`) runs batched LM or Gauss-Newton and
returns poses, costs, convergence flags and marginal covariances; robust losses live in
:mod:`.losses`; :class:`.JointPrior` (:mod:`.joint_prior`) is a dense Gaussian prior over
several poses at once. :mod:`.reference` is an independent NumPy/SciPy implementation,
:mod:`.synthetic` builds test problems and :mod:`.bench` times both.
"""

from .factors import (
    BearingFactor,
    Factor,
    PointFactor,
    PosePrior,
    RangeFactor,
    RelativePositionFactor,
)
from .geometry import wrap_angle
from .joint_prior import JointPrior
from .losses import RobustLoss
from .solver import LMOptions, PGOResult, solve_pgo, total_cost

__all__ = ["Factor", "PosePrior", "PointFactor", "RangeFactor", "BearingFactor",
           "RelativePositionFactor", "JointPrior", "RobustLoss", "LMOptions", "PGOResult",
           "solve_pgo", "total_cost", "wrap_angle"]
