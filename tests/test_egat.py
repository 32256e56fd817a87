"""Heterogeneous EGAT localization network: segment softmax, conv, hetero layers, learning."""

import dataclasses

import numpy as np
import pytest
import torch

from amber_env import swarm_v0
from amber_env.scripted import scripted_actions
from amber_loc.nn.egat import (
    EDGE_DIMS,
    EdgeGATConv,
    EGATConfig,
    HeteroEGAT,
    batch_graphs,
    graph_from_problem,
    graphs_from_problems,
    relation_key,
    segment_softmax,
)
from amber_loc.problem import EDGE_TYPES, REF_MAP, build_problem


def _frames(scenario, n, every=3, seed=0):
    env = swarm_v0.parallel_env(scenario)
    obs, _ = env.reset(seed=seed)
    u = env.unwrapped
    out = []
    while len(out) < n and env.agents:
        for _ in range(every):
            obs, *_ = env.step(scripted_actions(u.cfg, obs))
        g = u.ground_truth()
        out.append((u.measurements(), g, np.column_stack([g.position, g.yaw])))
    return out


def _problems(scenario, ref, n, seed=0, rng=None):
    out = []
    for frame, g, truth in _frames(scenario, n, seed=seed):
        p = build_problem(frame, ref, association=g.bearing_robot, truth=truth, prior=truth)
        if rng is not None:  # priors: truth + 0.3 m per axis, 0.2 rad yaw
            prior = p.truth.copy()
            prior[:, :3] += rng.normal(0.0, 0.3, prior[:, :3].shape)
            prior[:, 3] += rng.normal(0.0, 0.2, len(prior))
            p = dataclasses.replace(p, prior=prior)
        out.append(p)
    return out


def test_segment_softmax_matches_loop_and_sums_to_one():
    g = torch.Generator().manual_seed(0)
    scores = torch.randn(50, 3, generator=g) * 30.0  # large values: needs the max shift
    index = torch.randint(0, 7, (50,), generator=g)
    index[index == 4] = 5  # segment 4 empty
    alpha = segment_softmax(scores, index, 8)
    assert torch.isfinite(alpha).all()
    sums = torch.zeros(8, 3).index_add_(0, index, alpha)
    present = torch.bincount(index, minlength=8) > 0
    torch.testing.assert_close(sums[present], torch.ones(int(present.sum()), 3))
    assert (sums[~present] == 0).all()
    for s in range(8):
        m = index == s
        if m.any():
            torch.testing.assert_close(alpha[m], torch.softmax(scores[m], 0))


def test_segment_softmax_empty_and_bad_index():
    out = segment_softmax(torch.zeros(0, 3), torch.zeros(0, dtype=torch.long), 4)
    assert out.shape == (0, 3)
    with pytest.raises(ValueError, match="index"):
        segment_softmax(torch.zeros(3), torch.zeros(2, dtype=torch.long), 1)


def _random_graph(seed=0, n_src=6, n_dst=5, n_edge=12):
    g = torch.Generator().manual_seed(seed)
    x_src, x_dst = torch.randn(n_src, 8, generator=g), torch.randn(n_dst, 4, generator=g)
    src = torch.randint(0, n_src, (n_edge,), generator=g)
    dst = torch.randint(0, n_dst - 1, (n_edge,), generator=g)  # last destination isolated
    return x_src, x_dst, torch.stack([src, dst]), torch.randn(n_edge, 2, generator=g)


def test_edge_gat_conv_shapes_isolated_and_repr():
    torch.manual_seed(0)
    x_src, x_dst, ei, ea = _random_graph()
    conv = EdgeGATConv((8, 4), 16, edge_dim=2, heads=3)
    with torch.no_grad():
        conv.bias.normal_()  # a bias must not leak into isolated destinations
    out, alpha = conv(x_src, x_dst, ei, ea, return_attention=True)
    assert out.shape == (5, 48) and alpha.shape == (12, 3)
    assert (out[-1] == 0).all() and torch.isfinite(out).all()
    assert EdgeGATConv((8, 4), 16, edge_dim=2, heads=3, concat=False)(
        x_src, x_dst, ei, ea).shape == (5, 16)
    assert "heads=3" in repr(conv)
    empty = conv(x_src, x_dst, torch.zeros(2, 0, dtype=torch.long), torch.zeros(0, 2))
    assert (empty == 0).all()
    with pytest.raises(ValueError, match="edge_attr"):
        conv(x_src, x_dst, ei, ea[:, :1])


def test_edge_gat_conv_permutation_equivariance():
    torch.manual_seed(0)
    x_src, x_dst, ei, ea = _random_graph(seed=1)
    conv = EdgeGATConv((8, 4), 16, edge_dim=2, heads=3)
    out = conv(x_src, x_dst, ei, ea)
    ps, pd, pe = torch.randperm(6), torch.randperm(5), torch.randperm(12)
    inv_s, inv_d = torch.argsort(ps), torch.argsort(pd)  # new node k is old node p[k]
    ei2 = torch.stack([inv_s[ei[0]], inv_d[ei[1]]])[:, pe]
    out2 = conv(x_src[ps], x_dst[pd], ei2, ea[pe])
    torch.testing.assert_close(out2, out[pd], atol=1e-5, rtol=1e-5)


@pytest.fixture(scope="module")
def env_graphs():
    probs = (_problems("cluttered_lab", 0, 2) + _problems("open_field", REF_MAP, 2)
             + _problems("open_field", 1, 1))
    return [graph_from_problem(p) for p in probs], probs


def test_graph_from_problem_features(env_graphs):
    graphs, probs = env_graphs
    x, e = graphs[0]
    p = probs[0]
    assert x["Ref"].shape == (1, 5) and x["Base"].shape == (p.num_base, 18)
    assert x["Moving"].shape == (p.num_base * len(p.tag_offsets), 3)
    assert set(e) == set(EDGE_TYPES)
    for et, (ei, ea) in e.items():
        assert ei.shape[0] == 2 and ea.shape == (ei.shape[1], EDGE_DIMS[et[1]])
    # Moving priors = prior pose applied to the tag offsets (truth priors: true tag positions)
    yaw = p.prior[:, 3]
    t = p.tag_offsets
    world = p.prior[:, None, :3] + np.stack([
        np.cos(yaw)[:, None] * t[None, :, 0] - np.sin(yaw)[:, None] * t[None, :, 1],
        np.sin(yaw)[:, None] * t[None, :, 0] + np.cos(yaw)[:, None] * t[None, :, 1],
        np.broadcast_to(t[None, :, 2], (len(yaw), len(t)))], -1)
    np.testing.assert_allclose(x["Moving_prior"].numpy(), world.reshape(-1, 3), atol=1e-5)
    np.testing.assert_allclose(x["Base_prior"].numpy(), p.prior, atol=1e-5)
    np.testing.assert_allclose(x["Moving"].numpy(), world.reshape(-1, 3)
                               - np.repeat(p.prior[:, :3], len(t), 0), atol=1e-5)
    # truth priors: every range residual is the measurement noise (small), never a position
    res = torch.cat([ea[:, 0] for et, (_, ea) in e.items() if et[1] == "range"])
    assert res.numel() > 0 and float(res.abs().median()) < 0.5
    # relative features: translating a map-frame problem changes no feature but the priors
    p, (x, e) = probs[2], graphs[2]
    assert p.ref == REF_MAP
    shift = np.array([50.0, -20.0, 3.0])
    moved = dataclasses.replace(p, prior=p.prior + np.append(shift, 0.0),
                                fixed_points=p.fixed_points + shift,
                                range_b=p.range_b + (p.range_j < 0)[:, None] * shift)
    x2, e2 = graph_from_problem(moved)
    for k in ("Ref", "Fixed", "Base", "Moving"):
        torch.testing.assert_close(x2[k], x[k], atol=2e-4, rtol=1e-4)
    for et in e:
        torch.testing.assert_close(e2[et][1], e[et][1], atol=2e-4, rtol=1e-4)


def test_batched_forward_equals_per_graph(env_graphs):
    graphs, _ = env_graphs
    torch.manual_seed(0)
    net = HeteroEGAT().eval()
    x, e, b = batch_graphs(graphs)
    with torch.no_grad():
        out = net(x, e)
        for k, (xg, eg) in enumerate(graphs):
            single = net(xg, eg)
            for name, val in single.items():
                typ = "Base" if name.startswith("base") else "Moving"
                torch.testing.assert_close(out[name][b[typ] == k], val, atol=1e-5, rtol=1e-5)
    assert out["base_pose"].shape == (x["Base"].shape[0], 4)
    assert (out["base_var"] >= 1e-4).all() and (out["base_var"] <= 10).all()
    assert all(torch.isfinite(v).all() for v in out.values())


def test_gradients_reach_every_relation_with_edges(env_graphs):
    graphs, _ = env_graphs
    torch.manual_seed(0)
    net = HeteroEGAT()
    x, e, _ = batch_graphs(graphs)
    out = net(x, e)
    sum(v.square().sum() for v in out.values()).backward()
    with_edges = [et for et, (ei, _) in e.items() if ei.shape[1] > 0]
    assert len(with_edges) >= 6
    for k, layer in enumerate(net.layers):
        for et in with_edges:
            if k == len(net.layers) - 1 and et[2] == "Fixed":
                continue  # the last layer's Fixed embeddings feed no head
            conv = layer.convs[relation_key(et)]
            for name, prm in conv.named_parameters():
                assert prm.grad is not None and prm.grad.abs().sum() > 0, (et, name)
    ranges = [relation_key(et) for et in EDGE_TYPES if et[1] == "range"]
    w = [net.layers[0].convs[k].lin_neigh.weight for k in ranges]
    assert not torch.equal(w[0], w[1]) and not torch.equal(w[1], w[2])  # independent weights
    with pytest.raises(ValueError, match="unknown relation"):
        net(x, {("Base", "range", "Ref"): (torch.zeros(2, 0, dtype=torch.long),
                                           torch.zeros(0, 1))})


def test_learning_reduces_base_position_error():
    """Fitting test on the training set (32 problems): the network learns to correct priors.

    It does not claim generalization: with 32 problems and 200 steps a held-out set gets worse.
    """
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    probs = (_problems("open_field", 0, 16, rng=rng)
             + _problems("cluttered_lab", 0, 16, rng=rng))
    x, e, _ = batch_graphs([graph_from_problem(p) for p in probs])
    truth = torch.as_tensor(np.concatenate([p.truth for p in probs]), dtype=torch.float32)
    net = HeteroEGAT(EGATConfig(hidden=16, heads=2, layers=2))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)

    def pos_err(out):
        return (out["base_pose"][:, :3] - truth[:, :3]).norm(dim=1).mean().item()

    prior_err = (x["Base_prior"][:, :3] - truth[:, :3]).norm(dim=1).mean().item()
    for _ in range(200):
        out = net(x, e)
        d = out["base_pose"] - truth
        dyaw = torch.atan2(torch.sin(d[:, 3]), torch.cos(d[:, 3]))
        loss = d[:, :3].square().sum(1).mean() + dyaw.square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        err = pos_err(net(x, e))
    print(f"prior error {prior_err:.3f} m -> prior + correction {err:.3f} m")
    assert prior_err > 0.3
    assert err < 0.6 * prior_err


def test_config_validation():
    assert EGATConfig().hidden == 64 and EGATConfig().heads == 3 and EGATConfig().layers == 4
    for bad in ({"hidden": 0}, {"heads": 1.5}, {"layers": True}, {"dropout": 1.0},
                {"negative_slope": -0.1}, {"var_min": 0.0}, {"var_min": 5.0, "var_max": 1.0},
                {"correction_init_scale": -1.0}):
        with pytest.raises(ValueError):
            EGATConfig(**bad)
    with pytest.raises(dataclasses.FrozenInstanceError):
        EGATConfig().hidden = 3  # type: ignore[misc]
    net = HeteroEGAT()
    with pytest.raises(ValueError, match="lacks"):
        net({}, {})
    with pytest.raises(ValueError):
        EGATConfig(max_position_correction=0.0)
    with pytest.raises(ValueError, match="at least one"):
        batch_graphs([])


@pytest.mark.parametrize("kw, words", [
    (dict(dropout=1.0), ["EGATConfig.dropout=1.0", "[0.0, 1.0)"]),  # num, right-open
    (dict(heads=1.5), ["EGATConfig.heads=1.5", "integer"]),
    (dict(max_yaw_correction=float("inf")), ["EGATConfig.max_yaw_correction=inf", "inf)"]),
    (dict(var_min=5.0, var_max=1.0),  # cross-field
     ["EGATConfig.var_min=5.0", "var_max=1.0", "var_min < var_max"]),
])
def test_config_errors_name_field_value_and_rule(kw, words):
    with pytest.raises(ValueError) as err:
        EGATConfig(**kw)
    for w in words:
        assert w in str(err.value), (w, str(err.value))
    assert EGATConfig(dropout=0, var_max=20).var_max == 20  # ints still pass for floats


def _view_problems(n=6, frames=3):
    """Every robot's own view (rows differ per view), priors off the truth, real bearings."""
    rng = np.random.default_rng(3)
    out = []
    for frame, g, truth in _frames("open_field", frames):
        for ref in range(min(n, frame.layout.num_robots)):
            prior = truth + np.column_stack([rng.normal(0, 0.3, (len(truth), 3)),
                                             rng.normal(0, 0.2, len(truth))])
            out.append(build_problem(frame, ref, association=g.bearing_robot, prior=prior,
                                     range_sigma=rng.uniform(0.05, 0.2, frame.ranges.value.shape),
                                     ref_pose=np.zeros(4)))
    return out


def test_graphs_from_problems_equals_batched_per_problem_graphs(env_graphs):
    """The vectorized builder gives the graphs of graph_from_problem, batched: same keys, same
    edge indices and order, the same features."""
    graphs, probs = env_graphs
    for group in (probs, _view_problems(), probs[:1]):
        x1, e1, _ = batch_graphs([graph_from_problem(p) for p in group])
        x2, e2 = graphs_from_problems(group)
        assert list(x1) == list(x2) and list(e1) == list(e2)
        for k in x1:
            torch.testing.assert_close(x2[k], x1[k], atol=1e-6, rtol=1e-6)
        for et in e1:
            assert torch.equal(e2[et][0], e1[et][0]), et
            torch.testing.assert_close(e2[et][1], e1[et][1], atol=1e-6, rtol=1e-6)
    with pytest.raises(ValueError, match="at least one"):
        graphs_from_problems([])


def test_inference_path_and_base_only_equal_the_autograd_path(env_graphs):
    """Without autograd the convolutions take the sparse (EdgePlan) path and ``base_only``
    skips the Moving outputs: the Base outputs equal the plain (autograd) forward."""
    torch.manual_seed(0)
    model = HeteroEGAT(EGATConfig(layers=3, correction_init_scale=1.0))
    _, probs = env_graphs
    for group in (probs, _view_problems()):
        x, e = graphs_from_problems(group)
        ref = {k: v.detach() for k, v in model(x, e).items()}
        with torch.no_grad():
            full = model(x, e)
            base = model(x, e, base_only=True)
        assert set(base) == {"base_delta", "base_pose", "base_var"}
        for k, v in ref.items():
            torch.testing.assert_close(full[k], v, atol=2e-5, rtol=1e-4)
            if k in base:
                torch.testing.assert_close(base[k], v, atol=2e-5, rtol=1e-4)


def test_edge_gat_conv_planned_path_equals_plain():
    from amber_loc.nn.egat import EdgePlan

    torch.manual_seed(0)
    x_src, x_dst, ei, ea = _random_graph(seed=2, n_src=9, n_dst=7, n_edge=40)
    ei[1, ei[1] == 3] = 4  # destination 3 without edges
    conv = EdgeGATConv((8, 4), 16, edge_dim=2, heads=3)
    with torch.no_grad():
        plain = conv(x_src, x_dst, ei, ea)
        plan = EdgePlan.build(ei, 9, 7, 3)
        fast = conv(x_src, x_dst, ei, ea, plan=plan)
    torch.testing.assert_close(fast, plain, atol=1e-5, rtol=1e-5)
    assert (fast[3] == 0).all()


def test_compiled_gauss_newton_hint_sums_equal_the_bincount_ones(env_graphs, monkeypatch):
    """The compiled sums of the EGAT input hint (np_gram.row_blocks) run in the bincount's
    order: the same step and standard deviation bit for bit."""
    from amber_loc.nn import egat_graph
    from amber_loc.pgo import np_gram
    if not np_gram.COMPILED:
        pytest.skip("numba not installed")
    calls = []
    real = egat_graph._batched_gn_hint
    monkeypatch.setattr(egat_graph, "_batched_gn_hint", lambda *a: calls.append(a) or real(*a))
    _, probs = env_graphs
    for group in (probs, _view_problems()):
        graphs_from_problems(group)
    assert calls
    for args in calls:
        fast = real(*args)
        monkeypatch.setattr(np_gram, "COMPILED", False)
        slow = real(*args)
        monkeypatch.setattr(np_gram, "COMPILED", True)
        for a, b in zip(fast, slow):
            assert np.array_equal(a, b)
