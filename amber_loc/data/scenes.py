"""The simulated counterparts of the paper's eight test scenes, and the rollout that records
one trajectory of any scene as a :class:`~amber_loc.data.sequence.Sequence`.

Scene files (``configs/scenes/<name>.yaml``)::

    name: lab-nlos                  # optional; defaults to the file stem
    description: free text          # optional
    scenario: cluttered_lab         # optional: a scenario of configs/scenarios/ as the base
    env: {...}                      # EnvConfig as nested mappings (inline, or overrides of the
                                    # scenario); strict keys, see amber_env.config
    trajectory: {kind: waypoints, fast: true, ...}   # TrajectoryConfig (strict keys)
    splits:                         # one trajectory per split, each its own seed and length
      finetune: {seed: 1101, frames: 150}
      test:     {seed: 1102, frames: 400}

Every scene file must define the splits ``finetune`` (about 150 frames: the paper fine-tunes on
one trajectory) and ``test``. Split seeds are below :data:`MAX_SCENE_SEED` (2**31); the pretraining
generator draws its seeds from ``[2**32, 2**63)`` (see :mod:`amber_loc.data.generator`), so test
trajectories and pretraining trajectories never share a seed.

Rollout (:func:`rollout`)
    ``env.reset(seed)``; the reference is built from a trajectory stream independent of the
    env's (``SeedSequence(seed, spawn_key=(1,))``); a warm-up drives every robot to its reference
    start (at most :data:`MAX_WARMUP_S` simulated seconds, or until no robot got 2 cm closer for
    :data:`STALL_S` s, blocked by an obstacle or another robot; those steps are not recorded); then
    ``frames`` frames are recorded: frame 0 is the state after warm-up, frame k the state after k
    tracking steps. The env runs with ``max_steps`` raised to cover warm-up + frames and, for the
    navigation task, a vanishing goal ``tolerance`` so that an episode never ends early; the
    config actually used is what ``meta["env_config"]`` records.

Sequence metadata (``Sequence.meta``): ``kind`` ("sim"), ``scene``, ``split``, ``seed``,
``frames``, ``warmup_steps``, ``trajectory_kind`` (label, e.g. ``figure8-fast``),
``trajectory`` (the TrajectoryConfig as a dict), ``env_config``
(``dataclasses.asdict(EnvConfig)``, the full noise model, for the Cramer-Rao bound) and
``fingerprint`` (:func:`scene_fingerprint`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from collections.abc import Mapping
from dataclasses import MISSING, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from amber_env.checked import Checked, check_int, num
from amber_env.config import EnvConfig, from_dict, load_config
from amber_env.swarm import SwarmEnv, anchor_positions

from .sequence import Sequence
from .trajectories import Reference, TrackingController, TrajectoryConfig, build_reference

__all__ = ["SplitConfig", "SceneConfig", "Rollout", "TEST_SCENES", "REQUIRED_SPLITS",
           "MAX_SCENE_SEED", "MAX_WARMUP_S", "SCENE_DIR", "list_scenes", "load_scene",
           "scene_from_dict", "scene_to_dict", "scene_fingerprint", "scene_signature",
           "rollout", "simulate", "trajectory_rng"]

SCENE_DIR = Path(__file__).resolve().parents[2] / "configs" / "scenes"
TEST_SCENES = ("sim-circle", "square", "tunnel-drive", "tunnel-fly", "lab-los", "lab-nlos",
               "sim-spiral", "plane")
REQUIRED_SPLITS = ("finetune", "test")
MAX_SCENE_SEED = 2**31
MAX_WARMUP_S = 60.0
STALL_S = 3.0
_TOP_KEYS = ("name", "description", "scenario", "env", "trajectory", "splits")
_TRAJ_STREAM = 1


@dataclass(frozen=True)
class SplitConfig(Checked):
    """One recorded trajectory of a scene: its name, env seed and number of frames."""

    name: str
    seed: int = num(MISSING, 0, MAX_SCENE_SEED - 1, integer=True)
    frames: int = num(MISSING, 1, 10**7, integer=True)

    def _check(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"SplitConfig.name={self.name!r} must be a non-empty string")


@dataclass(frozen=True)
class SceneConfig(Checked):
    """A scene: env config, trajectory spec and named splits (may be empty for generated
    pretraining scenes, whose seeds come from the corpus)."""

    name: str
    env: EnvConfig
    trajectory: TrajectoryConfig
    splits: tuple[SplitConfig, ...] = ()
    description: str = ""

    def _check(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"SceneConfig.name={self.name!r} must be a non-empty string")
        names = [s.name for s in self.splits]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"SceneConfig.splits of scene '{self.name}' repeat the names "
                             f"{dup}; allowed: unique split names")

    def split(self, name: str) -> SplitConfig:
        for s in self.splits:
            if s.name == name:
                return s
        raise ValueError(f"scene '{self.name}' has no split {name!r}; allowed: "
                         f"{[s.name for s in self.splits]}")

    @property
    def split_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.splits)


@dataclass(frozen=True)
class Rollout:
    """A recorded trajectory and the reference it tracked (frame k <-> reference index k)."""

    sequence: Sequence
    reference: Reference
    warmup_steps: int


# ---------------------------------------------------------------------------------------------
# Loading.

def scene_from_dict(data: Mapping[str, Any], name: str | None = None,
                    source: str = "") -> SceneConfig:
    """Build a :class:`SceneConfig` from a mapping in the scene-file format (strict keys)."""
    where = f" in {source}" if source else ""
    if not isinstance(data, Mapping):
        raise ValueError(f"scene{where} must be a mapping, got {type(data).__name__}")
    unknown = sorted(set(data) - set(_TOP_KEYS))
    if unknown:
        raise ValueError(f"unknown scene key(s) {unknown}{where}; allowed: {list(_TOP_KEYS)}")
    scene_name = data.get("name", name)
    if scene_name is None:
        raise ValueError(f"scene{where} has no name")
    env_data = data.get("env", {}) or {}
    if not isinstance(env_data, Mapping):
        raise ValueError(f"scene '{scene_name}': 'env' must be a mapping")
    try:
        env = load_config(data.get("scenario"), **dict(env_data))
        traj = from_dict(TrajectoryConfig, data.get("trajectory", {}) or {}, "trajectory")
    except ValueError as err:
        raise ValueError(f"scene '{scene_name}'{where}: {err}") from err
    splits_data = data.get("splits", {}) or {}
    if not isinstance(splits_data, Mapping):
        raise ValueError(f"scene '{scene_name}': 'splits' must map split names to "
                         f"{{seed, frames}}")
    splits = []
    for split_name, spec in splits_data.items():
        if not isinstance(spec, Mapping):
            raise ValueError(f"scene '{scene_name}': split '{split_name}' must be a mapping")
        extra = sorted(set(spec) - {"seed", "frames"})
        if extra:
            raise ValueError(f"unknown key(s) {extra} in split '{split_name}' of scene "
                             f"'{scene_name}'; allowed: ['seed', 'frames']")
        try:
            splits.append(SplitConfig(str(split_name), spec.get("seed", 0),
                                      spec.get("frames", 150)))
        except ValueError as err:
            raise ValueError(f"scene '{scene_name}', split '{split_name}': {err}") from err
    return SceneConfig(str(scene_name), env, traj, tuple(splits),
                       str(data.get("description", "")))


def scene_to_dict(scene: SceneConfig) -> dict[str, Any]:
    """The scene in the file format with an inline ``env`` (JSON/YAML-able)."""
    return {"name": scene.name, "description": scene.description,
            "env": dataclasses.asdict(scene.env),
            "trajectory": dataclasses.asdict(scene.trajectory),
            "splits": {s.name: {"seed": s.seed, "frames": s.frames} for s in scene.splits}}


def list_scenes() -> list[str]:
    """Names (file stems) of the scene files in ``configs/scenes/``."""
    return sorted(p.stem for p in SCENE_DIR.glob("*.yaml"))


def _scene_path(name_or_path: str | os.PathLike) -> Path:
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") and p.is_file():
        return p
    cand = SCENE_DIR / f"{name_or_path}.yaml"
    if cand.is_file():
        return cand
    raise ValueError(f"scene={str(name_or_path)!r} is neither a YAML file nor one of "
                     f"{list_scenes()}")


def load_scene(name_or_path: str | os.PathLike) -> SceneConfig:
    """Load a scene file by name (``configs/scenes/<name>.yaml``) or path; it must define the
    splits ``finetune`` and ``test``."""
    path = _scene_path(name_or_path)
    with open(path) as fh:
        data = yaml.safe_load(fh) or {}
    scene = scene_from_dict(data, name=path.stem, source=str(path))
    missing = [s for s in REQUIRED_SPLITS if s not in scene.split_names]
    if missing:
        raise ValueError(f"scene file {path} lacks split(s) {missing}; a test scene needs "
                         f"{list(REQUIRED_SPLITS)}")
    return scene


# ---------------------------------------------------------------------------------------------
# Identity of a scene.

def scene_fingerprint(scene: SceneConfig) -> str:
    """Exact identity: sha256 (16 hex digits) of the canonical JSON of env + trajectory (the
    name, description and splits do not count)."""
    body = {"env": dataclasses.asdict(scene.env),
            "trajectory": dataclasses.asdict(scene.trajectory)}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def scene_signature(scene: SceneConfig) -> tuple[Any, ...]:
    """Coarse character of a scene, used to keep generated scenes away from the test scenes:
    (robots, tags per robot, anchors, platform, drive, camera on, obstacles present, arena width
    and depth rounded to 1 m)."""
    cfg = scene.env
    w = cfg.world
    return (cfg.num_robots, len(cfg.robot.tag_offsets), int(anchor_positions(cfg).shape[0]),
            cfg.robot.kind, cfg.robot.drive, bool(cfg.camera.enabled),
            bool(w.obstacles) or w.random_obstacles > 0, round(w.width), round(w.depth))


# ---------------------------------------------------------------------------------------------
# Simulation.

def _runtime_config(cfg: EnvConfig, frames: int, warmup_cap: int) -> EnvConfig:
    """The config the rollout runs: long enough episodes, navigation that never terminates."""
    task = cfg.task
    if task.name == "navigation":
        task = dataclasses.replace(task, tolerance=1e-9)
    return dataclasses.replace(cfg, max_steps=warmup_cap + frames + 2, task=task)


def _warmup_cap(cfg: EnvConfig) -> int:
    w, r = cfg.world, cfg.robot
    diag = math.hypot(w.width, w.depth)
    seconds = min(MAX_WARMUP_S, diag / (0.5 * r.max_speed) + 10.0)
    return int(math.ceil(seconds / w.dt))


def trajectory_rng(seed: int) -> np.random.Generator:
    """The reference's random stream for an env seed (independent of the env's own)."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(_TRAJ_STREAM,)))


def rollout(scene: SceneConfig, seed: int, frames: int, name: str | None = None,
            meta: Mapping[str, Any] | None = None, warmup: bool = True) -> Rollout:
    """Simulate ``frames`` frames of ``scene`` tracking its trajectory (deterministic in
    ``seed``); see the module docstring."""
    check_int("frames", frames, 1)
    check_int("seed", seed, 0)
    cap = _warmup_cap(scene.env) if warmup else 0
    cfg = _runtime_config(scene.env, frames, cap)
    env = SwarmEnv(config=cfg)
    env.reset(seed=seed)
    agents = list(env.possible_agents)
    world = env.world
    truth = env.ground_truth()
    ref = build_reference(scene.trajectory, cfg, world.boxes, truth.position[:, :2], frames + 1,
                          trajectory_rng(seed))
    ctrl = TrackingController(cfg, scene.trajectory, world.boxes)

    def act(a: np.ndarray) -> None:
        env.step({agent: a[i].astype(np.float32) for i, agent in enumerate(agents)})

    steps, best, stalled = 0, math.inf, 0
    stall_cap = int(math.ceil(STALL_S / cfg.world.dt))
    while steps < cap and stalled < stall_cap \
            and not ctrl.at_start(ref, truth.position, truth.yaw):
        act(ctrl.home(ref, truth.position, truth.yaw))
        truth = env.ground_truth()
        steps += 1
        err = float(np.max(np.linalg.norm(truth.position - ref.position[0], axis=1)))
        best, stalled = (err, 0) if err < best - 0.02 else (best, stalled + 1)
    frames_out, truths = [env.measurements()], [truth]
    for k in range(frames - 1):
        act(ctrl.track(ref, k, truth.position, truth.yaw))
        truth = env.ground_truth()
        frames_out.append(env.measurements())
        truths.append(truth)
    info = {"kind": "sim", "scene": scene.name, "seed": seed, "frames": frames,
            "warmup_steps": steps, "trajectory_kind": scene.trajectory.label,
            "trajectory": dataclasses.asdict(scene.trajectory),
            "env_config": dataclasses.asdict(cfg), "fingerprint": scene_fingerprint(scene),
            **dict(meta or {})}
    seq = Sequence.from_frames(name or f"{scene.name}/{seed}", frames_out, truths, info)
    return Rollout(seq, ref, steps)


def simulate(scene: SceneConfig | str | os.PathLike, split: str,
             frames: int | None = None) -> Sequence:
    """Record the ``split`` trajectory of a scene (name, path or :class:`SceneConfig`);
    ``frames`` overrides the split's length (e.g. tiny runs in tests)."""
    sc = scene if isinstance(scene, SceneConfig) else load_scene(scene)
    sp = sc.split(split)
    n = sp.frames if frames is None else frames
    return rollout(sc, sp.seed, n, name=f"{sc.name}/{split}", meta={"split": split}).sequence
