"""The PGO tracker and the evaluation suite on tiny scenes."""

import json
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from amber.cli import main as cli_main
from amber_loc.evaluate import frame_errors, run_tracker
from amber_loc.problem import REF_MAP
from amber_loc.suite import calibrate, run_suite, scene_case
from amber_loc.trackers import PGOOptions, PGOTracker, associate_nearest
from amber_loc.trackers.init import init_relative_poses, resolve_rotation

from helpers_sim import perturb_frame, record


@pytest.fixture(scope="module")
def field_seq():
    return record("open_field", steps=80, num_robots=3, world={"obstacles": []})


@pytest.fixture(scope="module")
def lab_seq():
    return record("cluttered_lab", steps=60, tags_per_robot=3)


def test_map_frame_pgo_tracks_with_calibrated_bias(field_seq):
    cal = calibrate(field_seq)
    assert cal.bias == pytest.approx(0.15, abs=0.05)
    errs = frame_errors(run_tracker(PGOTracker(PGOOptions(bias=cal.bias)), field_seq), field_seq)
    assert errs.rmse < 0.35 and errs.valid_fraction > 0.9
    est = PGOTracker().update(field_seq.frame(0))
    assert est.refs.tolist() == [REF_MAP]


def test_decentralized_views_are_batched_and_accurate(lab_seq):
    tracker = PGOTracker(PGOOptions(bias=calibrate(lab_seq).bias, association="truth"))
    ests = run_tracker(tracker, lab_seq)
    assert ests[0].refs.tolist() == list(range(lab_seq.num_robots))
    for e in ests[:5]:  # each view holds its own reference at the identity
        np.testing.assert_allclose(e.poses[np.arange(5), np.arange(5)], 0.0, atol=1e-9)
    errs = frame_errors(ests, lab_seq).per_frame_rmse
    # 3 tags per robot: yaw observable; the initialization orients the MDS layout by the
    # reference's detections and the ranges to its tags, then the solves refine it
    assert errs[:5].mean() < 0.5 and errs[30:].mean() < 0.3


def test_nearest_association_recovers_the_truth_from_good_poses(lab_seq):
    f, g = lab_seq.frame(10), lab_seq.truth(10)
    world = np.column_stack([g.position, g.yaw])
    assoc = associate_nearest(f, world, 0.99)
    true = g.bearing_robot
    matched = assoc >= 0
    assert matched.sum() >= 0.8 * (true >= 0).sum()
    assert np.mean(assoc[matched] == true[matched]) > 0.95
    assert np.all(assoc[~f.bearings.valid] == -2)


def test_rotation_and_reflection_about_the_reference_are_resolved(lab_seq):
    f, g = lab_seq.frame(5), lab_seq.truth(5)
    world = np.column_stack([g.position, g.yaw])
    from amber_loc.problem import to_reference
    ref = int(np.argmax(f.bearings.valid.sum(1)))
    truth = to_reference(world, world[ref])
    wrong = truth.copy()
    wrong[:, 1] *= -1.0  # reflected: every range unchanged
    wrong[:, 3] *= -1.0
    from amber_loc.trackers.init import bearing_matches
    n_det = int(f.bearings.valid[ref].sum())
    assert n_det >= 2 and bearing_matches(wrong, f, 0.995, [ref]) < n_det
    fixed = resolve_rotation(wrong, f, ref, strict=False)
    # explains as many detections as the truth does (clutter explains none)
    assert bearing_matches(fixed, f, 0.995, [ref]) >= bearing_matches(truth, f, 0.995, [ref])

    def dists(p):
        return np.linalg.norm(p[:, None, :2] - p[None, :, :2], axis=-1)
    np.testing.assert_allclose(dists(fixed), dists(truth), atol=1e-9)  # a rigid move only
    init = init_relative_poses(f, ref)
    assert init.shape == (5, 4) and np.allclose(init[ref], 0.0)


def test_bad_options_raise():
    with pytest.raises(ValueError, match="association"):
        PGOOptions(association="magic")
    with pytest.raises(ValueError, match="range_sigma"):
        PGOOptions(range_sigma=-1.0)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_no_nan_ever_leaves_the_pgo_tracker(field_seq, seed):
    rng = np.random.default_rng(seed)
    tracker = PGOTracker()
    for t in range(6):
        f = perturb_frame(field_seq.frame(t), rng)
        if t == 3:  # a robot without any measurement
            owner = f.layout.sensor_owner
            keep = f.ranges.valid & (owner[np.minimum(f.ranges.tx, owner.size - 1)] != 0)
            f = replace(f, ranges=replace(f.ranges, valid=keep))
        est = tracker.update(f)
        assert np.isfinite(est.poses).all() and np.isfinite(est.cov).all()


def test_suite_rows_and_cli_eval(tmp_path):
    case = scene_case("square", frames=30)
    rows = run_suite([case], ["oracle", "ekf", "pgo"], plot_dir=tmp_path, log=lambda s: None)
    by = {r["method"]: r for r in rows}
    assert by["oracle"]["rmse_m"] < 1e-9 and by["ekf"]["crlb_m"] > 0
    assert by["pgo"]["rmse_m"] > by["oracle"]["rmse_m"]
    assert (tmp_path / "square_trajectory.png").exists()
    out = tmp_path / "ev.json"
    assert cli_main(["eval", "--scenarios", "square", "--methods", "oracle,pgo",
                     "--max-frames", "20", "--json", str(out)]) == 0
    res = json.loads(out.read_text())["results"]
    assert {"scene", "method", "rmse_m", "crlb_m", "frames"} <= set(res[0])
    assert cli_main(["eval", "--scenarios", "square", "--methods", "bogus"]) == 2


def test_matcher_association_plugs_into_the_tracker(lab_seq):
    """A matcher method id is a valid association; handcraft@c is the built-in nearest."""
    seq = lab_seq.slice(0, 15)
    a = run_tracker(PGOTracker(PGOOptions(association="handcraft@0.95")), seq)
    b = run_tracker(PGOTracker(PGOOptions(association="nearest", cos_threshold=0.95)), seq)
    for ea, eb in zip(a, b):
        np.testing.assert_allclose(ea.poses, eb.poses)
    with pytest.raises(ValueError, match="association='bogus'.*handcraft"):
        PGOOptions(association="bogus")


def _bearing_frame(azimuths_deg, n_robots):
    """A stand-in frame: robot 0 detects the given azimuths (the others detect nothing)."""
    from types import SimpleNamespace
    k = max(len(azimuths_deg), 1)
    vec = np.zeros((n_robots, k, 3))
    valid = np.zeros((n_robots, k), bool)
    a = np.radians(np.asarray(azimuths_deg, float))
    vec[0, :a.size] = np.column_stack([np.cos(a), np.sin(a), np.zeros_like(a)])
    valid[0, :a.size] = True
    return SimpleNamespace(bearings=SimpleNamespace(vectors=vec, valid=valid))


def test_rotation_vote_undoes_a_turned_view_and_rotate_view_is_exact():
    """Robots seen by the reference at 20 / 75 / -40 deg, the view turned by +12 deg: the
    vote returns -12 deg; one detection or no better turn gives 0; turning there and back is
    the identity, the reference stays put and covariance traces are kept."""
    from amber_loc.trackers.init import pick_turn, rotate_view, rotation_scores
    true_az = np.radians([20.0, 75.0, -40.0])
    poses = np.zeros((4, 4))
    poses[1:, 0], poses[1:, 1] = 2.0 * np.cos(true_az), 2.0 * np.sin(true_az)
    poses[1:, 3] = [0.3, -1.0, 2.0]
    cov = np.tile(np.diag([0.04, 0.01, 0.02, 0.1]), (4, 1, 1))
    turned, turned_cov = rotate_view(poses, cov, 0, np.radians(12.0))
    frame = _bearing_frame([20.0, 75.0, -40.0], 4)
    theta = pick_turn(rotation_scores(turned, frame, 0))
    assert -15.01 <= np.degrees(theta) <= -8.99, np.degrees(theta)
    assert pick_turn(rotation_scores(poses, frame, 0)) == 0.0  # already right
    assert pick_turn(rotation_scores(turned, _bearing_frame([20.0], 4), 0)) == 0.0
    back, back_cov = rotate_view(turned, turned_cov, 0, np.radians(-12.0))
    np.testing.assert_allclose(back, poses, atol=1e-12)
    np.testing.assert_allclose(back_cov, cov, atol=1e-12)
    np.testing.assert_allclose(turned[0], poses[0])
    np.testing.assert_allclose(np.trace(turned_cov, axis1=1, axis2=2),
                               np.trace(cov, axis1=1, axis2=2))


def test_bearing_warmup_fixes_the_symmetric_ring_start():
    """sim-spiral (six two-tag robots in a ring, anonymous bearings, no anchors): the
    bearing-free warm-up, the reference's rotation vote and the views' agreement
    (``warmup_frames``) clearly beat associating from the first frame; bearings stay
    unassociated during the warm-up."""
    case = scene_case("sim-spiral", 80)
    cal = calibrate(case.finetune)
    def rmse(w):
        return frame_errors(run_tracker(PGOTracker(PGOOptions(bias=cal.bias, warmup_frames=w)),
                                        case.test), case.test).rmse
    with_warmup, without = rmse(5), rmse(0)
    assert with_warmup < 0.6 * without, (with_warmup, without)  # 0.92 vs 1.92 m
    t = PGOTracker(PGOOptions(bias=cal.bias))
    t.update(case.test.frame(0))
    assert t._association(case.test.frame(1), 0, None) is None
    for k in range(1, 7):
        t.update(case.test.frame(k))
    assert t._association(case.test.frame(7), 0, None) is not None


def test_agree_turn_restores_a_view_the_others_contradict():
    """Four robot-frame views of one layout; view 0 turned by 28 deg about its reference (a
    vote on the wrong plateau of a ring): the other views, re-expressed in its frame, turn it
    back to within a degree; an agreeing view is left alone."""
    from amber_loc.trackers.init import rotate_view
    from amber_loc.trackers.oracle import truth_in_views
    world = np.array([[0.0, 0.0, 1.0, 0.3], [1.5, 0.2, 1.0, -1.0], [0.4, 1.6, 1.2, 2.0],
                      [-1.2, 0.9, 0.8, 0.7]])
    t = PGOTracker()
    t.refs = np.arange(4)
    t.poses = truth_in_views(world, t.refs).copy()
    t.cov = np.tile(0.01 * np.eye(4), (4, 4, 1, 1))
    right = t.poses[0].copy()
    t.poses[0], t.cov[0] = rotate_view(t.poses[0], t.cov[0], 0, np.radians(28.0))
    t._agree_turn(0, [1, 2, 3])
    np.testing.assert_allclose(t.poses[0][:, :2], right[:, :2], atol=0.05)
    before = t.poses[1].copy()
    t._agree_turn(1, [0, 2, 3])
    np.testing.assert_allclose(t.poses[1], before)
