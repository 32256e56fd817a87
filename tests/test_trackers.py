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
