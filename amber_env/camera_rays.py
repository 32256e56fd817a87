"""World-frame segments of camera detections, for drawing."""

from __future__ import annotations

import numpy as np

from .geometry import rot2
from .measurements import GroundTruth, MeasurementFrame

__all__ = ["bearing_segments"]


def bearing_segments(frame: MeasurementFrame, truth: GroundTruth,
                     clutter_length: float) -> tuple[np.ndarray, np.ndarray]:
    """(B, 2, 2) rays from each observer along its valid detections, and (B,) clutter flags.

    True detections are drawn to the detected robot's distance, clutter to ``clutter_length``.
    """
    b = frame.bearings
    obs, slot = np.nonzero(b.valid)
    if obs.size == 0:
        return np.zeros((0, 2, 2)), np.zeros(0, bool)
    vec_body = b.vectors[obs, slot, :2]
    vec = np.einsum("bij,bj->bi", rot2(truth.yaw[obs]), vec_body)
    vec /= np.maximum(np.linalg.norm(vec, axis=1, keepdims=True), 1e-9)
    who = truth.bearing_robot[obs, slot]
    start = truth.position[obs, :2]
    length = np.where(who >= 0, np.linalg.norm(truth.position[np.maximum(who, 0), :2] - start,
                                               axis=1), clutter_length)
    return np.stack([start, start + vec * length[:, None]], 1), who < 0
