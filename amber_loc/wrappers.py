"""Localization in the loop: a PettingZoo wrapper that replaces ground truth by a tracker.

:class:`LocalizationWrapper` feeds each step's :class:`~amber_env.MeasurementFrame` to a tracker
and rebuilds every agent's observation from *that agent's own view* of the swarm (decentralized:
robot ``i`` observes the swarm as its tracker view ``estimate.view_of(i)`` sees it), through the
env's own observation builder ``env.unwrapped.observations(belief)``. Ground truth reaches the
tracker only for trackers that are upper bounds by design (``oracle``, ``noisy-oracle``, or a
tracker with ``needs_truth = True``); it never reaches an observation directly.

Trackers by name (:func:`get_tracker`): ``oracle``, ``noisy-oracle`` (truth plus Gaussian error
of ``sigma_m`` / ``sigma_yaw`` per view, per robot, per step; seeded from the env's reset seed),
``ekf``, ``pgo`` and ``anyamber`` (``amber_loc.trackers.anyamber.AnyAmberTracker``, from the
checkpoint ``path`` (default: shipped); options ``seed`` and any field of ``AnyAmberOptions`` or
``PGOOptions``; resolved lazily; a clear error when that module is not installed).

``truth_observations``: the wrapped env's own observations (from ground truth) of the last
``reset`` / ``step``, for privileged teachers (``agents.dagger``'s labels); the agents never
see them unless the tracker is the oracle.

``infos[agent]["loc_error_m"]``: RMS position error (m, x-y-z) of the agent's view over the
robots it estimates (its own entry excluded in robot-frame views), ``nan`` when it estimates none.

Loop options (``loop_options=True``, the default): in an anchor-free env (no
``anchors``: the trackers run every robot's own, robot-frame view) a named tracker listed in
:data:`LOOP_OPTIONS` gets those options unless the call sets them (:func:`loop_options_for`).
They are in-loop settings measured in closed loop (README, "Localization in the loop",
sessions 22-25): ``anyamber`` leaves unjudged a motion-heading fit whose track misfits the
odometry by more than 0.25 (``heading_fit_misfit``) and asks three agreeing proposals of a
bearing re-vote (``revote_frames``). In the anchor-free lab they raised the shipped
AnyAmber-trained policy's success from 0.628 to 0.696 over 500 seeds; in the anchored lab
they gained nothing (80 paired episodes of two policies: 10 gained, 13 lost), and passively
(``amber eval``'s scenes, where the tracker's own defaults stay) they are a wash.
``loop_options=False`` gives the tracker's own defaults everywhere.

Range bias (``range_bias="calibrate"``, the default): a named ``ekf``, ``pgo`` or ``anyamber``
tracker gets the global UWB range offset as its ``bias`` option, calibrated once by
:func:`calibrate_range_bias`: the median of measured minus true line-of-sight range over four short
episodes of a fresh env with the same config (seeds from ``CALIBRATION_SEED``, zero actions), what a
deployment measures once against ground truth (the antenna delay) and what ``amber eval``
calibrates on each scene's fine-tuning part. Without it every range is long by the sensor's
mean bias (0.15 m by default), which the trackers read as position error. ``range_bias`` may
also be a number (m) or ``None`` (no correction); a ``bias`` in the tracker options wins.

Covariance features (``covariance_features=True``) append ``1 + 1 + K`` values to each
observation: the standard deviation (m, sqrt of the position-covariance trace, clipped to
``COV_CLIP``) of the agent's own estimate, of its leader estimate (robot 0) and of each of the K
neighbour slots in the order the env lists them (0 for empty slots).

Online fine-tuning (``finetune_every > 0``): the wrapper keeps the last ``buffer_size``
``(frame, truth)`` pairs of simulator ground truth and every ``finetune_every`` steps calls
``tracker.finetune_step(buffer)`` when the tracker has that method (the AnyAmber tracker does);
each call's mean ``loc_error_m`` since the previous call and the returned loss are appended to
:attr:`LocalizationWrapper.finetune_log` (RMSE over time).
"""

from __future__ import annotations

import functools
import importlib
from collections import deque
from collections.abc import Callable
from typing import Any

import gymnasium
import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

from amber_env.belief import Belief, neighbour_order
from amber_env.checked import check_flag, check_int
from amber_env.config import EnvConfig
from amber_env.measurements import GroundTruth, MeasurementFrame

from .trackers.base import Estimate, sanitize
from .trackers.oracle import truth_in_views, truth_views

__all__ = ["LocalizationWrapper", "NoisyOracleTracker", "get_tracker", "TRACKERS",
           "BIASED_TRACKERS", "COV_CLIP", "cov_feature_count", "truth_in_views",
           "calibrate_range_bias", "with_range_bias", "LOOP_OPTIONS", "loop_options_for"]

COV_CLIP = 10.0  # m: covariance features are clipped here (an unknown entry is 100 m)
TRUTH_TRACKERS = ("oracle", "noisy-oracle")
BIASED_TRACKERS = ("ekf", "pgo", "anyamber")  # trackers with a ``bias`` option (range offset)
LOOP_OPTIONS: dict[str, dict[str, Any]] = {  # in-loop defaults in anchor-free envs (docstring)
    "anyamber": {"heading_fit_misfit": 0.25, "revote_frames": 3},
}
CALIBRATION_SEED = 987_654  # the calibration run's env seed (no evaluation seed is near it)
CALIBRATION_STEPS = 50
CALIBRATION_RUNS = 4


@functools.lru_cache(maxsize=32)
def calibrate_range_bias(cfg: EnvConfig, steps: int = CALIBRATION_STEPS,
                         seed: int = CALIBRATION_SEED, runs: int = CALIBRATION_RUNS) -> float:
    """The global UWB range offset (m) of env config ``cfg``: the median of measured minus true
    range over the valid line-of-sight, non-outlier ranges of ``runs`` episodes of ``steps``
    steps of a fresh env (seeds ``seed``, ``seed + 1``, ...; zero actions; each episode draws
    its own per-pair biases, so the median estimates the sensor's mean offset, not one
    episode's), 0.0 when it sees no range. Cached per config."""
    from amber_env import swarm_v0
    env = swarm_v0.parallel_env(config=cfg)
    errors = []
    for run in range(runs):
        env.reset(seed=seed + run)
        for _ in range(steps):
            truth, valid = env.ground_truth(), env.measurements().ranges.valid
            errors.append(truth.range_error[valid & ~truth.range_outlier & ~truth.range_nlos])
            if not env.agents:
                break
            env.step({a: np.zeros(env.action_space(a).shape, np.float32) for a in env.agents})
    err = np.concatenate(errors)
    return float(np.median(err)) if err.size else 0.0


def _check_range_bias(range_bias: Any) -> None:
    if range_bias is None or range_bias == "calibrate":
        return
    if isinstance(range_bias, bool) or not isinstance(range_bias, int | float) \
            or not np.isfinite(range_bias):
        raise ValueError(f"range_bias={range_bias!r}; allowed 'calibrate', None or a finite "
                         "number (m)")


def with_range_bias(name: str, kwargs: dict[str, Any], bias: float | None) -> dict[str, Any]:
    """``kwargs`` of tracker ``name`` with ``bias`` (m) added when the tracker takes one
    (:data:`BIASED_TRACKERS`) and ``kwargs`` set none."""
    if name not in BIASED_TRACKERS or bias is None or "bias" in kwargs:
        return kwargs
    return {**kwargs, "bias": float(bias)}


def _with_bias(name: str, kwargs: dict[str, Any], range_bias: Any, env: Any) -> dict[str, Any]:
    """:func:`with_range_bias` with ``range_bias="calibrate"`` resolved on ``env``'s config."""
    if range_bias == "calibrate":
        if name not in BIASED_TRACKERS or "bias" in kwargs:
            return kwargs  # nothing to calibrate for
        range_bias = calibrate_range_bias(env.unwrapped.cfg)
    return with_range_bias(name, kwargs, range_bias)


def loop_options_for(name: str, env: Any) -> dict[str, Any]:
    """The in-loop defaults of tracker ``name`` in ``env``: :data:`LOOP_OPTIONS` ``[name]`` when
    the env has no anchors (robot-frame views, where they were measured), else none."""
    if name not in LOOP_OPTIONS or env.unwrapped.cfg.anchors.count > 0:
        return {}
    return dict(LOOP_OPTIONS[name])


def cov_feature_count(k: int) -> int:
    """Number of covariance features appended for ``k`` neighbour slots."""
    return 2 + k


class NoisyOracleTracker:
    """Ground truth plus Gaussian error: ``sigma_m`` on x, y (and z when ``sigma_z``), and
    ``sigma_yaw`` (rad) on yaw, drawn fresh per view, robot and step. A robot-frame view keeps
    its own reference exact. Reseed with :meth:`seed` (the wrapper does, from the reset seed)."""

    name = "noisy-oracle"
    needs_truth = True

    def __init__(self, sigma_m: float = 0.2, sigma_yaw: float = 0.05, sigma_z: float = 0.0,
                 decentralized: bool = True, seed: int = 0) -> None:
        for field, value in (("sigma_m", sigma_m), ("sigma_yaw", sigma_yaw),
                             ("sigma_z", sigma_z)):
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"NoisyOracleTracker.{field}={value!r} must be >= 0")
        self.sigma = np.array([sigma_m, sigma_m, sigma_z, sigma_yaw], float)
        self.decentralized = decentralized
        self._seed = int(seed)
        self.reset()

    def seed(self, seed: int) -> None:
        """Reseed the error stream (takes effect now)."""
        self._seed = int(seed)
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self._seed)

    def update(self, frame: MeasurementFrame, truth: GroundTruth | None = None) -> Estimate:
        if truth is None:
            raise ValueError("NoisyOracleTracker.update needs truth=GroundTruth")
        refs, poses = truth_views(frame, truth, self.decentralized)
        own = _reference_mask(refs, poses.shape[1])  # the reference of a robot-frame view is exact
        noise = self._rng.normal(size=poses.shape) * self.sigma
        noise[own] = 0.0
        var = np.maximum(self.sigma ** 2, 1e-9)
        cov = np.broadcast_to(np.diag(var), poses.shape[:2] + (4, 4)).copy()
        cov[own] = 1e-9 * np.eye(4)
        p, c, ok = sanitize(poses + noise, cov, np.ones(poses.shape[:2], bool))
        return Estimate(frame.time, refs, p, c, ok, {"association": "truth"})


def _reference_mask(refs: np.ndarray, n: int) -> np.ndarray:
    """(V, N) True where robot j is view v's own reference."""
    refs = np.asarray(refs)
    return refs[:, None] == np.arange(n)[None, :]


def _make_anyamber(**kw: Any) -> Any:
    try:
        mod = importlib.import_module("amber_loc.trackers.anyamber")
    except ImportError as err:
        raise ValueError("tracker 'anyamber' needs amber_loc.trackers.anyamber "
                         f"(AnyAmberTracker), which is not available here: {err}") from err
    from dataclasses import fields

    from .trackers import PGOOptions
    path, seed = kw.pop("path", None), kw.pop("seed", 0)
    own = {f.name for f in fields(mod.AnyAmberOptions)}
    pgo = {f.name for f in fields(PGOOptions)}
    unknown = sorted(set(kw) - own - pgo)
    if unknown:
        raise ValueError(f"tracker 'anyamber': unknown options {unknown}; allowed: 'path', "
                         f"'seed', AnyAmberOptions {sorted(own - {'pgo'})} and PGOOptions "
                         f"{sorted(pgo)}")
    opt = mod.AnyAmberOptions(**{k: v for k, v in kw.items() if k in own},
                              pgo=PGOOptions(**{k: v for k, v in kw.items() if k in pgo}))
    return mod.AnyAmberTracker.from_checkpoint(path, opt, seed=seed)


def _make_oracle(**kw: Any) -> Any:
    from .trackers import OracleTracker
    return OracleTracker(**kw)


def _make_ekf(**kw: Any) -> Any:
    from .trackers import EKFOptions, EKFTracker
    return EKFTracker(EKFOptions(**kw))


def _make_pgo(seed: int = 0, **kw: Any) -> Any:
    from .trackers import PGOOptions, PGOTracker
    return PGOTracker(PGOOptions(**kw), seed=seed)


TRACKERS: dict[str, Callable[..., Any]] = {
    "oracle": _make_oracle,
    "noisy-oracle": NoisyOracleTracker,
    "ekf": _make_ekf,
    "pgo": _make_pgo,
    "anyamber": _make_anyamber,
}


def get_tracker(name: str, **kwargs: Any) -> Any:
    """A tracker by name (see :data:`TRACKERS`); keyword arguments go to its options."""
    if name not in TRACKERS:
        raise ValueError(f"tracker={name!r}; allowed: {sorted(TRACKERS)}")
    try:
        return TRACKERS[name](**kwargs)
    except TypeError as err:
        raise ValueError(f"tracker {name!r}: bad options {sorted(kwargs)}: {err}") from err


def _reseed(tracker: Any, seed: int) -> None:
    """Give a tracker a new seed before its reset, whichever way it accepts one."""
    attr = getattr(tracker, "seed", None)
    if callable(attr):
        attr(seed)
    elif isinstance(attr, int | np.integer):
        tracker.seed = seed


class LocalizationWrapper(BaseParallelWrapper):
    """Runs a tracker in the loop and rebuilds observations from each agent's own view.

    Args:
        env: a ``swarm_v0`` parallel env (or a wrapper around one).
        tracker: a name of :data:`TRACKERS` or a tracker object (``reset``, ``update``).
        covariance_features: append ``2 + K`` covariance features (see module docstring).
        seed: seeds the tracker streams when ``reset`` is called without a seed.
        finetune_every: steps between ``tracker.finetune_step(buffer)`` calls (0: never).
        buffer_size: recent ``(frame, truth)`` pairs kept for fine-tuning.
        range_bias: ``"calibrate"`` (default), a number (m) or ``None``: the range offset given
            to a named ``ekf`` / ``pgo`` / ``anyamber`` tracker as its ``bias`` (see the module
            docstring); the value used is :attr:`range_bias` (``None`` when none applies).
        loop_options: give a named tracker its in-loop defaults in an anchor-free env
            (:func:`loop_options_for`, the module docstring); ``tracker_kwargs`` win. The
            options the named tracker got (loop options and ``bias`` included) are
            :attr:`tracker_options` (``{}`` for a tracker object).
        **tracker_kwargs: options of the named tracker.
    """

    def __init__(self, env: Any, tracker: str | Any = "pgo", covariance_features: bool = False,
                 seed: int | None = None, finetune_every: int = 0, buffer_size: int = 64,
                 range_bias: float | str | None = "calibrate", loop_options: bool = True,
                 **tracker_kwargs: Any) -> None:
        super().__init__(env)
        _check_range_bias(range_bias)
        check_flag("loop_options", loop_options, error=TypeError)
        check_int("finetune_every", finetune_every, 0, what="steps between fine-tunings; 0: never")
        check_int("buffer_size", buffer_size, 1, what="(frame, truth) pairs kept for fine-tuning")
        self.range_bias: float | None = None
        self._named = isinstance(tracker, str)
        if isinstance(tracker, str):
            self.tracker_name = tracker
            if loop_options:
                tracker_kwargs = {**loop_options_for(tracker, env), **tracker_kwargs}
            tracker_kwargs = _with_bias(tracker, tracker_kwargs, range_bias, env)
            self.range_bias = tracker_kwargs.get("bias")
            self.tracker = get_tracker(tracker, **tracker_kwargs)
            self.tracker_options: dict[str, Any] = dict(tracker_kwargs)
        else:
            if tracker_kwargs:
                raise ValueError("tracker_kwargs need a tracker name, not an object")
            if not (hasattr(tracker, "reset") and hasattr(tracker, "update")):
                raise TypeError(f"tracker={tracker!r} must be a name {sorted(TRACKERS)} or an "
                                "object with reset() and update(frame, truth)")
            self.tracker_name = str(getattr(tracker, "name", type(tracker).__name__))
            self.tracker = tracker
            self.tracker_options = {}
        self.covariance_features = bool(covariance_features)
        self.finetune_every = finetune_every
        self.buffer: deque[tuple[MeasurementFrame, GroundTruth]] = deque(maxlen=buffer_size)
        self.finetune_log: list[dict[str, float]] = []
        self._err_since: list[float] = []
        self._steps = 0
        self._seed = seed
        self._seed_rng = np.random.default_rng(seed)
        self.estimate: Estimate | None = None
        self.truth_observations: dict[str, np.ndarray] = {}
        self._spaces = self._build_spaces()

    def replicate(self, env: Any = None, seed: Any = ...) -> LocalizationWrapper:
        """A wrapper of ``env`` (an env built like this one's; default: a fresh ``SwarmEnv`` of
        this one's config, where this wrapper sits right on one) with this wrapper's settings,
        seed (unless ``seed`` is given) and range bias, whose tracker is a fresh copy of this
        one sharing its networks (``tracker.replica()`` where the tracker has it, else the
        named tracker built again from :attr:`tracker_options`): the copies a lockstep batch
        advances together (:func:`~amber_loc.lockstep.step_many`). Online fine-tuning of a
        shared network reaches every copy."""
        if env is None:
            from amber_env.swarm import SwarmEnv
            if not isinstance(self.env, SwarmEnv):
                raise ValueError("replicate() builds a fresh SwarmEnv only for a wrapper right "
                                 f"around one (this wraps {type(self.env).__name__}); pass env")
            env = SwarmEnv(config=self.unwrapped.cfg)
        replica = getattr(self.tracker, "replica", None)
        if replica is not None:
            tracker = replica()
        elif self._named:
            tracker = get_tracker(self.tracker_name, **self.tracker_options)
        else:
            raise ValueError(f"cannot replicate tracker {self.tracker!r}: give it a replica() "
                             "method or wrap it by name")
        out = LocalizationWrapper(env, tracker, covariance_features=self.covariance_features,
                                  seed=self._seed if seed is ... else seed,
                                  finetune_every=self.finetune_every,
                                  buffer_size=self.buffer.maxlen or 1, range_bias=None,
                                  loop_options=False)
        out.tracker_name, out.range_bias, out._named = (self.tracker_name, self.range_bias,
                                                        self._named)
        out.tracker_options = dict(self.tracker_options)
        return out

    # ---- spaces ---------------------------------------------------------------------------
    def _build_spaces(self) -> dict[str, gymnasium.spaces.Box]:
        u = self.env.unwrapped
        if not self.covariance_features:
            return {a: self.env.observation_space(a) for a in u.possible_agents}
        base = self.env.observation_space(u.possible_agents[0])
        extra = cov_feature_count(u.k)
        low = np.concatenate([base.low, np.zeros(extra, np.float32)])
        high = np.concatenate([base.high, np.full(extra, COV_CLIP, np.float32)])
        space = gymnasium.spaces.Box(low, high, dtype=np.float32)
        return {a: space for a in u.possible_agents}

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        return self._spaces[agent]

    @property
    def needs_truth(self) -> bool:
        return self.tracker_name in TRUTH_TRACKERS or bool(getattr(self.tracker, "needs_truth",
                                                                   False))

    # ---- API ------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        self.truth_observations = dict(obs)
        tseed = int(seed) if seed is not None else int(self._seed_rng.integers(2**31))
        _reseed(self.tracker, tseed)
        self.tracker.reset()
        self.buffer.clear()
        obs, err = self._localize(list(obs))
        for a in infos:
            infos[a] = {**infos[a], "loc_error_m": err[a]}
        return obs, infos

    def step(self, actions: dict[str, Any]):
        stepped = self._env_step(actions)
        return self._finish_step(stepped, *self._track())

    def _env_step(self, actions: dict[str, Any]) -> tuple:
        """The wrapped env's step (ground-truth observations kept), before the tracker."""
        stepped = self.env.step(actions)
        self.truth_observations = dict(stepped[0])
        return stepped

    def _sense(self) -> tuple[MeasurementFrame, GroundTruth]:
        """This step's frame and truth (kept in the fine-tuning buffer when
        ``finetune_every``)."""
        u = self.env.unwrapped
        frame, truth = u.measurements(), u.ground_truth()
        if self.finetune_every:
            self.buffer.append((frame, truth))
        return frame, truth

    def _given(self, truth: GroundTruth) -> GroundTruth | None:
        """What the tracker is given of ``truth``: all of it for the upper-bound trackers."""
        return truth if self.needs_truth else None

    def _finish_step(self, stepped: tuple, est: Estimate, truth: GroundTruth):
        """The step's results with observations rebuilt from the tracker's estimate ``est``
        (errors against ``truth``)."""
        obs, rew, term, trunc, infos = stepped
        obs, err = self._from_estimate(est, list(obs), truth)
        for a in infos:
            infos[a] = {**infos[a], "loc_error_m": err[a]}
        self._steps += 1
        self._maybe_finetune(err)
        return obs, rew, term, trunc, infos

    # ---- localization ---------------------------------------------------------------------
    def _track(self) -> tuple[Estimate, GroundTruth]:
        """This step's estimate by the tracker alone, and the truth it is judged against
        (:func:`~amber_loc.lockstep.step_many` does the same for a batch of wrappers)."""
        frame, truth = self._sense()
        return self.tracker.update(frame, self._given(truth)), truth

    def _localize(self, keys: list[str]) -> tuple[dict[str, np.ndarray], dict[str, float]]:
        est, truth = self._track()
        return self._from_estimate(est, keys, truth)

    def _from_estimate(self, est: Estimate, keys: list[str], truth: GroundTruth
                       ) -> tuple[dict[str, np.ndarray], dict[str, float]]:
        """Observations of ``keys`` from the estimate ``est`` of this step, and every agent's
        localization error against ``truth``."""
        u = self.env.unwrapped
        self.estimate = est
        views = np.array([est.view_of(i) for i in range(u.cfg.num_robots)])
        belief = Belief(est.poses[views, :, :3], est.poses[views, :, 3], est.valid[views])
        flat = self._observe(belief)
        if self.covariance_features:
            flat = np.concatenate([flat, self._cov_features(est, views, belief)], 1)
        errors = self._errors(est, truth)[views]
        idx = {a: i for i, a in enumerate(u.possible_agents)}
        obs = {a: flat[idx[a]] for a in keys}
        return obs, {a: float(errors[i]) for a, i in idx.items()}

    def _observe(self, belief: Belief) -> np.ndarray:
        """(N, D) observations of every robot from ``belief`` (also after the last step)."""
        u = self.env.unwrapped
        live = u.agents
        u.agents = list(u.possible_agents)
        try:
            obs = u.observations(belief)
        finally:
            u.agents = live
        return np.stack([obs[a] for a in u.possible_agents])

    def _cov_features(self, est: Estimate, views: np.ndarray, belief: Belief) -> np.ndarray:
        u = self.env.unwrapped
        n, k = u.cfg.num_robots, u.k
        std = np.sqrt(np.trace(est.cov[views][..., :3, :3], axis1=-2, axis2=-1))
        std = np.clip(np.where(belief.valid, std, COV_CLIP), 0.0, COV_CLIP)  # (N, N)
        rows = np.arange(n)
        out = np.zeros((n, cov_feature_count(k)), np.float32)
        out[:, 0], out[:, 1] = std[rows, rows], std[:, 0]
        if k:
            order, present = neighbour_order(belief, k, u.cfg.task.observe_range)
            out[:, 2:] = np.where(present, std[rows[:, None], order], 0.0)
        return out

    def _errors(self, est: Estimate, truth: GroundTruth) -> np.ndarray:
        """(V,) RMS position error of each view over the robots it estimates."""
        world = np.column_stack([truth.position, truth.yaw])
        true = truth_in_views(world, est.refs)
        sq = ((est.poses[..., :3] - true[..., :3]) ** 2).sum(-1)
        mask = est.valid & ~_reference_mask(est.refs, est.valid.shape[1])
        cnt = mask.sum(1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(cnt > 0, np.sqrt((sq * mask).sum(1) / np.maximum(cnt, 1)), np.nan)

    # ---- online fine-tuning ---------------------------------------------------------------
    def _maybe_finetune(self, err: dict[str, float]) -> None:
        if not self.finetune_every:
            return
        vals = [e for e in err.values() if np.isfinite(e)]
        if vals:
            self._err_since.append(float(np.sqrt(np.mean(np.square(vals)))))
        step = getattr(self.tracker, "finetune_step", None)
        if step is None or self._steps % self.finetune_every:
            return
        loss = step(list(self.buffer))
        rmse = float(np.mean(self._err_since)) if self._err_since else float("nan")
        self.finetune_log.append({"step": float(self._steps), "rmse_m": rmse,
                                  "loss": float(loss) if loss is not None else float("nan")})
        self._err_since = []
