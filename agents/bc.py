"""Behaviour cloning of the scripted controller: a warm start for PPO (``TrainConfig.bc_episodes``).

1. :func:`scripted_dataset` runs the observation-driven scripted controller
   (:func:`amber_env.scripted.scripted_actions`) for ``bc_episodes`` episodes at every robot
   count of a config, in the config's own training envs (scenario, env overrides, tracker in the
   loop: it acts on the same observations the policy will), and records each agent's
   observation, padded to the policy's neighbour slots, with the scripted action.
2. :func:`clone` fits the policy's mean action to those actions (mean squared error, Adam,
   ``bc_epochs`` passes in shuffled minibatches of 1024, seeded by the config's seed).

Episode seeds ``100000 + 1000 * seed + 100 * robots + e``: disjoint from ``amber evaluate``'s
(1000 ..) and the validation's (``validate_seed``, 5000 ..).

Shapes: observations (M, obs_dim(neighbours)), actions (M, action_dim), M = samples.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from amber_env.scripted import scripted_actions

from .config import TrainConfig
from .vec_env import pad_observations

__all__ = ["scripted_dataset", "clone"]


def scripted_dataset(cfg: TrainConfig, make: Callable[[int], Any],
                     episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """(observations, actions) of the scripted controller on ``make(robots)`` envs (the
    config's :func:`~agents.train.make_env_fn`); see the module doc."""
    xs: list[np.ndarray] = []
    ys: list[np.ndarray] = []
    for n in sorted(set(cfg.robots)):
        env = make(n)
        for e in range(episodes):
            obs, _ = env.reset(seed=100_000 + 1000 * cfg.seed + 100 * n + e)
            swarm = env.unwrapped
            while env.agents:
                act = scripted_actions(swarm.cfg, obs)
                agents = list(obs)
                xs.append(pad_observations(np.stack([obs[a] for a in agents]), swarm.k,
                                           cfg.neighbours, cfg.covariance_features))
                ys.append(np.stack([act[a] for a in agents]))
                obs, *_ = env.step(act)
        env.close()
    return (np.concatenate(xs).astype(np.float32), np.concatenate(ys).astype(np.float32))


def clone(model: Any, cfg: TrainConfig, make: Callable[[int], Any]) -> dict[str, Any]:
    """Fit ``model.policy``'s mean action to the scripted controller on ``make(robots)``
    envs; returns ``{"samples", "epochs", "loss" (per epoch), "wall_s"}``."""
    t0 = time.perf_counter()
    x_np, y_np = scripted_dataset(cfg, make, cfg.bc_episodes)
    x, y = torch.from_numpy(x_np), torch.from_numpy(y_np)
    policy = model.policy
    policy.set_training_mode(True)
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.bc_learning_rate)
    gen = torch.Generator().manual_seed(cfg.seed)
    losses = []
    for _ in range(cfg.bc_epochs):
        perm, total = torch.randperm(len(x), generator=gen), 0.0
        for i in range(0, len(x), 1024):
            idx = perm[i:i + 1024]
            mean = policy.get_distribution(x[idx]).distribution.mean
            loss = torch.mean((mean - y[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        losses.append(total / len(x))
    policy.set_training_mode(False)
    return {"samples": int(len(x)), "epochs": cfg.bc_epochs, "loss": losses,
            "wall_s": time.perf_counter() - t0}
