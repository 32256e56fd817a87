"""Heading from motion: a map-frame check that a robot drives where its heading says.

A single-tag robot's heading is not measured by its ranges; it is inferred from how odometry
(body-frame velocity and yaw rate) and the range-fixed positions move together. An optimization
tracker that once settles on a wrong heading (a bearing vote on the rough first positions, say)
is then confidently wrong: its small heading variance lets the position innovations move the
position, not the heading.

:class:`MotionHeadingCheck` keeps, per robot, a window of the estimated map-frame positions
:math:`p_k` and of the odometry dead-reckoned in the body frame at the window's start (positions
:math:`d_k`, heading increments :math:`\\phi_k`, from odometry alone, so a heading estimate that
changes inside the window does not enter). Once the odometry has carried the robot ``travel``
metres from the window's start, the heading :math:`\\theta_0` at the start is the 2-D Procrustes
rotation of the centred tracks (complex numbers):

.. math::
    \\theta_0 = \\arg \\sum_k \\overline{(d_k - \\bar d)}\\,(p_k - \\bar p), \\qquad
    s = \\frac{|\\sum_k \\overline{(d_k - \\bar d)}(p_k - \\bar p)|}{\\sum_k |d_k - \\bar d|^2},

and the heading now is :math:`\\theta_0 + \\phi_K`. The fit is judged when the scale :math:`s` is
0.6 to 1.5 (not a wheel slip, a push or an estimate still converging) and, with ``max_misfit``,
when the track is a rotated copy of the odometry, its relative misfit

.. math::
    m = \\sqrt{\\frac{\\sum_k |(p_k - \\bar p) - s e^{i\\theta_0}(d_k - \\bar d)|^2}
                     {\\sum_k |d_k - \\bar d|^2}}

at most ``max_misfit`` (a track that jumps about its rotated odometry fits some rotation, but
not one to trust: in the anchor-free lab's control loop, robot-frame fits with m above 0.3
turned a heading the wrong way more often than the right one); when the fitted heading
differs from the estimate by more than the error bound, :meth:`MotionHeadingCheck.update`
returns the difference (NaN where there is none), and the window restarts. A robot whose
heading no fit has confirmed yet (since its start, :meth:`restart`) is judged sooner
(``unsure_travel``) and against a tighter bound (``unsure_error``): the first heading of a
single-tag robot comes from motion, not from a guess that later has to be undone.
"""

from __future__ import annotations

import numpy as np

from amber_env.measurements import MeasurementFrame

from .motion_window import OdometryWindows, track_rotation

__all__ = ["MotionHeadingCheck", "ViewHeadingCheck"]


def _wrap(a: np.ndarray | float) -> np.ndarray:
    return np.angle(np.exp(1j * np.asarray(a, float)))


class MotionHeadingCheck(OdometryWindows):
    """Per-robot windows of estimated positions versus dead-reckoned odometry (map frame).

    Args:
        min_travel: odometry distance (m) from the window's start before a confirmed robot's
            window is judged.
        max_error: heading mismatch (rad) above which a confirmed heading is corrected.
        max_age: a window older than this (s) restarts unjudged (slow or stopped robots).
        unsure_travel, unsure_error: the same for a robot no fit has confirmed yet.
        max_misfit: a fit whose relative misfit (module docstring) exceeds it is not judged
            (``None``: every fit is).
    """

    def __init__(self, min_travel: float = 0.5, max_error: float = np.radians(20.0),
                 max_age: float = 8.0, unsure_travel: float = 0.25,
                 unsure_error: float = np.radians(10.0), max_misfit: float | None = None
                 ) -> None:
        super().__init__(max_age)
        self.min_travel, self.max_error = min_travel, max_error
        self.unsure_travel, self.unsure_error = unsure_travel, unsure_error
        self.max_misfit = max_misfit

    def _resize(self, n: int) -> None:
        super()._resize(n)
        self.confirmed = np.zeros(n, bool)

    def restart(self, poses: np.ndarray, robots: np.ndarray | None = None,
                unconfirm: bool = True) -> None:
        """Start new windows for ``robots`` (default: all) of ``poses`` (N, 4); with
        ``unconfirm`` their headings count as unconfirmed again (a re-initialized view)."""
        if self.size != poses.shape[0]:
            self._resize(poses.shape[0])
        self.clear(robots)
        if unconfirm:
            self.confirmed[np.arange(self.size) if robots is None else robots] = False

    def _fit(self, i: int) -> tuple[float, float, float]:
        """(heading now, scale, relative misfit) of robot ``i``'s window (module docstring)."""
        p3, d, _ = self.window(i)
        p = p3[:, 0] + 1j * p3[:, 1]
        z = track_rotation(p, d)
        den = max(float(np.sum(np.abs(d - d.mean()) ** 2)), 1e-12)
        res = (p - p.mean()) - (z / den) * (d - d.mean())
        misfit = float(np.sqrt(np.sum(np.abs(res) ** 2) / den))
        return float(np.angle(z)) + float(self.phi[i]), abs(z) / den, misfit

    def update(self, poses: np.ndarray, frame: MeasurementFrame, dt: float) -> np.ndarray:
        """Add the last estimate ``poses`` (N, 4) to the windows and judge the ready ones, then
        dead-reckon this frame's odometry over ``dt``. Returns (N,) heading corrections in rad
        (NaN: none); a judged robot's window restarts."""
        self.record(poses)
        out = np.full(poses.shape[0], np.nan)
        ready = np.abs(self.odo) >= np.where(self.confirmed, self.min_travel, self.unsure_travel)
        for j in np.flatnonzero(ready):
            i = int(j)
            heading, scale, misfit = self._fit(i)
            if not 0.6 < scale < 1.5 or (self.max_misfit is not None
                                         and misfit > self.max_misfit):
                continue
            err = float(_wrap(heading - poses[i, 3]))
            if abs(err) > (self.max_error if self.confirmed[i] else self.unsure_error):
                out[i] = err
            self.confirmed[i] = True
        self.advance(frame, dt, ready)
        return out


class ViewHeadingCheck(MotionHeadingCheck):
    """:class:`MotionHeadingCheck` for a robot-frame view (reference ``ref`` at the origin).

    A robot-frame view moves with its reference, so its poses are first carried into a frame
    that does not: the reference's own odometry dead-reckoned from the view's start (pose
    :math:`(z_r, \\theta_r)`, complex position), every pose mapped by
    :math:`p \\mapsto z_r + e^{i\\theta_r} p`, :math:`\\psi \\mapsto \\psi + \\theta_r`. That
    frame drifts with the reference's odometry, which the short windows (``travel`` metres of
    the judged robot) barely see. Heading corrections are differences, the same in both frames.
    """

    def __init__(self, ref: int, max_misfit: float | None = None, **kwargs: float) -> None:
        super().__init__(max_misfit=max_misfit, **kwargs)
        self.ref = ref
        self.origin, self.theta = 0j, 0.0

    def restart(self, poses: np.ndarray, robots: np.ndarray | None = None,
                unconfirm: bool = True) -> None:
        if robots is None:
            self.origin, self.theta = 0j, 0.0
        super().restart(poses, robots, unconfirm)

    def update(self, poses: np.ndarray, frame: MeasurementFrame, dt: float) -> np.ndarray:
        rot = np.exp(1j * self.theta)
        xy = self.origin + rot * (poses[:, 0] + 1j * poses[:, 1])
        fixed = np.column_stack([xy.real, xy.imag, poses[:, 2], poses[:, 3] + self.theta])
        out = super().update(fixed, frame, dt)
        out[self.ref] = np.nan  # the reference's heading is the view's gauge
        odo = frame.odometry
        if odo.valid[self.ref]:
            v = odo.velocity[self.ref]
            self.origin += dt * rot * (v[0] + 1j * v[1])
            self.theta += dt * float(odo.yaw_rate[self.ref])
        return out
