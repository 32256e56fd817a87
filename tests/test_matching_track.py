"""The matcher as its own filter: priors fused with the last frame's corrected poses
(amber_loc.matching.track)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from amber_loc.matching.bench import evaluate_matcher
from amber_loc.matching.data import BENCH_NOISE, prior_bearings, simulate_corpus
from amber_loc.matching.matcher import (
    DEFAULT_CHECKPOINT,
    TRACK_CHECKPOINT,
    TRACK_GATE_SIGMAS,
    HandcraftMatcher,
    NetworkMatcher,
    TruthMatcher,
    default_checkpoint,
    make_matcher,
    parse_method,
)
from amber_loc.matching.track import (
    TrackFilter,
    TrackMatcher,
    fuse_priors,
    hold_unobserved,
    inflate_by_residuals,
    rigid_align,
)
from amber_loc.problem import to_reference

from conftest import bench_prior_scene


@pytest.fixture(scope="module")
def scene():
    return bench_prior_scene(8, 525_252, 60, 5)


def _moved(poses: np.ndarray, th: float, t: tuple[float, float]) -> np.ndarray:
    c, s = np.cos(th), np.sin(th)
    out = poses.copy()
    out[:, 0] = c * poses[:, 0] - s * poses[:, 1] + t[0]
    out[:, 1] = s * poses[:, 0] + c * poses[:, 1] + t[1]
    out[:, 3] = np.angle(np.exp(1j * (poses[:, 3] + th)))
    return out


@pytest.mark.parametrize("n", [2, 3, 9])
def test_rigid_align_recovers_a_rigid_motion(n):
    rng = np.random.default_rng(n)
    src = np.c_[rng.normal(size=(n, 3)) * 3, rng.uniform(-np.pi, np.pi, n)]
    dst = _moved(src, 0.7, (1.5, -2.0))
    w = rng.uniform(0.5, 2.0, n)
    np.testing.assert_allclose(rigid_align(src, dst, w, w), dst, atol=1e-9)
    # yaw weights alone fix the rotation; positions then follow the centroid
    np.testing.assert_allclose(rigid_align(src, dst, w, np.zeros(n))[:, 3], dst[:, 3], atol=1e-9)
    np.testing.assert_array_equal(rigid_align(src, dst, np.zeros(n), np.zeros(n)), src)


def test_rigid_align_leaves_every_predicted_bearing_unchanged():
    rng = np.random.default_rng(0)
    src = np.c_[rng.normal(size=(6, 3)) * 2, rng.uniform(-np.pi, np.pi, 6)]
    dst = src + rng.normal(size=src.shape) * 0.3
    out = rigid_align(src, dst, np.ones(6), np.ones(6))
    sig = np.full(6, 0.1)
    a, _, _ = prior_bearings(src, sig, sig)
    b, _, _ = prior_bearings(out, sig, sig)
    np.testing.assert_allclose(a, b, atol=1e-9)
    # and it fits better than not moving at all
    assert np.linalg.norm(out[:, :2] - dst[:, :2]) < np.linalg.norm(src[:, :2] - dst[:, :2])


def test_fuse_priors_against_hand_computed_values_and_the_gate():
    prior = np.array([[0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.5], [2.0, 0.0, 0.0, 0.0]])
    pcov = np.tile(np.diag([0.04, 0.04, 0.04, 0.01]), (3, 1, 1))
    carried = prior.copy()
    carried[0, :2] = [0.1, -0.1]  # 0.5 sigma of the sum: fused
    carried[1, 0] = 3.0           # 2 m off: gated
    carried[2] = np.nan           # lost: the prior alone
    ccov = np.tile(np.diag([0.01, 0.01, 0.01, 0.01]), (3, 1, 1))
    out, cov, used = fuse_priors(prior, pcov, carried, ccov, gate=16.0)
    np.testing.assert_array_equal(used, [True, False, False])
    np.testing.assert_allclose(out[0, :2], [0.08, -0.08])  # 0.04 / 0.05 of the way
    np.testing.assert_allclose(cov[0, [0, 1, 3], [0, 1, 3]], [0.008, 0.008, 0.005])
    np.testing.assert_array_equal(out[1:], prior[1:])
    np.testing.assert_array_equal(cov[1:], pcov[1:])


def test_hold_unobserved_keeps_what_was_carried_to_untouched_robots(scene):
    seq, poses, cov = scene
    frame, truth = seq.frame(0), seq.truth(0)
    lab = np.where(frame.bearings.valid, truth.bearing_robot, -2)
    lab[3] = np.where(lab[3] >= 0, -1, lab[3])  # robot 3 sees nothing ...
    lab[lab == 3] = -1                           # ... and nobody sees it
    est, ecov = poses[0] + 0.01, cov * 0.5
    moved, mcov = poses[0] - 0.02, cov * 2.0
    out, ocov = hold_unobserved(frame, lab, est, ecov, moved, mcov)
    touched = np.isin(np.arange(8), np.r_[np.nonzero((lab >= 0).any(1))[0], lab[lab >= 0]])
    assert not touched[3] and touched.sum() >= 4
    np.testing.assert_array_equal(out[touched], est[touched])
    np.testing.assert_array_equal(ocov[touched], ecov[touched])
    np.testing.assert_array_equal(out[~touched], moved[~touched])
    np.testing.assert_array_equal(ocov[~touched], mcov[~touched])
    out, ocov = hold_unobserved(frame, lab, est, ecov, None, None)  # nothing carried
    assert np.isnan(out[~touched]).all() and np.isnan(ocov[~touched]).all()
    np.testing.assert_array_equal(out[touched], est[touched])


@pytest.mark.parametrize("hold", [True, False])
def test_a_robot_nobody_sees_is_not_fused_with_its_own_prior_again(scene, hold):
    """A robot outside every camera, its prior off by a constant 0.3 m (an error the frames
    share, as a tracker's estimate's): holding what bearings told of it (nothing) leaves its
    prior's variance as it is, while carrying the fused prior on would count the same prior
    every frame and the filter would trust it more and more."""
    seq, poses, cov = scene
    m = TrackMatcher(TruthMatcher(), TrackFilter(hold_unobserved=hold, visibility=False))
    prior = poses.copy()
    prior[:, 3, :2] = np.stack([seq.truth(t).position[3, :2] for t in range(len(seq))]) + 0.3
    ratio = []
    for t in range(20):
        frame, truth = seq.frame(t), seq.truth(t)
        valid = frame.bearings.valid & (truth.bearing_robot != 3)
        valid[3] = False
        frame = dataclasses.replace(frame, bearings=dataclasses.replace(frame.bearings,
                                                                        valid=valid))
        m.associate(frame, prior[t], cov, truth)
        ratio.append(m.last_prior[1][3, 0, 0] / cov[3, 0, 0])
    if hold:
        np.testing.assert_allclose(ratio, 1.0)
    else:
        assert min(ratio[5:]) < 0.6


def test_wrong_matches_inflate_what_is_carried(scene):
    seq, poses, cov = scene
    frame, truth = seq.frame(0), seq.truth(0)
    true = np.c_[truth.position, truth.yaw]
    lab = np.where(frame.bearings.valid, truth.bearing_robot, -2)
    refine = TrackMatcher(HandcraftMatcher(0.9)).refine
    right = inflate_by_residuals(frame, true, cov, lab, refine)[:, 0, 0] / cov[:, 0, 0]
    assert (right >= 1.0).all() and right.max() < 4.0  # camera noise alone: z^2 ~ chi2(1)
    wrong = lab.copy()
    obs, det = np.nonzero(lab >= 0)
    wrong[obs[0], det[0]] = (lab[obs[0], det[0]] + 1) % seq.num_robots or 1
    bad = inflate_by_residuals(frame, true, cov, wrong, refine)
    assert bad[obs[0], 0, 0] > 10 * cov[obs[0], 0, 0]


def test_track_beats_its_base_on_the_bench_prior():
    seqs = simulate_corpus([(8, 1.0, 535_353)], 60)
    base = evaluate_matcher(make_matcher("likelihood"), seqs)
    track = evaluate_matcher(make_matcher("likelihood+track"), seqs)
    assert track["f1"] > base["f1"] + 0.03


def test_shipped_small_network_under_track_beats_the_network_alone(scene):
    """The default ``+track`` network (one block) on the bench's prior: well above the
    default network without the filter (scene of 8 robots, 60 frames)."""
    seqs = [scene[0]]
    scores = {m: evaluate_matcher(make_matcher(m), seqs)["f1"]
              for m in ("tgnn-compact-win3", "tgnn-compact-win3+track")}
    assert scores["tgnn-compact-win3+track"] > max(0.97, scores["tgnn-compact-win3"] + 0.04)


def test_the_prior_frame_does_not_matter(scene):
    """In every robot's own moving frame (as the trackers' robot-frame views give priors)
    the association is the map frame's, up to the carried covariances' cross terms."""
    seq, poses, cov = scene
    world, moving = make_matcher("likelihood+track"), make_matcher("likelihood+track")
    same = total = 0
    for t in range(len(seq)):
        frame, truth = seq.frame(t), seq.truth(t)
        a = world.associate(frame, poses[t], cov, truth)
        b = moving.associate(frame, to_reference(poses[t], poses[t, 3]), cov, truth)
        same += int((a == b).sum())
        total += a.size
    assert same / total > 0.98


def test_degenerate_frames_and_restarts(scene):
    seq, poses, cov = scene
    m = make_matcher("likelihood+track")
    f0 = seq.frame(0)
    empty = dataclasses.replace(f0, bearings=dataclasses.replace(
        f0.bearings, valid=np.zeros_like(f0.bearings.valid)))
    assert (m.associate(empty, poses[0], cov) == -2).all()
    out = m.associate(seq.frame(1), poses[1], None)  # default sigmas
    assert out.shape == f0.bearings.valid.shape and out.max() < seq.num_robots
    nan = poses[2].copy()
    nan[3] = np.nan
    out = m.associate(seq.frame(2), nan, cov)
    assert np.isfinite(m._carried[1][np.arange(8) != 3]).all()
    m.associate(seq.frame(3), poses[3], cov)
    assert m.last_fused is not None and not m.last_fused[3] and m.last_fused.sum() >= 6
    fused, fcov = m.last_prior  # what the base matcher was given: the prior where not fused
    np.testing.assert_allclose(fused[3], poses[3][3], atol=1e-12)  # (yaw re-wrapped)
    assert (fcov[m.last_fused, 0, 0] < cov[m.last_fused, 0, 0]).all()
    late = dataclasses.replace(seq.frame(40), time=seq.frame(3).time + 5.0)
    m.associate(late, poses[40], cov)  # a gap: nothing carried
    assert not m.last_fused.any()
    m.reset()
    m.associate(seq.frame(0), poses[0], cov)
    assert not m.last_fused.any()


def test_method_ids_and_settings():
    assert parse_method("tgnn-compact-win3+track") == (
        "network", {"strategy": "compact", "window": 3, "track": True})
    m = make_matcher("tgnn-compact-win3+track")
    assert isinstance(m, TrackMatcher) and isinstance(m.base, NetworkMatcher)
    assert m.base.net.config.gate_sigmas == TRACK_GATE_SIGMAS  # the fused prior is tight
    assert m.base.net.config.blocks == 1 and default_checkpoint(
        "tgnn-compact-win3+track") == TRACK_CHECKPOINT  # the small network
    assert default_checkpoint("tgnn-compact-win3") == DEFAULT_CHECKPOINT
    assert default_checkpoint("likelihood+track") is None
    big = make_matcher("tgnn-compact-win3+track", checkpoint=DEFAULT_CHECKPOINT)
    assert big.base.net.config.blocks == 2
    assert make_matcher("tgnn-compact-win3+track", gate_sigmas=None).base.net.config.gate_sigmas \
        is None
    assert make_matcher("tgnn-compact-win3").net.config.gate_sigmas is None
    assert isinstance(make_matcher("handcraft@0.99+track").base, HandcraftMatcher)
    for bad in ("truth+track", "likelihood+track+track", "likelihood+joint+track",
                "likelihood+track+joint"):
        with pytest.raises(ValueError, match="is not allowed"):
            parse_method(bad)
    with pytest.raises(ValueError, match="TrackFilter.gate"):
        TrackFilter(gate=0.0)
    with pytest.raises((ValueError, TypeError), match="TrackFilter.visibility"):
        TrackFilter(visibility=1)
    with pytest.raises((ValueError, TypeError), match="TrackFilter.inflate"):
        TrackFilter(inflate=0.0)


def test_bench_prior_noise_option():
    from amber.cli import _prior_noise
    from amber_loc.matching.bench import run_matching_bench
    from amber_loc.matching.data import PriorNoise
    with pytest.raises(ValueError, match="--prior-noise='0.2' is not allowed"):
        _prior_noise("0.2")
    tight = _prior_noise("0.02,0.2")
    assert tight == PriorNoise(0.02, float(np.radians(0.2)), BENCH_NOISE.corr)
    kw = dict(methods=("handcraft@0.99",), robots=(4,), quick=True, extras=False)
    loose = run_matching_bench(**kw)
    res = run_matching_bench(**kw, noise=tight)
    assert res["settings"]["noise"]["pos_sigma"] == 0.02
    f1 = {r["dataset"]: r["f1"] for r in res["results"]}
    f1_loose = {r["dataset"]: r["f1"] for r in loose["results"]}
    assert f1["sim-cluttered"] > f1_loose["sim-cluttered"] + 0.05


@pytest.mark.parametrize("suffix", ["+track", "+joint"])
def test_tracker_views_share_one_network(suffix):
    from amber_loc.suite import scene_case
    from amber_loc.trackers.pgo import PGOOptions, PGOTracker
    seq = scene_case("lab-los", 20).test
    tr = PGOTracker(PGOOptions(association="tgnn-compact-win3" + suffix))
    tr.reset()
    for t in range(len(seq)):
        tr.update(seq.frame(t), seq.truth(t))
    weights = {id(next(m.base.net.parameters())) for m in tr._matchers.values()}
    assert len(tr._matchers) >= 2 and len(weights) == 1
