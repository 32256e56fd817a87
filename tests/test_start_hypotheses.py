"""Start hypotheses of single-tag robot-frame views (amber_loc.trackers.multistart)."""

from dataclasses import replace

import numpy as np
import pytest

from amber_loc.evaluate import frame_errors
from amber_loc.trackers import PGOOptions, PGOTracker
from amber_loc.trackers.init import _ANGLES, init_relative_poses, ranked_orientations
from amber_loc.trackers.multistart import applies

from helpers_sim import record


@pytest.fixture(scope="module")
def lab_seq():
    return record("cluttered_lab", steps=45, seed=2)


def _gap(a, b):
    return abs(float(np.angle(np.exp(1j * (_ANGLES[a] - _ANGLES[b])))))


def test_ranked_orientations_take_distinct_modes_best_first():
    a = _ANGLES.size
    score = np.zeros((2, a))
    score[0, 10:13] = 5.0  # best: a plateau of three, middle index 11
    score[1, 60] = 4.0
    score[0, 14] = 4.5  # close to the best (< 30 deg): not a separate mode
    score[0, 90] = 3.0
    picks = ranked_orientations(score, 4)
    assert picks[0] == (0, 11)
    assert picks[1] == (1, 60)
    assert picks[2][0] == 0 and _gap(picks[2][1], 11) >= np.radians(30.0)
    assert score[picks[2]] == 3.0
    for f in (0, 1):  # modes of one reflection are at least 30 deg apart
        ks = [k for g, k in picks if g == f]
        assert all(_gap(i, j) >= np.radians(30.0) - 1e-9 for i in ks for j in ks if i != j)


def test_ranked_orientations_of_a_flat_score_keep_mirror_and_turn_the_mds_layout():
    picks = ranked_orientations(np.ones((2, _ANGLES.size)), 6)
    assert picks[0] == (-1, 0)
    assert picks[1][0] == 1 and abs(_ANGLES[picks[1][1]]) < 1e-9
    assert picks[2][0] == 0 and abs(abs(_ANGLES[picks[2][1]]) - np.pi) < 1e-9
    assert picks[3][0] == 1 and picks[4] == picks[5] == picks[3]  # fewer modes: the last again


def test_ranked_orientations_repeat_the_last_when_modes_run_out():
    score = np.zeros((2, _ANGLES.size))
    score[0] = 1.0 + np.cos(_ANGLES)  # one broad mode per reflection
    score[1] = 1.0 + 0.5 * np.cos(_ANGLES)
    picks = ranked_orientations(score, 30)
    assert picks[0] == (0, int(np.argmin(np.abs(_ANGLES))))
    modes = len(set(picks))  # at most 12 per reflection at 30 deg apart (greedy: fewer)
    assert 12 <= modes <= 24, modes
    assert len(set(picks[:modes])) == modes and set(picks[modes:]) == {picks[modes - 1]}


def test_ranked_starts_are_rotations_or_reflections_of_one_layout(lab_seq):
    frame = lab_seq.frame(0)
    best = init_relative_poses(frame, 0)
    others = [init_relative_poses(frame, 0, rank=r) for r in range(1, 4)]

    def dists(p):
        return np.linalg.norm(p[:, None, :2] - p[None, :, :2], axis=-1)

    for p in others:
        np.testing.assert_allclose(dists(p), dists(best), atol=1e-9)
        np.testing.assert_allclose(p[0], 0.0, atol=1e-12)
    assert min(np.abs(p[:, :2] - best[:, :2]).max() for p in others) > 0.1


def test_adopting_every_view_makes_a_tracker_continue_as_the_other(lab_seq):
    opts = PGOOptions(start_hypotheses=1)
    a, b = PGOTracker(opts), PGOTracker(replace(opts, start_rank=2))
    for t in range(10):
        a.update(lab_seq.frame(t))
        b.update(lab_seq.frame(t))
    assert np.abs(a.poses - b.poses).max() > 0.1  # different starts
    twin = PGOTracker(replace(opts, start_rank=2))
    for t in range(10):
        twin.update(lab_seq.frame(t))
    for v in range(a.refs.size):
        a.adopt_view(b, v)
    for t in range(10, 20):
        ea, et = a.update(lab_seq.frame(t)), twin.update(lab_seq.frame(t))
        np.testing.assert_allclose(ea.poses, et.poses, atol=1e-9)
        np.testing.assert_allclose(ea.cov, et.cov, atol=1e-9)


def test_adopt_view_refuses_a_tracker_of_other_views(lab_seq):
    a, b = PGOTracker(), PGOTracker()
    a.update(lab_seq.frame(0))
    with pytest.raises(ValueError, match="same frames"):
        a.adopt_view(b, 0)


def test_hypotheses_run_for_start_frames_then_collapse(lab_seq):
    tr = PGOTracker(PGOOptions(start_hypotheses=4, start_frames=8))
    infos = [tr.update(lab_seq.frame(t)).info for t in range(12)]
    assert all(i["start_hypotheses"] == 4 for i in infos[:8])
    assert all(len(i["start_chosen"]) == tr.refs.size for i in infos[:8])
    assert all(0 <= h < 4 for i in infos[:8] for h in i["start_chosen"])
    assert not any("start_hypotheses" in i for i in infos[8:])
    assert not tr._starts.active
    late = replace(lab_seq.frame(12), time=lab_seq.frame(11).time + 10 * tr.opt.reinit_gap)
    assert tr.update(late).info["start_hypotheses"] == 4  # a gap starts them again


def test_estimates_are_the_reported_hypotheses_and_finite(lab_seq):
    tr = PGOTracker(PGOOptions(start_hypotheses=3, start_frames=50))
    for t in range(15):
        est = tr.update(lab_seq.frame(t))
        assert np.isfinite(est.poses).all() and np.isfinite(est.cov).all()
        members = [tr, *tr._starts.siblings]
        for v, h in enumerate(est.info["start_chosen"]):
            np.testing.assert_allclose(est.poses[v], members[h].poses[v], atol=1e-12)


def test_hypotheses_only_where_the_start_is_ambiguous(lab_seq):
    frame = lab_seq.frame(0)
    assert applies(frame, "nearest")
    assert not applies(frame, "truth") and not applies(frame, "none")
    anchored = record("open_field", steps=2, num_robots=3, num_anchors=4, tags_per_robot=1,
                      task="formation")
    two_tags = record("open_field", steps=2, num_robots=3, num_anchors=0, tags_per_robot=2,
                      task="formation")
    single = record("open_field", steps=2, num_robots=1, num_anchors=4, tags_per_robot=1)
    for seq in (anchored, two_tags, single):
        assert not applies(seq.frame(0), "nearest")
        assert "start_hypotheses" not in PGOTracker().update(seq.frame(0)).info
    truth = PGOTracker(PGOOptions(association="truth"))
    assert "start_hypotheses" not in truth.update(frame, lab_seq.truth(0)).info


@pytest.mark.parametrize("field, value", [("start_hypotheses", 0), ("start_hypotheses", 9),
                                          ("start_rank", 8), ("start_rank", -1),
                                          ("start_frames", 0), ("start_weight", -1.0),
                                          ("start_weight", float("nan"))])
def test_start_options_are_validated(field, value):
    with pytest.raises(ValueError, match=field):
        PGOOptions(**{field: value})


def test_start_hypotheses_lower_the_lab_start_error():
    """Lab-los test trajectory, first 40 frames (measured 1.68 m with one start, 1.19 m with 6)."""
    from amber_loc.suite import calibrate, scene_case
    case = scene_case("lab-los", 40)
    bias = calibrate(case.finetune).bias
    rmse = {}
    for h in (1, 6):
        tr = PGOTracker(PGOOptions(bias=bias, start_hypotheses=h))
        est = [tr.update(case.test.frame(t), case.test.truth(t)) for t in range(len(case.test))]
        rmse[h] = frame_errors(est, case.test).rmse
    assert rmse[6] < 0.8 * rmse[1], rmse


def test_update_many_runs_start_hypotheses_like_one_by_one(lab_seq, torch_one_thread):
    import torch

    from amber_loc.model import AnyAmberModel
    from amber_loc.trackers import AnyAmberOptions, AnyAmberTracker, update_many
    torch.manual_seed(0)
    model = AnyAmberModel()
    opt = AnyAmberOptions(pgo=PGOOptions(start_hypotheses=3, start_frames=6))
    seqs = [lab_seq, lab_seq.slice(3)]
    single = [AnyAmberTracker(model, opt) for _ in seqs]
    batched = [AnyAmberTracker(model, opt) for _ in seqs]
    for t in range(10):
        frames = [s.frame(t) for s in seqs]
        want = [tr.update(f) for tr, f in zip(single, frames)]
        for w, g in zip(want, update_many(batched, frames)):
            np.testing.assert_allclose(g.poses, w.poses, atol=1e-6)
            assert ("start_hypotheses" in g.info) == (t < 6)


def test_associate_nearest_of_one_observer_is_its_row(lab_seq):
    """``observer=`` (the hypotheses' score asks for the reference's row only) computes the
    same row as the full association, on true and on perturbed poses."""
    from amber_loc.trackers.pgo import associate_nearest
    rng = np.random.default_rng(0)
    for t in range(0, 45, 5):
        frame, truth = lab_seq.frame(t), lab_seq.truth(t)
        poses = np.column_stack([truth.position, truth.yaw])
        for p in (poses, poses + rng.normal(0.0, 0.2, poses.shape)):
            full = associate_nearest(frame, p, 0.99)
            for o in range(full.shape[0]):
                np.testing.assert_array_equal(associate_nearest(frame, p, 0.99, observer=o),
                                              full[o])
