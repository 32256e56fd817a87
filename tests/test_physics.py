"""Physics sanity: arena and walls hold at full speed, actuator limits, altitude channel."""

import numpy as np
import pytest

from amber_env import swarm_v0
from amber_env.geometry import points_in_boxes_margin, world_to_body


def _drive(env, steps, policy):
    env.reset(seed=0)
    u = env.unwrapped
    states = []
    for k in range(steps):
        if not env.agents:
            break
        env.step({a: policy(k, i) for i, a in enumerate(env.agents)})
        states.append(u.ground_truth())
    return u, states


@pytest.mark.parametrize("drive", ["unicycle", "holonomic"])
def test_full_speed_never_leaves_arena_or_enters_obstacles(drive):
    dim = 2 if drive == "unicycle" else 3
    env = swarm_v0.parallel_env("cluttered_lab", num_robots=8, max_steps=400,
                                robot={"drive": drive, "max_speed": 3.0},
                                world={"random_obstacles": 8})
    rng = np.random.default_rng(0)
    dirs = rng.uniform(-1, 1, (8, dim))
    dirs[:, 0] = 1.0  # full forward speed, slowly turning into everything

    def policy(k, i):
        return dirs[i] if (k // 40) % 2 == 0 else -dirs[i]

    u, states = _drive(env, 400, policy)
    r = u.cfg.robot.radius
    xmin, ymin, xmax, ymax = u.world.bounds
    pos = np.stack([g.position for g in states])
    tol = 0.05
    assert pos[..., 0].min() >= xmin + r - tol and pos[..., 0].max() <= xmax - r + tol
    assert pos[..., 1].min() >= ymin + r - tol and pos[..., 1].max() <= ymax - r + tol
    inside = points_in_boxes_margin(pos[..., :2].reshape(-1, 2), u.world.boxes, r - tol)
    assert not inside.any()
    d = np.linalg.norm(pos[:, :, None, :2] - pos[:, None, :, :2], axis=-1)
    d[:, np.arange(8), np.arange(8)] = np.inf
    assert d.min() > 2 * r - tol  # robots do not pass through each other
    assert sum(int(g.collisions.sum()) for g in states) > 0  # and they did hit things


def test_actuator_limits_speed_yaw_rate_and_acceleration():
    env = swarm_v0.parallel_env("open_field", num_robots=2,
                                world={"obstacles": [], "width": 200.0, "depth": 200.0},
                                robot={"max_speed": 1.0, "max_yaw_rate": 1.0, "max_accel": 2.0})
    u, states = _drive(env, 30, lambda k, i: np.array([5.0, 5.0]))  # clipped to [1, 1]
    speed = np.array([np.linalg.norm(g.velocity[:, :2], axis=1) for g in states])
    assert speed.max() <= 1.0 + 1e-6
    assert speed[-1].min() == pytest.approx(1.0, abs=1e-3)
    dv = np.diff(np.vstack([np.zeros((1, 2)), speed]), axis=0)
    assert dv.max() <= 2.0 * u.cfg.world.dt + 1e-6  # max_accel * dt
    rates = np.array([g.yaw_rate for g in states])
    assert np.abs(rates).max() <= 1.0 + 1e-9


def test_unicycle_moves_only_along_heading_in_free_space():
    env = swarm_v0.parallel_env("open_field", num_robots=1, task="navigation",
                                world={"obstacles": [], "width": 200.0, "depth": 200.0})
    u, states = _drive(env, 20, lambda k, i: np.array([0.5, 0.3]))
    for g in states:
        assert g.collisions.sum() == 0
        body = world_to_body(g.velocity, g.yaw)
        # mid-period heading: lateral component ~ v * sin(w dt / 2)
        assert abs(body[0, 1]) < 0.5 * np.sin(0.3 * 2.0 * 0.1 / 2) + 1e-6


def test_aerial_altitude_channel_is_limited():
    env = swarm_v0.parallel_env("aerial_field", num_robots=3)
    u, states = _drive(env, 150, lambda k, i: np.array([0.0, 0.0, 0.0, 1.0 if k < 50 else -1.0]))
    z = np.array([g.position[:, 2] for g in states])
    r = u.cfg.robot
    assert z.max() == pytest.approx(r.z_max) and z.min() == pytest.approx(r.z_min)
    assert np.abs(np.diff(z, axis=0)).max() <= r.max_vz * u.cfg.world.dt + 1e-9


def test_batched_body_io_matches_pymunk_properties():
    env = swarm_v0.parallel_env("cluttered_lab")
    env.reset(seed=1)
    w = env.unwrapped.world
    vel = np.column_stack([np.linspace(-1, 1, 5), np.linspace(2, 0, 5), np.linspace(0.1, 0.5, 5)])
    w._write(vel)
    flat = w._read()
    for k, body in enumerate(w.bodies):
        assert tuple(flat[k, :2]) == tuple(body.position) and flat[k, 2] == body.angle
        assert tuple(flat[k, 3:5]) == tuple(body.velocity) == tuple(vel[k, :2])
        assert flat[k, 5] == body.angular_velocity == vel[k, 2]
