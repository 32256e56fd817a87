"""``amber train --config configs/train/<name>.yaml``: PPO with one policy for every robot.

The policy is SB3 ``PPO("MlpPolicy")`` with :class:`~agents.policy.NeighbourSetExtractor`
(permutation invariant over neighbour slots) on a :class:`~agents.vec_env.SwarmVecEnv` whose
envs carry the configured tracker in the loop (:class:`amber_loc.wrappers.LocalizationWrapper`).
Seeding goes through ``PPO(seed=...)``, which seeds torch and calls ``SwarmVecEnv.seed``. Logs
go to ``<out_dir>/<name>/`` (TensorBoard when installed, CSV always, plus ``curve.csv``); the
final model is saved atomically to ``save_path`` (default ``<out_dir>/<name>/final.zip``) with a
``.json`` sidecar (config, wall time, last curve row). With ``validate_every`` the model at
``save_path`` is the run's best by validation (the sidecar lists every validation) and the
last one is saved beside it as ``<stem>_last.zip``; :class:`TrainResult` ``model`` is the last.
With ``bc_episodes`` the policy first clones the scripted controller (:mod:`agents.bc`; the
sidecar's ``bc`` entry has its samples and per-epoch loss); with ``guide_epochs`` it stays the
teacher during PPO (:class:`~agents.bc.GuideCallback`; the sidecar's ``guide_loss``). With
``dagger_rounds`` the policy is then trained by privileged imitation in the loop
(:mod:`agents.dagger`; the sidecar's ``dagger`` entry has every round's samples, loss and
success) before PPO's ``total_timesteps`` (0: imitation alone).
"""

from __future__ import annotations

import importlib.util
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import CallbackList
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import VecNormalize

from amber_env import swarm_v0
from amber_env.atomic import atomic_write_text
from amber_loc.wrappers import LocalizationWrapper

from .bc import GuideCallback, clone
from .callbacks import (
    CriticWarmupCallback,
    CurriculumCallback,
    ProgressCallback,
    ValidationCallback,
    atomic_save,
)
from .config import TrainConfig
from .dagger import dagger
from .evaluate import PolicyRunner, validate
from .policy import NeighbourSetExtractor
from .vec_env import SwarmVecEnv

__all__ = ["train", "make_env_fn", "make_vec_env", "make_model", "TrainResult"]


@dataclass(frozen=True)
class TrainResult:
    model: Any
    path: Path
    wall_s: float
    curve: list[dict[str, float]]
    stages: list[dict[str, float]]


def make_env_fn(cfg: TrainConfig, tracker: str | None = None, **env_overrides: Any):
    """``robots -> LocalizationWrapper(swarm env)`` for a config (tracker overridable)."""
    name = tracker or cfg.tracker
    kwargs = cfg.tracker_kwargs if tracker in (None, cfg.tracker) else {}

    def make(robots: int) -> LocalizationWrapper:
        env = swarm_v0.parallel_env(cfg.scenario, **{**cfg.env_kwargs(robots), **env_overrides})
        return LocalizationWrapper(env, name, covariance_features=cfg.covariance_features,
                                   seed=cfg.seed, **kwargs)
    return make


def make_vec_env(cfg: TrainConfig) -> SwarmVecEnv | VecNormalize:
    """The slot vec env of a config; rewards scaled by SB3's ``VecNormalize`` (running
    return std, observations untouched, so the saved policy needs no statistics)."""
    venv = SwarmVecEnv(make_env_fn(cfg), cfg.slots, cfg.robots[0], cfg.neighbours,
                       cfg.covariance_features, lockstep=cfg.lockstep)
    if cfg.normalize_reward:
        return VecNormalize(venv, norm_obs=False, norm_reward=True, gamma=cfg.gamma)
    return venv


def make_model(cfg: TrainConfig, venv: SwarmVecEnv | VecNormalize) -> PPO:
    """The PPO model of a config on ``venv`` (seeded through ``PPO(seed=...)``)."""
    policy_kwargs = {"features_extractor_class": NeighbourSetExtractor,
                     "features_extractor_kwargs": {"cov": cfg.covariance_features,
                                                   "mode": cfg.extractor, "hidden": cfg.hidden,
                                                   "features_dim": cfg.features_dim},
                     "net_arch": {"pi": [cfg.hidden], "vf": [cfg.hidden]},
                     "log_std_init": cfg.log_std_init}
    return PPO("MlpPolicy", venv, learning_rate=cfg.learning_rate, n_steps=cfg.n_steps,
               batch_size=cfg.batch_size, n_epochs=cfg.n_epochs, gamma=cfg.gamma,
               gae_lambda=cfg.gae_lambda, ent_coef=cfg.ent_coef, clip_range=cfg.clip_range,
               policy_kwargs=policy_kwargs, seed=cfg.seed, device="cpu", verbose=0)


def _validation(cfg: TrainConfig, path: Path, curriculum: CurriculumCallback,
                verbose: int) -> ValidationCallback | None:
    """The config's :class:`ValidationCallback` (``None`` with ``validate_every: 0``)."""
    if not cfg.validate_every:
        return None
    meta = {"config": cfg.to_dict()}

    def run(model: Any) -> dict[str, Any]:
        return validate(PolicyRunner.from_model(model, meta), cfg.scenario, max(cfg.robots),
                        cfg.tracker, cfg.tracker_kwargs, cfg.validate_episodes,
                        cfg.validate_seed)
    return ValidationCallback(run, cfg.validate_every, path, curriculum, verbose=verbose)


def _logger(run_dir: Path):
    formats = ["csv"] + (["tensorboard"] if importlib.util.find_spec("tensorboard") else [])
    return configure(str(run_dir / "sb3"), formats)


def train(cfg: TrainConfig, verbose: int = 1) -> TrainResult:
    """Train a config end to end; returns the model, where it was saved and the curve."""
    torch.set_num_threads(1)
    run_dir = Path(cfg.out_dir) / cfg.name
    venv = make_vec_env(cfg)
    model = make_model(cfg, venv)
    if cfg.init_policy:
        if not Path(cfg.init_policy).exists():
            raise ValueError(f"TrainConfig.init_policy={cfg.init_policy!r} does not exist")
        model.set_parameters(cfg.init_policy, exact_match=True, device="cpu")
    bc = clone(model, cfg, make_env_fn(cfg)) if cfg.bc_episodes else None
    dag = dagger(model, cfg, make_env_fn(cfg), verbose) if cfg.dagger_rounds else None
    model.set_logger(_logger(run_dir))
    progress = ProgressCallback(run_dir, cfg.checkpoint_every, verbose=verbose,
                                keep=cfg.keep_checkpoints)
    curriculum = CurriculumCallback(cfg.robots, cfg.curriculum_threshold,
                                    cfg.curriculum_window, verbose=verbose)
    warmup = CriticWarmupCallback(cfg.critic_warmup, verbose=verbose)
    callbacks: list[Any] = [warmup, curriculum, progress]
    guide = (GuideCallback(cfg.guide_epochs, cfg.guide_learning_rate, cfg.seed)
             if cfg.guide_epochs else None)
    if guide is not None:
        callbacks.append(guide)
    path = Path(cfg.save_path or run_dir / "final.zip").with_suffix(".zip")
    validation = _validation(cfg, path, curriculum, verbose)
    if validation is not None:
        callbacks.append(validation)
    t0 = time.perf_counter()
    model.learn(cfg.total_timesteps, callback=CallbackList(callbacks))
    wall = time.perf_counter() - t0
    meta: dict[str, Any] = {"config": cfg.to_dict(), "wall_s": wall,
                            "timesteps": int(model.num_timesteps),
                            "last": progress.rows[-1] if progress.rows else {},
                            "stages": curriculum.history}
    if bc is not None:
        meta["bc"] = bc
    if dag is not None:
        meta["dagger"] = dag
    if guide is not None:
        meta["guide_loss"] = guide.history
    if validation is None or validation.best is None:  # (never validated: the last one)
        atomic_save(model, path)
    if validation is not None:
        last = atomic_save(model, path.with_name(f"{path.stem}_last.zip"))
        meta["validation"], meta["last_path"] = validation.history, str(last)
    atomic_write_text(path.with_suffix(".json"), json.dumps(meta, indent=2) + "\n")
    venv.close()
    return TrainResult(model, path, wall, progress.rows, curriculum.history)
