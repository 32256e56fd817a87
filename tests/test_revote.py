"""Heading re-votes must repeat before a confident heading turns (PendingRevotes)."""

from dataclasses import replace

import numpy as np
import pytest

from amber_loc.problem import to_reference
from amber_loc.trackers import PGOOptions, PGOTracker
from amber_loc.trackers.revote import PendingRevotes

from helpers_sim import record


@pytest.fixture(scope="module")
def lab_seq():
    return record("cluttered_lab", steps=30, camera={"clutter_rate": 0.0, "miss_prob": 0.0,
                                                     "fov_h_deg": 360.0})


def test_a_proposal_counts_once_it_repeats_within_the_window():
    p = PendingRevotes(2, 3, frames=2, agree=np.radians(10.0), window=3)
    assert not p.propose(0, 1, 1.0)
    p.tick()
    assert p.propose(0, 1, 1.0 + np.radians(5.0))  # agrees: applied, pending cleared
    p.tick()
    assert not p.propose(0, 1, 1.0)  # starts again after being applied
    p.tick()
    assert not p.propose(0, 1, -1.0)  # disagrees: replaces the pending one
    p.tick()
    assert p.propose(0, 1, -1.0)
    assert not p.propose(1, 1, 2.0)  # another view keeps its own
    for _ in range(4):
        p.tick()
    assert not p.propose(1, 1, 2.0)  # stale after the window: counts as the first again
    p.tick()
    assert not p.propose(1, 1, 2.0 + np.pi)  # wraps: pi away is a different turn
    p.clear(1)
    p.tick()
    assert not p.propose(1, 1, 2.0 + np.pi)
    assert PendingRevotes(1, 1, frames=1).propose(0, 0, 0.3)  # frames=1: at once


def _lined_up(seq, t, j, turn_deg):
    """Frame ``t`` with robot ``j``'s detections replaced by two false ones that lie exactly
    where two other robots would appear were ``j``'s heading turned by ``turn_deg``."""
    frame, truth = seq.frame(t), seq.truth(t)
    d = truth.position[:, :2] - truth.position[j, :2]
    others = [k for k in range(d.shape[0]) if k != j][:2]
    az = np.arctan2(d[others, 1], d[others, 0]) - truth.yaw[j] - np.radians(turn_deg)
    b = frame.bearings
    vec, valid = b.vectors.copy(), b.valid.copy()
    valid[j] = False
    vec[j] = 0.0
    vec[j, :2] = np.column_stack([np.cos(az), np.sin(az), np.zeros(2)])
    valid[j, :2] = True
    return replace(frame, bearings=replace(b, vectors=vec, valid=valid))


def _heading_error_deg(t, seq, step, v, j):
    world = np.column_stack([seq.truth(step).position, seq.truth(step).yaw])
    rel = to_reference(world, world[t.refs[v]])
    return float(np.degrees(abs(np.angle(np.exp(1j * (t.poses[v][j, 3] - rel[j, 3]))))))


@pytest.mark.parametrize("frames", [1, 2])
def test_one_frame_of_lined_up_clutter_does_not_turn_a_confident_heading(lab_seq, frames):
    """Two false detections lined up with two robots under a 100 degree turn: with
    ``revote_frames=1`` one frame turns the robot's heading in every view; with 2 it takes a
    second such frame (clutter is drawn afresh every frame, so it rarely comes)."""
    t = PGOTracker(PGOOptions(revote_frames=frames))
    for k in range(13):
        t.update(lab_seq.frame(k))
    t.opt = replace(t.opt, view_consensus=False, cost_consensus=False)  # the re-vote alone
    j = 3
    views = [v for v in range(5) if t.refs[v] != j]
    assert max(_heading_error_deg(t, lab_seq, 12, v, j) for v in views) < 5.0
    t.update(_lined_up(lab_seq, 13, j, 100.0))
    after_one = [_heading_error_deg(t, lab_seq, 13, v, j) for v in views]
    t.update(_lined_up(lab_seq, 14, j, 100.0))
    after_two = [_heading_error_deg(t, lab_seq, 14, v, j) for v in views]
    if frames == 1:
        assert min(after_one) > 80.0, after_one
    else:
        assert max(after_one) < 5.0, after_one
        assert min(after_two) > 80.0, after_two


def test_revote_options_are_validated():
    with pytest.raises(ValueError, match=r"PGOOptions.revote_frames=0 is out of range"):
        PGOOptions(revote_frames=0)
    with pytest.raises(ValueError, match=r"PGOOptions.revote_frames=1.5"):
        PGOOptions(revote_frames=1.5)  # type: ignore[arg-type]


@pytest.mark.parametrize("on", [True, False])
def test_the_reference_re_vote_turns_a_view_rotated_about_its_reference_back(lab_seq, on):
    """View 0 turned by 40 degrees about its reference (beyond the association gate, so no
    bearing factor sees it again, and no range ever does): with ``revote_reference`` the
    reference's own detections turn it back within two frames."""
    from amber_loc.trackers.init import rotate_view
    t = PGOTracker(PGOOptions(revote_reference=on))
    for k in range(13):
        t.update(lab_seq.frame(k))
    t.opt = replace(t.opt, view_consensus=False, cost_consensus=False)
    v, ref = 0, int(t.refs[0])
    t.poses[v], t.cov[v] = rotate_view(t.poses[v], t.cov[v], ref, np.radians(40.0))
    for k in (13, 14, 15):
        t.update(lab_seq.frame(k))
    world = np.column_stack([lab_seq.truth(15).position, lab_seq.truth(15).yaw])
    err = float(np.linalg.norm(t.poses[v][:, :2] - to_reference(world, world[ref])[:, :2],
                               axis=1).mean())
    assert (err < 0.3) if on else (err > 0.6), err
