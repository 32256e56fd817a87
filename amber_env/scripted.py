"""Scripted controllers that act on observations only (so they run on any belief).

:func:`scripted_actions` steers each robot to the target in its observation (``target`` block)
with neighbour repulsion, plus a formation follower's slot velocity where its ``extra`` block
carries one (``task.slot_velocity``), and the formation leader tracks its commanded velocity.
Used by the demo, the tests and as a non-learned baseline controller.

``escape`` (rad, 0 = off, the default; unicycle robots only) frees followers pinned against an
obstacle the observation does not show: a follower that drives at its target (heading within 0.5
rad, wanted speed above a third of ``robot.max_speed``) while its measured forward speed (the
odometry block) stays under a tenth of the wanted one turns its heading ``escape`` rad to the
left (a fixed side: it slides along the obstacle instead of dithering). Memoryless, and it reads
only odometry, so it acts the same under every tracker.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .belief import NEIGHBOUR_FEATURES
from .config import EnvConfig
from .tasks.base import EXTRA, ODOM, OWN, TARGET

__all__ = ["scripted_actions", "scripted_action_array", "check_escape"]

_T0 = OWN + ODOM
_E0 = _T0 + TARGET
_N0 = _E0 + EXTRA


def check_escape(escape: Any) -> float:
    """``escape`` as a float; ValueError unless it is a number in [-pi, pi]."""
    if isinstance(escape, bool) or not isinstance(escape, (int, float)) \
            or not abs(escape) <= math.pi:
        raise ValueError(f"scripted controller escape={escape!r} must be a number in "
                         "[-pi, pi] (the escape turn in rad; 0 turns it off)")
    return float(escape)


def _repulsion(obs: np.ndarray, radius: float) -> np.ndarray:
    """(N, 2) body-frame push away from believed neighbours closer than ``radius``."""
    nb = obs[:, _N0:].reshape(obs.shape[0], -1, NEIGHBOUR_FEATURES)
    d = np.maximum(nb[..., 3], 1e-3)
    w = nb[..., 4] * np.clip((radius - d) / radius, 0.0, None) / d
    return -(nb[..., :2] * w[..., None]).sum(1)


def scripted_actions(cfg: EnvConfig, obs: dict[str, np.ndarray], gain: float = 1.0,
                     escape: float = 0.0) -> dict:
    """Normalized actions for every agent in ``obs`` (see ``swarm_v0`` action space)."""
    if not obs:
        return {}
    agents = list(obs)
    acts = scripted_action_array(cfg, np.stack([obs[a] for a in agents]), gain, escape)
    return {a: acts[i] for i, a in enumerate(agents)}


def _stuck(x: np.ndarray, heading: np.ndarray, speed: np.ndarray, max_speed: float
           ) -> np.ndarray:
    """(N,) bool: driving at the target (heading within 0.5 rad, wanted speed above a third of
    ``max_speed``) while the measured forward speed stays under a tenth of it (pushing into
    something the observation does not show)."""
    want = np.minimum(speed, max_speed)
    return (np.abs(heading) < 0.5) & (want > max_speed / 3) & (x[:, OWN] < 0.1 * want)


def scripted_action_array(cfg: EnvConfig, obs: np.ndarray, gain: float = 1.0,
                          escape: float = 0.0) -> np.ndarray:
    """(N, obs_dim) observations -> (N, action_dim) float32 actions (:func:`scripted_actions`
    on stacked rows; extra empty neighbour slots, mask 0, change nothing)."""
    x = np.asarray(obs, float)
    if x.ndim != 2:
        raise ValueError(f"scripted_action_array: obs shape {x.shape}; expected (N, obs_dim)")
    r = cfg.robot
    goal = x[:, _T0:_T0 + 2] * gain + 2.0 * _repulsion(x, 4.0 * r.radius)
    leader = x[:, _E0] > 0.5
    acts = np.zeros((len(x), 2 if r.drive == "unicycle" else 3))
    vel = 2.5 * goal
    ff = ~leader & np.any(x[:, _E0 + 1:_E0 + 3] != 0.0, 1)  # formation slot_velocity
    vel[ff] += x[ff, _E0 + 1:_E0 + 3]
    heading = np.arctan2(goal[:, 1], goal[:, 0])
    speed = 2.5 * np.hypot(goal[:, 0], goal[:, 1])
    heading[ff] = np.arctan2(vel[ff, 1], vel[ff, 0])
    speed[ff] = np.hypot(vel[ff, 0], vel[ff, 1])
    if escape and r.drive != "unicycle":
        raise ValueError(f"scripted controller escape={escape!r} needs robot.drive="
                         f"'unicycle' (it turns the heading); this env's is {r.drive!r}: "
                         "use escape=0")
    if escape:
        escape = check_escape(escape)
        heading = heading + escape * (_stuck(x, heading, speed, r.max_speed) & ~leader)
    if r.drive == "unicycle":
        acts[:, 0] = np.clip(speed * np.cos(heading) / r.max_speed, -1, 1)
        acts[:, 1] = np.clip(2.0 * heading / r.max_yaw_rate, -1, 1)
        acts[:, 0] *= np.abs(heading) < 2.0  # turn on the spot when the target is behind
    else:
        acts[:, :2] = np.clip(vel / r.max_speed, -1, 1)
        acts[:, 2] = np.clip(heading / r.max_yaw_rate, -1, 1)
    if leader.any():
        v, w = x[leader, _E0 + 1], x[leader, _E0 + 2]
        acts[leader] = 0.0
        acts[leader, 0] = v / r.max_speed
        acts[leader, -1] = w / r.max_yaw_rate
    if r.kind == "aerial":
        acts = np.concatenate([acts, np.clip(x[:, _T0 + 2:_T0 + 3] / max(r.max_vz, 1e-6),
                                             -1, 1)], 1)
    return acts.astype(np.float32)
