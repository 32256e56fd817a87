"""Imitation on the policy's own states, the tracker in the loop (``TrainConfig.dagger_rounds``).

The student (the policy being trained) acts on its own tracker estimates and a teacher labels
every state the student visits: DAgger (Ross, Gordon and Bagnell, AISTATS 2011). The teacher
(``dagger_teacher``: an SB3 checkpoint, its deterministic action, or ``"scripted"`` /
``"scripted:escape=RAD"``, :mod:`amber_env.scripted`) answers either the same estimate observation
(``dagger_teacher_view: estimate``) or, as a privileged expert ("Learning by Cheating", Chen et
al., CoRL 2019), the simulator's truth observation (``truth``,
:attr:`amber_loc.wrappers.LocalizationWrapper.truth_observations`).

1. Round ``r`` (0 .. ``dagger_rounds - 1``) runs ``dagger_episodes`` episodes at every robot
   count of the config, in its training envs (tracker in the loop). At each step the swarm
   executes the teacher's actions with probability ``dagger_beta ** r`` (one coin per step;
   round 0 is the teacher's), else the student's deterministic actions on its estimates.
   Every live agent's estimate observation is recorded, padded to the policy's neighbour
   slots, with the teacher's action on its ``dagger_teacher_view`` observation.
2. After each round the student's mean action is fitted to the data of all rounds so far
   (``dagger_epochs`` passes of mean squared error, Adam at ``dagger_learning_rate``, one
   optimizer for the whole run; :func:`agents.bc.fit_mean`).

Episode seeds ``200000 + 10000 * seed + 100 * round + e``: disjoint from ``amber evaluate``'s
(1000 ..), the validation's (5000 ..) and behaviour cloning's (100000 .. 199999).

Shapes: observations (M, obs_dim(neighbours)), actions (M, action_dim), M = samples.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from .bc import fit_mean
from .config import TrainConfig
from .evaluate import PolicyRunner, ScriptedRunner, load_policy
from .vec_env import pad_observations

__all__ = ["dagger", "collect_round", "SEED_BASE"]

SEED_BASE = 200_000


def _episode(student: PolicyRunner, teacher: PolicyRunner | ScriptedRunner, env: Any,
             seed: int, beta: float, coins: np.random.Generator, k_max: int,
             truth: bool) -> tuple[list[np.ndarray], list[np.ndarray], dict[str, float]]:
    """One episode of round data: (estimate observations, teacher actions, episode stats)."""
    obs, _ = env.reset(seed=seed)
    teacher.prepare(env)
    k = env.unwrapped.k
    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    steps, taught = 0, 0
    info: dict[str, Any] = {}
    while env.agents:
        label = teacher.act(env.truth_observations if truth else obs, k)
        agents = list(obs)
        xs.append(pad_observations(np.stack([obs[a] for a in agents]), k, k_max, student.cov))
        ys.append(np.stack([np.asarray(label[a], np.float32) for a in agents]))
        use_teacher = bool(coins.random() < beta)
        taught += use_teacher
        obs, _, _, _, infos = env.step(label if use_teacher else student.act(obs, k))
        steps += 1
        info = next(iter(infos.values()), {})
    return xs, ys, {"steps": float(steps), "teacher_steps": float(taught),
                    "success": float(bool(info.get("success", False)))}


def _check_teacher(teacher: PolicyRunner | ScriptedRunner, cfg: TrainConfig) -> None:
    """A teacher policy must read the observations it is given: truth observations carry no
    covariance features, estimate observations carry the config's."""
    wants = cfg.covariance_features and cfg.dagger_teacher_view == "estimate"
    if teacher.cov != wants:
        raise ValueError(f"dagger_teacher={cfg.dagger_teacher!r} reads covariance features "
                         f"({teacher.cov}) but its {cfg.dagger_teacher_view} observations "
                         f"{'carry' if wants else 'carry no'} covariance features "
                         f"(covariance_features={cfg.covariance_features}); use a teacher "
                         "trained with the same observation layout")


def collect_round(student: PolicyRunner, teacher: PolicyRunner | ScriptedRunner,
                  cfg: TrainConfig, make: Callable[[int], Any], rnd: int
                  ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Round ``rnd``'s (observations, teacher actions, stats); see the module doc, step 1."""
    beta = cfg.dagger_beta ** rnd
    coins = np.random.default_rng([cfg.seed, rnd])
    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    episodes: list[dict[str, float]] = []
    for n in sorted(set(cfg.robots)):
        env = make(n)
        for e in range(cfg.dagger_episodes):
            seed = SEED_BASE + 10_000 * cfg.seed + 100 * rnd + e
            x, y, stats = _episode(student, teacher, env, seed, beta, coins, cfg.neighbours,
                                   cfg.dagger_teacher_view == "truth")
            xs += x
            ys += y
            episodes.append(stats)
        env.close()
    steps = sum(s["steps"] for s in episodes)
    alone = [s["success"] for s in episodes if s["teacher_steps"] == 0]
    return (np.concatenate(xs).astype(np.float32), np.concatenate(ys).astype(np.float32),
            {"round": float(rnd), "beta": beta, "episodes": float(len(episodes)),
             "teacher_share": sum(s["teacher_steps"] for s in episodes) / max(steps, 1.0),
             "success": float(np.mean([s["success"] for s in episodes])),
             "student_alone_success": float(np.mean(alone)) if alone else None})


def dagger(model: Any, cfg: TrainConfig, make: Callable[[int], Any],
           verbose: int = 0) -> dict[str, Any]:
    """Train ``model.policy`` by DAgger (module doc); returns ``{"teacher",
    "rounds": [per-round stats with "samples" and "loss"], "wall_s"}``; ``verbose`` prints
    a line per round."""
    if not cfg.dagger_teacher:
        raise ValueError("TrainConfig.dagger_rounds > 0 needs dagger_teacher (an SB3 zip, "
                         "'scripted' or 'scripted:escape=RAD')")
    t0 = time.perf_counter()
    teacher = load_policy(cfg.dagger_teacher)
    _check_teacher(teacher, cfg)
    student = PolicyRunner.from_model(model, {"config": cfg.to_dict()}, name="student")
    opt = torch.optim.Adam(model.policy.parameters(), lr=cfg.dagger_learning_rate)
    gen = torch.Generator().manual_seed(cfg.seed)
    data_x: list[np.ndarray] = []
    data_y: list[np.ndarray] = []
    rounds = []
    for rnd in range(cfg.dagger_rounds):
        x, y, stats = collect_round(student, teacher, cfg, make, rnd)
        data_x.append(x)
        data_y.append(y)
        losses = fit_mean(model.policy, opt, torch.from_numpy(np.concatenate(data_x)),
                          torch.from_numpy(np.concatenate(data_y)), cfg.dagger_epochs, gen)
        rounds.append({**stats, "samples": float(sum(len(a) for a in data_x)),
                       "loss": losses[-1], "wall_s": time.perf_counter() - t0})
        if verbose:
            r = rounds[-1]
            print(f"dagger round {rnd}: beta={r['beta']:.3f} success={r['success']:.2f} "
                  f"samples={r['samples']:.0f} loss={r['loss']:.4f} ({r['wall_s']:.0f} s)",
                  flush=True)
    return {"teacher": str(cfg.dagger_teacher), "rounds": rounds,
            "wall_s": time.perf_counter() - t0}
