"""Vectorized planar geometry used by the world and the sensors (numpy only)."""

from __future__ import annotations

import numpy as np

__all__ = ["rot2", "body_to_world", "world_to_body", "wrap_angle", "Boxes",
           "segments_hit_boxes", "point_pairs_hit_boxes", "segments_hit_circles",
           "points_in_boxes_margin"]


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def rot2(yaw: np.ndarray) -> np.ndarray:
    """(..., 2, 2) rotation matrices for yaw angles of shape (...)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def body_to_world(pos: np.ndarray, yaw: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """World positions of body-frame points.

    Shapes: pos (N, 3), yaw (N,), offsets (T, 3) -> (N, T, 3).
    """
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    out = np.empty((pos.shape[0], offsets.shape[0], 3))
    out[..., 0] = pos[:, None, 0] + c * offsets[:, 0] - s * offsets[:, 1]
    out[..., 1] = pos[:, None, 1] + s * offsets[:, 0] + c * offsets[:, 1]
    out[..., 2] = pos[:, None, 2] + offsets[:, 2]
    return out


def world_to_body(vec: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Rotate world-frame vectors into body frames: vec (N, ..., 3), yaw (N,) -> same shape."""
    shape = (-1,) + (1,) * (vec.ndim - 2)
    c, s = np.cos(yaw).reshape(shape), np.sin(yaw).reshape(shape)
    out = np.empty(np.broadcast_shapes(vec.shape, c.shape + (3,)))
    out[..., 0] = c * vec[..., 0] + s * vec[..., 1]
    out[..., 1] = c * vec[..., 1] - s * vec[..., 0]
    out[..., 2] = vec[..., 2]
    return out


class Boxes:
    """A set of oriented boxes: centres (B, 2), half sizes (B, 2), angles (B,), heights (B,)."""

    def __init__(self, center: np.ndarray, half: np.ndarray, angle: np.ndarray,
                 height: np.ndarray) -> None:
        self.center = np.asarray(center, float).reshape(-1, 2)
        self.half = np.asarray(half, float).reshape(-1, 2)
        self.angle = np.asarray(angle, float).reshape(-1)
        self.height = np.asarray(height, float).reshape(-1)
        self._cos, self._sin = np.cos(self.angle), np.sin(self.angle)

    def __len__(self) -> int:
        return int(self.center.shape[0])

    def to_local(self, pts: np.ndarray) -> np.ndarray:
        """Points (..., 2) -> (..., B, 2) in every box frame."""
        dx = pts[..., 0, None] - self.center[:, 0]
        dy = pts[..., 1, None] - self.center[:, 1]
        out = np.empty(dx.shape + (2,))
        out[..., 0] = self._cos * dx + self._sin * dy
        out[..., 1] = self._cos * dy - self._sin * dx
        return out

    def corners(self) -> np.ndarray:
        """(B, 4, 2) polygon vertices counter-clockwise."""
        sgn = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
        local = sgn[None] * self.half[:, None, :]
        r = rot2(self.angle)
        return np.einsum("bij,bkj->bki", r, local) + self.center[:, None, :]


def segments_hit_boxes(p0: np.ndarray, p1: np.ndarray, boxes: Boxes) -> np.ndarray:
    """Which segments cross which boxes, with heights.

    A segment counts as blocked by a box when its planar projection crosses the box and its
    lower end is below the box height. Shapes: p0, p1 (S, 3) -> (S, B) bool.
    """
    pts = np.concatenate([p0, p1])
    s = p0.shape[0]
    return point_pairs_hit_boxes(pts, np.arange(s), np.arange(s, 2 * s), boxes)


def point_pairs_hit_boxes(pts: np.ndarray, i0: np.ndarray, i1: np.ndarray,
                          boxes: Boxes) -> np.ndarray:
    """:func:`segments_hit_boxes` for segments between indexed points: the points are moved
    into the box frames once, then gathered (cheap when many segments share few points).

    Shapes: pts (P, 3), i0, i1 (S,) int -> (S, B) bool.
    """
    if len(boxes) == 0 or i0.size == 0:
        return np.zeros((i0.size, len(boxes)), bool)
    local = boxes.to_local(pts[:, :2])  # (P, B, 2)
    a = local[i0]
    d = local[i1] - a
    d[np.abs(d) < 1e-12] = 1e-12  # parallel to a slab: parameters go to +-huge
    inv = 1.0 / d
    t1 = (-boxes.half - a) * inv
    t2 = (boxes.half - a) * inv
    lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
    # Explicit max/min over the two axes: numpy's reduce over a length-2 axis is slow.
    t_in = np.maximum(np.maximum(lo[..., 0], lo[..., 1]), 0.0)
    t_out = np.minimum(np.minimum(hi[..., 0], hi[..., 1]), 1.0)
    low_z = np.minimum(pts[i0, 2], pts[i1, 2])[:, None]
    return (t_in <= t_out) & (low_z < boxes.height)


def segments_hit_circles(p0: np.ndarray, p1: np.ndarray, centers: np.ndarray,
                         radius: float) -> np.ndarray:
    """Planar distance test of segments against discs. p0, p1 (S, 2), centers (C, 2) -> (S, C)."""
    dx, dy = (p1[:, 0] - p0[:, 0])[:, None], (p1[:, 1] - p0[:, 1])[:, None]
    rx = centers[:, 0] - p0[:, 0, None]
    ry = centers[:, 1] - p0[:, 1, None]
    t = np.clip((rx * dx + ry * dy) / np.maximum(dx * dx + dy * dy, 1e-12), 0.0, 1.0)
    ex, ey = rx - t * dx, ry - t * dy
    return ex * ex + ey * ey < radius * radius


def points_in_boxes_margin(pts: np.ndarray, boxes: Boxes, margin: float) -> np.ndarray:
    """(P, 2) points -> (P, B) bool, the point is within ``margin`` of the box."""
    if len(boxes) == 0:
        return np.zeros((pts.shape[0], 0), bool)
    q = np.abs(boxes.to_local(pts)) - boxes.half[None]
    qx, qy = q[..., 0], q[..., 1]
    outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
    return outside + np.minimum(np.maximum(qx, qy), 0.0) < margin
