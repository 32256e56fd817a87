"""Classic anchor-based filter: multilateration to initialize, then one EKF per robot.

State per robot: ``s = (x, y, z, yaw)`` in the map frame, covariance ``P``.

Prediction with odometry (body velocity ``v``, yaw rate ``w``, over ``dt``)::

    x += dt (cos(yaw) v_x - sin(yaw) v_y),  y += dt (sin(yaw) v_x + cos(yaw) v_y),
    z += dt v_z,  yaw += dt w,   P = F P F^T + Q

With no odometry the model is a random walk with ``q_walk`` (m/s, rad/s) spectral density.

Update with every valid tag-anchor range ``r = ||p + R(yaw) a - q|| + n``, ``n ~ N(0, sigma^2)``
(jointly, one Kalman update per robot per frame). Ranges whose normalized innovation exceeds a
chi-square gate (``gate``, default 99.9 % of chi2(1)) are rejected (NLOS, outliers), as is a
frame whose joint NIS is implausible. A robot that loses all anchors for ``reinit_after``
seconds re-initializes by multilateration.

Multilateration: each tag position by linear least squares from its anchor ranges (z fixed at
``ground_z`` when the anchors lie near one plane of any orientation, which mirrors the solution
through it), made robust by trying
subsets and keeping the solution with most inliers (within ``inlier_m``), then the pose from the
tag positions (2-D Kabsch for yaw when the robot has two or more tags, else yaw unknown). A robot
whose ranges are all gated out (or absent) for ``reinit_after`` seconds is re-initialized: the
filter cannot lock onto a wrong fix.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from amber_env.checked import Checked, num
from amber_env.measurements import GroundTruth, MeasurementFrame

from .base import UNKNOWN_VAR, Estimate, map_view

__all__ = ["EKFTracker", "EKFOptions", "multilaterate", "robust_multilaterate",
           "anchors_coplanar"]


@dataclass(frozen=True)
class EKFOptions(Checked):
    """EKF noise, gating and initialization settings (validated: positive where noted)."""

    range_sigma: float = num(0.1, 0.0, lo_open=True, finite=True)
    bias: float = num(0.0, finite=True)
    gate: float = num(10.83, 0.0, lo_open=True, finite=True)  # chi2(1) at 99.9 %
    q_odom_vel: float = num(0.05, 0.0, lo_open=True, finite=True)
    q_odom_yaw: float = num(0.05, 0.0, lo_open=True, finite=True)
    q_walk: float = num(1.0, 0.0, lo_open=True, finite=True)
    q_walk_yaw: float = num(0.5, 0.0, lo_open=True, finite=True)
    ground_z: float = num(0.0, finite=True)
    reinit_after: float = num(2.0, 0.0, lo_open=True, finite=True)
    inlier_m: float = num(0.5, 0.0, lo_open=True, finite=True)


def anchors_coplanar(anchors: np.ndarray, tol: float = 0.1) -> bool:
    """The anchors lie near one plane (any orientation: e.g. two walls' rows at two heights),
    which leaves a mirror ambiguity for 3-D multilateration. RMS distance to the best plane."""
    if anchors.shape[0] < 4:
        return True
    sv = np.linalg.svd(anchors - anchors.mean(0), compute_uv=False)
    return bool(sv[-1] / np.sqrt(anchors.shape[0]) < tol)


def multilaterate(anchors: np.ndarray, ranges: np.ndarray,
                  fixed_z: float | None = None) -> np.ndarray | None:
    """Point from ranges to >= 4 (3-D) or >= 3 (``fixed_z``) anchors by linear least squares.

    Shapes: anchors (K, 3), ranges (K,) -> (3,) or None when under-determined.
    """
    dims = 2 if fixed_z is not None else 3
    if len(ranges) < dims + 1:
        return None
    a = anchors.copy()
    r2 = ranges ** 2
    if fixed_z is not None:
        r2 = r2 - (a[:, 2] - fixed_z) ** 2
    a0, r0 = a[0, :dims], r2[0]
    lhs = 2.0 * (a[1:, :dims] - a0)
    rhs = r0 - r2[1:] + (a[1:, :dims] ** 2).sum(1) - (a0 ** 2).sum()
    sol, *_ = np.linalg.lstsq(lhs, rhs, rcond=None)
    if np.linalg.matrix_rank(lhs) < dims or not np.isfinite(sol).all():
        return None
    return np.append(sol, fixed_z) if fixed_z is not None else sol


def robust_multilaterate(anchors: np.ndarray, ranges: np.ndarray, fixed_z: float | None,
                         inlier_m: float, rng: np.random.Generator) -> np.ndarray | None:
    """:func:`multilaterate` on random minimal-plus-one subsets; the fit with most inliers,
    refitted on them. With no more ranges than unknowns + 1 there is nothing to vote with: the
    one fit is kept only if every range is within ``3 inlier_m`` of it (the linear solve of
    range *differences* can land far away, 290 m in one anchored-lab episode, when one of four
    ranges is an outlier)."""
    need = (3 if fixed_z is not None else 4)
    if len(ranges) <= need:  # no redundancy to vote with: keep the fit only if it explains them
        p = multilaterate(anchors, ranges, fixed_z)
        fits = p is not None and np.abs(np.linalg.norm(anchors - p, axis=1) - ranges).max() \
            < 3.0 * inlier_m
        return p if fits else None
    best, best_in = None, np.zeros(len(ranges), bool)
    for _ in range(24):
        pick = rng.choice(len(ranges), need, replace=False)
        p = multilaterate(anchors[pick], ranges[pick], fixed_z)
        if p is None:
            continue
        inl = np.abs(np.linalg.norm(anchors - p, axis=1) - ranges) < inlier_m
        if inl.sum() > best_in.sum():
            best, best_in = p, inl
    if best is None or best_in.sum() < need:
        return None
    return multilaterate(anchors[best_in], ranges[best_in], fixed_z)


class EKFTracker:
    """Map-frame EKF per robot on tag-anchor ranges; without anchors, the relative EKF of
    :func:`relative_ekf` (every robot's view, one joint information-form update per frame)."""

    name = "ekf"

    def __init__(self, options: EKFOptions | None = None) -> None:
        self.opt = options or EKFOptions()
        self._rel: Any = None  # the relative filter, built on the first anchor-free frame
        self.reset()

    def _relative(self) -> Any:
        if self._rel is None:
            self._rel = relative_ekf(self.opt)
        return self._rel

    def reset(self) -> None:
        self.s = np.zeros((0, 4))
        self.P = np.zeros((0, 4, 4))
        self.alive = np.zeros(0, bool)
        self.last_fix = np.zeros(0)
        self.t_prev: float | None = None
        self._rng = np.random.default_rng(0)  # subset choice in robust multilateration
        self._rel = None

    # ---- one frame -------------------------------------------------------------------------
    def update(self, frame: MeasurementFrame, truth: GroundTruth | None = None) -> Estimate:
        lay = frame.layout
        if lay.num_anchors == 0:
            return self._relative().update(frame, truth)
        n = lay.num_robots
        if self.s.shape[0] != n:
            self.s, self.P = np.zeros((n, 4)), np.tile(UNKNOWN_VAR * np.eye(4), (n, 1, 1))
            self.alive, self.last_fix = np.zeros(n, bool), np.full(n, -np.inf)
        dt = 0.0 if self.t_prev is None else max(frame.time - self.t_prev, 0.0)
        self.t_prev = frame.time
        self._predict(frame, dt)
        rejected = 0
        for i in range(n):
            rows = self._ranges_of(frame, i)
            received = len(rows[2])  # ranges (rows[0] holds the (K, 3) tag offsets)
            accepted = False
            if not self.alive[i]:
                self._init(frame, i, rows)
                accepted = bool(self.alive[i])
            elif received:
                bad = self._correct(i, *rows)
                rejected += bad
                accepted = bad < received
            if received and accepted:
                self.last_fix[i] = frame.time
            if self.alive[i] and frame.time - self.last_fix[i] > self.opt.reinit_after:
                self.alive[i] = False
        cov = np.where(self.alive[:, None, None], self.P, UNKNOWN_VAR * np.eye(4))
        return map_view(frame.time, self.s.copy(), cov, self.alive.copy(),
                        rejected_ranges=rejected)

    def _ranges_of(self, frame: MeasurementFrame, robot: int):
        return anchor_ranges_of(frame, robot, self.opt.bias)

    def _predict(self, frame: MeasurementFrame, dt: float) -> None:
        if dt <= 0:
            return
        o, opt = frame.odometry, self.opt
        s, P = self.s, self.P
        c, si = np.cos(s[:, 3]), np.sin(s[:, 3])
        v = np.where(o.valid[:, None], o.velocity, 0.0)
        w = np.where(o.valid, o.yaw_rate, 0.0)
        s[:, 0] += dt * (c * v[:, 0] - si * v[:, 1])
        s[:, 1] += dt * (si * v[:, 0] + c * v[:, 1])
        s[:, 2] += dt * v[:, 2]
        s[:, 3] = (s[:, 3] + dt * w + np.pi) % (2 * np.pi) - np.pi
        F = np.tile(np.eye(4), (s.shape[0], 1, 1))
        F[:, 0, 3] = dt * (-si * v[:, 0] - c * v[:, 1])
        F[:, 1, 3] = dt * (c * v[:, 0] - si * v[:, 1])
        qv = np.where(o.valid, opt.q_odom_vel, opt.q_walk) ** 2 * dt
        qw = np.where(o.valid, opt.q_odom_yaw, opt.q_walk_yaw) ** 2 * dt
        Q = np.zeros_like(F)
        Q[:, 0, 0] = Q[:, 1, 1] = Q[:, 2, 2] = qv
        Q[:, 3, 3] = qw
        self.P = F @ P @ np.swapaxes(F, 1, 2) + Q

    def _init(self, frame: MeasurementFrame, i: int, rows) -> None:
        _, anchors, ranges, tags = rows
        coplanar = anchors_coplanar(frame.layout.anchor_positions)
        fix = locate_robot(anchors, ranges, tags, frame.layout.tag_offsets, coplanar,
                           self.opt.ground_z, self.opt.inlier_m, self._rng)
        if fix is None:
            return
        self.s[i], self.P[i] = fix[0], np.diag(fix[1])
        if coplanar:
            self.P[i, 2, 2] = 1.0
        self.alive[i] = True

    def _correct(self, i: int, offsets, anchors, ranges, tags) -> int:
        s, P, sig2 = self.s[i], self.P[i], self.opt.range_sigma ** 2
        c, si = np.cos(s[3]), np.sin(s[3])
        world = s[:3] + np.column_stack([c * offsets[:, 0] - si * offsets[:, 1],
                                         si * offsets[:, 0] + c * offsets[:, 1], offsets[:, 2]])
        d = world - anchors
        pred = np.maximum(np.linalg.norm(d, axis=1), 1e-6)
        u = d / pred[:, None]
        dyaw = np.column_stack([-si * offsets[:, 0] - c * offsets[:, 1],
                                c * offsets[:, 0] - si * offsets[:, 1]])
        H = np.column_stack([u, (u[:, :2] * dyaw).sum(1)])
        innov = ranges - pred
        S_diag = np.einsum("ij,jk,ik->i", H, P, H) + sig2
        keep = innov ** 2 / S_diag < self.opt.gate
        if not keep.any():
            return int(innov.size)
        H, innov = H[keep], innov[keep]
        S = H @ P @ H.T + sig2 * np.eye(innov.size)
        K = np.linalg.solve(S, H @ P).T
        s_new = s + K @ innov
        s_new[3] = (s_new[3] + np.pi) % (2 * np.pi) - np.pi
        IKH = np.eye(4) - K @ H
        self.s[i] = s_new
        self.P[i] = IKH @ P @ IKH.T + sig2 * K @ K.T  # Joseph form
        return int((~keep).sum())


def relative_ekf(opt: EKFOptions):
    """The EKF for anchor-free layouts, in every robot's frame: prediction by odometry with
    Jacobian covariance propagation, then ONE Gauss-Newton step of the frame's measurement
    factors from the prior mean with the prior as information — exactly the information-form
    Kalman update (x+ = x- + (P^-1 + H^T R^-1 H)^-1 H^T R^-1 (z - h(x-)), P+ = (P^-1 + H^T R^-1
    H)^-1) — with chi-square-like innovation gating (``sqrt(gate)`` predicted sigmas), no robust
    loss, and nearest-neighbour bearing association. Cross-covariances between robots are kept
    within a frame's update but not across frames (per-robot marginal blocks are stored).
    Without the PGO tracker's cost consensus (measured: lab-los 2.265 -> 4.788 m with it, 400
    test frames; its unrobust one-step costs do not rank the views)."""
    from .pgo import PGOOptions, PGOTracker
    return PGOTracker(PGOOptions(range_sigma=opt.range_sigma, bias=opt.bias, iterations=1,
                                 method="gauss_newton", robust=False,
                                 gate_sigma=float(np.sqrt(opt.gate)), gate_frames="all",
                                 q_vel=opt.q_odom_vel,
                                 q_yaw=opt.q_odom_yaw, q_walk=opt.q_walk,
                                 q_walk_yaw=opt.q_walk_yaw, cost_consensus=False,
                                 start_hypotheses=1))


def anchor_ranges_of(frame: MeasurementFrame, robot: int, bias: float = 0.0):
    """Valid tag-anchor ranges initiated by ``robot``'s tags: body offsets (K, 3), anchor
    positions (K, 3), ranges minus ``bias`` (K,) and tag indices (K,)."""
    lay, r = frame.layout, frame.ranges
    owner, slot = lay.sensor_owner, lay.sensor_slot
    ok = r.valid & np.isfinite(r.value) & (r.rx < lay.num_anchors) & (r.tx < lay.num_sensors)
    ok &= owner[np.minimum(r.tx, lay.num_sensors - 1)] == robot
    tags = slot[r.tx[ok]]
    return (lay.tag_offsets[tags], lay.anchor_positions[r.rx[ok]], r.value[ok] - bias, tags)


def locate_robot(anchors: np.ndarray, ranges: np.ndarray, tags: np.ndarray,
                 tag_offsets: np.ndarray, coplanar: bool, ground_z: float, inlier_m: float,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray] | None:
    """Pose (4,) and diagonal variance (4,) of one robot from its tag-anchor ranges (robust
    multilateration of every tag, then :func:`_pose_from_tags`); None when no tag is fixed."""
    pts, used = [], []
    for k in np.unique(tags):
        sel = tags == k
        z = ground_z + tag_offsets[k, 2] if coplanar else None
        p = robust_multilaterate(anchors[sel], ranges[sel], z, inlier_m, rng)
        if p is not None:
            pts.append(p)
            used.append(k)
    if not pts:
        return None
    return _pose_from_tags(np.array(pts), tag_offsets[used])


def _pose_from_tags(world_tags: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose and diagonal variance from tag world positions (K, 3) and body offsets (K, 3)."""
    if len(world_tags) >= 2 and np.ptp(offsets[:, :2], axis=0).max() > 1e-3:
        cw, cb = world_tags[:, :2].mean(0), offsets[:, :2].mean(0)
        a, b = offsets[:, :2] - cb, world_tags[:, :2] - cw
        yaw = float(np.arctan2((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum(),
                               (a * b).sum()))
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s], [s, c]])
        xy = cw - rot @ cb
        z = float((world_tags[:, 2] - offsets[:, 2]).mean())
        return np.array([xy[0], xy[1], z, yaw]), np.array([0.25, 0.25, 0.25, 0.5])
    p = world_tags[0] - offsets[0]
    return np.array([p[0], p[1], p[2], 0.0]), np.array([0.25, 0.25, 0.25, np.pi ** 2])
