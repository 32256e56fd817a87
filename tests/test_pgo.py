"""The batched LM pose-graph solver: agreement with SciPy, statistics, batching, gradients,
masks and errors."""

import json
import math

import numpy as np
import pytest
import torch

from amber_loc.pgo import (
    BearingFactor,
    LMOptions,
    PointFactor,
    PosePrior,
    RangeFactor,
    RelativePositionFactor,
    RobustLoss,
    solve_pgo,
    total_cost,
    wrap_angle,
)
from amber_loc.pgo.bench import run_pgo_bench
from amber_loc.pgo.reference import NumpyProblem
from amber_loc.pgo.synthetic import make_range_problems

from pgo_helpers import to_body, world_points

F64 = torch.float64


pytestmark = pytest.mark.usefixtures("torch_one_thread")


TIGHT = LMOptions(max_iterations=100, tol=1e-15, step_tol=1e-14, grad_tol=1e-12)
TAGS = torch.tensor([[0.2, 0.1, 0.05], [-0.2, -0.1, 0.0]], dtype=F64)


def _unit(v):
    return v / v.norm(dim=-1, keepdim=True)


def mixed_problem(b, m, seed, loss=None, outliers=0.0):
    """Every factor type; robot 0 fixed at its true pose, the initial estimate the prior mean."""
    g = torch.Generator().manual_seed(seed)
    n = lambda *s: torch.randn(*s, generator=g, dtype=F64)  # noqa: E731
    truth = torch.cat([torch.rand(b, m, 2, generator=g, dtype=F64) * 6,
                       torch.rand(b, m, 1, generator=g, dtype=F64) * 2,
                       (torch.rand(b, m, 1, generator=g, dtype=F64) * 2 - 1) * math.pi], -1)
    anchors = torch.tensor([[0.0, 0.0, 0.0], [6.0, 0.0, 2.5], [0.0, 6.0, 1.0]], dtype=F64)
    free = torch.arange(1, m)
    sig = torch.tensor([0.2, 0.2, 0.2, 0.1], dtype=F64)
    mean = truth[:, 1:] + n(b, m - 1, 4) * sig
    mean[..., 3] = wrap_angle(mean[..., 3])
    prior = PosePrior(free.expand(b, -1), mean, sigma=sig.expand(b, m - 1, 4))
    x0 = torch.cat([truth[:, :1], mean], 1)
    # tag extrinsic on robot 1 with a full sqrt-information
    i1 = torch.ones(b, 1, dtype=torch.long)
    tag = world_points(truth[:, 1:2], TAGS[0].expand(b, 1, 3)) + 0.05 * n(b, 1, 3)
    point = PointFactor(i1, tag, TAGS[0].expand(b, 1, 3),
                        sqrt_info=torch.diag_embed(torch.full((b, 1, 3), 20.0, dtype=F64)))
    # ranges: all tag pairs between robots, tags of free robots to anchors
    rows = [(r1, r2, t1, t2) for r1 in range(m) for r2 in range(r1 + 1, m)
            for t1 in range(2) for t2 in range(2)]
    rows += [(r, -1, t, a) for r in range(1, m) for t in range(2) for a in range(3)]
    ri, rj, ta, tb = (torch.tensor(c).expand(b, -1) for c in zip(*rows))
    a_off, b_off = TAGS[ta], torch.where((rj >= 0)[..., None], TAGS[tb % 2], anchors[tb])
    ends = world_points(truth.gather(1, ri[..., None].expand(-1, -1, 4)), a_off)
    other = torch.where((rj >= 0)[..., None],
                        world_points(truth.gather(1, rj.clamp(min=0)[..., None].expand(-1, -1, 4)),
                               b_off), b_off)
    dist = (ends - other).norm(dim=-1) + 0.03 * n(*ri.shape)
    bad = torch.rand(ri.shape, generator=g) < outliers
    dist = dist + bad * (1.0 + 3.0 * torch.rand(ri.shape, generator=g, dtype=F64))
    ranges = RangeFactor(ri, rj, dist, 0.03, a_off, b_off, loss=loss)
    # bearings from robot 0's camera to tag 0 of every other robot, and from robot 1 to robot 2
    bi = torch.tensor([0] * (m - 1) + [1]).expand(b, -1)
    bj = torch.tensor(list(range(1, m)) + [2]).expand(b, -1)
    cam = torch.tensor([0.1, 0.0, 0.2], dtype=F64).expand(b, m, 3)
    obs = truth.gather(1, bi[..., None].expand(-1, -1, 4))
    tgt = world_points(truth.gather(1, bj[..., None].expand(-1, -1, 4)), TAGS[0].expand(b, m, 3))
    u = _unit(to_body(obs, tgt - world_points(obs, cam)) + 0.01 * n(b, m, 3))
    bearings = BearingFactor(bi, bj, u, 0.01, cam, TAGS[0].expand(b, m, 3))
    # robot 1 measures the others' positions in its body frame (mutual state)
    ki = torch.ones(b, m - 2, dtype=torch.long)
    kj = torch.arange(2, m).expand(b, -1)
    z = to_body(truth[:, 1:2], truth[:, 2:, :3] - truth[:, 1:2, :3]) + 0.05 * n(b, m - 2, 3)
    rel = RelativePositionFactor(ki, kj, z, sqrt_info=torch.diag_embed(
        torch.tensor([20.0, 20.0, 10.0], dtype=F64).expand(b, m - 2, 3)))
    fixed = torch.zeros(b, m, dtype=torch.bool)
    fixed[:, 0] = True
    return truth, x0, fixed, [prior, point, ranges, bearings, rel]


def _pose_error(a, b):
    d = a - b
    d[..., 3] = wrap_angle(d[..., 3])
    return d


def _scipy(factors, x0, fixed, k):
    return NumpyProblem.from_factors(factors, k, x0, fixed)


# -- agreement with SciPy ---------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_scipy(seed):
    truth, x0, fixed, factors = mixed_problem(2, 4, seed)
    res = solve_pgo(x0, factors, fixed, TIGHT)
    assert res.converged.all()
    for k in range(2):
        prob = _scipy(factors, x0, fixed, k)
        # the residual definitions agree (initial cost), then the minimizers do
        assert prob.cost_of(prob.x0) == pytest.approx(float(res.cost_history[0, k]), rel=1e-12)
        ref = prob.solve("lm")
        assert float(res.cost[k]) == pytest.approx(ref.cost, rel=1e-6)
        err = _pose_error(res.x[k], torch.as_tensor(ref.x)).abs().max()
        assert err < 1e-4


@pytest.mark.parametrize("loss", [RobustLoss("huber", 1.5), RobustLoss("cauchy", 2.0)])
def test_robust_matches_scipy(loss):
    truth, x0, fixed, factors = mixed_problem(2, 4, 7, loss=loss, outliers=0.15)
    res = solve_pgo(x0, factors, fixed, TIGHT)
    for k in range(2):
        prob = _scipy(factors, x0, fixed, k)
        assert prob.cost_of(prob.x0) == pytest.approx(float(res.cost_history[0, k]), rel=1e-12)
        ref = prob.solve("lm")
        assert float(res.cost[k]) == pytest.approx(ref.cost, rel=1e-6)
        assert _pose_error(res.x[k], torch.as_tensor(ref.x)).abs().max() < 1e-4


def test_bench_problem_matches_scipy_with_analytic_jacobian():
    p = make_range_problems(2, 5, seed=3)
    res = solve_pgo(p.x0, p.factors, p.fixed, TIGHT)
    for k in range(2):
        ref = _scipy(p.factors, p.x0, p.fixed, k).solve("lm", analytic_jacobian=True)
        assert float(res.cost[k]) == pytest.approx(ref.cost, rel=1e-6)
        assert _pose_error(res.x[k], torch.as_tensor(ref.x)).abs().max() < 1e-4


def test_reference_jacobian_is_analytic():
    p = make_range_problems(1, 3, seed=4)
    prob = _scipy(p.factors, p.x0, p.fixed, 0)
    v = prob.pack(prob.x0) + 0.1
    num = np.stack([(prob.residuals(v + h) - prob.residuals(v - h)) / 2e-6
                    for h in np.eye(len(v)) * 1e-6], 1)
    np.testing.assert_allclose(prob.jacobian(v), num, atol=1e-5)


# -- statistics -------------------------------------------------------------------------------


def test_covariance_is_consistent_with_errors():
    """Mean normalized squared error over 600 poses is near the dimension 4 (chi^2_4: the
    mean's standard deviation is 0.115)."""
    p = make_range_problems(200, 3, anchors=4, range_sigma=0.1, prior_sigma_xyz=0.5,
                            prior_sigma_yaw=0.3, seed=11)
    res = solve_pgo(p.x0, p.factors, p.fixed, LMOptions(max_iterations=30))
    e = _pose_error(res.x, p.truth)
    nees = (e.unsqueeze(-2) @ torch.linalg.solve(res.covariance, e.unsqueeze(-1))).flatten()
    assert 3.5 < float(nees.mean()) < 4.5
    assert bool((torch.linalg.eigvalsh(res.covariance) > 0).all())
    torch.testing.assert_close(res.covariance, res.covariance.transpose(-1, -2))


@pytest.mark.parametrize("loss", [RobustLoss("huber", 1.0), RobustLoss("cauchy", 1.0)])
def test_robust_loss_beats_least_squares_with_outliers(loss):
    plain = make_range_problems(32, 6, outlier_fraction=0.1, seed=5)
    robust = make_range_problems(32, 6, outlier_fraction=0.1, seed=5, range_loss=loss)
    assert plain.outlier.float().mean() > 0.05
    opts = LMOptions(max_iterations=40)
    rmse = {}
    for name, p in (("plain", plain), ("robust", robust)):
        res = solve_pgo(p.x0, p.factors, p.fixed, opts)
        rmse[name] = float((res.x - p.truth)[..., :3].square().sum(-1).mean().sqrt())
    assert rmse["robust"] < 0.5 * rmse["plain"]


def test_damping_rescues_a_far_start():
    """One robot, ranges to 8 anchors, vague prior, started 20-30 m and up to pi away: LM's cost
    never rises and it reaches the optimum found from the truth; Gauss-Newton alone often ends
    elsewhere and is never better."""
    b = 48
    p = make_range_problems(b, 1, prior_sigma_xyz=50.0, prior_sigma_yaw=50.0, seed=2)
    g = torch.Generator().manual_seed(0)
    shift = torch.randn(b, 1, 4, generator=g, dtype=F64)
    shift = shift / shift[..., :3].norm(dim=-1, keepdim=True) * (
        20 + 10 * torch.rand(b, 1, 1, generator=g))
    shift[..., 3] = (torch.rand(b, 1, generator=g) * 2 - 1) * math.pi
    far = p.truth + shift
    opts = LMOptions(max_iterations=60)
    lm = solve_pgo(far, p.factors, p.fixed, opts)
    gn = solve_pgo(far, p.factors, p.fixed, LMOptions(max_iterations=60, method="gauss_newton"))
    best = solve_pgo(p.truth, p.factors, p.fixed, opts)
    hist = lm.cost_history
    assert bool((hist[1:] <= hist[:-1]).all())  # monotone
    at_opt_lm = lm.cost <= best.cost * (1 + 1e-6) + 1e-6
    at_opt_gn = gn.cost <= best.cost * (1 + 1e-6) + 1e-6
    assert at_opt_lm.float().mean() >= 0.95
    assert int(at_opt_lm.sum()) >= int(at_opt_gn.sum()) + 10
    assert float((lm.cost <= gn.cost * (1 + 1e-6) + 1e-6).float().mean()) >= 0.95


def test_gauss_newton_is_a_thin_variation():
    truth, x0, fixed, factors = mixed_problem(3, 4, 3)
    lm = solve_pgo(x0, factors, fixed, TIGHT)
    gn = solve_pgo(x0, factors, fixed, LMOptions(max_iterations=100, tol=1e-15, step_tol=1e-14,
                                                 grad_tol=1e-12, method="gauss_newton"))
    torch.testing.assert_close(gn.x, lm.x, rtol=0, atol=1e-8)
    torch.testing.assert_close(gn.cost, lm.cost, rtol=1e-10, atol=0)
    assert gn.iterations.max() < lm.iterations.max()  # full steps, no damping to shed


def test_float32_agrees_with_float64():
    p64 = make_range_problems(4, 6, seed=8)
    p32 = make_range_problems(4, 6, seed=8, dtype=torch.float32)
    r64 = solve_pgo(p64.x0, p64.factors, p64.fixed)
    r32 = solve_pgo(p32.x0, p32.factors, p32.fixed)
    assert r32.x.dtype == torch.float32 and r32.covariance.dtype == torch.float32
    assert _pose_error(r32.x.double(), r64.x).abs().max() < 2e-3
    torch.testing.assert_close(r32.cost.double(), r64.cost, rtol=1e-3, atol=0)


# -- batching, fixed poses, output format -----------------------------------------------------


def _pad_rows(t, k, fill=0):
    pad = torch.full((t.shape[0], k - t.shape[1]) + t.shape[2:], fill, dtype=t.dtype)
    return torch.cat([t, pad], 1)


def test_batched_equals_per_problem():
    sizes = (3, 4, 6)
    probs = [mixed_problem(1, m, 20 + m) for m in sizes]
    big = max(sizes)
    x0 = torch.zeros(len(sizes), big, 4, dtype=F64)
    fixed = torch.ones(len(sizes), big, dtype=torch.bool)
    for n, (_, x, fx, _) in enumerate(probs):
        x0[n, :x.shape[1]] = x[0]
        fixed[n, :x.shape[1]] = fx[0]
    batched = []
    for t in range(5):  # pad factor type t of every problem to the largest row count
        fs = [p[3][t] for p in probs]
        k = max(f.num_rows for f in fs)
        mask = torch.cat([_pad_rows(torch.ones(1, f.num_rows, dtype=torch.bool), k, False)
                          for f in fs])
        def field(name, fill=0.0, fs=fs, k=k):
            parts = [getattr(f, name) for f in fs]
            if name == "whitening":
                parts = [w.full if w.full is not None else w.diag for w in parts]
            return torch.cat([_pad_rows(t, k, fill) for t in parts])

        def sqrt_info(field=field):
            return field("whitening", 1.0)

        i = torch.cat([_pad_rows(f.indices[..., 0], k) for f in fs])
        if t == 0:
            batched.append(PosePrior(i, field("mean"), sigma=1 / field("whitening", 1.0),
                                     mask=mask))
        elif t == 1:
            batched.append(PointFactor(i, field("measured"), field("offset"),
                                       sqrt_info=sqrt_info(), mask=mask))
        else:
            j = torch.cat([_pad_rows(f.indices[..., 1], k, 1) for f in fs])
            if t == 2:
                batched.append(RangeFactor(i, j, field("measured"),
                                           1 / field("inv_sigma", 1.0)[..., 0], field("a"),
                                           field("b"), mask=mask))
            elif t == 3:
                batched.append(BearingFactor(i, j, field("measured", 1.0),
                                             1 / field("inv_sigma", 1.0)[..., 0],
                                             field("camera"), field("target"), mask=mask))
            else:
                batched.append(RelativePositionFactor(i, j, field("measured"),
                                                      sqrt_info=sqrt_info(), mask=mask))
    res = solve_pgo(x0, batched, fixed, TIGHT)
    for n, (_, x, fx, fs) in enumerate(probs):
        one = solve_pgo(x, fs, fx, TIGHT)
        m = x.shape[1]
        # 1e-8: batch 1 may run on the NumPy backend, batch 3 on torch; at this tight tolerance
        # their last steps differ by summation-order rounding only (~1.5e-9).
        torch.testing.assert_close(res.x[n, :m], one.x[0], rtol=0, atol=1e-8)
        torch.testing.assert_close(res.cost[n], one.cost[0], rtol=1e-10, atol=0)
        torch.testing.assert_close(res.covariance[n, :m], one.covariance[0], rtol=1e-6,
                                   atol=1e-12)
        assert (res.x[n, m:] == 0).all() and (res.covariance[n, m:] == 0).all()


def test_fixed_poses_stay_and_free_yaws_are_wrapped():
    truth, x0, fixed, factors = mixed_problem(2, 4, 4)
    x0 = x0.clone()
    x0[:, 0, 3] += 4 * math.pi  # fixed: kept as given
    x0[:, 1:, 3] += 2 * math.pi  # free: wrapped on output
    res = solve_pgo(x0, factors, fixed)
    assert torch.equal(res.x[:, 0], x0[:, 0])
    assert (res.x[:, 1:, 3] >= -math.pi).all() and (res.x[:, 1:, 3] < math.pi).all()
    assert (res.covariance[:, 0] == 0).all()
    assert res.cost_history.shape[1] == 2 and res.iterations.dtype == torch.int64
    assert "converged=" in repr(res) and "RangeFactor(batch=2" in repr(factors[2])


def test_single_rows_reordered_per_problem():
    """A robot fixed in one problem and free in another turns pair rows into single rows for
    that problem only (rows are reordered and padded internally)."""
    truth, x0, fixed, factors = mixed_problem(2, 4, 9)
    fixed = fixed.clone()
    fixed[1, 2] = True
    x0 = x0.clone()
    x0[1, 2] = truth[1, 2]
    res = solve_pgo(x0, factors, fixed, TIGHT)
    for k in range(2):
        ref = _scipy(factors, x0, fixed, k).solve("lm")
        assert float(res.cost[k]) == pytest.approx(ref.cost, rel=1e-6)
        assert _pose_error(res.x[k], torch.as_tensor(ref.x)).abs().max() < 1e-4


# -- gradients ----------------------------------------------------------------------------------


def _tiny_problem():
    g = torch.Generator().manual_seed(0)
    truth = torch.tensor([[[1.0, 1.0, 0.5, 0.3], [3.0, 2.0, 1.0, -0.8]]], dtype=F64)
    anchors = torch.tensor([[0.0, 0.0, 0.0], [5.0, 0.0, 2.0], [0.0, 5.0, 1.0]], dtype=F64)
    i = torch.tensor([[0, 0, 0, 1, 1, 1, 0]])
    j = torch.tensor([[-1, -1, -1, -1, -1, -1, 1]])
    a = TAGS[torch.tensor([[0, 1, 0, 1, 0, 1, 1]])]
    b = torch.cat([anchors[[0, 1, 2, 0, 1, 2]], TAGS[:1]]).unsqueeze(0)
    f = RangeFactor(i, j, torch.zeros(1, 7, dtype=F64), 1.0, a, b)
    meas = f.residual(f.gather(truth))[..., 0] + 0.02 * torch.randn(1, 7, generator=g,
                                                                  dtype=F64)
    mean = truth + 0.1 * torch.randn(1, 2, 4, generator=g, dtype=F64)
    return i, j, a, b, meas, mean, truth + 0.05


def _unrolled(meas, mean, sigma, prior_sigma):
    i, j, a, b, _, _, x0 = _tiny_problem()
    factors = [RangeFactor(i, j, meas, sigma, a, b),
               PosePrior(torch.tensor([[0, 1]]), mean, sigma=prior_sigma)]
    res = solve_pgo(x0, factors, options=LMOptions(max_iterations=4), differentiable=True)
    return res.x, res.covariance


def test_gradcheck_unrolled_solver():
    _, _, _, _, meas, mean, _ = _tiny_problem()
    sigma = torch.full((1, 7), 0.05, dtype=F64)
    prior_sigma = torch.full((1, 2, 4), 0.2, dtype=F64)
    args = tuple(t.clone().requires_grad_(True) for t in (meas, mean, sigma, prior_sigma))
    assert torch.autograd.gradcheck(_unrolled, args, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_gradcheck_robust_mixed_factors():
    """Huber ranges, bearings, extrinsic and mutual-state terms; gradients w.r.t. bearing
    vectors and relative-position measurements through 3 unrolled iterations."""
    truth, x0, fixed, factors = mixed_problem(1, 3, 12, loss=RobustLoss("huber", 1.0))
    prior, point, ranges, bearings, rel = factors

    def run(u, z):
        bf = BearingFactor(bearings.indices[..., 0], bearings.indices[..., 1], u, 0.01,
                           bearings.camera, bearings.target)
        rf = RelativePositionFactor(rel.indices[..., 0], rel.indices[..., 1], z,
                                    sqrt_info=rel.whitening.full)
        out = solve_pgo(x0, [prior, point, ranges, bf, rf], fixed,
                        LMOptions(max_iterations=3), differentiable=True)
        return out.x[:, 1:], out.cost

    args = (bearings.measured.clone().requires_grad_(True),
            rel.measured.clone().requires_grad_(True))
    assert torch.autograd.gradcheck(run, args, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_gradients_flow_to_measurements_and_sigmas_only_when_asked():
    _, _, _, _, meas, mean, _ = _tiny_problem()
    meas = meas.clone().requires_grad_(True)
    x, cov = _unrolled(meas, mean, 0.05, 0.2)
    (x.sum() + cov.sum()).backward()
    assert meas.grad is not None and torch.isfinite(meas.grad).all() and meas.grad.abs().sum() > 0
    i, j, a, b, _, _, x0 = _tiny_problem()
    res = solve_pgo(x0, [RangeFactor(i, j, meas, 0.05, a, b)])
    assert not res.x.requires_grad


# -- masks, NaN rows, empty inputs, errors ------------------------------------------------------


def test_masked_nan_rows_are_ignored():
    truth, x0, fixed, factors = mixed_problem(2, 4, 5)
    rng = factors[2]
    k = rng.num_rows
    extra = 3
    meas = torch.cat([rng.measured, torch.full((2, extra), float("nan"), dtype=F64)], 1)
    meas = meas.clone().requires_grad_(True)
    sig = torch.cat([1 / rng.inv_sigma[..., 0], torch.full((2, extra), -1.0, dtype=F64)], 1)
    a = torch.cat([rng.a, torch.full((2, extra, 3), float("nan"), dtype=F64)], 1)
    b = torch.cat([rng.b, torch.full((2, extra, 3), float("inf"), dtype=F64)], 1)
    i = torch.cat([rng.indices[..., 0], torch.full((2, extra), 99)], 1)
    j = torch.cat([rng.indices[..., 1], torch.full((2, extra), -7)], 1)
    mask = torch.cat([torch.ones(2, k, dtype=torch.bool), torch.zeros(2, extra, dtype=torch.bool)],
                     1)
    padded = RangeFactor(i, j, meas, sig, a, b, mask=mask)
    ref = solve_pgo(x0, factors, fixed, TIGHT)
    res = solve_pgo(x0, factors[:2] + [padded] + factors[3:], fixed, TIGHT, differentiable=True)
    # ref may run on the NumPy backend (small, non-differentiable), res on torch: rounding only
    torch.testing.assert_close(res.x.detach(), ref.x, rtol=0, atol=1e-8)
    res.x.sum().backward()
    assert torch.isfinite(meas.grad).all() and (meas.grad[:, k:] == 0).all()


def test_float_mask_is_a_row_weight():
    p = make_range_problems(1, 3, seed=1)
    prior, rng = p.factors
    sig = 1 / rng.inv_sigma[..., 0]
    twice = RangeFactor(rng.indices[..., 0], rng.indices[..., 1], rng.measured, sig, rng.a,
                        rng.b, mask=torch.full_like(sig, 4.0))
    scaled = RangeFactor(rng.indices[..., 0], rng.indices[..., 1], rng.measured, sig / 2, rng.a,
                         rng.b)
    r1 = solve_pgo(p.x0, [prior, twice], p.fixed, TIGHT)
    r2 = solve_pgo(p.x0, [prior, scaled], p.fixed, TIGHT)
    torch.testing.assert_close(r1.x, r2.x, rtol=0, atol=1e-10)
    torch.testing.assert_close(total_cost(r1.x, [prior, twice]), r1.cost)


def test_empty_inputs():
    p = make_range_problems(2, 3, seed=0)
    empty = solve_pgo(p.x0[:0], [f.select_rows(torch.zeros(0, 1, dtype=torch.long),
                                               torch.zeros(0, 1, dtype=torch.bool))
                                 for f in p.factors])
    assert empty.x.shape == (0, 3, 4) and empty.covariance.shape == (0, 3, 4, 4)
    no_rows = RangeFactor(torch.zeros(2, 0, dtype=torch.long), torch.zeros(2, 0, dtype=torch.long),
                          torch.zeros(2, 0, dtype=F64), 1.0)
    r = solve_pgo(p.x0, [p.factors[0], no_rows], p.fixed)
    assert r.converged.all() and torch.allclose(r.x, p.x0)  # the prior alone: the prior mean
    all_fixed = solve_pgo(p.x0, p.factors, torch.ones(2, 3, dtype=torch.bool))
    assert torch.equal(all_fixed.x, p.x0) and all_fixed.converged.all()
    assert (all_fixed.iterations == 0).all() and (all_fixed.covariance == 0).all()
    torch.testing.assert_close(all_fixed.cost, total_cost(p.x0, p.factors))
    nothing = solve_pgo(p.x0, [])
    assert torch.equal(nothing.x, p.x0) and (nothing.cost == 0).all()
    assert torch.isnan(nothing.covariance).all()  # no information at all: undefined
    none_m = solve_pgo(torch.zeros(2, 0, 4, dtype=F64), [])
    assert none_m.x.shape == (2, 0, 4)


def _range(**kw):
    args = dict(i=torch.tensor([[0]]), j=torch.tensor([[1]]),
                measured=torch.tensor([[1.0]], dtype=F64), sigma=0.1)
    args.update(kw)
    return RangeFactor(**args)


@pytest.mark.parametrize("make,words", [
    (lambda: _range(measured=torch.tensor([[float("nan")]], dtype=F64)),
     ["measured", "non-finite"]),
    (lambda: _range(sigma=torch.tensor([[-0.1]], dtype=F64)), ["sigma", "> 0", "-0.1"]),
    (lambda: _range(sigma=-1.0), ["sigma", "positive"]),
    (lambda: _range(measured=torch.ones(1, 2, dtype=F64)), ["measured", "(1, 2)", "(1, 1)"]),
    (lambda: _range(j=torch.tensor([[0]])), ["i and j", "differ"]),
    (lambda: _range(j=torch.tensor([[-2]])), ["j", "-2", "-1 (the world frame)"]),
    (lambda: _range(i=torch.tensor([[-1]])), ["i", "-1", ">= 0"]),
    (lambda: _range(i=torch.tensor([[0.0]])), ["i", "integer"]),
    (lambda: _range(mask=torch.tensor([[-1.0]], dtype=F64)), ["mask", ">= 0"]),
    (lambda: _range(a=torch.zeros(1, 1, 2, dtype=F64)), ["a", "(1, 1, 3)"]),
    (lambda: _range(measured=[[1.0]]), ["measured", "torch.Tensor"]),
    (lambda: PosePrior(torch.tensor([[0]]), torch.zeros(1, 1, 4, dtype=F64)), ["sigma",
                                                                                "sqrt_info"]),
    (lambda: PosePrior(torch.tensor([[0]]), torch.zeros(1, 1, 4, dtype=F64),
                       sigma=torch.ones(1, 1, 3, dtype=F64)), ["sigma", "(1, 1, 3)", "(1, 1, 4)"]),
    (lambda: PointFactor(torch.tensor([[0]]), torch.zeros(1, 1, 3, dtype=F64),
                         sqrt_info=torch.zeros(1, 1, 3, 3, dtype=torch.float32)),
     ["sqrt_info", "float32", "float64"]),
    (lambda: BearingFactor(torch.tensor([[0]]), torch.tensor([[1]]),
                           torch.zeros(1, 1, 3, dtype=F64), 0.1), ["bearing", "nonzero"]),
    (lambda: BearingFactor(torch.tensor([[0]]), torch.tensor([[1]]),
                           torch.ones(1, 1, 3, dtype=F64), 0.1, residual="angle"), ["residual"]),
    (lambda: RobustLoss("tukey"), ["kind", "tukey"]),
    (lambda: RobustLoss("huber", 0.0), ["scale"]),
    (lambda: LMOptions(max_iterations=-1), ["max_iterations"]),
    (lambda: LMOptions(init_lambda=0.0), ["init_lambda"]),
    (lambda: LMOptions(method="newton"), ["method"]),
])
def test_bad_input_raises_value_error(make, words):
    with pytest.raises(ValueError) as err:
        make()
    for w in words:
        assert w in str(err.value)


@pytest.mark.parametrize("kw, words", [
    (dict(tol=float("inf")), ["LMOptions.tol=inf", "[0.0, inf)"]),  # num
    (dict(max_iterations=2.0), ["LMOptions.max_iterations=2.0", "integer"]),
    (dict(covariance=1), ["LMOptions.covariance=1", "bool"]),  # flag
    (dict(method="newton"), ["LMOptions.method='newton'", "'lm', 'gauss_newton'"]),
    (dict(min_lambda=1.0), ["LMOptions.init_lambda=0.001", "min_lambda=1.0",  # cross-field
                            "min_lambda <= init_lambda <= max_lambda"]),
    (dict(covariance=False, joint_covariance=True),
     ["LMOptions.joint_covariance=True", "covariance=False"]),
])
def test_lm_options_errors_name_field_value_and_rule(kw, words):
    with pytest.raises(ValueError) as err:
        LMOptions(**kw)
    for w in words:
        assert w in str(err.value), (w, str(err.value))
    assert LMOptions(tol=0, init_lambda=1, max_lambda=1).init_lambda == 1  # ints pass


@pytest.mark.parametrize("call,words", [
    (lambda x, f: solve_pgo(x[..., :3], f), ["x0", "(B, M, 4)"]),
    (lambda x, f: solve_pgo(x.clone().fill_(float("nan")), f), ["x0", "non-finite"]),
    (lambda x, f: solve_pgo(x, f, fixed=torch.zeros(1, 2)), ["fixed", "bool"]),
    (lambda x, f: solve_pgo(x, f, fixed=torch.zeros(1, 3, dtype=torch.bool)), ["fixed", "(1, 2)"]),
    (lambda x, f: solve_pgo(x[:, :1], f), ["pose index 1", "M = 1"]),
    (lambda x, f: solve_pgo(torch.cat([x, x]), f), ["batch size 1", "x0 has 2"]),
    (lambda x, f: solve_pgo(x.float(), f), ["dtype"]),
    (lambda x, f: solve_pgo(x, f + ["prior"]), ["factors[1]", "Factor"]),
    (lambda x, f: solve_pgo(x, f, options={"max_iterations": 3}), ["options", "LMOptions"]),
])
def test_bad_solver_input_raises_value_error(call, words):
    x = torch.zeros(1, 2, 4, dtype=F64)
    with pytest.raises(ValueError) as err:
        call(x, [_range()])
    for w in words:
        assert w in str(err.value)


# -- benchmark --------------------------------------------------------------------------------


def test_bench_report_shape():
    report = run_pgo_bench(robots=(4,), batches=(1, 2), iterations=2, repeats=1)
    json.dumps(report)
    res = report["results"]
    assert {(r["solver"], r["batch"]) for r in res} == {("amber", 1), ("amber", 2),
                                                        ("scipy", 1), ("scipy", 2)}
    for r in res:
        assert set(r) >= {"solver", "robots", "batch", "ms_per_problem", "final_cost"}
        assert r["robots"] == 4 and r["ms_per_problem"] > 0 and math.isfinite(r["final_cost"])
    assert report["ratios"] == [{"robots": 4, "batch": 2,
                                 "scipy_over_amber": report["ratios"][0]["scipy_over_amber"]}]
    assert report["targets"]["batch1_met"] is None  # no 16-robot run here
    a, s = (next(r for r in res if r["solver"] == n and r["batch"] == 2) for n in ("amber",
                                                                                  "scipy"))
    assert a["final_cost"] == pytest.approx(s["final_cost"], rel=1e-3)  # same problems


# -- shared-structure (grid) assembly ----------------------------------------------------------


def _shuffled_ranges(factors, seed):
    """The ranges with rows permuted, a quarter left out and some masked, so that pose pairs
    have different row counts and are not consecutive: the grid assembly must reorder and pad."""
    prior, point, ranges, bearings, rel = factors
    g = torch.Generator().manual_seed(seed)
    b, k = ranges.indices.shape[:2]
    perm = torch.randperm(k, generator=g)[:k - k // 4].expand(b, -1)
    keep = (torch.rand(k - k // 4, generator=g) > 0.1).expand(b, -1)
    return [prior, point, ranges.select_rows(perm, keep), bearings, rel]


@pytest.mark.parametrize("loss", [None, RobustLoss("huber", 1.0)])
@pytest.mark.parametrize("shuffle", [False, True])
def test_grid_assembly_equals_dense(monkeypatch, loss, shuffle):
    import amber_loc.pgo.solver as solver_module

    for b in (1, 3):
        truth, x0, fixed, factors = mixed_problem(b, 5, 21, loss=loss, outliers=0.1)
        if shuffle:
            factors = _shuffled_ranges(factors, 4)
        out = {}
        for name, limit in (("grid", 1), ("dense", 10 ** 9)):
            monkeypatch.setattr(solver_module, "_GRID_MIN_POSES", limit)
            out[name] = solve_pgo(x0, factors, fixed, LMOptions(max_iterations=6))
        g, d = out["grid"], out["dense"]
        assert torch.allclose(g.cost_history, d.cost_history, rtol=1e-10, atol=0)
        assert torch.allclose(g.x, d.x, rtol=0, atol=1e-9)
        assert torch.allclose(g.covariance, d.covariance, rtol=1e-8, atol=1e-12)
        assert torch.equal(g.iterations, d.iterations)


def test_grid_assembly_gradients_equal_dense(monkeypatch):
    import amber_loc.pgo.solver as solver_module

    truth, x0, fixed, factors = mixed_problem(2, 4, 22, loss=RobustLoss("cauchy", 2.0))
    factors = _shuffled_ranges(factors, 5)
    prior, point, ranges, bearings, rel = factors
    grads = {}
    for name, limit in (("grid", 1), ("dense", 10 ** 9)):
        monkeypatch.setattr(solver_module, "_GRID_MIN_POSES", limit)
        meas = ranges.measured.clone().requires_grad_(True)
        rf = RangeFactor(ranges.indices[..., 0], ranges.indices[..., 1], meas, 0.03, ranges.a,
                         ranges.b, mask=ranges.weight, loss=ranges.loss)
        res = solve_pgo(x0, [prior, point, rf, bearings, rel], fixed,
                        LMOptions(max_iterations=3), differentiable=True)
        (res.x.sum() + res.covariance.sum() + res.cost.sum()).backward()
        grads[name] = meas.grad
    assert torch.allclose(grads["grid"], grads["dense"], rtol=1e-8, atol=1e-10)


def test_grid_assembly_is_used_for_bench_sized_problems():
    import amber_loc.pgo.solver as solver_module

    p = make_range_problems(2, solver_module._GRID_MIN_POSES, seed=1)
    system = solver_module._System(p.x0, p.fixed, p.factors, reuse_buffer=True)
    assert any(g.grid is not None for g in system.groups)
    assert system.buffer is None  # no dense pair product left


def test_range_endpoint_packing_equals_per_row_packing():
    """Large batches with shared rows pack ranges from their distinct ends (tag points computed
    once per robot): the same values as packing from every row's gathered poses."""
    p = make_range_problems(64, 6, seed=9)
    ranges = p.factors[1]
    assert ranges._endpoint_table() is not None
    g = torch.Generator().manual_seed(0)
    x = p.x0 + 0.3 * torch.randn(p.x0.shape, generator=g, dtype=F64)
    b, m = x.shape[:2]
    x_cm = torch.cat((x, x.new_zeros(b, 1, 4)), 1).transpose(1, 2).contiguous()
    idx = torch.where(ranges.indices < 0, m, ranges.indices)
    index = idx.transpose(1, 2).reshape(b, 1, -1).expand(b, 4, -1)
    fast = ranges.packed_poses(x_cm, index)
    slow = ranges.packed(x_cm.gather(2, index))
    assert torch.allclose(fast, slow, rtol=1e-12, atol=1e-12)
    # and not used where it would lose gradients w.r.t. the offsets
    a = ranges.a.clone().requires_grad_(True)
    rf = RangeFactor(ranges.indices[..., 0], ranges.indices[..., 1], ranges.measured, 0.05, a,
                     ranges.b)
    assert rf._endpoint_table() is None
