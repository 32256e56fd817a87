"""A small SB3 ``VecEnv`` over PettingZoo parallel swarms: one vec slot per robot.

``SwarmVecEnv(make_env, slots, robots)`` runs ``slots // robots`` copies of a swarm env side by
side; slot ``c * robots + i`` is robot ``i`` of copy ``c`` and the remaining
``slots % robots`` slots are *dead* (zero observation, zero reward, never done). The slot count,
and so what SB3 sees, stays constant when :meth:`SwarmVecEnv.set_robots` changes the robot
count (curriculum). Observations are padded to ``k_max`` neighbour slots (empty slots are zero
with mask 0, exactly what the env writes for absent neighbours), so the observation space does
not depend on the robot count either.

Episodes end for a copy when its env has no agents left; the copy is reset at once and the
finished slots get ``terminal_observation``, ``episode`` (``r``: the robot's return, ``l``:
length) and ``is_success`` infos (SB3 logs ``rollout/success_rate`` from them).

``lockstep=True`` builds the copies of a :class:`~amber_loc.wrappers.LocalizationWrapper` env
as replicas of the first (one tracker model) and steps them with their trackers in one batch
(:func:`amber_loc.lockstep.step_many`): the same transitions up to the float rounding of the
batched trackers, which can part an episode from the unbatched one (``TrainConfig.lockstep``;
off by default, so the shipped trainings repeat).

Seeding: :meth:`seed` (called by ``PPO(seed=...)``) fixes the seed of the next :meth:`reset`;
copy ``c`` is reset with ``seed + c`` and later episodes follow each env's own generator. The
fresh copies of a curriculum stage (:meth:`set_robots`) are reset with
``seed + STAGE_SEED_STRIDE * robots + c`` (without this they drew OS entropy and every
curriculum run after its first stage change was unrepeatable).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from amber_env.belief import NEIGHBOUR_FEATURES
from amber_env.checked import check_flag
from amber_env.swarm import SwarmEnv
from amber_env.tasks.base import EXTRA, ODOM, OWN, TARGET
from amber_loc.lockstep import step_many
from amber_loc.wrappers import LocalizationWrapper

from .episodes import lockstep_copies

__all__ = ["SwarmVecEnv", "pad_observations", "BASE_DIM", "obs_dim"]

BASE_DIM = OWN + ODOM + TARGET + EXTRA
STAGE_SEED_STRIDE = 1_000_000  # a stage's seeds, disjoint from evaluation's and cloning's


def obs_dim(k: int, cov: bool) -> int:
    """Observation length for ``k`` neighbour slots, with or without covariance features."""
    return BASE_DIM + k * NEIGHBOUR_FEATURES + ((2 + k) if cov else 0)


def pad_observations(x: np.ndarray, k: int, k_max: int, cov: bool) -> np.ndarray:
    """(M, obs_dim(k)) -> (M, obs_dim(k_max)) with empty neighbour slots appended."""
    if k == k_max:
        return x
    if k > k_max:
        raise ValueError(f"env has {k} neighbour slots; the policy takes at most {k_max}")
    m = x.shape[0]
    nb_end = BASE_DIM + k * NEIGHBOUR_FEATURES
    parts = [x[:, :nb_end], np.zeros((m, (k_max - k) * NEIGHBOUR_FEATURES), x.dtype)]
    if cov:
        parts += [x[:, nb_end:], np.zeros((m, k_max - k), x.dtype)]
    return np.concatenate(parts, 1)


class SwarmVecEnv(VecEnv):
    """See the module docstring. ``make_env(robots)`` returns a PettingZoo parallel env whose
    ``unwrapped`` is a ``SwarmEnv`` (optionally wrapped, e.g. by ``LocalizationWrapper``)."""

    def __init__(self, make_env: Callable[[int], Any], slots: int, robots: int, k_max: int,
                 cov: bool = False, lockstep: bool = False) -> None:
        check_flag("lockstep", lockstep, error=TypeError)
        self.make_env, self.k_max, self.cov, self.lockstep = make_env, k_max, cov, lockstep
        probe = make_env(robots)
        a0 = probe.possible_agents[0]
        high = float(probe.unwrapped.obs_bound)
        space = gymnasium.spaces.Box(-high, high, (obs_dim(k_max, cov),), np.float32)
        self.render_mode = None
        self.envs, self.robots = [probe], robots  # for VecEnv.__init__'s get_attr
        super().__init__(slots, space, probe.action_space(a0))
        self._probe = probe
        self._base_seed: int | None = None
        self._root_seed: int | None = None
        self.obs_len = obs_dim(k_max, cov)
        act_shape: tuple[int, ...] = tuple(probe.action_space(a0).shape)
        self._actions = np.zeros((slots, *act_shape), np.float32)
        self.set_robots(robots)

    # ---- curriculum -----------------------------------------------------------------------
    def set_robots(self, robots: int) -> None:
        """Rebuild the copies for ``robots`` robots each (slot count unchanged); call
        :meth:`reset` afterwards."""
        if not 1 <= robots <= self.num_envs:
            raise ValueError(f"robots={robots!r} must lie in [1, slots={self.num_envs}]")
        self.robots = robots
        copies = self.num_envs // robots
        first = self._probe if self._probe is not None and \
            self._probe.unwrapped.cfg.num_robots == robots else None
        self._probe = None
        self.envs = self._copies(first if first is not None else self.make_env(robots), copies)
        self.live_slots = copies * robots
        self._returns = np.zeros(self.num_envs)
        self._lengths = np.zeros(copies, int)
        self._obs = np.zeros((self.num_envs, self.obs_len), np.float32)
        if self._root_seed is not None:
            self._base_seed = self._root_seed + STAGE_SEED_STRIDE * robots

    def _copies(self, first: Any, copies: int) -> list[Any]:
        """``first`` and ``copies - 1`` more: from ``make_env``, or with ``lockstep``, where
        ``first`` is a LocalizationWrapper right around a SwarmEnv, its replicas (one tracker
        model: their trackers step in one batch, :func:`amber_loc.lockstep.step_many`)."""
        if self.lockstep and isinstance(first, LocalizationWrapper) \
                and isinstance(first.env, SwarmEnv):
            return lockstep_copies(first, copies)
        return [first] + [self.make_env(self.robots) for _ in range(copies - 1)]

    @property
    def swarm_cfg(self) -> Any:
        """The current stage's ``SwarmConfig`` (every copy shares it)."""
        return self.envs[0].unwrapped.cfg

    # ---- VecEnv API -----------------------------------------------------------------------
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        self._base_seed = self._root_seed = seed
        return [None if seed is None else seed + c for c in range(len(self.envs))]

    def reset(self) -> np.ndarray:
        self._obs[:] = 0.0
        for c, env in enumerate(self.envs):
            s = None if self._base_seed is None else self._base_seed + c
            obs, _ = env.reset(seed=s)
            self._write(c, env, obs)
        self._base_seed = None
        self._returns[:] = 0.0
        self._lengths[:] = 0
        return self._obs.copy()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, np.float32).reshape(self._actions.shape)

    def step_wait(self):
        n = self.robots
        rewards = np.zeros(self.num_envs, np.float32)
        dones = np.zeros(self.num_envs, bool)
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        acts = [{a: self._actions[c * n + self._index(env, a)] for a in env.agents}
                for c, env in enumerate(self.envs)]
        batched = self.lockstep and all(isinstance(e, LocalizationWrapper) for e in self.envs)
        stepped = step_many(self.envs, acts) if batched else [env.step(a) for env, a
                                                              in zip(self.envs, acts)]
        for c, (env, (obs, rew, term, _, info)) in enumerate(zip(self.envs, stepped)):
            base = c * n
            self._lengths[c] += 1
            for a, r in rew.items():
                rewards[base + self._index(env, a)] = r
                infos[base + self._index(env, a)] = info.get(a, {})
            self._returns[base:base + n] += rewards[base:base + n]
            if env.agents:
                self._write(c, env, obs)
                continue
            self._finish(c, env, obs, info, term, dones, infos)
        return self._obs.copy(), rewards, dones, infos

    def _finish(self, c: int, env: Any, obs: dict, info: dict, term: dict, dones: np.ndarray,
                infos: list[dict[str, Any]]) -> None:
        """Mark copy ``c``'s slots done, attach episode infos, reset the copy."""
        n, base = self.robots, c * self.robots
        self._write(c, env, obs)
        first: dict[str, Any] = next(iter(info.values()), {})
        success = bool(first.get("success", False))
        for a, i in ((a, self._index(env, a)) for a in env.possible_agents):
            s = base + i
            dones[s] = True
            infos[s] = {**info.get(a, {}), "terminal_observation": self._obs[s].copy(),
                        "TimeLimit.truncated": not term.get(a, False),
                        "episode": {"r": float(self._returns[s]), "l": int(self._lengths[c])},
                        "is_success": success}
        self._returns[base:base + n] = 0.0
        self._lengths[c] = 0
        obs, _ = env.reset()
        self._write(c, env, obs)

    @staticmethod
    def _index(env: Any, agent: str) -> int:
        return env.possible_agents.index(agent)

    def _write(self, c: int, env: Any, obs: dict[str, np.ndarray]) -> None:
        n, base = self.robots, c * self.robots
        block = np.zeros((n, self.obs_len), np.float32)
        if obs:
            rows = [self._index(env, a) for a in obs]
            x = np.stack(list(obs.values())).astype(np.float32)
            block[rows] = pad_observations(x, env.unwrapped.k, self.k_max, self.cov)
        self._obs[base:base + n] = block

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self._env_of(i), attr_name) for i in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        for i in self._get_indices(indices):
            setattr(self._env_of(i), attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None,
                   **method_kwargs) -> list[Any]:
        return [getattr(self._env_of(i), method_name)(*method_args, **method_kwargs)
                for i in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def _env_of(self, slot: int) -> Any:
        return self.envs[min(slot // self.robots, len(self.envs) - 1)]
