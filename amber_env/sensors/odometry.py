"""Wheel/visual odometry: noisy body-frame velocity and yaw rate.

Each component gets zero-mean Gaussian noise with standard deviation ``std + frac * |value|``.
"""

from __future__ import annotations

import numpy as np

from ..config import OdometryConfig
from ..geometry import world_to_body
from ..measurements import OdometryMeasurements

__all__ = ["OdometrySensor"]


class OdometrySensor:
    def __init__(self, cfg: OdometryConfig, num_robots: int) -> None:
        self.cfg, self.n = cfg, num_robots

    def measure(self, rng: np.random.Generator, velocity: np.ndarray, yaw: np.ndarray,
                yaw_rate: np.ndarray) -> OdometryMeasurements:
        """velocity (N, 3) world frame, yaw (N,), yaw_rate (N,) -> body-frame measurement."""
        c = self.cfg
        v = world_to_body(velocity, yaw)
        if not c.enabled:
            return OdometryMeasurements(np.zeros_like(v), np.zeros_like(yaw_rate),
                                        np.zeros(self.n, bool))
        v_std = c.vel_std + c.vel_frac * np.abs(v)
        w_std = c.yaw_rate_std + c.yaw_rate_frac * np.abs(yaw_rate)
        noisy_v = v + v_std * rng.standard_normal(v.shape)
        noisy_w = yaw_rate + w_std * rng.standard_normal(yaw_rate.shape)
        return OdometryMeasurements(noisy_v, noisy_w, np.ones(self.n, bool))
