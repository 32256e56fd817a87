"""Single-tag robot-frame views: heading re-votes, view consensus and re-expressing a view."""

from dataclasses import replace

import numpy as np
import pytest

from amber_loc.problem import to_reference
from amber_loc.trackers import PGOOptions, PGOTracker
from amber_loc.trackers.init import explained_counts, yaw_vote
from amber_loc.trackers.pgo import view_in_frame

from helpers_sim import record


@pytest.fixture(scope="module")
def lab_seq():
    return record("cluttered_lab", steps=30, camera={"clutter_rate": 0.0, "miss_prob": 0.0,
                                                     "fov_h_deg": 360.0})


def _world(seq, t):
    truth = seq.truth(t)
    return np.column_stack([truth.position, truth.yaw])


def _view_error(tracker, seq, t, v):
    rel = to_reference(_world(seq, t), _world(seq, t)[tracker.refs[v]])
    return float(np.linalg.norm(tracker.poses[v][:, :2] - rel[:, :2], axis=1).mean())


@pytest.mark.parametrize("ref", [0, 2, 4])
def test_view_in_frame_matches_the_truth_seen_from_the_new_reference(ref):
    rng = np.random.default_rng(ref)
    world = np.column_stack([rng.normal(0, 3, (5, 3)), rng.uniform(-3, 3, 5)])
    cov = np.tile(np.diag([0.01, 0.02, 0.03, 0.004]), (5, 1, 1))
    poses, new = view_in_frame(to_reference(world, world[1]), cov, ref)
    assert np.allclose(poses, to_reference(world, world[ref]), atol=1e-12)
    assert np.allclose(new[ref], 1e-9 * np.eye(4))
    others = [j for j in range(5) if j != ref]
    assert np.all(np.linalg.eigvalsh(new[others]) > 0)
    # the new origin's uncertainty is added: never more certain than before
    assert np.all(np.trace(new[others][:, :3, :3], axis1=1, axis2=2) > 0.06 - 1e-12)


def test_yaw_vote_finds_the_heading_that_explains_the_detections(lab_seq):
    t = 10
    world = _world(lab_seq, t)
    frame = lab_seq.frame(t)
    j = int(np.argmax(frame.bearings.valid.sum(1)))
    assert frame.bearings.valid[j].sum() >= 2
    wrong = world.copy()
    wrong[j, 3] += np.radians(100.0)
    yaw, best, now = yaw_vote(wrong, frame, j)
    assert best >= 2 and now == 0
    assert abs(np.angle(np.exp(1j * (yaw - world[j, 3])))) < np.radians(3.0)
    assert yaw_vote(world, frame, j)[2] == best  # the true heading explains as many


def _converged(seq, steps=13, **opts):
    """A PGO tracker after ``steps`` frames of the lab record (every view right by then)."""
    t = PGOTracker(PGOOptions(**opts))
    for k in range(steps):
        t.update(seq.frame(k))
    return t


@pytest.mark.parametrize("consensus", [True, False])
def test_consensus_brings_every_view_to_the_right_configuration(lab_seq, consensus):
    """Measured on this record: with the hard-count orientation (``soft_orientation=False``)
    and without the consensus four of the five views start in a wrong rotation / set of
    headings and are still there 20 frames later; with it all are right. (The soft
    orientation's starts: test_view_rotation.py.)"""
    t = PGOTracker(PGOOptions(view_consensus=consensus, revote_margin=None,
                              soft_orientation=False))
    for k in range(20):
        t.update(lab_seq.frame(k))
    worst = max(_view_error(t, lab_seq, 19, v) for v in range(5))
    assert (worst < 0.3) if consensus else (worst > 0.8), worst


def test_explained_counts_equal_the_current_counts_of_yaw_vote(lab_seq):
    rng = np.random.default_rng(0)
    for t in (3, 11, 20):
        frame = lab_seq.frame(t)
        poses = _world(lab_seq, t)
        poses[:, 3] += rng.normal(0.0, 0.5, 5) * (rng.random(5) < 0.5)
        want = [yaw_vote(poses, frame, j)[2] for j in range(5)]
        assert explained_counts(poses, frame).tolist() == want


@pytest.mark.parametrize("margin", [2, None])
def test_a_confident_wrong_heading_is_re_voted(lab_seq, margin):
    """A robot's heading turned by 100 degrees with a tight variance: only the re-vote turns
    it back (its detections no longer match anything, so the solve never sees them), once the
    same turn is proposed in a second frame (``revote_frames=2``, test_revote.py). The ranges'
    labels (``range_association``, on by default) can also mend it; they are off here, to
    test the re-vote alone."""
    t = _converged(lab_seq, revote_margin=margin, view_consensus=True, range_association=False)
    t.opt = replace(t.opt, view_consensus=False)  # the re-vote alone
    v = 0
    assert _view_error(t, lab_seq, 12, v) < 0.3
    ref = int(t.refs[v])
    j = next(i for i in range(5) if i != ref and lab_seq.frame(13).bearings.valid[i].sum() >= 2)
    t.poses[v][j, 3] += np.radians(100.0)
    t.cov[v][j, 3, 3] = 1e-4
    t.update(lab_seq.frame(13))
    t.update(lab_seq.frame(14))
    rel = to_reference(_world(lab_seq, 14), _world(lab_seq, 14)[ref])
    err = np.degrees(abs(np.angle(np.exp(1j * (t.poses[v][j, 3] - rel[j, 3])))))
    assert (err < 10.0) if margin else (err > 45.0), err


@pytest.mark.parametrize("consensus", [True, False])
def test_a_view_turned_about_its_reference_restarts_from_the_best_view(lab_seq, consensus):
    """View 1 turned by 150 degrees about its reference (ranges cannot see it; every heading
    turns with it): with the consensus it is rebuilt from the best view within a few frames
    (once its running solve cost exceeds the best view's)."""
    t = _converged(lab_seq, revote_margin=None)
    assert max(_view_error(t, lab_seq, 12, v) for v in range(5)) < 0.3
    t.opt = replace(t.opt, view_consensus=consensus)
    _turn_view(t, 1, 150.0)
    for k in range(13, 18):
        t.update(lab_seq.frame(k))
    err = _view_error(t, lab_seq, 17, 1)
    assert (err < 0.5) if consensus else (err > 1.0), err


def test_tracker_options_are_validated_naming_field_and_value():
    from agents.config import TrainConfig
    from amber_loc.trackers import EKFOptions
    from amber_loc.trackers.anyamber import AnyAmberOptions
    with pytest.raises(ValueError, match="revote_margin"):
        PGOOptions(revote_margin=0)
    with pytest.raises(ValueError, match="revote_margin"):
        PGOOptions(revote_margin=1.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"PGOOptions.method='x'.*\['lm', 'gauss_newton'\]"):
        PGOOptions(method="x")
    with pytest.raises(ValueError, match=r"PGOOptions.iterations=0 is out of range"):
        PGOOptions(iterations=0)
    with pytest.raises(ValueError, match="PGOOptions.init_sigma"):
        PGOOptions(init_sigma=(1.0, -1.0))
    with pytest.raises(ValueError, match=r"EKFOptions.gate=0.0 is out of range"):
        EKFOptions(gate=0.0)
    with pytest.raises(ValueError, match=r"AnyAmberOptions.range_mode='x'.*'filtered', 'raw'"):
        AnyAmberOptions(range_mode="x")
    with pytest.raises(ValueError, match=r"TrainConfig.gamma=2.0 is out of range"):
        TrainConfig(gamma=2.0)


def test_view_gaps_compare_each_view_with_every_other_re_expressed():
    from amber_loc.trackers.pgo import view_gaps
    rng = np.random.default_rng(3)
    world = np.column_stack([rng.normal(0, 3, (5, 3)), rng.uniform(-3, 3, 5)])
    refs = np.arange(5)
    poses = np.stack([to_reference(world, world[r]) for r in refs])
    assert np.allclose(view_gaps(poses, refs), 0.0, atol=1e-12)  # one world: all agree
    poses = poses + rng.normal(0, 0.3, poses.shape) * (np.arange(5) != refs[:, None])[..., None]
    cov = np.tile(np.eye(4), (5, 1, 1))
    want = np.array([[np.linalg.norm(np.delete(view_in_frame(poses[w], cov, v)[0]
                                               - poses[v], v, 0)[:, :2], axis=1).mean()
                      for w in range(5)] for v in range(5)])
    assert np.allclose(view_gaps(poses, refs), want, atol=1e-12)


def _turn_view(t, v, deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    p = t.poses[v].copy()
    t.poses[v][:, 0], t.poses[v][:, 1] = c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1]
    t.poses[v][:, 3] = p[:, 3] + np.radians(deg)
    t.poses[v][t.refs[v]] = 0.0


@pytest.mark.parametrize("case", ["fits worse", "fits as well", "agrees"])
def test_cost_consensus_restarts_a_worse_fitting_disagreeing_view(lab_seq, case):
    """View 1 turned by 150 degrees about its reference: it is rebuilt from the best view
    (lowest running cost) only when its running cost is clearly worse (> 2.5 x the best's + 1)
    AND it disagrees with the best by more than 1 m (turned by 10 degrees only: it agrees)."""
    t = _converged(lab_seq, revote_margin=None)
    _turn_view(t, 1, 10.0 if case == "agrees" else 150.0)
    t._cost_ema[:] = 1.0
    t._cost_ema[0] = 0.5
    t._cost_ema[1] = 2.0 if case == "fits as well" else 5.0
    before = t.poses.copy()
    t._share_by_cost()
    err = _view_error(t, lab_seq, 12, 1)
    if case == "fits worse":
        assert err < 0.3, err
        assert np.array_equal(t.poses[[0, 2, 3, 4]], before[[0, 2, 3, 4]])
        assert t._cost_ema[1] == 0.5
    else:
        assert np.array_equal(t.poses, before)
        assert err > (1.0 if case == "fits as well" else 0.05), err


@pytest.mark.parametrize("err_deg", [-120.0, 60.0])
def test_view_heading_check_corrects_a_heading_in_a_moving_reference_frame(err_deg):
    """Robot 1 seen from robot 0, both driving and turning: its heading in robot 0's frame off
    by ``err_deg`` is returned as the correction; the reference's own is never judged."""
    from amber_loc.trackers.heading import ViewHeadingCheck
    check = ViewHeadingCheck(ref=0)
    vel = np.array([[0.6, 0.0, 0.0], [0.5, 0.0, 0.0]])
    rate = np.array([0.4, -0.3])
    world = np.array([[0.0, 0.0, 0.0, 0.0], [2.0, 1.0, 0.0, 1.0]])
    from types import SimpleNamespace
    frame = SimpleNamespace(odometry=SimpleNamespace(velocity=vel, yaw_rate=rate,
                                                     valid=np.ones(2, bool)))
    fixes = []
    for _ in range(15):
        rel = to_reference(world, world[0])
        rel[1, 3] += np.radians(err_deg)
        turn = check.update(rel, frame, 0.1)  # type: ignore[arg-type]
        assert np.isnan(turn[0])
        if np.isfinite(turn[1]):
            fixes.append(float(np.degrees(turn[1])))
        c, s = np.cos(world[:, 3]), np.sin(world[:, 3])
        world[:, 0] += 0.1 * c * vel[:, 0]
        world[:, 1] += 0.1 * s * vel[:, 0]
        world[:, 3] += 0.1 * rate
    assert fixes and abs(fixes[0] + err_deg) < 1.0, fixes


def test_cost_consensus_defaults_per_tracker_and_spec_overrides():
    """On for PGO and AnyAmber; off for the relative EKF; a tracker spec overrides it."""
    from amber_loc.trackers.ekf import EKFOptions, relative_ekf
    from amber_loc.wrappers import get_tracker
    assert PGOOptions().cost_consensus
    assert not relative_ekf(EKFOptions()).opt.cost_consensus
    assert get_tracker("anyamber").opt.cost_consensus
    off = get_tracker("anyamber", cost_consensus=False, bias=0.1)
    assert not off.opt.cost_consensus and off.opt.bias == 0.1


@pytest.fixture(scope="module")
def ring_seq():
    return record("open_field", steps=25, seed=1, num_robots=5, num_anchors=0,
                  tags_per_robot=2, task="formation")


def _truth_views(seq, k):
    """A PGO tracker run to frame ``k`` whose views are then set to the truth."""
    t = _converged(seq, steps=k + 1)
    for v in range(t.refs.size):
        t.poses[v] = to_reference(_world(seq, k), _world(seq, k)[t.refs[v]])
    return t


@pytest.mark.parametrize("turned", [[1], [1, 3], []])
def test_majority_consensus_restarts_views_that_leave_the_majority(ring_seq, turned):
    """Collinear-tag robot-frame views: views turned 90 deg about their reference restart
    from the view most others agree with, only while more than half agree (one turned view
    of five: yes; two: still three agree; none turned: nothing moves)."""
    t = _truth_views(ring_seq, 19)
    for v in turned:
        _turn_view(t, v, 90.0)
    before = t.poses.copy()
    t._share_by_majority()
    for v in range(5):
        assert _view_error(t, ring_seq, 19, v) < 0.3, (v, turned)
    still = [v for v in range(5) if v not in turned]
    assert np.array_equal(t.poses[still], before[still])


def test_majority_consensus_needs_a_majority_and_ring_views(ring_seq, lab_seq):
    t = _truth_views(ring_seq, 19)
    for v in (1, 2, 3):  # three views turned alike-but-different: no view has > half agreeing
        _turn_view(t, v, 40.0 * v)
    before = t.poses.copy()
    t._share_by_majority()
    assert np.array_equal(t.poses, before)
    assert PGOOptions().majority_consensus
    single = _converged(lab_seq, majority_consensus=True)
    calls = []
    single._share_by_majority = lambda: calls.append(1)
    single._share_views(lab_seq.frame(12))
    assert calls == []  # single-tag layouts keep their own rules


def test_the_ranges_labels_mend_a_confident_wrong_heading(lab_seq):
    """The same wrong heading without any re-vote: the range-consistent labels of its
    detections (``range_association``), which ignore the estimate, bring it back within
    eight frames; without them it stays wrong."""
    errs = []
    for ranges in (True, False):
        t = _converged(lab_seq, revote_margin=None, view_consensus=True,
                       range_association=ranges)
        t.opt = replace(t.opt, view_consensus=False)
        ref = int(t.refs[0])
        seen = lab_seq.frame(13).bearings.valid.sum(1)
        j = next(i for i in range(5) if i != ref and seen[i] >= 2)
        t.poses[0][j, 3] += np.radians(100.0)
        t.cov[0][j, 3, 3] = 1e-4
        for k in range(13, 21):
            t.update(lab_seq.frame(k))
        rel = to_reference(_world(lab_seq, 20), _world(lab_seq, 20)[ref])
        errs.append(np.degrees(abs(np.angle(np.exp(1j * (t.poses[0][j, 3] - rel[j, 3]))))))
    assert errs[0] < 10.0 < 45.0 < errs[1], errs
