"""Pose beliefs and the observation builder that turns a belief into per-agent observations.

A :class:`Belief` holds every agent's own view of every robot: row ``i`` is what agent ``i``
believes. The plain env uses the truth broadcast to all rows; a localization wrapper passes
tracker estimates instead, without touching the env (see ``SwarmEnv.observations(belief)``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import world_to_body

__all__ = ["Belief", "neighbour_features", "neighbour_order", "NEIGHBOUR_FEATURES"]

NEIGHBOUR_FEATURES = 5  # dx, dy, dz (observer body frame), distance, present mask


@dataclass(frozen=True)
class Belief:
    """Poses as believed by each observer.

    Attributes:
        position: (N_obs, N, 3), in any frame common to the row (the map frame for map tasks).
        yaw: (N_obs, N).
        valid: (N_obs, N) bool, the observer has an estimate of that robot.
    """

    position: np.ndarray
    yaw: np.ndarray
    valid: np.ndarray

    @staticmethod
    def from_truth(position: np.ndarray, yaw: np.ndarray) -> Belief:
        n = position.shape[0]
        return Belief(np.broadcast_to(position, (n, n, 3)), np.broadcast_to(yaw, (n, n)),
                      np.ones((n, n), bool))

    def check(self, n: int) -> None:
        """Raise ``ValueError`` unless shapes match ``n`` robots and values are finite."""
        shapes = {"position": (n, n, 3), "yaw": (n, n), "valid": (n, n)}
        for name, shape in shapes.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"Belief.{name} has shape {got}; expected {shape} for {n} robots")
        if not (np.isfinite(self.position).all() and np.isfinite(self.yaw).all()):
            raise ValueError("Belief.position / Belief.yaw contain NaN or inf")

    def own(self) -> tuple[np.ndarray, np.ndarray]:
        """Each observer's belief about itself: (N, 3), (N,)."""
        idx = np.arange(self.position.shape[0])
        return self.position[idx, idx], self.yaw[idx, idx]


def _nearest(belief: Belief, kk: int, max_range: float):
    """For ``kk <= N - 1`` slots: order (N, kk), its flat index into (N, N) arrays, presence
    (N, kk), rel (N, N, 3), dist (N, N) and the observers' own yaw (N,)."""
    n = belief.position.shape[0]
    own_p, own_y = belief.own()
    rel = belief.position - own_p[:, None, :]
    dist = np.sqrt(np.einsum("ijk,ijk->ij", rel, rel))
    usable = belief.valid & (dist <= max_range)
    np.fill_diagonal(usable, False)
    order = np.argsort(np.where(usable, dist, np.inf), axis=1, kind="stable")[:, :kk]
    flat = (order + n * np.arange(n)[:, None]).ravel()
    present = usable.reshape(-1)[flat].reshape(n, kk)
    return order, flat, present, rel, dist, own_y


def neighbour_order(belief: Belief, k: int, max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Which robot fills each of the ``k`` neighbour slots of each observer: the nearest usable
    believed robots first (valid, within ``max_range``, not itself; ties in index order), the
    order :func:`neighbour_features` uses.

    Returns (N, k) robot indices and (N, k) presence; absent slots hold index 0.
    """
    n = belief.position.shape[0]
    order = np.zeros((n, k), np.int64)
    present = np.zeros((n, k), bool)
    if k and n >= 2:
        kk = min(k, n - 1)
        order[:, :kk], _, present[:, :kk], *_ = _nearest(belief, kk, max_range)
    return order, present


def neighbour_features(belief: Belief, k: int, max_range: float) -> np.ndarray:
    """The ``k`` nearest believed neighbours of each observer, in its body frame.

    Returns (N, k, 5): dx, dy, dz, distance, mask; absent slots (fewer robots, invalid
    estimates, beyond ``max_range``) are all zero.
    """
    n = belief.position.shape[0]
    out = np.zeros((n, k, NEIGHBOUR_FEATURES), np.float32)
    if k == 0 or n < 2:
        return out
    kk = min(k, n - 1)
    _, flat, present, rel, dist, own_y = _nearest(belief, kk, max_range)
    out[:, :kk, :3] = world_to_body(rel.reshape(-1, 3)[flat].reshape(n, kk, 3), own_y)
    out[:, :kk, 3] = dist.reshape(-1)[flat].reshape(n, kk)
    out[:, :kk, 4] = 1.0
    out[:, :kk] *= present[..., None]
    return out
