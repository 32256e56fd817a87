"""The oracle: ground truth as an estimate (the upper bound every tracker is compared with)."""

from __future__ import annotations

import numpy as np

from amber_env.measurements import GroundTruth, MeasurementFrame

from ..problem import REF_MAP, to_reference
from .base import Estimate, sanitize

__all__ = ["OracleTracker"]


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
        world = np.column_stack([truth.position, truth.yaw])
        n = world.shape[0]
        if frame.layout.num_anchors > 0:
            refs = np.array([REF_MAP])
        else:
            refs = np.arange(n) if self.decentralized else np.array([0])
        poses = np.stack([to_reference(world, None if r == REF_MAP else world[r]) for r in refs])
        cov = np.broadcast_to(self.variance * np.eye(4), poses.shape[:2] + (4, 4)).copy()
        p, c, v = sanitize(poses, cov, np.ones(poses.shape[:2], bool))
        return Estimate(frame.time, refs, p, c, v, {"association": "truth"})
