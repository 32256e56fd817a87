"""The NumPy backend of the pose-graph solver reproduces the torch path (every factor type,
robust losses, fixed poses, masks, batch 1 and 3, float32 and float64, LM and Gauss-Newton)."""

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
    wrap_angle,
)
from amber_loc.pgo import solver as solver_mod
from amber_loc.pgo.factors import Factor
from amber_loc.pgo.np_backend import solve_numpy, supports
from amber_loc.pgo.synthetic import make_range_problems

from pgo_helpers import to_body, world_points

F64 = torch.float64
TAGS = torch.tensor([[0.2, 0.1, 0.05], [-0.2, -0.1, 0.0]], dtype=F64)


pytestmark = pytest.mark.usefixtures("torch_one_thread")


def problem(b, m, seed, dtype=F64, loss=None, outliers=0.0, bearing="chordal", n_fixed=1,
            full_prior=False, masks=False):
    """Every factor type; the first ``n_fixed`` robots fixed at their true poses."""
    g = torch.Generator().manual_seed(seed)
    n = lambda *s: torch.randn(*s, generator=g, dtype=F64)  # noqa: E731
    t = lambda v: v.to(dtype)  # noqa: E731
    truth = torch.cat([torch.rand(b, m, 2, generator=g, dtype=F64) * 6,
                       torch.rand(b, m, 1, generator=g, dtype=F64) * 2,
                       (torch.rand(b, m, 1, generator=g, dtype=F64) * 2 - 1) * math.pi], -1)
    anchors = torch.tensor([[0.0, 0.0, 0.0], [6.0, 0.0, 2.5], [0.0, 6.0, 1.0]], dtype=F64)
    free = torch.arange(n_fixed, m)
    sig = torch.tensor([0.2, 0.2, 0.2, 0.1], dtype=F64)
    mean = truth[:, n_fixed:] + n(b, m - n_fixed, 4) * sig
    mean[..., 3] = wrap_angle(mean[..., 3])
    kp = m - n_fixed
    if full_prior:
        prior = PosePrior(free.expand(b, -1), t(mean),
                          sqrt_info=t(torch.diag_embed(1.0 / sig).expand(b, kp, 4, 4).clone()))
    else:
        prior = PosePrior(free.expand(b, -1), t(mean), sigma=t(sig.expand(b, kp, 4)))
    x0 = torch.cat([truth[:, :n_fixed], mean], 1)
    i1 = torch.full((b, 1), n_fixed, dtype=torch.long)
    tag = world_points(truth[:, n_fixed:n_fixed + 1], TAGS[0].expand(b, 1, 3)) + 0.05 * n(b, 1, 3)
    point = PointFactor(i1, t(tag), t(TAGS[0].expand(b, 1, 3)),
                        sqrt_info=t(torch.diag_embed(torch.full((b, 1, 3), 20.0, dtype=F64))))
    rows = [(r1, r2, t1, t2) for r1 in range(m) for r2 in range(r1 + 1, m)
            for t1 in range(2) for t2 in range(2)]
    rows += [(r, -1, tt, a) for r in range(m) for tt in range(2) for a in range(3)]
    ri, rj, ta, tb = (torch.tensor(c).expand(b, -1) for c in zip(*rows, strict=True))
    a_off, b_off = TAGS[ta], torch.where((rj >= 0)[..., None], TAGS[tb % 2], anchors[tb])
    ends = world_points(truth.gather(1, ri[..., None].expand(-1, -1, 4)), a_off)
    other = torch.where((rj >= 0)[..., None],
                        world_points(truth.gather(1, rj.clamp(min=0)[..., None].expand(-1, -1, 4)),
                               b_off), b_off)
    dist = (ends - other).norm(dim=-1) + 0.03 * n(*ri.shape)
    bad = torch.rand(ri.shape, generator=g) < outliers
    dist = dist + bad * (1.0 + 3.0 * torch.rand(ri.shape, generator=g, dtype=F64))
    mask = None
    if masks:  # float weights, some rows off
        mask = t(torch.rand(ri.shape, generator=g, dtype=F64) + 0.5)
        mask[:, ::7] = 0.0
    ranges = RangeFactor(ri, rj, t(dist), 0.03, t(a_off), t(b_off), mask=mask, loss=loss)
    bi = torch.tensor([0] * (m - 1) + [1]).expand(b, -1)
    bj = torch.tensor(list(range(1, m)) + [-1]).expand(b, -1)
    cam = torch.tensor([0.1, 0.0, 0.2], dtype=F64).expand(b, m, 3)
    obs = truth.gather(1, bi[..., None].expand(-1, -1, 4))
    tgt_off = TAGS[0].expand(b, m, 3).clone()
    tgt_off[:, -1] = anchors[1]
    tgt = torch.where((bj >= 0)[..., None],
                      world_points(truth.gather(1, bj.clamp(min=0)[..., None].expand(-1, -1, 4)),
                             tgt_off), tgt_off)
    u = to_body(obs, tgt - world_points(obs, cam)) + 0.01 * n(b, m, 3)
    bearings = BearingFactor(bi, bj, t(u), 0.01, t(cam), t(tgt_off), loss=loss,
                             residual=bearing)
    ki = torch.tensor([1] * (m - 2) + [2]).expand(b, -1)
    kj = torch.tensor(list(range(2, m)) + [-1]).expand(b, -1)
    tj = torch.cat([truth[:, 2:, :3], torch.zeros(b, 1, 3, dtype=F64)], 1)
    z = to_body(truth[:, ki[0]], tj - truth[:, ki[0], :3]) + 0.05 * n(b, m - 1, 3)
    rel = RelativePositionFactor(ki, kj, t(z), sigma=t(torch.tensor([0.05, 0.05, 0.1],
                                                                       dtype=F64).expand(
        b, m - 1, 3)))
    fixed = torch.zeros(b, m, dtype=torch.bool)
    fixed[:, :n_fixed] = True
    return t(x0), fixed, [prior, point, ranges, bearings, rel]


def torch_path(x0, factors, fixed, options):
    with torch.no_grad():
        return solver_mod._solve(x0, list(factors), fixed, options, False)


def assert_same(a, b, cost_rtol=1e-5, x_atol=1e-4, cov_rtol=1e-3, same_path=True):
    """``same_path``: the same iterations and cost history (else the same solution, cost and
    covariance, the histories compared over their common first iterations)."""
    assert a.x.dtype == b.x.dtype and a.cost.dtype == b.cost.dtype
    assert a.covariance.dtype == b.covariance.dtype
    assert a.iterations.dtype == b.iterations.dtype == torch.int64
    assert a.converged.dtype == b.converged.dtype == torch.bool
    assert torch.equal(a.converged, b.converged)
    if same_path:
        assert torch.equal(a.iterations, b.iterations)
        assert a.cost_history.shape == b.cost_history.shape
    k = min(len(a.cost_history), len(b.cost_history), 2 if not same_path else 10**9)
    ha, hb = a.cost_history[:k].double(), b.cost_history[:k].double()
    assert ((ha - hb).abs() / ha.abs().clamp_min(1e-12)).max() <= cost_rtol
    torch.testing.assert_close(a.cost.double(), b.cost.double(), rtol=cost_rtol, atol=1e-9)
    d = a.x.double() - b.x.double()
    d[..., 3] = wrap_angle(d[..., 3])
    assert d.numel() == 0 or d.abs().max() <= x_atol
    ca, cb = a.covariance.double(), b.covariance.double()
    assert torch.equal(ca.isnan(), cb.isnan())
    ok = ~ca.isnan()
    if ok.any():
        err = (ca[ok] - cb[ok]).abs().max() / ca[ok].abs().max().clamp_min(1e-30)
        assert err <= cov_rtol


# float64: the default tolerances; float32: a relative tolerance well above float32 noise, so
# both stop on the same iteration (near the noise floor the last accepted step is a coin flip)
OPTS = {F64: LMOptions(max_iterations=30), torch.float32: LMOptions(max_iterations=30, tol=1e-3)}


@pytest.mark.parametrize("dtype", [F64, torch.float32])
@pytest.mark.parametrize("b", [1, 3])
@pytest.mark.parametrize("loss", [None, RobustLoss("huber", 1.5), RobustLoss("cauchy", 2.0)])
def test_matches_torch(dtype, b, loss):
    x0, fixed, factors = problem(b, 5, seed=b + 7, dtype=dtype, loss=loss, outliers=0.1)
    assert supports(x0, factors)
    opts = OPTS[dtype]
    ref = torch_path(x0, factors, fixed, opts)
    out = solve_numpy(x0, factors, fixed, opts)
    assert_same(ref, out)


@pytest.mark.parametrize("dtype", [F64, torch.float32])
@pytest.mark.parametrize("kw", [dict(bearing="cross"), dict(full_prior=True, masks=True),
                                dict(n_fixed=2), dict(n_fixed=0)])
def test_variants_match_torch(dtype, kw):
    """Float32 without a fixed pose (a free gauge): near the noise floor the two paths take a
    different number of tiny accepted steps (numpy 2.4: 4 vs 7 on one problem, same solution to
    2e-6), so only the solution is compared there."""
    x0, fixed, factors = problem(3, 5, seed=3, dtype=dtype, **kw)
    opts = OPTS[dtype]
    same_path = dtype == F64 or kw.get("n_fixed", 1) > 0
    assert_same(torch_path(x0, factors, fixed, opts), solve_numpy(x0, factors, fixed, opts),
                same_path=same_path)


@pytest.mark.parametrize("dtype", [F64, torch.float32])
@pytest.mark.parametrize("b", [1, 3])
def test_single_row_split_matches_torch(monkeypatch, dtype, b):
    """The (off by default) per-pose assembly of rows touching one free pose."""
    monkeypatch.setattr("amber_loc.pgo.np_backend._SPLIT_SINGLE", True)
    for kw in (dict(n_fixed=1), dict(n_fixed=2, masks=True, loss=RobustLoss("huber", 1.0))):
        x0, fixed, factors = problem(b, 5, seed=21, dtype=dtype, **kw)
        opts = OPTS[dtype]
        assert_same(torch_path(x0, factors, fixed, opts), solve_numpy(x0, factors, fixed, opts))


@pytest.mark.parametrize("b", [1, 2])
def test_gauss_newton_and_fixed_iterations(b):
    x0, fixed, factors = problem(b, 4, seed=11)
    for opts in (LMOptions(method="gauss_newton", max_iterations=8),
                 LMOptions(max_iterations=3, tol=0.0, step_tol=0.0, grad_tol=0.0),
                 LMOptions(max_iterations=5, covariance=False)):
        assert_same(torch_path(x0, factors, fixed, opts), solve_numpy(x0, factors, fixed, opts))


def test_synthetic_range_problems():
    for dt in (F64, torch.float32):
        prob = make_range_problems(1, 12, seed=5, dtype=dt)
        opts = OPTS[dt]
        assert_same(torch_path(prob.x0, prob.factors, prob.fixed, opts),
                    solve_numpy(prob.x0, prob.factors, prob.fixed, opts))
        prob = make_range_problems(2, 6, anchors=0, seed=6, dtype=dt)  # robot 0 fixed
        assert_same(torch_path(prob.x0, prob.factors, prob.fixed, opts),
                    solve_numpy(prob.x0, prob.factors, prob.fixed, opts))


def test_singular_and_degenerate_problems():
    # only ranges between two free robots: H is singular (gauge), covariances NaN
    x0, fixed, factors = problem(2, 4, seed=2)
    opts = LMOptions(max_iterations=5)
    ranges = [f for f in factors if isinstance(f, RangeFactor)]
    fixed0 = torch.zeros_like(fixed)
    ref = torch_path(x0, ranges[:1], fixed0, opts)
    out = solve_numpy(x0, ranges[:1], fixed0, opts)
    assert_same(ref, out)
    # all fixed: nothing to do
    allfix = torch.ones_like(fixed)
    ref, out = torch_path(x0, factors, allfix, opts), solve_numpy(x0, factors, allfix, opts)
    assert_same(ref, out)
    assert out.converged.all() and (out.iterations == 0).all()
    assert (out.covariance == 0).all()
    # no factors
    ref, out = torch_path(x0, [], fixed, opts), solve_numpy(x0, [], fixed, opts)
    assert_same(ref, out)
    # no poses
    empty = torch.zeros(2, 0, 4, dtype=F64)
    nofix = torch.zeros(2, 0, dtype=torch.bool)
    ref, out = torch_path(empty, [], nofix, opts), solve_numpy(empty, [], nofix, opts)
    assert_same(ref, out)


def test_dispatch(monkeypatch):
    x0, fixed, factors = problem(1, 4, seed=4, dtype=torch.float32)
    opts = LMOptions(max_iterations=10, tol=1e-3)
    calls = []
    real = solve_numpy
    monkeypatch.setattr("amber_loc.pgo.np_backend.solve_numpy",
                        lambda *a: calls.append(1) or real(*a))
    res = solve_pgo(x0, factors, fixed, opts)
    assert calls and solver_mod.NUMPY_MAX_BATCH >= 1
    assert_same(torch_path(x0, factors, fixed, opts), res)
    # float64 small batches go to NumPy too; large float32 batches stay on torch, large
    # float64 ones go to NumPy where its compiled kernels are (np_gram.COMPILED)
    from amber_loc.pgo import np_gram
    x64, fx64, f64 = problem(1, 4, seed=4)
    solve_pgo(x64, f64, fx64, opts)
    assert len(calls) == 2
    xb, fxb, fb = problem(solver_mod.NUMPY_MAX_BATCH + 1, 4, seed=4, dtype=torch.float32)
    solve_pgo(xb, fb, fxb, opts)
    assert len(calls) == 2
    xb, fxb, fb = problem(solver_mod.NUMPY_MAX_BATCH + 1, 4, seed=4)
    solve_pgo(xb, fb, fxb, opts)
    assert len(calls) == (3 if np_gram.COMPILED else 2)
    monkeypatch.setattr(solver_mod, "NUMPY_MAX_BATCH_SPARSE", 1)
    solve_pgo(xb, fb, fxb, opts)
    assert len(calls) == (3 if np_gram.COMPILED else 2)
    # differentiable solves stay on torch (gradients flow)
    x0g = x0.clone().requires_grad_(True)
    out = solve_pgo(x0g, factors, fixed, opts, differentiable=True)
    out.x.sum().backward()
    assert x0g.grad is not None and torch.isfinite(x0g.grad).all()
    # inputs that require grad but a non-differentiable solve: numpy path, no graph
    res2 = solve_pgo(x0g, factors, fixed, opts)
    assert not res2.x.requires_grad
    torch.testing.assert_close(res2.x, res.x)


class _Custom(RangeFactor):
    pass


def test_unsupported_factor_falls_back():
    x0, fixed, factors = problem(1, 4, seed=4)
    rf = next(f for f in factors if isinstance(f, RangeFactor))
    custom = _Custom(rf.indices[..., 0], rf.indices[..., 1], rf.measured, 0.03, rf.a, rf.b)
    assert isinstance(custom, Factor) and not supports(x0, [custom])
    res = solve_pgo(x0, [factors[0], custom], fixed, LMOptions(max_iterations=5))
    ref = torch_path(x0, [factors[0], custom], fixed, LMOptions(max_iterations=5))
    torch.testing.assert_close(res.x, ref.x)
    assert np.isfinite(res.cost.numpy()).all()


def _dense_gram(vals, cols, n):
    """The dense product the sparse kernel replaces: rows into [J | trash | r], then J^T J."""
    b, k, d, c1 = vals.shape
    jac = np.zeros((b, k, d, n + 2))
    for bi in range(b):
        for ki in range(k):
            for p in range(c1 - 1):
                jac[bi, ki, :, min(cols[bi, ki, p], n)] = vals[bi, ki, :, p]
            jac[bi, ki, :, n + 1] = vals[bi, ki, :, -1]
    jac = jac.reshape(b, k * d, n + 2)
    gram = np.einsum("bri,brj->bij", jac, jac)
    return gram[:, :n, :n], gram[:, :n, n + 1], gram[:, n + 1, n + 1]


@pytest.mark.parametrize("compiled", [False, True])
def test_sparse_gram_kernel_equals_the_dense_product(compiled):
    from amber_loc.pgo import np_gram
    if compiled and not np_gram.COMPILED:
        pytest.skip("numba not installed")
    rng = np.random.default_rng(3)
    b, k, d, n = 3, 9, 2, 16
    cols = np.stack([np.stack([rng.choice(n + 3, 8, replace=False) for _ in range(k)])
                     for _ in range(b)])  # distinct per row; >= n: a fixed pose (dropped)
    vals = rng.normal(size=(b, k, d, 9))
    h, g, rr = np.zeros((b, n, n)), np.zeros((b, n)), np.zeros(b)
    kernel = np_gram.gram_rows if compiled else np_gram._gram_rows
    kernel(vals, cols, h, g, rr)
    want = _dense_gram(vals, cols, n)
    for got, exp in zip((h, g, rr), want):
        np.testing.assert_allclose(got, exp, rtol=1e-12, atol=1e-12)
    # empty rows add nothing
    kernel(vals[:, :0], cols[:, :0], h, g, rr)
    np.testing.assert_allclose(h, want[0], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("sparse", [False, True])
@pytest.mark.parametrize("b", [1, 6])
def test_sparse_and_dense_numpy_backends_match_torch(monkeypatch, sparse, b):
    from amber_loc.pgo import np_backend, np_gram
    monkeypatch.setattr(np_backend, "SPARSE_GRAM", sparse)
    calls = []
    real = np_gram.gram_rows
    monkeypatch.setattr(np_gram, "gram_rows", lambda *a: calls.append(1) or real(*a))
    x0, fixed, factors = problem(b, 5, seed=11, loss=RobustLoss("huber", 1.5), outliers=0.2)
    opts = LMOptions(max_iterations=15)
    assert_same(torch_path(x0, factors, fixed, opts), solve_numpy(x0, factors, fixed, opts))
    assert bool(calls) == (sparse and np_gram.COMPILED)


@pytest.mark.parametrize("compiled", [False, True])
@pytest.mark.parametrize("loss", [None, RobustLoss("huber", 0.5), RobustLoss("cauchy", 1.0)])
@pytest.mark.parametrize("dtype", [F64])
def test_fused_range_rows_equal_the_generic_rows(compiled, loss, dtype):
    """np_gram.range_gram (range rows linearized and accumulated in one pass) gives the H, g,
    cost of the backend's range rows followed by gram_rows, with masked rows and weights."""
    from amber_loc.pgo import np_backend, np_gram
    if compiled and not np_gram.COMPILED:
        pytest.skip("numba not installed")
    x0, fixed, factors = problem(3, 5, seed=5, dtype=dtype, loss=loss, outliers=0.3,
                                 masks=True)
    dt = np.float64 if dtype == F64 else np.float32
    tol = 1e-13 if dtype == F64 else 2e-5
    rng_f = next(f for f in factors if type(f).__name__ == "RangeFactor")
    b, m = x0.shape[:2]
    colpose = np.where(np.concatenate((fixed.numpy(), np.ones((b, 1), bool)), 1)[..., None],
                       4 * m, np.arange(4 * (m + 1)).reshape(1, m + 1, 4))
    grp = np_backend._NpFactor(rng_f, colpose, m, dt)
    assert grp.fused is not None
    x = np.concatenate((x0.numpy(), np.zeros((b, 1, 4), dt)), 1)
    yaw = x[:, None, :, 3]
    x_cm = np.concatenate((x[..., :3].transpose(0, 2, 1), np.cos(yaw), np.sin(yaw)), 1)
    cols = grp.cols.reshape(grp.cols.shape[:2] + (8,)).astype(np.int64)
    n = 4 * m
    want = [np.zeros((b, n, n), dt), np.zeros((b, n), dt), np.zeros(b, dt)]
    extra_want, vals = grp.values(x, x_cm)
    np_gram.gram_rows(vals, cols, *want)
    got = [np.zeros((b, n, n), dt), np.zeros((b, n), dt), np.zeros(b, dt)]
    extra = np.zeros(b, dt)
    kernel = np_gram.range_gram if compiled else _py_range_gram
    kernel(x_cm, *grp.fused, grp.weight, grp.loss, grp.sqrt_w is not None, cols, *got, extra)
    for a, w in zip(got, want):
        np.testing.assert_allclose(a, w, rtol=tol, atol=tol * np.abs(w).max())
    ref = 0.0 if extra_want is None else extra_want
    np.testing.assert_allclose(extra, ref, rtol=tol, atol=tol * (np.abs(ref).max() + 1))


def _py_range_gram(pose, ends, off, isig, neg, weight, loss, use_w, cols, h, g, rr, extra):
    from amber_loc.pgo import np_gram
    kinds = {"none": 0, "huber": 1, "cauchy": 2}
    np_gram._range_gram(pose, ends, off, isig, neg, weight, kinds[loss.kind], float(loss.scale),
                        use_w, float(np.finfo(h.dtype).tiny), cols, h, g, rr, extra)
