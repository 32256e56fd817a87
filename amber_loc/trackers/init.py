"""Initialization and prediction shared by the optimization trackers.

* :func:`init_map_poses` — map frame: robust multilateration of every tag, then each pose from
  its tags (see :mod:`amber_loc.trackers.ekf`).
* :func:`init_relative_poses` — a robot's frame without anchors: classical MDS on the mean
  robot-robot ranges (gaps filled by shortest paths), then the rotation/reflection that best
  explains the reference robot's own (anonymous) bearings, checked on a grid of angles.
* :func:`resolve_rotation` — the same check on a running estimate: rotations/reflections about
  the reference preserve every range, so only the reference's bearings can expose a wrong one;
* :func:`propagate` — move a view's poses by odometry over ``dt`` and, for a robot-frame view,
  re-express them in the reference robot's new frame.
"""

from __future__ import annotations

import numpy as np

from amber_env.measurements import MeasurementFrame

from ..problem import REF_MAP
from .ekf import _pose_from_tags, robust_multilaterate

__all__ = ["init_map_poses", "init_relative_poses", "propagate", "pair_ranges",
           "resolve_rotation", "bearing_matches", "vote_yaws"]


def init_map_poses(frame: MeasurementFrame, rng: np.random.Generator, ground_z: float = 0.0,
                   inlier_m: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) poses and (N,) bool success from tag-anchor ranges."""
    lay, r = frame.layout, frame.ranges
    n = lay.num_robots
    owner, slot = lay.sensor_owner, lay.sensor_slot
    ok = r.valid & np.isfinite(r.value) & (r.rx < lay.num_anchors) & (r.tx < lay.num_sensors)
    coplanar = np.ptp(lay.anchor_positions[:, 2]) < 0.2 if lay.num_anchors else True
    poses, found = np.zeros((n, 4)), np.zeros(n, bool)
    for i in range(n):
        mine = ok & (owner[np.minimum(r.tx, lay.num_sensors - 1)] == i)
        tags = slot[r.tx[mine]]
        pts, used = [], []
        for k in np.unique(tags):
            sel = tags == k
            z = ground_z + lay.tag_offsets[k, 2] if coplanar else None
            p = robust_multilaterate(lay.anchor_positions[r.rx[mine][sel]],
                                     r.value[mine][sel], z, inlier_m, rng)
            if p is not None:
                pts.append(p)
                used.append(k)
        if pts:
            poses[i], _ = _pose_from_tags(np.array(pts), lay.tag_offsets[used])
            found[i] = True
    return poses, found


def pair_ranges(frame: MeasurementFrame) -> np.ndarray:
    """(N, N) mean range between robot centres over their tag pairs (NaN where unmeasured)."""
    lay, r = frame.layout, frame.ranges
    n = lay.num_robots
    owner = lay.sensor_owner
    ok = r.valid & np.isfinite(r.value) & (r.tx < lay.num_sensors) & (r.rx < lay.num_sensors)
    ok &= (owner[np.minimum(r.rx, lay.num_sensors - 1)] >= 0)
    i, j = owner[r.tx[ok]], owner[r.rx[ok]]
    total, count = np.zeros((n, n)), np.zeros((n, n))
    np.add.at(total, (i, j), r.value[ok])
    np.add.at(count, (i, j), 1)
    total, count = total + total.T, count + count.T
    with np.errstate(invalid="ignore", divide="ignore"):
        out = total / count
    np.fill_diagonal(out, 0.0)
    return out


def _fill_shortest_paths(d: np.ndarray) -> np.ndarray:
    d = np.where(np.isfinite(d), d, np.inf)
    for k in range(d.shape[0]):  # Floyd-Warshall, N <= 32
        d = np.minimum(d, d[:, k:k + 1] + d[k:k + 1, :])
    finite = np.isfinite(d)
    return np.where(finite, d, d[finite].max() if finite.any() else 1.0)


def init_relative_poses(frame: MeasurementFrame, ref: int) -> np.ndarray:
    """(N, 4) poses in robot ``ref``'s frame (ref at the origin; yaws 0) from MDS + bearings."""
    n = frame.layout.num_robots
    d = _fill_shortest_paths(pair_ranges(frame))
    j = np.eye(n) - 1.0 / n
    b = -0.5 * j @ (d ** 2) @ j
    w, v = np.linalg.eigh(b)
    top = np.argsort(w)[::-1][:2]
    xy = v[:, top] * np.sqrt(np.maximum(w[top], 0.0))
    xy -= xy[ref]
    poses = np.column_stack([xy, np.zeros(n), np.zeros(n)])
    return resolve_rotation(poses, frame, ref, strict=False, cos_match=0.98)


def _transform_about_ref(poses: np.ndarray, ang: float, flip: bool) -> np.ndarray:
    """Reflect (y -> -y, yaw -> -yaw) and rotate by ``ang`` about the origin (the reference):
    all inter-robot distances are unchanged."""
    out = poses.copy()
    if flip:
        out[:, 1], out[:, 3] = -out[:, 1], -out[:, 3]
    c, s = np.cos(ang), np.sin(ang)
    x, y = out[:, 0].copy(), out[:, 1].copy()
    out[:, 0], out[:, 1] = c * x - s * y, s * x + c * y
    out[:, 3] = (out[:, 3] + ang + np.pi) % (2 * np.pi) - np.pi
    return out


def resolve_rotation(poses: np.ndarray, frame: MeasurementFrame, ref: int,
                     strict: bool = True, cos_match: float = 0.995) -> np.ndarray:
    """Pick the rotation/reflection about the reference that best explains the reference's own
    bearings (number of its detections within ``cos_match`` of a predicted direction to some
    robot). Rotations and reflections about the reference preserve every range, so a local
    optimizer cannot jump between them. With ``strict`` the estimate changes only when a
    candidate explains strictly more detections (and at least two)."""
    total = int(frame.bearings.valid[ref].sum())
    if total == 0:
        return poses
    current = bearing_matches(poses, frame, cos_match, [ref])
    if strict and current == total:
        return poses
    best, best_score = poses, current if strict else -1
    for flip in (False, True):
        for ang in np.linspace(-np.pi, np.pi, 120, endpoint=False):
            cand = _transform_about_ref(poses, float(ang), flip)
            score = bearing_matches(cand, frame, cos_match, [ref])
            if score > best_score:
                best, best_score = cand, score
    if strict and best_score < 2:
        return poses
    return best


def bearing_matches(poses: np.ndarray, frame: MeasurementFrame, cos_match: float,
                    observers: list[int] | None = None) -> int:
    """Detections of ``observers`` (default all) within ``cos_match`` of a predicted direction
    to some robot."""
    b = frame.bearings
    obs = np.nonzero(b.valid.any(1))[0] if observers is None else np.asarray(observers)
    d = poses[None, :, :3] - poses[obs, None, :3]  # (O, N, 3)
    c, s = np.cos(poses[obs, 3])[:, None], np.sin(poses[obs, 3])[:, None]
    body = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]],
                    -1)
    unit = body / np.maximum(np.linalg.norm(body, axis=-1, keepdims=True), 1e-9)
    cos = np.einsum("okc,onc->okn", b.vectors[obs], unit)
    cos[np.arange(obs.size), :, obs] = -2.0  # not oneself
    return int(((cos.max(2) >= cos_match) & b.valid[obs]).sum())


def vote_yaws(poses: np.ndarray, frame: MeasurementFrame, robots: np.ndarray,
              tol: float = np.radians(3.0)) -> np.ndarray:
    """Headings of ``robots`` from their own anonymous bearings and the others' positions.

    Every (detection, candidate robot) pair proposes ``yaw = world direction - measured
    azimuth``; the proposal that puts most of the robot's detections within ``tol`` of some
    robot wins, if it explains at least two (or the only other robot). Others keep their yaw.
    """
    out = poses.copy()
    b = frame.bearings
    n = poses.shape[0]
    for j in robots:
        az = np.arctan2(b.vectors[j, :, 1], b.vectors[j, :, 0])[b.valid[j]]
        if az.size == 0:
            continue
        d = np.delete(poses[:, :2] - poses[j, :2], j, axis=0)
        world = np.arctan2(d[:, 1], d[:, 0])  # (N-1,)
        cand = (world[None, :] - az[:, None]).ravel()
        err = np.angle(np.exp(1j * (az[None, :, None] + cand[:, None, None]
                                    - world[None, None, :])))  # (C, D, N-1)
        score = (np.abs(err).min(2) < tol).sum(1)
        k = int(score.argmax())
        if score[k] >= 2 or (n == 2 and score[k] >= 1):
            out[j, 3] = np.angle(np.exp(1j * cand[k]))
    return out


def propagate(poses: np.ndarray, cov: np.ndarray, frame: MeasurementFrame, dt: float,
              ref: int, q_vel: float, q_yaw: float, q_walk: float,
              q_walk_yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Poses (N, 4) and covariances (N, 4, 4) of one view predicted by odometry over ``dt``."""
    o = frame.odometry
    v = np.where(o.valid[:, None], o.velocity, 0.0)
    w = np.where(o.valid, o.yaw_rate, 0.0)
    out = poses.copy()
    c, s = np.cos(poses[:, 3]), np.sin(poses[:, 3])
    out[:, 0] += dt * (c * v[:, 0] - s * v[:, 1])
    out[:, 1] += dt * (s * v[:, 0] + c * v[:, 1])
    out[:, 2] += dt * v[:, 2]
    out[:, 3] += dt * w
    jac = np.tile(np.eye(4), (poses.shape[0], 1, 1))  # d(new)/d(old): yaw error moves position
    jac[:, 0, 3] = dt * (-s * v[:, 0] - c * v[:, 1])
    jac[:, 1, 3] = dt * (c * v[:, 0] - s * v[:, 1])
    qv = np.where(o.valid, q_vel, q_walk) ** 2 * dt
    qw = np.where(o.valid, q_yaw, q_walk_yaw) ** 2 * dt
    cov = jac @ cov @ np.swapaxes(jac, 1, 2)
    cov[:, [0, 1, 2], [0, 1, 2]] += qv[:, None]
    cov[:, 3, 3] += qw
    if ref != REF_MAP:  # the frame moved with the reference robot
        from ..problem import to_reference
        new_ref = out[ref].copy()
        out = to_reference(out, new_ref)
        cr, sr = np.cos(new_ref[3]), np.sin(new_ref[3])
        rot = np.eye(4)
        rot[:2, :2] = [[cr, sr], [-sr, cr]]
        cov = rot @ cov @ rot.T
        out[ref] = 0.0
    out[:, 3] = (out[:, 3] + np.pi) % (2 * np.pi) - np.pi
    return out, cov
