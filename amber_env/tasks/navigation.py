"""``navigation``: every robot reaches its own goal in the map frame (needs anchors).

Goals are drawn in free space at reset, at least ``goal_margin`` from the start (aerial robots
get a goal altitude too). Reward per step: progress towards the goal (m), minus 0.01, minus
``collision_penalty`` per contact, plus ``success_bonus`` once on first arrival within
``tolerance``. Arrival is sticky. Success and termination: every robot has arrived. Metric
``goal_distance`` (mean distance to goal, m).

Observation extras: (arrived, fraction of the episode elapsed, 0). The ``own`` block is the
pose in the map frame.
"""

from __future__ import annotations

import numpy as np

from ..belief import Belief
from ..world import World, WorldState
from .base import Task, TaskResult

__all__ = ["NavigationTask"]


class NavigationTask(Task):
    name = "navigation"
    metric = "goal_distance"

    def __init__(self, cfg) -> None:
        super().__init__(cfg)
        self.goals = np.zeros((self.n, 3))
        self.prev = np.zeros(self.n)
        self.arrived = np.zeros(self.n, bool)

    def reset(self, rng: np.random.Generator, world: World, state: WorldState) -> None:
        margin = self.cfg.task.goal_margin
        goals = world.sample_free(rng, self.n, clearance=0.1)
        for _ in range(50):  # re-draw goals too close to their robot
            close = np.linalg.norm(goals - state.position[:, :2], axis=1) < margin
            if not close.any():
                break
            goals[close] = world.sample_free(rng, int(close.sum()), clearance=0.1)
        r = self.cfg.robot
        z = rng.uniform(r.z_min, r.z_max, self.n) if r.kind == "aerial" else state.position[:, 2]
        self.goals = np.column_stack([goals, z])
        self.prev = self._dist(state)
        self.arrived = self.prev < self.cfg.task.tolerance

    def _dist(self, state: WorldState) -> np.ndarray:
        return np.linalg.norm(state.position - self.goals, axis=1)

    def evaluate(self, state: WorldState, step: int) -> TaskResult:
        t = self.cfg.task
        d = self._dist(state)
        new = (d < t.tolerance) & ~self.arrived
        self.arrived |= new
        reward = (self.prev - d) - 0.01 - t.collision_penalty * state.collisions \
            + t.success_bonus * new
        self.prev = d
        done = bool(self.arrived.all())
        return TaskResult(reward, done, done, {self.metric: float(d.mean())})

    def target_features(self, belief: Belief, step: int):
        w = self.cfg.world
        own_p, own_y = belief.own()
        scale = np.array([w.width / 2, w.depth / 2, w.ceiling])
        own = np.concatenate([own_p / scale, np.cos(own_y)[:, None], np.sin(own_y)[:, None]], 1)
        target = self.target_block(self.goals, own_p, own_y)
        extra = np.zeros((self.n, 3))
        extra[:, 0] = self.arrived
        extra[:, 1] = step / self.cfg.max_steps
        return own, target, extra

    def render_targets(self, state: WorldState) -> np.ndarray:
        return self.goals[:, :2]
