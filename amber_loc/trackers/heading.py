"""Heading from motion: a map-frame check that a robot drives where its heading says.

A single-tag robot's heading is not measured by its ranges; it is inferred from how odometry
(body-frame velocity) and the range-fixed positions move together. An optimization tracker that
once settles on a wrong heading (a wrong bearing association while the heading was still
unknown, say) is then confidently wrong: its small heading variance lets the position
innovations move the position, not the heading.

:class:`MotionHeadingCheck` compares, per robot, the map-frame displacement of the estimate over
the last ``min_travel`` metres of odometry with the odometry displacement rotated by the
estimated heading. When the two are about as long (0.6 to 1.5 times: not a wheel slip, a push
or an estimate still converging) and their directions differ by more than ``max_error``, the
heading is off by that angle: :meth:`update` returns the correction (NaN where
there is none), and the window restarts.
"""

from __future__ import annotations

import numpy as np

from amber_env.measurements import MeasurementFrame

__all__ = ["MotionHeadingCheck"]


def _angle(v: np.ndarray) -> np.ndarray:
    return np.arctan2(v[..., 1], v[..., 0])


class MotionHeadingCheck:
    """Per-robot windows of estimated versus odometry displacement (map frame).

    Args:
        min_travel: odometry distance (m) a window needs before it is judged.
        max_error: direction mismatch (rad) above which the heading is corrected.
        max_age: a window older than this (s) restarts unjudged (slow or stopped robots).
    """

    def __init__(self, min_travel: float = 0.5, max_error: float = np.radians(45.0),
                 max_age: float = 8.0) -> None:
        self.min_travel, self.max_error, self.max_age = min_travel, max_error, max_age
        self.start = np.zeros((0, 2))
        self.odo = np.zeros((0, 2))
        self.age = np.zeros(0)

    def restart(self, poses: np.ndarray, robots: np.ndarray | None = None) -> None:
        """Start new windows at ``poses`` (N, 4) for ``robots`` (default: all)."""
        n = poses.shape[0]
        if self.start.shape[0] != n:
            self.start, self.odo, self.age = np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n)
        sel = np.arange(n) if robots is None else robots
        self.start[sel] = poses[sel, :2]
        self.odo[sel] = 0.0
        self.age[sel] = 0.0

    def update(self, poses: np.ndarray, frame: MeasurementFrame, dt: float) -> np.ndarray:
        """Judge the windows on the last estimate ``poses`` (N, 4), then advance them by this
        frame's odometry over ``dt`` rotated by the estimated headings. Returns (N,) heading
        corrections in rad (NaN: none); a corrected robot's window restarts."""
        n = poses.shape[0]
        if self.start.shape[0] != n:
            self.restart(poses)
        out = np.full(n, np.nan)
        moved = poses[:, :2] - self.start
        ready = np.linalg.norm(self.odo, axis=1) >= self.min_travel
        ratio = np.linalg.norm(moved, axis=1) / np.maximum(np.linalg.norm(self.odo, axis=1),
                                                           1e-9)
        judge = ready & (ratio > 0.6) & (ratio < 1.5)  # else: slip, a push or a jumpy estimate
        err = np.angle(np.exp(1j * (_angle(moved) - _angle(self.odo))))
        fix = judge & (np.abs(err) > self.max_error)
        out[fix] = err[fix]
        odo = frame.odometry
        self.restart(poses, np.flatnonzero(ready | (self.age > self.max_age) | ~odo.valid))
        yaw = poses[:, 3] + np.nan_to_num(out)
        c, s = np.cos(yaw), np.sin(yaw)
        v = np.where(odo.valid[:, None], odo.velocity[:, :2], 0.0)
        self.odo += dt * np.column_stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]])
        self.age += dt
        return out
