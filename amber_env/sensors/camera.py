"""Anonymous camera detections of other robots.

Robot ``j`` is visible to observer ``i`` when it is within ``max_range``, inside the horizontal
and vertical field of view of i's forward-looking camera (mounted ``height`` above the robot
centre), and, with ``occlusion``, the line of sight crosses no obstacle and no third robot's
disc. Each visible robot is missed with ``miss_prob``; the rest become unit bearing vectors in
i's body frame with azimuth and elevation perturbed by N(0, noise_deg^2) (clipped to the field of
view). A Poisson(``clutter_rate``) number of false detections per frame is added, azimuth
uniform in the field of view and elevation N(0, ``clutter_elevation_deg``^2) clipped to it
(clutter near the horizon, where real false positives are, not uniformly in the image).
Detections are shuffled and padded (or randomly truncated) to ``max_detections``; which robot
each shows is recorded only in the ground truth (-1 clutter, -2 padding).
"""

from __future__ import annotations

import math

import numpy as np

from ..config import CameraConfig
from ..geometry import Boxes, point_pairs_hit_boxes, segments_hit_circles, world_to_body
from ..measurements import BearingMeasurements
from .schedule import Schedule

__all__ = ["CameraSensor", "angles_to_unit"]

def angles_to_unit(az: np.ndarray, el: np.ndarray) -> np.ndarray:
    """Azimuth/elevation (...) -> unit vectors (..., 3), x forward, z up."""
    ce = np.cos(el)
    return np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], -1)


class CameraSensor:
    """Bearings for all robots at once; see the module docstring for the model."""

    def __init__(self, cfg: CameraConfig, num_robots: int, robot_radius: float,
                 dt: float) -> None:
        self.cfg, self.n, self.radius = cfg, num_robots, robot_radius
        self.k = cfg.max_detections
        self.half_h = math.radians(cfg.fov_h_deg) / 2
        self.half_v = math.radians(cfg.fov_v_deg) / 2
        self.sigma = math.radians(cfg.noise_deg)
        self.schedule = Schedule(num_robots, cfg.rate_hz, dt)

    def reset(self, rng: np.random.Generator) -> None:
        self.schedule.reset(rng)

    def visibility(self, pos: np.ndarray, yaw: np.ndarray,
                   boxes: Boxes) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """True geometry of every ordered pair (observer i, target j).

        Returns (N, N) bool visible, (N, N, 3) body-frame unit bearings, (N, N) azimuth and
        (N, N) elevation in radians.
        """
        c = self.cfg
        cam = pos + np.array([0.0, 0.0, c.height])
        vec = world_to_body(cam[None, :, :] - cam[:, None, :], yaw)
        flat = np.hypot(vec[..., 0], vec[..., 1])
        dist = np.hypot(flat, vec[..., 2])
        az = np.arctan2(vec[..., 1], vec[..., 0])
        el = np.arctan2(vec[..., 2], flat)
        vis = (dist <= c.max_range) & (np.abs(az) <= self.half_h) & (np.abs(el) <= self.half_v)
        np.fill_diagonal(vis, False)
        if c.occlusion and vis.any():
            vis &= ~self._occluded(cam, vis, boxes)
        unit = vec / np.maximum(dist, 1e-12)[..., None]
        return vis, unit, az, el

    def _occluded(self, cam: np.ndarray, vis: np.ndarray, boxes: Boxes) -> np.ndarray:
        n = self.n
        ii, jj = np.nonzero(vis)
        blocked = np.zeros(ii.size, bool)
        if len(boxes):
            blocked |= point_pairs_hit_boxes(cam, ii, jj, boxes).any(1)
        if n > 2:
            hits = segments_hit_circles(cam[ii, :2], cam[jj, :2], cam[:, :2], self.radius)
            hits[np.arange(ii.size), ii] = False
            hits[np.arange(ii.size), jj] = False
            blocked |= hits.any(1)
        out = np.zeros((n, n), bool)
        out[ii, jj] = blocked
        return out

    def measure(self, rng: np.random.Generator, t: float, pos: np.ndarray, yaw: np.ndarray,
                boxes: Boxes) -> tuple[BearingMeasurements, dict[str, np.ndarray]]:
        """Returns the measurements and truth ``robot`` (N, K), ``true`` (N, K, 3),
        ``visible`` (N, N)."""
        n, c = self.n, self.cfg
        vis, unit, az, el = self.visibility(pos, yaw, boxes)
        measured = self.schedule.due(t) & c.enabled
        det = vis & (rng.random((n, n)) >= c.miss_prob) & measured[:, None]
        ii, jj = np.nonzero(det)
        noise = self.sigma * rng.standard_normal((2, ii.size))
        true_vec = angles_to_unit(np.clip(az[ii, jj] + noise[0], -self.half_h, self.half_h),
                                  np.clip(el[ii, jj] + noise[1], -self.half_v, self.half_v))
        n_clut = rng.poisson(c.clutter_rate, n) * measured
        ci = np.repeat(np.arange(n), n_clut)
        caz = rng.uniform(-self.half_h, self.half_h, ci.size)
        cel = np.clip(rng.normal(0.0, math.radians(c.clutter_elevation_deg), ci.size),
                      -self.half_v, self.half_v)
        observer = np.concatenate([ii, ci])
        vectors = np.concatenate([true_vec, angles_to_unit(caz, cel)])
        ident = np.concatenate([jj, np.full(ci.size, -1)])
        truth = np.concatenate([unit[ii, jj], np.zeros((ci.size, 3))])
        return self._pack(rng, observer, vectors, ident, truth, measured, vis)

    def _pack(self, rng: np.random.Generator, observer: np.ndarray, vectors: np.ndarray,
              ident: np.ndarray, truth: np.ndarray, measured: np.ndarray,
              vis: np.ndarray) -> tuple[BearingMeasurements, dict[str, np.ndarray]]:
        """Shuffle each observer's detections into random slots; keep at most K (padding after).

        Shapes: observer, ident (D,), vectors, truth (D, 3) for D detections of all observers.
        """
        n, k = self.n, self.k
        order = np.lexsort((rng.random(observer.size), observer))  # by observer, random inside
        obs_sorted = observer[order]
        counts = np.bincount(obs_sorted, minlength=n)
        rank = np.arange(obs_sorted.size) - (np.cumsum(counts) - counts)[obs_sorted]
        keep = rank < k
        o, r, src = obs_sorted[keep], rank[keep], order[keep]
        out_vec = np.zeros((n, k, 3))
        out_true = np.zeros((n, k, 3))
        valid = np.zeros((n, k), bool)
        robot = np.full((n, k), -2, np.int64)
        out_vec[o, r], out_true[o, r], valid[o, r], robot[o, r] = vectors[src], truth[src], True, \
            ident[src]
        meas = BearingMeasurements(out_vec, valid, measured)
        return meas, {"robot": robot, "true": out_true, "visible": vis}
