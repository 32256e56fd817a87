"""Every scenario file in configs/scenarios/ loads, runs, senses and renders."""

from pathlib import Path

import numpy as np
import pytest

from amber_env import load_config, swarm_v0
from amber_env.scripted import scripted_actions

SCENES = sorted(p.stem for p in (Path(__file__).parents[1] / "configs" / "scenarios")
                .glob("*.yaml"))


def test_there_are_scenarios():
    assert len(SCENES) >= 3


@pytest.mark.parametrize("scene", SCENES)
def test_scenario_runs(scene):
    cfg = load_config(scene)
    env = swarm_v0.parallel_env(scene, max_steps=30, render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    while env.agents:
        obs, rew, *_ = env.step(scripted_actions(cfg, obs))
        assert all(np.isfinite(list(rew.values())))
    f = env.unwrapped.measurements()
    assert f.ranges.valid.any()
    assert f.layout.num_anchors == cfg.anchors.count
    img = env.render()
    assert img.ndim == 3 and img.dtype == np.uint8 and img.std() > 0


def test_render_shows_nlos_and_estimates():
    env = swarm_v0.parallel_env("cluttered_lab", render_mode="rgb_array")
    env.reset(seed=0)
    u = env.unwrapped
    plain = env.render()
    g = u.ground_truth()
    n = u.cfg.num_robots
    u.set_render_estimate(g.position[:, :2] + 0.3, g.yaw, np.tile(np.eye(2) * 0.04, (n, 1, 1)))
    with_est = env.render()
    assert (plain != with_est).any()
    assert env.unwrapped.metadata["render_modes"] == ["rgb_array", "human"]
