"""The visibility check of ``+track``: a detection given to a robot hidden behind a nearer one
or out of view moves to the robot the camera sees, and nothing else changes."""

import numpy as np
import pytest

from amber_loc.matching import track
from amber_loc.matching.data import simulate_corpus
from amber_loc.matching.likelihood import CameraModel, LikelihoodMatcher
from amber_loc.matching.matcher import HandcraftMatcher
from amber_loc.matching.visibility import visibility, visibility_check

from conftest import frame_seeing, poses_ahead, unit_bearings

TIGHT = np.tile(np.diag([1e-4, 1e-4, 1e-4, 1e-6]), (6, 1, 1))


@pytest.fixture(scope="module")
def seq():
    return simulate_corpus([(6, 1.0, 321)], 30)[0]


def _assoc(frame, given):
    out = np.where(frame.bearings.valid, -1, -2)
    for d, robot in enumerate(given):
        out[0, d] = robot
    return out


def test_detection_moves_to_the_robot_in_front(seq):
    frame = frame_seeing(seq, unit_bearings(0.5))
    poses = poses_ahead([[1.0, 0.0], [3.0, 0.05]])
    out = visibility_check(frame, poses, TIGHT, _assoc(frame, [2]))
    assert out[0, 0] == 1
    assert (out[1:] == _assoc(frame, [2])[1:]).all()


def test_front_robot_with_its_own_detection_keeps_it(seq):
    frame = frame_seeing(seq, unit_bearings([0.5, -0.3]))
    poses = poses_ahead([[1.0, 0.0], [3.0, 0.05]])
    given = _assoc(frame, [2, 1])
    assert (visibility_check(frame, poses, TIGHT, given) == given).all()


@pytest.mark.parametrize("xy, deg", [([[1.0, 0.0], [3.0, 1.2]], 21.8),  # not behind robot 1
                                     ([[3.0, 0.0], [1.0, 0.0]], 0.0)])  # 2 is the nearer one
def test_visible_robot_keeps_its_detection(seq, xy, deg):
    frame = frame_seeing(seq, unit_bearings(deg))
    given = _assoc(frame, [2])
    assert (visibility_check(frame, poses_ahead(xy), TIGHT, given) == given).all()


def test_detection_leaves_a_robot_out_of_view(seq):
    """Robot 1 predicted 75 deg off the axis (outside the 120 deg view) with a wide prior,
    robot 2 at 55.5 deg with a tight one: a detection at 56 deg is robot 2's. With robot 2
    far from it, robot 1 keeps it (no robot explains it better)."""
    frame = frame_seeing(seq, unit_bearings(56.0))
    a1 = np.radians(75.0)

    def poses(a2_deg):
        a2 = np.radians(a2_deg)
        return poses_ahead([[0.6 * np.cos(a1), 0.6 * np.sin(a1)],
                            [3 * np.cos(a2), 3 * np.sin(a2)]])

    cov = TIGHT.copy()
    cov[1, :2, :2] = np.eye(2) * 0.15 ** 2
    assert visibility_check(frame, poses(55.5), cov, _assoc(frame, [1]))[0, 0] == 2
    assert visibility_check(frame, poses(45.0), cov, _assoc(frame, [1]))[0, 0] == 1


def test_clutter_padding_and_broken_priors_pass_through(seq):
    frame = frame_seeing(seq, unit_bearings([0.5, 30.0]))
    poses = poses_ahead([[1.0, 0.0], [3.0, 0.05]])
    given = _assoc(frame, [-1, -1])
    assert (visibility_check(frame, poses, TIGHT, given) == given).all()
    broken = poses.copy()
    broken[0] = np.nan  # the observer's own prior: its row is left alone
    given = _assoc(frame, [2, -1])
    out = visibility_check(frame, broken, TIGHT, given)
    assert (out == given).all() and out.dtype == given.dtype


def test_visibility_matches_the_simulator_on_true_poses(seq):
    """With the true poses and a tight covariance, the predicted hiding by robots agrees
    with the camera's own visibility (boxes aside: a robot hidden only by a box is
    'shown')."""
    agree = total = 0
    cam = CameraModel(robot_radius=0.15)  # the cluttered lab's robots
    for t in range(0, 30, 3):
        truth = seq.truth(t)
        poses = np.concatenate([truth.position, truth.yaw[:, None]], 1)
        _, _, hide, shown = visibility(poses, np.tile(np.diag([1e-6] * 3 + [1e-8]), (6, 1, 1)),
                                       cam, np.radians(60.0), 6.0)
        by_robot = 1.0 - np.prod(1.0 - hide, axis=2) > 0.5
        seen = truth.visible
        agree += int((~by_robot[seen]).sum())  # a visible robot is never predicted hidden
        total += int(seen.sum())
        assert (shown[seen] > 0.5).mean() > 0.97
    assert total > 50 and agree == total


def test_repairs_swaps_behind_a_nearer_robot():
    """On a simulated scene with the true poses: truth associations stay (at least 99 %), and
    a true detection of robot l given to a robot hidden behind l goes back (at least 90 %)."""
    seq = simulate_corpus([(8, 1.0, 5150)], 40)[0]
    kept = kept_total = fixed = swaps = 0
    cov = np.tile(np.diag([4e-4, 4e-4, 1e-4, 1e-5]), (8, 1, 1))
    for t in range(40):
        frame, truth = seq.frame(t), seq.truth(t)
        poses = np.concatenate([truth.position, truth.yaw[:, None]], 1)
        lab = np.where(frame.bearings.valid, truth.bearing_robot, -2)
        out = visibility_check(frame, poses, cov, lab)
        kept += int(((out == lab) & (lab >= 0)).sum())
        kept_total += int((lab >= 0).sum())
        _, _, hide, _ = visibility(poses, cov, CameraModel(), np.radians(60.0), 6.0)
        for o, d in zip(*np.nonzero(lab >= 0), strict=True):
            front = lab[o, d]
            behind = np.nonzero((hide[o, :, front] > 0.9) & ~truth.visible[o]
                                & ~np.isin(np.arange(8), lab[o]))[0]
            if behind.size:
                bad = lab.copy()
                bad[o, d] = behind[0]
                fixed += int(visibility_check(frame, poses, cov, bad)[o, d] == front)
                swaps += 1
    assert kept_total > 200 and kept / kept_total >= 0.99
    assert swaps >= 10 and fixed / swaps >= 0.9


@pytest.mark.parametrize("base, checked", [(LikelihoodMatcher(), False),
                                           (HandcraftMatcher(0.99), True)])
def test_track_checks_only_bases_without_a_visibility_model(seq, monkeypatch, base, checked):
    calls = []
    monkeypatch.setattr(track, "visibility_check", lambda f, p, c, a: calls.append(1) or a)
    m = track.TrackMatcher(base)
    for t in range(3):
        truth = seq.truth(t)
        m.associate(seq.frame(t), np.concatenate([truth.position, truth.yaw[:, None]], 1))
    assert bool(calls) == checked
    m = track.TrackMatcher(base, track.TrackFilter(visibility=False))
    calls.clear()
    m.associate(seq.frame(0), np.zeros((6, 4)))
    assert not calls
