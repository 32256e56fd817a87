r"""Visibility check of an association: a detection goes to a robot the camera can see.

The matching network scores each (prior, detection) pair from bearings, predicted ranges and
uncertainties, but it does not reason about what the camera can see: of two robots predicted
at nearly the same azimuth only the nearer one shows, and a robot predicted beyond the edge
of the field of view shows rarely. On the benchmark's scenes under ``+track`` most of its
remaining errors are of that kind: a detection given to a hidden or out-of-view robot while
the robot it shows is left without one. :func:`visibility_check` revisits every assigned
detection with the visibility model of the likelihood matcher
(:mod:`~amber_loc.matching.likelihood`):

for observer i, prior j (body-frame azimuth :math:`a_j`, range :math:`r_j`, azimuth sigma
:math:`\sigma_j`, as there) and robot m nearer than j,

.. math::

    q_{jm} = \Phi\Bigl(\frac{\arcsin(\rho / r_m) - |a_m - a_j|}
                       {\sqrt{\sigma_m^2 + \sigma_j^2}}\Bigr), \qquad
    v_j = \Phi\Bigl(\frac{\mathrm{fov}/2 - |a_j|}{\sigma_j}\Bigr)\,[r_j < \mathrm{range}]
          \prod_m (1 - q_{jm}),

the chance that m hides j and that j is seen at all. A detection at azimuth :math:`a_d` given
to robot p moves to the robot l without a detection of its own in this frame that explains
it best, when l explains it better than p:
:math:`v_l\,\mathcal N(a_d; a_l, \sigma_l^2) > v_p\,\mathcal N(a_d; a_p, \sigma_p^2)`.
Nothing else changes: clutter stays clutter and no detection is dropped.

Camera calibration (field of view, range) comes from ``frame.layout`` where known, the robot
radius :math:`\rho`, the camera noise and the fallbacks from
:class:`~amber_loc.matching.likelihood.CameraModel`.
"""

from __future__ import annotations

import numpy as np

from amber_env.geometry import wrap_angle

from .likelihood import MIN_RANGE, CameraModel, azimuth_variance, view_and_hiding

__all__ = ["visibility_check", "visibility"]

_DEFAULT_CAMERA = CameraModel()


def _body(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, N) azimuth of robot j in observer i's body frame and their planar distance."""
    d = poses[None, :, :2] - poses[:, None, :2]
    az = wrap_angle(np.arctan2(d[..., 1], d[..., 0]) - poses[:, 3:4])
    return az, np.maximum(np.hypot(d[..., 0], d[..., 1]), MIN_RANGE)


def visibility(poses: np.ndarray, cov: np.ndarray, camera: CameraModel, half_fov: float,
               max_range: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Predicted azimuths, their variances, hiding and visibility chances (module docstring).

    Args:
        poses: (N, 4) finite poses in a common frame; cov: (N, 4, 4) their covariances.
        half_fov: half the horizontal field of view (rad); max_range: camera range (m).

    Returns:
        az (N, N), s2 (N, N) azimuth variance, hide (N, N, N) ``hide[i, j, m]`` the chance
        that m hides j from i, and shown (N, N) ``v_j`` per observer (0 on the diagonal).
    """
    n = poses.shape[0]
    az, rng = _body(poses)
    var = np.clip((cov[:, 0, 0] + cov[:, 1, 1]) / 2, 1e-8, None)
    s2 = azimuth_variance(var[:, None] + var[None, :], rng,
                          np.clip(cov[:, 3, 3], 1e-10, None)[:, None],
                          np.radians(camera.noise_deg))
    in_view, hide = view_and_hiding(az, rng, np.sqrt(s2), camera.robot_radius, half_fov,
                                    max_range)  # per observer i: (i, j), (i, j, m)
    eye = np.eye(n, dtype=bool)
    hide[np.broadcast_to(eye[:, None, :], hide.shape)] = 0.0  # the observer hides nobody
    hide[np.broadcast_to(eye[:, :, None], hide.shape)] = 0.0
    shown = in_view * np.prod(1.0 - hide, axis=2)
    shown[eye] = 0.0
    return az, s2, hide, shown


def visibility_check(frame, poses: np.ndarray, cov: np.ndarray, assoc: np.ndarray,
                     camera: CameraModel | None = None) -> np.ndarray:
    """``assoc`` (N, K) with detections moved to the unmatched robot that explains them best
    where it explains them better than their robot (module docstring).

    Args:
        frame: the :class:`~amber_env.measurements.MeasurementFrame` (bearings, layout).
        poses: (N, 4) the prior the association was made on; cov: (N, 4, 4).
        assoc: (N, K) robot per detection (-1 clutter, -2 padding), as a matcher returns.
        camera: robot radius, camera noise and calibration fallbacks (default
            :class:`~amber_loc.matching.likelihood.CameraModel`).

    Returns:
        A new (N, K) array; no detection moves to or from a robot with a non-finite prior,
        and rows of observers with one are unchanged.
    """
    assoc = np.asarray(assoc)
    out = assoc.copy()
    poses = np.asarray(poses, float)
    n = poses.shape[0]
    if n < 3 or not (assoc >= 0).any():
        return out
    camera = camera or _DEFAULT_CAMERA
    lay = frame.layout
    half = np.radians(lay.camera_fov_deg or camera.fov_deg) / 2
    good = np.isfinite(poses).all(1) & np.isfinite(np.asarray(cov)).all((1, 2))
    az, s2, _, shown = visibility(np.where(good[:, None], poses, 0.0),
                                  np.where(good[:, None, None], cov, np.eye(4)), camera, half,
                                  lay.camera_range or camera.max_range)
    vec = frame.bearings.vectors
    det_az = np.arctan2(vec[..., 1], vec[..., 0])  # (N, K)
    like = (shown * good[None, :])[:, None, :] * np.exp(
        -0.5 * wrap_angle(det_az[:, :, None] - az[:, None, :]) ** 2 / s2[:, None, :]
    ) / np.sqrt(s2[:, None, :])  # (N, K, N)
    obs, det = np.nonzero((assoc >= 0) & good[:, None])
    p = assoc[obs, det]
    keep = good[p]
    obs, det, p = obs[keep], det[keep], p[keep]
    taken = np.zeros((n, n), bool)
    taken[obs, p] = True
    taken[np.arange(n), np.arange(n)] = True  # an observer does not see itself
    score = np.where(taken[obs], -1.0, like[obs, det])  # (M, N): the unmatched robots
    best = score.argmax(1) if obs.size else np.zeros(0, np.int64)
    move = score[np.arange(obs.size), best] > like[obs, det, p]
    for o, d, robot in zip(obs[move], det[move], best[move], strict=True):
        if not taken[o, robot]:  # two detections of one observer may propose the same robot
            out[o, d] = robot
            taken[o, robot] = True
    return out
