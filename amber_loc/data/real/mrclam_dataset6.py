"""UTIAS MRCLAM dataset 6: 5 robots, real monocular-camera detections of each other, Vicon truth.

Source: UTIAS Multi-Robot Cooperative Localization and Mapping dataset 6 (K. Y. K. Leung,
T. D. Barfoot, H. H. T. Liu, IJRR 30(8), 2011); licence not stated, cite. Not UWB: no ranges.

Format (whitespace-separated, ``#`` comments):

* ``Barcodes.dat``: ``subject barcode``; subjects 1-5 are the robots, 6-20 landmarks.
* ``RobotN_Groundtruth.dat``: ``time x y theta`` (Vicon, ~60 Hz, s / m / rad).
* ``RobotN_Measurement.dat``: ``time barcode range bearing``; the second column is the
  *barcode* read (not the subject), bearing in rad relative to the heading, CCW. A few barcodes
  (34, 43, 50) are in no table: misreads.
* ``Landmark_Groundtruth.dat``: ``subject x y sx sy`` (goes to ``meta["landmarks"]``).

What the loader makes of it:

* Bearings to other robots become unit vectors ``(cos b, sin b, 0)`` in the observer's body
  frame, ANONYMOUS: per frame and observer the detections are shuffled (``seed``) into the first
  slots and padded to ``K`` (``max_detections``, default the largest count found, so none is
  dropped); the identity is only in ``GroundTruth.bearing_robot`` (subject - 1; -1 clutter;
  -2 padding) and ``bearing_true`` is the noise-free Vicon bearing at the detection time.
  A frame keeps the latest detection of each robot by each observer in ``(t_{k-1}, t_k]``.
* Landmark (6-20) and unknown-barcode detections are dropped by default: they are identified
  landmarks, not robots, and the tracker has no map. Their positions are in ``meta``. With
  ``landmarks_as_clutter=True`` they are kept as anonymous clutter (``bearing_robot`` -1,
  ``bearing_true`` 0), the realistic case of a detector that cannot read barcodes.
* The coarse camera range is dropped (the contract's bearings are unit vectors only).
* ``bearing_measured[i]``: observer i reported any detection (robot, landmark or misread) in
  the frame, the only evidence that its camera was processing. ``visible[i, j]``: i detected j
  in the frame (a lower bound of the true visibility).
* No UWB: M = 0 range slots (empty arrays of the right shapes); one nominal tag per robot at
  the body origin, the simulator's shape with UWB disabled. This copy has no ``Odometry.dat``:
  odometry ``valid`` False.
* Time: Vicon clock. Robot 1's Vicon ends at 771.87 s (the others at 900 s), so the frames span
  0.015-771.87 s after the first Vicon sample (7,719 frames at 10 Hz); ``duration`` (s) limits
  it further. Vicon gaps up to 2.03 s (robot 4, 2.2 cm of motion) are interpolated
  (``max_gap`` 2.5 s).

Measured: 3,988 robot-to-robot detections, 3,733 inside the frames' span (K = 4 slots suffice);
median angle between measured and Vicon bearings 0.29 deg over all raw detections (0.28 deg over
the kept ones), p90 1.0 deg, mean -0.08 deg (no bias worth removing).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from amber_env.measurements import SensorLayout

from ..sequence import Sequence
from ._common import (
    BearingBins,
    RangeBins,
    Track,
    build_parts,
    frame_grid,
    frame_index,
    missing_error,
)

__all__ = ["load_mrclam_dataset6", "read_table", "NUM_ROBOTS", "bearing_vectors"]

KIND = "mrclam_dataset6"
CITATION = "UTIAS MRCLAM dataset 6 (Leung, Barfoot, Liu, IJRR 2011)"
NUM_ROBOTS = 5


def read_table(path: Path, columns: int) -> np.ndarray:
    """(n, columns) floats of a whitespace table with ``#`` comments; rows with a NaN dropped."""
    if not path.is_file():
        raise missing_error(path, "the expected .dat file", KIND)
    try:
        v = np.loadtxt(path, comments="#", ndmin=2, dtype=float)
    except ValueError as e:
        raise ValueError(f"{KIND}: cannot parse '{path}': {e}") from e
    if v.size == 0:
        return np.zeros((0, columns))
    if v.shape[1] < columns:
        raise ValueError(f"{KIND}: '{path}' has {v.shape[1]} columns, expected {columns}")
    v = v[:, :columns]
    return v[np.isfinite(v).all(1)]


def bearing_vectors(angle: np.ndarray) -> np.ndarray:
    """Planar bearings (rad, body frame, CCW) -> unit vectors (..., 3) with z = 0."""
    return np.stack([np.cos(angle), np.sin(angle), np.zeros_like(angle)], -1)


def _barcodes(directory: Path) -> dict[int, int]:
    """barcode -> subject."""
    table = read_table(directory / "Barcodes.dat", 2)
    return {int(b): int(s) for s, b in table}


def _landmarks(directory: Path) -> dict[str, list[float]]:
    path = directory / "Landmark_Groundtruth.dat"
    if not path.is_file():
        return {}
    return {str(int(r[0])): [float(r[1]), float(r[2])] for r in read_table(path, 3)}


def _true_bearing(tracks: list[Track], observer: np.ndarray, target: np.ndarray,
                  t: np.ndarray) -> np.ndarray:
    out = np.zeros(t.size)
    for i in range(len(tracks)):
        for j in range(len(tracks)):
            sel = (observer == i) & (target == j)
            if i == j or not sel.any():
                continue
            pi, yi, _ = tracks[i].at(t[sel])
            pj, _, _ = tracks[j].at(t[sel])
            d = pj - pi
            out[sel] = np.arctan2(d[:, 1], d[:, 0]) - yi
    return out


def _latest(key: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Indices keeping, per key, the row with the latest time (ties: the later row)."""
    order = np.lexsort((np.arange(key.size), t, key))
    ks = key[order]
    return order[np.r_[ks[1:] != ks[:-1], True]] if ks.size else order


def _pack(frame_t: np.ndarray, det: dict[str, np.ndarray], measured: np.ndarray,
          max_detections: int | None, seed: int) -> tuple[BearingBins, dict[str, int]]:
    """Shuffle each (frame, observer)'s detections into the first slots, pad to K."""
    f, n = measured.shape
    k_idx, obs = det["frame"], det["observer"]
    group = k_idx * n + obs
    counts = np.bincount(group, minlength=f * n)
    k = int(max_detections) if max_detections is not None else max(1, int(counts.max(initial=0)))
    if k < 1:
        raise ValueError(f"max_detections must be >= 1, got {max_detections}")
    rng = np.random.default_rng(seed)
    order = np.lexsort((rng.random(group.size), group))
    gs = group[order]
    first = np.cumsum(counts) - counts
    rank = np.arange(gs.size) - first[gs]
    keep = rank < k
    src, r = order[keep], rank[keep]
    out = BearingBins.empty(f, n, k)
    fi, oi = k_idx[src], obs[src]
    out.vectors[fi, oi, r] = det["vector"][src]
    out.true[fi, oi, r] = det["true"][src]
    out.valid[fi, oi, r] = True
    out.robot[fi, oi, r] = det["robot"][src]
    out.measured[:] = measured
    hit = det["robot"] >= 0
    out.visible[k_idx[hit], obs[hit], det["robot"][hit]] = True
    return out, {"slots": k, "truncated": int((~keep).sum())}


def _detections(directory: Path, codes: dict[int, int], tracks: list[Track], t_ref: float,
                frame_t: np.ndarray, landmarks_as_clutter: bool
                ) -> tuple[dict[str, np.ndarray], np.ndarray, dict[str, int]]:
    """All kept detections (frame, observer, robot, vector, true), ``measured`` (F, N), counts."""
    n, f = len(tracks), frame_t.size
    measured = np.zeros((f, n), bool)
    parts: list[dict[str, np.ndarray]] = []
    stats = {"robot_detections": 0, "landmark_detections": 0, "unknown_barcode_detections": 0,
             "self_detections": 0, "outside_frames": 0, "duplicates_in_frame": 0}
    for i in range(n):
        m = read_table(directory / f"Robot{i + 1}_Measurement.dat", 4)
        t, subject = m[:, 0] - t_ref, np.array([codes.get(int(b), 0) for b in m[:, 1]], int)
        k = frame_index(frame_t, t)
        inside = k >= 0
        stats["outside_frames"] += int((~inside).sum())
        measured[k[inside], i] = True
        is_robot = (subject >= 1) & (subject <= n) & (subject != i + 1)
        stats["self_detections"] += int((subject == i + 1).sum())
        stats["landmark_detections"] += int((inside & (subject > n)).sum())
        stats["unknown_barcode_detections"] += int((inside & (subject == 0)).sum())
        keep = inside & (is_robot | (landmarks_as_clutter & ((subject > n) | (subject == 0))))
        sel = np.flatnonzero(keep)
        # one detection per (frame, barcode): the latest
        latest = sel[_latest(k[sel] * 1000 + m[sel, 1].astype(int), t[sel])]
        stats["duplicates_in_frame"] += int(sel.size - latest.size)
        robot = np.where(is_robot[latest], subject[latest] - 1, -1)
        stats["robot_detections"] += int((robot >= 0).sum())
        true = np.zeros((latest.size, 3))
        hit = robot >= 0
        true[hit] = bearing_vectors(_true_bearing(tracks, np.full(int(hit.sum()), i), robot[hit],
                                                  t[latest][hit]))
        parts.append({"frame": k[latest], "observer": np.full(latest.size, i),
                      "robot": robot, "vector": bearing_vectors(m[latest, 3]), "true": true})
    det = {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}
    return det, measured, stats


def load_mrclam_dataset6(directory: str | os.PathLike, rate_hz: float = 10.0,
                         duration: float | None = None, max_detections: int | None = None,
                         landmarks_as_clutter: bool = False, seed: int = 0,
                         max_gap: float = 2.5) -> list[Sequence]:
    """The recording as one Sequence (more only if Vicon gaps exceed ``max_gap`` s).

    Args:
        directory: the folder holding ``Barcodes.dat`` and ``RobotN_{Groundtruth,Measurement}.dat``.
        rate_hz: frame rate.
        duration: keep only the first ``duration`` seconds of frames (None: all).
        max_detections: K, detection slots per observer (None: the largest count found).
        landmarks_as_clutter: keep landmark / misread detections as anonymous clutter.
        seed: seed of the within-frame shuffle.
        max_gap: largest Vicon gap (s) interpolated over.
    """
    directory = Path(directory)
    if not (directory / "Barcodes.dat").is_file():
        raise missing_error(directory, "Barcodes.dat and Robot1..5_{Groundtruth,Measurement}.dat",
                            KIND)
    codes = _barcodes(directory)
    gts = [read_table(directory / f"Robot{i}_Groundtruth.dat", 4)
           for i in range(1, NUM_ROBOTS + 1)]
    if any(g.shape[0] < 2 for g in gts):
        raise ValueError(f"{KIND}: '{directory}' Groundtruth files have "
                         f"{[g.shape[0] for g in gts]} rows, need >= 2 each")
    t_ref = float(np.floor(min(g[0, 0] for g in gts)))
    tracks = []
    for i, g in enumerate(gts):
        pos = np.concatenate([g[:, 1:3], np.zeros((g.shape[0], 1))], 1)
        tracks.append(Track.from_samples(g[:, 0] - t_ref, pos, g[:, 3], pos[:, None, :],
                                         f"{KIND} Robot{i + 1}_Groundtruth.dat"))
    start = max(tr.time[0] for tr in tracks)
    stop = min(tr.time[-1] for tr in tracks)
    if duration is not None:
        if not duration > 0:
            raise ValueError(f"duration must be positive seconds or None, got {duration}")
        stop = min(stop, start + duration)
    frame_t = frame_grid(float(start), float(stop), rate_hz)
    det, measured, stats = _detections(directory, codes, tracks, t_ref, frame_t,
                                       landmarks_as_clutter)
    cam, pack_stats = _pack(frame_t, det, measured, max_detections, seed)
    layout = SensorLayout(NUM_ROBOTS, 1, np.zeros((0, 3)), np.zeros((1, 3)))
    empty = np.zeros(0, np.int64)
    meta: dict[str, Any] = {
        "source": KIND, "citation": CITATION, "licence": "not stated, cite", "kind": "real",
        "rate_hz": rate_hz, "robots": [f"Robot{i}" for i in range(1, NUM_ROBOTS + 1)],
        "robot_barcodes": {str(s): b for b, s in codes.items() if 1 <= s <= NUM_ROBOTS},
        "landmarks": _landmarks(directory), "landmarks_as_clutter": landmarks_as_clutter,
        "shuffle_seed": seed, "max_detections": pack_stats["slots"],
        "truncated_detections": pack_stats["truncated"], **stats,
        "time_base": "Vicon clock, seconds after the first Vicon sample",
        "files": ["Barcodes.dat"] + [f"Robot{i}_{w}.dat" for i in range(1, NUM_ROBOTS + 1)
                                     for w in ("Groundtruth", "Measurement")],
    }
    return build_parts(KIND, layout, tracks, frame_t, empty, empty,
                       RangeBins.empty(frame_t.size, 0), meta, max_gap, rate_hz, bearings=cam,
                       t_ref=t_ref)
