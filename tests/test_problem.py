"""The unified problem: node/edge construction, frames, observability, batching."""

import numpy as np
import pytest

from amber_env import swarm_v0
from amber_loc.problem import (
    EDGE_TYPES,
    REF_MAP,
    batch_problems,
    build_all_references,
    build_problem,
    from_reference,
    to_reference,
)


def _frame(scenario="cluttered_lab", steps=3, **kw):
    env = swarm_v0.parallel_env(scenario, **kw)
    env.reset(seed=0)
    for _ in range(steps):
        env.step({a: np.zeros(env.action_space(a).shape) for a in env.agents})
    u = env.unwrapped
    g = u.ground_truth()
    return u.measurements(), g, np.column_stack([g.position, g.yaw])


def _world_points(poses, idx, offsets):
    c, s = np.cos(poses[idx, 3]), np.sin(poses[idx, 3])
    return poses[idx, :3] + np.stack([c * offsets[:, 0] - s * offsets[:, 1],
                                      s * offsets[:, 0] + c * offsets[:, 1], offsets[:, 2]], 1)


def _range_residuals(p):
    """True geometric distance minus measured range for every range edge of a problem."""
    pa = _world_points(p.truth, p.range_i, p.range_a)
    pb = np.where((p.range_j < 0)[:, None], p.range_b,
                  _world_points(p.truth, np.maximum(p.range_j, 0), p.range_b))
    return p.range_value - np.linalg.norm(pa - pb, axis=1)


def test_reference_transform_round_trip():
    rng = np.random.default_rng(0)
    poses, ref = rng.normal(size=(5, 4)), rng.normal(size=4)
    back = from_reference(to_reference(poses, ref), ref)
    np.testing.assert_allclose(back[:, :3], poses[:, :3], atol=1e-12)
    np.testing.assert_allclose(np.cos(back[:, 3] - poses[:, 3]), 1.0, atol=1e-12)
    assert np.allclose(to_reference(ref[None], ref), 0.0)


def test_map_reference_with_anchors_uses_anchors_as_fixed_nodes():
    frame, g, truth = _frame("open_field", num_robots=3, tags_per_robot=2)
    p = build_problem(frame, REF_MAP, truth=truth, prior=truth)
    assert p.num_base == 3 and np.array_equal(p.fixed_points, frame.layout.anchor_positions)
    assert p.range_value.size == frame.ranges.valid.sum()
    ok = frame.ranges.valid
    # The factor geometry reproduces the simulator's true antenna distances exactly.
    np.testing.assert_allclose(_range_residuals(p), frame.ranges.value[ok] - g.range_true[ok],
                               atol=1e-9)
    np.testing.assert_allclose(p.prior, truth)  # map frame = world frame
    assert set(p.edges()) == set(EDGE_TYPES)


def test_robot_reference_expresses_everything_in_its_body_frame():
    frame, g, truth = _frame()
    n = frame.layout.num_robots
    probs = build_all_references(frame, association=g.bearing_robot, truth=truth, prior=truth)
    assert [p.ref for p in probs] == list(range(n))
    for p in probs:
        assert p.ref not in p.base_robots and p.num_base == n - 1
        np.testing.assert_allclose(p.truth, to_reference(truth[p.base_robots], truth[p.ref]))
        slot = {(a, b): m for m, (a, b) in enumerate(zip(frame.ranges.tx, frame.ranges.rx))}
        idx = [slot.get((a, b), slot.get((b, a))) for a, b in zip(p.range_tx, p.range_rx)]
        np.testing.assert_allclose(_range_residuals(p),
                                   frame.ranges.value[idx] - g.range_true[idx], atol=1e-9)
        # bearings: the measured vector points at the true target in the observer's frame
        for ob, tg, vec in zip(p.bearing_obs, p.bearing_tgt, p.bearing_vec):
            o = np.zeros(4) if ob < 0 else p.truth[ob]
            t = np.zeros(4) if tg < 0 else p.truth[tg]
            d = t[:3] - o[:3]
            c, s = np.cos(o[3]), np.sin(o[3])
            body = np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])
            assert np.dot(body / np.linalg.norm(body), vec) > np.cos(np.radians(5))


def test_edge_types_and_counts():
    frame, g, truth = _frame()
    p = build_problem(frame, 0, association=g.bearing_robot)
    e = p.edges()
    t = frame.layout.tags_per_robot
    assert e[("Moving", "ext", "Base")][0].size == p.num_base * t
    fixed = (p.range_j < 0).sum()
    assert e[("Moving", "range", "Fixed")][0].size == fixed
    assert e[("Moving", "range", "Moving")][0].size == 2 * (p.range_value.size - fixed)
    n_bearing = sum(e[k][0].size for k in e if k[1] == "bearing")
    assert n_bearing == p.bearing_vec.shape[0]


def test_clutter_and_unmatched_detections_add_no_edges():
    frame, g, truth = _frame()
    assoc = np.full_like(g.bearing_robot, -1)
    assert build_problem(frame, 0, association=assoc).bearing_vec.shape == (0, 3)
    assert build_problem(frame, 0).bearing_vec.shape == (0, 3)


def test_observability_masks():
    # One tag, no bearings, no anchors: yaw unobservable and a rotation gauge about the ref.
    frame, g, truth = _frame(camera={"enabled": False})
    p = build_problem(frame, 0)
    assert p.rotation_gauge and not p.observable[:, 3].any()
    # Four tags at two heights: yaw observable; fixed ref tags span < Z_SPAN -> z masked.
    frame, g, truth = _frame(tags_per_robot=4, camera={"enabled": False})
    p = build_problem(frame, 0)
    assert p.observable[:, 3].all() and not p.rotation_gauge and not p.observable[:, 2].any()
    # Anchors at two heights: z observable in the map frame; coplanar anchors: not.
    frame, *_ = _frame("open_field", num_robots=2)
    assert build_problem(frame, REF_MAP).observable[:, 2].all()
    frame, *_ = _frame("open_field", num_robots=2, anchors={"heights": [1.0]})
    assert not build_problem(frame, REF_MAP).observable[:, 2].any()


def test_bad_reference_and_shapes_raise():
    frame, g, truth = _frame()
    with pytest.raises(ValueError, match="anchors"):
        build_problem(frame, REF_MAP)
    with pytest.raises(ValueError, match="ref=9"):
        build_problem(frame, 9)
    with pytest.raises(ValueError, match="prior"):
        build_problem(frame, 0, prior=np.zeros((2, 4)))
    with pytest.raises(ValueError, match="association"):
        build_problem(frame, 0, association=np.zeros((1, 1), int))


def test_invalid_ranges_and_unknown_ids_are_skipped():
    frame, g, truth = _frame()
    r = frame.ranges
    value = r.value.copy()
    value[0] = np.nan
    p = build_problem(frame, 0, range_value=value)
    assert np.isfinite(p.range_value).all()
    assert p.range_value.size == (r.valid & np.isfinite(value)).sum()  # NaN dropped


def test_batching_pads_and_preserves_each_problem():
    f1, g1, t1 = _frame("open_field", num_robots=3, tags_per_robot=2)
    f2, g2, t2 = _frame()
    probs = [build_problem(f1, REF_MAP, truth=t1), *build_all_references(f2, truth=t2,
                                                                         association=g2.
                                                                         bearing_robot)]
    b = batch_problems(probs)
    assert b.size == len(probs)
    for k, p in enumerate(probs):
        nb, ne = p.num_base, p.range_value.size
        assert b.base_mask[k].sum() == nb and b.range_mask[k].sum() == ne
        np.testing.assert_array_equal(b.range_value[k, :ne], p.range_value)
        np.testing.assert_array_equal(b.truth[k, :nb], p.truth)
        np.testing.assert_array_equal(b.bearing_vec[k, : p.bearing_vec.shape[0]], p.bearing_vec)
        assert not b.range_mask[k, ne:].any()
    with pytest.raises(ValueError):
        batch_problems([])


def test_more_tags_than_fixed_points():
    """Map frame with one anchor and three tags per robot: indices of both kinds mix safely."""
    from amber_loc.problem import build_problem

    from helpers_sim import record
    seq = record("open_field", steps=3, seed=0, num_robots=2, num_anchors=1, tags_per_robot=3,
                 task="formation")
    for t in range(len(seq)):
        prob = build_problem(seq.frame(t), ref=-1)
        to_fixed = prob.range_j < 0
        np.testing.assert_allclose(prob.range_b[to_fixed], np.broadcast_to(
            seq.layout.anchor_positions[0], prob.range_b[to_fixed].shape))


def test_bearing_weights_follow_the_detections():
    """Per-detection weights (a matcher's match probabilities) land on their bearing edges."""
    from amber_loc.problem import build_problem

    from helpers_sim import record
    seq = record("cluttered_lab", steps=30, seed=2, num_robots=4, tags_per_robot=2)
    t = next(t for t in range(len(seq)) if seq.truth(t).bearing_robot.max() >= 0)
    f, g = seq.frame(t), seq.truth(t)
    w = np.random.default_rng(0).random(f.bearings.valid.shape)
    prob = build_problem(f, ref=0, association=g.bearing_robot, bearing_weight=w)
    plain = build_problem(f, ref=0, association=g.bearing_robot)
    obs, slot = np.nonzero(f.bearings.valid & (g.bearing_robot >= 0))
    assert prob.bearing_weight.size == plain.bearing_weight.size > 0
    np.testing.assert_allclose(np.sort(prob.bearing_weight), np.sort(w[obs, slot]))
    np.testing.assert_allclose(plain.bearing_weight, 1.0)


def test_batched_grid_assembly_equals_dense_for_differing_views(monkeypatch):
    """Every robot's own view: the problems' rows differ, so the solver groups each problem's
    pair rows by its own keys (_grid_batched); the result equals the dense product's."""
    import torch

    import amber_loc.pgo.solver as solver_module
    from amber_loc.pgo import LMOptions, solve_pgo
    from amber_loc.trackers.pgo import PGOOptions, associate_nearest, batch_factors

    env = swarm_v0.parallel_env("open_field", num_robots=12, num_anchors=0, tags_per_robot=2,
                                task="formation")
    env.reset(seed=0)
    for _ in range(2):
        env.step({a: np.zeros(env.action_space(a).shape) for a in env.agents})
    u = env.unwrapped
    frame, g = u.measurements(), u.ground_truth()
    truth = np.column_stack([g.position, g.yaw])
    rng = np.random.default_rng(0)
    value = frame.ranges.value.copy()
    problems = []
    for ref in range(12):
        prior = truth + rng.normal(0.0, 0.2, truth.shape)
        val = np.where(rng.random(value.shape) < 0.15, np.nan, value)  # per-view dropouts
        problems.append(build_problem(frame, ref, prior=prior, ref_pose=prior[ref] * 0,
                                      range_value=val,
                                      association=associate_nearest(frame, truth, 0.99)))
    batch = batch_problems(problems)
    x0, factors, fixed = batch_factors(batch, PGOOptions())
    system = solver_module._System(x0, fixed, factors, reuse_buffer=True)
    assert any(grp.grid is not None for grp in system.groups)
    out = {}
    for name, limit in (("grid", 10), ("dense", 10 ** 9)):
        monkeypatch.setattr(solver_module, "_GRID_MIN_POSES", limit)
        out[name] = solve_pgo(x0, factors, fixed, LMOptions(max_iterations=5))
    a, b = out["grid"], out["dense"]
    assert torch.allclose(a.cost_history, b.cost_history, rtol=1e-10, atol=1e-12)
    assert torch.allclose(a.x, b.x, rtol=0, atol=1e-9)
    assert torch.allclose(a.covariance, b.covariance, rtol=1e-8, atol=1e-12)
    assert torch.equal(a.iterations, b.iterations)
