"""Behaviour cloning of the scripted controller: a warm start for PPO (``TrainConfig.bc_episodes``).

1. :func:`scripted_dataset` runs the observation-driven scripted controller
   (:func:`amber_env.scripted.scripted_action_array`) for ``bc_episodes`` episodes at every robot
   count of a config, in the config's own training envs (scenario, env overrides, tracker in the
   loop: it acts on the same observations the policy will), and records each agent's
   observation, padded to the policy's neighbour slots, with the scripted action.
2. :func:`clone` fits the policy's mean action to those actions (mean squared error, Adam,
   ``bc_epochs`` passes in shuffled minibatches of 1024, seeded by the config's seed).
3. :class:`GuideCallback` (``TrainConfig.guide_epochs``) keeps the scripted controller as a
   teacher while PPO runs: after every PPO update the policy's mean action takes
   ``guide_epochs`` more such passes towards the scripted actions *on the observations of the
   rollout PPO just trained on* (DAgger's relabelling: the states the policy itself visits),
   with its own Adam at ``guide_learning_rate``. PPO's gradient and the teacher's alternate.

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
from stable_baselines3.common.callbacks import BaseCallback

from amber_env.scripted import scripted_action_array

from .config import TrainConfig
from .vec_env import pad_observations

__all__ = ["scripted_dataset", "clone", "fit_mean", "GuideCallback"]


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
                agents = list(obs)
                x = np.stack([obs[a] for a in agents])
                y = scripted_action_array(swarm.cfg, x)
                xs.append(pad_observations(x, swarm.k, cfg.neighbours, cfg.covariance_features))
                ys.append(y)
                obs, *_ = env.step(dict(zip(agents, y)))
        env.close()
    return (np.concatenate(xs).astype(np.float32), np.concatenate(ys).astype(np.float32))


def fit_mean(policy: Any, opt: torch.optim.Optimizer, x: torch.Tensor, y: torch.Tensor,
             epochs: int, gen: torch.Generator, batch: int = 1024) -> list[float]:
    """``epochs`` passes of MSE between ``policy``'s mean action on ``x`` (M, obs_dim) and
    ``y`` (M, action_dim), shuffled minibatches; returns the mean loss of each pass."""
    policy.set_training_mode(True)
    losses = []
    for _ in range(epochs):
        perm, total = torch.randperm(len(x), generator=gen), 0.0
        for i in range(0, len(x), batch):
            idx = perm[i:i + batch]
            mean = policy.get_distribution(x[idx]).distribution.mean
            loss = torch.mean((mean - y[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
        losses.append(total / max(len(x), 1))
    policy.set_training_mode(False)
    return losses


def clone(model: Any, cfg: TrainConfig, make: Callable[[int], Any]) -> dict[str, Any]:
    """Fit ``model.policy``'s mean action to the scripted controller on ``make(robots)``
    envs; returns ``{"samples", "epochs", "loss" (per epoch), "wall_s"}``."""
    t0 = time.perf_counter()
    x_np, y_np = scripted_dataset(cfg, make, cfg.bc_episodes)
    opt = torch.optim.Adam(model.policy.parameters(), lr=cfg.bc_learning_rate)
    losses = fit_mean(model.policy, opt, torch.from_numpy(x_np), torch.from_numpy(y_np),
                      cfg.bc_epochs, torch.Generator().manual_seed(cfg.seed))
    return {"samples": int(len(x_np)), "epochs": cfg.bc_epochs, "loss": losses,
            "wall_s": time.perf_counter() - t0}


class GuideCallback(BaseCallback):
    """The scripted controller as PPO's teacher (module doc, step 3).

    At each rollout's end the buffer's observations (live slots only: a dead slot's row is all
    zero) are labelled with :func:`~amber_env.scripted.scripted_action_array` under the
    training env's :class:`~amber_env.config.EnvConfig`; after PPO's update on that rollout
    (at the next rollout's start, and at the end of training) the policy's mean action takes
    ``epochs`` passes towards those labels. ``history`` holds the last pass's loss of every
    guide step (also logged as ``guide/loss``).

    Args:
        epochs: passes per PPO update (>= 1).
        learning_rate: the teacher's Adam step size (its own optimizer; PPO's is untouched).
        seed: seeds the minibatch shuffling.
    """

    def __init__(self, epochs: int, learning_rate: float, seed: int = 0,
                 verbose: int = 0) -> None:
        super().__init__(verbose)
        if epochs < 1 or not learning_rate > 0:
            raise ValueError(f"GuideCallback: epochs={epochs!r} must be >= 1 and "
                             f"learning_rate={learning_rate!r} > 0")
        self.epochs, self.learning_rate = epochs, learning_rate
        self.gen = torch.Generator().manual_seed(seed)
        self.history: list[float] = []
        self._batch: tuple[torch.Tensor, torch.Tensor] | None = None
        self._opt: torch.optim.Optimizer | None = None

    def _on_training_start(self) -> None:
        self._opt = torch.optim.Adam(self.model.policy.parameters(), lr=self.learning_rate)

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        model: Any = self.model  # an OnPolicyAlgorithm: it has a rollout buffer
        obs = np.asarray(model.rollout_buffer.observations, np.float32)
        x = obs.reshape(-1, obs.shape[-1])
        x = x[np.any(x != 0.0, 1)]
        venv: Any = self.training_env.unwrapped  # a SwarmVecEnv
        labels = scripted_action_array(venv.swarm_cfg, x)
        self._batch = (torch.from_numpy(x), torch.from_numpy(labels))

    def _on_rollout_start(self) -> None:
        self._guide()

    def _on_training_end(self) -> None:
        self._guide()

    def _guide(self) -> None:
        if self._batch is None or self._opt is None or not len(self._batch[0]):
            return
        losses = fit_mean(self.model.policy, self._opt, *self._batch, self.epochs, self.gen)
        self._batch = None
        self.history.append(losses[-1])
        self.logger.record("guide/loss", losses[-1])
