"""The anchor-plane mirror: a map-frame check of which side of coplanar anchors a robot is on.

Ranges to anchors that lie in one plane (a tunnel's two wall rows at two heights, a ceiling
grid) are the same for a point and its mirror image across that plane, so multilateration and
every later range update leave the side free: only motion decides it. A robot initialized on
the wrong side (the coplanar-anchor fix pins z to the ground, which for a flying robot lands
near its mirror image) moves, in the estimate, opposite to its odometry along the plane's
normal, and the odometry prior alone pulls it across slowly (tunnel-fly, PGO: 2.7 m for the
first 60 frames).

:class:`AnchorMirrorCheck` keeps, per robot, a window of estimated positions :math:`p_k` and of
odometry dead-reckoned on its own in the frame of the window's start (horizontal :math:`d_k`
as complex numbers with the heading increment, vertical :math:`h_k`). Once the odometry has
carried the robot ``travel`` metres, each hypothesis :math:`q_k` (the estimate, and its mirror
:math:`q_k = p_k - 2 ((p_k - c) \\cdot n) n` across the anchor plane through :math:`c` with
normal :math:`n`) is fitted to the odometry with its own best heading (the 2-D Procrustes
rotation of the centred horizontal tracks, as :class:`~.heading.MotionHeadingCheck`), and its
residual is

.. math::
    r = \\sum_k |\\tilde q_k^{xy} - e^{i\\theta} \\tilde d_k|^2 + (\\tilde q_k^z - \\tilde h_k)^2

(tildes: centred). The robot is flipped when the mirror explains the motion clearly better
(``r_mirror < ratio * r``) and the estimate clearly does not (RMS residual above
``min_rms``); a window grows until one side fits clearly better (or ``max_age``).
"""

from __future__ import annotations

import numpy as np

from amber_env.measurements import MeasurementFrame

from .motion_window import OdometryWindows, track_rotation

__all__ = ["AnchorMirrorCheck", "anchor_plane"]


def anchor_plane(anchors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centroid (3,), unit normal (3,)) of the best plane through ``anchors`` (K, 3)."""
    c = anchors.mean(0)
    _, _, vt = np.linalg.svd(anchors - c)
    return c, vt[-1] / np.linalg.norm(vt[-1])


class AnchorMirrorCheck(OdometryWindows):
    """Per-robot windows of estimated positions versus dead-reckoned odometry (map frame).

    Args:
        anchors: (K, 3) anchor positions (coplanar: :func:`~.ekf.anchors_coplanar`).
        travel: odometry distance (m, 3-D) from the window's start before it is judged.
        ratio: the mirror must fit with at most this fraction of the estimate's residual.
        min_rms: RMS residual (m) the estimate's fit must exceed before a flip.
        max_age: a window older than this (s) restarts unjudged.
    """

    def __init__(self, anchors: np.ndarray, travel: float = 1.0, ratio: float = 0.25,
                 min_rms: float = 0.05, max_age: float = 10.0) -> None:
        super().__init__(max_age)
        self.c, self.n = anchor_plane(np.asarray(anchors, float))
        self.travel, self.ratio, self.min_rms = travel, ratio, min_rms

    def mirror(self, points: np.ndarray) -> np.ndarray:
        """Points (..., 3) reflected across the anchor plane."""
        dist = (points - self.c) @ self.n
        return points - 2.0 * dist[..., None] * self.n

    def reflect_cov(self, cov: np.ndarray) -> np.ndarray:
        """A pose covariance (4, 4) with its position block reflected like :meth:`mirror`."""
        m = np.eye(4)
        m[:3, :3] -= 2.0 * np.outer(self.n, self.n)
        return m @ cov @ m.T

    def restart(self, poses: np.ndarray, robots: np.ndarray | None = None) -> None:
        """Start new windows for ``robots`` (default: all) of ``poses`` (N, 4)."""
        if self.size != poses.shape[0]:
            self._resize(poses.shape[0])
        self.clear(robots)

    @staticmethod
    def residual(q: np.ndarray, d: np.ndarray, h: np.ndarray) -> float:
        """Residual of a track ``q`` (K, 3) against odometry ``d`` (K,) complex and ``h`` (K,)
        after the best horizontal rotation (see the module docstring)."""
        qh = q[:, 0] + 1j * q[:, 1]
        z = track_rotation(qh, d)
        rot = np.exp(1j * np.angle(z)) if abs(z) > 0 else 1.0
        vz = (q[:, 2] - q[:, 2].mean()) - (h - h.mean())
        return float(np.sum(np.abs((qh - qh.mean()) - rot * (d - d.mean())) ** 2)
                     + np.sum(vz ** 2))

    def update(self, poses: np.ndarray, frame: MeasurementFrame, dt: float) -> np.ndarray:
        """Add the estimate ``poses`` (N, 4) to the windows, judge the ready ones, then
        dead-reckon this frame's odometry over ``dt``. Returns (N,) bool: robots to flip
        across the plane. A window grows until it decides (a flip, or the estimate fitting
        clearly better than its mirror) or grows older than ``max_age``: the two tracks
        differ only by the motion along the plane's normal, which may take a while."""
        self.record(poses)
        n = poses.shape[0]
        flip, done = np.zeros(n, bool), np.zeros(n, bool)
        for j in np.flatnonzero(np.hypot(np.abs(self.odo), self.vert) >= self.travel):
            i = int(j)
            p, d, h = self.window(i)
            r_est = self.residual(p, d, h)
            r_mir = self.residual(self.mirror(p), d, h)
            floor = self.min_rms ** 2 * len(p)
            flip[i] = r_mir < self.ratio * r_est and r_est > floor
            done[i] = flip[i] or (r_est < self.ratio * r_mir and r_mir > floor)
        self.advance(frame, dt, done)
        return flip
