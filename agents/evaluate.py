"""``amber evaluate``: task success of a trained policy under each tracker, with 95 % CIs.

For every tracker and robot count, ``episodes`` episodes (seeds ``seed .. seed + episodes - 1``,
the same for every tracker) run the policy deterministically on
:class:`~amber_loc.wrappers.LocalizationWrapper` observations. Per episode: success (the task's
success flag at the last step), return (mean over robots of the summed rewards), collisions
(robot-contact steps summed over robots) and localization RMSE (m, over steps and agents of
``infos[agent]["loc_error_m"]``). Reported: the success rate with a Wilson 95 % interval, and the
means of the others with normal 95 % intervals (``mean +- 1.96 s / sqrt(n)``), and each
episode's success in seed order (``episode_success``: the same seeds for every tracker and
policy, so two runs compare episode by episode). ``tracker_options``: the options the tracker
was built with (:attr:`~amber_loc.wrappers.LocalizationWrapper.tracker_options`: the spec's,
the wrapper's loop options and the calibrated ``bias``), so a row keeps its meaning when a
default changes.

Episodes run in the scenario's own length (``max_steps`` of the scenario file, 400 steps for
``cluttered_lab``) unless ``max_steps`` is given, with the training config's other env overrides
(read from the checkpoint's ``.json`` sidecar when present).

``policy`` is an SB3 zip or ``"scripted"`` (:class:`ScriptedRunner`, the non-learned
baseline controller of :mod:`amber_env.scripted`).

Tracker specs: a name (``pgo``) or a name with options ``noisy-oracle:sigma_m=0.5:sigma_yaw=0.1``.

``workers > 1`` runs the episodes in that many processes (spawned, one thread each), every
worker on its own env built exactly as the serial run builds it. An episode's outcome depends
only on its seed (``reset(seed=...)`` reseeds the env, its noise models and the tracker, tested),
so the results are those of ``workers=1``, episode for episode; only ``wall_s`` changes.

``lockstep > 1`` runs that many episodes side by side in each process, on copies of the
tracker env sharing one tracker model (:func:`~agents.episodes.run_lockstep`), the trackers
of the copies advanced in one batch per step (:func:`amber_loc.lockstep.step_many`). The rows
equal those of ``lockstep=1`` up to the float rounding of the batched solves and network
calls, which can flip a tracker's discrete choice later in an episode: a lockstep run repeats
itself for the same ``lockstep`` (and ``workers``), but its episodes can differ from the
one-by-one run's (README, "Localization in the loop", for how many did).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from amber_env import swarm_v0
from amber_env.checked import check_int
from amber_env.config import TaskConfig
from amber_loc.wrappers import LocalizationWrapper

from .episodes import lockstep_copies, run_episode, run_lockstep
from .specs import key_values, parse_tracker, scripted_escape
from .vec_env import pad_observations

__all__ = ["evaluate", "wilson_interval", "mean_interval", "parse_tracker", "plot_results",
           "DEFAULT_POLICY", "load_policy", "run_episode", "PolicyRunner", "ScriptedRunner",
           "parse_env_overrides", "validate", "make_env"]

DEFAULT_POLICY = str(Path(__file__).resolve().parent / "checkpoints" / "formation_oracle.zip")
Z95 = 1.959963984540054


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (``(0, 1)`` when ``n == 0``)."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, mid - half), min(1.0, mid + half)


def mean_interval(x: np.ndarray, z: float = Z95) -> tuple[float, float, float]:
    """Mean and normal 95 % interval of the finite values of ``x``."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return float("nan"), float("nan"), float("nan")
    m = float(x.mean())
    half = z * float(x.std(ddof=1)) / math.sqrt(x.size) if x.size > 1 else float("nan")
    return m, m - half, m + half


class PolicyRunner:
    """A loaded SB3 policy that acts for every agent of a swarm observation dict."""

    def __init__(self, path: str | Path) -> None:
        from stable_baselines3 import PPO
        self.path = Path(path)
        if not self.path.exists():
            raise ValueError(f"policy checkpoint {str(path)!r} does not exist")
        side = self.path.with_suffix(".json")
        self._bind(PPO.load(self.path, device="cpu"),
                   json.loads(side.read_text()) if side.exists() else {})

    def _bind(self, model: Any, meta: dict[str, Any]) -> None:
        self.model, self.meta, self.name = model, meta, self.path.stem
        fe: Any = model.policy.features_extractor
        self.k_max, self.cov = int(fe.k), bool(fe.cov)

    @classmethod
    def from_model(cls, model: Any, meta: dict[str, Any], name: str = "training") -> PolicyRunner:
        """A runner over an in-memory PPO model (a training run's validation); ``meta`` as
        in a checkpoint's sidecar (``{"config": TrainConfig.to_dict()}``)."""
        runner = cls.__new__(cls)
        runner.path = Path(name)
        runner._bind(model, meta)
        return runner

    def env_overrides(self) -> dict[str, Any]:
        """The training config's env overrides without ``max_steps``."""
        env = dict(self.meta.get("config", {}).get("env", {}))
        env.pop("max_steps", None)
        return env

    def prepare(self, env: Any) -> None:
        """Nothing to bind: the network reads observations only."""

    def act(self, obs: dict[str, np.ndarray], k: int) -> dict[str, np.ndarray]:
        if not obs:
            return {}
        x = pad_observations(np.stack(list(obs.values())), k, self.k_max, self.cov)
        acts, _ = self.model.predict(x, deterministic=True)
        return dict(zip(obs, acts))


class ScriptedRunner:
    """``--policy scripted``: the observation-driven scripted controller
    (:func:`amber_env.scripted.scripted_actions`) as a non-learned baseline; it acts on the same
    wrapper observations, so it runs on any tracker. ``--policy scripted:escape=1.5`` turns
    on its escape from obstacles (the only option; :mod:`amber_env.scripted`)."""

    def __init__(self, escape: float = 0.0) -> None:
        from amber_env.scripted import check_escape
        self.escape = check_escape(escape)
        self.path = Path("scripted")
        self.name = "scripted" if not escape else f"scripted:escape={escape:g}"
        self.k_max, self.cov = TaskConfig().neighbours, False  # the task's default count
        self.meta: dict[str, Any] = {}
        self.cfg: Any = None

    def env_overrides(self) -> dict[str, Any]:
        return {}

    def prepare(self, env: Any) -> None:
        self.cfg = env.unwrapped.cfg

    def act(self, obs: dict[str, np.ndarray], k: int) -> dict[str, np.ndarray]:
        from amber_env.scripted import scripted_actions
        assert self.cfg is not None, "prepare(env) first"
        return scripted_actions(self.cfg, obs, escape=self.escape)


def load_policy(path: str | Path) -> PolicyRunner | ScriptedRunner:
    """An SB3 zip, or ``"scripted"`` / ``"scripted:escape=1.5"`` for :class:`ScriptedRunner`."""
    escape = scripted_escape(str(path))
    return PolicyRunner(path) if escape is None else ScriptedRunner(escape)


def parse_env_overrides(items: list[str]) -> dict[str, Any]:
    """``["task.feasible_turns=false", "uwb.noise_std=0.2"]`` -> env keyword overrides
    (dotted paths of :class:`~amber_env.config.EnvConfig`; values parsed as YAML scalars)."""
    return key_values(items, "env override (KEY=VALUE, e.g. task.feasible_turns=false)")


def make_env(runner: PolicyRunner | ScriptedRunner, scenario: str, robots: int, spec: str,
             seed: int, max_steps: int | None,
             env: dict[str, Any] | None = None) -> LocalizationWrapper:
    """The tracker env ``evaluate`` runs ``runner`` in: ``scenario`` with ``robots`` robots,
    the runner's training env overrides and neighbour count, then ``env`` (dotted overrides),
    wrapped with the tracker ``spec`` (:func:`parse_tracker`); ``runner`` is prepared on it."""
    return _make_tracker_env(runner, scenario, robots, *parse_tracker(spec), seed, max_steps,
                             env)


def _make_tracker_env(runner: PolicyRunner | ScriptedRunner, scenario: str, robots: int,
                      name: str, kw: dict[str, Any], seed: int, max_steps: int | None,
                      env: dict[str, Any] | None = None) -> LocalizationWrapper:
    env_kw = runner.env_overrides()
    task = dict(env_kw.pop("task", {}) or {})
    task["neighbours"] = runner.k_max
    if max_steps is not None:
        env_kw["max_steps"] = max_steps
    env_kw.update(env or {})  # the caller's overrides last (dotted paths merge into sections)
    par = swarm_v0.parallel_env(scenario, num_robots=robots, task=task, **env_kw)
    runner.prepare(par)
    return LocalizationWrapper(par, name, covariance_features=runner.cov, seed=seed, **kw)


def _summarize(runner: PolicyRunner | ScriptedRunner, spec: str, robots: int,
               rows: list[dict[str, float]], options: dict[str, Any]) -> dict[str, Any]:
    s = np.array([r["success"] for r in rows])
    out: dict[str, Any] = {"policy": runner.name, "tracker": spec,
                           "tracker_options": dict(options), "robots": robots,
                           "episodes": len(rows), "success_rate": float(s.mean()),
                           "success_ci95": list(wilson_interval(int(s.sum()), len(rows))),
                           "episode_success": [int(x) for x in s]}
    for key in ("return", "collisions", "rmse_m"):
        m, lo, hi = mean_interval(np.array([r[key] for r in rows]))
        out[key], out[f"{key}_ci95"] = m, [lo, hi]
    return out


def validate(runner: PolicyRunner, scenario: str, robots: int, tracker: str,
             tracker_kwargs: dict[str, Any], episodes: int, seed: int) -> dict[str, Any]:
    """``episodes`` episodes (seeds ``seed ..``) of an in-memory policy with one tracker, in
    the scenario's own length with the runner's training env overrides; the summary row of
    :func:`evaluate` (``success_rate``, ``return``, ...)."""
    wrapped = _make_tracker_env(runner, scenario, robots, tracker, dict(tracker_kwargs), seed,
                                None)
    return _summarize(runner, tracker, robots, *_rows(runner, wrapped, _seeds(seed, episodes)))


def _seeds(seed: int, episodes: int) -> list[int]:
    return [seed + e for e in range(episodes)]


def _rows(runner: PolicyRunner | ScriptedRunner, wrapped: LocalizationWrapper,
          seeds: list[int], lockstep: int = 1) -> tuple[list[dict[str, float]], dict[str, Any]]:
    """The episodes ``seeds`` on ``wrapped`` (``lockstep`` at a time on copies of it), and
    the options its tracker was built with."""
    if lockstep > 1:
        envs = lockstep_copies(wrapped, min(lockstep, len(seeds)))
        return run_lockstep(runner, envs, seeds), wrapped.tracker_options
    return [run_episode(runner, wrapped, s) for s in seeds], wrapped.tracker_options


def _episodes(policy: str | Path, make: tuple, seeds: list[int], lockstep: int = 1
              ) -> tuple[list[dict[str, float]], dict[str, Any]]:
    """A worker of :func:`evaluate`: the episodes ``seeds`` on an env built from ``make``
    (:func:`make_env`'s arguments after the runner) as the serial run builds it, and the
    env's tracker options."""
    import torch
    torch.set_num_threads(1)
    runner = load_policy(policy)
    return _rows(runner, make_env(runner, *make), seeds, lockstep)


def _parallel_rows(pool: Any, workers: int, policy: str | Path, make: tuple,
                   seeds: list[int], lockstep: int = 1
                   ) -> tuple[list[dict[str, float]], dict[str, Any]]:
    """:func:`_episodes` with ``seeds`` dealt round-robin to ``workers`` processes of
    ``pool``; the rows in seed order and the tracker options (the same in every worker)."""
    parts = [seeds[w::workers] for w in range(workers) if seeds[w::workers]]
    futures = [pool.submit(_episodes, policy, make, p, lockstep) for p in parts]
    by_seed: dict[int, dict[str, float]] = {}
    options: dict[str, Any] = {}
    for part, fut in zip(parts, futures, strict=True):
        rows, options = fut.result()
        by_seed.update(zip(part, rows, strict=True))
    return [by_seed[s] for s in seeds], options


def _pool(workers: int) -> Any:
    """A process pool of ``workers`` spawned processes (None for one worker)."""
    if workers == 1:
        return None
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))


def _robot_counts(robots: Any) -> list[int]:
    """``robots`` as a list of robot counts (None or empty: [4]); TypeError for anything
    but a list or tuple of ints (a bare int is the usual slip: ``robots=[4]``)."""
    if robots is None or (isinstance(robots, (list, tuple)) and not robots):
        return [4]
    if not isinstance(robots, (list, tuple)) or not all(
            isinstance(n, (int, np.integer)) and not isinstance(n, bool) for n in robots):
        raise TypeError(f"robots={robots!r} must be a list of robot counts (ints), e.g. "
                        f"robots=[4] or robots=[2, 4, 8]")
    return [check_int("robots", int(n), 1, what="robots in an evaluation env") for n in robots]


def evaluate(policy: str | Path, trackers: list[str], episodes: int = 20,
             robots: list[int] | None = None, scenario: str = "cluttered_lab", seed: int = 1000,
             max_steps: int | None = None, progress: bool = False,
             env: dict[str, Any] | None = None, workers: int = 1,
             lockstep: int = 1) -> dict[str, Any]:
    """Evaluate ``policy`` under every tracker spec and robot count; see the module doc.
    ``env``: env config overrides by dotted path (``{"task.feasible_turns": False}``);
    ``workers``: processes for the episodes (the same results, see the module doc);
    ``lockstep``: episodes each process runs side by side, trackers batched (module doc)."""
    import torch
    torch.set_num_threads(1)
    check_int("episodes", episodes, 1, what="episodes per tracker and robot count")
    check_int("workers", workers, 1, what="processes for the episodes; 1 runs them in this "
              "process")
    check_int("lockstep", lockstep, 1, what="episodes run side by side per process; 1 runs "
              "them one by one")
    if not trackers:
        raise ValueError("trackers must name at least one tracker")
    robots = _robot_counts(robots)
    runner = load_policy(policy)
    workers = min(workers, episodes)
    pool = _pool(workers)
    try:
        results = _evaluate_all(policy, runner, trackers, episodes, robots, scenario,
                                seed, max_steps, progress, env, (pool, workers, lockstep))
    finally:
        if pool is not None:
            pool.shutdown()
    out: dict[str, Any] = {"scenario": scenario, "seed": seed, "lockstep": lockstep,
                           "results": results}
    if env:
        out["env_overrides"] = dict(env)
    return out


def _evaluate_all(policy: str | Path, runner: PolicyRunner | ScriptedRunner, trackers: list[str],
                  episodes: int, robots: list[int], scenario: str, seed: int,
                  max_steps: int | None, progress: bool, env: dict[str, Any] | None,
                  how: tuple[Any, int, int]) -> list[dict[str, Any]]:
    """The summary rows of :func:`evaluate`, robot count by robot count, tracker by tracker
    (``how``: the process pool or None, the workers and the lockstep count)."""
    pool, workers, lockstep = how
    results = []
    for n in robots:
        for spec in trackers:
            t0 = time.perf_counter()
            make = (scenario, n, spec, seed, max_steps, env)
            seeds = _seeds(seed, episodes)
            rows, options = _rows(runner, make_env(runner, *make), seeds, lockstep) \
                if pool is None else _parallel_rows(pool, workers, policy, make, seeds, lockstep)
            res = _summarize(runner, spec, n, rows, options)
            res["wall_s"] = time.perf_counter() - t0
            results.append(res)
            if progress:
                print(f"{runner.name} {spec:14s} robots={n:2d} success="
                      f"{res['success_rate']:.2f} [{res['success_ci95'][0]:.2f}, "
                      f"{res['success_ci95'][1]:.2f}] return={res['return']:.1f} "
                      f"rmse={res['rmse_m']:.3f} m ({res['wall_s']:.0f} s)", flush=True)
    return results


def _bar_label(row: dict[str, Any], with_policy: bool) -> str:
    """A bar's label: the tracker spec one option a line, the robots (and the policy)."""
    head = f"{row['policy']}\n" if with_policy else ""
    return f"{head}{row['tracker'].replace(':', chr(10))}\n({row['robots']} robots)"


def plot_results(res: dict[str, Any], out_dir: str | Path) -> list[Path]:
    """``success_vs_tracker.png`` and, with several robot counts, ``success_vs_robots.png``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = res["results"]
    paths = []
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(rows)), 4.0))
    labels = [_bar_label(r, len(policies) > 1) for r in rows]
    y = np.array([r["success_rate"] for r in rows])
    err = np.abs(np.array([r["success_ci95"] for r in rows]).T - y)
    ax.bar(range(len(rows)), y, yerr=err, capsize=4, color="tab:blue")
    ax.set_xticks(range(len(rows)), labels, fontsize=7)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (95% Wilson CI)")
    ax.set_title(f"policy {', '.join(policies)}")
    fig.tight_layout()
    paths.append(out / "success_vs_tracker.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    if len({r["robots"] for r in rows}) > 1:
        fig, ax = plt.subplots(figsize=(5, 3.5))
        for tr in dict.fromkeys(r["tracker"] for r in rows):
            sub = [r for r in rows if r["tracker"] == tr]
            ax.errorbar([r["robots"] for r in sub], [r["success_rate"] for r in sub],
                        yerr=np.abs(np.array([r["success_ci95"] for r in sub]).T
                                    - [r["success_rate"] for r in sub]),
                        marker="o", capsize=3, label=tr)
        ax.set_xlabel("robots")
        ax.set_ylabel("success rate")
        ax.set_ylim(0, 1.05)
        ax.legend()
        fig.tight_layout()
        paths.append(out / "success_vs_robots.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)
    return paths
