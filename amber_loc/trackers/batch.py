"""Batched tracker updates: many trackers' views in one solve per stage.

:func:`update_many` advances several PGO or AnyAmber trackers (one per environment, say) by one
frame each, together with the start hypotheses each of them is running
(:mod:`~amber_loc.trackers.multistart`), as ONE batch of views per stage: one LM solve for the
PGO tracker; for AnyAmber one CPGO solve per distinct iteration count, one EGAT call and one
RPGO solve. ``tracker.update(frame)`` is ``update_many([tracker], [frame])[0]``, so a tracker's
own start hypotheses (up to six trackers in an episode's first frames) are batched with it.

Pipeline per call:

1. per tracker, its start hypotheses begin (or not) and name the siblings that advance beside
   it; the *members* are each tracker followed by its siblings;
2. every member's prediction, ranges and problems, from its own state, one member at a time;
3. the batched solves (and EGAT) over all members' problems; a member whose PGO options keep
   joint covariances (``joint_prior`` not ``"none"``) solves its own views alone;
4. per tracker, the reported hypotheses (:meth:`~.multistart.StartHypotheses.finish`) and the
   estimate.

The result equals advancing each member on its own up to the float rounding of the batched
solves (``tests/test_batch.py``). ``Estimate.info["ms"]`` holds the milliseconds of each
stage over the whole batch and ``info["batched"]`` the number of members in it.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from amber_env.measurements import GroundTruth, MeasurementFrame

from .base import Estimate

if TYPE_CHECKING:
    from .anyamber import AnyAmberTracker
    from .pgo import PGOTracker

__all__ = ["update_many"]

Member = tuple[Any, MeasurementFrame, "GroundTruth | None"]


def update_many(trackers: Sequence[PGOTracker], frames: Sequence[MeasurementFrame],
                truths: Sequence[GroundTruth | None] | None = None) -> list[Estimate]:
    """Advance ``trackers[k]`` by ``frames[k]`` (``truths[k]`` where the association option
    takes the truth) for every k in one batch (module docstring). Equal to
    ``[t.update(f, g) for t, f, g in zip(trackers, frames, truths)]``.

    The trackers must be of one class with equal options (AnyAmber: also one model)."""
    truths = [None] * len(frames) if truths is None else list(truths)
    if not len(trackers) == len(frames) == len(truths):
        raise ValueError(f"{len(trackers)} trackers, {len(frames)} frames and {len(truths)} "
                         "truths: give one frame (and truth) per tracker")
    if not trackers:
        return []
    _check_compatible(trackers)
    frames = [t._measured(f) for t, f in zip(trackers, frames)]
    members: list[Member] = []
    spans = []
    for t, f, g in zip(trackers, frames, truths):
        siblings = t._starts.begin_frame(f)
        spans.append((len(members), len(siblings)))
        members += [(m, f, g) for m in (t, *siblings)]
    ests = type(trackers[0])._advance(members)
    return [t._starts.finish(f, ests[a], ests[a + 1:a + 1 + n])
            for t, f, (a, n) in zip(trackers, frames, spans)]


def _check_compatible(trackers: Sequence[Any]) -> None:
    first = trackers[0]
    for t in trackers[1:]:
        if type(t) is not type(first):
            raise ValueError(f"update_many batches trackers of one class; got "
                             f"{type(first).__name__} and {type(t).__name__}")
        if t.opt != first.opt or getattr(t, "aopt", None) != getattr(first, "aopt", None):
            raise ValueError("update_many needs trackers with equal options; build them from "
                             "one options object")
        if getattr(t, "model", None) is not getattr(first, "model", None):
            raise ValueError("update_many needs AnyAmber trackers sharing one AnyAmberModel")


def solve_members(trackers: Sequence[PGOTracker], problems: Sequence[list],
                  iterations: Sequence[int | None], bias: float | None,
                  joint_prior: bool = True) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per tracker, :meth:`~.pgo.PGOTracker._solve` of its views' ``problems`` with its
    ``iterations``: one batched solve per distinct iteration count over the trackers without
    joint covariances; the others alone. Results (poses, cov, valid) in the trackers' order."""
    from .pgo import solve_problems
    res: list[Any] = [None] * len(trackers)
    groups: dict[int | None, list[int]] = {}
    for k, (t, it) in enumerate(zip(trackers, iterations)):
        if t.opt.joint_prior != "none":
            res[k] = t._solve(problems[k], it, bias, joint_prior=joint_prior)
        else:
            groups.setdefault(it, []).append(k)
    for it, ks in groups.items():
        flat = [q for k in ks for q in problems[k]]
        solved = solve_problems(flat, trackers[ks[0]].opt, it, bias)
        cuts = np.cumsum([len(problems[k]) for k in ks])[:-1]
        parts = [np.split(a, cuts) for a in solved]
        for j, k in enumerate(ks):
            res[k] = trackers[k]._absorb(problems[k], *(p[j] for p in parts))
    return res


class _SharedLabels:
    """The range-consistent labels of each frame of a batch, computed by its first member
    (:meth:`~.pgo.PGOTracker._ranged_labels` depends on the frame and the options alone, and
    the members of a batch have equal options; called after the member's ``_begin``)."""

    def __init__(self) -> None:
        self._of: dict[int, Any] = {}

    def of(self, tracker: Any, frame: MeasurementFrame) -> Any:
        key = id(frame)  # the frames outlive the batch
        if key not in self._of:
            self._of[key] = tracker._ranged_labels(frame)
        return self._of[key]


def advance_pgo(members: Sequence[Member]) -> list[Estimate]:
    """Step 2-3 for PGO trackers: each member's problems, then one batched solve."""
    t0 = time.perf_counter()
    refs, problems = [], []
    labels = _SharedLabels()
    for m, f, g in members:
        refs.append(m._begin(f))
        values = None if m.opt.gate_sigma is None else m._gated(f)
        problems.append(m._problems(f, g, values, m.opt.range_sigma, labels.of(m, f)))
    t1 = time.perf_counter()
    trackers = [m for m, _, _ in members]
    res = solve_members(trackers, problems, [None] * len(members), None)
    ms = {"problem": (t1 - t0) * 1e3, "solve": (time.perf_counter() - t1) * 1e3}
    return [Estimate(f.time, r.copy(), *out, {"association": m.opt.association,
                                             "ms": dict(ms), "batched": len(members)})
            for (m, f, _), r, out in zip(members, refs, res)]


class _Clock:
    """Milliseconds per stage of a batch."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {}
        self.t = time.perf_counter()

    def lap(self, name: str) -> None:
        t = time.perf_counter()
        self.ms[name] = self.ms.get(name, 0.0) + (t - self.t) * 1e3
        self.t = t


def advance_anyamber(members: Sequence[Member]) -> list[Estimate]:
    """Steps 2-3 for AnyAmber trackers: each member's prior, GRU ranges and problems; one
    CPGO solve per iteration count, one EGAT call, one RPGO solve over all members (torch on
    one thread)."""
    from .pgo import single_thread
    with single_thread():
        return _advance_anyamber(members)


def _advance_anyamber(members: Sequence[Member]) -> list[Estimate]:
    trackers: list[AnyAmberTracker] = [m for m, _, _ in members]
    first, a = trackers[0], trackers[0].aopt
    clock = _Clock()
    refs, problems, bias = [], [], None
    labels = _SharedLabels()
    for t, f, g in members:
        t.model.check_layout(f.layout)
        refs.append(t._begin(f))
        values, sigma, bias = t._ranges(f)
        clock.lap("gru" if a.gru else "ranges")
        problems.append(t._problems(f, g, values, sigma, labels.of(t, f)))
        clock.lap("problem")
    res: list[Any] = [None] * len(members)
    propagated = [q for p in problems for q in p]
    if a.cpgo:
        its = [t._cpgo_iterations(f) for t, f, _ in members]
        res = solve_members(trackers, problems, its, bias)
        problems = [t._from_state(p) for t, p in zip(trackers, problems)]
        clock.lap("cpgo")
    for t, p in zip(trackers, problems):
        if t.record:
            t.recorded = p
    if a.egat:
        cuts = np.cumsum([0, *(len(p) for p in problems)])
        flat = first._egat([q for p in problems for q in p], propagated)
        problems = [flat[cuts[k]:cuts[k + 1]] for k in range(len(trackers))]
        clock.lap("egat")
    if a.rpgo:  # EGAT's per-robot poses and covariances are RPGO's prior
        res = solve_members(trackers, problems, [a.rpgo_iterations] * len(trackers), bias,
                            joint_prior=False)
        clock.lap("rpgo")
    elif a.egat:
        res = [t._write(p) for t, p in zip(trackers, problems)]
    for t in trackers:
        t.timings = dict(clock.ms)
    info = {"association": first.opt.association, "stages": a.stages, "ms": dict(clock.ms),
            "batched": len(members)}
    return [Estimate(f.time, r.copy(), out[0], out[1], out[2], dict(info, ms=dict(clock.ms)))
            for (_, f, _), r, out in zip(members, refs, res)]
