"""``amber bench loop``: env + :class:`~amber_loc.wrappers.LocalizationWrapper` steps/s.

The plain env (ground-truth observations) and the wrapped env (tracker in the loop, every
robot's observation rebuilt from its own view) step with the same random actions in the same
process, interleaved over ``repeats`` rounds; medians are reported with the ratio wrapped /
plain. Target: 1,500 env steps/s (12,000 agent steps/s) at 8 robots with PGO. ``tracker`` is a
spec as ``amber evaluate --trackers`` takes one (``"pgo:start_hypotheses=1"``).

A round is one whole episode from ``reset(seed=round)`` (the default, ``seconds=None``), or
``seconds`` of stepping from a reset (resetting at episode ends). Whole episodes are the rate a
training or an evaluation sees: the trackers' start-up work (the start hypotheses of
single-tag views run six trackers for an episode's first 30 frames) weighs as it does there;
short timed rounds never leave an episode's first frames and so measure the start-up alone
(session 24, 8 robots, PGO: 6.0 env steps/s over 3-s rounds against 23.0 over whole
episodes; AnyAmber 3.8 against 14.3).
"""

from __future__ import annotations

import platform
import time
from typing import Any

import numpy as np

from amber_env import swarm_v0
from amber_loc.wrappers import LocalizationWrapper

__all__ = ["run_loop_bench"]

TARGET_ENV_STEPS = 1500.0


def _rate(env: Any, actions: np.ndarray, seconds: float | None, seed: int
          ) -> tuple[float, int]:
    """(env steps per second, steps) over ``seconds`` (resetting at episode ends), or over the
    one episode from ``reset(seed=seed)`` with ``seconds=None``."""
    env.reset(seed=seed)
    agents = list(env.possible_agents)
    steps, t0 = 0, time.perf_counter()
    while (env.agents if seconds is None else time.perf_counter() - t0 < seconds):
        if not env.agents:
            env.reset()
        env.step({a: actions[steps % len(actions), i] for i, a in enumerate(agents)})
        steps += 1
    return steps / (time.perf_counter() - t0), steps


def run_loop_bench(robots: int = 8, tracker: str = "pgo", seconds: float | None = None,
                   repeats: int = 3, scenario: str = "cluttered_lab") -> dict[str, Any]:
    """Median env steps/s of the plain and the wrapped env; see the module docstring."""
    if seconds is not None and not seconds > 0:
        raise ValueError(f"seconds={seconds!r} must be > 0, or None for whole episodes")
    if repeats < 1:
        raise ValueError(f"repeats={repeats!r} must be >= 1")
    import torch

    from .evaluate import parse_tracker
    torch.set_num_threads(1)
    name, kw = parse_tracker(tracker)  # a spec of `amber evaluate`: "pgo:start_hypotheses=1"
    plain = swarm_v0.parallel_env(scenario, num_robots=robots)
    wrapped = LocalizationWrapper(swarm_v0.parallel_env(scenario, num_robots=robots), name,
                                  seed=0, **kw)
    dim = plain.action_space(plain.possible_agents[0]).shape[0]
    actions = np.random.default_rng(0).uniform(-1, 1, (256, robots, dim)).astype(np.float32)
    rates: dict[str, list[float]] = {"plain": [], "wrapped": []}
    steps: dict[str, list[int]] = {"plain": [], "wrapped": []}
    for r in range(repeats):
        for system, env in (("plain", plain), ("wrapped", wrapped)):
            rate, n = _rate(env, actions, seconds, r)
            rates[system].append(rate)
            steps[system].append(n)
    med = {k: float(np.median(v)) for k, v in rates.items()}
    return {"scenario": scenario, "robots": robots, "tracker": tracker,
            "tracker_options": wrapped.tracker_options, "seconds": seconds,
            "round": "episode" if seconds is None else "timed", "repeats": repeats,
            "machine": platform.processor() or platform.machine(),
            "results": [{"system": k, "env_steps_per_s": med[k],
                         "agent_steps_per_s": med[k] * robots, "rounds": rates[k],
                         "steps": steps[k]}
                        for k in ("plain", "wrapped")],
            "ratio_wrapped_over_plain": med["wrapped"] / med["plain"],
            "target_env_steps_per_s": TARGET_ENV_STEPS,
            "target_met": med["wrapped"] >= TARGET_ENV_STEPS}
