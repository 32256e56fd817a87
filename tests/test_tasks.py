"""Tasks: solvable with the scripted controller, observations follow the belief."""

import numpy as np
import pytest

from amber_env import Belief, swarm_v0
from amber_env.scripted import scripted_actions
from amber_env.tasks import TASKS, Task, formation_slots


def _run(env, steps, seed=0):
    obs, _ = env.reset(seed=seed)
    hist = []
    for _ in range(steps):
        if not env.agents:
            break
        obs, rew, term, trunc, infos = env.step(scripted_actions(env.unwrapped.cfg, obs))
        hist.append((rew, infos))
    return hist


def test_registry_and_hooks():
    assert set(TASKS) == {"formation", "navigation"}
    for cls in TASKS.values():
        assert issubclass(cls, Task) and cls.metric
    assert Task.__abstractmethods__ == {"reset", "evaluate", "target_features"}


@pytest.mark.parametrize("shape", ["wedge", "line", "circle", "grid"])
def test_formation_slots_are_distinct_and_leader_at_origin(shape):
    s = formation_slots(shape, 9, 1.0)
    assert s.shape == (9, 2) and np.allclose(s[0], 0)
    d = np.linalg.norm(s[:, None] - s[None], axis=-1) + np.eye(9) * 9
    assert d.min() >= 0.99


def test_formation_is_held_by_the_scripted_controller_and_lost_without_it():
    env = swarm_v0.parallel_env("cluttered_lab", max_steps=300, world={"random_obstacles": 0})
    hist = _run(env, 300)
    err = np.array([i["robot_1"]["formation_error"] for _, i in hist])
    assert err.mean() < 0.5 and err[-50:].mean() < 0.4
    assert np.mean([i["robot_1"]["success"] for _, i in hist]) > 0.3
    # Followers that stand still while the leader drives off lose the formation.
    obs, _ = env.reset(seed=0)
    idle = []
    for _ in range(300):
        acts = scripted_actions(env.unwrapped.cfg, obs)
        acts = {a: (v if a == "robot_0" else 0.0 * v) for a, v in acts.items()}
        obs, _, _, _, infos = env.step(acts)
        idle.append(infos["robot_1"]["formation_error"])
    assert np.mean(idle) > 4 * err.mean()


def test_navigation_progress_reward_and_termination_on_success():
    env = swarm_v0.parallel_env("open_field", num_robots=3, max_steps=600,
                                world={"obstacles": []})
    hist = _run(env, 600)
    dist = np.array([i["robot_0"]["goal_distance"] for _, i in hist])
    assert dist[-1] < 0.2 * dist[0]
    assert hist[-1][1]["robot_0"]["success"] and len(hist) < 600  # terminated early
    total = sum(r["robot_0"] for r, _ in hist)
    assert total > 0.5 * dist[0]  # progress reward + arrival bonus


def test_formation_observations_depend_on_relative_belief_only():
    env = swarm_v0.parallel_env("cluttered_lab")
    env.reset(seed=0)
    u = env.unwrapped
    truth = u.truth_belief()
    base = u.observations(truth)
    shifted = Belief(truth.position + np.array([3.0, -2.0, 0.0]), truth.yaw, truth.valid)
    for a, o in u.observations(shifted).items():
        np.testing.assert_allclose(o, base[a], atol=1e-5)
    # One agent with a wrong belief changes only that agent's observation.
    pos = np.array(truth.position)
    pos[2, 0] += [0.5, 0.0, 0.0]
    wrong = u.observations(Belief(pos, truth.yaw, truth.valid))
    changed = [a for a in base if not np.allclose(base[a], wrong[a])]
    assert changed == ["robot_2"]


def test_invalid_neighbour_estimates_are_masked():
    env = swarm_v0.parallel_env("cluttered_lab", task={"neighbours": 4})
    env.reset(seed=0)
    u = env.unwrapped
    t = u.truth_belief()
    valid = np.ones_like(t.valid)
    valid[0, 1:] = False
    obs = u.observations(Belief(t.position, t.yaw, valid))
    nb = obs["robot_0"][16:].reshape(4, 5)
    assert not nb.any()
    assert u.observations()["robot_0"][16:].reshape(4, 5)[:, 4].all()


@pytest.mark.parametrize("feasible", [False, True])
def test_feasible_turns_bound_the_farthest_slot_speed(feasible):
    """``task.feasible_turns``: the leader's commanded turn rate keeps the farthest slot of a
    16-robot wedge (9 m out) within ``robot.max_speed``; without it the leader's default
    turns ask for more."""
    env = swarm_v0.parallel_env("cluttered_hall", num_robots=16, max_steps=200,
                                task={"feasible_turns": feasible})
    obs, _ = env.reset(seed=3)
    task, cfg = env.unwrapped.task, env.unwrapped.cfg
    r_max = float(np.linalg.norm(task.slots, axis=1).max())
    slot_speed = []
    for _ in range(150):
        slot_speed.append(task.cmd[0] + r_max * abs(task.cmd[1]))
        obs, *_ = env.step(scripted_actions(cfg, obs))
    top = max(slot_speed)
    if feasible:
        assert top <= cfg.robot.max_speed + 1e-9
        assert top > 0.9 * cfg.robot.max_speed  # the cap binds, it does not stop turning
    else:
        assert top > 1.2 * cfg.robot.max_speed



def test_feasible_turns_needs_a_leader_slower_than_the_robots():
    with pytest.raises(ValueError, match="leader_speed"):
        swarm_v0.parallel_env("cluttered_hall", task={"feasible_turns": True,
                                                      "leader_speed": 1.0})


@pytest.mark.parametrize("shape", ["grid", "wedge"])
def test_slot_velocity_is_the_slots_motion_under_the_command(shape):
    """``task.slot_velocity``: a follower's extra block is d/dt of its slot (leader moved by
    its command (v, w)), in the follower's body frame; off by default (zeros)."""
    kw = {"num_robots": 6, "max_steps": 50, "task": {"shape": shape, "slot_velocity": True}}
    env = swarm_v0.parallel_env("cluttered_lab", **kw)
    obs, _ = env.reset(seed=2)
    for _ in range(5):
        obs, *_ = env.step(scripted_actions(env.unwrapped.cfg, obs))
    u = env.unwrapped
    s, (v, w) = u.world.state(), u.task.cmd
    p, yaw, dt = s.position[:1, :2], s.yaw[:1], 1e-6

    def slots(p, yaw):
        return u.task.slot_world(np.concatenate([p, np.zeros((1, 1))], 1), yaw)
    step = p + v * dt * np.stack([np.cos(yaw), np.sin(yaw)], 1)
    vel = (slots(step, yaw + w * dt) - slots(p, yaw)) / dt
    c, si = np.cos(s.yaw), np.sin(s.yaw)
    body = np.stack([c * vel[:, 0] + si * vel[:, 1], c * vel[:, 1] - si * vel[:, 0]], 1)
    x = np.stack([obs[a] for a in env.agents])
    extra = x[:, 13:16]
    np.testing.assert_allclose(extra[1:, 1:], body[1:], atol=1e-4)
    assert extra[1:, 0].tolist() == [0.0] * 5 and np.abs(extra[1:, 1:]).max() > 0.05
    np.testing.assert_allclose(extra[0], [1.0, v, w], atol=1e-6)  # the leader's command
    off = swarm_v0.parallel_env("cluttered_lab", num_robots=6, task={"shape": shape})
    obs, _ = off.reset(seed=2)
    assert not np.stack([obs[a] for a in off.agents])[1:, 13:16].any()


def test_slot_velocity_feed_forward_lets_the_scripted_grid_hold_its_slots():
    """With its slot's velocity the scripted follower stops lagging a turning formation:
    mean slot error over the last 100 of 200 steps (8 robots, grid, no boxes) 0.16-0.20 m
    without, 0.02-0.04 m with it (seeds 0-2)."""
    def tail_error(ff, seed):
        env = swarm_v0.parallel_env("cluttered_lab", num_robots=8, max_steps=200,
                                    task={"shape": "grid", "feasible_turns": True,
                                          "slot_velocity": ff},
                                    world={"random_obstacles": 0})
        obs, _ = env.reset(seed=seed)
        err = []
        while env.agents:
            obs, _, _, _, infos = env.step(scripted_actions(env.unwrapped.cfg, obs))
            err.append(next(iter(infos.values()))["formation_error"])
        return float(np.mean(err[100:]))
    for seed in range(3):
        without, with_ff = tail_error(False, seed), tail_error(True, seed)
        assert with_ff < 0.5 * without and with_ff < 0.08, (seed, without, with_ff)
