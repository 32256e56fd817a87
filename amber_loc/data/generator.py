"""Random scenes for pretraining: :func:`random_scene` draws a whole :class:`SceneConfig` (env +
trajectory) from an explicit ``np.random.Generator``.

What is randomized (bounds in :class:`GeneratorConfig` and :data:`RANGES`)
    * counts: robots ``robots`` (1-16), tags per robot ``tags`` (1-6), anchors ``anchors``
      (0-36; a single robot gets at least ``single_robot_min_anchors``, i.e. 0 anchors only with
      >= 2 robots; multi-robot scenes have none with probability ``p_no_anchors``);
    * platform: ground (unicycle or holonomic) or aerial (holonomic or unicycle heading control)
      with an altitude band; radius, speed, yaw-rate, acceleration and vertical-speed limits;
      tag ring radius and heights (sometimes nearly coplanar: weak z);
    * arena and obstacles, by layout family (:data:`LAYOUT_FAMILIES`): ``open`` (no obstacles),
      ``boxes`` (1-12 random boxes, some lower than the tags: height-dependent NLOS),
      ``forest`` (many thin pillars), ``corridor`` (long narrow arena, pillars along the walls);
      the arena grows with the number of robots. Obstacles are listed explicitly in the config
      (not ``random_obstacles``), so every trajectory of a scene shares its layout;
    * anchors: perimeter (random inset and 1-3 heights) or scattered explicit positions;
      sometimes all at nearly one height (weak z);
    * UWB: noise, per-pair bias mean/spread, drift and its time constant, NLOS error and
      dropout, dropout, outliers, range limit, rate;
    * camera: on/off (``p_camera_off``), field of view, range, noise, misses, clutter,
      detection slots, occlusion, rate;
    * odometry noise (off with ``p_odometry_off``);
    * trajectory: kind (``kinds``), fast variant (``p_fast``), speed, size, shared/tiled
      layout, lanes, altitude amplitude and period, spiral parameters.

Never a test scene
    Every draw is compared with the test scenes of ``configs/scenes/`` by
    :func:`~amber_loc.data.scenes.scene_signature` (counts, platform, drive, camera, obstacles,
    arena size to 1 m) and :func:`~amber_loc.data.scenes.scene_fingerprint` (exact config hash);
    a draw that matches either is rejected and redrawn (``ValueError`` after
    :data:`MAX_ATTEMPTS` rejections: the ranges only allow test scenes). In addition
    :func:`trajectory_seed` draws pretraining seeds from ``[2**32, 2**63)`` while test-scene
    seeds are below 2**31: no pretraining trajectory replays a test trajectory's random stream.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from amber_env.checked import Checked, num, seq
from amber_env.config import (
    MAX_ANCHORS,
    MAX_ROBOTS,
    MAX_TAGS,
    AnchorConfig,
    CameraConfig,
    EnvConfig,
    ObstacleConfig,
    OdometryConfig,
    RobotConfig,
    TaskConfig,
    UWBConfig,
    WorldConfig,
)

from .scenes import SceneConfig, list_scenes, load_scene, scene_fingerprint, scene_signature
from .trajectories import KINDS, LAYOUTS, TrajectoryConfig

__all__ = ["GeneratorConfig", "LAYOUT_FAMILIES", "RANGES", "MAX_ATTEMPTS", "random_scene",
           "excluded_scene_keys", "is_test_scene", "trajectory_seed", "scene_rng", "SEED_LOW",
           "SEED_HIGH", "describe"]

LAYOUT_FAMILIES = ("open", "boxes", "forest", "corridor")
MAX_ATTEMPTS = 200
SEED_LOW, SEED_HIGH = 2**32, 2**63
_SCENE_STREAM, _TRAJ_STREAM = 11, 12

# Uniform ranges (lo, hi) of the continuous draws; "log" entries are log-uniform.
RANGES: dict[str, tuple[float, float]] = {
    "robot.radius": (0.1, 0.3), "robot.max_speed": (0.5, 2.0), "robot.max_yaw_rate": (1.0, 3.5),
    "robot.max_accel": (1.5, 6.0), "robot.max_vz": (0.3, 1.0), "robot.tag_radius": (0.05, 0.35),
    "robot.tag_z": (0.0, 0.3), "robot.tag_dz": (-0.2, 0.3),
    "world.ceiling": (2.0, 5.0),
    "uwb.noise_std(log)": (0.02, 0.3), "uwb.bias_mean": (-0.1, 0.5), "uwb.bias_std": (0.0, 0.3),
    "uwb.drift_std": (0.0, 0.1), "uwb.drift_tau": (5.0, 120.0), "uwb.nlos_median": (0.1, 1.0),
    "uwb.nlos_log_sigma": (0.3, 1.2), "uwb.nlos_dropout": (0.0, 0.5), "uwb.dropout": (0.0, 0.15),
    "uwb.outlier_prob(log)": (1e-4, 0.02), "uwb.outlier_max": (20.0, 80.0),
    "uwb.max_range": (10.0, 60.0),
    "camera.fov_h_deg": (60.0, 360.0), "camera.fov_v_deg": (40.0, 120.0),
    "camera.max_range": (4.0, 20.0), "camera.noise_deg": (0.1, 3.0),
    "camera.miss_prob": (0.0, 0.3), "camera.clutter_rate": (0.0, 1.5),
    "camera.clutter_elevation_deg": (2.0, 20.0), "camera.height": (0.0, 0.3),
    "odometry.vel_std": (0.005, 0.08), "odometry.vel_frac": (0.0, 0.1),
    "odometry.yaw_rate_std": (0.005, 0.08), "odometry.yaw_rate_frac": (0.0, 0.1),
    "trajectory.speed": (0.3, 0.8), "trajectory.size": (0.5, 0.95),
    "trajectory.z_amplitude": (0.2, 1.0), "trajectory.z_period": (10.0, 40.0),
    "trajectory.spiral_inner": (0.25, 0.6), "trajectory.spiral_period": (15.0, 45.0),
}
_RATES = (5.0, 10.0)
_DETECTION_SLOTS = (4, 8, 12, 16)
_OBSTACLE_GAP = 1.0


@dataclass(frozen=True)
class GeneratorConfig(Checked):
    """Bounds and probabilities of :func:`random_scene` (count pairs are inclusive)."""

    robots: tuple[int, int] = seq((1, 16), 1, MAX_ROBOTS, integer=True, length=2,
                                  ascending=True)
    tags: tuple[int, int] = seq((1, 6), 1, MAX_TAGS, integer=True, length=2, ascending=True)
    anchors: tuple[int, int] = seq((0, 36), 0, MAX_ANCHORS, integer=True, length=2,
                                   ascending=True)
    single_robot_min_anchors: int = num(3, 1, MAX_ANCHORS, integer=True)
    p_no_anchors: float = num(0.35, 0.0, 1.0)
    p_aerial: float = num(0.35, 0.0, 1.0)
    p_holonomic: float = num(0.5, 0.0, 1.0)
    p_camera_off: float = num(0.2, 0.0, 1.0)
    p_odometry_off: float = num(0.1, 0.0, 1.0)
    p_weak_z: float = num(0.15, 0.0, 1.0)
    p_fast: float = num(0.25, 0.0, 1.0)
    layouts: tuple[str, ...] = seq(LAYOUT_FAMILIES, choices=LAYOUT_FAMILIES)
    kinds: tuple[str, ...] = seq(KINDS, choices=KINDS)
    dt: tuple[float, ...] = seq((0.1,), 0.02, 0.5)  # control periods (s)
    max_arena: float = num(150.0, 10.0, 500.0)

    def _check(self) -> None:
        o = "GeneratorConfig"
        m = self.single_robot_min_anchors
        if self.robots[0] == 1 and self.anchors[1] < m:
            raise ValueError(f"{o}.anchors={self.anchors!r} is not allowed with robots="
                             f"{self.robots!r}: single-robot scenes need anchors[1] >= "
                             f"single_robot_min_anchors={m}")


# ---------------------------------------------------------------------------------------------
# Seeds.

def scene_rng(seed: int, scene_index: int) -> np.random.Generator:
    """The generator of pretraining scene ``scene_index`` of a corpus seeded ``seed``."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_SCENE_STREAM,
                                                                          scene_index)))


def trajectory_seed(seed: int, scene_index: int, trajectory_index: int) -> int:
    """The env seed of a pretraining trajectory: in ``[2**32, 2**63)``, disjoint from the
    test scenes' seeds (< 2**31)."""
    ss = np.random.SeedSequence(seed, spawn_key=(_TRAJ_STREAM, scene_index, trajectory_index))
    raw = int(ss.generate_state(1, np.uint64)[0])
    return SEED_LOW + raw % (SEED_HIGH - SEED_LOW)


# ---------------------------------------------------------------------------------------------
# Exclusion of the test scenes.

@functools.lru_cache(maxsize=1)
def excluded_scene_keys() -> tuple[frozenset[tuple[Any, ...]], frozenset[str]]:
    """Signatures and fingerprints of every scene file in ``configs/scenes/``."""
    scenes = [load_scene(n) for n in list_scenes()]
    return (frozenset(scene_signature(s) for s in scenes),
            frozenset(scene_fingerprint(s) for s in scenes))


def is_test_scene(scene: SceneConfig) -> bool:
    """True when ``scene`` has the signature or the fingerprint of a test scene."""
    sigs, prints = excluded_scene_keys()
    return scene_signature(scene) in sigs or scene_fingerprint(scene) in prints


# ---------------------------------------------------------------------------------------------
# Drawing.

def _u(rng: np.random.Generator, key: str) -> float:
    lo, hi = RANGES[key]
    return float(rng.uniform(lo, hi))


def _logu(rng: np.random.Generator, key: str) -> float:
    lo, hi = RANGES[key]
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


def _int(rng: np.random.Generator, bounds: tuple[int, int]) -> int:
    return int(rng.integers(bounds[0], bounds[1] + 1))


def _counts(rng: np.random.Generator, g: GeneratorConfig) -> tuple[int, int, int]:
    n = _int(rng, g.robots)
    tags = _int(rng, g.tags)
    if n == 1:
        anchors = _int(rng, (max(g.anchors[0], g.single_robot_min_anchors), g.anchors[1]))
    elif g.anchors[0] == 0 and rng.random() < g.p_no_anchors:
        anchors = 0
    else:
        anchors = _int(rng, (max(g.anchors[0], 1), g.anchors[1])) if g.anchors[1] > 0 else 0
    return n, tags, anchors


def _arena(rng: np.random.Generator, family: str, n: int, cap: float) -> tuple[float, float]:
    """Width and depth; the area grows with the robot count (>= 8 m^2 per robot)."""
    if family == "corridor":
        width, depth = rng.uniform(30.0, 150.0), rng.uniform(2.5, 8.0)
    elif family == "forest":
        width, depth = rng.uniform(15.0, 60.0), rng.uniform(8.0, 30.0)
    else:
        width, depth = rng.uniform(6.0, 40.0), rng.uniform(6.0, 40.0)
    grow = math.sqrt(max(1.0, 8.0 * n / (width * depth)))
    if family == "corridor":
        width *= grow * grow
    else:
        width, depth = width * grow, depth * grow
    return round(min(width, cap), 2), round(min(depth, cap), 2)


def _apart(c: np.ndarray, radius: float, placed: list[tuple[np.ndarray, float]]) -> bool:
    """The disc (c, radius) keeps a gap of at least :data:`_OBSTACLE_GAP` to every placed disc
    (no pockets between obstacles where a robot could be trapped)."""
    return all(np.linalg.norm(c - pc) >= radius + pr + _OBSTACLE_GAP for pc, pr in placed)


def _obstacles(rng: np.random.Generator, family: str, width: float, depth: float,
               ceiling: float) -> tuple[ObstacleConfig, ...]:
    if family == "open":
        return ()
    out: list[ObstacleConfig] = []
    placed: list[tuple[np.ndarray, float]] = []
    if family == "boxes":
        count = int(rng.integers(1, 13))
        budget = 0.12 * width * depth
        for _ in range(count):
            size = rng.uniform(0.4, min(2.5, 0.3 * min(width, depth)), 2)
            if size.prod() > budget:
                break
            lo = [-width / 2 + size[0] + 0.5, -depth / 2 + size[1] + 0.5]
            hi = [width / 2 - size[0] - 0.5, depth / 2 - size[1] - 0.5]
            radius = float(np.hypot(*size)) / 2
            for _try in range(20):
                c = rng.uniform(lo, hi)
                if _apart(c, radius, placed):
                    break
            else:
                continue
            budget -= size.prod()
            placed.append((c, radius))
            h = ceiling if rng.random() < 0.6 else float(rng.uniform(0.3, ceiling))
            out.append(ObstacleConfig((float(c[0]), float(c[1])), (float(size[0]), float(size[1])),
                                      float(rng.uniform(-90, 90)), h))
    elif family == "forest":
        density = rng.uniform(0.01, 0.04)
        count = int(min(48, density * width * depth))
        for _ in range(count):
            s = float(rng.uniform(0.2, 0.6))
            c = rng.uniform([-width / 2 + 1.0, -depth / 2 + 1.0],
                            [width / 2 - 1.0, depth / 2 - 1.0])
            if not _apart(c, s / math.sqrt(2), placed):
                continue
            placed.append((c, s / math.sqrt(2)))
            out.append(ObstacleConfig((float(c[0]), float(c[1])), (s, s), 0.0, ceiling))
    else:  # corridor: pillars against the long walls
        count = int(rng.integers(0, 9))
        for _ in range(count):
            s = float(rng.uniform(0.4, 0.8))
            x = float(rng.uniform(-width / 2 + 2.0, width / 2 - 2.0))
            side = 1.0 if rng.random() < 0.5 else -1.0
            out.append(ObstacleConfig((x, side * (depth / 2 - s / 2)), (s, s), 0.0, ceiling))
    return tuple(out)


def _anchors(rng: np.random.Generator, count: int, width: float, depth: float, ceiling: float,
             weak_z: bool) -> AnchorConfig:
    if count == 0:
        return AnchorConfig(count=0)
    top = max(0.2, ceiling - 0.1)
    if weak_z:
        base = float(rng.uniform(0.1, top))
        heights = tuple(float(h) for h in base + rng.uniform(0.0, 0.05, 2))
    else:
        heights = tuple(float(h) for h in rng.uniform(0.1, top, int(rng.integers(1, 4))))
    if rng.random() < 0.5:
        inset = float(rng.uniform(0.1, min(1.0, 0.2 * min(width, depth))))
        return AnchorConfig(count=count, layout="perimeter", heights=heights, inset=inset)
    xy = rng.uniform([-width / 2 + 0.2, -depth / 2 + 0.2], [width / 2 - 0.2, depth / 2 - 0.2],
                     (count, 2))
    z = rng.choice(np.array(heights), count) if weak_z else rng.uniform(0.1, top, count)
    pos = tuple((float(x), float(y), float(h)) for (x, y), h in zip(xy, z))
    return AnchorConfig(count=count, layout="explicit", positions=pos, heights=heights)


def _robot(rng: np.random.Generator, g: GeneratorConfig, tags: int, aerial: bool, ceiling: float,
           weak_z: bool) -> RobotConfig:
    holonomic = rng.random() < (max(g.p_holonomic, 0.7) if aerial else g.p_holonomic)
    kw: dict[str, Any] = {
        "kind": "aerial" if aerial else "ground",
        "drive": "holonomic" if holonomic else "unicycle",
        "radius": _u(rng, "robot.radius"), "max_speed": _u(rng, "robot.max_speed"),
        "max_yaw_rate": _u(rng, "robot.max_yaw_rate"), "max_accel": _u(rng, "robot.max_accel"),
        "num_tags": tags, "tag_radius": _u(rng, "robot.tag_radius"),
        "tag_z": _u(rng, "robot.tag_z"),
        "tag_dz": float(rng.uniform(0.0, 0.02)) if weak_z else _u(rng, "robot.tag_dz"),
    }
    if aerial:
        z_min = float(rng.uniform(0.3, min(1.0, ceiling - 1.2)))
        z_max = float(rng.uniform(z_min + 0.5, ceiling - 0.3))
        kw.update(max_vz=_u(rng, "robot.max_vz"), z_min=z_min, z_max=z_max)
    return RobotConfig(**kw)


def _uwb(rng: np.random.Generator) -> UWBConfig:
    return UWBConfig(
        rate_hz=float(rng.choice(_RATES)), max_range=_u(rng, "uwb.max_range"),
        noise_std=_logu(rng, "uwb.noise_std(log)"), bias_mean=_u(rng, "uwb.bias_mean"),
        bias_std=_u(rng, "uwb.bias_std"), drift_std=_u(rng, "uwb.drift_std"),
        drift_tau=_u(rng, "uwb.drift_tau"), nlos_median=_u(rng, "uwb.nlos_median"),
        nlos_log_sigma=_u(rng, "uwb.nlos_log_sigma"), nlos_dropout=_u(rng, "uwb.nlos_dropout"),
        dropout=_u(rng, "uwb.dropout"), outlier_prob=_logu(rng, "uwb.outlier_prob(log)"),
        outlier_max=_u(rng, "uwb.outlier_max"))


def _camera(rng: np.random.Generator, g: GeneratorConfig, n: int) -> CameraConfig:
    enabled = bool(rng.random() >= g.p_camera_off)
    return CameraConfig(
        enabled=enabled, rate_hz=float(rng.choice(_RATES)),
        fov_h_deg=_u(rng, "camera.fov_h_deg"), fov_v_deg=_u(rng, "camera.fov_v_deg"),
        max_range=_u(rng, "camera.max_range"), noise_deg=_u(rng, "camera.noise_deg"),
        miss_prob=_u(rng, "camera.miss_prob"), clutter_rate=_u(rng, "camera.clutter_rate"),
        clutter_elevation_deg=_u(rng, "camera.clutter_elevation_deg"),
        max_detections=int(rng.choice(_DETECTION_SLOTS)), occlusion=bool(rng.random() < 0.9),
        height=_u(rng, "camera.height"))


def _odometry(rng: np.random.Generator, g: GeneratorConfig) -> OdometryConfig:
    return OdometryConfig(
        enabled=bool(rng.random() >= g.p_odometry_off), vel_std=_u(rng, "odometry.vel_std"),
        vel_frac=_u(rng, "odometry.vel_frac"), yaw_rate_std=_u(rng, "odometry.yaw_rate_std"),
        yaw_rate_frac=_u(rng, "odometry.yaw_rate_frac"))


def _trajectory(rng: np.random.Generator, g: GeneratorConfig, family: str) -> TrajectoryConfig:
    kind = str(rng.choice(np.array(g.kinds)))
    tiled_p = 0.7 if family == "corridor" else 0.4
    return TrajectoryConfig(
        kind=kind, fast=bool(rng.random() < g.p_fast), speed=_u(rng, "trajectory.speed"),
        size=_u(rng, "trajectory.size"),
        layout=LAYOUTS[1] if rng.random() < tiled_p else LAYOUTS[0],
        margin=float(rng.uniform(0.3, 1.0)), lanes=int(rng.integers(2, 7)),
        min_leg=float(rng.uniform(1.0, 5.0)), z_amplitude=_u(rng, "trajectory.z_amplitude"),
        z_period=_u(rng, "trajectory.z_period"), spiral_inner=_u(rng, "trajectory.spiral_inner"),
        spiral_period=_u(rng, "trajectory.spiral_period"))


def _draw(rng: np.random.Generator, g: GeneratorConfig, name: str) -> SceneConfig:
    n, tags, anchors = _counts(rng, g)
    family = str(rng.choice(np.array(g.layouts)))
    aerial = bool(rng.random() < g.p_aerial)
    weak_z = bool(rng.random() < g.p_weak_z)
    ceiling = _u(rng, "world.ceiling") if aerial else float(rng.uniform(2.5, 4.0))
    width, depth = _arena(rng, family, n, g.max_arena)
    world = WorldConfig(width=width, depth=depth, ceiling=round(ceiling, 2),
                        dt=float(rng.choice(np.array(g.dt))),
                        obstacles=_obstacles(rng, family, width, depth, ceiling))
    task = TaskConfig(name="navigation") if anchors else \
        TaskConfig(name="formation", shape="grid", spacing=1.0)
    env = EnvConfig(num_robots=n, world=world,
                    robot=_robot(rng, g, tags, aerial, ceiling, weak_z),
                    anchors=_anchors(rng, anchors, width, depth, ceiling, weak_z),
                    uwb=_uwb(rng), camera=_camera(rng, g, n), odometry=_odometry(rng, g),
                    task=task)
    traj = _trajectory(rng, g, family)
    return SceneConfig(name, env, traj, (), f"generated: {family}, {traj.label}")


def random_scene(rng: np.random.Generator, config: GeneratorConfig | None = None,
                 name: str = "gen") -> SceneConfig:
    """A random pretraining scene (no splits: the corpus supplies seeds) that is not a test
    scene; raises ``ValueError`` when the ranges leave nothing but test scenes."""
    g = config or GeneratorConfig()
    for _ in range(MAX_ATTEMPTS):
        scene = _draw(rng, g, name)
        if not is_test_scene(scene):
            return scene
    raise ValueError(f"random_scene: {MAX_ATTEMPTS} draws in a row matched a test scene of "
                     f"configs/scenes/; widen the GeneratorConfig ranges")


def describe(scene: SceneConfig) -> dict[str, Any]:
    """Short JSON-able summary of a scene (for manifests)."""
    cfg = scene.env
    return {"name": scene.name, "num_robots": cfg.num_robots,
            "tags_per_robot": len(cfg.robot.tag_offsets),
            "anchors": scene_signature(scene)[2], "kind": cfg.robot.kind,
            "drive": cfg.robot.drive, "camera": cfg.camera.enabled,
            "obstacles": len(cfg.world.obstacles),
            "arena": [cfg.world.width, cfg.world.depth, cfg.world.ceiling],
            "trajectory": scene.trajectory.label, "description": scene.description}

