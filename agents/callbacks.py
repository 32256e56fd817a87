"""SB3 callbacks: a robot-count curriculum, atomic checkpoints and a training curve.

:class:`CurriculumCallback` advances the :class:`~agents.vec_env.SwarmVecEnv` through robot
counts (e.g. 2 -> 4 -> 8 -> 16) when the success rate of the last ``window`` finished episodes
of the current stage reaches ``threshold``; the policy object and its weights are untouched and
the slot count SB3 sees is constant. :class:`ProgressCallback` writes ``curve.csv`` (timesteps,
wall time, mean episode return, success rate, localization RMSE, robots) once per rollout and
saves atomic checkpoints every ``checkpoint_every`` timesteps. :class:`CriticWarmupCallback`
trains only the value function for the first timesteps of a run started from a saved policy.
:class:`ValidationCallback` keeps the run's best policy by held-out validation episodes.
"""

from __future__ import annotations

import csv
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from amber_env.atomic import atomic_write

__all__ = ["CriticWarmupCallback", "CurriculumCallback", "ProgressCallback", "ValidationCallback",
           "atomic_save"]


def atomic_save(model: Any, path: str | Path) -> Path:
    """``model.save`` to a temporary file in the same folder, then rename (never half a zip)."""
    path = Path(path)
    if path.suffix != ".zip":
        path = path.with_suffix(".zip")
    return atomic_write(path, model.save)


def _robots(env: Any) -> int:
    """Robots per copy of a (possibly wrapped) :class:`~agents.vec_env.SwarmVecEnv`."""
    return int(env.robots)


def _episode_successes(infos: list[dict[str, Any]], dones: np.ndarray, robots: int) -> list[bool]:
    """One success flag per finished episode (the first slot of each finished copy)."""
    return [bool(infos[s].get("is_success", False)) for s in np.nonzero(dones)[0]
            if s % robots == 0 and "is_success" in infos[s]]


class CurriculumCallback(BaseCallback):
    """Advance through ``stages`` (robot counts) when the success rate passes ``threshold``."""

    def __init__(self, stages: tuple[int, ...], threshold: float = 0.8, window: int = 20,
                 verbose: int = 0) -> None:
        super().__init__(verbose)
        if not stages:
            raise ValueError("CurriculumCallback.stages must not be empty")
        self.stages, self.threshold, self.window = tuple(stages), threshold, window
        self.stage = 0
        self.recent: deque[bool] = deque(maxlen=window)
        self.history: list[dict[str, float]] = []

    @property
    def robots(self) -> int:
        return self.stages[self.stage]

    def _on_training_start(self) -> None:
        if _robots(self.training_env) != self.robots:
            self._switch(self.stage)
        self.history.append({"timesteps": 0.0, "robots": float(self.robots)})

    def _on_step(self) -> bool:
        self.recent.extend(_episode_successes(self.locals["infos"], self.locals["dones"],
                                              self.robots))
        return True

    def _on_rollout_end(self) -> None:
        rate = float(np.mean(self.recent)) if self.recent else 0.0
        self.logger.record("curriculum/robots", self.robots)
        self.logger.record("curriculum/success_rate", rate)
        last = self.stage + 1 >= len(self.stages)
        if last or len(self.recent) < self.window or rate < self.threshold:
            return
        self._switch(self.stage + 1)
        self.history.append({"timesteps": float(self.num_timesteps), "robots": float(self.robots)})
        if self.verbose:
            print(f"curriculum: {self.num_timesteps} steps, success {rate:.2f} -> "
                  f"{self.robots} robots")

    def _switch(self, stage: int) -> None:
        """Move the vec env to ``stages[stage]`` robots and restart its episodes."""
        self.stage = stage
        self.recent.clear()
        env: Any = self.training_env
        env.set_robots(self.robots)
        self.model._last_obs = env.reset()
        self.model._last_episode_starts = np.ones(env.num_envs, bool)


class ProgressCallback(BaseCallback):
    """Training curve (``curve.csv``) and atomic checkpoints under ``out_dir``:
    ``checkpoint.zip`` every ``checkpoint_every`` timesteps, each also kept as
    ``checkpoint_<timesteps>.zip`` with ``keep``."""

    FIELDS = ("timesteps", "wall_s", "ep_return", "success_rate", "loc_rmse_m", "robots")

    def __init__(self, out_dir: str | Path, checkpoint_every: int = 0, window: int = 50,
                 verbose: int = 0, keep: bool = False) -> None:
        super().__init__(verbose)
        self.out_dir, self.checkpoint_every = Path(out_dir), checkpoint_every
        self.keep = keep
        self.returns: deque[float] = deque(maxlen=window)
        self.success: deque[bool] = deque(maxlen=window)
        self.loc_sq: list[float] = []
        self.rows: list[dict[str, float]] = []
        self._next_ckpt = checkpoint_every
        self._t0 = 0.0

    def _on_training_start(self) -> None:
        self._t0 = time.perf_counter()
        self.out_dir.mkdir(parents=True, exist_ok=True)

    def _on_step(self) -> bool:
        infos, dones = self.locals["infos"], self.locals["dones"]
        robots = _robots(self.training_env)
        self.success.extend(_episode_successes(infos, dones, robots))
        for s in np.nonzero(dones)[0]:
            if "episode" in infos[s]:
                self.returns.append(infos[s]["episode"]["r"])
        errs = [i["loc_error_m"] for i in infos if np.isfinite(i.get("loc_error_m", np.nan))]
        if errs:
            self.loc_sq.append(float(np.mean(np.square(errs))))
        if self.checkpoint_every and self.num_timesteps >= self._next_ckpt:
            atomic_save(self.model, self.out_dir / "checkpoint.zip")
            if self.keep:
                atomic_save(self.model, self.out_dir / f"checkpoint_{self.num_timesteps}.zip")
            self._next_ckpt += self.checkpoint_every
        return True

    def _on_rollout_end(self) -> None:
        row = {"timesteps": float(self.num_timesteps),
               "wall_s": time.perf_counter() - self._t0,
               "ep_return": float(np.mean(self.returns)) if self.returns else float("nan"),
               "success_rate": float(np.mean(self.success)) if self.success else float("nan"),
               "loc_rmse_m": float(np.sqrt(np.mean(self.loc_sq))) if self.loc_sq
               else float("nan"),
               "robots": float(_robots(self.training_env))}
        self.loc_sq = []
        self.rows.append(row)
        self.logger.record("rollout/loc_rmse_m", row["loc_rmse_m"])
        self._write()
        if self.verbose:
            print("  ".join(f"{k}={v:.4g}" for k, v in row.items()), flush=True)

    def _write(self) -> None:
        def write(tmp: Path) -> None:  # a unique temporary name: concurrent runs never collide
            with tmp.open("w", newline="") as fh:
                w = csv.DictWriter(fh, fieldnames=self.FIELDS)
                w.writeheader()
                w.writerows(self.rows)
        atomic_write(self.out_dir / "curve.csv", write)


class ValidationCallback(BaseCallback):
    """Keep the best policy of a run by held-out validation (SB3's ``EvalCallback`` idea).

    Every ``every`` timesteps while the curriculum is at its last stage (or always, without
    one), ``validate(model)`` runs deterministic episodes and returns a summary row with
    ``success_rate`` and ``return``; a row better than every earlier one (success first,
    return on ties) saves the model atomically at ``path``. ``history`` lists every
    validation (``timesteps``, ``success_rate``, ``return``, ``best``).
    """

    def __init__(self, validate: Callable[[Any], dict[str, Any]], every: int, path: str | Path,
                 curriculum: CurriculumCallback | None = None, verbose: int = 0) -> None:
        super().__init__(verbose)
        if every < 1:
            raise ValueError(f"ValidationCallback.every={every!r} must be >= 1 timestep")
        self.validate, self.every, self.path = validate, every, Path(path)
        self.curriculum = curriculum
        self.history: list[dict[str, float]] = []
        self.best: tuple[float, float] | None = None
        self._next = every

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        if self.num_timesteps < self._next:
            return
        self._next = (self.num_timesteps // self.every + 1) * self.every
        cur = self.curriculum
        if cur is not None and cur.stage + 1 < len(cur.stages):
            return
        row = self.validate(self.model)
        key = (float(row["success_rate"]), float(row["return"]))
        better = self.best is None or key > self.best
        if better:
            self.best = key
            atomic_save(self.model, self.path)
        self.history.append({"timesteps": float(self.num_timesteps), "success_rate": key[0],
                             "return": key[1], "best": float(better)})
        self.logger.record("validation/success_rate", key[0])
        if self.verbose:
            print(f"validation: {self.num_timesteps} steps, success {key[0]:.2f}, return "
                  f"{key[1]:.1f}{' (best)' if better else ''}", flush=True)


def value_parameter_names(policy: Any) -> set[str]:
    """Names of an SB3 ``ActorCriticPolicy``'s parameters that only the value loss trains
    (its own features extractor when not shared, the value branch and the value head)."""
    own = ("value_net.", "mlp_extractor.value_net.", "vf_features_extractor.")
    return {n for n, _ in policy.named_parameters() if n.startswith(own)}


class CriticWarmupCallback(BaseCallback):
    """Train only the value function for the first ``timesteps`` of a run.

    A run started from a saved policy (``TrainConfig.init_policy``) begins with a value
    function fitted to another tracker's returns (and reward-normalization statistics that
    start afresh): its first advantages are noise, and the policy updates on them undo what the
    saved policy knew. Here every parameter outside :func:`value_parameter_names` (the shared
    features extractor, the policy branch, the action head and ``log_std``) has
    ``requires_grad`` off until ``timesteps``, so those PPO updates fit only the critic; then
    all train. ``timesteps=0`` does nothing.
    """

    def __init__(self, timesteps: int, verbose: int = 0) -> None:
        super().__init__(verbose)
        if timesteps < 0:
            raise ValueError(f"CriticWarmupCallback.timesteps={timesteps!r} must be >= 0")
        self.timesteps = timesteps
        self.frozen: list[str] = []

    def _on_training_start(self) -> None:
        if self.timesteps <= self.num_timesteps:
            return
        keep = value_parameter_names(self.model.policy)
        for name, p in self.model.policy.named_parameters():
            if name not in keep and p.requires_grad:
                p.requires_grad_(False)
                self.frozen.append(name)

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:
        if self.num_timesteps >= self.timesteps:  # every update so far fitted the critic only
            self._release()

    def _on_training_end(self) -> None:
        self._release()

    def _release(self) -> None:
        if not self.frozen:
            return
        params = dict(self.model.policy.named_parameters())
        for name in self.frozen:
            params[name].requires_grad_(True)
        if self.verbose:
            print(f"critic warm-up over at {self.num_timesteps} timesteps", flush=True)
        self.frozen = []
