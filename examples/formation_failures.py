"""Why formation episodes fail: slots no robot can stand on at the step success is read.

Runs a policy (an SB3 zip, ``scripted``, or the shipped default) with a tracker in the loop
(``oracle`` by default) and, at the last step of every episode, where the success flag is read
(mean follower slot error below ``task.tolerance``), measures each follower slot's *floor*: how
far the slot lies inside a box or a wall, each inflated by the robot radius, i.e. the least
error any robot could have there (0 for a free slot; the depth of the deepest obstacle, a lower
bound where obstacles overlap). An episode is *unwinnable* when the followers' mean floor alone
reaches the tolerance, and *blocked* when any slot has a floor > 0. A failure is *pinned*
when a follower with a free slot ends more than 0.5 m from it, within 0.1 m of a box or wall
(held against an obstacle between it and its slot). Each episode also splits the followers'
final slot error into what the tracker puts there and what the controller leaves
(:func:`agents.episodes.slot_error_split`): *belief error*, how far the slot offset in a follower's
observation (the ``target`` block, from its tracker view) lies from the one ground truth
gives, and *believed offset*, how far the follower still is from its slot as it believes
(the controller's lag). The true error is at most their sum::

    python examples/formation_failures.py --policy agents/checkpoints/formation_oracle.zip \\
        --episodes 100 --seed 1000 --json out/formation_failures.json

Prints the success rate, the share of episodes blocked and unwinnable, how many failures
were blocked, unwinnable and pinned, and the mean belief error and believed offset over won
and lost episodes; the JSON has every episode's success, final mean error, floor, belief
error and believed offset, and whether it ended pinned.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from amber_env.atomic import write_json


def _depth(env: Any, points: np.ndarray) -> np.ndarray:
    """(P,) how deep each point (P, 2) lies inside a box or wall inflated by the robot radius
    (m; negative: its clearance, the gap a robot centred there leaves to the nearest one)."""
    u = env.unwrapped
    r = u.cfg.robot.radius
    xmin, ymin, xmax, ymax = u.world.bounds
    depth = np.stack([xmin + r - points[:, 0], points[:, 0] - (xmax - r),
                      ymin + r - points[:, 1], points[:, 1] - (ymax - r)]).max(0)
    boxes = u.world.boxes
    if len(boxes):
        q = np.abs(boxes.to_local(points)) - boxes.half[None]  # (P, B, 2)
        signed = np.hypot(np.maximum(q[..., 0], 0.0), np.maximum(q[..., 1], 0.0)) \
            + np.minimum(q.max(-1), 0.0)
        depth = np.maximum(depth, (r - signed).max(1))
    return depth


def slot_floor(env: Any) -> tuple[np.ndarray, np.ndarray]:
    """Per follower (N-1,), for the env's current state: how deep its slot lies inside a box
    or wall inflated by the robot radius (m; 0 when a robot could stand on it), and its
    distance to the slot (the task's slot error)."""
    state = env.unwrapped.world.state()
    slots = env.unwrapped.task.slot_world(state.position, state.yaw)[1:]
    err = np.linalg.norm(state.position[1:, :2] - slots, axis=1)
    return np.maximum(_depth(env, slots), 0.0), err


PINNED_ERROR_M, PINNED_GAP_M = 0.5, 0.1


def pinned(env: Any, floor: np.ndarray, err: np.ndarray) -> np.ndarray:
    """(N-1,) bool: followers whose slot is free (floor 0) but who end more than
    ``PINNED_ERROR_M`` from it, within ``PINNED_GAP_M`` of a box or wall (held against an
    obstacle between them and the slot: what ``scripted:escape=RAD`` frees)."""
    gap = -_depth(env, env.unwrapped.world.state().position[1:, :2])
    return (floor == 0.0) & (err > PINNED_ERROR_M) & (gap < PINNED_GAP_M)


def run(runner: Any, env: Any, seed: int) -> dict[str, Any]:
    """One episode (:func:`agents.episodes.run_episode`): success, the final mean slot error
    and floor, whether a follower ends pinned (:func:`pinned`) and the final mean belief
    error and believed offset (:func:`agents.episodes.slot_error_split`)."""
    from agents.episodes import run_episode, slot_error_split
    last: dict[str, Any] = {}
    success = bool(run_episode(runner, env, seed,
                               lambda e, obs: last.update(obs=obs))["success"])
    belief, believed = slot_error_split(last["obs"], env.truth_observations)
    floor, err = slot_floor(env)
    return {"seed": seed, "success": success, "mean_error_m": float(err.mean()),
            "mean_floor_m": float(floor.mean()), "max_floor_m": float(floor.max()),
            "pinned": bool(pinned(env, floor, err).any()),
            "belief_error_m": float(belief.mean()), "believed_offset_m": float(believed.mean())}


def _split_means(rows: list[dict[str, Any]], won: np.ndarray) -> dict[str, float | None]:
    """Mean belief error and believed offset over won and over lost episodes (None where
    there are none, or the rows lack them)."""
    out: dict[str, float | None] = {}
    for key in ("belief_error_m", "believed_offset_m"):
        v = np.array([r.get(key, np.nan) for r in rows], float)
        for tag, sel in (("won", won), ("lost", ~won)):
            out[f"{tag}_{key}"] = float(np.nanmean(v[sel])) if np.isfinite(v[sel]).any() else None
    return out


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
            "failures_pinned": int((~won & np.array([r.get("pinned", False) for r in rows],
                                                     bool)).sum()),
            "upper_bound_success": float(1.0 - lost.mean()), **_split_means(rows, won)}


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
