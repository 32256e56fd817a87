"""Analytic Jacobians of every pose-graph factor against torch.func autodiff (float64)."""

import math

import numpy as np
import pytest
import torch
from torch.func import jacfwd, jacrev

from amber_loc.pgo import (
    BearingFactor,
    PointFactor,
    PosePrior,
    RangeFactor,
    RelativePositionFactor,
    RobustLoss,
    wrap_angle,
)
from amber_loc.pgo.factors import Factor

K, M = 5, 4
F64 = torch.float64


pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _poses(g, b, m=M):
    pos = torch.rand(b, m, 3, generator=g, dtype=F64) * 6 - 3
    yaw = torch.rand(b, m, 1, generator=g, dtype=F64) * 2 * math.pi - math.pi
    return torch.cat([pos, yaw], -1)


def _pairs(g, b, world=True):
    i = torch.randint(0, M, (b, K), generator=g)
    j = (i + torch.randint(1, M, (b, K), generator=g)) % M
    if world:
        j = torch.where(torch.rand(b, K, generator=g) < 0.3, -1, j)
    return i, j


def _sqrt_info(g, b, d):
    a = torch.randn(b, K, d, d, generator=g, dtype=F64) * 0.3
    return torch.tril(a, -1) + torch.diag_embed(torch.rand(b, K, d, generator=g, dtype=F64) + 0.5)


def _sig(g, b, *shape):
    return torch.rand(b, K, *shape, generator=g, dtype=F64) + 0.5


def _rand(g, b, *shape):
    return torch.randn(b, K, *shape, generator=g, dtype=F64)


def make_factor(kind, b, seed):
    g = torch.Generator().manual_seed(seed)
    i = torch.randint(0, M, (b, K), generator=g)
    if kind == "prior_diag":
        return PosePrior(i, _poses(g, b, K), sigma=_sig(g, b, 4))
    if kind == "prior_full":
        return PosePrior(i, _poses(g, b, K), sqrt_info=_sqrt_info(g, b, 4))
    if kind == "point_diag":
        return PointFactor(i, _rand(g, b, 3), _rand(g, b, 3) * 0.3, sigma=_sig(g, b, 3))
    if kind == "point_full":
        return PointFactor(i, _rand(g, b, 3), _rand(g, b, 3) * 0.3, sqrt_info=_sqrt_info(g, b, 3))
    i, j = _pairs(g, b)
    if kind == "range":
        return RangeFactor(i, j, _sig(g, b) * 3, _sig(g, b), _rand(g, b, 3) * 0.3,
                           _rand(g, b, 3) * 2)
    if kind in ("bearing_chordal", "bearing_cross"):
        return BearingFactor(i, j, _rand(g, b, 3), _sig(g, b) * 0.1, _rand(g, b, 3) * 0.2,
                             _rand(g, b, 3) * 0.3, residual=kind.split("_")[1])
    if kind == "relative_diag":
        return RelativePositionFactor(i, j, _rand(g, b, 3), sigma=_sig(g, b, 3))
    if kind == "relative_full":
        return RelativePositionFactor(i, j, _rand(g, b, 3), sqrt_info=_sqrt_info(g, b, 3))
    raise AssertionError(kind)


KINDS = ["prior_diag", "prior_full", "point_diag", "point_full", "range", "bearing_chordal",
         "bearing_cross", "relative_diag", "relative_full"]


def _autodiff_rows(f: Factor, poses, mode=jacfwd):
    """Per-row Jacobian (B, K, d, A, 4) by autodiff: rows are independent, so the Jacobian of the
    row sum w.r.t. the gathered poses is the stack of the row Jacobians."""
    jac = mode(lambda p: f.residual(p).sum((0, 1)))(poses)  # (d, B, K, A, 4)
    return jac.permute(1, 2, 0, 3, 4)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("b", [1, 3, 7])
def test_jacobian_matches_autodiff(kind, b):
    for seed in range(3):
        f = make_factor(kind, b, seed + 10 * b)
        g = torch.Generator().manual_seed(seed)
        poses = f.gather(_poses(g, b))
        r, jac = f.linearize(poses)
        assert r.shape == (b, K, f.dim) and jac.shape == (b, K, f.dim, f.arity, 4)
        ref = _autodiff_rows(f, poses, jacfwd if kind != "bearing_cross" else jacrev)
        # every block is compared, the world frame's too (a constant pose, unused by the solver)
        torch.testing.assert_close(jac, ref, rtol=1e-9, atol=1e-9)
        assert (f.indices[..., -1] < 0).any() or f.arity == 1 or b == 1


@pytest.mark.parametrize("kind", KINDS)
def test_packed_form_matches_linearize(kind):
    """The solver's component-major packing (fast paths of prior and range included)."""
    b = 3
    f = make_factor(kind, b, 5)
    poses = f.gather(_poses(torch.Generator().manual_seed(1), b))
    r, jac = f.linearize(poses)
    cm = poses.permute(0, 3, 2, 1).reshape(b, 4, f.arity * K)
    packed = f.packed(cm).reshape(b, 4 * f.arity + 1, f.dim, K)
    torch.testing.assert_close(packed[:, -1].transpose(1, 2), r)
    torch.testing.assert_close(packed[:, :-1].permute(0, 3, 2, 1),
                               jac.reshape(b, K, f.dim, 4 * f.arity))


def test_float32_jacobians_follow_float64():
    f64 = make_factor("range", 3, 2)
    poses = f64.gather(_poses(torch.Generator().manual_seed(0), 3))
    i, j = f64.indices[..., 0], f64.indices[..., 1]
    f32 = RangeFactor(i, j, f64.measured.float(), (1 / f64.inv_sigma[..., 0]).float(),
                      f64.a.float(), f64.b.float())
    r32, j32 = f32.linearize(poses.float())
    r64, j64 = f64.linearize(poses)
    assert r32.dtype == torch.float32 and j32.dtype == torch.float32
    torch.testing.assert_close(j32.double(), j64, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(r32.double(), r64, rtol=1e-4, atol=1e-4)


def test_world_index_reads_world_frame():
    x = _poses(torch.Generator().manual_seed(0), 1)
    anchor = torch.tensor([[[1.0, 2.0, 3.0]]], dtype=F64)
    f = RangeFactor(torch.tensor([[0]]), torch.tensor([[-1]]), torch.tensor([[0.0]], dtype=F64),
                    1.0, b=anchor)
    r = f.residual(f.gather(x))
    assert r.item() == pytest.approx(float(torch.linalg.vector_norm(x[0, 0, :3] - anchor[0, 0])))


def test_zero_distance_range_is_nan_free():
    x = torch.zeros(1, 2, 4, dtype=F64, requires_grad=True)
    meas = torch.tensor([[0.5]], dtype=F64, requires_grad=True)
    f = RangeFactor(torch.tensor([[0]]), torch.tensor([[1]]), meas, 0.1)
    poses = f.gather(x)
    r, jac = f.linearize(poses)
    cm = poses.permute(0, 3, 2, 1).reshape(1, 4, 2)
    packed = f.packed(cm)
    assert torch.isfinite(r).all() and torch.isfinite(jac).all() and torch.isfinite(packed).all()
    assert torch.count_nonzero(jac) == 0
    (r.sum() + packed.sum()).backward()
    assert torch.isfinite(x.grad).all() and torch.isfinite(meas.grad).all()


def test_bearing_residual_norms():
    """Chordal norm 2 sin(theta/2), cross norm sin(theta), zero at the truth."""
    x = torch.tensor([[[0.0, 0, 0, 0.3], [2.0, 1.0, 0.5, -1.0]]], dtype=F64)
    c, s = math.cos(0.3), math.sin(0.3)
    v = torch.tensor([c * 2 + s * 1, -s * 2 + c * 1, 0.5], dtype=F64)  # R_0^T (p_1 - p_0)
    v = v / v.norm()
    perp = torch.linalg.cross(v, torch.tensor([0.0, 0.0, 1.0], dtype=F64))
    perp = perp / perp.norm()
    for theta in (0.0, 0.2, 1.0, 2.5):  # measurement = truth rotated by theta
        u = math.cos(theta) * v + math.sin(theta) * perp
        for kind, want in (("chordal", 2 * math.sin(theta / 2)), ("cross", math.sin(theta))):
            f = BearingFactor(torch.tensor([[0]]), torch.tensor([[1]]), u.reshape(1, 1, 3), 1.0,
                              residual=kind)
            assert f.residual(f.gather(x)).norm().item() == pytest.approx(want, abs=1e-12)


def test_prior_wraps_yaw():
    mean = torch.tensor([[[0.0, 0.0, 0.0, 3.1]]], dtype=F64)
    f = PosePrior(torch.tensor([[0]]), mean, sigma=1.0)
    for yaw, want in ((-3.1, 2 * math.pi - 6.2), (3.1 + 2 * math.pi, 0.0),
                      (-3.0, 2 * math.pi - 6.1)):
        x = torch.tensor([[[0.0, 0.0, 0.0, yaw]]], dtype=F64)
        e = f.residual(f.gather(x))[0, 0, 3].item()
        assert e == pytest.approx(want, abs=1e-12)
        assert -math.pi <= e < math.pi
    yaws = torch.linspace(-12, 12, 97, dtype=F64)
    f0 = PosePrior(torch.zeros(97, 1, dtype=torch.long), torch.zeros(97, 1, 4, dtype=F64),
                   sigma=1.0)
    x = torch.zeros(97, 1, 4, dtype=F64)
    x[:, 0, 3] = yaws
    e = f0.residual(f0.gather(x))[:, 0, 3]
    assert (e.abs() <= math.pi + 1e-12).all()
    torch.testing.assert_close(torch.cos(e), torch.cos(yaws))
    torch.testing.assert_close(torch.sin(e), torch.sin(yaws))
    a = torch.linspace(-20, 20, 101, dtype=F64)
    w = wrap_angle(a)
    assert (w >= -math.pi).all() and (w < math.pi).all()
    assert torch.allclose(torch.cos(w), torch.cos(a)) and torch.allclose(torch.sin(w), torch.sin(a))


@pytest.mark.parametrize("kind,scale", [("huber", 1.5), ("cauchy", 0.7)])
def test_robust_weight_is_rho_derivative(kind, scale):
    loss = RobustLoss(kind, scale)
    s = torch.linspace(0.0, 10.0, 41, dtype=F64, requires_grad=True)
    rho, w = loss.evaluate(s)
    (grad,) = torch.autograd.grad(rho.sum(), s)
    torch.testing.assert_close(w, grad)
    z = s.detach().numpy() / scale**2  # scipy.optimize.least_squares' losses with f_scale
    ref = np.where(z <= 1, z, 2 * np.sqrt(z) - 1) if kind == "huber" else np.log1p(z)
    np.testing.assert_allclose(rho.detach().numpy(), scale**2 * ref, rtol=1e-12)
    assert loss.evaluate(torch.zeros(1, dtype=F64))[1].item() == 1.0
