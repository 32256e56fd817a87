"""The scripted controller's escape from obstacles (``escape``, :mod:`amber_env.scripted`) and
its ``scripted:escape=RAD`` policy spec."""

import numpy as np
import pytest

from agents.config import TrainConfig
from agents.episodes import run_episode
from agents.evaluate import evaluate, load_policy, make_env
from amber_env import swarm_v0
from amber_env.scripted import scripted_action_array, scripted_actions
from amber_env.tasks.base import EXTRA, ODOM, OWN, TARGET

T0, E0 = OWN + ODOM, OWN + ODOM + TARGET


def _follower(cfg, forward_speed: float, leader: bool = False) -> np.ndarray:
    """One observation row, no neighbours: the target 2 m straight ahead, the measured
    forward speed ``forward_speed`` (m/s)."""
    x = np.zeros((1, OWN + ODOM + TARGET + EXTRA), np.float32)
    x[0, T0:T0 + 4] = (2.0, 0.0, 0.0, 2.0)
    x[0, OWN] = forward_speed
    if leader:
        x[0, E0:E0 + 3] = (1.0, 0.5, 0.1)
    return x


def test_escape_off_is_the_default_controller():
    env = swarm_v0.parallel_env("cluttered_lab", num_robots=4)
    obs, _ = env.reset(seed=5)
    for _ in range(3):  # moving robots, measured odometry non-zero
        obs, *_ = env.step(scripted_actions(env.unwrapped.cfg, obs))
    base = scripted_actions(env.unwrapped.cfg, obs)
    off = scripted_actions(env.unwrapped.cfg, obs, escape=0.0)
    for a in obs:
        np.testing.assert_array_equal(base[a], off[a])


def test_escape_turns_only_a_pinned_follower_and_to_the_left():
    cfg = swarm_v0.parallel_env("cluttered_lab", num_robots=4).unwrapped.cfg
    pinned = _follower(cfg, 0.0)
    plain, esc = (scripted_action_array(cfg, pinned, escape=e)[0] for e in (0.0, 1.5))
    assert plain[1] == 0.0 and esc[1] > 0.5, (plain, esc)  # turns left (positive yaw rate)
    assert esc[0] < plain[0]  # slows while turning
    right = scripted_action_array(cfg, pinned, escape=-1.5)[0]
    assert right[1] < -0.5
    moving = _follower(cfg, cfg.robot.max_speed)  # driving freely: no escape
    np.testing.assert_array_equal(scripted_action_array(cfg, moving, escape=1.5),
                                  scripted_action_array(cfg, moving))
    holo = swarm_v0.parallel_env("cluttered_lab", num_robots=4, robot={"drive": "holonomic"})
    with pytest.raises(ValueError, match="escape=1.5 needs robot.drive='unicycle'"):
        scripted_action_array(holo.unwrapped.cfg, np.zeros((1, 16), np.float32), escape=1.5)
    with pytest.raises(ValueError, match=r"escape=4.0 must be a number in \[-pi, pi\]"):
        scripted_action_array(cfg, pinned, escape=4.0)  # a direct call is checked too
    lead = _follower(cfg, 0.0, leader=True)  # the leader tracks its command regardless
    np.testing.assert_array_equal(scripted_action_array(cfg, lead, escape=1.5),
                                  scripted_action_array(cfg, lead))


def test_escape_frees_a_follower_pinned_against_a_box():
    """Seed 1063 of the cluttered lab: without escape follower 2 pushes into a box from step
    ~150 to the end (7.9 m from its slot); with escape it slides round it and the episode is
    won."""
    errors = {}
    for spec in ("scripted", "scripted:escape=1.5"):
        runner = load_policy(spec)
        env = make_env(runner, "cluttered_lab", 4, "oracle", 0, None)
        won = run_episode(runner, env, 1063)["success"]
        st = env.unwrapped.world.state()
        slots = env.unwrapped.task.slot_world(st.position, st.yaw)
        errors[spec] = (won, np.linalg.norm(st.position[2, :2] - slots[2], axis=-1))
    assert errors["scripted"][0] == 0.0 and errors["scripted"][1] > 2.0, errors
    assert errors["scripted:escape=1.5"][0] == 1.0 and errors["scripted:escape=1.5"][1] < 0.3


def test_scripted_policy_spec_names_rows_and_rejects_bad_options():
    runner = load_policy("scripted:escape=1.5")
    assert runner.escape == 1.5 and runner.name == "scripted:escape=1.5"
    assert load_policy("scripted").escape == 0.0
    res = evaluate("scripted:escape=1.5", ["oracle"], episodes=1, robots=[2], max_steps=5)
    assert res["results"][0]["policy"] == "scripted:escape=1.5"
    with pytest.raises(ValueError, match=r"unknown option.*gain.*escape=RAD"):
        load_policy("scripted:gain=2")
    for bad, shown in (("true", "True"), ("9", "9"), ("abc", "'abc'")):
        with pytest.raises(ValueError, match=rf"escape={shown} must be a number in \[-pi, pi\]"):
            load_policy(f"scripted:escape={bad}")


def test_dagger_teacher_accepts_the_scripted_spec():
    cfg = TrainConfig(dagger_rounds=1, dagger_teacher="scripted:escape=1.5")
    assert cfg.dagger_teacher == "scripted:escape=1.5"
    with pytest.raises(ValueError, match="scripted:escape=RAD"):
        TrainConfig(dagger_rounds=1, dagger_teacher="scriptedx")
    for bad, shown in (("scripted:gain=2", "unknown option 'gain=2'"),
                       ("scripted:escape=9", "escape=9 must be a number")):
        with pytest.raises(ValueError, match=rf"TrainConfig.dagger_teacher='{bad}': .*{shown}"):
            TrainConfig(dagger_rounds=1, dagger_teacher=bad)
