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
0.6 to 1.5 (not a wheel slip, a push or an estimate still converging); when the fitted heading
differs from the estimate by more than the error bound, :meth:`MotionHeadingCheck.update`
returns the difference (NaN where there is none), and the window restarts. A robot whose
heading no fit has confirmed yet (since its start, :meth:`restart`) is judged sooner
(``unsure_travel``) and against a tighter bound (``unsure_error``): the first heading of a
single-tag robot comes from motion, not from a guess that later has to be undone.
"""

from __future__ import annotations

import numpy as np

from amber_env.measurements import MeasurementFrame

__all__ = ["MotionHeadingCheck"]


def _wrap(a: np.ndarray | float) -> np.ndarray:
    return np.angle(np.exp(1j * np.asarray(a, float)))


class MotionHeadingCheck:
    """Per-robot windows of estimated positions versus dead-reckoned odometry (map frame).

    Args:
        min_travel: odometry distance (m) from the window's start before a confirmed robot's
            window is judged.
        max_error: heading mismatch (rad) above which a confirmed heading is corrected.
        max_age: a window older than this (s) restarts unjudged (slow or stopped robots).
        unsure_travel, unsure_error: the same for a robot no fit has confirmed yet.
    """

    def __init__(self, min_travel: float = 0.5, max_error: float = np.radians(20.0),
                 max_age: float = 8.0, unsure_travel: float = 0.25,
                 unsure_error: float = np.radians(10.0)) -> None:
        self.min_travel, self.max_error, self.max_age = min_travel, max_error, max_age
        self.unsure_travel, self.unsure_error = unsure_travel, unsure_error
        self.confirmed = np.zeros(0, bool)
        self._p: list[list[complex]] = []
        self._d: list[list[complex]] = []
        self.odo = np.zeros(0, complex)  # dead-reckoned position in the window-start frame
        self.phi = np.zeros(0)  # dead-reckoned heading increment
        self.age = np.zeros(0)

    def _resize(self, n: int) -> None:
        self.confirmed = np.zeros(n, bool)
        self._p, self._d = [[] for _ in range(n)], [[] for _ in range(n)]
        self.odo, self.phi, self.age = np.zeros(n, complex), np.zeros(n), np.zeros(n)

    def restart(self, poses: np.ndarray, robots: np.ndarray | None = None,
                unconfirm: bool = True) -> None:
        """Start new windows for ``robots`` (default: all) of ``poses`` (N, 4); with
        ``unconfirm`` their headings count as unconfirmed again (a re-initialized view)."""
        n = poses.shape[0]
        if self.confirmed.shape[0] != n:
            self._resize(n)
        sel = np.arange(n) if robots is None else np.asarray(robots, np.int64)
        for i in sel:
            self._p[i], self._d[i] = [], []
        self.odo[sel], self.phi[sel], self.age[sel] = 0.0, 0.0, 0.0
        if unconfirm:
            self.confirmed[sel] = False

    def _fit(self, i: int) -> tuple[float, float]:
        """(heading now, scale) of robot ``i``'s window (see the module docstring)."""
        p, d = np.asarray(self._p[i]), np.asarray(self._d[i])
        z = np.sum(np.conj(d - d.mean()) * (p - p.mean()))
        den = float(np.sum(np.abs(d - d.mean()) ** 2))
        return float(np.angle(z)) + float(self.phi[i]), abs(z) / max(den, 1e-12)

    def update(self, poses: np.ndarray, frame: MeasurementFrame, dt: float) -> np.ndarray:
        """Add the last estimate ``poses`` (N, 4) to the windows and judge the ready ones, then
        dead-reckon this frame's odometry over ``dt``. Returns (N,) heading corrections in rad
        (NaN: none); a judged robot's window restarts."""
        n = poses.shape[0]
        if self.confirmed.shape[0] != n:
            self._resize(n)
        out = np.full(n, np.nan)
        for i in range(n):
            self._p[i].append(complex(poses[i, 0], poses[i, 1]))
            self._d[i].append(complex(self.odo[i]))
        travel = np.abs(self.odo)
        ready = travel >= np.where(self.confirmed, self.min_travel, self.unsure_travel)
        for j in np.flatnonzero(ready):
            i = int(j)
            heading, scale = self._fit(i)
            if not 0.6 < scale < 1.5:
                continue
            err = float(_wrap(heading - poses[i, 3]))
            if abs(err) > (self.max_error if self.confirmed[i] else self.unsure_error):
                out[i] = err
            self.confirmed[i] = True
        odo = frame.odometry
        self.restart(poses, np.flatnonzero(ready | (self.age > self.max_age) | ~odo.valid),
                     unconfirm=False)
        v = np.where(odo.valid[:, None], odo.velocity[:, :2], 0.0)
        w = np.where(odo.valid, odo.yaw_rate, 0.0)
        self.odo += dt * np.exp(1j * self.phi) * (v[:, 0] + 1j * v[:, 1])
        self.phi += dt * w
        self.age += dt
        return out
