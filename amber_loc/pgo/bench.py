"""Benchmark: :func:`~amber_loc.pgo.solver.solve_pgo` against ``scipy.optimize.least_squares``.

Problems (:func:`~amber_loc.pgo.synthetic.make_range_problems`): M robots with 2 tags each at body
offsets, 8 anchors; every tag-tag range between robots and every tag-anchor range (noise
0.05 m); one pose prior per robot (truth + N(0, 0.3 m) per axis, N(0, 0.1 rad) yaw, used with
those sigmas) which is also the initial estimate. With anchors every robot is observable, so no
robot is fixed. For 16 robots: 64 variables, 480 + 256 ranges and 64 prior rows.

* amber: one batched :func:`solve_pgo` call per repeat on B problems, ``iterations`` LM
  iterations (all convergence tests off, so every problem runs them all unless a step is exactly
  zero), covariances included. Timed: the call; not timed: building the factors.
* scipy: the same problems one at a time, ``least_squares(method="lm")`` (MINPACK ``lmder``) on
  the NumPy residual of :mod:`amber_loc.pgo.reference` with its analytic Jacobian, float64.
  ``max_nfev = iterations + 1``: the initial evaluation plus one per trial step, i.e. the same
  number of trial steps as amber's iterations; ftol = xtol = gtol = 1e-15 so that the cap ends
  the run. Timed: the ``least_squares`` calls; not timed: building the NumPy problems.

``ms_per_problem`` is the median over ``repeats`` of (wall time / B). ``threads`` sets torch's
intra-op threads for the run (restored afterwards; None leaves them): 1 by default, because
the benchmark box is shared and small, and MINPACK is single-threaded too.
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np
import torch

from .reference import NumpyProblem
from .solver import LMOptions, solve_pgo
from .synthetic import make_range_problems

__all__ = ["run_pgo_bench", "TARGETS", "TARGET_ROBOTS"]

TARGETS = {"batch1_ms": 3.0, "batch64_ms_per_problem": 1.0, "speedup_at_batch64": 5.0}
TARGET_ROBOTS = 16

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def _time_amber(prob: Any, options: LMOptions, repeats: int) -> tuple[list[float], Any]:
    solve_pgo(prob.x0, prob.factors, prob.fixed, options)  # warm-up
    times, result = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        result = solve_pgo(prob.x0, prob.factors, prob.fixed, options)
        times.append(time.perf_counter() - t0)
    return times, result


def _time_scipy(problems: list[NumpyProblem], iterations: int, repeats: int
                ) -> tuple[list[float], list[float]]:
    times, costs = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        costs = [p.solve("lm", analytic_jacobian=True, max_nfev=iterations + 1).cost
                 for p in problems]
        times.append(time.perf_counter() - t0)
    return times, costs


def run_pgo_bench(robots: tuple[int, ...] = (4, 8, 12, 16), batches: tuple[int, ...] = (1, 64),
                  iterations: int = 10, repeats: int = 5, seed: int = 0,
                  dtype: str = "float32", threads: int | None = 1) -> dict[str, Any]:
    """Time both solvers on every (robots, batch) and return a JSON-able report.

    Returns ``{"results": [{"solver", "robots", "batch", "ms_per_problem", "final_cost",
    "iterations"}, ...], "ratios": [{"robots", "batch", "scipy_over_amber"}, ...] (largest batch
    only), "targets": {...}, "config": {...}}``; ``final_cost`` is the mean final cost over the
    batch and ``iterations`` amber's mean iteration count (scipy: mean nfev - 1).
    """
    if dtype not in _DTYPES:
        raise ValueError(f"dtype is {dtype!r}; expected one of {sorted(_DTYPES)}")
    if iterations < 1 or repeats < 1 or not robots or not batches:
        raise ValueError("need iterations >= 1, repeats >= 1 and non-empty robots and batches")
    old_threads = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        results = _run(robots, batches, iterations, repeats, seed, _DTYPES[dtype])
    finally:
        torch.set_num_threads(old_threads)
    top = max(batches)
    ratios = []
    for m in robots:
        a = _find(results, "amber", m, top)
        s = _find(results, "scipy", m, top)
        ratios.append({"robots": m, "batch": top,
                       "scipy_over_amber": s["ms_per_problem"] / a["ms_per_problem"]})
    return {"results": results, "ratios": ratios, "targets": _targets(results, ratios),
            "config": {"iterations": iterations, "repeats": repeats, "seed": seed,
                       "dtype": dtype, "threads": threads if threads is not None
                       else old_threads, "torch": torch.__version__}}


def _run(robots: tuple[int, ...], batches: tuple[int, ...], iterations: int, repeats: int,
         seed: int, dt: torch.dtype) -> list[dict[str, Any]]:
    options = LMOptions(max_iterations=iterations, tol=0.0, step_tol=0.0, grad_tol=0.0)
    results: list[dict[str, Any]] = []
    for m in robots:
        for b in batches:
            prob = make_range_problems(b, m, seed=seed + 1000 * m + b, dtype=dt)
            times, res = _time_amber(prob, options, repeats)
            results.append({"solver": "amber", "robots": m, "batch": b,
                            "ms_per_problem": 1e3 * statistics.median(times) / b,
                            "final_cost": float(res.cost.double().mean()),
                            "iterations": float(res.iterations.double().mean())})
            nps = [NumpyProblem.from_factors(prob.factors, k, prob.x0, prob.fixed)
                   for k in range(b)]
            stimes, costs = _time_scipy(nps, iterations, repeats)
            results.append({"solver": "scipy", "robots": m, "batch": b,
                            "ms_per_problem": 1e3 * statistics.median(stimes) / b,
                            "final_cost": float(np.mean(costs)),
                            "iterations": float(iterations)})
    return results


def _find(results: list[dict[str, Any]], solver: str, m: int, b: int) -> dict[str, Any]:
    return next(r for r in results if r["solver"] == solver and r["robots"] == m
                and r["batch"] == b)


def _targets(results: list[dict[str, Any]], ratios: list[dict[str, Any]]) -> dict[str, Any]:
    """Whether each target is met (None where the run lacks that configuration)."""
    m = TARGET_ROBOTS
    out: dict[str, Any] = {"spec": {**TARGETS, "robots": m}}
    have = {(r["solver"], r["robots"], r["batch"]) for r in results}
    out["batch1_met"] = (_find(results, "amber", m, 1)["ms_per_problem"] <= TARGETS["batch1_ms"]
                         if ("amber", m, 1) in have else None)
    out["batch64_met"] = (_find(results, "amber", m, 64)["ms_per_problem"]
                          <= TARGETS["batch64_ms_per_problem"] if ("amber", m, 64) in have
                          else None)
    speed = [r for r in ratios if r["robots"] == m and r["batch"] == 64]
    out["speedup_met"] = (speed[0]["scipy_over_amber"] >= TARGETS["speedup_at_batch64"]
                          if speed else None)
    return out
