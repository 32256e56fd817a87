"""TIERS cooperative multi-robot UWB: 4 ground robots, 6 inter-robot ranges, OptiTrack 2-D pose.

Source: TIERS/uwb-cooperative-mrs-localization (Xianjia Yu et al., "Loosely Coupled Odometry,
UWB Ranging, and Cooperative Spatial Detection for Relative Monte-Carlo Multi-Robot
Localization", arXiv:2304.06264; MIT licence). Recording ``4robots_data_01``: turtle01, 03 and 04
drive circles, turtle05 is static.

Format:

* ``4robots_data_01.npz``: 1508 synchronized samples without timestamps; keys
  ``uwb_range_{5_1,5_3,5_4,4_3,4_1,3_1}_np`` (m; 0 = no reading received yet),
  ``optitrack_turtle0{1,3,4,5}_pose_np`` (x, y in m) and ``..._orientation_np`` (yaw, rad).
  About 14 % of consecutive range samples repeat the previous value exactly; at 1 cm resolution
  that is what a real reading often does, so repeats are kept (stale and fresh readings cannot
  be told apart).
* ``rosbag2_*.db3`` (ROS 2 bag) is a different, 17-s recording (2022-11-28): not loaded.

Time base (assumed): sample ``i`` is at ``i / sample_rate_hz`` s, ``sample_rate_hz`` = 7.31 by
default. It was estimated by aligning the npz yaw traces with the once-per-second stamps of
``20221011_processed.csv`` (the same run, 7 rows per second): median yaw mismatch 0.020 rad at
7.31 Hz against 0.034 rad at 7.25 Hz and 0.086 rad at the ~7.4 Hz the shared README quotes.
Ranges and poses are samples of the same instant, so no clock offset applies.

Layout: A = 0, N = 4 (robots 0..3 = turtle01, 03, 04, 05), T = 1 UWB tag per robot, assumed at
the body origin (offset unknown); z = 0 for every pose (2-D OptiTrack). M = 6 slots in the
simulator's pair order (lower robot initiates): (0,1), (0,2), (0,3), (1,2), (1,3), (2,3) =
npz pairs 3_1, 4_1, 5_1, 4_3, 5_3, 5_4. ``visible`` False (camera detections are not in the npz).

Residuals measured (every non-zero sample): the ranges read long, per-pair median biases +0.19
(5_1) to +0.49 m (5_3), median ``meas - true`` +0.35 m; median |residual| after removing the
per-pair bias 5.0 cm. 10 Hz frames: 1 sequence, 2,062 frames, 6 slots (73 % valid); 63 valid
slots exceed 1 m (bias + noise) and are flagged ``range_outlier``.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from amber_env.measurements import SensorLayout

from ..sequence import Sequence
from ._common import Track, bin_latest, build_parts, frame_grid, missing_error

__all__ = ["load_tiers_4robots", "ROBOTS", "PAIRS", "DEFAULT_SAMPLE_RATE_HZ", "recordings_in"]

KIND = "tiers_4robots"
CITATION = "TIERS/uwb-cooperative-mrs-localization"
ROBOTS = ("01", "03", "04", "05")
PAIRS = ("3_1", "4_1", "5_1", "4_3", "5_3", "5_4")  # npz key order of the slots
DEFAULT_SAMPLE_RATE_HZ = 7.31


def recordings_in(directory: Path) -> list[Path]:
    """The ``*4robots_data_*.npz`` files of a folder, sorted."""
    return sorted(directory.glob("*4robots_data_*.npz")) if directory.is_dir() else []


def _slot_pair(key: str) -> tuple[int, int]:
    hi, lo = (ROBOTS.index(f"0{c}") for c in key.split("_"))
    return min(hi, lo), max(hi, lo)


def _read(path: Path) -> dict[str, np.ndarray]:
    keys = [f"uwb_range_{p}_np" for p in PAIRS]
    for r in ROBOTS:
        keys += [f"optitrack_turtle{r}_pose_np", f"optitrack_turtle{r}_orientation_np"]
    try:
        with np.load(path, allow_pickle=False) as z:
            lacking = [k for k in keys if k not in z.files]
            if lacking:
                raise ValueError(f"{KIND}: '{path}' lacks keys {lacking}; has {z.files}")
            data = {k: np.asarray(z[k], float) for k in keys}
    except (OSError, zipfile.BadZipFile) as e:
        raise missing_error(path, f"a readable npz ({e})", KIND) from e
    n = {v.shape[0] for v in data.values()}
    if len(n) != 1:
        raise ValueError(f"{KIND}: '{path}' arrays differ in length: "
                         f"{ {k: v.shape for k, v in data.items()} }")
    return data


def _load_one(path: Path, rate_hz: float, sample_rate_hz: float, max_gap: float,
              outlier_threshold: float) -> list[Sequence]:
    if not (np.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise ValueError(f"sample_rate_hz must be positive, got {sample_rate_hz}")
    data = _read(path)
    n_samples = data[f"uwb_range_{PAIRS[0]}_np"].shape[0]
    t = np.arange(n_samples) / sample_rate_hz
    tracks = []
    for r in ROBOTS:
        xy = data[f"optitrack_turtle{r}_pose_np"].reshape(n_samples, -1)[:, :2]
        pos = np.concatenate([xy, np.zeros((n_samples, 1))], 1)
        tracks.append(Track.from_samples(t, pos, data[f"optitrack_turtle{r}_orientation_np"],
                                         pos[:, None, :], f"{KIND} '{path}' turtle{r}"))
    layout = SensorLayout(len(ROBOTS), 1, np.zeros((0, 3)), np.zeros((1, 3)))
    ends = [_slot_pair(p) for p in PAIRS]
    tx = layout.tag_id(np.array([a for a, _ in ends]), 0)
    rx = layout.tag_id(np.array([b for _, b in ends]), 0)
    values = np.stack([data[f"uwb_range_{p}_np"] for p in PAIRS], 1)
    start = max(tr.time[0] for tr in tracks)
    stop = min(tr.time[-1] for tr in tracks)
    frame_t = frame_grid(float(start), float(stop), rate_hz)
    slots = np.broadcast_to(np.arange(len(PAIRS)), values.shape)
    bins = bin_latest(frame_t, np.repeat(t, len(PAIRS)), slots, values, len(PAIRS))
    meta: dict[str, Any] = {
        "source": KIND, "citation": CITATION, "licence": "MIT", "kind": "real",
        "rate_hz": rate_hz, "recording": path.stem, "files": [path.name],
        "robots": [f"turtle{r}" for r in ROBOTS], "static_robots": ["turtle05"],
        "pairs": list(PAIRS), "tag_offset": "unknown, assumed at the body origin",
        "sample_rate_hz": sample_rate_hz,
        "time_base": f"assumed uniform: sample i at i / {sample_rate_hz} s (npz has no stamps)",
    }
    return build_parts(f"{KIND}_{path.stem}", layout, tracks, frame_t, tx, rx, bins, meta,
                       max_gap, rate_hz, outlier_threshold=outlier_threshold)


def load_tiers_4robots(directory: str | os.PathLike, rate_hz: float = 10.0,
                       sample_rate_hz: float = DEFAULT_SAMPLE_RATE_HZ, max_gap: float = 1.0,
                       outlier_threshold: float = 1.0) -> list[Sequence]:
    """One Sequence per ``*4robots_data_*.npz`` file.

    Args:
        directory: the folder holding ``4robots_data_01.npz``.
        rate_hz: frame rate.
        sample_rate_hz: the assumed (uniform) rate of the npz samples.
        max_gap: largest pose gap (s) interpolated over (rows with NaN poses are gaps).
        outlier_threshold: ``range_outlier`` where ``|meas - true|`` exceeds it (m).
    """
    directory = Path(directory)
    files = recordings_in(directory)
    if not files:
        raise missing_error(directory, "4robots_data_01.npz (any *4robots_data_*.npz)", KIND)
    out: list[Sequence] = []
    for path in files:
        out += _load_one(path, rate_hz, sample_rate_hz, max_gap, outlier_threshold)
    return out
