"""Joint pose correction and the re-association on it (amber_loc.matching.joint)."""

from __future__ import annotations

import numpy as np
import pytest

from amber_loc.matching.bench import evaluate_matcher
from amber_loc.matching.data import simulate_corpus
from amber_loc.matching.joint import JointMatcher, JointRefine, _linearize, joint_correction
from amber_loc.matching.matcher import (
    HandcraftMatcher,
    NetworkMatcher,
    make_matcher,
    parse_method,
)
from amber_loc.problem import to_reference

from conftest import bench_prior_scene


@pytest.fixture(scope="module")
def scene():
    return bench_prior_scene(8, 424_242, 30, 3)


def _true_bearing_error(poses, frame, labels) -> float:
    """Median azimuth error (deg) of the true detections' predicted bearings."""
    err = []
    for i, k in zip(*np.nonzero(labels >= 0)):
        b = to_reference(poses[labels[i, k]], poses[i])
        v = frame.bearings.vectors[i, k]
        err.append(abs(np.angle(np.exp(1j * (np.arctan2(v[1], v[0]) - np.arctan2(b[1], b[0]))))))
    return float(np.degrees(np.median(err)))


@pytest.mark.parametrize("n", [2, 3, 7])
def test_jacobian_matches_numeric(n):
    rng = np.random.default_rng(n)
    x = rng.normal(size=(n, 3)) * 2.0
    m = 12
    obs = rng.integers(0, n, m)
    tgt = (obs + rng.integers(1, n, m)) % n
    meas = rng.uniform(-np.pi, np.pi, m)
    e0, jac = _linearize(x, obs, tgt, meas)
    num = np.zeros_like(jac)
    h = 1e-6
    for c in range(3 * n):
        dx = np.zeros(3 * n)
        dx[c] = h
        ep, _ = _linearize(x + dx.reshape(n, 3), obs, tgt, meas)
        em, _ = _linearize(x - dx.reshape(n, 3), obs, tgt, meas)
        num[:, c] = -np.angle(np.exp(1j * (ep - em))) / (2 * h)  # e = meas - pred
    np.testing.assert_allclose(jac, num, atol=1e-6)


def test_true_association_tightens_predicted_bearings(scene):
    seq, poses, cov = scene
    before, after = [], []
    for t in range(0, 30, 3):
        frame, truth = seq.frame(t), seq.truth(t)
        lab = np.where(frame.bearings.valid, truth.bearing_robot, -2)
        new, new_cov = joint_correction(frame, poses[t], cov, lab)
        assert np.isfinite(new).all() and np.isfinite(new_cov).all()
        assert (new_cov[:, 0, 0] <= cov[:, 0, 0] + 1e-12).all()
        np.testing.assert_array_equal(new[:, 2], poses[t][:, 2])  # z kept
        before.append(_true_bearing_error(poses[t], frame, lab))
        after.append(_true_bearing_error(new, frame, lab))
    assert np.median(after) < np.median(before) / 3


def test_no_match_and_bad_values_change_nothing(scene):
    seq, poses, cov = scene
    frame = seq.frame(0)
    none = np.where(frame.bearings.valid, -1, -2)
    new, new_cov = joint_correction(frame, poses[0], cov, none)
    np.testing.assert_array_equal(new, poses[0])
    np.testing.assert_array_equal(new_cov, cov)
    bad = poses[0].copy()
    bad[1] = np.nan
    lab = np.where(frame.bearings.valid, seq.truth(0).bearing_robot, -2)
    bad_cov = cov.copy()
    bad_cov[2] = np.inf
    new, new_cov = joint_correction(frame, bad, bad_cov, lab)
    assert np.isfinite(np.delete(new, 1, 0)).all() and np.isfinite(new_cov[[0, 3]]).all()
    _, default_cov = joint_correction(frame, poses[0], None, lab)
    assert np.isfinite(default_cov).all()


def test_joint_matcher_beats_its_base_on_a_crowded_scene():
    seqs = simulate_corpus([(12, 1.0, 515_151)], 40)
    base = evaluate_matcher(make_matcher("likelihood"), seqs)
    joint = evaluate_matcher(make_matcher("likelihood+joint"), seqs)
    assert joint["f1"] > base["f1"] + 0.005


def test_network_window_keeps_the_corrected_frame(scene):
    seq, poses, cov = scene
    m = make_matcher("tgnn-compact-win3+joint")
    assert isinstance(m, JointMatcher) and isinstance(m.base, NetworkMatcher)
    for t in range(5):
        out = m.associate(seq.frame(t), poses[t], cov)
        assert len(m.base._hist) == min(t + 1, 3)
        assert out.shape == seq.frame(t).bearings.valid.shape
    m.reset()
    assert len(m.base._hist) == 0


def test_method_ids_and_settings():
    assert parse_method("tgnn-compact-win3+joint") == (
        "network", {"strategy": "compact", "window": 3, "joint": True})
    assert isinstance(make_matcher("handcraft@0.99+joint").base, HandcraftMatcher)
    for bad in ("truth+joint", "likelihood+joint+joint", "nope+joint"):
        with pytest.raises(ValueError, match="is not allowed"):
            parse_method(bad)
    with pytest.raises(ValueError, match="JointRefine.iterations"):
        JointRefine(iterations=0)
    with pytest.raises(ValueError, match="passes"):
        JointMatcher(HandcraftMatcher(0.99), passes=0)
