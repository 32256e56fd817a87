"""Per-robot windows of estimated positions against odometry dead-reckoned on its own.

The map-frame motion checks (:class:`~.heading.MotionHeadingCheck`,
:class:`~.plane_mirror.AnchorMirrorCheck`) judge an estimate by how its track moves compared
with the robot's own odometry. :class:`OdometryWindows` keeps, per robot, the estimated
positions :math:`p_k` (3-D) and the odometry integrated in the body frame at the window's start
(horizontal :math:`d_k` as complex numbers, vertical :math:`h_k`, heading increment
:math:`\\phi`), so an estimated heading that changes inside the window does not enter.
:func:`track_rotation` is the 2-D Procrustes fit both checks use.
"""

from __future__ import annotations

import numpy as np

from amber_env.measurements import MeasurementFrame

__all__ = ["OdometryWindows", "track_rotation"]


def track_rotation(p: np.ndarray, d: np.ndarray) -> complex:
    """:math:`\\sum_k \\overline{(d_k - \\bar d)}\\,(p_k - \\bar p)` of a horizontal track ``p``
    (K,) and odometry ``d`` (K,), both complex: its angle is the rotation taking the centred
    odometry onto the centred track (least squares), its modulus over
    :math:`\\sum_k |d_k - \\bar d|^2` the scale."""
    return complex(np.sum(np.conj(d - d.mean()) * (p - p.mean())))


class OdometryWindows:
    """The windows of ``N`` robots; a window older than ``max_age`` (s) restarts.

    Attributes:
        odo: (N,) complex, horizontal odometry position in the window-start body frame (m).
        vert: (N,) vertical odometry displacement (m).
        phi: (N,) odometry heading increment (rad).
        age: (N,) window age (s).
    """

    def __init__(self, max_age: float) -> None:
        self.max_age = max_age
        self._resize(0)

    def _resize(self, n: int) -> None:
        self._p: list[list[np.ndarray]] = [[] for _ in range(n)]
        self._d: list[list[complex]] = [[] for _ in range(n)]
        self._h: list[list[float]] = [[] for _ in range(n)]
        self.odo, self.vert = np.zeros(n, complex), np.zeros(n)
        self.phi, self.age = np.zeros(n), np.zeros(n)

    @property
    def size(self) -> int:
        return int(self.odo.shape[0])

    def clear(self, robots: np.ndarray | None = None) -> None:
        """Start new windows for ``robots`` (default: all)."""
        sel = np.arange(self.size) if robots is None else np.asarray(robots, np.int64)
        for i in sel:
            self._p[i], self._d[i], self._h[i] = [], [], []
        self.odo[sel], self.vert[sel], self.phi[sel], self.age[sel] = 0.0, 0.0, 0.0, 0.0

    def record(self, poses: np.ndarray) -> None:
        """Append the estimate ``poses`` (N, 4) and the odometry so far to every window."""
        if self.size != poses.shape[0]:
            self._resize(poses.shape[0])
        for i in range(poses.shape[0]):
            self._p[i].append(poses[i, :3].copy())
            self._d[i].append(complex(self.odo[i]))
            self._h[i].append(float(self.vert[i]))

    def window(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Robot ``i``'s positions (K, 3), horizontal odometry (K,) complex, vertical (K,)."""
        return np.asarray(self._p[i]), np.asarray(self._d[i]), np.asarray(self._h[i])

    def advance(self, frame: MeasurementFrame, dt: float, done: np.ndarray) -> None:
        """Restart the ``done`` (N,) windows, the too old ones and those of robots without
        odometry, then dead-reckon this frame's odometry over ``dt``."""
        odo = frame.odometry
        self.clear(np.flatnonzero(done | (self.age > self.max_age) | ~odo.valid))
        v = np.where(odo.valid[:, None], odo.velocity, 0.0)
        w = np.where(odo.valid, odo.yaw_rate, 0.0)
        self.odo += dt * np.exp(1j * self.phi) * (v[:, 0] + 1j * v[:, 1])
        self.vert += dt * v[:, 2]
        self.phi += dt * w
        self.age += dt
