"""``amber bench env``: env throughput with all sensors on, against PettingZoo MPE in one run.

Each system is stepped with pre-drawn random actions for ``seconds`` per round; rounds of all
systems are interleaved ``repeats`` times and the median rate is reported, so that machine
noise hits every system alike. Ratios compare agent-steps/s measured in the same process.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["run_env_bench", "amber_stepper", "mpe2_stepper"]

Stepper = Callable[[], int]  # one call = one env step, returns the number of agents stepped


def amber_stepper(robots: int, tags: int = 2, anchors: int = 8, seed: int = 0) -> Stepper:
    """Open field with boxes, UWB (tag-tag + tag-anchor), camera and odometry all on."""
    from . import swarm_v0
    env = swarm_v0.parallel_env("open_field", num_robots=robots, tags_per_robot=tags,
                                num_anchors=anchors, task="navigation", max_steps=10**7)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    dim = env.action_space(env.possible_agents[0]).shape[0]
    acts = [{a: rng.uniform(-1, 1, dim).astype(np.float32) for a in env.possible_agents}
            for _ in range(64)]
    k = [0]

    def step() -> int:
        if not env.agents:
            env.reset()
        env.step(acts[k[0] % 64])
        k[0] += 1
        return robots
    return step


def mpe2_stepper(n: int, seed: int = 0) -> Stepper:
    """PettingZoo MPE ``simple_spread_v3`` with N agents, continuous actions (mpe2 < 1.2, as
    pinned by the 'bench' extra; 1.2 renamed it ``simple_spread_v4`` with other defaults)."""
    try:
        from mpe2 import simple_spread_v3
    except ImportError as e:
        raise ImportError("amber bench env compares against mpe2's simple_spread_v3, which "
                          "mpe2 1.2 removed: pip install 'mpe2>=1.0,<1.2'") from e
    env = simple_spread_v3.parallel_env(N=n, max_cycles=10**7, continuous_actions=True)
    env.reset(seed=seed)
    for a in env.possible_agents:
        env.action_space(a).seed(seed)
    acts = [{a: env.action_space(a).sample() for a in env.possible_agents} for _ in range(64)]
    k = [0]

    def step() -> int:
        env.step(acts[k[0] % 64])
        k[0] += 1
        return n
    return step


def _rate(step: Stepper, seconds: float) -> float:
    for _ in range(3):
        step()  # warm caches
    n_agent_steps, t0 = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - t0) < seconds:
        n_agent_steps += step()
    return n_agent_steps / elapsed


def run_env_bench(robots: tuple[int, ...] = (4, 8, 16), mpe_agents: tuple[int, ...] = (3, 10),
                  seconds: float = 2.0, repeats: int = 5) -> dict[str, Any]:
    """Median agent-steps/s of every system over interleaved rounds, plus the ratios."""
    systems: dict[tuple[str, int], Stepper] = {("amber", n): amber_stepper(n) for n in robots}
    try:
        systems.update({("mpe2", n): mpe2_stepper(n) for n in mpe_agents})
    except ImportError:
        mpe_agents = ()  # mpe2 missing: report amber alone (install the 'bench' extra)
    rates: dict[tuple[str, int], list[float]] = {key: [] for key in systems}
    for _ in range(repeats):
        for key, step in systems.items():
            rates[key].append(_rate(step, seconds))
    results = [{"system": s, "robots": n, "batch": 1,
                "agent_steps_per_s": float(np.median(r)),
                "rounds": [round(x, 1) for x in r]} for (s, n), r in rates.items()]
    out: dict[str, Any] = {"results": results, "seconds_per_round": seconds, "repeats": repeats}
    med = {key: float(np.median(r)) for key, r in rates.items()}
    if ("amber", 16) in med and ("mpe2", 10) in med:
        ratio = med[("amber", 16)] / med[("mpe2", 10)]
        out["ratio_amber16_over_mpe2_10"] = ratio
        out["targets"] = {"ratio_amber16_over_mpe2_10>=3": ratio >= 3.0,
                          "amber16_agent_steps_per_s>=15000": med[("amber", 16)] >= 15000}
    return out
