"""LocalizationWrapper: the belief swap, noisy trackers, API conformance, determinism,
covariance features and the online fine-tuning hook."""

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from amber_env import swarm_v0
from amber_env.scripted import scripted_actions
from amber_loc.problem import REF_MAP
from amber_loc.trackers.base import Estimate
from amber_loc.wrappers import (
    LocalizationWrapper,
    NoisyOracleTracker,
    get_tracker,
    truth_in_views,
)


def _pair(scenario, tracker, steps=20, robots=4, **kw):
    plain = swarm_v0.parallel_env(scenario, num_robots=robots, max_steps=steps)
    wrapped = LocalizationWrapper(swarm_v0.parallel_env(scenario, num_robots=robots,
                                                        max_steps=steps), tracker, **kw)
    return plain, wrapped


@pytest.mark.parametrize("scenario", ["cluttered_lab", "open_field"])
def test_oracle_observations_equal_the_plain_env(scenario):
    plain, wrapped = _pair(scenario, "oracle")
    oa, _ = plain.reset(seed=3)
    ob, infos = wrapped.reset(seed=3)
    assert all(np.allclose(oa[a], ob[a], atol=1e-5) for a in oa)
    while plain.agents:
        act = scripted_actions(plain.cfg, oa)
        oa, ra, *_ = plain.step(act)
        ob, rb, _, _, infos = wrapped.step(act)
        assert oa.keys() == ob.keys() and ra == rb
        for a in oa:
            np.testing.assert_allclose(oa[a], ob[a], atol=1e-5)
            assert infos[a]["loc_error_m"] == pytest.approx(0.0, abs=1e-9)


def test_noisy_oracle_differs_by_the_reported_error():
    sigma = 0.3
    plain, wrapped = _pair("cluttered_lab", "noisy-oracle", sigma_m=sigma, sigma_yaw=0.0)
    oa, _ = plain.reset(seed=0)
    ob, _ = wrapped.reset(seed=0)
    errs, diffs = [], []
    while plain.agents:
        act = scripted_actions(plain.cfg, oa)
        oa, *_ = plain.step(act)
        ob, _, _, _, infos = wrapped.step(act)
        u = wrapped.unwrapped
        g = u.ground_truth()
        est = wrapped.estimate
        true = truth_in_views(np.column_stack([g.position, g.yaw]), est.refs)
        for i, a in enumerate(u.possible_agents):
            v = est.view_of(i)
            d = np.linalg.norm(est.poses[v, :, :3] - true[v, :, :3], axis=1)
            d = np.delete(d, i) if est.refs[v] != REF_MAP else d
            assert infos[a]["loc_error_m"] == pytest.approx(np.sqrt(np.mean(d ** 2)))
            errs.append(infos[a]["loc_error_m"])
            diffs.append(np.abs(oa[a] - ob[a]).max())
    # x, y each N(0, sigma^2): RMS planar error sigma * sqrt(2)
    assert np.sqrt(np.mean(np.square(errs))) == pytest.approx(sigma * np.sqrt(2), rel=0.2)
    assert np.mean(diffs) > 0.1 * sigma
    # zero noise is the oracle again
    plain, wrapped = _pair("cluttered_lab", "noisy-oracle", sigma_m=0.0, sigma_yaw=0.0)
    oa, _ = plain.reset(seed=0)
    ob, _ = wrapped.reset(seed=0)
    assert all(np.allclose(oa[a], ob[a], atol=1e-5) for a in oa)


@pytest.mark.parametrize("tracker,cov", [("oracle", False), ("pgo", True),
                                         ("noisy-oracle", True)])
def test_parallel_api(tracker, cov):
    env = LocalizationWrapper(swarm_v0.parallel_env("cluttered_lab", num_robots=3,
                                                    max_steps=15), tracker,
                              covariance_features=cov, seed=0)
    parallel_api_test(env, num_cycles=20)


@pytest.mark.parametrize("tracker", ["pgo", "noisy-oracle"])
def test_covariance_features_space_and_values(tracker):
    env = LocalizationWrapper(swarm_v0.parallel_env("cluttered_lab", num_robots=4,
                                                    max_steps=10), tracker,
                              covariance_features=True, seed=0)
    space = env.observation_space("robot_1")
    assert space is env.observation_space("robot_1")
    k = env.unwrapped.k
    assert space.shape == (env.unwrapped.obs_dim + 2 + k,)
    obs, _ = env.reset(seed=0)
    for _ in range(5):
        obs, *_ = env.step({a: env.action_space(a).sample() * 0 for a in env.agents})
    for a, x in obs.items():
        assert space.contains(x), a
        assert (x[-k:] > 0).any()
        if tracker == "noisy-oracle":  # a robot-frame view knows its own pose
            assert x[-(2 + k)] < 1e-3
            if a != "robot_0":
                assert x[-(1 + k)] == pytest.approx(0.2 * np.sqrt(2), rel=1e-3)


def test_deterministic_under_a_seed():
    def run(seed):
        env = LocalizationWrapper(swarm_v0.parallel_env("cluttered_lab", num_robots=4,
                                                        max_steps=50), "pgo", seed=seed)
        obs, _ = env.reset(seed=7)
        out = []
        while env.agents:
            obs, _, _, _, infos = env.step(scripted_actions(env.unwrapped.cfg, obs))
            out.append((np.stack(list(obs.values())), [i["loc_error_m"] for i in infos.values()]))
        return out
    a, b = run(0), run(0)
    assert len(a) == 50
    for (oa, ea), (ob, eb) in zip(a, b):
        np.testing.assert_array_equal(oa, ob)
        np.testing.assert_array_equal(ea, eb)


def test_noisy_oracle_seeded_from_reset_seed_and_wrapper_seed():
    def first(seed, wseed, again=False):
        env = LocalizationWrapper(swarm_v0.parallel_env("cluttered_lab", num_robots=3),
                                  "noisy-oracle", seed=wseed)
        obs = env.reset(seed=seed)[0]
        return (env.reset()[0] if again else obs)["robot_1"]
    np.testing.assert_array_equal(first(1, 0), first(1, 5))  # the reset seed wins
    assert not np.array_equal(first(1, 0), first(2, 0))
    # a reset without a seed draws the tracker seed from the wrapper's seed
    np.testing.assert_array_equal(first(1, 4, again=True), first(1, 4, again=True))
    assert not np.array_equal(first(1, 4, again=True), first(1, 5, again=True))


def test_tracker_registry_errors():
    with pytest.raises(ValueError, match="allowed"):
        get_tracker("nope")
    with pytest.raises(ValueError, match="noisy-oracle"):
        get_tracker("noisy-oracle", bogus=1)
    with pytest.raises(ValueError, match="sigma_m"):
        NoisyOracleTracker(sigma_m=-1.0)
    try:
        tracker = get_tracker("anyamber")
    except ValueError as err:
        assert "anyamber" in str(err)
    else:
        assert hasattr(tracker, "update")
    with pytest.raises(TypeError):
        LocalizationWrapper(swarm_v0.parallel_env("cluttered_lab", num_robots=2), object())


def test_anyamber_options_by_name():
    """``anyamber`` takes AnyAmberOptions and PGOOptions fields by name (as evaluate's
    ``anyamber:range_mode=raw``); an unknown one is named in the error with what is allowed."""
    tracker = get_tracker("anyamber", range_mode="raw", association="none", seed=3)
    assert tracker.aopt.range_mode == "raw" and tracker.opt.association == "none"
    assert tracker.seed == 3
    with pytest.raises(ValueError, match="unknown options \\['bogus'\\].*range_mode"):
        get_tracker("anyamber", bogus=1)


class BiasedTracker:
    """Truth plus a constant offset that ``finetune_step`` learns away from the buffer."""

    name = "biased"
    needs_truth = True

    def __init__(self, bias=1.0, rate=0.5):
        self.bias, self.rate, self.calls = np.array([bias, -bias, 0.0]), rate, 0

    def reset(self):
        pass

    def update(self, frame, truth=None):
        world = np.column_stack([truth.position, truth.yaw])
        n = world.shape[0]
        refs = np.arange(n)
        poses = truth_in_views(world, refs)
        poses[..., :3] += self.bias
        poses[refs, refs] = 0.0
        cov = np.broadcast_to(np.eye(4), (n, n, 4, 4)).copy()
        return Estimate(frame.time, refs, poses, cov, np.ones((n, n), bool))

    def finetune_step(self, buffer):
        assert buffer and all(len(item) == 2 for item in buffer)
        self.calls += 1
        self.bias = self.bias * (1 - self.rate)  # a gradient step on the mean offset
        return float(np.sum(self.bias ** 2))


def test_online_finetuning_hook_lowers_rmse():
    tracker = BiasedTracker()
    env = LocalizationWrapper(swarm_v0.parallel_env("cluttered_lab", num_robots=3,
                                                    max_steps=60), tracker,
                              finetune_every=10, buffer_size=8)
    obs, _ = env.reset(seed=0)
    while env.agents:
        obs, *_ = env.step(scripted_actions(env.unwrapped.cfg, obs))
    log = env.finetune_log
    assert tracker.calls == len(log) == 6
    assert len(env.buffer) == 8
    rmse = [row["rmse_m"] for row in log]
    assert rmse[-1] < 0.1 * rmse[0]
    assert all(b < a for a, b in zip(rmse, rmse[1:]))


@pytest.mark.parametrize("bias_mean", [0.15, 0.4])
def test_range_bias_calibration_finds_the_sensor_offset(bias_mean):
    """The calibration run's median line-of-sight range error is the configured mean offset
    (per-pair spread 0.08 m, four episodes of 50 steps)."""
    from amber_loc.wrappers import calibrate_range_bias
    cfg = swarm_v0.parallel_env("anchored_lab", uwb={"bias_mean": bias_mean}).cfg
    assert abs(calibrate_range_bias(cfg) - bias_mean) < 0.04
    silent = swarm_v0.parallel_env("anchored_lab", uwb={"enabled": False}).cfg
    assert calibrate_range_bias(silent) == 0.0  # no range to calibrate on


def test_range_bias_reaches_the_named_trackers_and_lowers_the_error():
    """Named trackers get the calibrated bias unless their options set one; an explicit number
    or None is passed through; in the anchored lab the calibrated PGO tracker is clearly more
    accurate than the uncalibrated one on the same episode."""
    def run(**kw):
        env = LocalizationWrapper(swarm_v0.parallel_env("anchored_lab", max_steps=60), "pgo",
                                  seed=0, **kw)
        obs, _ = env.reset(seed=3)
        errs = []
        while env.agents:
            obs, _, _, _, infos = env.step(scripted_actions(env.unwrapped.cfg, obs))
            errs.append(np.nanmean([i["loc_error_m"] for i in infos.values()]))
        return env, float(np.mean(errs[20:]))
    cal, err_cal = run()
    raw, err_raw = run(range_bias=None)
    assert 0.1 < cal.range_bias < 0.2 and cal.tracker.opt.bias == cal.range_bias
    assert raw.range_bias is None and raw.tracker.opt.bias == 0.0
    assert err_cal < 0.7 * err_raw, (err_cal, err_raw)
    env = swarm_v0.parallel_env("anchored_lab")
    assert LocalizationWrapper(env, "ekf", range_bias=0.3).tracker.opt.bias == 0.3
    assert LocalizationWrapper(env, "pgo", bias=0.05).tracker.opt.bias == 0.05
    assert LocalizationWrapper(env, "oracle").range_bias is None
    for bad in ("auto", float("nan"), True):
        with pytest.raises(ValueError, match="range_bias"):
            LocalizationWrapper(env, "pgo", range_bias=bad)


def test_loop_options_reach_a_named_tracker_in_anchor_free_envs_unless_set_or_off():
    env = swarm_v0.parallel_env("cluttered_lab", num_robots=2)
    wrapped = LocalizationWrapper(env, "anyamber", range_bias=None)
    opt = wrapped.tracker.opt
    assert (opt.heading_fit_misfit, opt.revote_frames) == (0.25, 3)
    assert wrapped.tracker_options == {"heading_fit_misfit": 0.25, "revote_frames": 3}
    opt = LocalizationWrapper(env, "anyamber", range_bias=None, revote_frames=4).tracker.opt
    assert (opt.heading_fit_misfit, opt.revote_frames) == (0.25, 4)
    opt = LocalizationWrapper(env, "anyamber", range_bias=None, loop_options=False).tracker.opt
    assert (opt.heading_fit_misfit, opt.revote_frames) == (None, 2)
    assert LocalizationWrapper(env, "pgo", range_bias=None).tracker.opt.heading_fit_misfit is None
    anchored = swarm_v0.parallel_env("anchored_lab", num_robots=2)
    opt = LocalizationWrapper(anchored, "anyamber", range_bias=None).tracker.opt
    assert (opt.heading_fit_misfit, opt.revote_frames) == (None, 2)
    with pytest.raises(TypeError, match="loop_options='yes'"):
        LocalizationWrapper(env, "pgo", loop_options="yes")
