"""Initialization and prediction shared by the optimization trackers.

* :func:`init_map_poses` / :func:`locate_robots` — map frame: robust multilateration of every
  tag, then each pose from its tags (see :mod:`amber_loc.trackers.ekf`).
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

from ..problem import REF_MAP, to_reference
from .ekf import anchor_ranges_of, anchors_coplanar, locate_robot
from .view_rotation import (
    azimuth_residuals,
    candidate_azimuths,
    detection_azimuths,
    plateau_middle,
    rotation_score,
)

__all__ = ["init_map_poses", "locate_robots", "init_relative_poses", "propagate", "propagate_joint",
           "pair_ranges", "resolve_rotation", "bearing_matches", "yaw_vote", "explained_counts",
           "rotation_scores", "pick_turn", "rotate_view", "ref_azimuth_errors", "TURNS",
           "ranked_orientations"]


def locate_robots(frame: MeasurementFrame, robots, rng: np.random.Generator,
                  ground_z: float = 0.0, inlier_m: float = 0.5) -> dict[int, tuple | None]:
    """Per robot of ``robots``, its (pose (4,), variance (4,)) fix from this frame's tag-anchor
    ranges (:func:`~.ekf.locate_robot`), None when it has too few of them."""
    lay = frame.layout
    coplanar = anchors_coplanar(lay.anchor_positions) if lay.num_anchors else True
    out: dict[int, tuple | None] = {}
    for i in robots:
        _, anchors, ranges, tags = anchor_ranges_of(frame, int(i))
        out[int(i)] = locate_robot(anchors, ranges, tags, lay.tag_offsets, coplanar, ground_z,
                                   inlier_m, rng)
    return out


def init_map_poses(frame: MeasurementFrame, rng: np.random.Generator, ground_z: float = 0.0,
                   inlier_m: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4) poses and (N,) bool success from tag-anchor ranges (:func:`locate_robots`)."""
    n = frame.layout.num_robots
    poses, found = np.zeros((n, 4)), np.zeros(n, bool)
    for i, fix in locate_robots(frame, range(n), rng, ground_z, inlier_m).items():
        if fix is not None:
            poses[i], found[i] = fix[0], True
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


def init_relative_poses(frame: MeasurementFrame, ref: int, soft: bool = True,
                        rank: int = 0) -> np.ndarray:
    """(N, 4) poses in robot ``ref``'s frame (ref at the origin; yaws 0) from MDS + bearings
    (``soft``: a single-tag reference's orientation by :func:`~.view_rotation.rotation_score`,
    else by the count of explained detections; ``rank``: with ``soft`` and a single tag, the
    ``rank``-th best distinct orientation, :func:`ranked_orientations`, instead of the best)."""
    n = frame.layout.num_robots
    d = _fill_shortest_paths(pair_ranges(frame))
    j = np.eye(n) - 1.0 / n
    b = -0.5 * j @ (d ** 2) @ j
    w, v = np.linalg.eigh(b)
    top = np.argsort(w)[::-1][:2]
    xy = v[:, top] * np.sqrt(np.maximum(w[top], 0.0))
    xy -= xy[ref]
    poses = np.column_stack([xy, np.zeros(n), np.zeros(n)])
    return _yaws_from_ref_tags(_orient_about_ref(poses, frame, ref, soft=soft, rank=rank),
                               frame, ref)


_ANGLES = np.linspace(-np.pi, np.pi, 120, endpoint=False)


def _orient_about_ref(poses: np.ndarray, frame: MeasurementFrame, ref: int,
                      cos_match: float = 0.98, soft: bool = True, rank: int = 0) -> np.ndarray:
    """The rotation/reflection about the reference (MDS leaves it free) that explains most of
    the reference's own detections, ties broken by the fit of the ranges to the reference's
    tags (which see directions only weakly, through the tag baseline). A reference whose tag
    ranges say nothing of directions (one tag) with ``soft`` scores candidates by
    :func:`~.view_rotation.rotation_score` instead (soft count, negative information from
    the camera's field of view), ties to the middle of the best plateau."""
    cost = _ref_tag_cost(poses, frame, ref)
    if soft and not cost.any():
        return _orient_single_tag(poses, frame, ref, rank)
    err = ref_azimuth_errors(poses, frame, ref, _ANGLES, (1.0, -1.0))  # (2, A, D)
    score = (err <= float(np.arccos(cos_match))).sum(-1).astype(float)
    if not score.any() and not cost.any():
        return poses  # nothing tells directions apart: keep the MDS orientation
    key = -score * (1.0 + cost.max()) + cost
    f, k = np.unravel_index(int(key.argmin()), key.shape)
    return _transform_about_ref(poses, float(_ANGLES[k]), bool(f == 1), ref)


def _orient_single_tag(poses: np.ndarray, frame: MeasurementFrame, ref: int,
                       rank: int = 0) -> np.ndarray:
    score = rotation_score(poses, frame, ref, _ANGLES)
    f, k = ranked_orientations(score, rank + 1)[rank]
    if f < 0:
        return poses  # nothing tells directions apart: keep the MDS orientation
    return _transform_about_ref(poses, float(_ANGLES[k]), bool(f == 1), ref)


def ranked_orientations(score: np.ndarray, count: int, apart: float = np.radians(30.0)
                        ) -> list[tuple[int, int]]:
    """The ``count`` best distinct orientations (flip, angle index) of a (2, A) score over
    reflections and :data:`_ANGLES`: the best, then the best at least ``apart`` rad from every
    one taken with the same reflection, and so on; each at the middle of its plateau of equal
    score (the longest such plateau). A flat score (nothing tells directions apart) gives
    ``(-1, 0)`` first (keep the MDS orientation), then the mirror image, the half turn and
    its mirror image; fewer distinct modes than ``count`` repeat the last."""
    if np.ptp(score) < 1e-9:
        at = [int(np.argmin(np.abs(np.angle(np.exp(1j * (_ANGLES - a)))))) for a in (0, np.pi)]
        flat = [(-1, 0), (1, at[0]), (0, at[1]), (1, at[1])]
        return [flat[min(i, len(flat) - 1)] for i in range(count)]
    picks: list[tuple[int, int]] = []
    taken = np.zeros(score.shape, bool)
    gap = np.abs(np.angle(np.exp(1j * (_ANGLES[:, None] - _ANGLES[None, :]))))  # (A, A)
    for _ in range(count):
        masked = np.where(taken, -np.inf, score)
        if not np.isfinite(masked).any():
            break
        f, k = (int(i) for i in np.unravel_index(int(masked.argmax()), score.shape))
        k = plateau_middle((score[f] >= score[f, k] - 1e-9) & ~taken[f])
        picks.append((f, k))
        taken[f] |= gap[k] < apart
    return [picks[min(i, len(picks) - 1)] for i in range(count)]


def _ref_tag_cost(poses: np.ndarray, frame: MeasurementFrame, ref: int) -> np.ndarray:
    """(2, A) squared misfit of the ranges to the reference's tags per flip and angle (zeros
    for a reference without planar tag spread)."""
    off = frame.layout.tag_offsets
    out = np.zeros((2, _ANGLES.size))
    if off.shape[0] < 2 or np.ptp(off[:, :2], axis=0).max() < 1e-3:
        return out
    mean, count = _ref_tag_ranges(frame, ref)
    for f, flip in enumerate((False, True)):
        for k, ang in enumerate(_ANGLES):
            cand = _transform_about_ref(poses, float(ang), flip, ref)
            d = np.linalg.norm(cand[:, None, :2] - off[None, :, :2], axis=-1)
            out[f, k] = float((count * (d - mean) ** 2).sum())
    return out


def _ref_tag_ranges(frame: MeasurementFrame, ref: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, T) mean range from each robot's tags to each reference tag; (N, T) counts."""
    lay, r = frame.layout, frame.ranges
    owner, slot = lay.sensor_owner, lay.sensor_slot
    ok = r.valid & np.isfinite(r.value) & (r.tx < lay.num_sensors) & (r.rx < lay.num_sensors)
    tx, rx, val = r.tx[ok], r.rx[ok], r.value[ok]
    total = np.zeros((lay.num_robots, lay.tags_per_robot))
    count = np.zeros_like(total)
    for a, b in ((tx, rx), (rx, tx)):
        sel = (owner[b] == ref) & (owner[a] >= 0) & (owner[a] != ref)
        np.add.at(total, (owner[a[sel]], slot[b[sel]]), val[sel])
        np.add.at(count, (owner[a[sel]], slot[b[sel]]), 1)
    return total / np.maximum(count, 1), count


def _yaws_from_ref_tags(poses: np.ndarray, frame: MeasurementFrame, ref: int) -> np.ndarray:
    """For multi-tag robots: the heading (grid of 72) that best fits their tag-tag ranges to
    the reference's tags, positions kept."""
    lay, r = frame.layout, frame.ranges
    off = lay.tag_offsets
    if off.shape[0] < 2 or np.ptp(off[:, :2], axis=0).max() < 1e-3:
        return poses
    owner, slot = lay.sensor_owner, lay.sensor_slot
    ok = r.valid & np.isfinite(r.value) & (r.tx < lay.num_sensors) & (r.rx < lay.num_sensors)
    tx, rx, val = r.tx[ok], r.rx[ok], r.value[ok]
    out = poses.copy()
    grid = np.linspace(-np.pi, np.pi, 72, endpoint=False)
    for j in range(lay.num_robots):
        if j == ref:
            continue
        a_j = (owner[tx] == j) & (owner[rx] == ref)
        b_j = (owner[rx] == j) & (owner[tx] == ref)
        if a_j.sum() + b_j.sum() < 2:
            continue
        mine = np.concatenate([slot[tx[a_j]], slot[rx[b_j]]])
        theirs = np.concatenate([slot[rx[a_j]], slot[tx[b_j]]])
        meas = np.concatenate([val[a_j], val[b_j]])
        c, s = np.cos(grid)[:, None], np.sin(grid)[:, None]
        px = poses[j, 0] + c * off[mine, 0] - s * off[mine, 1] - off[theirs, 0]
        py = poses[j, 1] + s * off[mine, 0] + c * off[mine, 1] - off[theirs, 1]
        pz = poses[j, 2] + off[mine, 2] - off[theirs, 2]
        cost = ((np.sqrt(px ** 2 + py ** 2 + pz ** 2) - meas) ** 2).sum(1)
        out[j, 3] = grid[int(cost.argmin())]
    return out


def _transform_about_ref(poses: np.ndarray, ang: float, flip: bool,
                         ref: int | None = None) -> np.ndarray:
    """Reflect (y -> -y, yaw -> -yaw) and rotate by ``ang`` about the origin (the reference)
    every robot but the reference, which stays the identity: inter-robot distances are kept."""
    out = poses.copy()
    if flip:
        out[:, 1], out[:, 3] = -out[:, 1], -out[:, 3]
    c, s = np.cos(ang), np.sin(ang)
    x, y = out[:, 0].copy(), out[:, 1].copy()
    out[:, 0], out[:, 1] = c * x - s * y, s * x + c * y
    out[:, 3] = (out[:, 3] + ang + np.pi) % (2 * np.pi) - np.pi
    if ref is not None:
        out[ref] = poses[ref]
    return out


def ref_azimuth_errors(poses: np.ndarray, frame: MeasurementFrame, ref: int,
                       turns: np.ndarray, flips: tuple[float, ...] = (1.0,)) -> np.ndarray:
    """(F, T, D) for each reflection ``flips`` (1: none, -1: about the reference's x-axis)
    and rotation ``turns`` (rad) of robot-frame view ``ref`` about its origin, the azimuth
    error (rad) of each of the reference's own D detections to the nearest other robot of
    ``poses`` (N, 4). D is 0 without detections or other robots."""
    det = detection_azimuths(frame, ref)  # (D,)
    d = np.delete(poses[:, :2], ref, axis=0)
    if d.shape[0] == 0 or det.size == 0:
        return np.zeros((len(flips), len(turns), 0))
    pred = candidate_azimuths(d, np.asarray(turns), flips)  # (F, T, N-1)
    return np.abs(azimuth_residuals(det, pred)).min(-1)


def resolve_rotation(poses: np.ndarray, frame: MeasurementFrame, ref: int,
                     strict: bool = True, cos_match: float = 0.995) -> np.ndarray:
    """Pick the rotation/reflection about the reference that best explains the reference's own
    bearings (number of its detections within ``acos(cos_match)`` in azimuth of some robot).
    Rotations and reflections about the reference preserve every range, so a local optimizer
    cannot jump between them. With ``strict`` the estimate changes only when a candidate
    explains strictly more detections (and at least two). All candidates (240) at once."""
    tol = float(np.arccos(np.clip(cos_match, -1.0, 1.0)))
    angles = np.linspace(-np.pi, np.pi, 120, endpoint=False)
    err = ref_azimuth_errors(poses, frame, ref, angles, flips=(1.0, -1.0))  # (2, A, D)
    if err.shape[-1] == 0:
        return poses
    score = (err <= tol).sum(-1)  # (2, A)
    current = int((ref_azimuth_errors(poses, frame, ref, np.zeros(1))[0, 0] <= tol).sum())
    f, k = np.unravel_index(int(score.argmax()), score.shape)
    best = int(score[f, k])
    if strict and (current == err.shape[-1] or best <= current or best < 2):
        return poses
    return _transform_about_ref(poses, float(angles[k]), bool(f == 1), ref)


def mirror_ambiguous(tag_offsets: np.ndarray) -> bool:
    """All tags on the body x-axis (y = 0) with planar spread: reflecting every pose about the
    reference's x-axis, ``(x, y, z, yaw) -> (x, -y, z, -yaw)``, preserves every range, so only
    bearings can tell the configuration from its mirror image."""
    off = np.asarray(tag_offsets, float)
    return bool(np.abs(off[:, 1]).max() < 1e-3 and np.ptp(off[:, 0]) >= 1e-3)


def resolve_mirror(poses: np.ndarray, frame: MeasurementFrame, cos_match: float = 0.97,
                   margin: int = 2) -> tuple[np.ndarray, bool]:
    """Poses in a robot's frame (that robot at the origin), or their reflection about its
    x-axis when the reflection explains at least ``margin`` more detections of all robots
    (:func:`bearing_matches`) and at least 1.5 times as many. Returns (poses, flipped)."""
    mirrored = poses.copy()
    mirrored[:, 1] *= -1.0
    mirrored[:, 3] = -mirrored[:, 3]
    now = bearing_matches(poses, frame, cos_match)
    alt = bearing_matches(mirrored, frame, cos_match)
    if alt >= now + margin and alt >= 1.5 * now:
        return mirrored, True
    return poses, False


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


def yaw_vote(poses: np.ndarray, frame: MeasurementFrame, j: int,
             tol: float = np.radians(3.0)) -> tuple[float, int, int]:
    """Robot ``j``'s heading from its own anonymous bearings and the others' positions.

    Every (detection, candidate robot) pair proposes ``yaw = world direction - measured
    azimuth``; returns the proposal that puts most of ``j``'s detections within ``tol`` of some
    robot, the number it explains, and the number ``j``'s current heading explains."""
    b = frame.bearings
    az = np.arctan2(b.vectors[j, :, 1], b.vectors[j, :, 0])[b.valid[j]]
    if az.size == 0 or poses.shape[0] < 2:  # nothing seen, or no other robot (clutter only)
        return float(poses[j, 3]), 0, 0
    d = np.delete(poses[:, :2] - poses[j, :2], j, axis=0)
    world = np.arctan2(d[:, 1], d[:, 0])  # (N-1,)
    cand = np.concatenate([(world[None, :] - az[:, None]).ravel(), [poses[j, 3]]])
    err = np.angle(np.exp(1j * (az[None, :, None] + cand[:, None, None]
                                - world[None, None, :])))  # (C, D, N-1)
    score = (np.abs(err).min(2) < tol).sum(1)
    k = int(score[:-1].argmax())
    return float(np.angle(np.exp(1j * cand[k]))), int(score[k]), int(score[-1])


TURNS = np.radians(np.arange(-60.0, 60.5, 1.0))
"""Rotations about a robot-frame view's reference that :func:`rotation_scores` tries."""


def rotation_scores(poses: np.ndarray, frame: MeasurementFrame, ref: int,
                    tol: float = np.radians(3.0)) -> np.ndarray:
    """(len(TURNS),) for each rotation of :data:`TURNS` about robot-frame view ``ref``'s
    origin, how many of the reference's own detections lie within ``tol`` in azimuth of some
    other robot of ``poses`` (N, 4)."""
    return (ref_azimuth_errors(poses, frame, ref, TURNS)[0] < tol).sum(1).astype(float)


def pick_turn(score: np.ndarray, min_count: float = 2.0) -> float:
    """The rotation of :data:`TURNS` with the highest (accumulated) ``score``; 0 unless it
    reaches ``min_count`` and beats no rotation (ties: the smallest turn, which within the
    ``tol`` band is up to ``tol`` short of the centre)."""
    best = score.max(initial=0.0)
    if best < min_count or best <= score[np.argmin(np.abs(TURNS))]:
        return 0.0
    cand = TURNS[score == best]  # ties: the smallest turn (a ring's mirror plateaus lie far)
    return float(cand[np.argmin(np.abs(cand))])


def rotate_view(poses: np.ndarray, cov: np.ndarray, ref: int,
                theta: float) -> tuple[np.ndarray, np.ndarray]:
    """Robot-frame view ``ref``'s poses (N, 4) and covariances (N, 4, 4) turned by ``theta``
    about its origin (positions and headings of every robot but the reference)."""
    c, s = np.cos(theta), np.sin(theta)
    rot = np.eye(4)
    rot[:2, :2] = [[c, -s], [s, c]]
    cov_out = cov.copy()
    others = np.arange(poses.shape[0]) != ref
    cov_out[others] = rot @ cov[others] @ rot.T
    return _transform_about_ref(poses, theta, False, ref), cov_out


def explained_counts(poses: np.ndarray, frame: MeasurementFrame,
                     tol: float = np.radians(3.0)) -> np.ndarray:
    """(N,) per observer, its detections within ``tol`` in azimuth of some other robot at its
    current heading (what :func:`yaw_vote` returns as the current count), all at once."""
    b = frame.bearings
    n = poses.shape[0]
    az = np.arctan2(b.vectors[..., 1], b.vectors[..., 0])  # (N, K)
    d = poses[None, :, :2] - poses[:, None, :2]
    world = np.arctan2(d[..., 1], d[..., 0])  # (obs, tgt)
    err = np.abs(np.angle(np.exp(1j * (az[:, :, None] + poses[:, 3, None, None]
                                       - world[:, None, :]))))
    err[:, :, np.arange(n)] = np.where(np.eye(n, dtype=bool)[:, None, :], np.inf,
                                       err[:, :, np.arange(n)])
    return ((err.min(2) < tol) & b.valid).sum(1)


def _motion(poses: np.ndarray, frame: MeasurementFrame, dt: float, q_vel: float, q_yaw: float,
            q_walk: float, q_walk_yaw: float
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Every robot of ``poses`` (N, 4) moved by its odometry over ``dt`` in the view's current
    frame: the moved poses, the Jacobian d(new)/d(old) (N, 4, 4; a yaw error moves the position)
    and the process noise variances of position and yaw (N,) each (``q_walk*`` without
    odometry)."""
    o = frame.odometry
    v = np.where(o.valid[:, None], o.velocity, 0.0)
    w = np.where(o.valid, o.yaw_rate, 0.0)
    out = poses.copy()
    c, s = np.cos(poses[:, 3]), np.sin(poses[:, 3])
    out[:, 0] += dt * (c * v[:, 0] - s * v[:, 1])
    out[:, 1] += dt * (s * v[:, 0] + c * v[:, 1])
    out[:, 2] += dt * v[:, 2]
    out[:, 3] += dt * w
    jac = np.tile(np.eye(4), (poses.shape[0], 1, 1))
    jac[:, 0, 3] = dt * (-s * v[:, 0] - c * v[:, 1])
    jac[:, 1, 3] = dt * (c * v[:, 0] - s * v[:, 1])
    qv = np.where(o.valid, q_vel, q_walk) ** 2 * dt
    qw = np.where(o.valid, q_yaw, q_walk_yaw) ** 2 * dt
    return out, jac, qv, qw


def _into_reference(out: np.ndarray, ref: int) -> tuple[np.ndarray, np.ndarray]:
    """Moved poses re-expressed in the moved reference's frame (the reference at the origin)
    and the rotation (4, 4) that carries covariances there."""
    new_ref = out[ref].copy()
    out = to_reference(out, new_ref)
    cr, sr = np.cos(new_ref[3]), np.sin(new_ref[3])
    rot = np.eye(4)
    rot[:2, :2] = [[cr, sr], [-sr, cr]]
    out[ref] = 0.0
    return out, rot


def propagate(poses: np.ndarray, cov: np.ndarray, frame: MeasurementFrame, dt: float,
              ref: int, q_vel: float, q_yaw: float, q_walk: float,
              q_walk_yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Poses (N, 4) and covariances (N, 4, 4) of one view predicted by odometry over ``dt``."""
    out, jac, qv, qw = _motion(poses, frame, dt, q_vel, q_yaw, q_walk, q_walk_yaw)
    cov = jac @ cov @ np.swapaxes(jac, 1, 2)
    cov[:, [0, 1, 2], [0, 1, 2]] += qv[:, None]
    cov[:, 3, 3] += qw
    if ref != REF_MAP:  # the frame moved with the reference robot
        out, rot = _into_reference(out, ref)
        cov = rot @ cov @ rot.T
    out[:, 3] = (out[:, 3] + np.pi) % (2 * np.pi) - np.pi
    return out, cov


def propagate_joint(jcov: np.ndarray, poses: np.ndarray, frame: MeasurementFrame, dt: float,
                    ref: int, q_vel: float, q_yaw: float, q_walk: float,
                    q_walk_yaw: float) -> np.ndarray:
    r"""The joint covariance (4N, 4N) of one view predicted over ``dt`` as :func:`propagate`
    predicts its poses (N, 4, before the step) and 4x4 blocks: per robot the odometry
    Jacobian (and, in a robot frame, the rotation into the reference's new frame) on both sides,
    plus each robot's process noise on its own block. In a robot frame the reference's own
    odometry noise moves every other robot at once (a shift of the frame and a rotation about
    its origin), so it enters as one correlated term :math:`G\,Q_{ref}\,G^T` with, for robot
    j at :math:`(x_j, y_j)` in the new frame, :math:`\partial(x_j, y_j, z_j, \psi_j) /
    \partial(t_x, t_y, t_z, \theta) = [[-1, 0, 0, y_j], [0, -1, 0, -x_j], [0, 0, -1, 0],
    [0, 0, 0, -1]]` (zero for the reference itself, which stays at the origin)."""
    n = poses.shape[0]
    out, f, qv, qw = _motion(poses, frame, dt, q_vel, q_yaw, q_walk, q_walk_yaw)
    q = np.zeros((n, 4, 4))
    q[:, [0, 1, 2], [0, 1, 2]] = qv[:, None]
    q[:, 3, 3] = qw
    g = None
    if ref != REF_MAP:
        new, rot = _into_reference(out, ref)
        f = rot @ f
        q = rot @ q @ rot.T
        g = np.zeros((n, 4, 4))
        g[:, [0, 1, 2, 3], [0, 1, 2, 3]] = -1.0
        g[:, 0, 3], g[:, 1, 3] = new[:, 1], -new[:, 0]
        g[ref] = 0.0
    idx = np.arange(n)
    fb4 = np.zeros((n, 4, n, 4))
    fb4[idx, :, idx, :] = f
    fb = fb4.reshape(4 * n, 4 * n)
    out = fb @ jcov @ fb.T  # (block-diagonal: one BLAS product beats a 3-operand einsum)
    out.reshape(n, 4, n, 4)[idx, :, idx, :] += q
    if g is not None:
        gq = np.diag([qv[ref]] * 3 + [qw[ref]])
        gf = g.reshape(4 * n, 4)
        out += gf @ gq @ gf.T
    return 0.5 * (out + out.T)
