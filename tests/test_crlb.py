"""The Cramer-Rao bound: matches the Monte-Carlo error of an efficient estimator."""

from dataclasses import replace

import numpy as np
from scipy.optimize import least_squares

from amber_env import swarm_v0
from amber_loc.crlb import frame_crlb
from amber_loc.problem import REF_MAP, build_problem


def _static_frame():
    env = swarm_v0.parallel_env("open_field", num_robots=1, tags_per_robot=1, num_anchors=8,
                                world={"obstacles": []})
    env.reset(seed=0)
    u = env.unwrapped
    g = u.ground_truth()
    return u.measurements(), g, np.column_stack([g.position, g.yaw])


def test_crlb_matches_monte_carlo_ml_estimate():
    frame, g, world = _static_frame()
    sigma = 0.05
    ok = frame.ranges.valid
    p = build_problem(frame, REF_MAP, truth=world)
    bound = frame_crlb(p, sigma ** 2, 1.0)[0]
    rng = np.random.default_rng(0)
    anchors = p.range_b
    tag = p.truth[0, :3] + p.range_a[0]
    true_r = np.linalg.norm(anchors - tag, axis=1)
    errs = []
    for _ in range(400):
        meas = true_r + sigma * rng.standard_normal(true_r.size)
        sol = least_squares(lambda x, m=meas: np.linalg.norm(anchors - x, axis=1) - m, tag + 0.1)
        errs.append(((sol.x - tag) ** 2).sum())
    assert ok.sum() == 8
    # z is observable here (anchors at two heights): the ML estimator is efficient.
    assert 0.8 * bound < np.mean(errs) < 1.25 * bound


def test_more_noise_or_fewer_anchors_raise_the_bound():
    frame, g, world = _static_frame()
    p = build_problem(frame, REF_MAP, truth=world)
    b1 = frame_crlb(p, 0.05 ** 2, 1.0)[0]
    assert abs(frame_crlb(p, 0.1 ** 2, 1.0)[0] - 4 * b1) < 1e-6 * b1  # scales with variance
    fewer = frame.ranges.valid.copy()
    fewer[np.nonzero(fewer)[0][:3]] = False
    p5 = build_problem(replace(frame, ranges=replace(frame.ranges, valid=fewer)), REF_MAP,
                       truth=world)
    assert frame_crlb(p5, 0.05 ** 2, 1.0)[0] > b1


def test_unmeasured_robot_has_infinite_bound_and_bearings_add_information():
    env = swarm_v0.parallel_env("cluttered_lab", tags_per_robot=3)  # no rotation gauge
    env.reset(seed=0)
    u = env.unwrapped
    f, g = u.measurements(), u.ground_truth()
    world = np.column_stack([g.position, g.yaw])
    with_b = frame_crlb(build_problem(f, 0, association=g.bearing_robot, truth=world),
                        0.05 ** 2, np.radians(0.3) ** 2)
    without = frame_crlb(build_problem(f, 0, truth=world), 0.05 ** 2, np.radians(0.3) ** 2)
    both = np.isfinite(with_b) & np.isfinite(without)
    assert both.any() and np.all(with_b[both] <= without[both] + 1e-12)
    cut = f.ranges.valid & (f.layout.sensor_owner[f.ranges.tx] != 2) & \
        (f.layout.sensor_owner[f.ranges.rx] != 2)
    p = build_problem(replace(f, ranges=replace(f.ranges, valid=cut)), 0, truth=world)
    assert np.isnan(frame_crlb(p, 0.05 ** 2, 1.0)[list(p.base_robots).index(2)])
