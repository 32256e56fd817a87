"""Shared machinery of the real-data loaders: file parsing, truth tracks, fixed-rate binning and
the assembly of a :class:`~amber_loc.data.Sequence`.

Conventions every loader follows (each loader's docstring says where it departs):

* Frame ``k`` is at time ``t_k = t_0 + k / rate_hz`` and holds, per range slot, the latest valid
  reading stamped in ``(t_{k-1}, t_k]`` (causal: a frame never holds a reading from its future).
  Readings that are NaN, non-finite or ``<= 0`` are invalid. Invalid slots hold 0.
* Truth comes from motion capture: positions (and tag positions) are interpolated linearly,
  yaw on the circle (unwrapped, interpolated, wrapped to [-pi, pi)). Velocity and yaw rate are
  central differences of the interpolated truth over +/- max(0.05 s, truth sample spacing).
* ``range_true`` of a *valid* slot is the true antenna distance at the reading's own timestamp
  (plus the loader's clock offset), so ``range_error`` is the sensor's error alone, not the
  motion during the bin; an invalid slot holds the true distance at the frame time.
  ``range_outlier`` = valid and ``|range_error| > outlier_threshold`` (1 m by default).
  ``range_nlos`` is False and ``collisions`` 0 (unknown in the recordings).
* Frames whose truth samples around them are further apart than ``max_gap`` seconds are cut,
  splitting a recording into parts (each its own Sequence); parts shorter than
  ``max(2 frames, 1 s)`` are dropped.
* No odometry is synthesized: ``odom_valid`` is False with zeros unless a dataset records it.
* A dataset without a camera has ``K = 1`` padding slot (``bearing_robot`` -2, never valid,
  ``bearing_measured`` False), the simulator's shape for a disabled camera.
"""

from __future__ import annotations

import calendar
import csv
import datetime as dt
import math
import os
from collections.abc import Iterable
from collections.abc import Sequence as Seq
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from amber_env.measurements import SensorLayout

from ..sequence import Sequence

__all__ = ["KINDS", "Track", "RangeBins", "BearingBins", "read_csv", "float_matrix",
           "parse_wallclock", "frame_grid", "frame_index", "bin_latest", "truth_runs", "assemble",
           "build_parts", "missing_error", "quat_to_matrix", "quat_to_rpy", "wrap"]

KINDS = ("lias_planar_rbl", "rcv_uwb_drone", "murp_multirobot", "tiers_4robots",
         "mrclam_dataset6")

_T = TypeVar("_T")


# ---- errors and parsing ----------------------------------------------------------------------
def missing_error(path: str | os.PathLike, expected: str, kind: str) -> ValueError:
    """The ValueError every loader raises for a missing or unreadable input."""
    return ValueError(f"{kind}: '{path}' does not hold {expected} (allowed kinds: "
                      f"{', '.join(KINDS)})")


def read_csv(path: Path, header: bool, kind: str) -> tuple[list[str], list[list[str]]]:
    """Rows of a comma-separated file as strings; blank lines skipped."""
    if not path.is_file():
        raise missing_error(path, "the expected csv file", kind)
    with path.open(newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and any(c.strip() for c in r)]
    if header:
        if not rows:
            raise ValueError(f"{kind}: '{path}' is empty, expected a header line")
        return [c.strip() for c in rows[0]], rows[1:]
    return [], rows


def _to_float(cell: str) -> float:
    try:
        return float(cell)
    except ValueError:
        return math.nan


def float_matrix(rows: Seq[Seq[str]], cols: Seq[int]) -> np.ndarray:
    """(len(rows), len(cols)) floats; empty, short or unparsable cells become NaN."""
    out = np.full((len(rows), len(cols)), np.nan)
    for i, row in enumerate(rows):
        n = len(row)
        out[i] = [_to_float(row[c]) if c < n else math.nan for c in cols]
    return out


def parse_wallclock(stamps: Iterable[str]) -> np.ndarray:
    """``YYYY-MM-DD H:MM:SS[.fff...]`` strings -> seconds since 1970 (the naive wall clock read
    as UTC, so the result does not depend on the machine's time zone). Bad stamps -> NaN."""
    out: list[float] = []
    cache: dict[str, float] = {}
    for s in stamps:
        try:
            day, clock = s.strip().split(" ", 1)
            base = cache.get(day)
            if base is None:
                d = dt.date.fromisoformat(day)
                base = cache[day] = float(calendar.timegm(d.timetuple()))
            h, m, sec = clock.strip().split(":")
            out.append(base + int(h) * 3600.0 + int(m) * 60.0 + float(sec))
        except ValueError:
            out.append(math.nan)
    return np.asarray(out, float)


# ---- rotations --------------------------------------------------------------------------------
def wrap(a: np.ndarray) -> np.ndarray:
    """Radians wrapped to [-pi, pi)."""
    return (np.asarray(a, float) + np.pi) % (2.0 * np.pi) - np.pi


def quat_to_matrix(w: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(n, 3, 3) rotation matrices of (normalized) quaternions given component-wise."""
    n = np.sqrt(w * w + x * x + y * y + z * z)
    n = np.where(n > 0, n, 1.0)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def quat_to_rpy(w: np.ndarray, x: np.ndarray, y: np.ndarray,
                z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roll, pitch, yaw (ZYX convention, radians) of quaternions given component-wise."""
    r = quat_to_matrix(w, x, y, z)
    yaw = np.arctan2(r[:, 1, 0], r[:, 0, 0])
    pitch = np.arcsin(np.clip(-r[:, 2, 0], -1.0, 1.0))
    roll = np.arctan2(r[:, 2, 1], r[:, 2, 2])
    return roll, pitch, yaw


# ---- truth ------------------------------------------------------------------------------------
def _interp(t: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """np.interp over the leading axis of ``fp`` (any trailing shape)."""
    flat = fp.reshape(fp.shape[0], -1)
    out = np.empty((t.size, flat.shape[1]))
    for j in range(flat.shape[1]):
        out[:, j] = np.interp(t, xp, flat[:, j])
    return out.reshape((t.size,) + fp.shape[1:])


@dataclass(frozen=True)
class Track:
    """Truth samples of one robot: strictly increasing ``time`` (n,), ``position`` (n, 3),
    unwrapped ``yaw`` (n,), world ``tags`` (n, T, 3)."""

    time: np.ndarray
    position: np.ndarray
    yaw: np.ndarray
    tags: np.ndarray

    @staticmethod
    def from_samples(time: np.ndarray, position: np.ndarray, yaw: np.ndarray,
                     tags: np.ndarray, what: str) -> Track:
        """Sort by time (stable), drop rows with any non-finite value, keep the last row of
        each duplicated stamp, unwrap yaw. ``what`` names the source in errors."""
        time = np.asarray(time, float)
        position, tags = np.asarray(position, float), np.asarray(tags, float)
        yaw = np.asarray(yaw, float)
        ok = (np.isfinite(time) & np.isfinite(position).all(1) & np.isfinite(yaw)
              & np.isfinite(tags).all((1, 2)))
        order = np.argsort(time[ok], kind="stable")
        t = time[ok][order]
        last = np.r_[t[1:] != t[:-1], True] if t.size else np.zeros(0, bool)
        idx = np.flatnonzero(ok)[order][last]
        if idx.size < 2:
            raise ValueError(f"{what}: need at least 2 valid truth samples, got {idx.size} "
                             f"of {time.size}")
        return Track(time[idx], position[idx], np.unwrap(yaw[idx]), tags[idx])

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position (len, 3), wrapped yaw (len,), tags (len, T, 3) at times ``t``."""
        t = np.asarray(t, float).ravel()
        return (_interp(t, self.time, self.position), wrap(np.interp(t, self.time, self.yaw)),
                _interp(t, self.time, self.tags))

    def rates(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World velocity (len, 3) and yaw rate (len,) by central differences."""
        h = max(0.05, float(np.median(np.diff(self.time))))
        hi = np.clip(t + h, self.time[0], self.time[-1])
        lo = np.clip(t - h, self.time[0], self.time[-1])
        span = hi - lo
        safe = np.where(span > 0, span, 1.0)
        dp = _interp(hi, self.time, self.position) - _interp(lo, self.time, self.position)
        dy = np.interp(hi, self.time, self.yaw) - np.interp(lo, self.time, self.yaw)
        good = span > 0
        return (np.where(good[:, None], dp / safe[:, None], 0.0), np.where(good, dy / safe, 0.0))

    def gap(self, t: np.ndarray) -> np.ndarray:
        """Spacing of the truth samples bracketing each time (inf outside the track)."""
        j = np.searchsorted(self.time, t, side="right")
        inside = (t >= self.time[0]) & (t <= self.time[-1])
        j = np.clip(j, 1, self.time.size - 1)
        g = self.time[j] - self.time[j - 1]
        exact = np.isin(t, self.time)
        return np.where(inside, np.where(exact, 0.0, g), np.inf)


# ---- frames and binning -----------------------------------------------------------------------
def frame_grid(start: float, stop: float, rate_hz: float) -> np.ndarray:
    """Frame times ``start + k / rate_hz`` up to ``stop`` (inclusive, 1e-9 s tolerance)."""
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be a positive finite number, got {rate_hz}")
    if not (math.isfinite(start) and math.isfinite(stop)) or stop < start:
        raise ValueError(f"no common time span of ranges and truth: start {start}, "
                         f"stop {stop}")
    n = int(math.floor((stop - start) * rate_hz + 1e-9)) + 1
    return start + np.arange(n) / rate_hz


@dataclass(frozen=True)
class RangeBins:
    """Binned ranges: ``value`` / ``valid`` / ``stamp`` (F, M); ``stamp`` is the truth-clock
    time of the kept reading (0 where invalid)."""

    value: np.ndarray
    valid: np.ndarray
    stamp: np.ndarray

    @staticmethod
    def empty(num_frames: int, num_slots: int) -> RangeBins:
        return RangeBins(np.zeros((num_frames, num_slots)),
                         np.zeros((num_frames, num_slots), bool),
                         np.zeros((num_frames, num_slots)))


def frame_index(frame_t: np.ndarray, stamp: np.ndarray) -> np.ndarray:
    """Frame of each stamp: the ``k`` with ``t_{k-1} < stamp <= t_k``; -1 outside the grid."""
    k = np.searchsorted(frame_t, stamp, side="left")
    period = frame_t[1] - frame_t[0] if frame_t.size > 1 else 1.0
    ok = (k < frame_t.size) & (stamp > frame_t[0] - period) & np.isfinite(stamp)
    return np.where(ok, k, -1)


def bin_latest(frame_t: np.ndarray, stamp: np.ndarray, slot: np.ndarray, value: np.ndarray,
               num_slots: int) -> RangeBins:
    """Keep per (frame, slot) the latest valid reading (ties: the later input row)."""
    stamp, value = np.asarray(stamp, float).ravel(), np.asarray(value, float).ravel()
    slot = np.asarray(slot, np.int64).ravel()
    k = frame_index(frame_t, stamp)
    ok = (k >= 0) & np.isfinite(value) & (value > 0) & (slot >= 0) & (slot < num_slots)
    out = RangeBins.empty(frame_t.size, num_slots)
    if not ok.any():
        return out
    key = k[ok] * num_slots + slot[ok]
    rows = np.flatnonzero(ok)
    order = np.lexsort((rows, stamp[ok], key))
    key_s = key[order]
    last = np.r_[key_s[1:] != key_s[:-1], True]
    src = rows[order][last]
    f, m = np.divmod(key_s[last], num_slots)
    out.value[f, m], out.valid[f, m], out.stamp[f, m] = value[src], True, stamp[src]
    return out


@dataclass(frozen=True)
class BearingBins:
    """Packed camera detections per frame: ``vectors`` / ``true`` (F, N, K, 3), ``valid`` /
    ``robot`` (F, N, K), ``measured`` (F, N), ``visible`` (F, N, N)."""

    vectors: np.ndarray
    valid: np.ndarray
    measured: np.ndarray
    robot: np.ndarray
    true: np.ndarray
    visible: np.ndarray

    @staticmethod
    def empty(num_frames: int, num_robots: int, k: int = 1) -> BearingBins:
        f, n = num_frames, num_robots
        return BearingBins(np.zeros((f, n, k, 3)), np.zeros((f, n, k), bool),
                           np.zeros((f, n), bool), np.full((f, n, k), -2, np.int64),
                           np.zeros((f, n, k, 3)), np.zeros((f, n, n), bool))


def _take(obj: _T, sl: slice) -> _T:
    return replace(obj, **{f.name: getattr(obj, f.name)[sl] for f in fields(obj)})  # type: ignore


def truth_runs(frame_t: np.ndarray, tracks: Seq[Track], max_gap: float,
               min_frames: int) -> list[tuple[int, int]]:
    """Maximal runs ``[start, stop)`` of frames inside every track whose bracketing truth
    samples are at most ``max_gap`` s apart; runs shorter than ``min_frames`` are dropped."""
    ok = np.ones(frame_t.size, bool)
    for tr in tracks:
        ok &= tr.gap(frame_t) <= max_gap
    edges = np.flatnonzero(np.diff(np.r_[0, ok.astype(np.int8), 0]))
    runs = [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]
    return [(a, b) for a, b in runs if b - a >= min_frames]


# ---- assembly ---------------------------------------------------------------------------------
def _sensor_positions(layout: SensorLayout, tracks: Seq[Track], sensor: int,
                      t: np.ndarray) -> np.ndarray:
    if sensor < layout.num_anchors:
        return np.broadcast_to(layout.anchor_positions[sensor], (t.size, 3))
    robot, tag = divmod(sensor - layout.num_anchors, layout.tags_per_robot)
    tr = tracks[robot]
    return _interp(t, tr.time, tr.tags[:, tag])


def _range_truth(layout: SensorLayout, tracks: Seq[Track], tx: np.ndarray, rx: np.ndarray,
                 frame_t: np.ndarray, bins: RangeBins) -> np.ndarray:
    f, m = bins.valid.shape
    when = np.where(bins.valid, bins.stamp, frame_t[:, None])
    ends = []
    for ids in (tx, rx):
        pos = np.zeros((f, m, 3))
        for s in np.unique(ids):
            cols = np.flatnonzero(ids == s)
            pts = _sensor_positions(layout, tracks, int(s), when[:, cols].ravel())
            pos[:, cols] = pts.reshape(f, cols.size, 3)
        ends.append(pos)
    return np.linalg.norm(ends[0] - ends[1], axis=-1)


def assemble(name: str, layout: SensorLayout, tracks: Seq[Track], frame_t: np.ndarray,
             time: np.ndarray, tx: np.ndarray, rx: np.ndarray, ranges: RangeBins,
             meta: dict[str, Any], bearings: BearingBins | None = None,
             outlier_threshold: float = 1.0) -> Sequence:
    """One Sequence from frame times (truth clock), truth tracks and binned measurements;
    ``time`` is the stored frame time (seconds since the recording's first frame)."""
    n, f = layout.num_robots, frame_t.size
    if len(tracks) != n:
        raise ValueError(f"{name}: {len(tracks)} truth tracks for {n} robots")
    pos = np.zeros((f, n, 3))
    yaw, yaw_rate = np.zeros((f, n)), np.zeros((f, n))
    vel = np.zeros((f, n, 3))
    tags = np.zeros((f, n, layout.tags_per_robot, 3))
    for i, tr in enumerate(tracks):
        pos[:, i], yaw[:, i], tags[:, i] = tr.at(frame_t)
        vel[:, i], yaw_rate[:, i] = tr.rates(frame_t)
    true = _range_truth(layout, tracks, tx, rx, frame_t, ranges)
    err = np.where(ranges.valid, ranges.value - true, 0.0)
    cam = bearings if bearings is not None else BearingBins.empty(f, n)
    arrays: dict[str, np.ndarray] = {
        "anchor_positions": np.asarray(layout.anchor_positions, float).reshape(-1, 3),
        "tag_offsets": np.asarray(layout.tag_offsets, float).reshape(-1, 3),
        "step": np.arange(f, dtype=np.int64), "time": np.asarray(time, float),
        "range_tx": np.asarray(tx, np.int64), "range_rx": np.asarray(rx, np.int64),
        "range_value": np.where(ranges.valid, ranges.value, 0.0),
        "range_valid": ranges.valid.copy(),
        "bearing_vectors": cam.vectors, "bearing_valid": cam.valid,
        "bearing_measured": cam.measured,
        "odom_velocity": np.zeros((f, n, 3)), "odom_yaw_rate": np.zeros((f, n)),
        "odom_valid": np.zeros((f, n), bool),
        "gt_position": pos, "gt_yaw": yaw, "gt_velocity": vel, "gt_yaw_rate": yaw_rate,
        "gt_tag_positions": tags, "gt_range_true": true,
        "gt_range_nlos": np.zeros(ranges.valid.shape, bool),
        "gt_range_outlier": ranges.valid & (np.abs(err) > outlier_threshold),
        "gt_range_error": err, "gt_bearing_robot": cam.robot, "gt_bearing_true": cam.true,
        "gt_visible": cam.visible, "gt_collisions": np.zeros((f, n), np.int64),
    }
    return Sequence(name, arrays, meta)


def build_parts(name: str, layout: SensorLayout, tracks: Seq[Track], frame_t: np.ndarray,
                tx: np.ndarray, rx: np.ndarray, ranges: RangeBins, meta: dict[str, Any],
                max_gap: float, rate_hz: float, bearings: BearingBins | None = None,
                outlier_threshold: float = 1.0, t_ref: float = 0.0) -> list[Sequence]:
    """Cut the frames at truth gaps (see :func:`truth_runs`) and assemble each part. Parts of
    one recording share the clock: ``time`` counts from the first frame of the grid, and
    ``meta["start_time"]`` is that frame on the recording's clock (``t_ref`` + ``frame_t[0]``,
    where the loader subtracted ``t_ref`` from every stamp to keep them small)."""
    if not (math.isfinite(max_gap) and max_gap > 0):
        raise ValueError(f"max_gap must be a positive number of seconds, got {max_gap}")
    min_frames = max(2, int(math.ceil(rate_hz)))
    runs = truth_runs(frame_t, tracks, max_gap, min_frames)
    if not runs:
        raise ValueError(f"{name}: no run of at least {min_frames} frames with truth gaps <= "
                         f"{max_gap} s among {frame_t.size} frames")
    out = []
    for p, (a, b) in enumerate(runs):
        sl = slice(a, b)
        part_meta = {**meta, "part": p, "num_parts": len(runs), "frames": [a, b],
                     "start_time": float(frame_t[0]) + t_ref, "max_gap_s": max_gap}
        part_name = name if len(runs) == 1 else f"{name}_part{p}"
        out.append(assemble(part_name, layout, tracks, frame_t[sl], np.arange(a, b) / rate_hz,
                            tx, rx,
                            _take(ranges, sl), part_meta,
                            None if bearings is None else _take(bearings, sl),
                            outlier_threshold))
    return out
