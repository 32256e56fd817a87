"""``amber bench loop``: env + :class:`~amber_loc.wrappers.LocalizationWrapper` steps/s.

The plain env (ground-truth observations) and the wrapped env (tracker in the loop, every
robot's observation rebuilt from its own view) step with the same random actions in the same
process, interleaved over ``repeats`` rounds of ``seconds`` each; medians are reported with the
ratio wrapped / plain. Target: 1,500 env steps/s (12,000 agent steps/s) at 8 robots with PGO.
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


def _rate(env: Any, actions: np.ndarray, seconds: float | None, seed: int) -> float:
    """Env steps per second over ``seconds`` (resetting at episode ends), or over the one
    episode from ``reset(seed=seed)`` with ``seconds=None``."""
    env.reset(seed=seed)
    agents = list(env.possible_agents)
    steps, t0 = 0, time.perf_counter()
    while (env.agents if seconds is None else time.perf_counter() - t0 < seconds):
        if not env.agents:
            env.reset()
        env.step({a: actions[steps % len(actions), i] for i, a in enumerate(agents)})
        steps += 1
    return steps / (time.perf_counter() - t0)


def run_loop_bench(robots: int = 8, tracker: str = "pgo", seconds: float = 3.0,
                   repeats: int = 3, scenario: str = "cluttered_lab") -> dict[str, Any]:
    """Median env steps/s of the plain and the wrapped env; see the module docstring."""
    import torch
    torch.set_num_threads(1)
    plain = swarm_v0.parallel_env(scenario, num_robots=robots)
    wrapped = LocalizationWrapper(swarm_v0.parallel_env(scenario, num_robots=robots), tracker,
                                  seed=0)
    dim = plain.action_space(plain.possible_agents[0]).shape[0]
    actions = np.random.default_rng(0).uniform(-1, 1, (256, robots, dim)).astype(np.float32)
    rates: dict[str, list[float]] = {"plain": [], "wrapped": []}
    for r in range(repeats):
        rates["plain"].append(_rate(plain, actions, seconds, r))
        rates["wrapped"].append(_rate(wrapped, actions, seconds, r))
    med = {k: float(np.median(v)) for k, v in rates.items()}
    return {"scenario": scenario, "robots": robots, "tracker": tracker, "seconds": seconds,
            "repeats": repeats, "machine": platform.processor() or platform.machine(),
            "results": [{"system": k, "env_steps_per_s": med[k],
                         "agent_steps_per_s": med[k] * robots, "rounds": rates[k]}
                        for k in ("plain", "wrapped")],
            "ratio_wrapped_over_plain": med["wrapped"] / med["plain"],
            "target_env_steps_per_s": TARGET_ENV_STEPS,
            "target_met": med["wrapped"] >= TARGET_ENV_STEPS}
