"""Measurement timing shared by the sensors."""

from __future__ import annotations

import numpy as np

__all__ = ["Schedule"]


class Schedule:
    """Which of ``n`` channels are due at each control step for a given rate.

    Every channel fires at ``rate_hz`` with a random phase drawn at reset; a channel fires at
    most once per control step, so rates above ``1 / dt`` mean every step.
    """

    def __init__(self, n: int, rate_hz: float, dt: float) -> None:
        self.n, self.period, self.dt = n, 1.0 / rate_hz, dt
        self.every_step = self.period <= dt + 1e-12
        self.next_due = np.zeros(n)

    def reset(self, rng: np.random.Generator) -> None:
        self.next_due = np.zeros(self.n) if self.every_step else rng.uniform(0, self.period, self.n)

    def due(self, t: float) -> np.ndarray:
        """(n,) bool for the step ending at time ``t`` (covering ``(t - dt, t]``)."""
        if self.every_step:
            return np.ones(self.n, bool)
        fire = self.next_due <= t + 1e-9
        # Advance past t; one firing per step even if several periods elapsed.
        self.next_due[fire] += self.period * np.ceil((t + 1e-9 - self.next_due[fire])
                                                     / self.period + 1e-12)
        return fire
