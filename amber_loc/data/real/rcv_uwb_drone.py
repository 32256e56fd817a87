"""RCV UWB drone dataset: one drone, 4 fixed anchors, 1 tag, TWR at ~6 Hz per anchor.

Source: cjhhalla/RCV_uwb_dataset (Choe & Shim 2024, "Addressing Relative Pose Impact on UWB
Localization: Dataset Introduction and Analysis", arXiv:2407.03890); licence not stated, cite.
The shared copy holds ``sequence2``.

Format (checked against the truth, see ``shared/data/real/README.md``):

* ``anchor.yaml``: ``anchorN: [{position: {data: [x, y, z]}}, {orientation: {data: [...]}}]``,
  N = 1..A; anchor ``N`` becomes sensor id ``N - 1`` (orientation unused).
* ``anchor_N.csv``: ``Time,Address,Range,Rxpower,Position X..Z,Orientation X..W``; one TWR range
  to anchor N per row (wall-clock stamp ``YYYY-MM-DD HH:MM:SS.ffffff``) with the drone pose
  interpolated by the authors (unused: the loader interpolates ``gt.csv`` itself). Range 0
  means invalid. Wild outliers (up to 272 m) exist and are kept as valid measurements; the
  truth flags them in ``range_outlier`` (``|meas - true| > 1 m``: 12 raw readings in
  ``sequence2``).
* ``gt.csv``: ``Time,Position X..Z,Orientation X..W`` (Qualisys, ~100 Hz, quaternion x, y, z, w).
  Its first row is a lone sample 71 s before the rest; the frames start at the first range.

Assumptions: the tag sits at the body origin (offset unknown: zero), so ``tag_positions`` is the
position. ``yaw`` from the quaternion; roll/pitch are dropped from the pose (the drone tilts:
``meta["max_tilt_deg"]``). ``visible`` False (no camera).

Clock: the range stamps lag the pose. ``time_offset`` (added to the range stamps) defaults to
-0.08 s, the middle of the flat minimum of the residual: median |residual| after a per-anchor
median bias is 3.25 cm for offsets -0.06..-0.10 s against 3.63 cm at 0 and 4.1 cm at -0.2 s.
Raw median residual +0.215 m (the ranges read long; per-anchor biases +0.16..+0.28 m).
10 Hz frames: 1 sequence, 1,790 frames, 4 slots, 12 slots flagged ``range_outlier``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import yaml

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
    quat_to_rpy,
    read_csv,
)

__all__ = ["load_rcv_uwb_drone", "read_anchors", "sequence_dirs", "DEFAULT_TIME_OFFSET"]

KIND = "rcv_uwb_drone"
CITATION = "cjhhalla/RCV_uwb_dataset (Choe & Shim 2024)"
DEFAULT_TIME_OFFSET = -0.08


def sequence_dirs(directory: Path) -> list[Path]:
    """``directory`` itself when it holds ``anchor.yaml``, else its sub-folders that do."""
    if (directory / "anchor.yaml").is_file():
        return [directory]
    if not directory.is_dir():
        return []
    return sorted(p for p in directory.iterdir() if (p / "anchor.yaml").is_file())


def read_anchors(path: Path) -> np.ndarray:
    """(A, 3) anchor positions from ``anchor.yaml`` (keys ``anchor1`` .. ``anchorA``)."""
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise missing_error(path, f"a readable anchor.yaml ({e})", KIND) from e
    if not isinstance(doc, dict):
        raise ValueError(f"{KIND}: '{path}' is not a mapping of anchorN entries")
    found: dict[int, list[float]] = {}
    for key, entry in doc.items():
        m = re.fullmatch(r"anchor(\d+)", str(key))
        if m is None:
            continue
        items = entry if isinstance(entry, list) else [entry]
        pos = next((it["position"]["data"] for it in items
                    if isinstance(it, dict) and "position" in it), None)
        if pos is None or len(pos) != 3:
            raise ValueError(f"{KIND}: '{path}' {key} has no 3-element position, got {pos}")
        found[int(m.group(1))] = [float(v) for v in pos]
    ids = sorted(found)
    if not ids or ids != list(range(1, len(ids) + 1)):
        raise ValueError(f"{KIND}: '{path}' must list anchor1..anchorA, got {ids}")
    return np.array([found[i] for i in ids])


def _read_truth(path: Path, t_ref: float) -> tuple[Track, float]:
    header, rows = read_csv(path, header=True, kind=KIND)
    want = ["Time", "Position X", "Position Y", "Position Z", "Orientation X", "Orientation Y",
            "Orientation Z", "Orientation W"]
    if header[:8] != want:
        raise ValueError(f"{KIND}: '{path}' header {header}, expected {want}")
    t = parse_wallclock(r[0] for r in rows) - t_ref
    v = float_matrix(rows, range(1, 8))
    roll, pitch, yaw = quat_to_rpy(v[:, 6], v[:, 3], v[:, 4], v[:, 5])
    track = Track.from_samples(t, v[:, :3], yaw, v[:, None, :3], f"{KIND} '{path}'")
    tilt = np.abs(np.concatenate([roll, pitch]))
    tilt = tilt[np.isfinite(tilt)]
    return track, float(np.degrees(tilt.max())) if tilt.size else 0.0


def _read_ranges(directory: Path, num_anchors: int) -> tuple[np.ndarray, np.ndarray,
                                                              np.ndarray]:
    """Stamps, anchor index and range of every row of ``anchor_1.csv`` .. ``anchor_A.csv``."""
    stamps, anchors, values = [], [], []
    for a in range(num_anchors):
        path = directory / f"anchor_{a + 1}.csv"
        header, rows = read_csv(path, header=True, kind=KIND)
        if header[:3] != ["Time", "Address", "Range"]:
            raise ValueError(f"{KIND}: '{path}' header starts {header[:3]}, expected "
                             f"['Time', 'Address', 'Range']")
        stamps.append(parse_wallclock(r[0] for r in rows))
        values.append(float_matrix(rows, [2])[:, 0])
        anchors.append(np.full(len(rows), a))
    return np.concatenate(stamps), np.concatenate(anchors), np.concatenate(values)


def _load_one(directory: Path, rate_hz: float, time_offset: float, max_gap: float,
              outlier_threshold: float) -> list[Sequence]:
    anchors = read_anchors(directory / "anchor.yaml")
    stamp, anchor, value = _read_ranges(directory, len(anchors))
    if not np.isfinite(stamp).any():
        raise ValueError(f"{KIND}: no readable stamp in '{directory}/anchor_*.csv'")
    t_ref = float(np.floor(np.nanmin(stamp)))
    stamp = stamp - t_ref + time_offset
    track, tilt_deg = _read_truth(directory / "gt.csv", t_ref)
    good = np.isfinite(stamp) & np.isfinite(value) & (value > 0)
    if not good.any():
        raise ValueError(f"{KIND}: no valid range (> 0) in '{directory}/anchor_*.csv'")
    start = max(float(stamp[good].min()), float(track.time[0]))
    stop = min(float(stamp[good].max()), float(track.time[-1]))
    frame_t = frame_grid(start, stop, rate_hz)
    bins = bin_latest(frame_t, stamp, anchor, value, len(anchors))
    layout = SensorLayout(1, 1, anchors, np.zeros((1, 3)))
    tx = np.full(len(anchors), int(layout.tag_id(0, 0)))
    rx = np.arange(len(anchors))
    meta: dict[str, Any] = {
        "source": KIND, "citation": CITATION, "licence": "not stated, cite", "kind": "real",
        "rate_hz": rate_hz, "sequence": directory.name, "time_offset_s": time_offset,
        "files": ["anchor.yaml", "gt.csv"] + [f"anchor_{a + 1}.csv" for a in range(len(anchors))],
        "max_tilt_deg": tilt_deg, "tag_offset": "unknown, assumed zero (body origin)",
        "time_base": "wall clock of the recording; range stamps + time_offset_s",
        "robots": ["drone"], "invalid_readings": int((~good).sum()),
    }
    return build_parts(f"{KIND}_{directory.name}", layout, [track], frame_t, tx, rx, bins, meta,
                       max_gap, rate_hz, outlier_threshold=outlier_threshold, t_ref=t_ref)


def load_rcv_uwb_drone(directory: str | os.PathLike, rate_hz: float = 10.0,
                       time_offset: float = DEFAULT_TIME_OFFSET, max_gap: float = 1.0,
                       outlier_threshold: float = 1.0) -> list[Sequence]:
    """One Sequence per sequence folder (and per part between truth gaps > ``max_gap`` s).

    Args:
        directory: a sequence folder (``anchor.yaml``, ``anchor_N.csv``, ``gt.csv``) or a folder
            of such sequence folders.
        rate_hz: frame rate.
        time_offset: seconds added to the range stamps (default -0.08: they lag the pose).
        max_gap: largest truth gap (s) interpolated over.
        outlier_threshold: ``range_outlier`` where ``|meas - true|`` exceeds it (m).
    """
    directory = Path(directory)
    dirs = sequence_dirs(directory)
    if not dirs:
        raise missing_error(directory, "anchor.yaml, anchor_N.csv and gt.csv (or sub-folders "
                            "holding them)", KIND)
    out: list[Sequence] = []
    for d in dirs:
        out += _load_one(d, rate_hz, time_offset, max_gap, outlier_threshold)
    return out
