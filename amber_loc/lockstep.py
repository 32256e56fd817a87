"""Several localization-wrapped envs stepped in lockstep, their trackers in one batch.

:func:`step_many` steps every :class:`~amber_loc.wrappers.LocalizationWrapper` of a list, then
advances the trackers that can share a batch (PGO or AnyAmber trackers of one class with equal
options and, for AnyAmber, one model: :meth:`~amber_loc.wrappers.LocalizationWrapper.replicate`
builds such copies) through :func:`~amber_loc.trackers.batch.update_many`, one batched solve
per stage over all their views; any other tracker updates alone. Each wrapper then rebuilds
its observations from its own estimate.

Per wrapper the results are those of ``wrapper.step(actions)`` up to the float rounding of
the batched solves and network calls (``tests/test_lockstep.py``). Rounding can flip a
discrete choice of a tracker (an association, a gate) later in an episode, after which the
episodes part: a lockstep run is repeatable for the same batch, but it need not reproduce
the unbatched run episode for episode. Replicas share their tracker's networks, so with online
fine-tuning (``finetune_every``) every copy's steps train the one network the others use.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from .trackers.batch import update_many
from .trackers.pgo import PGOTracker
from .wrappers import LocalizationWrapper

__all__ = ["step_many", "batch_key"]


def batch_key(tracker: Any) -> tuple | None:
    """What trackers must share to advance in one :func:`update_many` batch (None: the
    tracker updates alone)."""
    if not isinstance(tracker, PGOTracker):
        return None
    model = getattr(tracker, "model", None)
    return (type(tracker), tracker.opt, getattr(tracker, "aopt", None),
            None if model is None else id(model))


def step_many(wrappers: Sequence[LocalizationWrapper],
              actions: Sequence[dict[str, Any]]) -> list[tuple]:
    """``[w.step(a) for w, a in zip(wrappers, actions)]`` with the trackers batched (module
    docstring). Every wrapper must have live agents (``w.agents``), as for ``step``."""
    if len(wrappers) != len(actions):
        raise ValueError(f"{len(wrappers)} wrappers but {len(actions)} action dicts: give one "
                         "action dict per wrapper")
    if len({id(w) for w in wrappers}) != len(wrappers):
        raise ValueError("step_many got the same wrapper twice; each steps once per call")
    stepped = [w._env_step(a) for w, a in zip(wrappers, actions)]
    sensed = [w._sense() for w in wrappers]
    frames = [f for f, _ in sensed]
    given = [w._given(t) for w, (_, t) in zip(wrappers, sensed)]
    groups: dict[Any, list[int]] = {}
    for k, w in enumerate(wrappers):
        key = batch_key(w.tracker)
        groups.setdefault(("alone", k) if key is None else key, []).append(k)
    ests: list[Any] = [None] * len(wrappers)
    for key, ks in groups.items():
        trackers = [wrappers[k].tracker for k in ks]
        batch = [trackers[0].update(frames[ks[0]], given[ks[0]])] if key[0] == "alone" \
            else update_many(trackers, [frames[k] for k in ks], [given[k] for k in ks])
        for k, est in zip(ks, batch):
            ests[k] = est
    return [w._finish_step(s, e, t) for w, s, e, (_, t) in zip(wrappers, stepped, ests, sensed)]
