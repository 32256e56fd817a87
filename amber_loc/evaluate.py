"""Scoring trackers on sequences: position RMSE as in the paper, tables and plots.

RMSE = sqrt(mean of squared position errors) over frames, views and estimated robots:

* multi-robot scenes without anchors: in every reference robot's frame (each view of a
  decentralized tracker; the reference robot itself is excluded), over the observable degrees of
  freedom of :mod:`amber_loc.problem` (z only where observable; when a rotation about the
  reference is unobservable the estimate is first rotated onto the truth about the reference,
  and, when the frame has no bearing at all, also reflected if that fits better: ranges alone
  cannot tell a configuration from its mirror image);
* scenes with anchors: in the map frame.

Robots a tracker marks invalid still count, with whatever pose it returned (a tracker cannot
improve its score by declining to answer); ``valid_fraction`` reports how often it answered.
"""

from __future__ import annotations

from collections.abc import Callable
from collections.abc import Sequence as Seq
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from amber_env.atomic import atomic_write

from .data.sequence import Sequence
from .problem import REF_MAP, build_problem, to_reference
from .trackers.base import Estimate, Tracker

__all__ = ["file_stem", "run_tracker", "FrameErrors", "frame_errors", "score", "markdown_table",
           "plot_trajectories", "plot_errors"]


def file_stem(case_name: str) -> str:
    """A case name (``real:kind#k``) as a file-name stem."""
    return case_name.replace(":", "_").replace("#", "_")


def run_tracker(tracker: Tracker, seq: Sequence, start: int = 0) -> list[Estimate]:
    """Reset and feed every frame from ``start`` (truth passed for upper-bound trackers)."""
    tracker.reset()
    return [tracker.update(seq.frame(t), truth=seq.truth(t)) for t in range(start, len(seq))]


@dataclass(frozen=True)
class FrameErrors:
    """Per frame: summed squared error (m^2), number of robot estimates, number valid."""

    sq: np.ndarray
    count: np.ndarray
    valid: np.ndarray

    @property
    def rmse(self) -> float:
        return float(np.sqrt(self.sq.sum() / max(self.count.sum(), 1)))

    @property
    def per_frame_rmse(self) -> np.ndarray:
        return np.sqrt(self.sq / np.maximum(self.count, 1))

    @property
    def valid_fraction(self) -> float:
        return float(self.valid.sum() / max(self.count.sum(), 1))


def _view_error(est: Estimate, v: int, world: np.ndarray, observable: np.ndarray,
                gauge: bool, mirror: bool = False) -> tuple[float, int, int]:
    ref = int(est.refs[v])
    truth = to_reference(world, None if ref == REF_MAP else world[ref])
    robots = np.array([j for j in range(world.shape[0]) if j != ref])
    pos, tru = est.poses[v, robots, :3], truth[robots, :3]
    candidates = [pos]
    if gauge and robots.size:
        candidates = [_align_rotation(pos, tru)]
        if mirror:  # ranges alone: the reflection is free too
            flipped = pos * np.array([1.0, -1.0, 1.0])
            candidates.append(_align_rotation(flipped, tru))
    sqs = []
    for cand in candidates:
        err = cand - tru
        sqs.append(((err[:, :2] ** 2).sum(1) + np.where(observable[:, 2], err[:, 2] ** 2,
                                                         0.0)).sum())
    return float(min(sqs)), int(robots.size), int(est.valid[v, robots].sum())


def _align_rotation(pos: np.ndarray, tru: np.ndarray) -> np.ndarray:
    """Rotate planar positions about the origin (the reference) onto the truth (least squares)."""
    a, b = pos[:, :2], tru[:, :2]
    ang = np.arctan2((a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum(), (a * b).sum())
    c, s = np.cos(ang), np.sin(ang)
    out = pos.copy()
    out[:, 0], out[:, 1] = c * a[:, 0] - s * a[:, 1], s * a[:, 0] + c * a[:, 1]
    return out


def frame_errors(estimates: Seq[Estimate], seq: Sequence, start: int = 0) -> FrameErrors:
    """Squared position errors of each estimate against the sequence's truth."""
    sq, count, valid = [], [], []
    for k, est in enumerate(estimates):
        t = start + k
        frame, truth = seq.frame(t), seq.truth(t)
        world = np.column_stack([truth.position, truth.yaw])
        s, c, v_ok = 0.0, 0, 0
        for v in range(est.num_views):
            ref = int(est.refs[v])
            prob = build_problem(frame, ref=ref, association=truth.bearing_robot)
            full_obs = np.ones((world.shape[0], 4), bool)
            full_obs[prob.base_robots] = prob.observable
            others = np.array([j for j in range(world.shape[0]) if j != ref])
            ds, dc, dv = _view_error(est, v, world, full_obs[others], prob.rotation_gauge,
                                     mirror=prob.bearing_vec.shape[0] == 0)
            s, c, v_ok = s + ds, c + dc, v_ok + dv
        sq.append(s)
        count.append(c)
        valid.append(v_ok)
    return FrameErrors(np.array(sq, float), np.array(count), np.array(valid))


def score(method: str, make_tracker: Callable[[], Tracker], seq: Sequence,
          crlb: float | None = None, scene: str | None = None) -> dict[str, Any]:
    """One result row: scene, method, rmse_m, crlb_m, frames, valid_fraction."""
    errs = frame_errors(run_tracker(make_tracker(), seq), seq)
    return {"scene": scene or seq.name, "method": method, "rmse_m": errs.rmse,
            "crlb_m": crlb, "frames": len(seq), "valid_fraction": errs.valid_fraction,
            "_errors": errs}


def markdown_table(results: Seq[dict[str, Any]], with_crlb: bool = True) -> str:
    """Scenes as rows, methods as columns (RMSE in m), plus the CRLB column when known."""
    scenes = list(dict.fromkeys(r["scene"] for r in results))
    methods = list(dict.fromkeys(r["method"] for r in results))
    cell = {(r["scene"], r["method"]): r for r in results}
    head = ["scene", *methods] + (["CRLB"] if with_crlb else [])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for sc in scenes:
        row = [sc] + [f"{cell[(sc, m)]['rmse_m']:.3f}" if (sc, m) in cell else "-"
                      for m in methods]
        if with_crlb:
            crlbs = [cell[(sc, m)].get("crlb_m") for m in methods if (sc, m) in cell]
            known = [c for c in crlbs if c is not None]
            row.append(f"{known[0]:.3f}" if known else "-")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def _plt():
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    return plt


def plot_trajectories(seq: Sequence, estimates: dict[str, list[Estimate]], path: Path,
                      robot: int | None = None) -> Path:
    """Top-down ground truth vs each method for one robot (default: the first non-reference)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 6))
    first = next(iter(estimates.values()))[0]
    v = 0
    ref = int(first.refs[v])
    j = robot if robot is not None else (1 if ref == 0 else 0)
    world = np.stack([np.column_stack([seq.truth(t).position, seq.truth(t).yaw])
                      for t in range(len(seq))])
    tru = np.stack([to_reference(w, None if ref == REF_MAP else w[ref])[j] for w in world])
    ax.plot(tru[:, 0], tru[:, 1], "k-", lw=2, label="ground truth")
    for name, ests in estimates.items():
        est = np.stack([e.poses[min(v, e.num_views - 1), j] for e in ests])
        ax.plot(est[:, 0], est[:, 1], "-", lw=1, label=name)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    frame = "map frame" if ref == REF_MAP else f"frame of robot {ref}"
    ax.set_title(f"{seq.name}: robot {j} ({frame})")
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_errors(errors: dict[str, FrameErrors], times: np.ndarray, path: Path,
                title: str = "") -> Path:
    """Per-frame RMSE over time for each method."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for name, e in errors.items():
        ax.plot(times[: e.sq.size], e.per_frame_rmse, lw=1, label=name)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position RMSE (m)")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt
    fig.tight_layout()
    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    finally:
        plt.close(fig)
