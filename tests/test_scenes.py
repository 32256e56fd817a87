"""The eight simulated test scenes: files load strictly, simulations have each scene's character,
are deterministic, stay in the arena and track their reference trajectories."""

import dataclasses

import numpy as np
import pytest
import yaml

from amber_env.config import EnvConfig, from_dict, load_config
from amber_env.geometry import points_in_boxes_margin
from amber_env.swarm import SwarmEnv
from amber_loc.data.scenes import (
    MAX_SCENE_SEED,
    TEST_SCENES,
    SceneConfig,
    SplitConfig,
    list_scenes,
    load_scene,
    rollout,
    scene_from_dict,
    scene_signature,
    simulate,
)
from amber_loc.data.trajectories import (
    FAST_SPEED,
    KINDS,
    TrackingController,
    TrajectoryConfig,
    build_reference,
    region_of,
)

# name: (robots, tags, anchors (lo, hi), camera, aerial, obstacles, (width, depth))
CHARACTER = {
    "sim-circle": (1, 1, (3, 8), False, False, False, (20, 20)),
    "square": (1, 1, (4, 4), False, False, False, (5, 2)),
    "tunnel-drive": (1, 4, (13, 13), False, False, False, (120, 6)),
    "tunnel-fly": (1, 4, (13, 13), False, True, False, (120, 6)),
    "lab-los": (5, 1, (0, 0), True, False, False, (15, 4)),
    "lab-nlos": (5, 1, (0, 0), True, False, True, (15, 4)),
    "sim-spiral": (6, 2, (0, 0), True, True, False, (20, 20)),
    "plane": (3, 6, (0, 0), False, False, False, (10, 10)),
}
FRAMES = 60


@pytest.fixture(scope="module")
def sims():
    """A short finetune rollout of every test scene (computed once)."""
    return {name: simulate(name, "finetune", frames=FRAMES) for name in TEST_SCENES}


def test_the_eight_scene_files_exist_with_both_splits():
    assert set(TEST_SCENES) == set(CHARACTER)
    assert set(TEST_SCENES) <= set(list_scenes())
    for name in TEST_SCENES:
        sc = load_scene(name)
        assert sc.name == name
        ft, te = sc.split("finetune"), sc.split("test")
        assert 100 <= ft.frames <= 200, name  # the paper fine-tunes on ~150 frames
        assert 200 <= te.frames <= 1000, name
        assert ft.seed != te.seed and max(ft.seed, te.seed) < MAX_SCENE_SEED


def test_scene_signatures_tell_the_test_scenes_apart():
    sigs = [scene_signature(load_scene(n)) for n in TEST_SCENES]
    assert len(set(sigs)) == len(sigs)


@pytest.mark.parametrize("name", TEST_SCENES)
def test_simulated_scene_has_its_character(name, sims):
    robots, tags, (a_lo, a_hi), camera, aerial, obstacles, (w, d) = CHARACTER[name]
    seq = sims[name]
    a = seq.arrays
    assert len(seq) == FRAMES
    assert seq.num_robots == robots
    assert a["tag_offsets"].shape[0] == tags
    assert a_lo <= a["anchor_positions"].shape[0] <= a_hi
    assert bool(a["bearing_measured"].any()) == camera
    if not camera:
        assert not a["bearing_valid"].any()
    cfg = from_dict(EnvConfig, seq.meta["env_config"])
    assert (cfg.world.width, cfg.world.depth) == (w, d)
    assert (cfg.robot.kind == "aerial") == aerial
    assert bool(cfg.world.obstacles) == obstacles
    assert a["range_valid"].any()
    meta = seq.meta
    assert meta["kind"] == "sim" and meta["scene"] == name and meta["split"] == "finetune"
    assert meta["seed"] == load_scene(name).split("finetune").seed
    assert meta["trajectory_kind"] == load_scene(name).trajectory.label


def test_meta_env_config_is_the_noise_model_that_ran(sims):
    seq = sims["lab-nlos"]
    cfg = from_dict(EnvConfig, seq.meta["env_config"])
    scene = load_scene("lab-nlos")
    assert cfg.uwb == scene.env.uwb and cfg.camera == scene.env.camera
    assert cfg.world.obstacles == scene.env.world.obstacles


def test_lab_nlos_has_obstacles_and_nlos_ranges_but_lab_los_has_none(sims):
    nlos = sims["lab-nlos"].arrays
    assert nlos["gt_range_nlos"].any()
    assert (nlos["gt_range_error"][nlos["gt_range_nlos"] & nlos["range_valid"]] > 0).mean() > 0.8
    assert not sims["lab-los"].arrays["gt_range_nlos"].any()


@pytest.mark.parametrize("name", ["sim-spiral", "tunnel-fly"])
def test_aerial_scenes_vary_altitude(name, sims):
    z = sims[name].arrays["gt_position"][..., 2]
    assert np.ptp(z, axis=0).min() > 0.3  # every robot climbs or descends


@pytest.mark.parametrize("name", ["sim-circle", "square", "tunnel-drive", "lab-los", "plane"])
def test_ground_scenes_stay_on_the_ground(name, sims):
    assert np.ptp(sims[name].arrays["gt_position"][..., 2]) == 0.0


def test_plane_has_weak_z(sims):
    a = sims["plane"].arrays
    tag_z = a["gt_tag_positions"][..., 2]
    assert np.ptp(tag_z) < 0.05  # every tag of every robot within 5 cm of one plane
    assert a["anchor_positions"].shape[0] == 0 and not a["bearing_valid"].any()


def test_fast_scenes_move_fast(sims):
    def speed(name):
        return np.linalg.norm(sims[name].arrays["gt_velocity"][..., :2], axis=-1).mean()
    assert load_scene("lab-los").trajectory.fast and load_scene("lab-nlos").trajectory.fast
    assert speed("lab-los") > 0.8 and speed("lab-los") > 1.5 * speed("sim-circle")


@pytest.mark.parametrize("name", TEST_SCENES)
def test_robots_stay_in_the_arena(name, sims):
    seq = sims[name]
    w = seq.meta["env_config"]["world"]
    r = seq.meta["env_config"]["robot"]["radius"]
    p = seq.arrays["gt_position"]
    assert (np.abs(p[..., 0]) <= w["width"] / 2 - r + 1e-6).all()
    assert (np.abs(p[..., 1]) <= w["depth"] / 2 - r + 1e-6).all()


def test_same_seed_is_identical_and_splits_differ():
    a = simulate("lab-nlos", "test", frames=25).arrays
    b = simulate("lab-nlos", "test", frames=25).arrays
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    c = simulate("lab-nlos", "finetune", frames=25).arrays
    assert np.abs(c["gt_position"] - a["gt_position"]).max() > 0.5


# name, frames, mean and max planar tracking error (m) after warm-up: unicycle, holonomic, aerial
@pytest.mark.parametrize("name, mean_tol, max_tol", [
    ("sim-circle", 0.05, 0.3), ("square", 0.05, 0.3), ("sim-spiral", 0.05, 0.3),
    ("tunnel-fly", 0.05, 0.4)])
def test_controller_tracks_the_reference_on_obstacle_free_scenes(name, mean_tol, max_tol):
    sc = load_scene(name)
    ro = rollout(sc, sc.split("test").seed, 150)
    p = ro.sequence.arrays["gt_position"]
    ref = ro.reference.position[: len(ro.sequence)]
    err = np.linalg.norm(p[..., :2] - ref[..., :2], axis=-1)
    assert err.mean() < mean_tol and err.max() < max_tol, (err.mean(), err.max())
    if sc.env.robot.kind == "aerial":
        assert np.abs(p[..., 2] - ref[..., 2]).mean() < 0.1
    # the reference itself moves at the configured speed (not standing still)
    v = np.linalg.norm(np.diff(ref[..., :2], axis=0), axis=-1).max(0) / sc.env.world.dt
    assert (v > 0.5 * sc.trajectory.effective_speed * sc.env.robot.max_speed).all()


def _cluttered(n: int = 4, drive: str = "unicycle", kind: str = "ground") -> EnvConfig:
    return load_config(None, num_robots=n, task="formation", num_anchors=0, max_steps=500,
                       world={"width": 12.0, "depth": 8.0, "obstacles": [
                           {"center": [-2.0, 0.5], "size": [1.0, 1.5]},
                           {"center": [2.5, -1.0], "size": [1.2, 0.8], "angle_deg": 30.0}]},
                       robot={"kind": kind, "drive": drive, "radius": 0.2})


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("drive", ["unicycle", "holonomic"])
def test_every_kind_and_drive_stays_in_the_arena_and_off_boxes(kind, drive):
    cfg = _cluttered(drive=drive)
    scene = SceneConfig(f"clutter-{kind}", cfg, TrajectoryConfig(kind=kind, speed=0.6), ())
    ro = rollout(scene, 3, 80)
    p = ro.sequence.arrays["gt_position"]
    lim = np.array([cfg.world.width / 2, cfg.world.depth / 2]) - cfg.robot.radius
    assert (np.abs(p[..., :2]) <= lim + 1e-6).all()
    env = SwarmEnv(config=cfg)
    env.reset(seed=3)
    ref = ro.reference.position[..., :2].reshape(-1, 2)
    if kind == "waypoints":  # legs start at the spawn point, anywhere in the arena
        assert (np.abs(ref) <= lim + 1e-6).all()
    else:  # paths run in the arena shrunk by margin + radius
        x0, y0, x1, y1 = region_of(cfg, scene.trajectory.margin)
        assert (ref[:, 0] >= x0 - 1e-9).all() and (ref[:, 0] <= x1 + 1e-9).all()
        assert (ref[:, 1] >= y0 - 1e-9).all() and (ref[:, 1] <= y1 + 1e-9).all()
    if kind != "spiral":  # references are bent around boxes (spirals only scale a circle)
        assert not points_in_boxes_margin(ref, env.world.boxes, cfg.robot.radius).any()
    # best effort off obstacles: robots are rarely in contact
    assert (ro.sequence.arrays["gt_collisions"] > 0).mean() < 0.1


@pytest.mark.parametrize("kind", ["circle", "figure8", "rectangle", "spiral"])
@pytest.mark.parametrize("n", [4, 5])
def test_shared_paths_keep_robots_apart(kind, n):
    cfg = load_config(None, num_robots=n, task="formation", num_anchors=0,
                      world={"width": 20.0, "depth": 14.0},
                      robot={"drive": "holonomic", "radius": 0.2})
    env = SwarmEnv(config=cfg)
    env.reset(seed=1)
    traj = TrajectoryConfig(kind=kind, layout="shared")
    ref = build_reference(traj, cfg, env.world.boxes, env.ground_truth().position[:, :2], 600,
                          np.random.default_rng(0)).position[..., :2]
    d = np.linalg.norm(ref[:, :, None] - ref[:, None], axis=-1)
    d[:, np.arange(n), np.arange(n)] = np.inf
    assert d.min() > 2 * cfg.robot.radius + 0.3  # never on top of each other (figure-8 centre)


def test_fast_variant_and_unicycle_turn_limit():
    assert TrajectoryConfig(speed=0.3, fast=True).effective_speed == FAST_SPEED
    assert TrajectoryConfig(kind="figure8", fast=True).label == "figure8-fast"
    cfg = load_config(None, num_robots=1, num_anchors=4, task="navigation",
                      robot={"drive": "unicycle", "max_speed": 2.0, "max_yaw_rate": 1.0})
    env = SwarmEnv(config=cfg)
    env.reset(seed=0)
    ref = build_reference(TrajectoryConfig(kind="circle", fast=True, size=0.2), cfg,
                          env.world.boxes, env.ground_truth().position[:, :2], 300,
                          np.random.default_rng(0))
    rate = np.abs(np.diff(np.unwrap(ref.heading[:-1, 0]))) / cfg.world.dt
    assert rate.max() <= 0.7 * cfg.robot.max_yaw_rate * 1.05


def test_controller_actions_match_the_drive():
    for drive, kind, dim in (("unicycle", "ground", 2), ("holonomic", "ground", 3),
                             ("holonomic", "aerial", 4), ("unicycle", "aerial", 3)):
        cfg = _cluttered(n=3, drive=drive, kind=kind)
        env = SwarmEnv(config=cfg)
        env.reset(seed=0)
        g = env.ground_truth()
        traj = TrajectoryConfig(kind="waypoints")
        ref = build_reference(traj, cfg, env.world.boxes, g.position[:, :2], 20,
                              np.random.default_rng(0))
        act = TrackingController(cfg, traj, env.world.boxes).track(ref, 0, g.position, g.yaw)
        assert act.shape == (3, dim) and np.isfinite(act).all() and np.abs(act).max() <= 1.0


# ---- strict scene files ------------------------------------------------------------------------

def _scene_dict():
    with open(f"{__import__('amber_loc.data.scenes', fromlist=['x']).SCENE_DIR}/square.yaml") as f:
        return yaml.safe_load(f)


@pytest.mark.parametrize("edit, words", [
    (lambda d: d.update(bogus=1), ["bogus", "scene key"]),
    (lambda d: d["env"].update(color="red"), ["color"]),
    (lambda d: d["env"]["uwb"].update(noise_sd=0.1), ["noise_sd", "uwb"]),
    (lambda d: d["trajectory"].update(wiggle=2), ["wiggle", "trajectory"]),
    (lambda d: d["trajectory"].update(kind="zigzag"), ["kind", "zigzag", "lawnmower"]),
    (lambda d: d["trajectory"].update(speed=1.5), ["speed", "1.5"]),
    (lambda d: d["splits"]["test"].update(repeat=2), ["repeat", "test"]),
    (lambda d: d["splits"]["test"].update(seed=2**31), ["seed", str(2**31), "split 'test'"]),
    (lambda d: d["splits"]["test"].update(frames=0), ["frames", "0"]),
])
def test_bad_scene_keys_and_values_raise_naming_them(edit, words):
    d = _scene_dict()
    edit(d)
    with pytest.raises(ValueError) as err:
        scene_from_dict(d, name="square")
    for w in words:
        assert w in str(err.value), (w, str(err.value))


@pytest.mark.parametrize("make, words", [
    (lambda: TrajectoryConfig(speed=0.0), ["TrajectoryConfig.speed=0.0", "(0.0, 1.0]"]),  # num
    (lambda: TrajectoryConfig(lanes=2.0),  # type: ignore[arg-type]
     ["TrajectoryConfig.lanes=2.0", "integer"]),
    (lambda: TrajectoryConfig(fast=1), ["TrajectoryConfig.fast=1", "bool"]),  # type: ignore[arg-type]
    (lambda: TrajectoryConfig(layout="grid"), ["TrajectoryConfig.layout='grid'", "'tiled'"]),
    (lambda: SplitConfig("test", 2**31, 5), ["SplitConfig.seed=2147483648", "2147483647]"]),
    (lambda: SplitConfig("test", 0, True), ["SplitConfig.frames=True", "integer"]),
    (lambda: SplitConfig("", 0, 5), ["SplitConfig.name=''", "non-empty"]),
    (lambda: SceneConfig("x", EnvConfig(), TrajectoryConfig(),  # cross-field
                         (SplitConfig("a", 0, 5), SplitConfig("a", 1, 5))),
     ["SceneConfig.splits", "['a']", "unique"]),
])
def test_config_errors_name_field_value_and_rule(make, words):
    with pytest.raises(ValueError) as err:
        make()
    for w in words:
        assert w in str(err.value), (w, str(err.value))
    assert TrajectoryConfig(speed=1, margin=0).speed == 1  # ints still pass for floats


def test_scene_file_without_test_split_is_rejected(tmp_path):
    d = _scene_dict()
    del d["splits"]["test"]
    p = tmp_path / "mine.yaml"
    p.write_text(yaml.safe_dump(d))
    with pytest.raises(ValueError, match="test"):
        load_scene(p)
    with pytest.raises(ValueError, match="no_such_scene"):
        load_scene("no_such_scene")


def test_scenario_base_with_overrides():
    sc = scene_from_dict({"name": "x", "scenario": "corridor", "env": {"num_robots": 2},
                          "trajectory": {"kind": "lawnmower"},
                          "splits": {"finetune": {"seed": 1, "frames": 5}}})
    assert sc.env.num_robots == 2 and sc.env.world.width == 40.0  # from corridor.yaml
    seq = simulate(sc, "finetune")
    assert len(seq) == 5 and seq.num_robots == 2
    assert sc.split("finetune") == SplitConfig("finetune", 1, 5)
    with pytest.raises(ValueError, match="test"):
        sc.split("test")
    assert dataclasses.is_dataclass(sc) and sc.trajectory.kind == "lawnmower"
