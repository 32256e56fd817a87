"""Multi-step determinism: same seed -> identical measurements and truth for 200 steps."""

import numpy as np

from amber_env import swarm_v0

from conftest import frame_arrays


def _rollout(seed, steps=200, scenario="cluttered_lab", **kw):
    env = swarm_v0.parallel_env(scenario, max_steps=steps + 10, **kw)
    env.reset(seed=seed)
    act_rng = np.random.default_rng(99)  # the same actions for every rollout
    frames = [frame_arrays(env)]
    for _ in range(steps):
        env.step({a: act_rng.uniform(-1, 1, 2) for a in env.agents})
        frames.append(frame_arrays(env))
    return frames


def _equal(fa, fb):
    return all(np.array_equal(x[k], y[k]) for x, y in zip(fa, fb) for k in x)


def test_same_seed_identical_for_200_steps():
    a, b = _rollout(7), _rollout(7)
    assert len(a) == len(b) == 201
    for t, (x, y) in enumerate(zip(a, b)):
        for k in x:
            np.testing.assert_array_equal(x[k], y[k], err_msg=f"step {t} field {k}")


def test_different_seeds_differ():
    a, b = _rollout(7, steps=20), _rollout(8, steps=20)
    assert not np.array_equal(a[0]["gt.position"], b[0]["gt.position"])
    assert not np.array_equal(a[-1]["r.value"], b[-1]["r.value"])


def test_anchor_scene_with_random_obstacles_is_deterministic():
    kw = dict(num_robots=6, num_anchors=8, task="navigation",
              world={"random_obstacles": 5})
    assert _equal(_rollout(1, 60, None, **kw), _rollout(1, 60, None, **kw))


def test_reseeding_reproduces_and_unseeded_reset_moves_on():
    env = swarm_v0.parallel_env("cluttered_lab")
    env.reset(seed=5)
    first = frame_arrays(env)
    env.reset()
    second = frame_arrays(env)
    env.reset(seed=5)
    third = frame_arrays(env)
    assert not np.array_equal(first["gt.position"], second["gt.position"])
    for k in first:
        np.testing.assert_array_equal(first[k], third[k], err_msg=k)


def test_no_global_random_state_used():
    np.random.seed(0)  # noqa: NPY002 - global state must not matter
    a = _rollout(3, steps=10)
    np.random.seed(12345)  # noqa: NPY002
    np.random.rand(100)  # noqa: NPY002
    b = _rollout(3, steps=10)
    assert _equal(a, b)
