"""Why formation episodes fail: slots no robot can stand on at the step success is read.

Runs a policy (an SB3 zip, ``scripted``, or the shipped default) with a tracker in the loop
(``oracle`` by default) and, at the last step of every episode, where the success flag is read
(mean follower slot error below ``task.tolerance``), measures each follower slot's *floor*: how
far the slot lies inside a box or a wall, each inflated by the robot radius, i.e. the least
error any robot could have there (0 for a free slot; the depth of the deepest obstacle, a lower
bound where obstacles overlap). An episode is *unwinnable* when the followers' mean floor alone
reaches the tolerance, and *blocked* when any slot has a floor > 0::

    python examples/formation_failures.py --policy agents/checkpoints/formation_oracle.zip \\
        --episodes 100 --seed 1000 --json out/formation_failures.json

Prints the success rate, the share of episodes blocked and unwinnable, and how many failures
were blocked; the JSON has every episode's success, final mean error and floor.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from amber_env.atomic import write_json


def slot_floor(env: Any) -> tuple[np.ndarray, np.ndarray]:
    """Per follower (N-1,), for the env's current state: how deep its slot lies inside a box
    or wall inflated by the robot radius (m; 0 when a robot could stand on it), and its
    distance to the slot (the task's slot error)."""
    u = env.unwrapped
    state = u.world.state()
    slots = u.task.slot_world(state.position, state.yaw)[1:]
    r = u.cfg.robot.radius
    xmin, ymin, xmax, ymax = u.world.bounds
    wall = np.stack([xmin + r - slots[:, 0], slots[:, 0] - (xmax - r),
                     ymin + r - slots[:, 1], slots[:, 1] - (ymax - r)]).max(0)
    pen = np.zeros(len(slots))
    boxes = u.world.boxes
    if len(boxes):
        q = np.abs(boxes.to_local(slots)) - boxes.half[None]  # (S, B, 2)
        signed = np.hypot(np.maximum(q[..., 0], 0.0), np.maximum(q[..., 1], 0.0)) \
            + np.minimum(q.max(-1), 0.0)
        pen = (r - signed).max(1)
    err = np.linalg.norm(state.position[1:, :2] - slots, axis=1)
    return np.maximum(np.maximum(pen, wall), 0.0), err


def run(runner: Any, env: Any, seed: int) -> dict[str, Any]:
    """One episode from ``reset(seed=seed)`` (:func:`agents.episodes.run_episode`): success,
    the final mean slot error and floor."""
    from agents.episodes import run_episode
    success = run_episode(runner, env, seed)["success"]
    floor, err = slot_floor(env)
    return {"seed": seed, "success": bool(success), "mean_error_m": float(err.mean()),
            "mean_floor_m": float(floor.mean()), "max_floor_m": float(floor.max())}


def summarize(rows: list[dict[str, Any]], tolerance: float) -> dict[str, Any]:
    """Shares of episodes won, blocked (a slot with floor > 0) and unwinnable (mean floor
    >= ``tolerance``), and of the failures, how many were blocked."""
    won = np.array([r["success"] for r in rows], bool)
    blocked = np.array([r["max_floor_m"] > 0.0 for r in rows], bool)
    lost = np.array([r["mean_floor_m"] >= tolerance for r in rows], bool)
    return {"episodes": len(rows), "success_rate": float(won.mean()),
            "blocked": float(blocked.mean()), "unwinnable": float(lost.mean()),
            "failures": int((~won).sum()), "failures_blocked": int((~won & blocked).sum()),
            "failures_unwinnable": int((~won & lost).sum()),
            "upper_bound_success": float(1.0 - lost.mean())}


def main(policy: str | None = None, tracker: str = "oracle", episodes: int = 100,
         seed: int = 1000, robots: int = 4, scenario: str = "cluttered_lab",
         max_steps: int | None = None, json_path: str | None = None) -> dict[str, Any]:
    from agents.evaluate import DEFAULT_POLICY, load_policy, make_env
    runner = load_policy(policy or DEFAULT_POLICY)
    env = make_env(runner, scenario, robots, tracker, 0, max_steps)  # as `amber evaluate` does
    if not hasattr(env.unwrapped.task, "slot_world"):
        raise ValueError(f"scenario={scenario!r} runs task "
                         f"{type(env.unwrapped.task).__name__}; slot floors need a formation "
                         "task (e.g. cluttered_lab, anchored_lab)")
    rows = [run(runner, env, s) for s in range(seed, seed + episodes)]
    out = {"policy": str(policy or DEFAULT_POLICY), "tracker": tracker, "scenario": scenario,
           "robots": robots, "seed": seed,
           "summary": summarize(rows, env.unwrapped.cfg.task.tolerance), "episodes": rows}
    if json_path:
        write_json(out, json_path, indent=1)
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default=None)
    ap.add_argument("--tracker", default="oracle")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--scenario", default="cluttered_lab")
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    res = main(a.policy, a.tracker, a.episodes, a.seed, a.robots, a.scenario, a.max_steps,
               a.json)
    print(res["summary"])
