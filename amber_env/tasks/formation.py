"""``formation``: hold a shape relative to a leader (relative localization only).

Robot 0 is the leader. It gets a body-frame velocity command (an operator's joystick: forward
speed ``leader_speed`` and a slowly varying turn rate of amplitude ``leader_turn``, steered back
towards the arena centre near the walls, turning at most max(2 leader_turn, 0.3) rad/s; with
``feasible_turns`` at most as fast as lets the farthest slot move within ``robot.max_speed``,
:meth:`FormationTask.feasible_turn_rate`) and is rewarded for tracking it. Followers 1..N-1
start near and own slots in the leader's frame (``shape``: wedge, line, circle or grid,
``spacing`` apart) and are rewarded ``-min(error, 2 * spacing) / spacing`` with error =
distance to their slot. Every robot pays ``collision_penalty`` per contact. Success: mean slot
error below ``tolerance``. The episode never terminates early (it truncates at ``max_steps``).
Metric ``formation_error`` (m).

Observation extras: (is_leader, commanded forward speed, commanded turn rate) for the leader,
(0, 0, 0) for followers; with ``slot_velocity`` a follower's is (0, vx, vy), its slot's
velocity in its own body frame (m/s), from the leader's broadcast command (v, w) and the
observer's belief of the leader's yaw and its own: ``R(yaw_L) [v, 0] + w R(yaw_L) perp(s_i)``
(the feed-forward a follower of a turning formation needs; a real leader radios its command).
The ``own`` block is the agent's pose in the leader's frame.
"""

from __future__ import annotations

import math

import numpy as np

from ..belief import Belief
from ..geometry import rot2, world_to_body, wrap_angle
from ..world import World, WorldState
from .base import Task, TaskResult

__all__ = ["FormationTask", "formation_slots"]


def formation_slots(shape: str, n: int, spacing: float) -> np.ndarray:
    """(n, 2) slots in the leader frame; slot 0 is the leader at the origin."""
    k = np.arange(1, n)
    if shape == "line":
        f = np.stack([-spacing * k, np.zeros_like(k, float)], 1)
    elif shape == "wedge":
        rank = (k + 1) // 2
        side = np.where(k % 2 == 1, 1.0, -1.0)
        f = np.stack([-spacing * rank, side * spacing * rank], 1)
    elif shape == "circle":
        m = max(n - 1, 1)  # followers on a circle around the leader, chords >= spacing
        radius = max(spacing, spacing / (2 * math.sin(math.pi / m)) if m > 1 else spacing)
        a = 2 * math.pi * (k - 1) / max(n - 1, 1)
        f = radius * np.stack([np.cos(a), np.sin(a)], 1)
    else:  # grid behind the leader
        cols = max(1, math.ceil(math.sqrt(n - 1)))
        row, col = (k - 1) // cols, (k - 1) % cols
        f = np.stack([-spacing * (row + 1), spacing * (col - (cols - 1) / 2)], 1)
    return np.concatenate([np.zeros((1, 2)), f.astype(float)], 0)


class FormationTask(Task):
    name = "formation"
    metric = "formation_error"

    def __init__(self, cfg) -> None:
        super().__init__(cfg)
        t = cfg.task
        self.slots = formation_slots(t.shape, self.n, t.spacing)
        self.slot_radius = float(np.linalg.norm(self.slots, axis=1).max())  # farthest slot
        self.phase = 0.0
        self.cmd = np.zeros(2)

    def spawn(self, rng: np.random.Generator, world: World) -> tuple[np.ndarray, np.ndarray]:
        """Leader near the arena centre; followers within half a spacing of their slots."""
        yaw = float(rng.uniform(-np.pi, np.pi))
        lead = rng.uniform(-1, 1, 2) * 0.1 * np.array([self.cfg.world.width,
                                                       self.cfg.world.depth])
        slots = lead + self.slots @ rot2(np.asarray(yaw)).T
        xy = world.sample_free(rng, self.n, center=slots, radius=0.5 * self.cfg.task.spacing)
        return xy, np.full(self.n, yaw) + rng.normal(0.0, 0.3, self.n)

    def reset(self, rng: np.random.Generator, world: World, state: WorldState) -> None:
        self.phase = float(rng.uniform(0, 2 * math.pi))
        self.bounds = world.bounds
        self.cmd = self._command(state, 0)

    def _command(self, state: WorldState, step: int) -> np.ndarray:
        t = self.cfg.task
        w = t.leader_turn * math.sin(2 * math.pi * step * self.cfg.world.dt / 40.0 + self.phase)
        p, yaw = state.position[0, :2], float(state.yaw[0])
        xmin, ymin, xmax, ymax = self.bounds
        margin = min(xmax - p[0], p[0] - xmin, ymax - p[1], p[1] - ymin)
        if margin < min(3.0 * t.spacing + 1.0, 0.25 * min(xmax - xmin, ymax - ymin)):
            home = math.atan2(-p[1], -p[0])
            cap = max(2.0 * t.leader_turn, 0.3)  # gentle: slots far behind swing with the turn
            w = float(np.clip(1.5 * wrap_angle(home - yaw), -cap, cap))
        w = float(np.clip(w, -self.cfg.robot.max_yaw_rate, self.cfg.robot.max_yaw_rate))
        v = min(t.leader_speed, self.cfg.robot.max_speed)
        if t.feasible_turns:
            cap = self.feasible_turn_rate(v)
            w = float(np.clip(w, -cap, cap))
        return np.array([v, w])

    def feasible_turn_rate(self, speed: float) -> float:
        """The largest leader turn rate (rad/s) at forward ``speed`` at which the farthest
        slot, ``r = slot_radius`` from the leader, moves no faster than ``robot.max_speed``:
        ``(max_speed - speed) / r`` (a slot's speed is at most ``speed + r |w|``)."""
        r = self.slot_radius
        return (self.cfg.robot.max_speed - speed) / r if r > 0 else float("inf")

    def slot_world(self, position: np.ndarray, yaw: np.ndarray) -> np.ndarray:
        """(N, 2) world positions of the slots for a leader at position[0], yaw[0]."""
        return position[0, :2] + self.slots @ rot2(np.asarray(yaw[0])).T

    def evaluate(self, state: WorldState, step: int) -> TaskResult:
        t = self.cfg.task
        err = np.linalg.norm(state.position[:, :2] - self.slot_world(state.position, state.yaw),
                             axis=1)
        reward = -np.minimum(err, 2 * t.spacing) / t.spacing
        v_body = world_to_body(state.velocity[:1], state.yaw[:1])[0]
        r = self.cfg.robot
        reward[0] = -(abs(v_body[0] - self.cmd[0]) + abs(v_body[1])) / r.max_speed \
            - abs(state.yaw_rate[0] - self.cmd[1]) / r.max_yaw_rate
        reward = reward - t.collision_penalty * state.collisions
        mean_err = float(err[1:].mean())
        self.cmd = self._command(state, step)
        return TaskResult(reward, mean_err < t.tolerance, False, {self.metric: mean_err})

    def target_features(self, belief: Belief, step: int):
        n = self.n
        own_p, own_y = belief.own()
        lead_p, lead_y = belief.position[:, 0], belief.yaw[:, 0]  # each observer's leader belief
        rel = world_to_body((own_p - lead_p)[:, None], lead_y)[:, 0]
        d_yaw = own_y - lead_y
        own = np.concatenate([rel, np.cos(d_yaw)[:, None], np.sin(d_yaw)[:, None]], 1)
        slot = lead_p[:, :2] + np.einsum("nij,nj->ni", rot2(lead_y), self.slots)
        goal = np.concatenate([slot, own_p[:, 2:]], 1)
        target = self.target_block(goal, own_p, own_y)
        extra = np.zeros((n, 3))
        if self.cfg.task.slot_velocity:
            extra[:, 1:] = self.slot_velocity(lead_y, own_y)
        extra[0] = (1.0, self.cmd[0], self.cmd[1])
        return own, target, extra

    def slot_velocity(self, lead_yaw: np.ndarray, own_yaw: np.ndarray) -> np.ndarray:
        """(N, 2) velocity of robot i's slot in its body frame under the current command,
        with the leader's yaw ``lead_yaw[i]`` and its own ``own_yaw[i]`` as robot i believes."""
        v, w = self.cmd
        arm = np.einsum("nij,nj->ni", rot2(lead_yaw), self.slots)  # leader -> slot, world
        fwd = np.stack([np.cos(lead_yaw), np.sin(lead_yaw)], 1)
        vel = v * fwd + w * np.stack([-arm[:, 1], arm[:, 0]], 1)
        vel3 = np.concatenate([vel, np.zeros((len(vel), 1))], 1)
        return world_to_body(vel3, own_yaw)[:, :2]

    def render_targets(self, state: WorldState) -> np.ndarray:
        return self.slot_world(state.position, state.yaw)
