"""LIAS planar rigid-body localization: one trolley, 8 fixed anchors, 3 tags (TWR at 100 Hz).

Source: LIAS-CUHKSZ/Efficient-Pose-Estimation-via-UWB-measurements (MIT licence), "Dynamic
Dataset", runs ``fast`` / ``mid`` / ``slow`` (the shared copy holds ``mid``, 129 s).

Format (checked against the truth, see ``shared/data/real/README.md``):

* ``UWB_dynamic_exp_<run>.csv``: no header, 25 columns: a wall-clock stamp
  ``YYYY-MM-DD H:MM:SS.fff`` then 24 ranges in metres ordered anchor-major (column
  ``2 + 3 * anchor + tag``, 1-based). Empty cells are missing readings.
* ``motion_capture_dynamic_exp_<run>.csv``: header ``time,x,y,z,rotation,,,``; body-origin
  position (m, z up) and a quaternion whose order is NOT the upstream README's: w = column 6,
  x = column 5, y = column 8, z = column 7 (1-based). ``tag_world = p + R(q) t_tag``. Duplicated
  stamps exist (198 in ``mid``); the last row of a stamp is kept.
* ``calibration/{slope,bias,sigma}.xlsx``: 24 values each, index ``tag * 8 + anchor``, model
  ``meas - true = slope * true + bias``. Parsed with the standard library (zipfile + xml); the
  values go to ``meta["calibration"]`` and are applied to the ranges only with
  ``calibrated=True`` (``value = (meas - bias) / (1 + slope)``).

Layout: A = 8 anchors (README positions), N = 1 robot, T = 3 tags (README body offsets); sensor
ids: anchors 0..7, tag k is 8 + k. M = 24 slots in the file's anchor-major order: slot
``3 * a + k`` has tx = tag ``8 + k``, rx = anchor ``a``.

Truth: ``yaw`` from the quaternion. Roll and pitch are not zero but small (``mid``: at most 1.5
deg, p99 1.0 deg); the pose keeps only yaw (the contract's planar pose), while ``tag_positions``
and ``range_true`` use the full rotation (the effect is < 7 mm). ``visible`` is False (no
camera). Both files share one wall clock; the default ``time_offset`` 0 is kept because the
residual is flat in it (4.68 cm at -0.1 s, 4.74 cm at 0, 5.03 cm at +0.1 s).

Residuals measured on ``mid`` (every raw reading, truth at its stamp): median ``meas - true``
+0.172 m (the ranges read long); median |residual| after removing a per-pair median bias 4.7 cm;
with the upstream calibration 4.7 cm as well. 10 Hz frames: 1,291 frames, 24 slots.
"""

from __future__ import annotations

import os
import re
import zipfile
from pathlib import Path
from typing import Any
from xml.etree import ElementTree

import numpy as np

from amber_env.measurements import SensorLayout

from ..sequence import Sequence
from ._common import (
    Track,
    bin_latest,
    build_parts,
    float_matrix,
    frame_grid,
    missing_error,
    parse_wallclock,
    quat_to_matrix,
    quat_to_rpy,
    read_csv,
)

__all__ = ["load_lias_planar_rbl", "ANCHORS", "TAG_OFFSETS", "read_calibration", "runs_in"]

KIND = "lias_planar_rbl"
CITATION = "LIAS-CUHKSZ/Efficient-Pose-Estimation-via-UWB-measurements"
ANCHORS = np.array([
    [-3.4203, 3.0053, 1.0442], [0.0016, 3.0110, 1.0446], [3.6056, 2.9795, 1.0463],
    [3.6011, -0.0008, 1.0422], [3.5674, -3.0087, 1.0443], [-0.0072, -2.9652, 1.0444],
    [-3.4673, -2.9587, 1.0445], [-3.4858, -0.0098, 1.0457]])
TAG_OFFSETS = np.array([[-0.0689, -0.1423, 0.0011], [-0.0750, 0.1402, 0.0016],
                        [0.2034, 0.1451, -0.0008]])
_UWB = "UWB_dynamic_exp_{}.csv"
_MOCAP = "motion_capture_dynamic_exp_{}.csv"
_NS = "{http://schemas.openxmlformats.org/spreadsheetml/2006/main}"


def runs_in(directory: Path) -> list[str]:
    """Run names (e.g. ``mid``) with both a UWB and a motion-capture file, sorted."""
    runs = []
    for p in sorted(directory.glob(_UWB.format("*"))):
        run = p.name[len("UWB_dynamic_exp_"):-len(".csv")]
        if (directory / _MOCAP.format(run)).is_file():
            runs.append(run)
    return runs


def _xlsx_column(path: Path) -> list[float]:
    """Numbers of the first sheet of an .xlsx file in row order (standard library only)."""
    with zipfile.ZipFile(path) as z:
        root = ElementTree.fromstring(z.read("xl/worksheets/sheet1.xml"))
    cells: list[tuple[int, float]] = []
    for c in root.iter(f"{_NS}c"):
        v = c.find(f"{_NS}v")
        if v is not None and v.text is not None:
            ref = c.get("r", "")
            row = int(re.sub(r"\D", "", ref) or len(cells) + 1)
            cells.append((row, float(v.text)))
    return [v for _, v in sorted(cells)]


def read_calibration(directory: str | os.PathLike) -> dict[str, list[float]] | None:
    """``{"slope", "bias", "sigma"}`` (24 values each, index ``tag * 8 + anchor``) from
    ``calibration/*.xlsx``; None when the folder is absent."""
    cal = Path(directory) / "calibration"
    if not cal.is_dir():
        return None
    out: dict[str, list[float]] = {}
    for key in ("slope", "bias", "sigma"):
        path = cal / f"{key}.xlsx"
        try:
            values = _xlsx_column(path)
        except (OSError, KeyError, zipfile.BadZipFile, ElementTree.ParseError) as e:
            raise ValueError(f"{KIND}: cannot read calibration '{path}': {e}") from e
        if len(values) != 24:
            raise ValueError(f"{KIND}: calibration '{path}' has {len(values)} values, "
                             f"expected 24 (tag * 8 + anchor)")
        out[key] = values
    return out


def _read_ranges(path: Path) -> tuple[np.ndarray, np.ndarray]:
    _, rows = read_csv(path, header=False, kind=KIND)
    if rows and len(rows[0]) != 25:
        raise ValueError(f"{KIND}: '{path}' has {len(rows[0])} columns, expected 25 "
                         f"(stamp + 8 anchors x 3 tags)")
    return parse_wallclock(r[0] for r in rows), float_matrix(rows, range(1, 25))


def _read_mocap(path: Path, t_ref: float) -> tuple[Track, float]:
    """Truth track (times minus ``t_ref``) and the largest |roll|, |pitch| in degrees."""
    _, rows = read_csv(path, header=True, kind=KIND)
    t = parse_wallclock(r[0] for r in rows) - t_ref
    v = float_matrix(rows, range(1, 8))  # x y z, then quaternion columns 5..8 (1-based)
    p, qx, qw, qz, qy = v[:, :3], v[:, 3], v[:, 4], v[:, 5], v[:, 6]
    roll, pitch, yaw = quat_to_rpy(qw, qx, qy, qz)
    tags = p[:, None, :] + np.einsum("nij,kj->nki", quat_to_matrix(qw, qx, qy, qz), TAG_OFFSETS)
    track = Track.from_samples(t, p, yaw, tags, f"{KIND} '{path}'")
    tilt = np.concatenate([np.abs(roll), np.abs(pitch)])
    tilt = tilt[np.isfinite(tilt)]
    return track, float(np.degrees(tilt.max())) if tilt.size else 0.0


def _load_run(directory: Path, run: str, rate_hz: float, time_offset: float,
              calibration: dict[str, list[float]] | None, calibrated: bool, max_gap: float,
              outlier_threshold: float) -> list[Sequence]:
    stamp, ranges = _read_ranges(directory / _UWB.format(run))
    if not np.isfinite(stamp).any():
        raise ValueError(f"{KIND}: no readable stamp in '{directory / _UWB.format(run)}'")
    t_ref = float(np.floor(np.nanmin(stamp)))
    stamp = stamp - t_ref
    track, tilt_deg = _read_mocap(directory / _MOCAP.format(run), t_ref)
    if calibrated:
        if calibration is None:
            raise missing_error(directory / "calibration", "slope.xlsx, bias.xlsx, sigma.xlsx "
                                "(needed by calibrated=True)", KIND)
        pair = [k * 8 + a for a in range(8) for k in range(3)]  # slot 3a+k -> tag*8+anchor
        slope, bias = (np.asarray(calibration[k])[pair] for k in ("slope", "bias"))
        ranges = (ranges - bias) / (1.0 + slope)
    stamp = stamp + time_offset
    ok = np.isfinite(stamp)
    start = max(float(np.nanmin(stamp)), float(track.time[0]))
    frame_t = frame_grid(start, min(float(np.nanmax(stamp)), float(track.time[-1])), rate_hz)
    slots = np.broadcast_to(np.arange(24), ranges.shape)
    bins = bin_latest(frame_t, np.repeat(stamp[ok], 24), slots[ok], ranges[ok], 24)
    layout = SensorLayout(1, 3, ANCHORS.copy(), TAG_OFFSETS.copy())
    a, k = np.divmod(np.arange(24), 3)
    tx, rx = layout.tag_id(0, k), a
    meta: dict[str, Any] = {
        "source": KIND, "citation": CITATION, "licence": "MIT", "kind": "real",
        "rate_hz": rate_hz, "run": run, "time_offset_s": time_offset,
        "files": [_UWB.format(run), _MOCAP.format(run)], "max_tilt_deg": tilt_deg,
        "calibrated": calibrated, "calibration": calibration,
        "calibration_index": "tag * 8 + anchor; meas - true = slope * true + bias",
        "time_base": "wall clock of the recording (UWB and mocap share it)",
        "robots": ["trolley"],
    }
    return build_parts(f"{KIND}_{run}", layout, [track], frame_t, tx, rx, bins, meta, max_gap,
                       rate_hz, outlier_threshold=outlier_threshold, t_ref=t_ref)


def load_lias_planar_rbl(directory: str | os.PathLike, rate_hz: float = 10.0,
                         runs: list[str] | None = None, time_offset: float = 0.0,
                         calibrated: bool = False, max_gap: float = 0.5,
                         outlier_threshold: float = 1.0) -> list[Sequence]:
    """One Sequence per run (and per part between mocap gaps > ``max_gap`` s).

    Args:
        directory: the folder holding ``UWB_dynamic_exp_<run>.csv`` and
            ``motion_capture_dynamic_exp_<run>.csv``.
        rate_hz: frame rate.
        runs: run names to load (default: every complete run found, sorted).
        time_offset: seconds added to the UWB stamps to put them on the mocap clock.
        calibrated: apply the upstream per-pair calibration to the range values.
        max_gap: largest mocap gap (s) interpolated over.
        outlier_threshold: ``range_outlier`` where ``|meas - true|`` exceeds it (m).
    """
    directory = Path(directory)
    found = runs_in(directory) if directory.is_dir() else []
    if runs is None:
        runs = found
    if not runs or any(r not in found for r in runs):
        missing = [r for r in runs if r not in found] if runs else []
        raise missing_error(directory, f"{_UWB.format('<run>')} and {_MOCAP.format('<run>')} "
                            f"(runs found: {found}, missing: {missing})", KIND)
    calibration = read_calibration(directory)
    out: list[Sequence] = []
    for run in runs:
        out += _load_run(directory, run, rate_hz, time_offset, calibration, calibrated,
                         max_gap, outlier_threshold)
    return out
