"""Lockstep stepping of localization-wrapped envs (amber_loc.lockstep, wrapper.replicate)."""

import numpy as np
import pytest

from amber_env import swarm_v0
from amber_env.scripted import scripted_actions
from amber_loc.lockstep import batch_key, step_many
from amber_loc.wrappers import LocalizationWrapper


def _env(robots=3, steps=12):
    return swarm_v0.parallel_env("cluttered_lab", num_robots=robots, max_steps=steps)


def _copies(tracker, n, **kw):
    first = LocalizationWrapper(_env(), tracker, seed=0, **kw)
    return [first] + [first.replicate(_env(), seed=0) for _ in range(n - 1)]


def _run(wrappers, lockstep, seeds):
    """Per wrapper the observations of every step (scripted actions)."""
    obs = [w.reset(seed=s)[0] for w, s in zip(wrappers, seeds)]
    seen = [[] for _ in wrappers]
    while all(w.agents for w in wrappers):
        acts = [scripted_actions(w.unwrapped.cfg, o) for w, o in zip(wrappers, obs)]
        out = step_many(wrappers, acts) if lockstep else [w.step(a)
                                                          for w, a in zip(wrappers, acts)]
        obs = [o[0] for o in out]
        for k, o in enumerate(obs):
            seen[k].append(np.stack([o[a] for a in sorted(o)]))
    return [np.stack(s) for s in seen]


@pytest.mark.parametrize("tracker", ["pgo", "anyamber"])
def test_step_many_equals_stepping_each_and_batches_the_trackers(tracker, torch_one_thread):
    seeds = [5, 6, 7]
    single = _copies(tracker, 3)
    alone = _run(single, False, seeds)
    wrappers = _copies(tracker, 3)
    together = _run(wrappers, True, seeds)
    for a, b in zip(alone, together):
        np.testing.assert_allclose(b, a, atol=1e-5)
    # three trackers (each with its start hypotheses while they run) in one batch
    assert wrappers[0].estimate.info["batched"] == 3 * single[0].estimate.info["batched"]
    assert len({batch_key(w.tracker) for w in wrappers}) == 1


def test_replicate_keeps_the_settings_and_shares_the_networks():
    first = LocalizationWrapper(_env(), "anyamber", covariance_features=True, range_bias=0.12)
    copy = first.replicate(_env())
    assert copy.tracker is not first.tracker and copy.tracker.model is first.tracker.model
    assert copy.tracker.aopt == first.tracker.aopt
    assert (copy.tracker_name, copy.range_bias, copy.covariance_features) == ("anyamber", 0.12,
                                                                              True)
    assert copy.tracker_options == first.tracker_options
    assert copy.observation_space("robot_0") == first.observation_space("robot_0")
    fresh = first.replicate()  # around a new SwarmEnv of the same config
    assert fresh.env is not first.env and fresh.unwrapped.cfg == first.unwrapped.cfg
    outer = LocalizationWrapper(copy, "oracle")  # not right around a SwarmEnv
    with pytest.raises(ValueError, match="pass env"):
        outer.replicate()
    oracle = LocalizationWrapper(_env(), "noisy-oracle", sigma_m=0.3).replicate(_env())
    assert oracle.tracker.sigma[0] == 0.3 and batch_key(oracle.tracker) is None


def test_trackers_that_cannot_batch_step_alone_with_the_same_result():
    seeds = [1, 2]
    single = [LocalizationWrapper(_env(), "pgo", seed=0), LocalizationWrapper(_env(), "ekf")]
    mixed = [LocalizationWrapper(_env(), "pgo", seed=0), LocalizationWrapper(_env(), "ekf")]
    want = _run(single, False, seeds)
    for a, b in zip(want, _run(mixed, True, seeds)):
        np.testing.assert_array_equal(a, b)
    assert batch_key(mixed[1].tracker) is None  # the EKF updated on its own
    assert mixed[0].estimate.info["batched"] == single[0].estimate.info["batched"]


def test_step_many_refuses_bad_input():
    w = LocalizationWrapper(_env(), "oracle")
    w.reset(seed=0)
    with pytest.raises(ValueError, match="1 wrappers but 2 action dicts"):
        step_many([w], [{}, {}])
    with pytest.raises(ValueError, match="same wrapper twice"):
        step_many([w, w], [{}, {}])
