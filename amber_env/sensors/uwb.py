"""UWB two-way ranging between tags of different robots and between tags and anchors.

Error model of one range slot (tx, rx) at time t::

    r = d + b_pair + drift_pair(t) + n,   n ~ N(0, noise_std^2)
    drift: Ornstein-Uhlenbeck, stationary std drift_std, time constant drift_tau
    NLOS (line crosses an obstacle below its height): r += e, e ~ LogNormal(log nlos_median,
          nlos_log_sigma) > 0, and the dropout probability becomes nlos_dropout
    outlier (probability outlier_prob): r ~ U(0, outlier_max)

``b_pair ~ N(bias_mean, bias_std^2)`` is the systematic, identity-bound error that real radios
show (+0.17 to +0.49 m in the recordings). By default it is drawn again at every reset from the
episode's generator (a new deployment per episode: domain randomization); with
``UWBConfig.bias_seed`` it is drawn once, from its own generator seeded by that value, and every
episode of the config shares it (one deployment: the same radios, as the trajectories of one
real recording do; what a per-pair sensor model fitted on one trajectory can carry to the
next). Drift, noise, dropouts and outliers always come from the episode's generator, whose
draws are the same with or without ``bias_seed``. Pairs farther apart than ``max_range`` give
nothing.
"""

from __future__ import annotations

import math

import numpy as np

from ..config import UWBConfig
from ..geometry import Boxes, point_pairs_hit_boxes
from ..measurements import RangeMeasurements, SensorLayout
from .schedule import Schedule

__all__ = ["UWBSensor", "uwb_pairs"]


def uwb_pairs(layout: SensorLayout, inter_robot: bool = True,
              to_anchors: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Candidate (tx, rx) sensor-id pairs: every tag pair on different robots (lower robot
    initiates) then every tag-anchor pair. Returns two (M,) int arrays."""
    n, t = layout.num_robots, layout.tags_per_robot
    tx, rx = [], []
    if inter_robot and n > 1:
        i, j = np.triu_indices(n, 1)
        a, b = np.meshgrid(np.arange(t), np.arange(t), indexing="ij")
        tx.append(layout.tag_id(i[:, None], a.ravel()[None]).ravel())
        rx.append(layout.tag_id(j[:, None], b.ravel()[None]).ravel())
    if to_anchors and layout.num_anchors:
        tags = layout.tag_id(np.arange(n)[:, None], np.arange(t)[None]).ravel()
        tx.append(np.repeat(tags, layout.num_anchors))
        rx.append(np.tile(np.arange(layout.num_anchors), tags.size))
    if not tx:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(tx).astype(np.int64), np.concatenate(rx).astype(np.int64)


class UWBSensor:
    """Ranges for all candidate pairs of a layout; per-pair biases drawn in :meth:`reset`."""

    def __init__(self, cfg: UWBConfig, layout: SensorLayout, dt: float) -> None:
        self.cfg, self.layout, self.dt = cfg, layout, dt
        if cfg.enabled:
            self.tx, self.rx = uwb_pairs(layout, cfg.inter_robot, cfg.to_anchors)
        else:
            self.tx, self.rx = np.zeros(0, np.int64), np.zeros(0, np.int64)
        self.tx.flags.writeable = self.rx.flags.writeable = False  # shared by every frame
        m = self.tx.size
        self.schedule = Schedule(m, cfg.rate_hz, dt)
        self.bias = np.zeros(m)
        self.drift = np.zeros(m)
        self._decay = math.exp(-dt / cfg.drift_tau)
        self._kick = cfg.drift_std * math.sqrt(1.0 - self._decay ** 2)

    @property
    def num_pairs(self) -> int:
        return int(self.tx.size)

    def reset(self, rng: np.random.Generator) -> None:
        m, c = self.num_pairs, self.cfg
        self.bias = rng.normal(c.bias_mean, c.bias_std, m)  # drawn either way: same stream
        if c.bias_seed is not None:
            self.bias = np.random.default_rng(c.bias_seed).normal(c.bias_mean, c.bias_std, m)
        self.drift = rng.normal(0.0, c.drift_std, m)
        self.schedule.reset(rng)

    def measure(self, rng: np.random.Generator, t: float, sensor_pos: np.ndarray,
                boxes: Boxes) -> tuple[RangeMeasurements, dict[str, np.ndarray]]:
        """Measure every pair.

        Args:
            sensor_pos: (A + N*T, 3) world positions indexed by sensor id.
        Returns:
            the measurements and a truth dict with ``true``, ``nlos``, ``outlier``, ``error``
            arrays of shape (M,).
        """
        c, m = self.cfg, self.num_pairs
        diff = sensor_pos[self.tx] - sensor_pos[self.rx]
        d = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        nlos = point_pairs_hit_boxes(sensor_pos, self.tx, self.rx, boxes).any(1) \
            if len(boxes) else np.zeros(m, bool)
        gauss = rng.standard_normal((3, m))
        unif = rng.random((3, m))
        self.drift = self.drift * self._decay + self._kick * gauss[0]
        noise = c.noise_std * gauss[1]
        nlos_err = c.nlos_median * np.exp(c.nlos_log_sigma * gauss[2])
        u_drop, u_out = unif[0], unif[1]
        outlier_val = c.outlier_max * unif[2]
        drop_p = np.where(nlos, c.nlos_dropout, c.dropout)
        valid = self.schedule.due(t) & (d <= c.max_range) & (u_drop >= drop_p)
        value = d + self.bias + self.drift + noise + np.where(nlos, nlos_err, 0.0)
        outlier = valid & (u_out < c.outlier_prob)
        value = np.where(outlier, outlier_val, np.maximum(value, 0.0))
        value = np.where(valid, value, 0.0)
        truth = {"true": d, "nlos": nlos, "outlier": outlier, "error": np.where(valid, value - d,
                                                                                 0.0)}
        return RangeMeasurements(self.tx, self.rx, value, valid), truth
