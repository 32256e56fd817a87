"""Loaders for the real recordings in ``shared/data/real`` (third-party, cite them): each turns a
recording into fixed-rate :class:`~amber_loc.data.Sequence` frames with interpolated motion-
capture truth, exactly the container the simulator's recordings use.

==================  =====================================================================
kind                what (see each module's docstring for format, assumptions, residuals)
==================  =====================================================================
lias_planar_rbl     1 trolley, 8 anchors, 3 tags, tag-anchor TWR, mocap
rcv_uwb_drone       1 drone, 4 anchors, 1 tag, tag-anchor TWR, Qualisys
murp_multirobot     3 robots x 6 antennas, inter-robot TWR (1-s means, 1 Hz), mocap
tiers_4robots       4 ground robots, 1 tag each, 6 inter-robot ranges, OptiTrack 2-D
mrclam_dataset6     5 robots, anonymous camera bearings to each other, Vicon; no UWB
==================  =====================================================================

``load_real("KIND=DIR")`` or ``load_real("DIR")`` (kind detected from the files present) or
``load_real("KIND")`` (the kind's folder under :func:`default_real_root`) returns a list of
Sequences (recordings with several runs, trials or parts give several). Conventions shared by
all loaders are described in :mod:`amber_loc.data.real._common`.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..sequence import Sequence
from ._common import KINDS
from .lias_planar_rbl import load_lias_planar_rbl, runs_in
from .mrclam_dataset6 import load_mrclam_dataset6
from .murp_multirobot import load_murp_multirobot, trials_in
from .rcv_uwb_drone import load_rcv_uwb_drone, sequence_dirs
from .tiers_4robots import load_tiers_4robots, recordings_in

__all__ = ["KINDS", "LOADERS", "load_real", "detect_kind", "default_real_root",
           "available_real", "load_lias_planar_rbl", "load_rcv_uwb_drone",
           "load_murp_multirobot", "load_tiers_4robots", "load_mrclam_dataset6"]

LOADERS: dict[str, Callable[..., list[Sequence]]] = {
    "lias_planar_rbl": load_lias_planar_rbl,
    "rcv_uwb_drone": load_rcv_uwb_drone,
    "murp_multirobot": load_murp_multirobot,
    "tiers_4robots": load_tiers_4robots,
    "mrclam_dataset6": load_mrclam_dataset6,
}

_SIGNS: dict[str, tuple[str, Callable[[Path], bool]]] = {  # kind -> (what, test)
    "lias_planar_rbl": ("UWB_dynamic_exp_<run>.csv + motion_capture_dynamic_exp_<run>.csv",
                        lambda d: bool(runs_in(d))),
    "rcv_uwb_drone": ("anchor.yaml (here or in a sequence sub-folder)",
                      lambda d: bool(sequence_dirs(d))),
    "murp_multirobot": ("*_base-*_targ-*_win-1_step-1.csv (here or in a trial sub-folder)",
                        lambda d: bool(trials_in(d, "win-1_step-1"))),
    "tiers_4robots": ("4robots_data_01.npz", lambda d: bool(recordings_in(d))),
    "mrclam_dataset6": ("Barcodes.dat", lambda d: (d / "Barcodes.dat").is_file()),
}


def _allowed() -> str:
    return ", ".join(KINDS)


def default_real_root() -> Path:
    """``$AMBER_REAL_DATA`` if set, else ``<repo root>/../shared/data/real`` where the repo root
    is the folder holding the ``amber_loc`` package. The folder may not exist."""
    env = os.environ.get("AMBER_REAL_DATA", "").strip()
    if env:
        return Path(env).expanduser()
    repo = Path(__file__).resolve().parents[3]
    return repo.parent / "shared" / "data" / "real"


def detect_kind(directory: str | os.PathLike) -> str:
    """The one kind whose files ``directory`` holds; ValueError when none or several match."""
    d = Path(directory)
    if not d.is_dir():
        raise ValueError(f"'{d}' is not a directory; expected a recording folder of one of the "
                         f"kinds: {_allowed()}")
    found = [kind for kind, (_, test) in _SIGNS.items() if test(d)]
    if len(found) != 1:
        expected = "; ".join(f"{k}: {what}" for k, (what, _) in _SIGNS.items())
        why = "no known files" if not found else f"files of several kinds {found}"
        raise ValueError(f"cannot detect the dataset kind of '{d}' ({why}); expected one of "
                         f"[{expected}] (allowed kinds: {_allowed()}); or pass 'KIND=DIR'")
    return found[0]


def available_real(root: str | os.PathLike | None = None) -> dict[str, Path]:
    """``{kind: folder}`` for each kind whose folder ``<root>/<kind>`` is present and
    recognised (root: :func:`default_real_root`)."""
    base = Path(root) if root is not None else default_real_root()
    out: dict[str, Path] = {}
    for kind in KINDS:
        d = base / kind
        if d.is_dir() and _SIGNS[kind][1](d):
            out[kind] = d
    return out


def _parse(spec: str) -> tuple[str, Path]:
    spec = spec.strip()
    if not spec:
        raise ValueError(f"empty spec; expected 'KIND=DIR', 'DIR' or 'KIND' (allowed kinds: "
                         f"{_allowed()})")
    if "=" in spec:
        kind, _, rest = spec.partition("=")
        kind = kind.strip()
        if kind in LOADERS:
            return kind, Path(rest.strip()).expanduser()
        if not Path(spec).expanduser().exists():
            raise ValueError(f"unknown dataset kind '{kind}' in spec '{spec}'; allowed kinds: "
                             f"{_allowed()}")
    path = Path(spec).expanduser()
    if spec in LOADERS and not path.exists():
        return spec, default_real_root() / spec
    return detect_kind(path), path


def load_real(spec: str, **kw: Any) -> list[Sequence]:
    """Load a real recording: ``spec`` is ``KIND=DIR``, ``DIR`` (kind detected from the files)
    or a bare ``KIND`` (its folder under :func:`default_real_root`). ``kw`` goes to the loader
    (``rate_hz``, ``time_offset``, ``duration``, ...)."""
    kind, path = _parse(spec)
    if not path.is_dir():
        raise ValueError(f"{kind}: '{path}' is not a directory; expected "
                         f"{_SIGNS[kind][0]} (allowed kinds: {_allowed()})")
    return LOADERS[kind](path, **kw)
