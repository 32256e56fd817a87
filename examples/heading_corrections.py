"""Every heading a tracker's classical steps set in the control loop, judged against the truth.

Runs the scripted formation controller with a tracker in the loop (anchor-free
``cluttered_lab``, 4 robots, episode seeds ``seed ..``) and records each heading that the
motion-heading fit (``_check_headings``) or the bearing re-vote (``_vote_uncertain_yaws``) gives a
robot in some view: its error against the truth before and after. A correction is *helpful* when
it lowers the error by more than 20 deg, *harmful* when it raises it by more than 20 deg; counts
are split by step (frames 1-50, the start, and later) and by whether the heading was confident
(variance at most 0.25 rad^2). Task success per episode is printed beside them. This reads the
tracker's private steps (a diagnostic, not an API)::

    python examples/heading_corrections.py --episodes 20 --seed 3000 \\
        --tracker "anyamber:heading_fit_misfit=0.25:revote_frames=3"
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np

from amber_env.atomic import write_json

STEPS = ("_check_headings", "_vote_uncertain_yaws")


def _watch(env: Any, log: list[dict[str, Any]], clock: dict[str, int]) -> None:
    """Wrap the tracker's ``_fresh_heading`` to log every heading it sets (and its caller)."""
    from amber_env.geometry import wrap_angle
    from amber_loc.trackers.oracle import truth_in_views
    tracker = env.tracker
    fresh = tracker._fresh_heading

    def logged(v: int, robots: Any, yaw: Any) -> None:
        caller = sys._getframe(1).f_code.co_name
        gt = env.unwrapped.ground_truth()
        true = truth_in_views(np.column_stack([gt.position, gt.yaw]), tracker.refs)[v]
        js = np.atleast_1d(robots)
        for j, y in zip(js, np.broadcast_to(np.atleast_1d(yaw), js.shape)):
            log.append({"step": caller, "t": clock["t"], "view": int(v), "robot": int(j),
                        "confident": bool(tracker.cov[v][j, 3, 3] <= 0.25),
                        "before_deg": float(np.degrees(abs(wrap_angle(tracker.poses[v][j, 3]
                                                                      - true[j, 3])))),
                        "after_deg": float(np.degrees(abs(wrap_angle(y - true[j, 3]))))})
        fresh(v, robots, yaw)

    tracker._fresh_heading = logged


def summarize(log: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Counts per (step, confident, late): n, helpful, harmful."""
    rows = []
    for step in STEPS:
        for confident in (False, True):
            for late in (False, True):
                sel = [e for e in log if e["step"] == step and e["confident"] == confident
                       and (e["t"] > 50) == late and e["t"] > 0]
                d = np.array([e["after_deg"] - e["before_deg"] for e in sel])
                rows.append({"step": step, "confident": confident, "frames": "51-" if late
                             else "1-50", "n": len(sel), "helpful": int((d < -20).sum()),
                             "harmful": int((d > 20).sum())})
    return rows


def main(episodes: int = 20, seed: int = 3000, tracker: str = "anyamber", robots: int = 4,
         steps: int | None = None, json_path: str | None = None) -> dict[str, Any]:
    from agents.evaluate import load_policy, make_env, run_episode
    runner = load_policy("scripted")
    env = make_env(runner, "cluttered_lab", robots, tracker, seed, steps)
    log: list[dict[str, Any]] = []
    clock = {"t": 0}
    _watch(env, log, clock)
    success = []
    for e in range(episodes):
        clock["t"] = 0
        r = run_episode(runner, env, seed + e,
                        lambda _w, _obs: clock.__setitem__("t", clock["t"] + 1))
        success.append(int(r["success"]))
        print(f"seed {seed + e}: success {success[-1]}", flush=True)
    out = {"tracker": tracker, "seed": seed, "episodes": episodes, "success": success,
           "counts": summarize(log)}
    for r in out["counts"]:
        if r["n"]:
            print(f"{r['step']:22s} {'confident' if r['confident'] else 'unsure':9s} frames "
                  f"{r['frames']:5s} n={r['n']:4d} helpful={r['helpful']:4d} "
                  f"harmful={r['harmful']:4d}")
    if json_path:
        write_json(out, json_path, indent=1)
    return out


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=3000)
    p.add_argument("--tracker", default="anyamber")
    p.add_argument("--robots", type=int, default=4)
    p.add_argument("--json", dest="json_path")
    main(**vars(p.parse_args()))
