"""Likelihood association (global nearest neighbour with occlusion): the classical matcher.

The assignment of one observer's anonymous detections to the other robots' priors that
maximises the sum of matched pairs' log-likelihood ratios, solved exactly (Hungarian). For
observer i, prior j (body-frame azimuth a_j, elevation e_j, range r_j) and detection d
(azimuth a_d, elevation e_d):

.. math::

    s_{jd} = \\log\\frac{p_j}{1 - p_j} + \\log\\mathcal N(a_d - a_j; 0, \\sigma_j^2)
             + \\log\\mathcal N(e_d - e_j; 0, \\tau_j^2) - \\log c(e_d)

* ``sigma_j^2 = (s_i^2 + s_j^2) / r_j^2 + s_{yaw,i}^2 + s_cam^2`` (position sigmas s from the
  priors' covariances, the angular term capped at 1 rad^2);
* ``p_j = P_D * Phi((fov/2 - |a_j|) / sigma_j) * [r_j < range] * prod_m (1 - q_mj)``, where
  ``q_mj = Phi((asin(rho / r_m) - |a_m - a_j|) / sqrt(sigma_m^2 + sigma_j^2))`` for each prior m
  nearer than j: the chance that robot m (radius ``rho``) hides j;
* ``c(e) = lambda / fov * N(e; 0, sigma_clutter^2)``: the clutter density;
* ``planar=True`` (ground robots, cameras at one height): every robot is predicted on the
  horizon, ``e_j = 0``, ``tau_j = s_cam``; ``planar=False``: ``e_j`` from the prior's z, ``tau_j``
  from its variance.

Pipeline, per observer (:meth:`LikelihoodMatcher.associate`):

1. predicted bearings, sigmas and detection probabilities of the priors;
2. scores ``s_jd``; the assignment maximising their sum over matched pairs (a detection left
   alone is clutter, a prior left alone was missed) on the (R+K) x (K+R) augmented cost matrix
   (``scipy.optimize.linear_sum_assignment``);
3. ``refine`` times: the observer's own pose error (dx, dy, dyaw) is common to all its
   predicted bearings; it is estimated by weighted least squares from the matched azimuth
   residuals (regularised by the observer's prior covariance) and steps 1-2 are repeated on the
   corrected predictions.

Frames with no detection, a single robot or no valid prior return all -1 (no NaN anywhere:
sigmas and ranges are floored). ``last_scores`` holds ``sigmoid(s_jd)`` of each match.
Camera calibration comes from ``frame.layout.camera_fov_deg`` / ``camera_range`` where known,
else from :class:`CameraModel`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.special import expit, ndtr

from amber_env.checked import Checked, check_flag, check_int, num
from amber_env.geometry import wrap_angle
from amber_loc.problem import to_reference

from .matcher import Matcher

__all__ = ["CameraModel", "LikelihoodMatcher", "view_and_hiding", "azimuth_variance"]

_BIG = 1e6
MIN_RANGE = 0.05


@dataclass(frozen=True)
class CameraModel(Checked):
    """What the likelihood matcher assumes of the cameras (defaults: the cluttered lab's).

    ``fov_deg`` / ``max_range`` apply only where the frame's layout does not know them.
    """

    fov_deg: float = num(120.0, 0.0, 360.0, lo_open=True)
    max_range: float = num(6.0, 0.0, lo_open=True, finite=True)
    noise_deg: float = num(0.3, 0.0, 45.0, lo_open=True)
    detect_prob: float = num(0.85, 0.0, 1.0, lo_open=True)
    clutter_rate: float = num(1.0, 0.0, lo_open=True, finite=True)
    clutter_elevation_deg: float = num(10.0, 0.0, 90.0, lo_open=True)
    robot_radius: float = num(0.18, 0.0, 10.0)

    def _check(self) -> None:
        if self.detect_prob >= 1.0:
            raise ValueError(f"CameraModel.detect_prob={self.detect_prob!r} is not allowed; "
                             "allowed (0, 1): a sure detection leaves no room for misses")


def _sigmas(cov: np.ndarray | None, n: int, default: tuple[float, float, float]
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-robot (position, z, yaw) sigmas from (N, 4, 4) covariances, floored at 1e-3."""
    if cov is None:
        return tuple(np.full(n, s) for s in default)  # type: ignore[return-value]
    c = np.nan_to_num(np.asarray(cov, float), nan=1e4, posinf=1e4)
    pos = np.sqrt(np.clip((c[:, 0, 0] + c[:, 1, 1]) / 2, 1e-6, 1e4))
    return pos, np.sqrt(np.clip(c[:, 2, 2], 1e-6, 1e4)), np.sqrt(np.clip(c[:, 3, 3], 1e-6, 1e4))


def assign_scores(score: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the matched pairs maximising the sum of ``score`` (R, K) over matched
    pairs, each row and column matched at most once or left alone (score 0)."""
    r, k = score.shape
    cost = np.full((r + k, k + r), _BIG)
    cost[:r, :k] = -np.clip(score, -_BIG / 10, _BIG / 10)
    cost[:r, k:][np.eye(r, dtype=bool)] = 0.0
    cost[r:, :k][np.eye(k, dtype=bool)] = 0.0
    cost[r:, k:] = 0.0
    rows, cols = linear_sum_assignment(cost)
    keep = (rows < r) & (cols < k)
    rows, cols = rows[keep], cols[keep]
    good = score[rows, cols] > 0  # a zero-gain pair is as good as none: leave it
    return rows[good], cols[good]


class LikelihoodMatcher(Matcher):
    """Hungarian assignment of log-likelihood ratios with FOV and occlusion (module docstring).

    Args:
        camera: the camera and clutter model (:class:`CameraModel`).
        planar: robots and cameras at one height (predicted elevation 0).
        refine: passes of the observer's own pose correction (0: none).
        default_sigmas: (position m, z m, yaw rad) where ``cov`` is not given.
    """

    def __init__(self, camera: CameraModel | None = None, planar: bool = True, refine: int = 2,
                 default_sigmas: tuple[float, float, float] = (0.1, 0.025, float(np.radians(1)))
                 ) -> None:
        check_flag("planar", planar, error=TypeError)
        check_int("refine", refine, 0, 10, what="passes of the observer's pose correction")
        self.camera = camera or CameraModel()
        self.planar, self.refine = planar, refine
        ps, zs, ys = (float(s) for s in default_sigmas)
        self.default_sigmas = (ps, zs, ys)

    @property
    def models_visibility(self) -> bool:  # type: ignore[override]
        return True  # field of view always, occlusion with a robot radius

    def __repr__(self) -> str:
        return (f"LikelihoodMatcher(camera={self.camera}, planar={self.planar}, "
                f"refine={self.refine})")

    def associate(self, frame, poses, cov=None, truth=None) -> np.ndarray:
        b = frame.bearings
        n, k = b.valid.shape
        out = np.where(b.valid, -1, -2).astype(np.int64)
        self.last_scores = np.zeros((n, k))
        poses = np.asarray(poses, float)
        if n < 2 or k == 0 or not b.valid.any():
            return out
        sig = _sigmas(cov, n, self.default_sigmas)
        lay = frame.layout
        half = np.radians(lay.camera_fov_deg or self.camera.fov_deg) / 2
        rng_max = lay.camera_range or self.camera.max_range
        for i in np.nonzero(b.valid.any(1) & np.isfinite(poses).all(1))[0]:
            dets = np.nonzero(b.valid[i])[0]
            tgt = np.array([j for j in range(n) if j != i and np.isfinite(poses[j]).all()])
            if tgt.size == 0:
                continue
            rows, cols, score = self._observer(int(i), tgt, b.vectors[i, dets], poses, sig, half,
                                               rng_max)
            out[i, dets[cols]] = tgt[rows]
            self.last_scores[i, dets[cols]] = expit(score[rows, cols])
        return out

    def _observer(self, i: int, tgt: np.ndarray, vec: np.ndarray, poses: np.ndarray,
                  sig: tuple[np.ndarray, np.ndarray, np.ndarray], half: float, rng_max: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Steps 1-3 for observer ``i``: matched (prior rows, detection cols) and the scores."""
        pos, zs, ys = sig
        body = to_reference(poses[tgt], poses[i])  # (R, 4) in the observer's body frame
        bx, by, dz = body[:, 0], body[:, 1], body[:, 2]
        r = np.maximum(np.hypot(bx, by), MIN_RANGE)
        az0 = np.arctan2(by, bx)
        cam = np.radians(self.camera.noise_deg)
        saz = np.sqrt(azimuth_variance(pos[i] ** 2 + pos[tgt] ** 2, r, ys[i] ** 2, cam))
        if self.planar:
            el, sel = np.zeros_like(r), np.full_like(r, np.sqrt(2) * cam)
        else:
            el = np.arctan2(dz, r)
            sel = np.sqrt(np.minimum((zs[i] ** 2 + zs[tgt] ** 2) / r ** 2, 1.0) + cam ** 2)
        det_az = np.arctan2(vec[:, 1], vec[:, 0])
        det_el = np.arcsin(np.clip(vec[:, 2], -1.0, 1.0))
        clutter = self._clutter_loglik(det_el, half)
        corr = np.zeros(3)
        for step in range(self.refine + 1):
            az = az0 - corr[2] - (corr[0] * np.sin(az0) - corr[1] * np.cos(az0)) / r
            p = self._detect_prob(az, r, saz, half, rng_max)
            score = (np.log(p / (1 - p))[:, None]
                     + _loglik(wrap_angle(det_az[None, :] - az[:, None]), saz[:, None])
                     + _loglik(det_el[None, :] - el[:, None], sel[:, None]) - clutter[None, :])
            rows, cols = assign_scores(score)
            if step == self.refine or rows.size == 0:
                break
            corr = self._correction(wrap_angle(det_az[cols] - az0[rows]), az0[rows], r[rows],
                                    pos[tgt[rows]], pos[i], ys[i], cam)
        return rows, cols, score

    def _detect_prob(self, az: np.ndarray, r: np.ndarray, saz: np.ndarray, half: float,
                     rng_max: float) -> np.ndarray:
        """(R,) chance each prior is detected: in view, in range, not hidden by a nearer one."""
        in_view, hide = view_and_hiding(az, r, saz, self.camera.robot_radius, half, rng_max)
        p = self.camera.detect_prob * in_view * np.prod(1.0 - hide, axis=-1)
        return np.clip(p, 1e-9, 1 - 1e-9)

    def _clutter_loglik(self, det_el: np.ndarray, half: float) -> np.ndarray:
        """(K,) log density of a clutter detection at each detection's elevation."""
        se = np.radians(self.camera.clutter_elevation_deg)
        return (np.log(self.camera.clutter_rate / (2 * half))
                + _loglik(det_el, np.asarray(se)))

    @staticmethod
    def _correction(res: np.ndarray, az0: np.ndarray, r: np.ndarray, tgt_pos: np.ndarray,
                    obs_pos: float, obs_yaw: float, cam: float) -> np.ndarray:
        """Observer correction (dx, dy, dyaw) in its body frame: the weighted least-squares
        solution of ``-res = J corr`` (``J = [sin a / r, -cos a / r, 1]``) with prior
        information ``diag(1/s^2, 1/s^2, 1/s_yaw^2)``."""
        jac = np.stack([np.sin(az0) / r, -np.cos(az0) / r, np.ones_like(r)], 1)
        w = 1.0 / (np.minimum(tgt_pos ** 2 / r ** 2, 1.0) + cam ** 2)
        info = jac.T @ (w[:, None] * jac) + np.diag([obs_pos ** -2, obs_pos ** -2, obs_yaw ** -2])
        return np.linalg.solve(info, jac.T @ (w * -res))


def azimuth_variance(pair_var: np.ndarray, r: np.ndarray, yaw_var: np.ndarray | float,
                     cam: float) -> np.ndarray:
    """Variance (rad^2) of a prior's predicted azimuth: the two robots' summed per-axis
    position variance ``pair_var`` over the squared range ``r`` (capped at 1), the observer's
    yaw variance and the camera's noise ``cam`` (rad) squared (broadcasting)."""
    return np.minimum(pair_var / r ** 2, 1.0) + yaw_var + cam ** 2


def view_and_hiding(az: np.ndarray, r: np.ndarray, sigma: np.ndarray, radius: float,
                    half_fov: float, max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """The visibility terms of ``p_j`` (module docstring) for priors at azimuth ``az``, range
    ``r`` and azimuth sigma ``sigma`` (..., R): the chance ``in_view`` (..., R) that prior j lies
    in the field of view and range, and ``hide`` (..., R, R), ``hide[..., j, m]`` the chance
    ``q_mj`` that the nearer prior m (radius ``radius``; 0: nobody hides) hides j."""
    in_view = ndtr((half_fov - np.abs(az)) / sigma) * (r < max_range)
    if radius <= 0 or r.shape[-1] < 2:
        return in_view, np.zeros(az.shape + az.shape[-1:])
    width = np.arcsin(np.clip(radius / r, 0.0, 1.0))  # of occluder m
    gap = np.abs(wrap_angle(az[..., :, None] - az[..., None, :]))  # (j, m)
    spread = np.sqrt(sigma[..., :, None] ** 2 + sigma[..., None, :] ** 2)
    hide = ndtr((width[..., None, :] - gap) / spread) * (r[..., None, :] < r[..., :, None])
    return in_view, hide


def _loglik(err: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """log N(err; 0, sigma^2)."""
    return -0.5 * (err / sigma) ** 2 - np.log(sigma) - 0.5 * np.log(2 * np.pi)
