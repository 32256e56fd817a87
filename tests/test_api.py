"""PettingZoo conformance of swarm_v0 over several configurations, spaces, pickling."""

import pickle

import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test

from amber_env import swarm_v0

from conftest import frame_arrays, random_actions

CONFIGS = [
    dict(num_robots=1, tags_per_robot=1, num_anchors=4, task="navigation"),
    dict(num_robots=1, tags_per_robot=4, num_anchors=8, task="navigation"),
    dict(num_robots=4, tags_per_robot=1, num_anchors=0, task="formation"),
    dict(num_robots=4, tags_per_robot=4, num_anchors=8, task="navigation"),
    dict(num_robots=16, tags_per_robot=1, num_anchors=8, task="navigation"),
    dict(num_robots=16, tags_per_robot=4, num_anchors=0, task="formation"),
    dict(scenario="aerial_field", num_robots=4),
    dict(scenario="cluttered_lab", robot={"drive": "holonomic"}),
]
IDS = [f"cfg{i}" for i in range(len(CONFIGS))]


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("kw", CONFIGS, ids=IDS)
def test_parallel_api(kw):
    parallel_api_test(swarm_v0.parallel_env(max_steps=40, **kw), num_cycles=50)


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("kw", CONFIGS, ids=IDS)
def test_aec_api(kw):
    api_test(swarm_v0.env(max_steps=40, **kw), num_cycles=50)


def test_module_surface():
    assert set(swarm_v0.__all__) == {"env", "parallel_env", "raw_env"}
    assert swarm_v0.raw_env.metadata["name"] == "swarm_v0"
    assert "Version history" in swarm_v0.__doc__
    aec = swarm_v0.env(num_robots=3)
    aec.reset(seed=0)
    assert aec.unwrapped.measurements().layout.num_robots == 3  # AEC reaches the core env


@pytest.mark.parametrize("kw", CONFIGS[:4], ids=IDS[:4])
def test_spaces_are_stable_and_contain_observations(kw, rng):
    env = swarm_v0.parallel_env(**kw)
    a = env.possible_agents[0]
    assert env.observation_space(a) is env.observation_space(a)
    assert env.action_space(a) is env.action_space(a)
    obs, _ = env.reset(seed=0)
    for _ in range(20):
        for agent, o in obs.items():
            assert env.observation_space(agent).contains(o), agent
        obs, *_ = env.step(random_actions(env, rng))


def test_pickle_round_trip_continues_identically(rng):
    env = swarm_v0.parallel_env("cluttered_lab")
    env.reset(seed=3)
    for _ in range(5):
        env.step(random_actions(env, rng))
    clone = pickle.loads(pickle.dumps(env))
    for _ in range(20):
        acts = random_actions(env, rng)
        o1, r1, *_ = env.step(acts)
        o2, r2, *_ = clone.step(acts)
        assert r1 == r2
        for a in o1:
            np.testing.assert_array_equal(o1[a], o2[a])
        f1, f2 = frame_arrays(env), frame_arrays(clone)
        for k in f1:
            np.testing.assert_array_equal(f1[k], f2[k], err_msg=k)
