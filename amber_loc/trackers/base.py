"""The tracker protocol and its output.

A tracker is fed :class:`~amber_env.MeasurementFrame` objects one at a time (``update``) after
``reset``; it returns an :class:`Estimate`: poses and covariances of every robot in one or more
*views*. A centralized or map-frame tracker has one view (``refs = [REF_MAP]``); a decentralized
tracker has one view per robot (``refs = [0 .. N-1]``: view ``v`` is robot ``v``'s estimate of
everyone in its own body frame, its own row the identity). A view is exactly one row of the env's
:class:`~amber_env.Belief`, which is how a localization wrapper hands estimates to the policy.

No NaN ever leaves a tracker: what cannot be estimated is marked ``valid = False`` with its
covariance inflated to :data:`UNKNOWN_VAR`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from amber_env.measurements import GroundTruth, MeasurementFrame

from ..problem import REF_MAP

__all__ = ["Estimate", "Tracker", "UNKNOWN_VAR", "sanitize"]

UNKNOWN_VAR = 1e4  # m^2 / rad^2 of an entry that cannot be estimated


@dataclass(frozen=True)
class Estimate:
    """Shapes: V views, N robots.

    Attributes:
        time: frame time (s).
        refs: (V,) reference of each view (``REF_MAP`` = -1 or a robot index).
        poses: (V, N, 4) x, y, z, yaw in the view's reference frame.
        cov: (V, N, 4, 4) covariances.
        valid: (V, N) bool, the pose is estimated.
        info: free-form details (e.g. which bearing association was used, iterations).
    """

    time: float
    refs: np.ndarray
    poses: np.ndarray
    cov: np.ndarray
    valid: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def num_views(self) -> int:
        return int(self.refs.size)

    def view_of(self, robot: int) -> int:
        """Index of the view robot ``robot`` uses (its own, else the single map view)."""
        hits = np.nonzero(self.refs == robot)[0]
        if hits.size:
            return int(hits[0])
        if self.num_views == 1:
            return 0
        raise ValueError(f"no view for robot {robot}; refs are {self.refs.tolist()}")


def sanitize(poses: np.ndarray, cov: np.ndarray,
             valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Replace non-finite or invalid entries: pose 0, covariance ``UNKNOWN_VAR * I``, invalid."""
    finite = np.isfinite(poses).all(-1) & np.isfinite(cov).all((-1, -2)) & valid
    poses = np.where(finite[..., None], poses, 0.0)
    cov = np.where(finite[..., None, None], cov, UNKNOWN_VAR * np.eye(4))
    poses[..., 3] = (poses[..., 3] + np.pi) % (2 * np.pi) - np.pi
    return poses, cov, finite


@runtime_checkable
class Tracker(Protocol):
    """``reset()`` then ``update(frame)`` per frame. ``truth`` is read only by trackers that
    are upper bounds by design (the oracle, ground-truth association) and ignored otherwise."""

    name: str

    def reset(self) -> None: ...

    def update(self, frame: MeasurementFrame, truth: GroundTruth | None = None) -> Estimate: ...


def map_view(time: float, poses: np.ndarray, cov: np.ndarray, valid: np.ndarray,
             **info: Any) -> Estimate:
    """A single map-frame view from (N, 4), (N, 4, 4), (N,) arrays (sanitized)."""
    p, c, v = sanitize(poses[None], cov[None], valid[None])
    return Estimate(time, np.array([REF_MAP]), p, c, v, dict(info))
