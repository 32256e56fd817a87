r"""Association on a prior carried from the last frame's matches: the matcher as its own filter.

A matcher is handed a prior per frame (a tracker's propagated estimate, or the benchmark's
true poses plus 0.1 m of noise) and decides on it alone. But the last frame's matched
azimuths, 0.3 deg each, pinned the robots far more tightly than that prior: corrected jointly
(:func:`~amber_loc.matching.joint.joint_correction`) they are centimetres off. Carried to this
frame by odometry and fused with the new prior, they make the prior the matcher sees tight,
which is the regime where assignment is easy (``amber bench matching``'s tight-prior rows).
A tracker whose estimate already absorbs the matched bearings gets this from its own loop;
:class:`TrackMatcher` gives it to any matcher on any prior.

Pipeline (:meth:`TrackMatcher.associate`), per frame:

1. *carry*: the last frame's corrected poses (N, 4) and covariances moved by this frame's
   odometry over the elapsed time (:func:`~amber_loc.trackers.init.propagate`, process noise
   ``vel_sigma`` / ``yaw_rate_sigma``; robots without odometry get ``walk_sigma`` /
   ``walk_yaw_sigma``);
2. *align*: the carried poses are moved onto the given prior by the weighted rigid motion of
   the plane that fits them best (:func:`rigid_align`). Predicted bearings do not change under
   a common rigid motion, so this loses nothing, and it makes the filter independent of the
   prior's frame (the map, or a robot's own frame that moves with it);
3. *fuse*: per robot and per axis (x, y, yaw), the prior and the carried estimate as two
   Gaussians (the prior's variances, the carried ones), unless their squared Mahalanobis
   distance over the three axes exceeds ``gate`` (then the prior alone: a carried estimate
   that drifted from a lost track must not hold it);
4. the base matcher's association on the fused prior (in the first ``start_frames`` frames
   of a start, redone once on the jointly corrected prior, as ``+joint``), each checked for
   detections given to a robot the camera cannot see, hidden or out of view
   (:func:`~amber_loc.matching.visibility.visibility_check`);
5. :func:`~amber_loc.matching.joint.joint_correction` of every robot's pose from this
   association's azimuths, each robot's covariance scaled by its variance factor
   (:func:`inflate_by_residuals`), kept for the next frame; a robot no matched detection
   touches keeps what was carried to it instead (:func:`hold_unobserved`: its corrected pose
   would be this frame's prior, whose error the next frame's prior shares).

A gap longer than ``max_gap`` s, a change of the robot count, or a non-finite carried pose
(that robot only) drops what is carried; ``reset()`` forgets it. Method ids: ``<base>+track``
(``tgnn-compact-win3+track``, ``likelihood+track``, ...; any base but ``truth``, see
:func:`~amber_loc.matching.matcher.make_matcher`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from amber_env.checked import Checked, flag, num
from amber_env.geometry import wrap_angle
from amber_env.measurements import MeasurementFrame
from amber_loc.problem import REF_MAP
from amber_loc.trackers.init import propagate

from .joint import JointRefine, _edges, _linearize, joint_correction, prior_covariance
from .matcher import Matcher, WrappedMatcher
from .visibility import visibility_check

__all__ = ["TrackFilter", "TrackMatcher", "rigid_align", "fuse_priors", "inflate_by_residuals",
           "hold_unobserved"]

_AXES = (0, 1, 3)  # x, y, yaw: what bearings of ground robots constrain (z passes through)


@dataclass(frozen=True)
class TrackFilter(Checked):
    """Settings of :class:`TrackMatcher` (chosen on validation scenes, see the README).

    Attributes:
        vel_sigma: process noise of a carried position, per axis (m / sqrt(s)) with odometry.
        yaw_rate_sigma: of a carried yaw (rad / sqrt(s)) with odometry.
        walk_sigma / walk_yaw_sigma: the same for a robot that reports no odometry.
        gate: squared Mahalanobis distance (x, y, yaw) above which the carried estimate of a
            robot is dropped and its prior used alone (16: beyond 3.4 sigma in 3 dof).
        max_gap: longest time between two frames (s) over which anything is carried.
        inflate: scale each carried covariance by the robot's variance factor
            (:func:`inflate_by_residuals`).
        start_frames: for this many frames from a start (nothing carried: the first frame,
            after a gap or a change of robot count), the association is redone once on the
            frame's jointly corrected prior, as ``+joint`` does: the first frames decide what
            the filter starts from.
        visibility: check every association of the base matcher for detections given to a
            robot the camera cannot see (hidden behind a nearer one, out of view) while a
            robot it can see explains them better (:func:`~.visibility.visibility_check`),
            unless the base models visibility itself (``likelihood``).
        hold_unobserved: a robot that no matched detection constrains in a frame (neither
            seen nor seeing) carries its propagated estimate from before (or nothing), not
            the fused prior: a prior's error is correlated from frame to frame (a tracker's
            estimate, the benchmark's AR(1) noise), so carrying it forward and fusing it
            with the next frame's prior would count it again every frame and make the
            filter confident of the prior's error (:func:`hold_unobserved`).
    """

    vel_sigma: float = num(0.063, 0.0, 10.0, lo_open=True)
    yaw_rate_sigma: float = num(0.032, 0.0, 10.0, lo_open=True)
    walk_sigma: float = num(0.5, 0.0, 100.0, lo_open=True)
    walk_yaw_sigma: float = num(0.5, 0.0, 100.0, lo_open=True)
    gate: float = num(16.0, 0.0, lo_open=True, finite=True)
    max_gap: float = num(1.0, 0.0, 1e6, lo_open=True)
    inflate: bool = flag(True)
    start_frames: int = num(10, 0, 10**6, integer=True)
    visibility: bool = flag(True)
    hold_unobserved: bool = flag(True)


def inflate_by_residuals(frame, est: np.ndarray, ecov: np.ndarray, assoc: np.ndarray,
                         refine: JointRefine, edges: tuple | None = None) -> np.ndarray:
    """Each robot's corrected covariance times its variance factor: the mean squared
    azimuth residual (in camera sigmas, at the corrected poses) of the matches it takes part
    in, at least 1. A wrong match leaves residuals of many sigmas, so the robots it touches
    carry little into the next frame. ``edges``: ``joint._edges(frame, assoc, est)`` where the
    caller has them."""
    obs, tgt, meas = _edges(frame, np.asarray(assoc), est) if edges is None else edges
    if obs.size == 0:
        return ecov
    e, _ = _linearize(est[:, [0, 1, 3]], obs, tgt, meas)
    z2 = np.minimum((e / np.radians(refine.noise_deg)) ** 2, 1e4)
    n = est.shape[0]
    tot, cnt = np.zeros(n), np.zeros(n)
    for idx in (obs, tgt):
        np.add.at(tot, idx, z2)
        np.add.at(cnt, idx, 1.0)
    factor = np.maximum(1.0, tot / np.maximum(cnt, 1.0))
    return ecov * factor[:, None, None]


def hold_unobserved(frame, assoc: np.ndarray, est: np.ndarray, ecov: np.ndarray,
                    moved: np.ndarray | None, mcov: np.ndarray | None,
                    edges: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``est``/``ecov`` with each robot that no usable matched detection of ``assoc`` touches
    (as observer or target) replaced by its carried estimate ``moved``/``mcov`` (NaN where
    nothing was carried, or ``moved`` is None): what such a robot carries forward is what
    bearings told of it before, not this frame's prior. ``edges`` as for
    :func:`inflate_by_residuals`."""
    obs, tgt, _ = _edges(frame, np.asarray(assoc), est) if edges is None else edges
    seen = np.zeros(est.shape[0], bool)
    seen[obs], seen[tgt] = True, True
    if seen.all():
        return est, ecov
    est, ecov = est.copy(), ecov.copy()
    if moved is None or mcov is None:
        est[~seen], ecov[~seen] = np.nan, np.nan
    else:
        est[~seen], ecov[~seen] = moved[~seen], mcov[~seen]
    return est, ecov


def rigid_align(src: np.ndarray, dst: np.ndarray, w_pos: np.ndarray, w_yaw: np.ndarray
                ) -> np.ndarray:
    r"""``src`` (N, 4) poses moved by the planar rigid motion that best fits them to ``dst``.

    Minimizes :math:`\sum_j w^p_j \lVert R p^s_j + t - p^d_j \rVert^2 + w^\psi_j
    (\psi^s_j + \theta - \psi^d_j)^2` (the yaw term linearized about each difference; closed
    form: weighted centroids, then :math:`\theta = \operatorname{atan2}(S, C)` from the centred
    cross terms and the yaw differences). Rows with a zero weight do not pull; with no weight
    at all ``src`` comes back unchanged. z is kept.
    """
    wp, wy = np.clip(w_pos, 0.0, None), np.clip(w_yaw, 0.0, None)
    if wp.sum() + wy.sum() <= 0.0:
        return src.copy()
    cs = (wp[:, None] * src[:, :2]).sum(0) / max(wp.sum(), 1e-300)
    cd = (wp[:, None] * dst[:, :2]).sum(0) / max(wp.sum(), 1e-300)
    a, b = src[:, :2] - cs, dst[:, :2] - cd
    dpsi = wrap_angle(dst[:, 3] - src[:, 3])
    s = (wp * (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0])).sum() + (wy * np.sin(dpsi)).sum()
    c = (wp * (a * b).sum(1)).sum() + (wy * np.cos(dpsi)).sum()
    th = float(np.arctan2(s, c)) if (s, c) != (0.0, 0.0) else 0.0
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    out = src.copy()
    out[:, :2] = a @ rot.T + cd
    out[:, 3] = wrap_angle(src[:, 3] + th)
    return out


def fuse_priors(prior: np.ndarray, pcov: np.ndarray, carried: np.ndarray, ccov: np.ndarray,
                gate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per robot and axis (x, y, yaw) the product of two Gaussians; robots whose squared
    Mahalanobis distance over the axes exceeds ``gate`` (or whose carried pose is not finite)
    keep the prior. Returns the fused poses (N, 4), covariances (N, 4, 4; the fused axes'
    cross terms dropped) and the (N,) bool mask of fused robots."""
    vp = np.clip(pcov[:, _AXES, _AXES], 1e-12, None)
    vc = np.clip(ccov[:, _AXES, _AXES], 1e-12, None)
    d = carried[:, _AXES] - prior[:, _AXES]
    d[:, 2] = wrap_angle(d[:, 2])
    ok = np.isfinite(d).all(1) & np.isfinite(vc).all(1)
    d2 = np.where(ok[:, None], d, 0.0) ** 2 / (vp + vc)
    use = ok & (d2.sum(1) <= gate)
    gain = np.where(use[:, None], vp / (vp + vc), 0.0)
    out, cov = prior.copy(), pcov.copy()
    out[:, _AXES] = prior[:, _AXES] + gain * np.where(use[:, None], d, 0.0)
    out[:, 3] = wrap_angle(out[:, 3])
    fused_var = np.where(use[:, None], vp * vc / (vp + vc), pcov[:, _AXES, _AXES])
    cov[np.ix_(use, _AXES, _AXES)] = 0.0
    cov[:, _AXES, _AXES] = fused_var
    return out, cov, use


class TrackMatcher(WrappedMatcher):
    """A matcher whose prior is fused with the last frame's bearing-corrected poses.

    Args:
        base: any :class:`~amber_loc.matching.matcher.Matcher`.
        filt: :class:`TrackFilter` settings; refine: :class:`~.joint.JointRefine` settings of
            the per-frame correction (step 5 of the module docstring).

    After a call, ``last_fused`` (N,) bool says which robots' priors were fused and
    ``last_prior`` holds the (poses, covariances) the base matcher was first given.
    """

    def __init__(self, base: Matcher, filt: TrackFilter | None = None,
                 refine: JointRefine | None = None) -> None:
        self.base, self.filt, self.refine = base, filt or TrackFilter(), refine or JointRefine()
        self._carried: tuple[float, np.ndarray, np.ndarray] | None = None
        self._since_start = 0
        self.last_fused: np.ndarray | None = None
        self.last_prior: tuple[np.ndarray, np.ndarray] | None = None

    def __repr__(self) -> str:
        return f"TrackMatcher(base={self.base!r}, filt={self.filt}, refine={self.refine})"

    def reset(self) -> None:
        super().reset()
        self._carried, self.last_fused, self.last_prior = None, None, None

    def associate(self, frame, poses, cov=None, truth=None) -> np.ndarray:
        poses = np.asarray(poses, float)
        pcov = prior_covariance(cov, poses.shape[0], self.refine)
        fused, fcov, moved = self._prior(frame, poses, pcov)
        self._since_start = self._since_start + 1 if moved is not None else 0
        self.last_prior = (fused, fcov)
        out = self._base(frame, fused, fcov, truth)
        est, ecov = joint_correction(frame, fused, fcov, out, self.refine)
        if self._since_start < self.filt.start_frames and (out >= 0).any():
            self.base.forget_last()
            out = self._base(frame, est, ecov, truth)
            est, ecov = joint_correction(frame, fused, fcov, out, self.refine)
        edges = _edges(frame, out, est)  # the corrected poses' usable matches, used twice
        if self.filt.inflate:
            ecov = inflate_by_residuals(frame, est, ecov, out, self.refine, edges)
        if self.filt.hold_unobserved:
            m_est, m_cov = moved if moved is not None else (None, None)
            est, ecov = hold_unobserved(frame, out, est, ecov, m_est, m_cov, edges)
        self._carried = (float(frame.time), est, ecov)
        self.last_scores = self.base.last_scores
        return out

    def _base(self, frame: MeasurementFrame, poses: np.ndarray, cov: np.ndarray,
              truth) -> np.ndarray:
        """Step 4: the base matcher's association, visibility-checked."""
        out = self.base.associate(frame, poses, cov, truth)
        if self.filt.visibility and not self.base.models_visibility:
            out = visibility_check(frame, poses, cov, out)
        return out

    def _prior(self, frame: MeasurementFrame, poses: np.ndarray, pcov: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray] | None]:
        """Steps 1-3 of the module docstring: the fused prior (the prior itself when nothing
        was carried), its covariance, and the carried poses and covariances as aligned (N, 4),
        (N, 4, 4) (None when nothing was carried)."""
        n = poses.shape[0]
        self.last_fused = np.zeros(n, bool)
        if self._carried is None:
            return poses, pcov, None
        t0, est, ecov = self._carried
        dt = float(frame.time) - t0
        if est.shape[0] != n or not 0.0 < dt <= self.filt.max_gap:
            return poses, pcov, None
        f = self.filt
        moved, mcov = propagate(est, ecov, frame, dt, REF_MAP, f.vel_sigma, f.yaw_rate_sigma,
                                f.walk_sigma, f.walk_yaw_sigma)
        good = np.isfinite(moved).all(1) & np.isfinite(poses).all(1)
        w_pos, w_yaw = (np.nan_to_num(np.where(good, 1.0 / np.clip(
            pcov[:, k, k] + mcov[:, k, k], 1e-12, None), 0.0), nan=0.0, posinf=0.0)
            for k in (0, 3))
        moved = rigid_align(np.where(good[:, None], moved, 0.0), poses, w_pos, w_yaw)
        moved[~good] = np.nan
        fused, fcov, self.last_fused = fuse_priors(poses, pcov, moved, mcov, f.gate)
        return fused, fcov, (moved, mcov)
