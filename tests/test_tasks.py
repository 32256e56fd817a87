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
