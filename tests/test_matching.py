"""Anonymous bearing matching: Sinkhorn, network, matcher API, training, checkpoints."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from amber_env.measurements import BearingMeasurements
from amber_loc.matching.bench import evaluate_matcher
from amber_loc.matching.data import (
    MatchDataset,
    PriorNoise,
    cluttered_scene,
    prior_bearings,
    simulate_corpus,
    slot_labels,
)
from amber_loc.matching.matcher import (
    DEFAULT_CHECKPOINT,
    NetworkMatcher,
    make_matcher,
    parse_method,
)
from amber_loc.matching.train import TrainConfig, save_checkpoint, train
from amber_loc.nn import sinkhorn as sinkhorn_mod
from amber_loc.nn.matching import (
    MatchingConfig,
    MatchingNetwork,
    MatchInput,
    _attention_groups,
    gate_priors,
    match_targets,
)
from amber_loc.nn.sinkhorn import NEG, log_optimal_transport, mutual_matches
from amber_loc.trackers.pgo import associate_nearest

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def toy():
    """Two short cluttered sequences (6 robots) and their items."""
    seqs = simulate_corpus([(6, 1.0, 123), (6, 1.0, 124)], 30)
    ds = MatchDataset(15, 16)
    rng = np.random.default_rng(0)
    for s in seqs:
        ds.add_sequence(s, PriorNoise(0.05, np.radians(1.0), 0.9), rng)
    return seqs, ds.finalize()


def _net(**kw):
    torch.manual_seed(0)
    return MatchingNetwork(MatchingConfig(**kw)).eval()


# -- Sinkhorn --------------------------------------------------------------------------------

def test_sinkhorn_marginals_with_dustbins_and_masks():
    g = torch.Generator().manual_seed(0)
    s = torch.randn((3, 4, 5), generator=g, dtype=torch.float64) * 3
    rm = torch.tensor([[1, 1, 1, 1], [1, 0, 1, 0], [0, 0, 0, 0]], dtype=torch.bool)
    cm = torch.tensor([[1, 1, 1, 1, 1], [0, 1, 1, 1, 0], [1, 1, 0, 0, 0]], dtype=torch.bool)
    p = log_optimal_transport(s, torch.tensor(0.5), 300, rm, cm).exp()
    assert torch.isfinite(p).all()
    rows, cols = p.sum(2)[:, :-1], p.sum(1)[:, :-1]
    assert torch.allclose(rows[rm], torch.ones(int(rm.sum()), dtype=p.dtype), atol=1e-5)
    assert torch.allclose(cols[cm], torch.ones(int(cm.sum()), dtype=p.dtype), atol=1e-5)
    assert float(p[:, :-1][~rm].abs().max()) == 0.0  # masked rows carry nothing
    # dustbins absorb the rest: bin row mass = N_valid, bin column mass = M_valid
    assert torch.allclose(p[:, -1].sum(1), cm.sum(1).to(p.dtype), atol=1e-5)
    assert torch.allclose(p[:, :, -1].sum(1), rm.sum(1).to(p.dtype), atol=1e-5)


@pytest.mark.parametrize("m,n", [(0, 3), (3, 0), (0, 0)])
def test_sinkhorn_empty_sets(m, n):
    s = torch.zeros((2, m, n), requires_grad=True)
    alpha = torch.tensor(1.0, requires_grad=True)
    lp = log_optimal_transport(s, alpha, 50)
    assert lp.shape == (2, m + 1, n + 1) and torch.isfinite(lp).all()
    lp.sum().backward()
    assert torch.isfinite(alpha.grad)
    assert (mutual_matches(lp, 0.2) == -1).all()


@pytest.mark.parametrize("tol", [0.0, 1e-3])
def test_sinkhorn_numpy_scaling_equals_torch_reference(tol):
    """The inference iterations (NumPy buffers) equal the plain torch loop."""
    g = torch.Generator().manual_seed(1)
    for m, n in [(7, 5), (0, 4), (3, 0), (20, 13)]:
        s = torch.randn((4, m, n), generator=g) * 4
        rm = torch.rand((4, m), generator=g) > 0.3
        cm = torch.rand((4, n), generator=g) > 0.3
        rm[0], cm[0] = False, False  # an empty problem
        for iters in (0, 1, 25, 100):
            z = torch.cat([torch.cat([s, torch.ones(4, m, 1)], 2), torch.ones(4, 1, n + 1)], 1)
            full_r = torch.cat([rm, torch.ones(4, 1, dtype=torch.bool)], 1)
            full_c = torch.cat([cm, torch.ones(4, 1, dtype=torch.bool)], 1)
            z = torch.where(full_r[:, :, None] & full_c[:, None, :], z, torch.tensor(NEG))
            log_mu, log_nu, _ = sinkhorn_mod._marginals(rm, cm, z.dtype)
            u, v = sinkhorn_mod._scaling_iterations(z, log_mu, log_nu, iters, tol)
            ur, vr = sinkhorn_mod._scaling_iterations_torch(z, log_mu, log_nu, iters, tol)
            assert torch.allclose(u, ur, atol=1e-5, rtol=1e-6)
            assert torch.allclose(v, vr, atol=1e-5, rtol=1e-6)


def test_mutual_matches_threshold():
    s = torch.tensor([[[8.0, -8.0], [-8.0, 8.0]]])
    lp = log_optimal_transport(s, torch.tensor(0.0), 100)
    assert mutual_matches(lp, 0.5).tolist() == [[0, 1]]
    assert mutual_matches(lp, 0.9999).tolist() == [[-1, -1]]


# -- network -----------------------------------------------------------------------------------

def test_targets_and_gating(toy):
    _, ds = toy
    x = ds.batch(np.arange(40, 80), 3)
    t = match_targets(x.prior_mask, x.cand_mask, x.labels, True)
    rows = t[:, :-1].sum(2)
    assert (rows[x.prior_mask.reshape(40, -1)] == 1).all()
    cols = t[:, :, :-1].sum(1)
    assert (cols[x.cand_mask.reshape(40, -1)] == 1).all()
    g, slots = gate_priors(x, 35.0)
    ok = g.labels >= 0  # every gated label points at its original prior
    orig = torch.gather(slots, 2, g.labels.clamp(min=0))
    assert torch.equal(orig[ok], x.labels[ok])


def test_permutation_equivariance(toy):
    _, ds = toy
    net = _net(strategy="compact", window=3)
    x = ds.batch(np.arange(100, 116), 3)
    perm = torch.randperm(x.cand_vec.shape[2], generator=torch.Generator().manual_seed(3))
    xp = MatchInput(x.prior_vec, x.prior_aux, x.prior_mask, x.cand_vec[:, :, perm],
                    x.cand_mask[:, :, perm])
    with torch.no_grad():
        a, b = net(x), net(xp)
    assert torch.equal(a["assign"][:, perm], b["assign"])
    assert torch.allclose(a["prob"][:, perm], b["prob"], atol=1e-5)


@pytest.mark.parametrize("strategy", ["split", "sequential", "compact"])
def test_degenerate_inputs_no_nan(strategy):
    net = _net(strategy=strategy, window=3).train()
    b, w, r, k = 4, 3, 5, 6
    x = MatchInput(torch.zeros(b, w, r, 3), torch.zeros(b, w, r, 2),
                   torch.zeros(b, w, r, dtype=torch.bool), torch.zeros(b, w, k, 3),
                   torch.zeros(b, w, k, dtype=torch.bool), torch.full((b, w, k), -1))
    x.prior_mask[0] = True  # problem 0: priors, no detections; 1: detections, no priors
    x.prior_vec[..., 0] = 1.0
    x.cand_mask[1] = True
    x.cand_vec[..., 2] = 1.0  # straight up: clutter far from every prior
    x.prior_mask[2], x.cand_mask[2] = True, True  # 2: all clutter; 3: nothing at all
    out = net(x)
    assert (out["assign"] == -1).all()
    assert torch.isfinite(out["loss"]) and torch.isfinite(out["prob"]).all()
    out["loss"].backward()
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)
    empty = net(MatchInput(torch.zeros(2, w, 0, 3), torch.zeros(2, w, 0, 2),
                           torch.zeros(2, w, 0, dtype=torch.bool), torch.zeros(2, w, 0, 3),
                           torch.zeros(2, w, 0, dtype=torch.bool)))
    assert empty["assign"].shape == (2, 0)


def test_attention_groups_match_dense_masks():
    """The per-set-pair biases equal the blocks of the dense (T, T) edge masks."""
    g = torch.Generator().manual_seed(2)
    b, w, r, k, heads = 3, 3, 4, 5, 2
    pm, cm = torch.rand((b, w, r), generator=g) > 0.3, torch.rand((b, w, k), generator=g) > 0.4
    valid, groups = _attention_groups(pm, cm, heads, torch.float32)
    ref_valid = torch.cat([pm.reshape(b, -1), cm.reshape(b, -1)], 1)
    assert torch.equal(valid, ref_valid)
    t, tp = w * (r + k), w * r
    is_p = torch.arange(t) < tp
    frame = torch.cat([torch.arange(w).repeat_interleave(r), torch.arange(w).repeat_interleave(k)])
    same_set, same_fr = is_p[:, None] == is_p[None], frame[:, None] == frame[None]
    pair = ref_valid[:, :, None] & ref_valid[:, None, :]
    dense = {"self": pair & same_set & same_fr, "cross": pair & ~same_set & same_fr,
             "seq": pair & same_set & ~same_fr}
    for kind, (pairs, has_key) in groups.items():
        rows = torch.zeros((b, t, 1))
        for qs, ks, bias in pairs:
            sub = dense[kind][:, qs, ks]
            want = torch.where(sub, 0.0, NEG).repeat_interleave(heads, 0)
            assert torch.equal(bias, want)
            rows[:, qs] = sub.any(-1, keepdim=True).float()
        assert torch.equal(has_key, rows)


def test_inference_buffers_equal_autograd_path(toy):
    """The inference forward (packed nodes + reused buffers) equals the autograd forward."""
    _, ds = toy
    net = _net(strategy="compact", window=3)
    x = ds.batch(np.arange(20, 44), 3)
    g, _ = gate_priors(x, net.config.gate_deg)
    with torch.inference_mode():
        fp, fc = net.encode(g)
    fp2, fc2 = net.encode(g)  # grad enabled: no buffers
    assert torch.equal(fp, fp2.detach()) and torch.equal(fc, fc2.detach())


def _reference_input(hist, n, w):
    """The straightforward per-age loop that NetworkMatcher._input replaces."""
    used = np.nonzero(np.any([it["cand_mask"].any(0) for it in hist], 0))[0]
    k = int(used.max()) + 1 if used.size else 1
    r = max(n - 1, 0)
    pv, pa = np.zeros((n, w, r, 3), np.float32), np.zeros((n, w, r, 2), np.float32)
    pm = np.zeros((n, w, r), bool)
    cv, cm = np.zeros((n, w, k, 3), np.float32), np.zeros((n, w, k), bool)
    for a, item in enumerate(hist):
        pv[:, a], pa[:, a], pm[:, a] = item["prior_vec"], item["prior_aux"], True
        cv[:, a], cm[:, a] = item["cand_vec"][:, :k], item["cand_mask"][:, :k]
    return pv, pa, pm, cv, cm


def test_matcher_input_equals_reference_and_empty_gives_minus_one(toy):
    seqs, _ = toy
    seq = seqs[0]
    rng = np.random.default_rng(5)
    m = NetworkMatcher(_net(window=3))
    n = seq.num_robots
    for t in range(4):  # history 1, 2, 3, then a full window that has dropped one frame
        frame, truth = seq.frame(t), seq.truth(t)
        poses = np.concatenate([truth.position, truth.yaw[:, None]], 1)
        poses = poses + rng.normal(0.0, 0.1, poses.shape)
        b = frame.bearings
        valid = b.valid & (rng.random(b.valid.shape) > 0.3)  # random holes and tail
        frame = replace(frame, bearings=BearingMeasurements(b.vectors, valid, b.measured))
        m._push(frame, poses, None)
        got = m._input(n)
        ref = _reference_input(list(m._hist), n, 3)
        for a, b_ in zip((got.prior_vec, got.prior_aux, got.prior_mask, got.cand_vec,
                          got.cand_mask), ref, strict=True):
            assert a.shape == b_.shape and np.array_equal(a.numpy(), b_)
    # empty: no valid detection anywhere in the window -> all -1 / -2, the network too
    m.reset()
    frame, truth = seq.frame(0), seq.truth(0)
    poses = np.concatenate([truth.position, truth.yaw[:, None]], 1)
    b = frame.bearings
    none = replace(frame, bearings=BearingMeasurements(b.vectors, np.zeros_like(b.valid),
                                                       b.measured))
    m._push(none, poses, None)
    x = m._input(n)
    assert not x.cand_mask.any() and x.cand_vec.shape[2] == 1
    with torch.inference_mode():
        assert (m.net(x)["assign"] == -1).all()
    m.reset()
    assert (m.associate(none, poses) == -2).all()


def test_matcher_degenerate_frames_and_contract(toy):
    seqs, _ = toy
    seq = seqs[0]
    frame, truth = seq.frame(10), seq.truth(10)
    poses = np.concatenate([truth.position, truth.yaw[:, None]], 1)
    m = NetworkMatcher(_net())
    out = m.associate(frame, poses)
    ref = associate_nearest(frame, poses, 0.99)
    assert out.shape == ref.shape and out.dtype == ref.dtype
    assert np.array_equal(out == -2, ref == -2) and m.last_scores.shape == out.shape
    b = frame.bearings
    none = replace(frame, bearings=BearingMeasurements(np.zeros_like(b.vectors),
                                                       np.zeros_like(b.valid), b.measured))
    assert (m.associate(none, poses) == -2).all()
    up = np.zeros_like(b.vectors)
    up[..., 2] = 1.0
    clutter = replace(frame, bearings=BearingMeasurements(up, np.ones_like(b.valid), b.measured))
    assert (m.associate(clutter, poses) == -1).all()
    one = replace(frame, bearings=BearingMeasurements(b.vectors[:1], b.valid[:1], b.measured[:1]))
    m.reset()
    assert (m.associate(one, poses[:1]) == np.where(b.valid[:1], -1, -2)).all()
    assert not np.isnan(m.last_scores).any()


def test_prior_bearings_match_associate_nearest(toy):
    seqs, _ = toy
    seq = seqs[1]
    truth = seq.truth(5)
    poses = np.concatenate([truth.position, truth.yaw[:, None]], 1)
    vec, aux, slot = prior_bearings(poses, np.full(6, 0.1), np.full(6, 0.01))
    assert vec.shape == (6, 5, 3) and aux.shape == (6, 5, 2) and np.isfinite(aux).all()
    assert (slot != np.arange(6)[:, None]).all()
    lab = slot_labels(truth.bearing_robot)
    ok = truth.bearing_robot >= 0
    assert np.array_equal(slot[np.nonzero(ok)[0], lab[ok]], truth.bearing_robot[ok])


# -- training, checkpoints, config -------------------------------------------------------------

def test_tiny_training_lowers_loss_and_beats_handcraft(toy, tmp_path):
    """30 steps of a 16-wide one-block network (a few seconds): the loss falls, and on a
    cluttered scene of its own with the bench's prior it beats handcraft @0.99 (F1 0.885
    against 0.820 when written)."""
    cfg = TrainConfig(seed=0, steps=30, batch=32, lr=3e-3, sequences=2, val_sequences=1,
                      frames=40, min_robots=5, max_robots=6, train_iters=10, val_every=10,
                      val_batches=2, cosine=False)
    net, hist = train(cfg, MatchingConfig(dim=16, blocks=1, heads=2), tmp_path / "m.pt")
    assert hist["best_val_loss"] < 0.8 * hist["initial_val_loss"]
    again = MatchingNetwork.from_checkpoint(tmp_path / "m.pt")
    assert again.config == net.config and 0.0 < net.config.threshold < 1.0
    seqs = simulate_corpus([(6, 1.5, 4343)], 40)
    noise = PriorNoise(0.1, np.radians(1.0), 0.9)
    hand = evaluate_matcher(make_matcher("handcraft@0.99"), seqs, noise)["f1"]
    mine = evaluate_matcher(make_matcher("tgnn-compact-win3", net=net), seqs, noise)["f1"]
    assert mine > hand + 0.03


def test_train_heading_noise_option():
    """``max_yaw_deg`` (the prior's heading noise range) is checked and reaches the CLI."""
    from amber_loc.matching.train import _parser
    a = _parser().parse_args(["--out", "x.pt", "--max-yaw-deg", "15"])
    assert a.max_yaw_deg == 15.0 and TrainConfig().max_yaw_deg == 5.0
    with pytest.raises(ValueError, match="TrainConfig.max_yaw_deg"):
        TrainConfig(max_yaw_deg=90.0)


def test_train_camera_variation_option():
    """``vary_camera`` (off by default) gives training scenes other cameras."""
    from amber_loc.matching.data import cluttered_scene
    from amber_loc.matching.train import _parser
    assert TrainConfig().vary_camera is False
    assert _parser().parse_args(["--out", "x.pt", "--vary-camera", "true"]).vary_camera is True
    cam = cluttered_scene(4, camera=(180.0, 10.0)).env.camera
    assert (cam.fov_h_deg, cam.max_range) == (180.0, 10.0)
    base = cluttered_scene(4).env.camera
    assert (base.fov_h_deg, base.max_range) == (120.0, 6.0)
    seq = simulate_corpus([(4, 0.5, 99, (300.0, 12.0))], 5)[0]
    assert seq.frame(0).layout.camera_fov_deg == 300.0


def test_train_camera_share_keeps_the_rest_of_the_scenes_default():
    from amber_loc.matching.train import _parser, scene_specs
    assert _parser().parse_args(["--out", "x.pt", "--camera-share", "0.5"]).camera_share == 0.5
    plain = scene_specs(TrainConfig(), 6, np.random.default_rng(3))
    every = scene_specs(TrainConfig(vary_camera=True), 6, np.random.default_rng(3))
    half = scene_specs(TrainConfig(vary_camera=True, camera_share=0.5), 6,
                       np.random.default_rng(3))
    assert [sp[:3] for sp in every] == [sp[:3] for sp in half] == plain
    assert all(len(sp) == 4 for sp in every) and [len(sp) for sp in half] == [4] * 3 + [3] * 3
    assert half[:3] == every[:3]
    with pytest.raises(ValueError, match="camera_share"):
        TrainConfig(camera_share=1.5)


def test_checkpoint_round_trip(tmp_path, toy):
    _, ds = toy
    net = _net(dim=16, blocks=1, heads=2)
    save_checkpoint(tmp_path / "c.pt", net, meta={"note": "x"})
    back = MatchingNetwork.from_checkpoint(tmp_path / "c.pt")
    x = ds.batch(np.arange(16), 3)
    with torch.no_grad():
        assert torch.equal(net(x)["assign"], back(x)["assign"])
    assert "strategy=compact" in repr(back)
    torch.save({"version": 99}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="version"):
        MatchingNetwork.from_checkpoint(tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="allowed"):
        MatchingNetwork.from_checkpoint(tmp_path / "c.pt", dim=64)


@pytest.mark.parametrize("field,value", [("strategy", "greedy"), ("window", 7), ("heads", 5),
                                         ("threshold", 1.5), ("gate_deg", 0.0)])
def test_bad_config_raises(field, value):
    with pytest.raises(ValueError, match=f"{field}.*allowed"):
        MatchingConfig(**{field: value})
    with pytest.raises(ValueError, match="integer"):  # a TypeError before amber_env.checked
        MatchingConfig(window=3.0)


@pytest.mark.parametrize("kw, words", [
    (dict(dim=4), ["MatchingConfig.dim=4", "[8, 1024]"]),  # num
    (dict(threshold=1.0), ["MatchingConfig.threshold=1.0", "[0.0, 1.0)"]),  # right-open
    (dict(gate_sigmas=0.0), ["MatchingConfig.gate_sigmas=0.0", "None or (0.0, 100.0]"]),
    (dict(geometric=1), ["MatchingConfig.geometric=1", "bool"]),  # flag
    (dict(use_aux="yes"), ["MatchingConfig.use_aux='yes'", "bool"]),
    (dict(dim=64, heads=6), ["MatchingConfig.heads=6", "divisor of dim=64"]),  # cross-field
])
def test_config_errors_name_field_value_and_rule(kw, words):
    with pytest.raises(ValueError) as err:
        MatchingConfig(**kw)
    for w in words:
        assert w in str(err.value), (w, str(err.value))
    assert MatchingConfig(threshold=0, sinkhorn_tol=0, gate_deg=180).threshold == 0


def test_method_names():
    assert parse_method("tgnn-seq-win5") == ("network", {"strategy": "sequential", "window": 5})
    assert parse_method("handcraft@0.99")[1] == {"cos_threshold": 0.99}
    with pytest.raises(ValueError, match="allowed"):
        make_matcher("magic")


@pytest.mark.skipif(not DEFAULT_CHECKPOINT.is_file(), reason="no shipped checkpoint")
def test_shipped_checkpoint_beats_handcraft_on_cluttered_scene():
    seqs = simulate_corpus([(8, 1.5, 4242)], 40)
    assert cluttered_scene(8).env.num_robots == 8
    noise = PriorNoise(0.1, np.radians(1.0), 0.9)
    hand = evaluate_matcher(make_matcher("handcraft@0.99"), seqs, noise)
    net = evaluate_matcher(make_matcher("tgnn-compact-win3"), seqs, noise)
    assert net["f1"] > hand["f1"] + 0.02
