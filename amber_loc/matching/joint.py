r"""Joint pose correction from one frame's matched bearings, then a second association.

A matcher sees, per observer, the predicted bearings of the other robots' priors; the priors'
position errors make those predictions degrees off (0.1 m at 2 m: 3 deg), more than the gap
between neighbours. The errors are *shared*: robot j's prior error moves the bearing every
observer predicts for j, and observer i's own error moves all of i's predictions. A first
association, right on most detections, therefore fixes them for all at once: one weighted
least-squares correction :math:`\delta = (\delta x_i, \delta y_i, \delta\psi_i)_{i<N}` of every
robot's planar pose from every matched azimuth of the frame,

.. math::

    \min_\delta\; \delta^\top P^{-1} \delta
    + \sum_m w_m \bigl(a_m - \hat a_{o_m t_m}(x + \delta)\bigr)^2 / \sigma_c^2,
    \qquad \hat a_{ij}(x) = \operatorname{atan2}(y_j - y_i, x_j - x_i) - \psi_i,

with :math:`P` the priors' (x, y, yaw) variances, :math:`\sigma_c` the camera's azimuth noise
and Huber weights :math:`w_m` on the residual over its predicted spread
:math:`s_m^2 = \sigma_c^2 + J_m H^{-1} J_m^\top` (Gauss-Newton, relinearized ``iterations``
times). The corrected poses and their marginal covariances (from :math:`H^{-1}`, floored) are
the prior of a second association by the same matcher (:class:`JointMatcher`): triangulated from
several observers, they are centimetres off instead of a decimetre, which is the regime where
assignment is easy (``amber bench matching``'s tight-prior rows). Nothing is carried between
frames: the correction uses the frame's own detections only.

Pipeline (:meth:`JointMatcher.associate`):

1. the base matcher's association on the given prior;
2. :func:`joint_correction` of every robot's pose from the matched azimuths;
3. the base matcher's association again, on the corrected prior (a network matcher's window
   keeps the corrected frame, not the first pass's); ``passes`` times steps 2-3.

Method ids: ``<base>+joint`` (``tgnn-compact-win3+joint``, ``likelihood+joint``, ...; see
:func:`~amber_loc.matching.matcher.make_matcher`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from amber_env.checked import Checked, check_int, num
from amber_env.geometry import wrap_angle

from .matcher import Matcher, WrappedMatcher

__all__ = ["JointRefine", "joint_correction", "JointMatcher", "prior_covariance"]


@dataclass(frozen=True)
class JointRefine(Checked):
    """Settings of :func:`joint_correction`.

    Attributes:
        noise_deg: camera azimuth noise (deg).
        iterations: Gauss-Newton relinearizations.
        huber: Huber threshold, in predicted sigmas of the residual.
        floor_pos: floor of the corrected position sigma (m); floor_yaw_deg: of the yaw's.
        default_pos / default_yaw_deg: prior sigmas where no covariance is given.
    """

    noise_deg: float = num(0.3, 0.0, 45.0, lo_open=True)
    iterations: int = num(3, 1, 20, integer=True)
    huber: float = num(2.0, 0.0, lo_open=True, finite=True)
    floor_pos: float = num(0.01, 0.0, 10.0)
    floor_yaw_deg: float = num(0.1, 0.0, 90.0)
    default_pos: float = num(0.1, 0.0, 100.0, lo_open=True)
    default_yaw_deg: float = num(1.0, 0.0, 180.0, lo_open=True)


def _prior_var(cov: np.ndarray | None, n: int, opt: JointRefine) -> np.ndarray:
    """(N, 3) prior variances of (x, y, yaw), NaN/inf mapped to large, floored at 1e-8."""
    if cov is None:
        return np.tile([opt.default_pos ** 2] * 2 + [np.radians(opt.default_yaw_deg) ** 2],
                       (n, 1))
    c = np.nan_to_num(np.asarray(cov, float), nan=1e4, posinf=1e4, neginf=1e4)
    return np.clip(np.stack([c[:, 0, 0], c[:, 1, 1], c[:, 3, 3]], 1), 1e-8, 1e4)


def _edges(frame, assoc: np.ndarray, poses: np.ndarray):
    """(observer, target, measured azimuth) of every usable matched detection."""
    obs, det = np.nonzero(assoc >= 0)
    tgt = assoc[obs, det]
    vec = frame.bearings.vectors[obs, det]
    ok = (tgt != obs) & (tgt < poses.shape[0]) & np.isfinite(vec).all(1)
    ok &= np.isfinite(poses[obs]).all(1) & np.isfinite(poses[np.minimum(tgt, len(poses) - 1)]
                                                       ).all(1)
    return obs[ok], tgt[ok], np.arctan2(vec[ok, 1], vec[ok, 0])


def _linearize(x: np.ndarray, obs: np.ndarray, tgt: np.ndarray, meas: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Residuals (M,) ``meas - pred`` and the Jacobian (M, 3N) of the prediction."""
    dx, dy = x[tgt, 0] - x[obs, 0], x[tgt, 1] - x[obs, 1]
    r2 = np.maximum(dx * dx + dy * dy, 1e-4)
    e = wrap_angle(meas - (np.arctan2(dy, dx) - x[obs, 2]))
    m = np.arange(obs.size)
    jac = np.zeros((obs.size, 3 * x.shape[0]))
    jac[m, 3 * tgt], jac[m, 3 * tgt + 1] = -dy / r2, dx / r2
    jac[m, 3 * obs], jac[m, 3 * obs + 1] = dy / r2, -dx / r2
    jac[m, 3 * obs + 2] = -1.0
    return e, jac


def joint_correction(frame, poses: np.ndarray, cov: np.ndarray | None, assoc: np.ndarray,
                     opt: JointRefine | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Every robot's pose corrected by the frame's matched azimuths (module docstring).

    Args:
        frame: the :class:`~amber_env.measurements.MeasurementFrame` (its bearings).
        poses: (N, 4) prior (x, y, z, yaw) in a common frame; cov: (N, 4, 4) or None.
        assoc: (N, K) robot of each detection (-1 clutter, -2 padding), as a matcher returns.

    Returns:
        (N, 4) corrected poses (z kept) and (N, 4, 4) their marginal covariances (x, y, yaw
        block from the solve, floored; z as given). Without a usable match both come back
        unchanged (cov: the prior's, or the defaults).
    """
    opt = opt or JointRefine()
    poses = np.asarray(poses, float)
    n = poses.shape[0]
    var = _prior_var(cov, n, opt)
    out_cov = _initial_cov(cov, var)
    obs, tgt, meas = _edges(frame, np.asarray(assoc), poses)
    if obs.size == 0:
        return poses.copy(), out_cov
    x0 = poses[:, [0, 1, 3]].copy()
    delta = np.zeros(3 * n)
    info = np.diag(1.0 / var.reshape(-1))
    cam2 = np.radians(opt.noise_deg) ** 2
    h_inv = np.diag(var.reshape(-1))
    for _ in range(opt.iterations):
        e, jac = _linearize(x0 + delta.reshape(n, 3), obs, tgt, meas)
        # one BLAS product (a three-operand einsum was several times slower)
        spread = np.sqrt(cam2 + ((jac @ h_inv) * jac).sum(1))
        z = np.abs(e) / spread
        w = np.where(z <= opt.huber, 1.0, opt.huber / np.maximum(z, 1e-12)) / cam2
        h = info + jac.T @ (w[:, None] * jac)
        step = np.linalg.solve(h, jac.T @ (w * e) - info @ delta)
        delta += step
        h_inv = np.linalg.inv(h)
    return _corrected(poses, out_cov, delta.reshape(n, 3), h_inv, opt)


def prior_covariance(cov: np.ndarray | None, n: int, opt: JointRefine) -> np.ndarray:
    """(N, 4, 4): ``cov`` copied, or the diagonal of ``opt``'s default sigmas where None."""
    return _initial_cov(cov, _prior_var(cov, n, opt))


def _initial_cov(cov: np.ndarray | None, var: np.ndarray) -> np.ndarray:
    if cov is not None:
        return np.asarray(cov, float).copy()
    out = np.zeros((var.shape[0], 4, 4))
    out[:, [0, 1, 3], [0, 1, 3]] = var
    out[:, 2, 2] = var[:, 0]
    return out


def _corrected(poses: np.ndarray, cov: np.ndarray, delta: np.ndarray, h_inv: np.ndarray,
               opt: JointRefine) -> tuple[np.ndarray, np.ndarray]:
    out = poses.copy()
    out[:, 0] += delta[:, 0]
    out[:, 1] += delta[:, 1]
    out[:, 3] = wrap_angle(out[:, 3] + delta[:, 2])
    n = poses.shape[0]
    blocks = h_inv.reshape(n, 3, n, 3)[np.arange(n), :, np.arange(n), :]  # (N, 3, 3)
    idx = np.array([0, 1, 3])
    new = cov.copy()
    new[:, idx[:, None], idx[None, :]] = blocks
    new[:, 2, idx] = 0.0
    new[:, idx, 2] = 0.0
    new[:, 2, 2] = cov[:, 2, 2]
    for k, floor in ((0, opt.floor_pos), (1, opt.floor_pos), (3, np.radians(opt.floor_yaw_deg))):
        new[:, k, k] = np.maximum(new[:, k, k], floor ** 2)
    return out, new


class JointMatcher(WrappedMatcher):
    """A matcher whose association is redone on the frame's jointly corrected prior.

    Args:
        base: any :class:`~amber_loc.matching.matcher.Matcher` (its ``forget_last`` drops the
            first pass from a window).
        refine: :class:`JointRefine` settings; passes: correction + re-association rounds.
    """

    def __init__(self, base: Matcher, refine: JointRefine | None = None, passes: int = 1) -> None:
        check_int("passes", passes, 1, 5, what="correction + re-association rounds")
        self.base, self.refine, self.passes = base, refine or JointRefine(), passes

    def __repr__(self) -> str:
        return f"JointMatcher(base={self.base!r}, refine={self.refine}, passes={self.passes})"

    def associate(self, frame, poses, cov=None, truth=None) -> np.ndarray:
        out = self.base.associate(frame, poses, cov, truth)
        for _ in range(self.passes):
            if not (out >= 0).any():
                break
            poses, cov = joint_correction(frame, poses, cov, out, self.refine)
            self.base.forget_last()
            out = self.base.associate(frame, poses, cov, truth)
        self.last_scores = self.base.last_scores
        return out
