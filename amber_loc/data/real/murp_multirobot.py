"""MURP multi-robot UWB: 3 robots x 6 antennas, inter-robot TWR only (no anchors), mocap poses.

Source: mit-acl/murp-datasets (Fishberg, Quiter, How, "MURP: Multi-Agent Ultra-Wideband
Relative Pose Estimation with Constrained Communications in 3D Environments", RA-L 2024);
licence not stated, cite. The shared copy holds trial ``16`` with 1-s averaged windows.

Format (``README_parsed.md`` and ``shared/data/real/README.md``):

* ``<TRIAL>_base-<A>_targ-<B>_win-1_step-1.csv``, one per ordered robot pair (six files): ``t``
  (s since the start of the collect, one row per second), relative pose of B in A's frame,
  absolute poses ``A_x..A_yaw`` / ``B_x..B_yaw`` (m, degrees), ``I_J`` the mean range (m) over
  the 1-s window from base antenna I to target antenna J, ``I_J_std``, ``I_J_t`` (truth),
  ``I_J_err``. Empty / NaN cells occur (a window without a reading): invalid.
* Agents: 1 = acl-beta, 2 = acl-alpha, 3 = acl-delta -> robots 0, 1, 2.
* Antenna extrinsics (solved from the truth columns, not documented upstream): antenna k = 1..6
  at radius 0.32 m, angle 30 + 60 (k - 1) deg, z = 0 in the body frame; the body rotation is
  ``Rx(roll) Ry(pitch) Rz(yaw)``. ``tag_positions`` / ``range_true`` use that full rotation and
  reproduce the ``I_J_t`` columns to 1e-14 m; the pose keeps yaw only (roll/pitch <= 3.7 deg).

Layout: A = 0, N = 3, T = 6; robot r's antenna k is sensor ``6 r + k``. M = 216 slots: for each
ordered pair (A, B) in file order (sorted by A, then B), the 36 antenna pairs ``I_J`` in
row-major order; tx = base antenna, rx = target antenna. Both directions of a robot pair are
kept (they are separate files; they agree to 6 mm median).

Time base: the ``t`` column; a row's readings are stamped at its ``t`` (the window's 1 Hz time).
With the default ``rate_hz`` = 1.0 each frame holds exactly one row. Poses of one robot are
identical in every file that holds it; the truth track is taken from the first file listing it.
``visible`` is False (no camera).

Residuals measured on trial 16 (1 Hz): median ``meas - true`` +0.002 m (no overall bias),
median |residual| 10.1 cm raw, 6.0 cm after a per-slot median bias (per-slot biases -0.18 to
+0.24 m). 1 sequence, 211 frames, 216 slots; 289 of the 45,575 valid window means are more than
1 m long (NLOS-like, all positive) and flagged ``range_outlier``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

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
    read_csv,
)

__all__ = ["load_murp_multirobot", "ANTENNA_OFFSETS", "AGENTS", "euler_matrix", "trials_in"]

KIND = "murp_multirobot"
CITATION = "mit-acl/murp-datasets (Fishberg et al., RA-L 2024)"
AGENTS = {1: "acl-beta", 2: "acl-alpha", 3: "acl-delta"}
_ANGLES = np.radians(30.0 + 60.0 * np.arange(6))
ANTENNA_OFFSETS = np.stack([0.32 * np.cos(_ANGLES), 0.32 * np.sin(_ANGLES), np.zeros(6)], -1)
_FILE = re.compile(r"(?P<trial>[^_]+)_base-(?P<a>\d+)_targ-(?P<b>\d+)_(?P<window>win-\d+_step-\d+)"
                   r"\.csv")
_POSE = ("x", "y", "z", "roll", "pitch", "yaw")


def euler_matrix(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(n, 3, 3) ``Rx(roll) @ Ry(pitch) @ Rz(yaw)`` (radians)."""
    cr, sr, cp, sp, cy, sy = (f(a) for a in (roll, pitch, yaw) for f in (np.cos, np.sin))
    o, z = np.ones_like(roll), np.zeros_like(roll)
    rx = np.stack([np.stack([o, z, z], -1), np.stack([z, cr, -sr], -1),
                   np.stack([z, sr, cr], -1)], -2)
    ry = np.stack([np.stack([cp, z, sp], -1), np.stack([z, o, z], -1),
                   np.stack([-sp, z, cp], -1)], -2)
    rz = np.stack([np.stack([cy, -sy, z], -1), np.stack([sy, cy, z], -1),
                   np.stack([z, z, o], -1)], -2)
    return rx @ ry @ rz


def trials_in(directory: Path, window: str) -> dict[str, list[Path]]:
    """Pair files per trial, in ``directory`` or (when it has none) its sub-folders."""
    def scan(d: Path) -> dict[str, list[Path]]:
        out: dict[str, list[Path]] = {}
        for p in sorted(d.glob("*_base-*_targ-*.csv")):
            m = _FILE.fullmatch(p.name)
            if m and m["window"] == window:
                out.setdefault(m["trial"], []).append(p)
        return out
    if not directory.is_dir():
        return {}
    found = scan(directory)
    if not found:
        for sub in sorted(p for p in directory.iterdir() if p.is_dir()):
            found.update(scan(sub))
    return found


def _pair(path: Path) -> tuple[int, int]:
    m = _FILE.fullmatch(path.name)
    assert m is not None
    return int(m["a"]), int(m["b"])


def _track(t: np.ndarray, pose: np.ndarray, what: str) -> Track:
    """Truth from (n, 6) ``x y z roll pitch yaw`` rows (m, degrees)."""
    roll, pitch, yaw = (np.radians(pose[:, k]) for k in (3, 4, 5))
    rot = euler_matrix(roll, pitch, yaw)
    tags = pose[:, None, :3] + np.einsum("nij,kj->nki", rot, ANTENNA_OFFSETS)
    return Track.from_samples(t, pose[:, :3], yaw, tags, what)


def _load_trial(trial: str, files: list[Path], rate_hz: float, max_gap: float,
                outlier_threshold: float) -> list[Sequence]:
    pairs = sorted((_pair(p), p) for p in files)
    agents = sorted({a for (ab, _) in pairs for a in ab})
    if agents != sorted(AGENTS):
        raise ValueError(f"{KIND}: trial {trial} has agents {agents}, expected "
                         f"{sorted(AGENTS)} ({AGENTS})")
    layout = SensorLayout(len(agents), 6, np.zeros((0, 3)), ANTENNA_OFFSETS.copy())
    tracks: dict[int, Track] = {}
    stamps, slots, values, tx, rx = [], [], [], [], []
    antenna = [(i, j) for i in range(1, 7) for j in range(1, 7)]
    for p_idx, ((a, b), path) in enumerate(pairs):
        header, rows = read_csv(path, header=True, kind=KIND)
        col = {name: c for c, name in enumerate(header)}
        need = ["t"] + [f"{w}_{k}" for w in "AB" for k in _POSE] + [f"{i}_{j}" for i, j in antenna]
        lacking = [n for n in need if n not in col]
        if lacking:
            raise ValueError(f"{KIND}: '{path}' lacks columns {lacking[:6]}")
        v = float_matrix(rows, [col[n] for n in need])
        t = v[:, 0]
        for who, agent, off in (("A", a, 1), ("B", b, 7)):
            if agent not in tracks:
                tracks[agent] = _track(t, v[:, off:off + 6], f"{KIND} '{path}' {who}")
        ok_t = np.isfinite(t)
        stamps.append(np.repeat(t[ok_t], 36))
        slots.append(np.tile(p_idx * 36 + np.arange(36), int(ok_t.sum())))
        values.append(v[ok_t, 13:].ravel())
        tx += [int(layout.tag_id(a - 1, i - 1)) for i, _ in antenna]
        rx += [int(layout.tag_id(b - 1, j - 1)) for _, j in antenna]
    track_list = [tracks[a] for a in agents]
    start = max(tr.time[0] for tr in track_list)
    stop = min(tr.time[-1] for tr in track_list)
    frame_t = frame_grid(float(start), float(stop), rate_hz)
    m = len(tx)
    bins = bin_latest(frame_t, np.concatenate(stamps), np.concatenate(slots),
                      np.concatenate(values), m)
    meta: dict[str, Any] = {
        "source": KIND, "citation": CITATION, "licence": "not stated, cite", "kind": "real",
        "rate_hz": rate_hz, "trial": trial, "files": [p.name for _, p in pairs],
        "robots": [AGENTS[a] for a in agents], "pairs": [list(ab) for ab, _ in pairs],
        "antenna_extrinsics": "radius 0.32 m, angle 30 + 60 (k - 1) deg, z 0; "
                              "R = Rx(roll) Ry(pitch) Rz(yaw)",
        "time_base": "column t (s since the start of the collect), 1-s averaged windows",
    }
    return build_parts(f"{KIND}_{trial}", layout, track_list, frame_t, np.asarray(tx),
                       np.asarray(rx), bins, meta, max_gap, rate_hz,
                       outlier_threshold=outlier_threshold)


def load_murp_multirobot(directory: str | os.PathLike, rate_hz: float = 1.0,
                         window: str = "win-1_step-1", max_gap: float = 2.0,
                         outlier_threshold: float = 1.0) -> list[Sequence]:
    """One Sequence per trial (and per part between pose gaps > ``max_gap`` s).

    Args:
        directory: a trial folder with the six ``*_base-*_targ-*.csv`` files, or a folder of
            trial folders.
        rate_hz: frame rate (default 1.0, the rate of the averaged windows).
        window: the file family ``win-W_step-S`` (only the 1-s windows are shared).
        max_gap: largest pose gap (s) interpolated over.
        outlier_threshold: ``range_outlier`` where ``|meas - true|`` exceeds it (m).
    """
    directory = Path(directory)
    trials = trials_in(directory, window)
    if not trials:
        raise missing_error(directory, f"<TRIAL>_base-<A>_targ-<B>_{window}.csv pair files "
                            "(or trial sub-folders holding them)", KIND)
    out: list[Sequence] = []
    for trial in sorted(trials):
        out += _load_trial(trial, trials[trial], rate_hz, max_gap, outlier_threshold)
    return out
