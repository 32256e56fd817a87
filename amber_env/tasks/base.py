"""The task interface (VMAS-style hooks) shared by all tasks.

Required hooks: :meth:`Task.reset` (draw targets for a new episode), :meth:`Task.evaluate`
(rewards, success, termination, metrics after each step) and :meth:`Task.target_features`
(the task part of each agent's observation, computed from a belief). Optional hooks:
:meth:`Task.spawn` (start poses; default random free) and :meth:`Task.render_targets`.

Observation of agent ``i`` (float32, the same layout for every task)::

    [ own (5) | odometry (4) | target (4) | extra (3) | neighbours (K x 5) ]

* own: the agent's pose in the task frame: x, y, z, cos(yaw), sin(yaw) (map frame for
  navigation, the leader's frame for formation);
* odometry: measured body-frame vx, vy, vz and yaw rate;
* target: where the agent should go, in its body frame: dx, dy, dz, distance;
* extra: three task-specific scalars (documented by each task);
* neighbours: the K nearest believed neighbours (dx, dy, dz, distance, mask) in the body frame.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from ..belief import Belief
from ..config import EnvConfig
from ..geometry import world_to_body
from ..world import World, WorldState

__all__ = ["Task", "TaskResult", "OWN", "ODOM", "TARGET", "EXTRA"]

OWN, ODOM, TARGET, EXTRA = 5, 4, 4, 3


@dataclass(frozen=True)
class TaskResult:
    """Per-step outcome: rewards (N,), success, terminated, and named metrics."""

    reward: np.ndarray
    success: bool
    terminated: bool
    metrics: dict[str, float]


class Task(ABC):
    """Base class of tasks; subclasses set ``name`` and ``metric`` and implement the hooks."""

    name: str = ""
    metric: str = ""

    def __init__(self, cfg: EnvConfig) -> None:
        self.cfg = cfg
        self.n = cfg.num_robots

    def spawn(self, rng: np.random.Generator, world: World) -> tuple[np.ndarray, np.ndarray]:
        """Optional: start positions (N, 2) and yaws (N,). Default: random free poses."""
        return world.sample_free(rng, self.n), rng.uniform(-np.pi, np.pi, self.n)

    @abstractmethod
    def reset(self, rng: np.random.Generator, world: World, state: WorldState) -> None:
        """Draw the episode's targets."""

    @abstractmethod
    def evaluate(self, state: WorldState, step: int) -> TaskResult:
        """Rewards and status after a step (``step`` counts from 1)."""

    @abstractmethod
    def target_features(self, belief: Belief, step: int) -> tuple[np.ndarray, np.ndarray,
                                                                   np.ndarray]:
        """From a belief: own (N, 5), target (N, 4), extra (N, 3)."""

    def render_targets(self, state: WorldState) -> np.ndarray | None:
        """Optional: (N, 2) world points to draw as each robot's goal or slot."""
        return None

    @staticmethod
    def target_block(goal_world: np.ndarray, own_p: np.ndarray, own_y: np.ndarray) -> np.ndarray:
        """(N, 4) body-frame offset to per-agent goals (N, 3) and its length."""
        rel = world_to_body(goal_world - own_p, own_y)
        return np.concatenate([rel, np.linalg.norm(rel, axis=1, keepdims=True)], 1)
