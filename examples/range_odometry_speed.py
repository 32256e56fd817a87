"""The range-odometry check with and without its compiled loops: speed and equality.

``amber_loc.trackers.range_odometry.USE_KERNELS`` switches the check's start refinement and
bearing count between the numba loops (:mod:`amber_loc.trackers.range_odometry_kernels`) and
their NumPy versions. This script, in one process:

1. times whole episodes of the wrapped env (fixed random actions, as ``amber bench loop``)
   with the switch on and off, the rounds interleaved, and reports the median env steps/s
   of each and their ratio;
2. steps one scripted episode both ways and reports the largest difference between the
   trackers' estimates (m), how many checks ran and how many robots they moved, and the
   median time of a check each way (ms);
3. with ``eval_episodes`` > 0, runs that many ``amber evaluate`` episodes of ``policy`` both
   ways and reports both rows::

    python examples/range_odometry_speed.py --tracker pgo --robots 8 --repeats 3 \\
        --equal-steps 400 --json out/range_odometry_speed.json
"""

from __future__ import annotations

import argparse
import time
from typing import Any
from unittest import mock

import numpy as np

from amber_env.atomic import write_json
from amber_loc.trackers import range_odometry as ro


def _switched(use: bool, fn: Any, *args: Any) -> Any:
    """``fn(*args)`` with ``USE_KERNELS = use``, restored after."""
    with mock.patch.object(ro, "USE_KERNELS", use):
        return fn(*args)


def rates(tracker: str, robots: int, repeats: int) -> dict[str, Any]:
    """Median whole-episode env steps/s with and without the loops, rounds interleaved."""
    from agents.bench import _rate, _systems
    _, wrapped = _systems(robots, tracker, "cluttered_lab", 1)
    dim = wrapped[0].action_space(wrapped[0].possible_agents[0]).shape[0]
    actions = np.random.default_rng(0).uniform(-1, 1, (256, robots, dim)).astype(np.float32)
    _rate(wrapped, actions, None, 99)  # warm-up: compiles the loops
    out: dict[str, list[float]] = {"kernels": [], "numpy": []}
    for r in range(repeats):
        for key, use in (("kernels", True), ("numpy", False)):
            out[key].append(_switched(use, _rate, wrapped, actions, None, r)[0])
    k, n = float(np.median(out["kernels"])), float(np.median(out["numpy"]))
    return {**out, "median_kernels": k, "median_numpy": n, "ratio": k / n}


def _estimates(tracker: str, robots: int, steps: int, seed: int) -> np.ndarray:
    """(steps, V, N, 4) tracker poses over a scripted episode (escape 1.5)."""
    from amber_env import swarm_v0
    from amber_env.scripted import scripted_actions
    from amber_loc.wrappers import LocalizationWrapper
    w = LocalizationWrapper(swarm_v0.parallel_env("cluttered_lab", num_robots=robots,
                                                  max_steps=max(steps, 1)), tracker, seed=0)
    obs, _ = w.reset(seed=seed)
    poses = []
    for _ in range(steps):
        obs, *_ = w.step(scripted_actions(w.unwrapped.cfg, obs, escape=1.5))
        assert w.estimate is not None
        poses.append(np.array(w.estimate.poses, float))
    return np.array(poses)


def _instrumented(use: bool, tracker: str, robots: int, steps: int, seed: int
                  ) -> tuple[np.ndarray, list[float], int]:
    """:func:`_estimates` with the switch at ``use``, the ms of every check and the robots
    the checks moved."""
    fit, update = ro.RangeOdometryWindow.fit, ro.RangeOdometryCheck.update
    ms: list[float] = []
    moved = [0]

    def timed_fit(self: Any, *a: Any, **k: Any) -> Any:
        t0 = time.perf_counter()
        out = fit(self, *a, **k)
        ms.append(1e3 * (time.perf_counter() - t0))
        return out

    def counted_update(self: Any, *a: Any, **k: Any) -> Any:
        out = update(self, *a, **k)
        moved[0] += len(out)
        return out

    with mock.patch.object(ro.RangeOdometryWindow, "fit", timed_fit), \
            mock.patch.object(ro.RangeOdometryCheck, "update", counted_update):
        poses = _switched(use, _estimates, tracker, robots, steps, seed)
    return poses, ms, moved[0]


def equality(tracker: str, robots: int, steps: int, seed: int = 11) -> dict[str, Any]:
    """Largest estimate difference (m or rad) between the two ways over one scripted
    episode, the checks and replacements of the loops' run, and the median ms of a check
    (:meth:`~amber_loc.trackers.range_odometry.RangeOdometryWindow.fit`) each way."""
    runs = {key: _instrumented(use, tracker, robots, steps, seed)
            for key, use in (("kernels", True), ("numpy", False))}
    diff = np.abs(runs["kernels"][0] - runs["numpy"][0]).reshape(steps, -1) if steps \
        else np.zeros((0, 1))
    return {"steps": steps, "max_diff": float(np.nanmax(diff, initial=0.0)),
            "steps_over_1e-6": int((np.nanmax(diff, 1, initial=0.0) > 1e-6).sum()),
            "checks": len(runs["kernels"][1]), "replacements": runs["kernels"][2],
            **{f"check_ms_{key}": float(np.median(r[1])) if r[1] else None
               for key, r in runs.items()}}


def evaluations(policy: str, episodes: int, seed: int) -> dict[str, Any]:
    """``amber evaluate`` rows (``anyamber``, 4 robots) with and without the loops."""
    from agents.evaluate import evaluate
    keys = ("success_rate", "return", "collisions", "rmse_m", "episode_success")
    out = {}
    for key, use in (("kernels", True), ("numpy", False)):
        r = _switched(use, evaluate, policy, ["anyamber"], episodes, [4], "cluttered_lab",
                      seed)["results"][0]
        out[key] = {k: r[k] for k in keys}
    return out


def main(tracker: str = "pgo", robots: int = 8, repeats: int = 3, equal_steps: int = 150,
         eval_episodes: int = 0, seed: int = 1000,
         policy: str = "agents/checkpoints/formation_anyamber_dagger_escape.zip",
         json_path: str | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"tracker": tracker, "robots": robots}
    if repeats:
        out["rates"] = rates(tracker, robots, repeats)
    out["equality"] = equality(tracker, robots, equal_steps)
    if eval_episodes:
        out["evaluate"] = evaluations(policy, eval_episodes, seed)
    if json_path:
        write_json(out, json_path, indent=1)
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracker", default="pgo")
    ap.add_argument("--robots", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--equal-steps", type=int, default=150)
    ap.add_argument("--eval-episodes", type=int, default=0)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--policy", default="agents/checkpoints/formation_anyamber_dagger_escape.zip")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    print(main(a.tracker, a.robots, a.repeats, a.equal_steps, a.eval_episodes, a.seed,
               a.policy, a.json))
