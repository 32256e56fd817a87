"""Batched tracker updates (amber_loc.trackers.batch): equal to the members advanced alone."""

import numpy as np
import pytest
import torch

from amber_loc.model import AnyAmberModel
from amber_loc.trackers import AnyAmberOptions, AnyAmberTracker, PGOOptions, PGOTracker, update_many

from helpers_sim import record

STARTS = PGOOptions(start_hypotheses=3, start_frames=6)


@pytest.fixture(scope="module")
def lab():
    """Single-tag, anchor-free: every view runs start hypotheses in its first frames."""
    return record("cluttered_lab", steps=16, seed=2, num_robots=3)


def _alone(tracker, frame):
    """The old per-frame order: the owner, then each sibling, advanced on its own."""
    siblings = tracker._starts.begin_frame(frame)
    own = type(tracker)._advance([(tracker, frame, None)])[0]
    rest = [type(s)._advance([(s, frame, None)])[0] for s in siblings]
    return tracker._starts.finish(frame, own, rest)


def _anyamber(opt=None):
    torch.manual_seed(0)
    return AnyAmberModel(), AnyAmberOptions(pgo=STARTS) if opt is None else opt


@pytest.mark.parametrize("kind", ["pgo", "anyamber"])
def test_update_batches_start_hypotheses_and_equals_them_alone(lab, kind, torch_one_thread):
    if kind == "pgo":
        make = lambda: PGOTracker(STARTS)  # noqa: E731
    else:
        model, opt = _anyamber()
        make = lambda: AnyAmberTracker(model, opt)  # noqa: E731
    batched, alone = make(), make()
    for t in range(10):
        got, want = batched.update(lab.frame(t)), _alone(alone, lab.frame(t))
        np.testing.assert_allclose(got.poses, want.poses, atol=1e-9)
        np.testing.assert_allclose(got.cov, want.cov, atol=1e-9, rtol=1e-7)
        assert got.info["batched"] == (3 if t < 6 else 1)
        assert ("start_hypotheses" in got.info) == (t < 6)


@pytest.mark.parametrize("kind", ["pgo", "anyamber"])
def test_update_many_over_environments_equals_one_by_one(lab, kind, torch_one_thread):
    """Two environments, frames of different ages, start hypotheses running in both."""
    if kind == "pgo":
        single = [PGOTracker(STARTS) for _ in range(2)]
        batched = [PGOTracker(STARTS) for _ in range(2)]
    else:
        model, opt = _anyamber()
        single = [AnyAmberTracker(model, opt) for _ in range(2)]
        batched = [AnyAmberTracker(model, opt) for _ in range(2)]
    for t in range(9):
        frames = [lab.frame(t), lab.frame(t + 4)]
        want = [s.update(f) for s, f in zip(single, frames)]
        got = update_many(batched, frames)
        assert got[0].info["batched"] == (6 if t < 6 else 2)  # 2 x (owner + 2 siblings)
        for w, g in zip(want, got):
            np.testing.assert_allclose(g.poses, w.poses, atol=1e-6)
            assert ("start_hypotheses" in g.info) == ("start_hypotheses" in w.info)


def test_update_many_refuses_what_it_cannot_batch(lab):
    f = lab.frame(0)
    with pytest.raises(ValueError, match="2 trackers, 1 frames"):
        update_many([PGOTracker(), PGOTracker()], [f])
    model, opt = _anyamber()
    with pytest.raises(ValueError, match="one class"):
        update_many([PGOTracker(), AnyAmberTracker(model, opt)], [f, f])
    with pytest.raises(ValueError, match="equal options"):
        update_many([PGOTracker(), PGOTracker(STARTS)], [f, f])
    torch.manual_seed(1)
    with pytest.raises(ValueError, match="one AnyAmberModel"):
        update_many([AnyAmberTracker(model, opt), AnyAmberTracker(AnyAmberModel(), opt)], [f, f])
    assert update_many([], []) == []


def test_anyamber_timings_cover_the_batch(lab, torch_one_thread):
    model, opt = _anyamber()
    tr = AnyAmberTracker(model, opt)
    est = tr.update(lab.frame(0))
    assert set(est.info["ms"]) == {"gru", "problem", "cpgo", "egat", "rpgo"}
    assert all(v >= 0 for v in est.info["ms"].values())
    assert tr.timings == est.info["ms"]
