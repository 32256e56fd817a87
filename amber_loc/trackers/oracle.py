"""The oracle: ground truth as an estimate (the upper bound every tracker is compared with)."""

from __future__ import annotations

import numpy as np

from amber_env.geometry import wrap_angle
from amber_env.measurements import GroundTruth, MeasurementFrame

from ..problem import REF_MAP
from .base import Estimate, sanitize

__all__ = ["OracleTracker", "truth_views", "truth_in_views"]


class OracleTracker:
    """Returns the true poses: one map view with anchors, else every robot's view
    (``decentralized=True``) or robot 0's view. Needs ``truth`` in :meth:`update`."""

    name = "oracle"

    def __init__(self, decentralized: bool = True, variance: float = 1e-6) -> None:
        self.decentralized, self.variance = decentralized, variance

    def reset(self) -> None:
        """Stateless."""

    def update(self, frame: MeasurementFrame, truth: GroundTruth | None = None) -> Estimate:
        if truth is None:
            raise ValueError("OracleTracker.update needs truth=GroundTruth (it is the upper "
                             "bound that reads the simulator's state)")
        refs, poses = truth_views(frame, truth, self.decentralized)
        cov = np.broadcast_to(self.variance * np.eye(4), poses.shape[:2] + (4, 4)).copy()
        p, c, v = sanitize(poses, cov, np.ones(poses.shape[:2], bool))
        return Estimate(frame.time, refs, p, c, v, {"association": "truth"})


def truth_views(frame: MeasurementFrame, truth: GroundTruth,
                decentralized: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The views a truth-reading tracker reports (one map view with anchors, else every
    robot's or robot 0's) and the true poses in them: refs (V,), poses (V, N, 4)."""
    world = np.column_stack([truth.position, truth.yaw])
    n = world.shape[0]
    if frame.layout.num_anchors > 0:
        refs = np.array([REF_MAP])
    else:
        refs = np.arange(n) if decentralized else np.array([0])
    return refs, truth_in_views(world, refs)


def truth_in_views(world: np.ndarray, refs: np.ndarray) -> np.ndarray:
    """True poses (N, 4) expressed in each view's reference: (V, N, 4) (vectorized
    :func:`~amber_loc.problem.to_reference`)."""
    refs = np.asarray(refs)
    out = np.repeat(np.asarray(world, float)[None], refs.size, 0)
    robot = refs != REF_MAP
    if robot.any():
        ref = world[refs[robot]]
        c, s = np.cos(ref[:, 3])[:, None], np.sin(ref[:, 3])[:, None]
        d = world[None, :, :3] - ref[:, None, :3]
        out[robot, :, 0] = c * d[..., 0] + s * d[..., 1]
        out[robot, :, 1] = -s * d[..., 0] + c * d[..., 1]
        out[robot, :, 2] = d[..., 2]
        out[robot, :, 3] = wrap_angle(world[None, :, 3] - ref[:, None, 3])
    return out
