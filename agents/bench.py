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

``envs > 1`` steps that many copies side by side: the plain envs in turn, the wrapped ones
(replicas of one wrapper, one tracker model) in lockstep with their trackers in one batch per
step (:func:`amber_loc.lockstep.step_many`); rates are env steps per second summed over the
copies, copy ``c`` of round ``r`` from ``reset(seed=r * envs + c)``.
"""

from __future__ import annotations

import platform
import time
from typing import Any

import numpy as np

from amber_env import swarm_v0
from amber_env.checked import check_int
from amber_loc.wrappers import LocalizationWrapper

from .episodes import lockstep_copies

__all__ = ["run_loop_bench"]

TARGET_ENV_STEPS = 1500.0


def _rate(envs: list[Any], actions: np.ndarray, seconds: float | None, seed: int
          ) -> tuple[float, int]:
    """(env steps per second summed over ``envs``, steps) over ``seconds`` (resetting at
    episode ends), or over one episode of every env (copy ``c`` from ``reset(seed=seed *
    len(envs) + c)``) with ``seconds=None``. Wrapped envs step together
    (:func:`~amber_loc.lockstep.step_many`: their trackers in one batch), plain ones in turn."""
    from amber_loc.lockstep import step_many
    for c, env in enumerate(envs):
        env.reset(seed=seed * len(envs) + c)
    agents = list(envs[0].possible_agents)
    wrapped = isinstance(envs[0], LocalizationWrapper)
    steps, t0 = 0, time.perf_counter()
    while (any(e.agents for e in envs) if seconds is None
           else time.perf_counter() - t0 < seconds):
        if seconds is not None:
            for env in envs:
                if not env.agents:
                    env.reset()
        live = [e for e in envs if e.agents]
        act = {a: actions[steps // len(envs) % len(actions), i] for i, a in enumerate(agents)}
        if wrapped:
            step_many(live, [act] * len(live))
        else:
            for env in live:
                env.step(act)
        steps += len(live)
    return steps / (time.perf_counter() - t0), steps


def _systems(robots: int, tracker: str, scenario: str, envs: int
             ) -> tuple[list[Any], list[LocalizationWrapper]]:
    """``envs`` plain envs and ``envs`` wrapped ones (replicas of the first: one model)."""
    from .evaluate import parse_tracker
    name, kw = parse_tracker(tracker)  # a spec of `amber evaluate`: "pgo:start_hypotheses=1"
    plain = [swarm_v0.parallel_env(scenario, num_robots=robots) for _ in range(envs)]
    first = LocalizationWrapper(swarm_v0.parallel_env(scenario, num_robots=robots), name,
                                seed=0, **kw)
    return plain, lockstep_copies(first, envs)


def run_loop_bench(robots: int = 8, tracker: str = "pgo", seconds: float | None = None,
                   repeats: int = 3, scenario: str = "cluttered_lab", envs: int = 1
                   ) -> dict[str, Any]:
    """Median env steps/s of the plain and the wrapped env(s); see the module docstring."""
    if seconds is not None and not seconds > 0:
        raise ValueError(f"seconds={seconds!r} must be > 0, or None for whole episodes")
    check_int("repeats", repeats, 1, what="timed rounds per system")
    check_int("envs", envs, 1, what="envs stepped side by side")
    import torch
    torch.set_num_threads(1)
    plain, wrapped = _systems(robots, tracker, scenario, envs)
    dim = plain[0].action_space(plain[0].possible_agents[0]).shape[0]
    actions = np.random.default_rng(0).uniform(-1, 1, (256, robots, dim)).astype(np.float32)
    rates: dict[str, list[float]] = {"plain": [], "wrapped": []}
    steps: dict[str, list[int]] = {"plain": [], "wrapped": []}
    for r in range(repeats):
        for system, env in (("plain", plain), ("wrapped", wrapped)):
            rate, n = _rate(env, actions, seconds, r)
            rates[system].append(rate)
            steps[system].append(n)
    med = {k: float(np.median(v)) for k, v in rates.items()}
    return {"scenario": scenario, "robots": robots, "tracker": tracker, "envs": envs,
            "tracker_options": wrapped[0].tracker_options, "seconds": seconds,
            "round": "episode" if seconds is None else "timed", "repeats": repeats,
            "machine": platform.processor() or platform.machine(),
            "results": [{"system": k, "env_steps_per_s": med[k],
                         "agent_steps_per_s": med[k] * robots, "rounds": rates[k],
                         "steps": steps[k]}
                        for k in ("plain", "wrapped")],
            "ratio_wrapped_over_plain": med["wrapped"] / med["plain"],
            "target_env_steps_per_s": TARGET_ENV_STEPS,
            "target_met": med["wrapped"] >= TARGET_ENV_STEPS}
