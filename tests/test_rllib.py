"""RLlib smoke run (skipped unless the optional extra ``rllib`` is installed)."""

import numpy as np
import pytest

pytest.importorskip("ray.rllib")


def test_rllib_ppo_parameter_sharing_smoke():
    import ray

    from agents.rllib import SHARED, build_ppo, env_creator
    env = env_creator({"num_robots": 2, "max_steps": 20, "tracker": "oracle"})
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"robot_0", "robot_1"}
    algo = build_ppo({"num_robots": 2, "max_steps": 20, "tracker": "noisy-oracle", "seed": 0},
                     train_batch=128, minibatch=64, epochs=1)
    try:
        result = algo.train()
        assert result["num_env_steps_sampled_lifetime"] >= 128 or \
            result["env_runners"]["num_env_steps_sampled_lifetime"] >= 128
        module = algo.get_module(SHARED)
        assert module is not None
        assert np.isfinite(result["env_runners"].get("episode_return_mean", 0.0))
    finally:
        algo.stop()
        ray.shutdown()
