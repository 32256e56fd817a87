"""``swarm_v0``: a swarm of robots that sense each other the way real robots do.

Robots move in a pymunk world (walls, static boxes; ground robots with unicycle or holonomic
drive, or aerial robots with a kinematic altitude channel) and sense through UWB two-way ranging
(tag-tag between robots and tag-anchor; noise, per-pair bias, drift, NLOS, dropouts, outliers,
stable sensor ids), anonymous camera bearings (field of view, occlusion, misses, clutter, no
identities) and odometry. After each step ``env.unwrapped.measurements()`` gives the
:class:`~amber_env.measurements.MeasurementFrame` and ``env.unwrapped.ground_truth()`` the
matching :class:`~amber_env.measurements.GroundTruth`.

Usage::

    from amber_env import swarm_v0
    env = swarm_v0.parallel_env(scenario="open_field", num_robots=8, render_mode="rgb_array")
    obs, infos = env.reset(seed=0)
    while env.agents:
        obs, rew, term, trunc, infos = env.step({a: env.action_space(a).sample()
                                                 for a in env.agents})

Agents
    ``robot_0 .. robot_{N-1}``. In ``formation`` robot_0 is the leader.

Action space
    ``Box(-1, 1, (d,), float32)``, normalized commands scaled by the actuator limits:
    unicycle ``(v, w)``, holonomic ``(vx, vy, w)`` (body frame); aerial robots add ``vz`` last.
    Values outside [-1, 1] are clipped; NaN/inf raise ``ValueError``. Commanded velocity is
    rate-limited by ``robot.max_accel`` and held over ``world.substeps`` physics steps.

Observation space
    ``Box(-B, B, (16 + 5K,), float32)`` with K = ``min(task.neighbours, N - 1)`` and B the
    arena diagonal + ``task.observe_range`` + 10 ``robot.max_speed`` (values are clipped to it):
    own pose in the task frame (5), measured odometry (4), body-frame target offset and distance
    (4), three task extras, and the K nearest believed neighbours (dx, dy, dz, distance, mask);
    see :mod:`amber_env.tasks.base`. Built from a pose belief, ground truth by default;
    ``env.unwrapped.observations(belief)`` rebuilds them from any
    :class:`~amber_env.belief.Belief` (how a localization wrapper swaps in estimates).

Rewards, termination, infos
    Per task (:mod:`amber_env.tasks.formation`, :mod:`amber_env.tasks.navigation`). Every step
    truncates at ``max_steps``. ``infos[agent]`` has ``success`` (bool), ``collisions`` and the
    task metric (``formation_error`` or ``goal_distance``, m). After the last step ``agents`` is
    empty and ``step`` raises ``RuntimeError``.

Arguments
    ``scenario`` (file stem in ``configs/scenarios/`` or a YAML path), ``num_robots`` (1-32),
    ``tags_per_robot`` (1-6), ``num_anchors`` (0-36), ``task`` (``formation`` |
    ``navigation``), ``max_steps``, ``render_mode`` (``None`` | ``rgb_array`` | ``human``), and
    any field of :class:`~amber_env.config.EnvConfig` as a section mapping (``uwb={...}``) or a
    dotted / double-underscore path (``uwb__noise_std=0.1``). ``config=EnvConfig(...)`` passes
    a ready config. Unknown keys and out-of-range values raise ``ValueError``.

Seeding
    The env owns one ``np.random.Generator`` (``env.unwrapped.np_random``), seeded by
    ``reset(seed=...)`` and handed to the world and every sensor; no global random state.
    One exception, by request: ``uwb.bias_seed`` draws the per-pair UWB biases once from a
    generator of their own (one deployment's radios, shared by every episode).

Version history
    * v0: initial release. Added since, defaults unchanged (same episodes under a seed):
      ``task.feasible_turns`` (formation leader turns bounded by the farthest slot's speed);
      ``task.slot_velocity`` (formation followers' ``extra`` block carries their slot's
      velocity from the leader's broadcast command);
      ``SensorLayout.camera_fov_deg`` / ``camera_range`` (the camera's calibration in every
      ``MeasurementFrame``, None without a camera); ``uwb.bias_seed`` (per-pair biases fixed
      for the deployment instead of drawn per episode; default None: per episode).
"""

from __future__ import annotations

from typing import Any

from pettingzoo import AECEnv
from pettingzoo.utils.conversions import parallel_to_aec

from .swarm import SwarmEnv

__all__ = ["env", "parallel_env", "raw_env"]

raw_env = SwarmEnv


def parallel_env(scenario: str | None = None, **kwargs: Any) -> SwarmEnv:
    """The native parallel env (no wrappers)."""
    return SwarmEnv(scenario, **kwargs)


def env(scenario: str | None = None, **kwargs: Any) -> AECEnv:
    """The AEC version: ``parallel_to_aec`` plus PettingZoo's order enforcing."""
    return parallel_to_aec(parallel_env(scenario, **kwargs))
