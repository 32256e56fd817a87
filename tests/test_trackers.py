"""Baseline trackers: accuracy, robustness, no NaN out, protocol."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from amber_loc.evaluate import frame_errors, run_tracker
from amber_loc.problem import REF_MAP
from amber_loc.trackers import (
    UNKNOWN_VAR,
    EKFOptions,
    EKFTracker,
    OracleTracker,
    PGOOptions,
    PGOTracker,
    Tracker,
    multilaterate,
)

from helpers_sim import perturb_frame, record


@pytest.fixture(scope="module")
def field_seq():
    return record("open_field", steps=150, num_robots=3, world={"obstacles": []},
                  uwb={"bias_std": 0.0, "outlier_prob": 0.0})


@pytest.fixture(scope="module")
def lab_seq():
    return record("cluttered_lab", steps=40)


def test_protocol():
    assert isinstance(EKFTracker(), Tracker) and isinstance(OracleTracker(), Tracker)


def test_multilateration_exact_and_underdetermined():
    rng = np.random.default_rng(0)
    anchors = rng.uniform(-5, 5, (6, 3))
    p = np.array([1.0, -2.0, 0.5])
    r = np.linalg.norm(anchors - p, axis=1)
    np.testing.assert_allclose(multilaterate(anchors, r), p, atol=1e-9)
    np.testing.assert_allclose(multilaterate(anchors, r, fixed_z=0.5), p, atol=1e-9)
    assert multilaterate(anchors[:3], r[:3]) is None


def test_oracle_is_exact_in_every_frame(lab_seq):
    errs = frame_errors(run_tracker(OracleTracker(), lab_seq), lab_seq)
    assert errs.rmse < 1e-9 and errs.valid_fraction == 1.0
    est = OracleTracker().update(lab_seq.frame(0), lab_seq.truth(0))
    assert est.num_views == lab_seq.num_robots  # decentralized: every robot's view
    np.testing.assert_allclose(est.poses[np.arange(5), np.arange(5)], 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="truth"):
        OracleTracker().update(lab_seq.frame(0))


def test_ekf_tracks_and_bias_calibration_helps(field_seq):
    plain = frame_errors(run_tracker(EKFTracker(), field_seq), field_seq)
    calibrated = frame_errors(run_tracker(EKFTracker(EKFOptions(bias=0.15)), field_seq),
                              field_seq)
    assert calibrated.rmse < 0.35 and calibrated.valid_fraction > 0.95
    assert calibrated.rmse < plain.rmse
    est = EKFTracker().update(field_seq.frame(0))
    assert est.refs.tolist() == [REF_MAP]


def test_ekf_gates_outliers():
    seq = record("open_field", steps=100, num_robots=2, world={"obstacles": []},
                 uwb={"outlier_prob": 0.1, "outlier_max": 40.0, "bias_std": 0.0})
    gated = frame_errors(run_tracker(EKFTracker(EKFOptions(bias=0.15)), seq), seq)
    ungated = frame_errors(run_tracker(EKFTracker(EKFOptions(bias=0.15, gate=1e12)), seq), seq)
    assert gated.rmse < 0.5 * ungated.rmse


def test_ekf_without_anchors_runs_the_relative_filter_in_every_view(lab_seq):
    ests = run_tracker(EKFTracker(EKFOptions(bias=0.15)), lab_seq)
    assert ests[0].refs.tolist() == list(range(lab_seq.num_robots))
    assert all(np.isfinite(e.poses).all() and np.isfinite(e.cov).all() for e in ests)
    errs = frame_errors(ests, lab_seq)
    assert errs.valid_fraction > 0.9 and errs.rmse < 3.0  # arena 10 m: far from random


def test_robot_without_measurements_is_invalid_with_inflated_covariance(field_seq):
    from dataclasses import replace
    f = field_seq.frame(0)
    owner = f.layout.sensor_owner
    valid = f.ranges.valid & (owner[f.ranges.tx] != 1)
    est = EKFTracker().update(replace(f, ranges=replace(f.ranges, valid=valid)))
    assert est.valid[0].tolist() == [True, False, True]
    assert np.allclose(est.cov[0, 1], UNKNOWN_VAR * np.eye(4))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), start=st.integers(0, 100))
def test_no_nan_ever_leaves_the_ekf(field_seq, seed, start):
    rng = np.random.default_rng(seed)
    ekf = EKFTracker()
    for t in range(start, start + 8):
        est = ekf.update(perturb_frame(field_seq.frame(t), rng))
        assert np.isfinite(est.poses).all() and np.isfinite(est.cov).all()


@pytest.fixture(scope="module")
def anchored_seq():
    """The anchored lab, 4 robots with one tag each and 4 wall anchors: 4 anchor ranges per
    robot leave a 3-D multilateration no redundancy to reject an outlier with."""
    return record("anchored_lab", steps=60, num_robots=4,
                  uwb={"outlier_prob": 0.0, "dropout": 0.0})


@pytest.mark.parametrize("kind", ["ekf", "pgo"])
def test_a_wrong_confident_fix_is_recovered_not_locked_in(anchored_seq, kind):
    """A robot placed 20 m off with a tight covariance (a wrong fix): its correct ranges are
    then all gated out. The tracker must notice and locate it afresh (EKF after
    ``reinit_after`` s of rejected ranges, PGO after ``lost_frames`` mostly-rejected frames)
    instead of trusting the wrong fix for good."""
    def run(**opt):
        if kind == "ekf":
            t = EKFTracker(EKFOptions(bias=0.15, **opt))
            t.update(anchored_seq.frame(0))
            t.s[3, :2] += 20.0
            t.P[3] = np.diag([1e-3, 1e-3, 1e-3, 0.1])
        else:
            t = PGOTracker(PGOOptions(bias=0.15, **opt))
            t.update(anchored_seq.frame(0))
            t.poses[0][3, :2] += 20.0
            t.cov[0][3] = np.diag([1e-3, 1e-3, 1e-3, 0.1])
        for k in range(1, 30):
            est = t.update(anchored_seq.frame(k))
        return np.linalg.norm(est.poses[0, :, :2] - anchored_seq.truth(29).position[:, :2],
                              axis=1).max()
    assert run() < 1.0
    never = {"reinit_after": 1e6} if kind == "ekf" else {"lost_frames": 10 ** 6}
    assert run(**never) > 5.0  # without the recovery the wrong fix stays


def test_multilateration_without_redundancy_rejects_a_fit_that_misses_a_range():
    """Four anchors for a 3-D point leave no range to vote with: one outlier moves the linear
    fit far away, and the fit is rejected (None) rather than returned."""
    from amber_loc.trackers.ekf import robust_multilaterate
    anchors = np.array([[0.0, -4.5, 0.5], [4.5, 0.0, 2.0], [0.0, 4.5, 0.5], [-4.5, 0.0, 2.0]])
    p = np.array([-1.0, 1.8, 0.1])
    r = np.linalg.norm(anchors - p, axis=1)
    rng = np.random.default_rng(0)
    np.testing.assert_allclose(robust_multilaterate(anchors, r, None, 0.5, rng), p, atol=1e-6)
    r[3] = 23.0
    assert robust_multilaterate(anchors, r, None, 0.5, rng) is None


def _odometry_frame(velocity, valid=True, yaw_rate=0.0):
    """A stand-in frame with only the odometry a heading check reads."""
    from types import SimpleNamespace
    v = np.atleast_2d(np.asarray(velocity, float))
    odo = SimpleNamespace(velocity=np.column_stack([v, np.zeros(len(v))]),
                          valid=np.full(len(v), valid), yaw_rate=np.full(len(v), yaw_rate))
    return SimpleNamespace(odometry=odo)


def _drive(check, err_of_step, steps, yaw_rate=0.0, speed=0.5, dt=0.1, noise=0.0, seed=0):
    """A robot at 0.5 m/s (body +x) starting at heading 0 and turning at ``yaw_rate``; the
    estimate follows the true position (plus ``noise``) with heading truth + err_of_step(k).
    Returns (step, correction + estimate error) of every correction the check returned: 0
    means the correction lands on the true heading."""
    rng = np.random.default_rng(seed)
    x, yaw, out = np.zeros(2), 0.0, []
    for k in range(steps):
        err = err_of_step(k)
        pose = np.array([[*(x + noise * rng.standard_normal(2)), 0.0, yaw + err]])
        turn = check.update(pose, _odometry_frame([[speed, 0.0]], yaw_rate=yaw_rate), dt)
        if np.isfinite(turn[0]):
            out.append((k, float(np.angle(np.exp(1j * (turn[0] + err))))))
        x = x + dt * speed * np.array([np.cos(yaw), np.sin(yaw)])
        yaw += dt * yaw_rate
    return out


@pytest.mark.parametrize("true_err_deg", [-150.0, -60.0, 25.0, 179.0])
@pytest.mark.parametrize("yaw_rate", [0.0, 0.6])
def test_motion_heading_check_returns_the_heading_error(true_err_deg, yaw_rate):
    """A robot whose estimated heading is off by ``true_err_deg`` (straight or on an arc):
    the first judgment (unconfirmed heading: after ``unsure_travel``) returns minus that
    error, also with 3 cm position noise."""
    from amber_loc.trackers.heading import MotionHeadingCheck
    for noise in (0.0, 0.03):
        check = MotionHeadingCheck()
        fixes = _drive(check, lambda k: np.radians(true_err_deg), 12, yaw_rate, noise=noise)
        assert fixes, "no correction"
        k, residual = fixes[0]
        assert k * 0.05 <= check.unsure_travel + 0.06
        assert abs(residual) < (1e-6 if noise == 0 else np.radians(8.0)), np.degrees(residual)


def test_motion_heading_check_leaves_a_confirmed_heading_within_max_error():
    """Once a fit confirmed the heading, an error below ``max_error`` is left alone and one
    above it is corrected after ``min_travel``; an unconfirmed heading is corrected above the
    tighter ``unsure_error``."""
    from amber_loc.trackers.heading import MotionHeadingCheck
    small, large = np.radians(15.0), np.radians(40.0)
    for err, expect in ((small, False), (large, True)):
        check = MotionHeadingCheck()
        fixes = _drive(check, lambda k, e=err: 0.0 if k < 8 else e, 30)
        assert bool(fixes) == expect, (np.degrees(err), fixes)
        if expect:
            k, residual = fixes[0]
            assert k >= 15 and abs(residual) < 1e-6  # the next window, judged at 0.5 m
    assert _drive(MotionHeadingCheck(), lambda k: small, 12), "unconfirmed: 15 deg is fixed"


def test_motion_heading_check_ignores_the_estimate_turning_inside_a_window():
    """Odometry is dead-reckoned on its own: an estimated heading that swings inside the window
    (what a converging filter does) does not bias the fitted heading."""
    from amber_loc.trackers.heading import MotionHeadingCheck
    swing = np.radians([170.0, 120.0, 90.0, 60.0, 40.0, 20.0])
    fixes = _drive(MotionHeadingCheck(), lambda k: swing[min(k, 5)], 12)
    assert fixes and abs(fixes[0][1]) < 1e-6, fixes


def test_motion_heading_check_leaves_a_track_that_misfits_its_odometry_unjudged():
    """``max_misfit``: a track that is a rotated copy of the odometry is judged as before, one
    that jumps about it (10 cm white noise on 0.25-0.5 m windows, relative misfit ~1) is not;
    without the gate the same noisy track is judged, off by up to 17 deg."""
    from amber_loc.trackers.heading import MotionHeadingCheck
    err = lambda k: np.radians(60.0)  # noqa: E731
    clean = _drive(MotionHeadingCheck(max_misfit=0.25), err, 40)
    assert clean and max(abs(r) for _, r in clean) < 1e-6, clean
    for seed in range(3):
        assert not _drive(MotionHeadingCheck(max_misfit=0.25), err, 40, noise=0.1, seed=seed)
        assert _drive(MotionHeadingCheck(), err, 40, noise=0.1, seed=seed)
    check = MotionHeadingCheck()
    _drive(check, err, 5, noise=0.1)
    assert check._fit(0)[2] > 0.25


def test_pgo_options_heading_fit_misfit_is_none_or_positive():
    for bad in (0, -0.1, True, "0.3", float("nan")):
        with pytest.raises(ValueError, match="heading_fit_misfit"):
            PGOOptions(heading_fit_misfit=bad)
    assert PGOOptions(heading_fit_misfit=0.3).heading_fit_misfit == 0.3


def test_pgo_tracker_hands_heading_fit_misfit_to_every_views_check(lab_seq):
    """The anchor-free lab's single-tag robot-frame views all run the gated fit."""
    t = PGOTracker(PGOOptions(heading_fit_misfit=0.3))
    for k in range(3):
        t.update(lab_seq.frame(k))
    assert len(t._headings) == len(t.refs)
    assert all(c.max_misfit == 0.3 for c in t._headings.values())


def test_heading_check_fixes_a_wrong_heading_in_the_pgo_tracker(anchored_seq):
    """The PGO tracker started with every heading turned by 120 degrees and a tight heading
    variance: the motion check turns them back once they have travelled ``min_travel``, much
    sooner than process noise alone lets the ranges do it (single tag: no range sees it)."""
    def mean_error_deg(check):
        t = PGOTracker(PGOOptions(bias=0.15, heading_check=check, association="none"))
        t.update(anchored_seq.frame(0))
        t.poses[0][:, 3] += np.radians(120.0)
        t.cov[0][:, 3, 3] = 1e-4
        errs = []
        for k in range(1, len(anchored_seq)):
            est = t.update(anchored_seq.frame(k))
            errs.append(np.angle(np.exp(1j * (est.poses[0, :, 3] - anchored_seq.truth(k).yaw))))
        return np.degrees(np.abs(np.array(errs)[-5:]).mean(0).max())  # worst robot, at the end
    with_check, without = mean_error_deg(True), mean_error_deg(False)
    assert with_check < 20.0 and with_check < 0.6 * without, (with_check, without)


@pytest.mark.parametrize("kind", ["pgo", "anyamber"])
def test_a_lone_robot_whose_camera_sees_only_clutter_is_tracked(kind):
    """One robot, one tag, anchors and a camera with clutter: every detection is clutter and
    there is no other robot to explain it. The single-tag heading vote once crashed here
    (a reduction over zero candidate robots)."""
    from amber_env import swarm_v0
    from amber_loc.wrappers import get_tracker
    env = swarm_v0.parallel_env("cluttered_lab", num_robots=1, num_anchors=4, max_steps=30,
                                task="navigation")
    env.reset(seed=3)
    u = env.unwrapped
    tracker = get_tracker(kind)
    detections = 0
    while env.agents:
        frame = u.measurements()
        detections += int(frame.bearings.valid.sum())
        est = tracker.update(frame)
        assert np.isfinite(est.poses).all() and np.isfinite(est.cov).all()
        env.step({a: np.zeros(2, np.float32) for a in env.agents})
    assert detections > 0  # the case under test: clutter came
    err = np.linalg.norm(est.poses[0, 0, :2] - u.ground_truth().position[0, :2])
    assert err < 0.5


# pretraining-corpus scenes that cover the generator's corners: 2 robots; 15 robots; one
# robot, one tag, 36 anchors and a camera (the lone-robot crash); aerial, 5 tags; 16 robots
CORPUS_SCENES = (0, 1, 35, 31, 9)


@pytest.mark.parametrize("index", CORPUS_SCENES)
def test_every_tracker_runs_finite_on_generated_scenes(index):
    """EKF, PGO and AnyAmber over the first frames of generated corpus scenes (the sweep of
    session 34 found a crash this way): no exception, no non-finite pose or covariance."""
    from amber_loc.data.corpus import corpus_scene, load_corpus_config
    from amber_loc.data.generator import trajectory_seed
    from amber_loc.data.scenes import rollout
    from amber_loc.wrappers import get_tracker
    cfg = load_corpus_config("configs/data/pretrain.yaml")
    seq = rollout(corpus_scene(cfg, index), trajectory_seed(cfg.seed, index, 0), 12).sequence
    for kind in ("ekf", "pgo", "anyamber"):
        tracker = get_tracker(kind)
        for t in range(len(seq)):
            est = tracker.update(seq.frame(t))
            assert np.isfinite(est.poses).all() and np.isfinite(est.cov).all(), (kind, t)
