"""Typed, frozen configuration of a swarm scene, loaded from YAML.

Every component has its own frozen dataclass. A scene file in ``configs/scenarios/`` mirrors
:class:`EnvConfig` as nested mappings; :func:`load_config` reads it, applies overrides and
validates every field. Unknown keys and out-of-range values raise :class:`ValueError` naming the
field (dotted path), the value and what is allowed. Units are SI (m, s, rad) except fields whose
name ends in ``_deg``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from .checked import Checked, choice, num

__all__ = [
    "ObstacleConfig", "WorldConfig", "RobotConfig", "AnchorConfig", "UWBConfig",
    "CameraConfig", "OdometryConfig", "TaskConfig", "EnvConfig", "load_config",
    "scenario_path", "list_scenarios", "from_dict", "MAX_ROBOTS", "MAX_TAGS", "MAX_ANCHORS",
]

MAX_ROBOTS, MAX_TAGS, MAX_ANCHORS = 32, 6, 36
Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class ObstacleConfig(Checked):
    """A static box (walls are thin boxes). ``height`` limits NLOS/occlusion to below it."""

    center: tuple[float, float] = (0.0, 0.0)
    size: tuple[float, float] = (1.0, 1.0)
    angle_deg: float = num(0.0, -360.0, 360.0)
    height: float = num(3.0, 0.0, 100.0, lo_open=True)

    def _check(self) -> None:
        if min(self.size) <= 0:
            raise ValueError(f"ObstacleConfig.size={self.size} must be positive in both axes")


@dataclass(frozen=True)
class WorldConfig(Checked):
    """Arena ``[-width/2, width/2] x [-depth/2, depth/2]``, walls around it, static obstacles."""

    width: float = num(20.0, 1.0, 500.0)
    depth: float = num(20.0, 1.0, 500.0)
    ceiling: float = num(3.0, 0.5, 100.0)
    dt: float = num(0.1, 0.005, 1.0)
    substeps: int = num(4, 1, 50)
    wall_thickness: float = num(0.2, 0.01, 5.0)
    obstacles: tuple[ObstacleConfig, ...] = ()
    random_obstacles: int = num(0, 0, 64)
    random_obstacle_size: tuple[float, float] = (0.5, 2.0)


@dataclass(frozen=True)
class RobotConfig(Checked):
    """Body, drive and actuator limits shared by all robots, and UWB tag offsets (body frame).

    ``tags`` empty means ``num_tags`` tags generated on a ring of ``tag_radius`` at heights
    alternating between ``tag_z`` and ``tag_z + tag_dz`` (so that a 2+ tag robot sees its yaw and
    a 3+ tag robot is not coplanar).
    """

    kind: str = choice("ground", "ground", "aerial")
    drive: str = choice("unicycle", "unicycle", "holonomic")
    radius: float = num(0.2, 0.02, 2.0)
    max_speed: float = num(1.0, 0.0, 20.0, lo_open=True)
    max_yaw_rate: float = num(2.0, 0.0, 20.0, lo_open=True)
    max_accel: float = num(3.0, 0.0, 100.0, lo_open=True)
    max_vz: float = num(0.5, 0.0, 10.0)
    z_ground: float = num(0.0, -10.0, 10.0)
    z_min: float = num(0.5, 0.0, 100.0)
    z_max: float = num(2.5, 0.0, 100.0)
    num_tags: int = num(1, 1, MAX_TAGS)
    tags: tuple[Vec3, ...] = ()
    tag_radius: float = num(0.15, 0.0, 2.0)
    tag_z: float = num(0.1, -2.0, 2.0)
    tag_dz: float = num(0.1, -2.0, 2.0)

    def _check(self) -> None:
        if len(self.tags) > MAX_TAGS:
            raise ValueError(f"RobotConfig.tags has {len(self.tags)} entries; "
                             f"allowed 1..{MAX_TAGS}")
        if self.kind == "aerial" and self.z_min > self.z_max:
            raise ValueError(f"RobotConfig.z_min={self.z_min} > z_max={self.z_max}")

    @property
    def tag_offsets(self) -> tuple[Vec3, ...]:
        """The body-frame tag offsets in use (explicit ``tags`` or the generated ring)."""
        if self.tags:
            return self.tags
        if self.num_tags == 1:
            return ((0.0, 0.0, self.tag_z),)
        out = []
        for k in range(self.num_tags):
            a = 2.0 * math.pi * k / self.num_tags
            z = self.tag_z + (self.tag_dz if k % 2 else 0.0)
            out.append((self.tag_radius * math.cos(a), self.tag_radius * math.sin(a), z))
        return tuple(out)


@dataclass(frozen=True)
class AnchorConfig(Checked):
    """Fixed UWB anchors. ``perimeter``: ``count`` anchors spaced along the arena border (inset
    by ``inset``) with heights cycling through ``heights``; ``explicit``: the first ``count`` of
    ``positions`` (all of them when ``count`` is -1)."""

    count: int = num(0, -1, MAX_ANCHORS)
    layout: str = choice("perimeter", "perimeter", "explicit")
    positions: tuple[Vec3, ...] = ()
    heights: tuple[float, ...] = (0.5, 2.0)
    inset: float = num(0.5, 0.0, 50.0)

    def _check(self) -> None:
        if self.layout == "explicit" and self.count > len(self.positions):
            raise ValueError(f"AnchorConfig.count={self.count} exceeds the "
                             f"{len(self.positions)} explicit positions")
        if len(self.positions) > MAX_ANCHORS:
            raise ValueError(f"AnchorConfig.positions has {len(self.positions)} entries; "
                             f"allowed 0..{MAX_ANCHORS}")
        if self.layout == "perimeter" and self.count == -1:
            raise ValueError("AnchorConfig.count=-1 (all) needs layout='explicit'")
        if not self.heights:
            raise ValueError("AnchorConfig.heights must not be empty")


@dataclass(frozen=True)
class UWBConfig(Checked):
    """Two-way ranging. Range = true distance + per-pair bias (mean ``bias_mean``, spread
    ``bias_std``; drawn at every reset from the episode's generator, or with ``bias_seed`` once
    for the deployment: the same radios, so the same biases, in every episode) +
    Ornstein-Uhlenbeck drift (stationary std ``drift_std``,
    time constant ``drift_tau``) + Gaussian noise ``noise_std``; NLOS adds a positive lognormal
    error (median ``nlos_median``, log-sd ``nlos_log_sigma``) and raises the dropout to
    ``nlos_dropout``; with ``outlier_prob`` a range is replaced by a uniform draw in
    ``[0, outlier_max]``. Each pair is measured at ``rate_hz`` (at most once per control step)."""

    enabled: bool = True
    inter_robot: bool = True
    to_anchors: bool = True
    rate_hz: float = num(10.0, 0.0, 1000.0, lo_open=True)
    max_range: float = num(30.0, 0.0, 1000.0, lo_open=True)
    noise_std: float = num(0.05, 0.0, 10.0)
    bias_mean: float = num(0.15, -5.0, 5.0)
    bias_std: float = num(0.08, 0.0, 5.0)
    drift_std: float = num(0.02, 0.0, 5.0)
    drift_tau: float = num(30.0, 0.0, 1e6, lo_open=True)
    nlos_median: float = num(0.3, 0.0, 20.0)
    nlos_log_sigma: float = num(0.8, 0.0, 5.0)
    nlos_dropout: float = num(0.2, 0.0, 1.0)
    dropout: float = num(0.02, 0.0, 1.0)
    outlier_prob: float = num(0.001, 0.0, 1.0)
    outlier_max: float = num(50.0, 0.0, 1e4)
    bias_seed: int | None = num(None, 0, 2**63 - 1, integer=True, optional=True)


@dataclass(frozen=True)
class CameraConfig(Checked):
    """Anonymous detections of other robots: unit bearings in the observer's body frame."""

    enabled: bool = True
    rate_hz: float = num(10.0, 0.0, 1000.0, lo_open=True)
    fov_h_deg: float = num(120.0, 0.0, 360.0, lo_open=True)
    fov_v_deg: float = num(90.0, 0.0, 180.0, lo_open=True)
    max_range: float = num(8.0, 0.0, 1000.0, lo_open=True)
    noise_deg: float = num(0.3, 0.0, 45.0)
    miss_prob: float = num(0.05, 0.0, 1.0)
    clutter_rate: float = num(0.3, 0.0, 50.0)
    clutter_elevation_deg: float = num(10.0, 0.0, 90.0)
    max_detections: int = num(8, 1, 64)
    occlusion: bool = True
    height: float = num(0.2, -5.0, 5.0)


@dataclass(frozen=True)
class OdometryConfig(Checked):
    """Body-frame velocity and yaw rate with noise ``std + frac * |value|``."""

    enabled: bool = True
    vel_std: float = num(0.02, 0.0, 10.0)
    vel_frac: float = num(0.03, 0.0, 1.0)
    yaw_rate_std: float = num(0.02, 0.0, 10.0)
    yaw_rate_frac: float = num(0.03, 0.0, 1.0)


@dataclass(frozen=True)
class TaskConfig(Checked):
    """Task and observation layout; see :mod:`amber_env.tasks` for the reward definitions."""

    name: str = choice("formation", "formation", "navigation")
    neighbours: int = num(4, 0, MAX_ROBOTS - 1)
    shape: str = choice("wedge", "wedge", "line", "circle", "grid")
    spacing: float = num(1.0, 0.1, 50.0)
    leader_speed: float = num(0.3, 0.0, 20.0)
    leader_turn: float = num(0.15, 0.0, 20.0)
    feasible_turns: bool = False
    slot_velocity: bool = False
    tolerance: float = num(0.3, 0.0, 50.0, lo_open=True)
    goal_margin: float = num(1.0, 0.0, 50.0)
    collision_penalty: float = num(0.5, 0.0, 100.0)
    success_bonus: float = num(5.0, 0.0, 1000.0)
    observe_range: float = num(10.0, 0.0, 1000.0, lo_open=True)


@dataclass(frozen=True)
class EnvConfig(Checked):
    """A whole scene: number of robots, episode length and one section per component."""

    num_robots: int = num(4, 1, MAX_ROBOTS)
    max_steps: int = num(500, 1, 10**7)
    world: WorldConfig = WorldConfig()
    robot: RobotConfig = RobotConfig()
    anchors: AnchorConfig = AnchorConfig()
    uwb: UWBConfig = UWBConfig()
    camera: CameraConfig = CameraConfig()
    odometry: OdometryConfig = OdometryConfig()
    task: TaskConfig = TaskConfig()

    def _check(self) -> None:
        if self.task.name == "formation" and self.num_robots < 2:
            raise ValueError(f"num_robots={self.num_robots}: task 'formation' needs at least 2 "
                             f"robots (a leader and a follower); use task='navigation'")
        if self.task.feasible_turns and self.task.leader_speed >= self.robot.max_speed:
            raise ValueError(f"task.feasible_turns with task.leader_speed="
                             f"{self.task.leader_speed} >= robot.max_speed="
                             f"{self.robot.max_speed} leaves the leader no turn rate; lower "
                             f"leader_speed or set feasible_turns false")
        if self.task.name == "navigation" and self.anchors.count == 0:
            raise ValueError("task 'navigation' works in the map frame and needs anchors; "
                             "set num_anchors >= 3")
        if self.world.random_obstacles and min(self.world.random_obstacle_size) <= 0:
            raise ValueError("WorldConfig.random_obstacle_size must be positive")


# ---------------------------------------------------------------------------------------------
# Building dataclasses from plain mappings (strict).

def from_dict(cls: type, data: Mapping[str, Any], path: str = "") -> Any:
    """Build the frozen dataclass ``cls`` from ``data``; unknown keys raise ``ValueError``."""
    if not isinstance(data, Mapping):
        raise ValueError(f"config section '{path or cls.__name__}' must be a mapping, "
                         f"got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        where = f"'{path}'" if path else "the top level"
        raise ValueError(f"unknown config key(s) {unknown} in {where}; allowed: {names}")
    kwargs = {k: _convert(hints[k], v, f"{path}.{k}" if path else k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except TypeError as err:  # wrong value types reaching the constructor
        raise ValueError(f"config section '{path or cls.__name__}': {err}") from err


def _convert(hint: Any, value: Any, path: str) -> Any:
    if dataclasses.is_dataclass(hint):
        return from_dict(hint, value, path)  # type: ignore[arg-type]
    origin = typing.get_origin(hint)
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"config field '{path}'={value!r} must be a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ValueError(f"config field '{path}'={value!r} must have {len(args)} entries")
        return tuple(_convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"config field '{path}'={value!r} must be a number")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"config field '{path}'={value!r} must be an integer")
        return value
    if hint is bool and not isinstance(value, bool):
        raise ValueError(f"config field '{path}'={value!r} must be true or false")
    if hint is str and not isinstance(value, str):
        raise ValueError(f"config field '{path}'={value!r} must be a string")
    return value


# ---------------------------------------------------------------------------------------------
# Scenario files and overrides.

def _scenario_dirs() -> list[Path]:
    dirs = [Path(p) for p in os.environ.get("AMBER_SCENARIO_PATH", "").split(os.pathsep) if p]
    dirs.append(Path(__file__).resolve().parents[1] / "configs" / "scenarios")
    return dirs


def list_scenarios() -> list[str]:
    """Names of the scenario files found on the scenario path."""
    names = {p.stem for d in _scenario_dirs() if d.is_dir() for p in d.glob("*.yaml")}
    return sorted(names)


def scenario_path(scenario: str | os.PathLike) -> Path:
    """Resolve a scenario name (file stem in ``configs/scenarios/``) or a path to a YAML file."""
    p = Path(scenario)
    if p.suffix in (".yaml", ".yml") and p.is_file():
        return p
    for d in _scenario_dirs():
        cand = d / f"{scenario}.yaml"
        if cand.is_file():
            return cand
    raise ValueError(f"scenario={str(scenario)!r} is neither a YAML file nor one of "
                     f"{list_scenarios()}")


def _deep_merge(base: dict, extra: Mapping[str, Any]) -> dict:
    out = dict(base)
    for k, v in extra.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _deep_merge(dict(out[k]), v)
        else:
            out[k] = v
    return out


def _dotted_to_nested(overrides: Mapping[str, Any]) -> dict:
    nested: dict = {}
    for key, value in overrides.items():
        parts = key.replace("__", ".").split(".")
        node = nested
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        if isinstance(value, Mapping) and isinstance(node.get(parts[-1]), Mapping):
            node[parts[-1]] = _deep_merge(node[parts[-1]], value)
        else:
            node[parts[-1]] = value
    return nested


_SHORTCUTS = {"tags_per_robot": ("robot", "num_tags"), "num_anchors": ("anchors", "count"),
              "task": ("task", "name")}


def load_config(scenario: str | os.PathLike | None = None, **overrides: Any) -> EnvConfig:
    """Load a scenario and apply overrides.

    ``overrides`` may be top-level fields (``num_robots=8``), whole or partial sections as
    mappings (``uwb={"noise_std": 0.1}``), dotted or double-underscore paths
    (``**{"uwb.noise_std": 0.1}`` or ``uwb__noise_std=0.1``), or the shortcuts
    ``tags_per_robot`` (sets ``robot.num_tags`` and drops explicit ``robot.tags``),
    ``num_anchors`` (``anchors.count``) and ``task`` (a task name, ``task.name``).
    ``None`` values are ignored.
    """
    data: dict = {}
    if scenario is not None:
        with open(scenario_path(scenario)) as fh:
            loaded = yaml.safe_load(fh) or {}
        if not isinstance(loaded, Mapping):
            raise ValueError(f"scenario file {scenario_path(scenario)} must hold a mapping")
        data = dict(loaded)
    plain: dict[str, Any] = {}
    for key, value in overrides.items():
        if value is None:
            continue
        if key in _SHORTCUTS and not (key == "task" and isinstance(value, Mapping)):
            section, name = _SHORTCUTS[key]
            plain[f"{section}.{name}"] = value
            if key == "tags_per_robot":
                plain["robot.tags"] = []
        else:
            plain[key] = value
    return from_dict(EnvConfig, _deep_merge(data, _dotted_to_nested(plain)))
