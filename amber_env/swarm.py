"""The swarm environment core: a PettingZoo ``ParallelEnv`` (documented in :mod:`swarm_v0`)."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from .belief import NEIGHBOUR_FEATURES, Belief, neighbour_features
from .config import EnvConfig, load_config
from .geometry import body_to_world
from .measurements import GroundTruth, MeasurementFrame, SensorLayout
from .sensors import CameraSensor, OdometrySensor, UWBSensor
from .tasks import make_task
from .tasks.base import EXTRA, ODOM, OWN, TARGET
from .world import World, WorldState, action_dim

__all__ = ["SwarmEnv", "anchor_positions"]


def anchor_positions(cfg: EnvConfig) -> np.ndarray:
    """(A, 3) anchor positions of a config (perimeter layout or explicit list)."""
    a = cfg.anchors
    if a.layout == "explicit":
        pos = np.array(a.positions, float).reshape(-1, 3)
        return pos if a.count == -1 else pos[: a.count]
    n = a.count
    w, d = cfg.world.width / 2 - a.inset, cfg.world.depth / 2 - a.inset
    perim = 4 * (w + d)
    s = (np.arange(n) + 0.5) * perim / max(n, 1)
    edges = np.array([2 * w, 2 * d, 2 * w, 2 * d])
    starts = np.concatenate([[0], np.cumsum(edges)[:-1]])
    e = np.searchsorted(np.cumsum(edges), s, side="right").clip(0, 3)
    u = s - starts[e]
    x = np.select([e == 0, e == 1, e == 2, e == 3], [-w + u, np.full(n, w), w - u,
                                                      np.full(n, -w)])
    y = np.select([e == 0, e == 1, e == 2, e == 3], [np.full(n, -d), -d + u, np.full(n, d),
                                                      d - u])
    z = np.array([a.heights[k % len(a.heights)] for k in range(n)], float)
    return np.column_stack([x, y, z]).reshape(-1, 3)


class SwarmEnv(ParallelEnv):
    """Multi-robot world with UWB, anonymous camera and odometry sensing.

    Args:
        scenario: name of a file in ``configs/scenarios/`` or a path to a YAML file; ``None``
            starts from the defaults of :class:`~amber_env.config.EnvConfig`.
        config: a ready :class:`EnvConfig` (then ``scenario`` and overrides must be absent).
        render_mode: ``None``, ``"rgb_array"`` or ``"human"``.
        **overrides: see :func:`amber_env.config.load_config` (``num_robots``,
            ``tags_per_robot``, ``num_anchors``, ``task``, ``max_steps``, sections, dotted paths).
    """

    metadata: dict[str, Any] = {"name": "swarm_v0", "render_modes": ["rgb_array", "human"],
                                "render_fps": 10, "is_parallelizable": True}

    def __init__(self, scenario: str | None = None, *, config: EnvConfig | None = None,
                 render_mode: str | None = None, **overrides: Any) -> None:
        if config is not None and (scenario is not None or overrides):
            raise ValueError("pass either config=EnvConfig(...) or scenario/overrides, not both")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode={render_mode!r}; allowed: None, "
                             f"{self.metadata['render_modes']}")
        self.cfg = config if config is not None else load_config(scenario, **overrides)
        self.render_mode = render_mode
        cfg, n = self.cfg, self.cfg.num_robots
        self.possible_agents = [f"robot_{i}" for i in range(n)]
        self.agents: list[str] = []
        self.world = World(cfg)
        offsets = np.array(cfg.robot.tag_offsets, float)
        cam = cfg.camera
        self.layout = SensorLayout(n, offsets.shape[0], anchor_positions(cfg), offsets,
                                   cam.fov_h_deg if cam.enabled else None,
                                   cam.max_range if cam.enabled else None)
        self.uwb = UWBSensor(cfg.uwb, self.layout, cfg.world.dt)
        self.camera = CameraSensor(cfg.camera, n, cfg.robot.radius, cfg.world.dt)
        self.odometry = OdometrySensor(cfg.odometry, n)
        self.task = make_task(cfg)
        self.k = min(cfg.task.neighbours, n - 1)
        self.obs_dim = OWN + ODOM + TARGET + EXTRA + self.k * NEIGHBOUR_FEATURES
        w = cfg.world
        self.obs_bound = float(np.hypot(np.hypot(w.width, w.depth), w.ceiling)
                               + cfg.task.observe_range + 10.0 * cfg.robot.max_speed)
        obs_space = gymnasium.spaces.Box(-self.obs_bound, self.obs_bound, (self.obs_dim,),
                                         np.float32)
        act_space = gymnasium.spaces.Box(-1.0, 1.0, (action_dim(cfg),), np.float32)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: act_space for a in self.possible_agents}
        self.np_random, self.np_random_seed = seeding.np_random(None)
        self._step = 0
        self._state: WorldState | None = None
        self._frame: MeasurementFrame | None = None
        self._truth: GroundTruth | None = None
        self._renderer: Any = None
        self._overlay: dict[str, np.ndarray | None] = {}

    # ---- PettingZoo API ------------------------------------------------------------------
    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        return self.action_spaces[agent]

    def reset(self, seed: int | None = None,
              options: dict | None = None) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        if seed is not None or self._state is None:
            self.np_random, self.np_random_seed = seeding.np_random(seed)
        rng = self.np_random
        self.world.reset(rng)  # obstacles first, so that spawning can avoid them
        xy, yaw = self.task.spawn(rng, self.world)
        self.world._build_space(xy, yaw)
        state = self.world.state()
        self.task.reset(rng, self.world, state)
        self.uwb.reset(rng)
        self.camera.reset(rng)
        self._step = 0
        self.agents = list(self.possible_agents)
        self._sense(state)
        infos = {a: {"success": False} for a in self.agents}
        return self.observations(), infos

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called after the episode ended (all agents are done); "
                               "call reset() first")
        state = self.world.step(self._action_array(actions))
        self._step += 1
        self._sense(state)
        res = self.task.evaluate(state, self._step)
        truncated = self._step >= self.cfg.max_steps
        obs = self.observations()
        agents = self.agents
        rewards = dict(zip(agents, res.reward.tolist()))
        terms = dict.fromkeys(agents, res.terminated)
        truncs = dict.fromkeys(agents, truncated and not res.terminated)
        infos = {a: {"success": res.success, "collisions": c, **res.metrics}
                 for a, c in zip(agents, state.collisions.tolist())}
        if res.terminated or truncated:
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def _action_array(self, actions: dict[str, Any]) -> np.ndarray:
        missing = [a for a in self.agents if a not in actions]
        unknown = [a for a in actions if a not in self.agents]
        if missing or unknown:
            raise ValueError(f"actions must have one entry per live agent; missing {missing}, "
                             f"unknown {unknown}")
        dim = action_dim(self.cfg)
        try:
            out = np.array([actions[a] for a in self.agents], dtype=float)
        except ValueError:  # ragged shapes: fall through to the per-agent message below
            out = np.empty((0, 0))
        if out.shape != (len(self.agents), dim):
            for a in self.agents:
                shape = np.shape(actions[a])
                if shape != (dim,):
                    raise ValueError(f"action of {a} has shape {shape}; expected ({dim},)")
        if not np.isfinite(out).all():
            bad = [a for i, a in enumerate(self.agents) if not np.isfinite(out[i]).all()]
            raise ValueError(f"actions of {bad} contain NaN or inf; actions must be finite "
                             f"(values outside [-1, 1] are clipped)")
        return out

    # ---- sensing --------------------------------------------------------------------------
    def _sense(self, state: WorldState) -> None:
        t = self._step * self.cfg.world.dt
        rng, boxes = self.np_random, self.world.boxes
        tags = body_to_world(state.position, state.yaw, self.layout.tag_offsets)
        sensor_pos = np.concatenate([self.layout.anchor_positions, tags.reshape(-1, 3)])
        ranges, rt = self.uwb.measure(rng, t, sensor_pos, boxes)
        bearings, bt = self.camera.measure(rng, t, state.position, state.yaw, boxes)
        odom = self.odometry.measure(rng, state.velocity, state.yaw, state.yaw_rate)
        self._state = state
        self._frame = MeasurementFrame(self._step, t, self.layout, ranges, bearings, odom)
        self._truth = GroundTruth(self._step, t, state.position, state.yaw, state.velocity,
                                  state.yaw_rate, tags, rt["true"], rt["nlos"], rt["outlier"],
                                  rt["error"], bt["robot"], bt["true"], bt["visible"],
                                  state.collisions)

    def measurements(self) -> MeasurementFrame:
        """The latest :class:`MeasurementFrame` (after ``reset`` or the last ``step``)."""
        if self._frame is None:
            raise RuntimeError("call reset() before measurements()")
        return self._frame

    def ground_truth(self) -> GroundTruth:
        """The :class:`GroundTruth` matching :meth:`measurements`."""
        if self._truth is None:
            raise RuntimeError("call reset() before ground_truth()")
        return self._truth

    def truth_belief(self) -> Belief:
        assert self._state is not None
        return Belief.from_truth(self._state.position, self._state.yaw)

    def observations(self, belief: Belief | None = None) -> dict[str, np.ndarray]:
        """Per-agent observations from ``belief`` (default: ground truth for every agent).

        A localization wrapper passes its tracker's estimates here; the env is unchanged.
        """
        if self._frame is None:
            raise RuntimeError("call reset() before observations()")
        n = self.cfg.num_robots
        if belief is None:
            belief = self.truth_belief()
        else:
            belief.check(n)
        own, target, extra = self.task.target_features(belief, self._step)
        odo = self._frame.odometry
        nb = neighbour_features(belief, self.k, self.cfg.task.observe_range).reshape(n, -1)
        flat = np.concatenate([own, odo.velocity, odo.yaw_rate[:, None], target, extra, nb], 1)
        flat = np.clip(flat, -self.obs_bound, self.obs_bound).astype(np.float32)
        if len(self.agents) == len(self.possible_agents):
            return dict(zip(self.possible_agents, flat))
        live = set(self.agents)
        return {a: flat[i] for i, a in enumerate(self.possible_agents) if a in live}

    # ---- rendering -------------------------------------------------------------------------
    def set_render_estimate(self, xy: np.ndarray | None, yaw: np.ndarray | None = None,
                            cov: np.ndarray | None = None) -> None:
        """Estimates (N, 2), headings (N,) and covariances (N, 2, 2) drawn on later frames."""
        self._overlay = {"est_xy": xy, "est_yaw": yaw, "est_cov": cov}

    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gymnasium.logger.warn("render() called with render_mode=None")
            return None
        from .rendering import render_env_frame
        return render_env_frame(self)

    def close(self) -> None:
        if self._renderer is not None and hasattr(self._renderer, "close"):
            self._renderer.close()
        self._renderer = None

    def state(self) -> np.ndarray:
        """Global state: every robot's true (x, y, z, yaw), flattened."""
        assert self._state is not None
        return np.concatenate([self._state.position, self._state.yaw[:, None]], 1).ravel()
