"""Helpers of the main job (``amber demo``): trackers run side by side and the estimate overlay.

:class:`TrackerPanel` runs extra trackers passively on the frames of an episode (the policy acts
on the in-loop tracker only) and keeps every tracker's RMS position error, so the demo prints
the in-loop tracker beside PGO and the oracle. :func:`overlay_in_world` turns view 0 of an
estimate into map-frame points, headings and 2x2 covariances for
``SwarmEnv.set_render_estimate``: a robot-frame view is anchored at its reference robot's true
pose (for drawing only; the policy never sees that).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from amber_env.measurements import GroundTruth, MeasurementFrame
from amber_loc.problem import REF_MAP, from_reference
from amber_loc.trackers.base import Estimate
from amber_loc.wrappers import TRUTH_TRACKERS, get_tracker, truth_in_views, with_range_bias

__all__ = ["TrackerPanel", "overlay_in_world", "estimate_rmse"]


def estimate_rmse_sq(est: Estimate, truth: GroundTruth) -> tuple[float, int]:
    """Sum of squared position errors (m^2) over all views' valid non-reference entries,
    and their count."""
    world = np.column_stack([truth.position, truth.yaw])
    true = truth_in_views(world, est.refs)
    sq = ((est.poses[..., :3] - true[..., :3]) ** 2).sum(-1)
    mask = est.valid.copy()
    for v, r in enumerate(est.refs):
        if r != REF_MAP:
            mask[v, r] = False
    return float((sq * mask).sum()), int(mask.sum())


def estimate_rmse(est: Estimate, truth: GroundTruth) -> float:
    s, n = estimate_rmse_sq(est, truth)
    return float(np.sqrt(s / n)) if n else float("nan")


class TrackerPanel:
    """Trackers by name, updated on every frame; :meth:`rmse` per tracker over the episode.
    ``range_bias`` (m) goes to those with a ``bias`` option, as the localization wrapper gives
    its own tracker (its calibrated :attr:`~amber_loc.wrappers.LocalizationWrapper.range_bias`)."""

    def __init__(self, names: list[str], seed: int = 0, range_bias: float | None = None) -> None:
        self.trackers: dict[str, Any] = {}
        for name in names:
            kw = with_range_bias(name, {"seed": seed} if name == "pgo" else {}, range_bias)
            self.trackers[name] = get_tracker(name, **kw)
        self.sums = dict.fromkeys(self.trackers, 0.0)
        self.counts = dict.fromkeys(self.trackers, 0)

    def reset(self) -> None:
        for t in self.trackers.values():
            t.reset()

    def update(self, frame: MeasurementFrame, truth: GroundTruth) -> None:
        for name, t in self.trackers.items():
            est = t.update(frame, truth if name in TRUTH_TRACKERS else None)
            self.add(name, est, truth)

    def add(self, name: str, est: Estimate, truth: GroundTruth) -> None:
        s, n = estimate_rmse_sq(est, truth)
        self.sums[name] = self.sums.get(name, 0.0) + s
        self.counts[name] = self.counts.get(name, 0) + n

    def rmse(self) -> dict[str, float]:
        return {k: float(np.sqrt(self.sums[k] / self.counts[k])) if self.counts[k]
                else float("nan") for k in self.sums}


def overlay_in_world(est: Estimate, truth: GroundTruth,
                     view: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 2) points, (N,) headings and (N, 2, 2) covariances of ``view`` in the map frame."""
    ref = int(est.refs[view])
    poses, cov = est.poses[view], est.cov[view][:, :2, :2]
    if ref != REF_MAP:
        anchor = np.array([*truth.position[ref], truth.yaw[ref]])
        poses = from_reference(poses, anchor)
        c, s = np.cos(anchor[3]), np.sin(anchor[3])
        rot = np.array([[c, -s], [s, c]])
        cov = rot @ cov @ rot.T
    return poses[:, :2], poses[:, 3], cov
