"""The AnyAmber tracker: stages, robustness, gradients through RPGO, checkpoints, fine-tuning."""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from amber_loc.evaluate import frame_errors, run_tracker
from amber_loc.model import AnyAmberModel, sensor_table
from amber_loc.trackers.anyamber import ABLATIONS, AnyAmberOptions, AnyAmberTracker, egat_forward
from amber_loc.train.finetune import (
    FinetuneConfig,
    finetune,
    pose_losses,
    record_problems,
    rpgo_differentiable,
)

from helpers_sim import perturb_frame, record


@pytest.fixture(scope="module")
def seq():
    return record("open_field", steps=40, seed=3, num_robots=3, num_anchors=0, task="formation",
                  tags_per_robot=2)


@pytest.fixture(scope="module")
def anchored():
    return record("open_field", steps=40, seed=4, num_robots=2, num_anchors=4,
                  tags_per_robot=1)


@pytest.fixture()
def model():
    torch.manual_seed(0)
    return AnyAmberModel()


def _finite(est):
    return (np.isfinite(est.poses).all() and np.isfinite(est.cov).all()
            and est.poses.shape[:2] == est.valid.shape)


@pytest.mark.parametrize("stages", sorted(ABLATIONS))
def test_every_stage_combination_tracks(torch_one_thread, seq, model, stages):
    tr = AnyAmberTracker(model, AnyAmberOptions(**ABLATIONS[stages]))
    est = run_tracker(tr, seq)
    assert all(_finite(e) for e in est)
    assert est[-1].poses.shape == (3, 3, 4)  # every robot is a view
    assert est[-1].info["stages"] == AnyAmberOptions(**ABLATIONS[stages]).stages
    assert frame_errors(est, seq).rmse < 5.0


def test_map_frame_with_anchors(torch_one_thread, anchored, model):
    est = run_tracker(AnyAmberTracker(model), anchored)
    assert est[-1].refs.tolist() == [-1]
    assert all(_finite(e) for e in est)


def test_bad_options_name_the_field():
    with pytest.raises(ValueError, match="cpgo_iterations"):
        AnyAmberOptions(cpgo_iterations=0)
    with pytest.raises(ValueError, match="at least one"):
        AnyAmberOptions(cpgo=False, egat=False, rpgo=False)
    with pytest.raises(ValueError, match="egat_var_floor"):
        AnyAmberOptions(egat_var_floor=-1.0)


def _blank(frame):
    r, b = frame.ranges, frame.bearings
    return replace(frame, ranges=replace(r, valid=np.zeros_like(r.valid)),
                   bearings=replace(b, valid=np.zeros_like(b.valid)))


@pytest.mark.parametrize("data", ["seq", "anchored"])
def test_no_nan_for_degenerate_frames(torch_one_thread, data, model, request):
    """Robot-frame views (no anchors) and map-frame views (the fused RPGO prior)."""
    seq = request.getfixturevalue(data)
    rng = np.random.default_rng(0)
    tr = AnyAmberTracker(model)
    tr.reset()
    for t in range(len(seq)):
        f = seq.frame(t)
        kind = t % 4
        if kind == 1:
            f = _blank(f)  # no range, no bearing
        elif kind == 2:  # exactly one range
            keep = np.zeros_like(f.ranges.valid)
            keep[np.flatnonzero(f.ranges.valid)[:1]] = True
            f = replace(f, ranges=replace(f.ranges, valid=keep))
        elif kind == 3:  # "all NLOS": every range 2-4 m too long, plus garbage values
            f = perturb_frame(replace(f, ranges=replace(
                f.ranges, value=f.ranges.value + rng.uniform(2, 4, f.ranges.value.size))), rng)
        assert _finite(tr.update(f))


def test_recovers_after_two_second_blackout(torch_one_thread, model):
    seq = record("open_field", steps=90, seed=5, num_robots=3, num_anchors=0, task="formation",
                 tags_per_robot=2)
    tr = AnyAmberTracker(model)
    tr.reset()
    est = []
    for t in range(len(seq)):
        f = seq.frame(t)
        est.append(tr.update(_blank(f) if 30 <= t < 50 else f))  # dt 0.1 s: 2 s blackout
    err = frame_errors(est, seq).per_frame_rmse
    before, after = np.median(err[20:30]), np.median(err[75:])
    assert np.isfinite(err).all()
    assert after < 2.0 * before + 0.3, (before, after)


def test_gradients_reach_egat_covariance_heads_through_rpgo(torch_one_thread, seq, model):
    tr = AnyAmberTracker(model, replace(AnyAmberOptions(), pgo=replace(
        AnyAmberOptions().pgo, association="truth")))
    problems = record_problems(tr, seq.slice(0, 6))[:6]
    poses, var = egat_forward(model, problems)
    x = rpgo_differentiable(tr, problems, poses, var, iterations=2)
    truth = torch.stack([torch.as_tensor(p.truth) for p in problems])
    loss = ((x - truth) ** 2).sum()
    loss.backward()
    g = [p.grad for p in model.egat.base_var.parameters()]
    assert all(gi is not None for gi in g)
    assert sum(float(gi.abs().sum()) for gi in g) > 0


def test_pose_losses_hand_computed():
    pose = torch.tensor([[[1.0, 2.0, 0.0, math.pi - 0.1]]])
    truth = torch.tensor([[[0.0, 0.0, 0.0, -math.pi + 0.1]]])
    var = torch.tensor([[[1.0, 4.0, 1.0, 0.5]]])
    mask = torch.tensor([[[True, True, False, True]]])
    mse, ml = pose_losses(pose, var, truth, mask, logdet=0.04)
    e2 = torch.tensor([1.0, 4.0, 0.04])  # yaw error wraps to -0.2
    assert mse.item() == pytest.approx(float(e2.mean()), rel=1e-5)
    v = torch.tensor([1.0, 4.0, 0.5])
    want = float((0.04 * torch.log(v) + e2 / v).mean())
    assert ml.item() == pytest.approx(want, rel=1e-5)


def test_checkpoint_round_trip_and_mismatch(tmp_path, seq, model):
    path = model.save(tmp_path / "m.pt", note="test")
    back = AnyAmberModel.from_checkpoint(path)
    for a, b in zip(model.state_dict().values(), back.state_dict().values()):
        assert torch.equal(a, b)
    assert back.train_info["note"] == "test"
    tuned = AnyAmberModel()
    tuned.range_filter.set_sensor_embeddings(True)
    tuned.sensor_table = sensor_table(seq.layout)
    p2 = tuned.save(tmp_path / "tuned.pt")
    other = record("open_field", steps=2, seed=0, num_robots=4, num_anchors=0, task="formation",
                   tags_per_robot=2)
    tr = AnyAmberTracker(AnyAmberModel.from_checkpoint(p2))
    tr.reset()
    with pytest.raises(ValueError, match="num_robots: checkpoint 3 vs frame 4"):
        tr.update(other.frame(0))
    ckpt = torch.load(path, weights_only=False)
    ckpt["version"] = 99
    torch.save(ckpt, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="version 99"):
        AnyAmberModel.from_checkpoint(tmp_path / "old.pt")
    with pytest.raises(ValueError, match="does not exist"):
        AnyAmberModel.from_checkpoint(tmp_path / "missing.pt")


def test_tiny_finetune_lowers_rmse(torch_one_thread):
    kw = dict(num_robots=3, num_anchors=4, tags_per_robot=1)
    train = record("open_field", steps=60, seed=11, **kw)
    test = record("open_field", steps=60, seed=12, **kw)
    torch.manual_seed(1)
    m = AnyAmberModel()
    with torch.no_grad():  # a deliberately bad start: EGAT moves every robot by ~0.6 m
        m.egat.base_delta[-1].bias.copy_(torch.tensor([0.5, -0.4, 0.0, 0.1]))
    opts = AnyAmberOptions(gru=False, rpgo=False, egat_gate=None)  # EGAT itself, ungated
    before = frame_errors(run_tracker(AnyAmberTracker(m, opts), test), test).rmse
    cfg = FinetuneConfig(range_steps=0, rounds=1, epochs=12, batch_problems=8, lr=1e-2)
    info = finetune(m, train, opts, cfg, log=lambda s: None)
    after = frame_errors(run_tracker(AnyAmberTracker(m, opts), test), test).rmse
    losses = info["egat_mse"][0]
    assert losses[-1] < 0.5 * losses[0], losses
    assert after < 0.9 * before, (before, after)


def test_update_many_equals_one_by_one(torch_one_thread, seq, anchored, model):
    from amber_loc.trackers import update_many
    seqs = [seq, seq.slice(5), seq.slice(10)]
    single = [AnyAmberTracker(model) for _ in seqs]
    batched = [AnyAmberTracker(model, single[0].aopt) for _ in seqs]
    for tr in single + batched:
        tr.reset()
    for t in range(20):
        frames = [s.frame(t) for s in seqs]
        want = [tr.update(f) for tr, f in zip(single, frames)]
        got = update_many(batched, frames)
        for w, g in zip(want, got):
            np.testing.assert_allclose(g.poses, w.poses, atol=1e-6)
            np.testing.assert_allclose(g.cov, w.cov, atol=1e-6, rtol=1e-5)


def test_online_finetune_through_the_wrapper(torch_one_thread):
    """The wrapper's online fine-tuning hook reaches AnyAmber and lowers its error."""
    from amber_env import swarm_v0
    from amber_loc.wrappers import LocalizationWrapper
    torch.manual_seed(2)
    m = AnyAmberModel()
    with torch.no_grad():  # a bad start that fine-tuning can fix
        m.egat.base_delta[-1].bias.copy_(torch.tensor([0.5, -0.4, 0.0, 0.0]))
    tr = AnyAmberTracker(m, AnyAmberOptions(gru=False, rpgo=False, egat_gate=None))
    env = LocalizationWrapper(swarm_v0.parallel_env("open_field", num_robots=3, num_anchors=4,
                                                    tags_per_robot=1, max_steps=80),
                              tracker=tr, finetune_every=10, buffer_size=40)
    env.reset(seed=0)
    while env.agents:
        env.step({a: np.zeros(env.action_space(a).shape, np.float32) for a in env.agents})
    log = env.finetune_log
    assert len(log) >= 6 and all(np.isfinite(r["rmse_m"]) for r in log)
    assert np.mean([r["rmse_m"] for r in log[-2:]]) < 0.8 * log[0]["rmse_m"], log


def test_matcher_is_fine_tuned_saved_and_used(torch_one_thread, tmp_path):
    """A model can carry the matching network: fine-tuning lowers its match loss, the checkpoint
    keeps it, and a tracker with a network association uses it."""
    seq = record("cluttered_lab", steps=40, seed=6, num_robots=4, tags_per_robot=2)
    m = AnyAmberModel().attach_matcher()
    before = {k: v.clone() for k, v in m.matcher.state_dict().items()}
    cfg = FinetuneConfig(range_steps=0, rounds=0, matcher_steps=30)
    info = finetune(m, seq, AnyAmberOptions(gru=False), cfg, log=lambda s: None)
    assert info["matcher"]["steps"] == 30
    assert info["matcher"]["loss_last"] < info["matcher"]["loss_first"]
    back = AnyAmberModel.from_checkpoint(m.save(tmp_path / "m.pt"))
    for k, v in back.matcher.state_dict().items():
        assert torch.equal(v, m.matcher.state_dict()[k])
    assert any(not torch.equal(v, before[k]) for k, v in back.matcher.state_dict().items())
    opts = replace(AnyAmberOptions(gru=False), pgo=replace(AnyAmberOptions().pgo,
                                                           association="tgnn-compact-win3"))
    tr = AnyAmberTracker(back, opts)
    est = run_tracker(tr, seq.slice(0, 5))
    assert all(_finite(e) for e in est)
    assert tr._matchers and all(mt.net.state_dict().keys() == back.matcher.state_dict().keys()
                                for mt in tr._matchers.values())
    assert any(p is q for p, q in zip(next(iter(tr._matchers.values())).net.parameters(),
                                      back.matcher.parameters()))


def test_egat_output_is_taken_only_on_observable_coordinates(anchored):
    """A single-tag robot that sees no one has no observable heading: RPGO's prior keeps the
    input heading and its variance there, and takes EGAT's value elsewhere (floored variance)."""
    from amber_loc.problem import REF_MAP, build_problem
    from amber_loc.trackers.anyamber import keep_unobservable
    frame, truth = anchored.frame(5), anchored.truth(5)
    prior = np.column_stack([truth.position, truth.yaw])
    cov = np.tile(np.diag([0.04, 0.04, 0.04, 0.3]), (prior.shape[0], 1, 1))
    prob = build_problem(frame, ref=REF_MAP, association=None, prior=prior, prior_cov=cov)
    obs = prob.observable.astype(bool)
    assert not obs[:, 3].all() and obs[:, :2].all()  # single tag, no association: yaw unseen
    pose = prob.prior + 0.5
    var = np.full_like(pose, 1e-6)
    new, new_cov = keep_unobservable(prob, pose, var, floor=1e-3)
    var_out = np.diagonal(new_cov, axis1=1, axis2=2)
    np.testing.assert_allclose(new[obs], pose[obs])
    np.testing.assert_allclose(new[~obs], prob.prior[~obs])
    np.testing.assert_allclose(var_out[obs], 1e-3)
    np.testing.assert_allclose(var_out[~obs], np.diagonal(prob.prior_cov, axis1=1,
                                                          axis2=2)[~obs])


def test_egat_gate_keeps_the_input_of_robots_corrected_beyond_the_gate(anchored):
    """``gate``: a robot whose EGAT correction exceeds gate x its input sigma on an observed
    coordinate keeps its whole input pose and variance; robots within the gate take EGAT's."""
    from amber_loc.problem import REF_MAP, build_problem
    from amber_loc.trackers.anyamber import keep_unobservable
    frame, truth = anchored.frame(5), anchored.truth(5)
    prior = np.column_stack([truth.position, truth.yaw])
    cov = np.tile(np.diag([0.04, 0.04, 0.04, 0.3]), (prior.shape[0], 1, 1))
    prob = build_problem(frame, ref=REF_MAP, association=None, prior=prior, prior_cov=cov)
    pose = prob.prior.copy()
    pose[:, 0] += 0.1  # half a sigma (0.2 m)
    pose[0, 1] += 0.5  # 2.5 sigma on robot 0
    var = np.full_like(pose, 1e-6)
    new, new_cov = keep_unobservable(prob, pose, var, floor=1e-3, gate=1.0)
    np.testing.assert_allclose(new[0], prob.prior[0])
    np.testing.assert_allclose(np.diag(new_cov[0]), np.diag(prob.prior_cov[0]))
    np.testing.assert_allclose(new[1:, 0], pose[1:, 0])
    ungated, _ = keep_unobservable(prob, pose, var, floor=1e-3, gate=None)
    np.testing.assert_allclose(ungated[0, :2], pose[0, :2])
    with pytest.raises(ValueError, match="egat_gate"):
        AnyAmberOptions(egat_gate=0.0)


def test_fused_prior_equals_the_kalman_update(anchored):
    """``fuse_prior`` (information form) against the Kalman update of the propagated prior
    N(mu, P) (correlated) by EGAT's taken coordinates as a measurement z = H x + N(0, R):
    mu + K (z - H mu), (I - K H) P with K = P H^T (H P H^T + R)^-1; an untaken coordinate
    keeps the prior, a very uncertain EGAT leaves it unchanged."""
    from amber_loc.problem import REF_MAP, build_problem
    from amber_loc.trackers.anyamber import egat_taken, fuse_prior
    frame, truth = anchored.frame(5), anchored.truth(5)
    mu = np.column_stack([truth.position, truth.yaw])
    rng = np.random.default_rng(0)
    a = rng.normal(size=(mu.shape[0], 4, 4)) * 0.1
    cov = a @ np.swapaxes(a, 1, 2) + np.diag([0.2, 0.2, 0.2, 0.3])
    prob = build_problem(frame, ref=REF_MAP, association=None, prior=mu, prior_cov=cov)
    pose = prob.prior + rng.normal(size=mu.shape) * 0.2
    var = rng.uniform(0.01, 0.1, size=mu.shape)
    mean, fused = fuse_prior(prob, prob, pose, var, floor=1e-3)
    taken = egat_taken(prob, pose)
    assert taken.any() and not taken.all()  # single tag, no association: yaw unseen
    for b in range(mu.shape[0]):
        h = np.eye(4)[taken[b]]
        p = prob.prior_cov[b]
        k = p @ h.T @ np.linalg.inv(h @ p @ h.T + np.diag(var[b][taken[b]]))
        np.testing.assert_allclose(mean[b], prob.prior[b] + k @ (pose[b] - prob.prior[b])[taken[b]],
                                   atol=1e-6)
        np.testing.assert_allclose(fused[b], (np.eye(4) - k @ h) @ p, atol=1e-6)
    loose, loose_cov = fuse_prior(prob, prob, pose, np.full_like(var, 1e9), floor=1e-3)
    np.testing.assert_allclose(loose, prob.prior, atol=1e-6)
    np.testing.assert_allclose(loose_cov, prob.prior_cov, atol=1e-6)


def test_fused_prior_skips_less_certain_coordinates_and_gated_robots(anchored):
    """EGAT is fused only where its variance is below the prior's, and a robot whose EGAT
    output lies far outside the innovation covariance is not fused at all."""
    from amber_loc.problem import REF_MAP, build_problem
    from amber_loc.trackers.anyamber import fuse_prior
    frame, truth = anchored.frame(5), anchored.truth(5)
    mu = np.column_stack([truth.position, truth.yaw])
    cov = np.tile(np.diag([0.04, 0.04, 0.04, 0.3]), (mu.shape[0], 1, 1))
    prob = build_problem(frame, ref=REF_MAP, association=None, prior=mu, prior_cov=cov)
    pose = prob.prior + 0.1
    var = np.tile([0.01, 0.09, 0.01, 0.01], (mu.shape[0], 1))  # y: less certain than prior
    mean, _ = fuse_prior(prob, prob, pose, var, floor=1e-3)
    np.testing.assert_allclose(mean[:, 1], prob.prior[:, 1])  # y untouched
    np.testing.assert_allclose(mean[:, 0], prob.prior[:, 0] + 0.1 * 0.04 / 0.05)
    far = pose.copy()
    far[0, :3] += 2.0  # 2 m with 0.1 m sigmas on both sides
    mean, _ = fuse_prior(prob, prob, far, var, floor=1e-3)
    np.testing.assert_allclose(mean[0], prob.prior[0])
    np.testing.assert_allclose(mean[1:, 0], prob.prior[1:, 0] + 0.08)


def test_map_fused_fuses_in_map_views_only(torch_one_thread, seq, anchored, model):
    """``rpgo_prior="map-fused"`` tracks exactly as ``"egat"`` on robot-frame views (no
    anchors) and as ``"fused"`` on map-frame views, and the two differ there."""
    def run(data, mode):
        t = AnyAmberTracker(model, AnyAmberOptions(rpgo_prior=mode))
        return np.stack([t.update(data.frame(k)).poses for k in range(15)])
    np.testing.assert_allclose(run(seq, "map-fused"), run(seq, "egat"), atol=1e-9)
    fused = run(anchored, "fused")
    np.testing.assert_allclose(run(anchored, "map-fused"), fused, atol=1e-9)
    assert np.abs(fused - run(anchored, "egat")).max() > 1e-4
    with pytest.raises(ValueError, match="rpgo_prior"):
        AnyAmberOptions(rpgo_prior="both")


def test_cpgo_runs_full_iterations_while_a_view_settles(torch_one_thread, seq, anchored, model):
    """CPGO takes ``pgo.iterations`` in a warm-up view's first ``settle_frames`` frames, then
    ``cpgo_iterations``; a re-initialized view settles again; ``settle_frames=0`` never, and
    views without the warm-up (map frame) never."""
    tr = AnyAmberTracker(model, AnyAmberOptions(settle_frames=4, cpgo_iterations=2))
    tr.reset()
    used = []
    for k in range(8):
        tr.update(seq.frame(k))
        used.append(tr._cpgo_iterations(seq.frame(k)))
    assert used[:4] == [tr.opt.iterations] * 4 and used[-3:] == [2, 2, 2]
    tr.alive[1] = False  # a diverged view re-initializes next frame
    tr.update(seq.frame(8))
    assert tr._age[1] == 1 and tr._cpgo_iterations(seq.frame(8)) == tr.opt.iterations
    for data, settle in ((seq, 0), (anchored, 4)):
        other = AnyAmberTracker(model, AnyAmberOptions(settle_frames=settle, cpgo_iterations=2))
        other.update(data.frame(0))
        assert other._cpgo_iterations(data.frame(0)) == 2


def test_update_many_with_views_of_different_ages(torch_one_thread, seq, model):
    """One tracker still settling, one past it: the batched CPGO splits by iteration count
    and still equals one-by-one updates."""
    from amber_loc.trackers import update_many
    opts = AnyAmberOptions(settle_frames=3)
    single = [AnyAmberTracker(model, opts) for _ in range(2)]
    batched = [AnyAmberTracker(model, opts) for _ in range(2)]
    for k in range(6):  # the first pair runs ahead
        single[0].update(seq.frame(k))
        batched[0].update(seq.frame(k))
    for t in range(6, 10):
        frames = [seq.frame(t), seq.frame(t - 6)]
        want = [tr.update(f) for tr, f in zip(single, frames)]
        for w, g in zip(want, update_many(batched, frames)):
            np.testing.assert_allclose(g.poses, w.poses, atol=1e-6)
        if t == 6:  # the counts this frame's CPGO used
            full = batched[0].opt.iterations
            assert [tr._cpgo_iterations(f) for tr, f in zip(batched, frames)] == [3, full]


@pytest.mark.parametrize("fuse", [True, False])
def test_single_tag_robot_frame_views_fuse_the_rpgo_prior(torch_one_thread, seq, model, fuse):
    """``fuse_single_tag``: RPGO's prior in robot-frame views of single-tag robots is EGAT fused
    with the motion prior (as in map-frame views); views of robots with a planar tag spread
    (``seq``: two tags on a ring) keep EGAT's own."""
    single = record("open_field", steps=6, seed=5, num_robots=3, num_anchors=0,
                    task="formation", tags_per_robot=1)
    for data, expect in ((single, fuse), (seq, False)):
        tr = AnyAmberTracker(model, AnyAmberOptions(fuse_single_tag=fuse))
        tr.record = True
        tr.update(data.frame(0))
        assert tr.recorded and all(p.ref >= 0 for p in tr.recorded)
        assert [tr._fuses(p) for p in tr.recorded] == [expect] * len(tr.recorded)


def test_joint_prior_in_cpgo_keeps_rpgo_per_robot_and_batches_alone(torch_one_thread, seq,
                                                                      model):
    """``pgo.joint_prior``: CPGO takes the view's joint covariance, RPGO EGAT's per-robot
    priors; both write the joint covariance back (state and joint blocks agree); in a batch
    such trackers solve alone and give what they give one by one."""
    from amber_loc.trackers import update_many
    from amber_loc.trackers.pgo import PGOOptions
    opt = AnyAmberOptions(pgo=PGOOptions(joint_prior="ring"))
    tr = AnyAmberTracker(model, opt)
    tr.reset()
    for t in range(15):
        est = tr.update(seq.frame(t))
        assert _finite(est)
        for v in range(tr.refs.size):
            b = tr._joint.blocks(v)
            n = b.shape[0]
            assert np.array_equal(b[np.arange(n), :, np.arange(n), :], tr.cov[v])
    single = [AnyAmberTracker(model, opt) for _ in range(2)]
    batched = [AnyAmberTracker(model, opt) for _ in range(2)]
    for t in range(6):
        frames = [seq.frame(t), seq.frame(t + 3)]
        want = [s.update(f) for s, f in zip(single, frames)]
        for w, g in zip(want, update_many(batched, frames)):
            np.testing.assert_allclose(g.poses, w.poses, atol=1e-6)  # EGAT batched: float32


class _StubStream:
    """A range stream whose GRU output is the raw range plus ``offset``, with sigma ``sigma``."""

    def __init__(self, offset: float, sigma: float) -> None:
        self.offset, self.sigma = offset, sigma

    def update(self, frame):
        value = np.where(frame.ranges.valid, frame.ranges.value + self.offset, np.nan)
        return value, np.full(value.shape, self.sigma)


@pytest.mark.parametrize("noise", [True, False])
def test_raw_gate_adds_the_raw_range_noise_to_the_gru_sigma(anchored, model, noise):
    """An over-confident GRU (sigma 0.02 m, 0.15 m off) vets raw ranges against the sigma of
    the difference, sqrt(0.02^2 + 0.1^2): kept with ``raw_gate_noise``, dropped on 0.02 alone;
    0.5 m off is dropped either way."""
    opts = AnyAmberOptions(raw_gate_noise=noise, pgo=replace(AnyAmberOptions().pgo,
                                                              gate_sigma=None, range_sigma=0.1))
    tr = AnyAmberTracker(model, opts)
    tr.reset()
    frame = anchored.frame(0)
    ok = frame.ranges.valid
    assert ok.sum() >= 4
    tr._stream = _StubStream(0.15, 0.02)
    value, sigma, _ = tr._ranges(frame)
    assert np.isfinite(value[ok]).all() == noise and np.isnan(value[ok]).all() != noise
    np.testing.assert_allclose(sigma, 0.1)
    tr._stream = _StubStream(0.5, 0.02)
    assert np.isnan(tr._ranges(frame)[0][ok]).all()
