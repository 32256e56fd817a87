"""Range-consistent bearing association: which detection is which robot, from this frame's
measurements alone (no prior).

A detection ``d`` of observer ``i`` that shows robot ``j`` puts ``j`` at ``p_j = r_ij u_d`` in
``i``'s body frame (``u_d`` the detection's horizontal direction, ``r_ij`` the measured UWB
range less the calibrated bias). Two such placements must agree with the measured range
between the two robots they place: ``e_jm = |p_j - p_m| - r_jm``. An assignment of ``i``'s
detections to robots (or clutter) scores

.. math::  S = \\sum_{\\text{matched pairs } (j, m),\\ r_{jm} \\text{ measured}}
               \\max(G - e_{jm}^2 / 2\\sigma^2, -G),
    \\qquad G = \\log(L / (\\sigma\\sqrt{2\\pi}))

(log-likelihood ratio of a Gaussian pair error against a uniform one over ``L`` m, bounded
below so one NLOS range cannot veto a hypothesis), and the best assignment is found by
enumeration. A detection keeps its robot only when every assignment that gives it another
label (another robot or clutter) scores at least ``margin`` less: a lone detection, or one
whose pairs are ambiguous, stays unmatched (-1). Two detections alone always abstain: the
swap of their robots gives the same pair distance (``|r_j u - r_m w|`` is symmetric in
``r_j, r_m``); from three on, the other pairs break the tie. With ``planar`` (ground robots,
cameras at one height) detections more than ``max_elevation_deg`` off the horizon are
clutter.

The cost does not depend on a pose estimate, so it is right or abstains however wrong the
tracker's state is: what a tracker needs in the frames after an initialization, when a wrong
rotation of its first layout turns a prior-based association against it. Single-tag robots
only (:func:`range_matrix`). The labellings are enumerated exactly, after dropping every
label no consistent pair supports (which changes no maximum); an observer that would still
need more than ``max_hypotheses`` of them is left unmatched.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from amber_env.checked import Checked, flag, num
from amber_env.measurements import MeasurementFrame
from amber_loc.trackers.init import pair_ranges

from . import ranges_kernels

__all__ = ["RangeAssociation", "range_matrix", "associate_by_ranges", "merge_associations",
           "best_per_label_numpy"]


@dataclass(frozen=True)
class RangeAssociation(Checked):
    """Settings of :func:`associate_by_ranges` (validated; ValueError names the field):
    pair-error ``sigma`` (m), the ``spread`` (m) of a wrong pair's error, the score
    ``margin`` a label needs over every other, ``planar`` / ``max_elevation_deg`` (the horizon
    test), and the most labellings one observer scores (``max_hypotheses``)."""

    sigma: float = num(0.3, 0.0, 10.0, lo_open=True)
    spread: float = num(10.0, 0.0, lo_open=True, finite=True)
    margin: float = num(2.0, 0.0, finite=True)
    planar: bool = flag(True)
    max_elevation_deg: float = num(2.0, 0.0, 90.0)
    max_hypotheses: int = num(2000, 1, 10_000_000, integer=True)

    @property
    def gain(self) -> float:
        return float(np.log(self.spread / (self.sigma * np.sqrt(2 * np.pi))))


def range_matrix(frame: MeasurementFrame, bias: float = 0.0) -> np.ndarray:
    """(N, N) measured robot-robot ranges less ``bias`` (:func:`~amber_loc.trackers.init.
    pair_ranges`: the mean of both directions), NaN where none came, on the diagonal, or
    everywhere when the robots carry more than one tag."""
    n = frame.layout.num_robots
    if frame.layout.tags_per_robot != 1:
        return np.full((n, n), np.nan)
    out = pair_ranges(frame) - bias
    np.fill_diagonal(out, np.nan)
    return out


def associate_by_ranges(frame: MeasurementFrame, bias: float = 0.0,
                        opt: RangeAssociation | None = None) -> np.ndarray:
    """(N, K) robot per detection as :func:`~amber_loc.trackers.pgo.associate_nearest` (-1
    unmatched or clutter, -2 padding), from ranges and bearings only (module docstring)."""
    opt = opt or RangeAssociation()
    b = frame.bearings
    out = np.where(b.valid, -1, -2).astype(np.int64)
    rng = range_matrix(frame, bias)
    if not np.isfinite(rng).any():
        return out
    for i in np.nonzero(b.valid.any(1))[0]:
        dets = np.nonzero(b.valid[i])[0]
        vec = b.vectors[i, dets]
        if opt.planar:
            keep = np.abs(np.degrees(np.arcsin(np.clip(vec[:, 2], -1, 1)))) \
                <= opt.max_elevation_deg
            dets, vec = dets[keep], vec[keep]
        robots = np.nonzero(np.isfinite(rng[i]) & (np.arange(rng.shape[0]) != i))[0]
        if dets.size < 2 or robots.size < 2:
            continue
        labels = _observer_labels(vec, robots, rng, int(i), opt)
        out[i, dets[labels >= 0]] = labels[labels >= 0]
    return out


def _observer_labels(vec: np.ndarray, robots: np.ndarray, rng: np.ndarray, i: int,
                     opt: RangeAssociation) -> np.ndarray:
    """(D,) robot of each of observer ``i``'s detections ``vec`` (D, 3), -1 where abstaining."""
    d, r = vec.shape[0], robots.size
    flat = vec[:, :2] / np.maximum(np.linalg.norm(vec[:, :2], axis=1, keepdims=True), 1e-9)
    place = rng[i, robots][None, :, None] * flat[:, None, :]  # (D, R, 2): d shows robot k
    sub = rng[np.ix_(robots, robots)]
    # pair[d, k, e, m]: score of "d shows robots[k] and e shows robots[m]"
    gap = np.linalg.norm(place[:, :, None, None, :] - place[None, None, :, :, :], axis=-1)
    err = gap - sub[None, :, None, :]
    g = opt.gain
    pair = np.where(np.isfinite(err), np.maximum(g - err ** 2 / (2 * opt.sigma ** 2), -g), 0.0)
    best = _best_per_label(pair, opt.max_hypotheses)
    if best is None:
        return np.full(d, -1)
    choice = best.argmax(1)
    top = best[np.arange(d), choice]
    rest = best.copy()
    rest[np.arange(d), choice] = -np.inf
    sure = (choice < r) & (top - rest.max(1) >= opt.margin)
    return np.where(sure, robots[np.minimum(choice, r - 1)], -1)


def _best_per_label(pair: np.ndarray, budget: int) -> np.ndarray | None:
    """(D, R+1) best total score of the partial injective labellings of D detections with R
    robots (label R = clutter) that give detection d each label, from the pair scores
    ``pair`` (D, R, D, R); None when more than ``budget`` labellings would be scored.

    A label (d, k) no positive pair supports is left out: turning d to clutter in any
    labelling that uses it loses nothing, so no maximum and no margin changes. The product of
    the detections' label counts, an upper bound on the count, rules out at once an observer
    far over the budget; the rest are enumerated by :func:`best_per_label_numpy`, or by its
    compiled loops (:mod:`.ranges_kernels`) where numba is installed."""
    d, r = pair.shape[:2]
    allowed = (pair.reshape(d, r, -1).max(-1) > 0.0) if d > 1 else np.zeros((d, r), bool)
    if np.prod(1.0 + allowed.sum(1)) > 20.0 * budget:  # bound on the count: far too many
        return None
    padded = np.zeros((d, r + 1, d, r + 1))
    padded[:, :r, :, :r] = pair
    if ranges_kernels.COMPILED:
        return ranges_kernels.best_per_label(padded, allowed, budget)
    return best_per_label_numpy(padded, allowed, budget)  # pragma: no cover - without numba


def best_per_label_numpy(padded: np.ndarray, allowed: np.ndarray, budget: int
                         ) -> np.ndarray | None:
    """:func:`_best_per_label`'s enumeration in NumPy: from ``padded`` (D, R+1, D, R+1) pair
    scores (clutter label R scoring 0) and the ``allowed`` (D, R) labels, the labellings grown
    detection by detection as arrays (rows = labellings), scored incrementally; None as soon
    as more than ``budget`` of them exist."""
    d, r = padded.shape[0], padded.shape[1] - 1
    labs = np.zeros((1, 0), np.int64)
    score = np.zeros(1)
    for e in range(d):
        grown_l, grown_s = [np.column_stack([labs, np.full(len(labs), r)])], [score]
        for k in np.nonzero(allowed[e])[0]:
            free = ~(labs == k).any(1)
            if not free.any():
                continue
            sub = labs[free]
            add = padded[np.arange(e), sub, e, k].sum(1) if e else np.zeros(len(sub))
            grown_l.append(np.column_stack([sub, np.full(len(sub), k)]))
            grown_s.append(score[free] + add)
        labs, score = np.concatenate(grown_l), np.concatenate(grown_s)
        if len(labs) > budget:
            return None
    best = np.full((d, r + 1), -np.inf)
    for e in range(d):
        np.maximum.at(best[e], labs[:, e], score)
    return best


def merge_associations(prior: np.ndarray, ranged: np.ndarray) -> np.ndarray:
    """(N, K) ``prior``-based labels overridden by the range-consistent ``ranged`` ones where
    those decided; a prior-based label of a robot that ``ranged`` gives another detection of
    the same observer becomes -1 (each robot once per observer)."""
    out = np.where(ranged >= 0, ranged, prior)
    n = out.shape[0]
    taken = np.zeros((n, int(max(prior.max(initial=0), ranged.max(initial=0))) + 1), bool)
    obs, det = np.nonzero(ranged >= 0)
    taken[obs, ranged[obs, det]] = True
    clash = (ranged < 0) & (prior >= 0) & taken[np.arange(n)[:, None], np.maximum(prior, 0)]
    return np.where(clash, -1, out)
