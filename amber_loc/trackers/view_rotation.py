"""The rotation/reflection about the reference that a single-tag robot-frame view starts from.

Ranges between single-tag robots fix their configuration (MDS) up to a rotation and a
reflection about the reference; only the reference's own camera sees that rotation, through
anonymous detections. :func:`rotation_score` scores every candidate on a grid of angles and
both reflections by

    S(f, a) = sum_d max_r L_dr  -  w_miss * sum_r [r in view] (1 - max_d L_dr),
    L_dr = exp(-e_dr^2 / (2 sigma^2)),

with ``e_dr`` the azimuth error of detection ``d`` to other robot ``r`` as the candidate puts
it and ``sigma = max(SIGMA, atan(POS_SIGMA / |p_r|))`` (a near robot's azimuth is the less
certain). The first sum is a soft count of explained detections: the MDS layout is off by
0.3-0.6 m at frame 0, its azimuths by up to 10 deg (tens of degrees for a robot under a metre
away), so a hard tolerance lets many candidates explain every detection and the first of
them wins. The second is negative information: a robot the
candidate puts well inside the camera's field of view and range (``SensorLayout.camera_fov_deg``
and ``camera_range``, margins :data:`FOV_MARGIN` and :data:`RANGE_MARGIN`) should have been seen
(misses and occlusion happen, so each costs :data:`MISS_WEIGHT` of a detection; leaving out
robots a nearer one of the layout hides measured worse); it is left out
where the layout does not know the camera or the reference's camera took no frame.
:func:`plateau_middle` picks the middle of the longest run of equally good angles (a reference
that sees no one: every angle that keeps the others out of view).

Lab scenes, frame 0 (test + 12 extra trajectories, 65 views each, 51 of them with the
reference seeing a robot; `out/s13/init_final.py`, development measurement): views more than
1 m off after the orientation, of those seeing a robot, 76 % (lab-los) and 61 % (lab-nlos)
with the hard count, 47 % and 49 % with this score; the best rotation of the same layout
(oracle) 12 % and 24 %. What is left is mostly the reflection a reference seeing one or two
robots cannot tell.
"""

from __future__ import annotations

import numpy as np

from amber_env.measurements import MeasurementFrame

__all__ = ["rotation_score", "plateau_middle", "detection_azimuths", "candidate_azimuths",
           "azimuth_residuals", "SIGMA", "MISS_WEIGHT"]

SIGMA = np.radians(5.0)  # azimuth spread of the frame-0 layout's robots (rad), at least
POS_SIGMA = 0.3  # ... or wider: the layout's position error (m) seen from the reference
MISS_WEIGHT = 0.5  # cost of a robot predicted in view but not detected, in detections
FOV_MARGIN = np.radians(10.0)  # a robot counts as in view this far inside the field of view
RANGE_MARGIN = 1.0  # ... and this far (m) inside the camera's range


def rotation_score(poses: np.ndarray, frame: MeasurementFrame, ref: int,
                   angles: np.ndarray) -> np.ndarray:
    """(2, A) score S of reflection (0: none, 1: y -> -y) then rotation ``angles`` (A,) (rad)
    about the reference of ``poses`` (N, 4), in robot ``ref``'s frame; zeros without other
    robots, or without detections and camera calibration."""
    others = np.delete(poses[:, :2], ref, axis=0)  # (R, 2)
    dist = np.hypot(others[:, 0], others[:, 1])
    pred = candidate_azimuths(others, angles, (1.0, -1.0))  # (2, A, R)
    det = detection_azimuths(frame, ref)
    score, seen = np.zeros(pred.shape[:2]), np.zeros(pred.shape)
    if det.size and others.size:
        sig = np.maximum(SIGMA, np.arctan2(POS_SIGMA, dist))
        lik = np.exp(-0.5 * (azimuth_residuals(det, pred) / sig) ** 2)  # (2, A, D, R)
        score, seen = lik.max(-1).sum(-1), lik.max(-2)
    missed = _in_view(frame, ref, dist, np.angle(np.exp(1j * pred))) * (1.0 - seen)
    return score - MISS_WEIGHT * missed.sum(-1)


def detection_azimuths(frame: MeasurementFrame, ref: int) -> np.ndarray:
    """(D,) azimuths (rad) of robot ``ref``'s valid detections in its body frame."""
    b = frame.bearings
    return np.arctan2(b.vectors[ref, :, 1], b.vectors[ref, :, 0])[b.valid[ref]]


def candidate_azimuths(others: np.ndarray, angles: np.ndarray,
                       flips: tuple[float, ...]) -> np.ndarray:
    """(F, A, R) azimuth (rad, unwrapped) of each point ``others`` (R, 2) of a robot-frame view
    once reflected by ``flips`` (1: none, -1: about the x-axis), then turned by ``angles``."""
    az = np.arctan2(others[:, 1], others[:, 0])
    return np.asarray(flips)[:, None, None] * az[None, None, :] + angles[None, :, None]


def azimuth_residuals(det: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """(F, A, D, R) wrapped error of each detection ``det`` (D,) to each predicted azimuth
    ``pred`` (F, A, R)."""
    return np.angle(np.exp(1j * (det[None, None, :, None] - pred[:, :, None, :])))


def _in_view(frame: MeasurementFrame, ref: int, dist: np.ndarray,
             pred: np.ndarray) -> np.ndarray:
    """(2, A, R) bool: robot r, ``dist`` (R,) m away at wrapped azimuth ``pred`` (2, A, R),
    lies well inside the reference camera's view and range (all False where the camera is
    unknown or took no frame)."""
    lay = frame.layout
    if lay.camera_fov_deg is None or lay.camera_range is None \
            or not frame.bearings.measured[ref]:
        return np.zeros(pred.shape, bool)
    half = np.radians(lay.camera_fov_deg) / 2.0 - FOV_MARGIN
    return (np.abs(pred) < half) & (dist < lay.camera_range - RANGE_MARGIN)[None, None, :]


def plateau_middle(best: np.ndarray) -> int:
    """Index of the middle of the longest circular run of True in ``best`` (A,) (0 if all)."""
    n = best.size
    if best.all() or not best.any():
        return 0
    start = int(np.argmin(best))  # a False: no run wraps past it
    rolled = np.roll(best, -start)
    edges = np.diff(np.concatenate([[0], rolled.astype(np.int8), [0]]))
    begin, end = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    k = int(np.argmax(end - begin))
    return int((start + begin[k] + (end[k] - begin[k]) // 2) % n)
