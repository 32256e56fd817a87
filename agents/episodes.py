"""Evaluation episodes: one at a time (:func:`run_episode`) or several in lockstep
(:func:`run_lockstep`, the trackers of the copies batched by :func:`amber_loc.lockstep.step_many`).

Per episode: success (the task's success flag at the last step), return (mean over robots of
the summed rewards), collisions (robot-contact steps summed over robots) and localization RMSE
(m, over steps and agents of ``infos[agent]["loc_error_m"]``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from amber_env.tasks.base import ODOM, OWN
from amber_loc.lockstep import step_many
from amber_loc.wrappers import LocalizationWrapper

__all__ = ["EpisodeStats", "run_episode", "run_lockstep", "lockstep_copies", "slot_error_split"]


class EpisodeStats:
    """Running totals of one episode; :meth:`result` is :func:`run_episode`'s row."""

    def __init__(self) -> None:
        self.ret, self.coll = 0.0, 0.0
        self.sq: list[float] = []
        self.info: dict[str, Any] = {}

    def add(self, rew: dict[str, float], infos: dict[str, dict[str, Any]]) -> None:
        self.ret += float(np.mean(list(rew.values())))
        self.coll += float(sum(i.get("collisions", 0) for i in infos.values()))
        errs = [i["loc_error_m"] for i in infos.values() if np.isfinite(i["loc_error_m"])]
        if errs:
            self.sq.append(float(np.mean(np.square(errs))))
        self.info = next(iter(infos.values()), {})

    def result(self) -> dict[str, float]:
        return {"success": float(bool(self.info.get("success", False))), "return": self.ret,
                "collisions": self.coll,
                "rmse_m": float(np.sqrt(np.mean(self.sq))) if self.sq else float("nan")}


def run_episode(runner: Any, env: LocalizationWrapper, seed: int,
                on_step: Any = None) -> dict[str, float]:
    """One episode from ``reset(seed=seed)``; returns success, return, collisions and rmse_m.
    ``runner.act(obs, k)`` gives the actions; ``on_step(env, obs)`` runs after every step
    with the observations that step returned."""
    obs, _ = env.reset(seed=seed)
    k = env.unwrapped.k
    stats = EpisodeStats()
    while env.agents:
        obs, rew, _, _, infos = env.step(runner.act(obs, k))
        stats.add(rew, infos)
        if on_step is not None:
            on_step(env, obs)
    return stats.result()


def lockstep_copies(env: LocalizationWrapper, copies: int) -> list[LocalizationWrapper]:
    """``env`` and ``copies - 1`` replicas of it, each around a fresh env of the same config
    (:meth:`~amber_loc.wrappers.LocalizationWrapper.replicate`: one model, batchable)."""
    return [env] + [env.replicate() for _ in range(copies - 1)]


def run_lockstep(runner: Any, envs: list[LocalizationWrapper], seeds: list[int]
                 ) -> list[dict[str, float]]:
    """The episodes ``seeds``, ``len(envs)`` at a time in lockstep on ``envs`` (copies of one
    env: :func:`lockstep_copies`); rows in seed order, as :func:`run_episode` gives them up
    to the float rounding of the batched trackers (:mod:`amber_loc.lockstep`)."""
    rows: list[dict[str, float]] = []
    for start in range(0, len(seeds), len(envs)):
        chunk = seeds[start:start + len(envs)]
        live_envs = envs[:len(chunk)]
        obs = [w.reset(seed=s)[0] for w, s in zip(live_envs, chunk)]
        stats = [EpisodeStats() for _ in chunk]
        k = live_envs[0].unwrapped.k
        live = [j for j, w in enumerate(live_envs) if w.agents]
        while live:
            out = step_many([live_envs[j] for j in live], [runner.act(obs[j], k) for j in live])
            for j, (o, rew, _, _, infos) in zip(live, out):
                obs[j] = o
                stats[j].add(rew, infos)
            live = [j for j in live if live_envs[j].agents]
        rows += [s.result() for s in stats]
    return rows


def slot_error_split(obs: dict[str, np.ndarray], truth: dict[str, np.ndarray]
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Per follower (every agent but the first, the leader), from its observation ``obs`` and
    the one ground truth gives (``truth``, the wrapper's ``truth_observations``): the belief
    error, the distance between the slot offsets (x-y of the ``target`` block) of the two,
    and the believed offset, the length of the observed one (m each; (N-1,) each)."""
    agents = list(obs)[1:]
    seen = np.array([obs[a][OWN + ODOM:OWN + ODOM + 2] for a in agents], float).reshape(-1, 2)
    true = np.array([truth[a][OWN + ODOM:OWN + ODOM + 2] for a in agents],
                    float).reshape(-1, 2)
    return np.linalg.norm(seen - true, axis=1), np.linalg.norm(seen, axis=1)
