"""The first-frame rotation of single-tag robot-frame views (amber_loc.trackers.view_rotation)."""

from dataclasses import replace

import numpy as np
import pytest

from amber_loc.problem import to_reference
from amber_loc.trackers import PGOOptions
from amber_loc.trackers.init import _ANGLES, init_relative_poses
from amber_loc.trackers.view_rotation import FOV_MARGIN, plateau_middle, rotation_score

from helpers_sim import record


@pytest.fixture(scope="module")
def lab1():
    return record("cluttered_lab", steps=30, tags_per_robot=1, num_robots=5)


def _truth(seq, t, ref):
    g = seq.truth(t)
    world = np.column_stack([g.position, g.yaw])
    return to_reference(world, world[ref])


def test_plateau_middle_takes_the_longest_circular_run():
    assert plateau_middle(np.array([0, 1, 1, 1, 0, 1], bool)) == 2
    assert plateau_middle(np.array([1, 1, 0, 0, 1, 1], bool)) == 0  # 4, 5, 0, 1 wrap around
    assert plateau_middle(np.zeros(5, bool)) == 0 and plateau_middle(np.ones(5, bool)) == 0


def test_the_layout_carries_the_camera_calibration(lab1):
    lay = lab1.frame(0).layout
    assert lay.camera_fov_deg == 120.0 and lay.camera_range == 6.0
    assert lab1.slice(3, 9).layout.camera_fov_deg == 120.0


def test_the_true_rotation_scores_best_where_the_reference_sees_robots(lab1):
    checked = 0
    for t in range(0, 30, 3):
        f, g = lab1.frame(t), lab1.truth(t)
        for ref in np.flatnonzero((g.bearing_robot >= 0).sum(1) >= 2):
            s = rotation_score(_truth(lab1, t, int(ref)), f, int(ref), _ANGLES)
            # the truth (no reflection, no turn) is (nearly) the best candidate
            assert s[0, np.argmin(np.abs(_ANGLES))] >= s.max() - 0.5
            checked += 1
    assert checked >= 5


def test_a_reference_that_sees_no_one_puts_the_others_out_of_view(lab1):
    f = lab1.frame(0)
    blind = replace(f, bearings=replace(f.bearings, valid=np.zeros_like(f.bearings.valid),
                                        measured=np.ones_like(f.bearings.measured)))
    ref = 0
    truth = _truth(lab1, 0, ref)
    s = rotation_score(truth, blind, ref, _ANGLES)
    assert s.max() == 0.0 and s.min() < 0.0  # in-view robots cost, none is rewarded
    init = init_relative_poses(blind, ref)
    others = np.delete(init, ref, axis=0)
    near = np.hypot(others[:, 0], others[:, 1]) < 6.0 - 1.0
    az = np.degrees(np.abs(np.arctan2(others[:, 1], others[:, 0])))
    assert not np.any(near & (az < 60.0 - np.degrees(FOV_MARGIN)))
    unknown = replace(blind, layout=replace(blind.layout, camera_fov_deg=None))
    assert not rotation_score(truth, unknown, ref, _ANGLES).any()  # nothing to go on


def test_frame0_orientation_is_closer_than_the_hard_count(lab1):
    errs = {True: [], False: []}
    for t in range(0, 30, 2):
        f, g = lab1.frame(t), lab1.truth(t)
        for ref in np.flatnonzero((g.bearing_robot >= 0).sum(1) >= 2):
            truth = _truth(lab1, t, int(ref))
            for soft in errs:
                init = init_relative_poses(f, int(ref), soft=soft)
                errs[soft].append(np.sqrt(np.mean(np.sum((init[:, :2] - truth[:, :2]) ** 2, 1))))
    assert len(errs[True]) >= 10
    assert np.median(errs[True]) < 0.6 < np.median(errs[False])


def test_the_switch_is_checked():
    with pytest.raises(ValueError, match="soft_orientation"):
        PGOOptions(soft_orientation="yes")
