"""The likelihood matcher: exact assignment, field of view and occlusion, the observer's own
pose correction, the matcher contract on degenerate frames, and F1 on a cluttered scene."""

from dataclasses import replace
from itertools import permutations

import numpy as np
import pytest

from amber_env.measurements import BearingMeasurements
from amber_loc.matching.bench import evaluate_matcher
from amber_loc.matching.data import PriorNoise, simulate_corpus
from amber_loc.matching.likelihood import CameraModel, LikelihoodMatcher, assign_scores
from amber_loc.matching.matcher import make_matcher
from amber_loc.trackers.pgo import PGOOptions, PGOTracker

from conftest import frame_seeing, poses_ahead, unit_bearings


@pytest.fixture(scope="module")
def seq():
    return simulate_corpus([(6, 1.0, 321)], 30)[0]


def _brute(score):
    """Best sum of a partial one-to-one matching of a small (R, K) matrix, by enumeration."""
    r, k = score.shape
    best = 0.0
    for perm in permutations(range(k + r), r):  # row i -> column perm[i] (>= k: unmatched)
        best = max(best, sum(score[i, c] for i, c in enumerate(perm) if c < k))
    return best


@pytest.mark.parametrize("shape", [(1, 1), (2, 3), (3, 2), (3, 3)])
def test_assignment_is_optimal(shape):
    rng = np.random.default_rng(sum(shape))
    for _ in range(20):
        score = rng.normal(0.0, 2.0, shape)
        rows, cols = assign_scores(score)
        assert len(set(rows)) == rows.size and len(set(cols)) == cols.size
        assert (score[rows, cols] > 0).all()
        assert np.isclose(score[rows, cols].sum(), _brute(score))


def test_nearer_robot_hides_the_one_behind(seq):
    """One detection straight ahead, robot 1 at 1 m and robot 2 at 3 m on the same line: the
    far one has the sharper likelihood, but it is hidden; with occlusion off it takes it."""
    frame = frame_seeing(seq, unit_bearings(0.5))
    poses = poses_ahead([[1.0, 0.0], [3.0, 0.0]])
    cov = np.tile(np.diag([0.01, 0.01, 0.001, 3e-4]), (6, 1, 1))
    assert LikelihoodMatcher().associate(frame, poses, cov)[0, 0] == 1
    blind = LikelihoodMatcher(CameraModel(robot_radius=0.0))
    assert blind.associate(frame, poses, cov)[0, 0] == 2


def test_field_of_view_and_range(seq):
    frame = frame_seeing(seq, unit_bearings(58.0))
    cov = np.tile(np.diag([1e-4, 1e-4, 1e-4, 1e-6]), (6, 1, 1))
    inside = poses_ahead([[np.cos(np.radians(58)) * 2, np.sin(np.radians(58)) * 2]])
    assert LikelihoodMatcher().associate(frame, inside, cov)[0, 0] == 1
    far = poses_ahead([[np.cos(np.radians(58)) * 9, np.sin(np.radians(58)) * 9]])  # beyond 6 m
    assert LikelihoodMatcher().associate(frame, far, cov)[0, 0] == -1


def test_observer_correction_undoes_a_common_yaw_error(seq):
    """Robots at 0, 30, 50 and 54 deg, 3 m away; the one at 54 is not seen; the observer's yaw
    prior is 4 deg off. Without the correction the detection at 50 goes to the robot predicted
    there (the one at 54); the two others' residuals give the yaw error and put it right."""
    az = np.array([0.0, 30.0, 50.0, 54.0])
    xy = 3.0 * np.stack([np.cos(np.radians(az)), np.sin(np.radians(az))], 1)
    frame = frame_seeing(seq, unit_bearings(az[:3]))
    poses = poses_ahead(xy)
    poses[0, 3] = np.radians(4.0)
    cov = np.tile(np.diag([0.05 ** 2, 0.05 ** 2, 1e-4, np.radians(4.0) ** 2]), (6, 1, 1))
    fixed = LikelihoodMatcher(refine=2).associate(frame, poses, cov)[0, :3]
    raw = LikelihoodMatcher(refine=0).associate(frame, poses, cov)[0, :3]
    assert np.array_equal(fixed, [1, 2, 3]) and np.array_equal(raw, [1, 2, 4])


def test_contract_degenerate_frames_and_permutation(seq):
    frame, truth = seq.frame(10), seq.truth(10)
    poses = np.concatenate([truth.position, truth.yaw[:, None]], 1)
    m = make_matcher("likelihood")
    assert isinstance(m, LikelihoodMatcher) and "planar=True" in repr(m)
    out = m.associate(frame, poses)
    b = frame.bearings
    assert out.dtype == np.int64 and np.array_equal(out == -2, ~b.valid)
    assert ((out >= 0) == (m.last_scores > 0)).all() and (m.last_scores <= 1).all()
    perm = np.random.default_rng(0).permutation(b.valid.shape[1])
    shuffled = replace(frame, bearings=BearingMeasurements(b.vectors[:, perm], b.valid[:, perm],
                                                           b.measured))
    assert np.array_equal(m.associate(shuffled, poses), out[:, perm])
    none = replace(frame, bearings=BearingMeasurements(np.zeros_like(b.vectors),
                                                       np.zeros_like(b.valid), b.measured))
    assert (m.associate(none, poses) == -2).all()
    up = np.zeros_like(b.vectors)
    up[..., 2] = 1.0  # straight up: no robot is there
    clutter = replace(frame, bearings=BearingMeasurements(up, np.ones_like(b.valid), b.measured))
    assert (m.associate(clutter, poses) == -1).all()
    one = replace(frame, bearings=BearingMeasurements(b.vectors[:1], b.valid[:1], b.measured[:1]))
    assert (m.associate(one, poses[:1]) == np.where(b.valid[:1], -1, -2)).all()
    bad = poses.copy()
    bad[2] = np.nan
    cov = np.tile(np.eye(4), (6, 1, 1))
    cov[3] = np.inf
    res = m.associate(frame, bad, cov)
    assert not (res == 2).any() and np.isfinite(m.last_scores).all()


@pytest.mark.parametrize("field,value", [("fov_deg", 0.0), ("detect_prob", 1.0),
                                         ("clutter_rate", -1.0), ("noise_deg", True)])
def test_bad_camera_model_raises(field, value):
    with pytest.raises(ValueError, match=f"CameraModel.{field}="):
        CameraModel(**{field: value})
    with pytest.raises(TypeError, match="planar"):
        LikelihoodMatcher(planar=1)
    with pytest.raises(ValueError, match="refine"):
        LikelihoodMatcher(refine=-1)


def test_beats_handcraft_and_network_on_cluttered_scene():
    seqs = simulate_corpus([(8, 1.0, 4243)], 40)
    noise = PriorNoise(0.1, np.radians(1.0), 0.9)
    hand = evaluate_matcher(make_matcher("handcraft@0.99"), seqs, noise)
    net = evaluate_matcher(make_matcher("gnn-win1"), seqs, noise)
    like = evaluate_matcher(make_matcher("likelihood"), seqs, noise)
    assert like["f1"] > hand["f1"] + 0.1 and like["f1"] > net["f1"]


def test_pgo_tracker_runs_with_it(seq):
    tr = PGOTracker(PGOOptions(association="likelihood"))
    tr.reset()
    for t in range(8):
        est = tr.update(seq.frame(t))
        assert np.isfinite(est.poses).all() and est.info["association"] == "likelihood"
