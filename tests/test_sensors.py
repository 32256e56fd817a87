"""Statistics of the sensor models against their configuration (many samples)."""

import math
from dataclasses import fields, replace

import numpy as np
import pytest

from amber_env import swarm_v0
from amber_env.config import CameraConfig, OdometryConfig, UWBConfig
from amber_env.geometry import Boxes, body_to_world
from amber_env.measurements import BearingMeasurements, SensorLayout
from amber_env.sensors import CameraSensor, OdometrySensor, UWBSensor, uwb_pairs

NO_BOX = Boxes(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0))
QUIET = UWBConfig(noise_std=0.05, bias_mean=0.2, bias_std=0.0, drift_std=0.0, dropout=0.0,
                  outlier_prob=0.0, nlos_dropout=0.0)


def _layout(n=3, t=2, anchors=4):
    anc = np.array([[5.0 * math.cos(a), 5.0 * math.sin(a), 1.0 + (k % 2)]
                    for k, a in enumerate(np.linspace(0, 2 * math.pi, anchors, endpoint=False))])
    off = np.array([[0.1 * k, 0.0, 0.1] for k in range(t)])
    return SensorLayout(n, t, anc.reshape(-1, 3), off)


def _sensor_pos(layout, pos):
    tags = body_to_world(pos, np.zeros(layout.num_robots), layout.tag_offsets)
    return np.concatenate([layout.anchor_positions, tags.reshape(-1, 3)])


def _run(cfg, layout, pos, steps, boxes=NO_BOX, seed=0, dt=0.1):
    sensor = UWBSensor(cfg, layout, dt)
    rng = np.random.default_rng(seed)
    sensor.reset(rng)
    sp = _sensor_pos(layout, pos)
    outs = [sensor.measure(rng, (k + 1) * dt, sp, boxes) for k in range(steps)]
    val = np.stack([m.value for m, _ in outs])
    ok = np.stack([m.valid for m, _ in outs])
    truth = {k: np.stack([t[k] for _, t in outs]) for k in outs[0][1]}
    return sensor, val, ok, truth


POS3 = np.array([[0.0, 0.0, 0.0], [2.0, 0.5, 0.0], [-1.0, 2.0, 0.0]])


def test_pairs_cover_every_tag_pair_on_different_robots_and_every_anchor():
    lay = _layout(3, 2, 4)
    tx, rx = uwb_pairs(lay)
    owner = lay.sensor_owner
    inter = owner[rx] >= 0
    assert inter.sum() == 3 * 4 and (~inter).sum() == 3 * 2 * 4
    assert np.all(owner[tx[inter]] != owner[rx[inter]])
    assert np.all(owner[tx] >= 0)  # tags initiate
    assert len(set(zip(tx.tolist(), rx.tolist()))) == tx.size  # no duplicates


def test_los_error_mean_and_spread_match_config():
    _, val, ok, truth = _run(QUIET, _layout(), POS3, 3000)
    err = (val - truth["true"])[ok]
    assert ok.all()
    assert err.mean() == pytest.approx(0.2, abs=0.005)
    assert err.std() == pytest.approx(0.05, rel=0.05)


def test_per_pair_bias_is_constant_within_a_scene_and_spread_across_pairs():
    cfg = replace(QUIET, bias_std=0.1, noise_std=0.01)
    lay = _layout(8, 3, 8)
    sensor, val, ok, truth = _run(cfg, lay, np.c_[np.linspace(-3, 3, 8), np.zeros((8, 2))], 200)
    per_pair = (val - truth["true"]).mean(0)
    np.testing.assert_allclose(per_pair, sensor.bias, atol=0.005)
    assert per_pair.mean() == pytest.approx(0.2, abs=0.02)
    assert per_pair.std() == pytest.approx(0.1, rel=0.15)


@pytest.mark.parametrize("bias_seed", [None, 7])
def test_bias_seed_fixes_the_per_pair_biases_across_episodes(bias_seed):
    """Without ``bias_seed`` each reset draws new per-pair biases (a new deployment per
    episode); with it every episode has the same ones, spread as configured, while the
    episode's own draws (noise, drift) still differ and are the same as without it."""
    cfg = replace(QUIET, bias_std=0.1, drift_std=0.02, bias_seed=bias_seed)
    lay = _layout(8, 2, 8)
    biases, drifts = [], []
    for seed in (0, 1):
        sensor = UWBSensor(cfg, lay, 0.1)
        sensor.reset(np.random.default_rng(seed))
        biases.append(sensor.bias.copy())
        drifts.append(sensor.drift.copy())
    same = np.array_equal(biases[0], biases[1])
    assert same == (bias_seed is not None)
    assert not np.array_equal(drifts[0], drifts[1])
    assert biases[0].std() == pytest.approx(0.1, rel=0.3)
    plain = UWBSensor(replace(cfg, bias_seed=None), lay, 0.1)
    plain.reset(np.random.default_rng(1))
    np.testing.assert_array_equal(plain.drift, drifts[1])  # the episode stream is unchanged
    with pytest.raises(ValueError, match="bias_seed"):
        replace(cfg, bias_seed=-1)


def test_drift_is_ornstein_uhlenbeck_with_configured_std_and_time_constant():
    cfg = replace(QUIET, noise_std=0.0, drift_std=0.05, drift_tau=2.0)
    _, val, _, truth = _run(cfg, _layout(2, 1, 8), POS3[:2], 4000)
    drift = val - truth["true"] - 0.2  # (steps, pairs)
    assert drift.std() == pytest.approx(0.05, rel=0.15)
    lag = 20  # = tau / dt
    x = drift - drift.mean(0)
    rho = (x[lag:] * x[:-lag]).mean() / (x * x).mean()
    assert rho == pytest.approx(math.exp(-1), abs=0.1)


def _wall_between_anchor0_and_robot():
    # Robot 0 at origin; anchor 0 at (5, 0); a wall at x=2.5 across y in [-0.5, 0.5].
    boxes = Boxes(np.array([[2.5, 0.0]]), np.array([[0.1, 0.5]]), np.zeros(1), np.array([3.0]))
    return boxes


def test_nlos_only_when_occluded_and_then_positive_heavy_tailed_and_more_dropout():
    cfg = replace(QUIET, nlos_median=0.3, nlos_log_sigma=0.8, nlos_dropout=0.4, dropout=0.05)
    lay = _layout(1, 1, 4)  # anchors at (5,0), (0,5), (-5,0), (0,-5)
    _, val, ok, truth = _run(cfg, lay, np.zeros((1, 3)), 6000, _wall_between_anchor0_and_robot())
    nlos = truth["nlos"]
    assert nlos[:, 0].all() and not nlos[:, 1:].any()  # exactly the occluded pair
    err = val - truth["true"] - 0.2
    los_err, nlos_err = err[:, 1:][ok[:, 1:]], err[:, 0][ok[:, 0]]
    assert abs(np.median(los_err)) < 0.01
    assert np.median(nlos_err) == pytest.approx(0.3, rel=0.1)
    assert (nlos_err > -0.15).mean() > 0.99  # positive apart from the Gaussian part
    assert np.percentile(nlos_err, 99) > 4 * np.median(nlos_err)  # heavy tail
    assert 1 - ok[:, 0].mean() == pytest.approx(0.4, abs=0.03)
    assert 1 - ok[:, 1:].mean() == pytest.approx(0.05, abs=0.01)


def test_obstacle_below_the_link_does_not_cause_nlos():
    low = Boxes(np.array([[2.5, 0.0]]), np.array([[0.1, 0.5]]), np.zeros(1), np.array([0.05]))
    _, _, _, truth = _run(QUIET, _layout(1, 1, 4), np.zeros((1, 3)), 5, low)
    assert not truth["nlos"].any()  # tag at z=0.1, anchor at z>=1: both above the box


def test_outliers_rate_and_range_limit():
    cfg = replace(QUIET, outlier_prob=0.01, outlier_max=100.0, max_range=4.0)
    lay = _layout(1, 1, 4)  # anchors 5 m away: out of range
    _, val, ok, truth = _run(cfg, lay, np.array([[4.5, 0.0, 0.0]]), 20000)
    assert ok[:, 0].all() and not ok[:, 1:].any()
    assert truth["outlier"][:, 0].mean() == pytest.approx(0.01, abs=0.003)
    assert val[truth["outlier"]].max() > 20.0
    assert not (val[~ok] != 0).any()  # invalid slots hold 0


def test_rate_limits_measurements_per_pair():
    cfg = replace(QUIET, rate_hz=2.5)
    _, _, ok, _ = _run(cfg, _layout(), POS3, 400)
    assert ok.mean() == pytest.approx(0.25, abs=0.01)  # 2.5 Hz at 10 Hz control
    assert np.all(ok[:8].sum(0) == 2)  # exactly every 4th step for every pair


# ---- camera ----------------------------------------------------------------------------------

CAM = CameraConfig(fov_h_deg=90.0, fov_v_deg=60.0, max_range=6.0, noise_deg=1.0, miss_prob=0.0,
                   clutter_rate=0.0, max_detections=6, height=0.0)


def _cam_run(cfg, pos, yaw, steps, boxes=NO_BOX, seed=0):
    cam = CameraSensor(cfg, pos.shape[0], 0.2, 0.1)
    rng = np.random.default_rng(seed)
    cam.reset(rng)
    return [cam.measure(rng, 0.1 * (k + 1), pos, yaw, boxes) for k in range(steps)]


def test_measurement_has_no_identity_fields():
    assert {f.name for f in fields(BearingMeasurements)} == {"vectors", "valid", "measured"}


def test_bearings_unit_norm_inside_fov_and_angular_noise_matches():
    rng = np.random.default_rng(0)
    pos = np.c_[rng.uniform(-3, 3, (10, 2)), rng.uniform(0, 1, 10)]
    yaw = rng.uniform(-np.pi, np.pi, 10)
    cfg = replace(CAM, max_detections=12, clutter_rate=1.0)
    outs = _cam_run(cfg, pos, yaw, 400)
    vec = np.concatenate([m.vectors[m.valid] for m, _ in outs])
    assert np.allclose(np.linalg.norm(vec, axis=1), 1.0)
    az = np.degrees(np.arctan2(vec[:, 1], vec[:, 0]))
    el = np.degrees(np.arcsin(vec[:, 2]))
    assert np.all(np.abs(az) <= 45.0 + 1e-9) and np.all(np.abs(el) <= 30.0 + 1e-9)
    true = np.concatenate([t["true"][t["robot"] >= 0] for _, t in outs])
    meas = np.concatenate([m.vectors[t["robot"] >= 0] for m, t in outs])
    ang = np.degrees(np.arccos(np.clip((true * meas).sum(1), -1, 1)))
    # two independent N(0, 1 deg) angle errors: Rayleigh, median 1.177 deg
    assert np.median(ang) == pytest.approx(1.177, rel=0.1)


def test_fov_range_and_occlusion_by_boxes_and_robots():
    # Observer 0 at origin facing +x. 1: ahead (visible); 2: behind 1 on the same line
    # (occluded by robot 1); 3: outside the FOV (at 90 deg); 4: beyond range; 5: behind a box.
    pos = np.array([[0, 0, 0], [2, 0, 0], [4, 0, 0], [0, 2, 0], [7, 1, 0], [3, -2.5, 0]], float)
    yaw = np.array([0.0, np.pi, 0, 0, 0, 0])
    box = Boxes(np.array([[1.5, -1.25]]), np.array([[0.2, 0.2]]), np.zeros(1), np.array([3.0]))
    outs = _cam_run(replace(CAM, noise_deg=0.0), pos, yaw, 3, box)
    vis = outs[0][1]["visible"]
    assert vis[0].tolist() == [False, True, False, False, False, False]
    assert vis[1, 0]  # robot 1 faces robot 0
    seen = outs[0][1]["robot"][0]
    assert sorted(seen[seen >= 0].tolist()) == [1]


def test_miss_and_clutter_rates_and_padding():
    pos = np.array([[0, 0, 0], [2, 0, 0], [2, 1, 0], [2, -1, 0]], float)
    cfg = replace(CAM, miss_prob=0.2, clutter_rate=0.7, max_detections=16)
    outs = _cam_run(cfg, pos, np.zeros(4), 4000)
    robot = np.stack([t["robot"][0] for _, t in outs])  # observer 0 sees 1, 2, 3
    valid = np.stack([m.valid[0] for m, _ in outs])
    assert (robot >= 0).sum(1).mean() == pytest.approx(3 * 0.8, rel=0.03)
    assert (robot == -1).sum(1).mean() == pytest.approx(0.7, rel=0.06)
    np.testing.assert_array_equal(valid, robot != -2)
    vec = np.stack([m.vectors[0] for m, _ in outs])
    assert not vec[~valid].any()
    # Shuffled: a given robot does not sit in a fixed slot.
    slots_of_1 = np.nonzero(robot == 1)[1]
    assert len(np.unique(slots_of_1)) > 2


def test_truncation_to_max_detections():
    pos = np.c_[np.linspace(1, 5, 8), np.linspace(-0.5, 0.5, 8), np.zeros(8)]
    pos = np.vstack([[0, 0, 0], pos])
    outs = _cam_run(replace(CAM, max_detections=3, occlusion=False), pos, np.zeros(9), 50)
    assert all(m.vectors.shape == (9, 3, 3) for m, _ in outs)
    assert all(m.valid[0].all() for m, _ in outs)


def test_camera_rate_and_disabled_camera():
    pos = np.array([[0, 0, 0], [2, 0, 0]], float)
    outs = _cam_run(replace(CAM, rate_hz=5.0), pos, np.zeros(2), 100)
    measured = np.stack([m.measured for m, _ in outs])
    assert measured.mean() == pytest.approx(0.5, abs=0.02)
    assert not any(m.valid[~m.measured].any() for m, _ in outs)
    off = _cam_run(replace(CAM, enabled=False, clutter_rate=3.0), pos, np.zeros(2), 20)
    assert not any(m.valid.any() or m.measured.any() for m, _ in off)


# ---- odometry --------------------------------------------------------------------------------

def test_odometry_noise_matches_config():
    cfg = OdometryConfig(vel_std=0.02, vel_frac=0.1, yaw_rate_std=0.01, yaw_rate_frac=0.0)
    odo = OdometrySensor(cfg, 2)
    rng = np.random.default_rng(0)
    vel, yaw, w = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]), np.array([0.0, 1.0]), np.zeros(2)
    meas = [odo.measure(rng, vel, yaw, w) for _ in range(20000)]
    v = np.stack([m.velocity for m in meas])
    assert v[:, 0, 0].mean() == pytest.approx(1.0, abs=0.003)
    assert v[:, 0, 0].std() == pytest.approx(0.12, rel=0.03)
    assert v[:, 1, 0].std() == pytest.approx(0.02, rel=0.03)
    assert np.stack([m.yaw_rate for m in meas]).std() == pytest.approx(0.01, rel=0.03)


# ---- through the env: NLOS flags against an independent geometric check -------------------

def _crosses_any_box(p0, p1, corners, heights, samples=400):
    t = np.linspace(0, 1, samples)[:, None]
    pts = p0[:2] + t * (p1[:2] - p0[:2])
    for poly, h in zip(corners, heights):
        if min(p0[2], p1[2]) >= h:
            continue
        c = poly.mean(0)
        inside = np.ones(samples, bool)
        for a, b in zip(poly, np.roll(poly, -1, 0)):
            edge, rel = b - a, pts - a
            inside &= (edge[0] * rel[:, 1] - edge[1] * rel[:, 0]) * \
                (edge[0] * (c - a)[1] - edge[1] * (c - a)[0]) >= 0
        if inside.any():
            return True
    return False


def test_env_nlos_flags_match_brute_force_geometry():
    env = swarm_v0.parallel_env("open_field", num_robots=6, world={"random_obstacles": 6})
    env.reset(seed=2)
    u = env.unwrapped
    rng = np.random.default_rng(0)
    checked, seen_nlos = 0, 0
    for _ in range(5):
        env.step({a: rng.uniform(-1, 1, 2) for a in env.agents})
        f, g = u.measurements(), u.ground_truth()
        sp = np.concatenate([u.layout.anchor_positions, g.tag_positions.reshape(-1, 3)])
        for m in range(0, f.ranges.tx.size, 3):
            p0, p1 = sp[f.ranges.tx[m]], sp[f.ranges.rx[m]]
            expect = _crosses_any_box(p0, p1, u.world.boxes.corners(), u.world.boxes.height)
            assert bool(g.range_nlos[m]) == expect, (m, p0, p1)
            checked += 1
            seen_nlos += expect
    assert checked > 100 and 0.05 * checked < seen_nlos < 0.95 * checked
