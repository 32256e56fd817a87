"""The dense joint prior of the PGO solver (:mod:`amber_loc.pgo.joint_prior`) and the PGO
tracker's joint-covariance mode (``PGOOptions(joint_prior=...)``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from amber_loc.pgo import JointPrior, LMOptions, solve_pgo
from amber_loc.pgo.synthetic import make_range_problems

OPT = LMOptions(max_iterations=15, joint_covariance=True)


def _problems(batch: int = 3, robots: int = 5, anchors: int = 0):
    return make_range_problems(batch, robots, tags=2, anchors=anchors, seed=1)


def _as_joint(p) -> tuple[JointPrior, list]:
    """Replace the synthetic problems' PosePrior (sigmas 0.3 m, 0.1 rad) by the equivalent
    block-diagonal JointPrior."""
    prior, rest = p.factors[0], p.factors[1:]
    b, m = p.x0.shape[:2]
    var = torch.tensor([0.3 ** 2] * 3 + [0.1 ** 2], dtype=torch.float64)
    info = torch.diag_embed((1.0 / var).repeat(m)).expand(b, 4 * m, 4 * m).clone()
    return JointPrior(prior.mean.clone(), info), rest


@pytest.mark.parametrize("differentiable", [False, True])
def test_block_diagonal_joint_prior_equals_pose_prior(differentiable):
    p = _problems()
    ref = solve_pgo(p.x0, p.factors, p.fixed, OPT, differentiable=differentiable)
    jp, rest = _as_joint(p)
    out = solve_pgo(p.x0, rest, p.fixed, OPT, differentiable=differentiable, joint_prior=jp)
    assert torch.allclose(out.x, ref.x, atol=1e-9)
    assert torch.allclose(out.cost, ref.cost, rtol=1e-9, atol=1e-12)
    assert torch.allclose(out.covariance, ref.covariance, atol=1e-9)
    assert out.joint_covariance is not None


def _dense_prior(p, seed: int = 0) -> tuple[JointPrior, list]:
    """A random correlated SPD information on every pose."""
    rng = np.random.default_rng(seed)
    b, m = p.x0.shape[:2]
    a = rng.normal(size=(b, 4 * m, 4 * m))
    info = np.einsum("bij,bkj->bik", a, a) / (4 * m) + 4.0 * np.eye(4 * m)
    info = 0.5 * (info + info.transpose(0, 2, 1))
    return JointPrior(p.factors[0].mean.clone(), torch.from_numpy(info)), p.factors[1:]


@pytest.mark.parametrize("batch", [1, 3])
def test_backends_agree_with_a_dense_prior(batch):
    p = _problems(batch)
    jp, rest = _dense_prior(p)
    a = solve_pgo(p.x0, rest, p.fixed, OPT, joint_prior=jp)  # NumPy backend (CPU, no grad)
    b = solve_pgo(p.x0, rest, p.fixed, OPT, differentiable=True, joint_prior=jp)  # torch
    assert torch.allclose(a.x, b.x.detach(), atol=1e-7)
    assert torch.allclose(a.joint_covariance, b.joint_covariance.detach(), atol=1e-8)


def test_joint_covariance_blocks_are_the_marginals_and_fixed_rows_zero():
    p = _problems(2)
    assert bool(p.fixed.any())  # anchor-free: robot 0 is the fixed reference
    jp, rest = _dense_prior(p, seed=3)
    out = solve_pgo(p.x0, rest, p.fixed, OPT, joint_prior=jp)
    m = p.x0.shape[1]
    full = out.joint_covariance.reshape(2, m, 4, m, 4)
    blocks = full.diagonal(dim1=1, dim2=3).permute(0, 3, 1, 2)
    assert torch.allclose(blocks, out.covariance, atol=1e-12)
    fixed4 = p.fixed.repeat_interleave(4, dim=1)
    assert float(out.joint_covariance[fixed4].abs().max()) == 0.0
    # symmetric positive definite on the free poses
    free = (~fixed4[0]).nonzero().squeeze(-1)
    sub = out.joint_covariance[0][free][:, free]
    assert torch.allclose(sub, sub.T, atol=1e-12)
    assert bool((torch.linalg.eigvalsh(sub) > 0).all())


def test_joint_prior_gradient_is_its_g_term():
    """H and g added by the prior are the exact Hessian and gradient of its cost (float64,
    autograd), across batch sizes."""
    for b in (1, 4):
        p = _problems(b, robots=4)
        jp, _ = _dense_prior(p, seed=b)
        x = (p.x0 + 0.3).requires_grad_(True)
        zero = torch.zeros(b, dtype=torch.float64)
        n = 4 * 4
        info = jp.masked(torch.zeros(b, 4, dtype=torch.bool))
        h, g, cost = jp.add_to(x, info, torch.zeros(b, n, n, dtype=torch.float64),
                               torch.zeros(b, n, dtype=torch.float64), zero)
        (grad,) = torch.autograd.grad(cost.sum(), x, create_graph=True)
        assert torch.allclose(grad.reshape(b, n), g, atol=1e-10)
        hess = torch.stack([torch.autograd.grad(grad.reshape(b, n)[:, i].sum(), x,
                                                retain_graph=True)[0].reshape(b, n)
                            for i in range(n)], dim=1)
        assert torch.allclose(hess, h, atol=1e-10)


def test_gradients_flow_through_the_joint_prior():
    p = _problems(2)
    jp, rest = _dense_prior(p)
    mean = jp.mean.clone().requires_grad_(True)
    out = solve_pgo(p.x0, rest, p.fixed, OPT, differentiable=True,
                    joint_prior=JointPrior(mean, jp.information))
    (g,) = torch.autograd.grad(out.x.square().sum(), mean)
    assert torch.isfinite(g).all() and float(g.abs().sum()) > 0


def test_joint_prior_input_errors():
    p = _problems(2)
    jp, rest = _dense_prior(p)
    with pytest.raises(ValueError, match="shape"):
        JointPrior(jp.mean[..., :3], jp.information)
    with pytest.raises(ValueError, match="information"):
        JointPrior(jp.mean, jp.information[:, :-1])
    bad = jp.information.clone()
    bad[:, 0, 1] += 1.0
    with pytest.raises(ValueError, match="symmetric"):
        JointPrior(jp.mean, bad)
    with pytest.raises(ValueError, match="batch"):
        solve_pgo(p.x0[:1], [], p.fixed[:1], OPT, joint_prior=jp)
    with pytest.raises(ValueError, match="joint_covariance"):
        LMOptions(covariance=False, joint_covariance=True)
    nan = jp.information.clone()
    nan[0, 0, 0] = float("nan")
    with pytest.raises(ValueError):
        JointPrior(jp.mean, nan)


# --- the tracker's joint covariances -------------------------------------------------------

from dataclasses import replace  # noqa: E402

from amber_env.measurements import OdometryMeasurements  # noqa: E402
from amber_loc.problem import REF_MAP  # noqa: E402
from amber_loc.trackers import PGOOptions, PGOTracker  # noqa: E402
from amber_loc.trackers.init import propagate, propagate_joint  # noqa: E402
from amber_loc.trackers.joint_state import ViewJointCovariance  # noqa: E402

from helpers_sim import record  # noqa: E402

Q = (0.1, 0.1, 1.0, 1.0)


@pytest.fixture(scope="module")
def lab_seq():
    return record("cluttered_lab", steps=25, camera={"clutter_rate": 0.0})


def _moving_frame(seq, t=5):
    frame = seq.frame(t)
    n = frame.layout.num_robots
    rng = np.random.default_rng(0)
    odo = OdometryMeasurements(rng.normal(0, 0.5, (n, 3)), rng.normal(0, 0.5, n),
                               np.ones(n, bool))
    return replace(frame, odometry=odo)


def _poses(n, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.normal(0, 2, (n, 3)), rng.uniform(-3, 3, n)])


def _blockdiag(cov):
    n = cov.shape[0]
    out = np.zeros((n, 4, n, 4))
    out[np.arange(n), :, np.arange(n), :] = cov
    return out.reshape(4 * n, 4 * n)


def test_joint_prediction_in_the_map_frame_is_the_marginal_one_blockwise(lab_seq):
    frame = _moving_frame(lab_seq)
    n = frame.layout.num_robots
    poses = _poses(n)
    cov = np.tile(np.diag([0.04, 0.05, 0.01, 0.02]), (n, 1, 1))
    _, marg = propagate(poses, cov, frame, 0.1, REF_MAP, *Q)
    joint = propagate_joint(_blockdiag(cov), poses, frame, 0.1, REF_MAP, *Q).reshape(n, 4, n, 4)
    idx = np.arange(n)
    assert np.allclose(joint[idx, :, idx, :], marg, atol=1e-15)
    off = joint.copy()
    off[idx, :, idx, :] = 0.0
    assert float(np.abs(off).max()) == 0.0


def test_reference_odometry_noise_moves_every_robot_together(lab_seq):
    """In a robot frame the joint prediction adds G Q_ref G^T: G from a numeric derivative of
    :func:`propagate` w.r.t. the reference's odometry (translation and turn over dt)."""
    frame = _moving_frame(lab_seq)
    n, dt, ref = frame.layout.num_robots, 0.1, 2
    poses = _poses(n, 1)
    poses[ref] = 0.0
    zero = np.zeros((n, 4, 4))
    base, _ = propagate(poses, zero, frame, dt, ref, 0, 0, 0, 0)
    g = np.zeros((4 * n, 4))
    eps = 1e-6
    for c in range(4):  # perturb the reference's velocity (x, y, z) or yaw rate by eps / dt
        o = frame.odometry
        vel, rate = o.velocity.copy(), o.yaw_rate.copy()
        if c < 3:
            vel[ref, c] += eps / dt
        else:
            rate[ref] += eps / dt
        f2 = replace(frame, odometry=OdometryMeasurements(vel, rate, o.valid))
        moved, _ = propagate(poses, zero, f2, dt, ref, 0, 0, 0, 0)
        d = moved - base
        d[:, 3] = np.angle(np.exp(1j * d[:, 3]))
        g[:, c] = d.ravel() / eps
    g[4 * ref:4 * ref + 4] = 0.0
    qv, qw = Q[0] ** 2 * dt, Q[1] ** 2 * dt
    want = g @ np.diag([qv, qv, qv, qw]) @ g.T
    got = propagate_joint(np.zeros((4 * n, 4 * n)), poses, frame, dt, ref, 0.0, 0.0, 0.0, 0.0)
    only_ref = propagate_joint(np.zeros((4 * n, 4 * n)), poses, frame, dt, ref, *Q) - \
        propagate_joint(np.zeros((4 * n, 4 * n)), poses, frame, dt, ref, 0.0, 0.0, 1.0, 1.0)
    assert float(np.abs(got).max()) == 0.0
    # the robots' own noise (valid odometry: q_vel, q_yaw) sits on the diagonal blocks only
    own = np.zeros((n, 4, n, 4))
    own[np.arange(n), :, np.arange(n), :] = propagate(poses, zero, frame, dt, ref, *Q)[1]
    assert np.allclose(only_ref, want + own.reshape(4 * n, 4 * n), atol=1e-7)
    k = [j for j in range(n) if j != ref]
    assert float(np.abs(want[4 * k[0]:4 * k[0] + 4, 4 * k[1]:4 * k[1] + 4]).max()) > 1e-4


def test_sync_decorrelates_an_edited_robot_and_keeps_the_others():
    n = 3
    jc = ViewJointCovariance(1, n)
    rng = np.random.default_rng(0)
    a = rng.normal(size=(4 * n, 4 * n))
    jc.cov[0] = a @ a.T + np.eye(4 * n)
    blocks = jc.blocks(0)
    marg = np.stack([blocks[j, :, j, :] for j in range(n)]).copy()
    jc.expected[0] = marg.copy()
    marg[1] = np.eye(4) * 9.0  # an edit (a re-initialized robot, say)
    before = jc.cov[0].copy()
    jc.sync(0, marg)
    b = jc.blocks(0)
    assert np.array_equal(b[1, :, 1, :], np.eye(4) * 9.0)
    assert float(np.abs(b[1, :, 0]).max()) == 0.0 and float(np.abs(b[2, :, 1]).max()) == 0.0
    assert np.array_equal(b[0, :, 2, :], before.reshape(n, 4, n, 4)[0, :, 2, :])
    assert np.array_equal(marg[0], b[0, :, 0, :])


@pytest.mark.parametrize("mode", ["all", "weak"])
def test_tracker_with_joint_prior_keeps_state_and_joint_blocks_equal(lab_seq, mode):
    tr = PGOTracker(PGOOptions(joint_prior=mode))
    tr.reset()
    for t in range(len(lab_seq)):
        est = tr.update(lab_seq.frame(t))
        assert np.isfinite(est.poses).all() and np.isfinite(est.cov).all()
        for v in range(tr.refs.size):
            b = tr._joint.blocks(v)
            diag = b[np.arange(b.shape[0]), :, np.arange(b.shape[0]), :]
            assert np.array_equal(diag, tr.cov[v])
            assert np.allclose(tr._joint.cov[v], tr._joint.cov[v].T, atol=1e-12)
    n = tr.poses.shape[1]
    off = tr._joint.cov[0].reshape(n, 4, n, 4).copy()
    off[np.arange(n), :, np.arange(n), :] = 0.0
    assert float(np.abs(off).max()) > 0.0  # correlations were kept


def test_joint_prior_is_off_by_default_and_validated():
    assert PGOOptions().joint_prior == "none"
    assert PGOTracker()._joint is None
    with pytest.raises(ValueError, match="joint_prior"):
        PGOOptions(joint_prior="yes")


def test_an_edit_before_the_prediction_is_not_undone():
    """A marginal edited between solve and prediction (the map-frame heading check resets a
    heading variance there) survives: the joint covariance is reconciled before it is
    predicted, so the predicted marginal is the edited one's prediction."""
    from amber_loc.trackers.init import propagate as marginal_propagate
    n = 2
    jc = ViewJointCovariance(1, n)
    cov = np.tile(np.diag([0.01, 0.01, 0.01, 0.001]), (n, 1, 1))
    jc.cov[0] = _blockdiag(cov)
    jc.cov[0][0:4, 4:8] = jc.cov[0][4:8, 0:4] = 0.001 * np.eye(4)
    jc.expected[0] = cov.copy()
    edited = cov.copy()
    edited[1, 3, 3] = 0.1  # the heading check's reset of robot 1
    poses = _poses(n, 2)
    odo = OdometryMeasurements(np.full((n, 3), 0.3), np.full(n, 0.2), np.ones(n, bool))

    class _F:
        odometry = odo
    _, after = marginal_propagate(poses, edited, _F, 0.1, REF_MAP, *Q)
    jc.propagate(0, poses, edited, after, _F, 0.1, REF_MAP, Q)
    b = jc.blocks(0)
    assert np.allclose(b[1, :, 1, :], after[1], atol=1e-15)
    assert float(np.abs(b[0, :, 1]).max()) == 0.0  # robot 1 lost its correlations
