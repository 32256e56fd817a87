"""How a formation's leader and followers see each other under a tracker, step by step.

Runs a policy (an SB3 zip, ``scripted``, or the shipped escape student) with a tracker in the
loop and records, at every step of every episode:

* the leader's command tracking: mean |action - command| of its forward speed and turn rate
  (normalized actions, so fractions of full speed and of full turn rate);
* each follower's *belief error*: the distance between the slot offset in its observation
  (the ``target`` block, from its tracker view) and the one ground truth gives;
* the leader's pose in each follower's view against the truth: its heading error (rad) and
  its position error (m) in the follower's body frame;
* with ``compare`` (a second tracker, ``oracle`` by default), the same seeds rerun under it
  and how far apart the two leaders end (m)::

    python examples/formation_views.py --tracker anyamber --episodes 30 --seed 2000 \\
        --json out/formation_views.json

Prints per follower the median belief error and the medians, mean and 90th percentile of the
leader's heading and position errors, the ranges over episodes of the leader's command
tracking, and the leaders' end gap; the JSON has each episode's figures.
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from amber_env.atomic import write_json
from amber_env.geometry import wrap_angle

DEFAULT = "agents/checkpoints/formation_anyamber_dagger_escape.zip"


def leader_in_views(est: Any, position: np.ndarray, yaw: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Per follower i (N-1,): the error of the leader's heading relative to i's (rad,
    wrapped) and of its position in i's body frame (m), in i's own view of ``est`` against
    the true ``position`` (N, 3) and ``yaw`` (N,)."""
    from amber_loc.problem import to_reference
    true = np.concatenate([np.asarray(position, float)[:, :3], np.asarray(yaw, float)[:, None]],
                          1)
    dyaw, dpos = [], []
    for i in range(1, len(yaw)):
        v = est.poses[est.view_of(i)]  # (N, 4): x, y, z, yaw in i's view
        seen, real = to_reference(v[0], v[i]), to_reference(true[0], true[i])
        dyaw.append(float(wrap_angle(seen[3] - real[3])))
        dpos.append(float(np.linalg.norm(seen[:2] - real[:2])))
    return np.array(dyaw), np.array(dpos)


def episode(runner: Any, env: Any, seed: int) -> dict[str, Any]:
    """One episode: success, the leader's command tracking, per step and follower the
    belief error and the leader's heading and position errors, and the leader's last
    position."""
    from agents.episodes import run_episode, slot_error_split
    u = env.unwrapped
    lead, track, belief, dyaw, dpos = u.possible_agents[0], [], [], [], []
    act0 = runner.act

    def act(obs: dict[str, np.ndarray], k: int) -> dict[str, np.ndarray]:
        a = act0(obs, k)
        r = u.cfg.robot
        track.append([abs(a[lead][0] - u.task.cmd[0] / r.max_speed),
                      abs(a[lead][-1] - u.task.cmd[1] / r.max_yaw_rate)])
        return a

    def on_step(e: Any, obs: dict[str, np.ndarray]) -> None:
        st = u.world.state()
        if len(obs) == u.cfg.num_robots:
            belief.append(slot_error_split(obs, e.truth_observations)[0])
        if getattr(e, "estimate", None) is not None:
            y, p = leader_in_views(e.estimate, st.position, st.yaw)
            dyaw.append(y)
            dpos.append(p)

    runner.act = act
    try:
        success = bool(run_episode(runner, env, seed, on_step)["success"])
    finally:
        runner.act = act0
    t = np.array(track)
    return {"seed": seed, "success": success, "leader_speed_dev": float(t[:, 0].mean()),
            "leader_turn_dev": float(t[:, 1].mean()),
            "belief_error_m": np.array(belief).tolist(),
            "leader_yaw_error_rad": np.array(dyaw).tolist(),
            "leader_position_error_m": np.array(dpos).tolist(),
            "leader_end": u.world.state().position[0, :2].tolist()}


def _per_follower(rows: list[dict[str, Any]], key: str) -> list[dict[str, float]]:
    """Median, mean and 90th percentile of ``|key|`` per follower over every step."""
    x = np.abs(np.concatenate([np.array(r[key]).reshape(-1, len(r[key][0]))
                               for r in rows if r[key]]))
    return [{"follower": i + 1, "median": float(np.median(c)), "mean": float(c.mean()),
             "p90": float(np.percentile(c, 90))} for i, c in enumerate(x.T)]


def summarize(rows: list[dict[str, Any]], other: list[dict[str, Any]] | None
              ) -> dict[str, Any]:
    """The per-follower statistics, the command-tracking ranges and the leaders' end gap."""
    out: dict[str, Any] = {"episodes": len(rows),
                           "success_rate": float(np.mean([r["success"] for r in rows]))}
    for key in ("belief_error_m", "leader_yaw_error_rad", "leader_position_error_m"):
        out[key] = _per_follower(rows, key)
    for key in ("leader_speed_dev", "leader_turn_dev"):
        v = np.array([r[key] for r in rows])
        out[key] = {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max())}
    if other is not None:
        gap = np.array([np.linalg.norm(np.subtract(a["leader_end"], b["leader_end"]))
                        for a, b in zip(rows, other)])
        out["leader_end_gap_m"] = {"min": float(gap.min()), "median": float(np.median(gap)),
                                   "max": float(gap.max())}
        out["compare"] = summarize(other, None)
    return out


def main(policy: str | None = None, tracker: str = "anyamber", episodes: int = 30,
         seed: int = 2000, robots: int = 4, compare: str | None = "oracle",
         max_steps: int | None = None, json_path: str | None = None) -> dict[str, Any]:
    from agents.evaluate import load_policy, make_env
    runner = load_policy(policy or DEFAULT)
    runs = {}
    for spec in [tracker] + ([compare] if compare else []):
        env = make_env(runner, "cluttered_lab", robots, spec, 0, max_steps)
        runs[spec] = [episode(runner, env, s) for s in range(seed, seed + episodes)]
    out = {"policy": str(policy or DEFAULT), "tracker": tracker, "compare": compare,
           "seed": seed, "robots": robots,
           "summary": summarize(runs[tracker], runs[compare] if compare else None),
           "episodes": runs[tracker]}
    if json_path:
        write_json(out, json_path)
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", default=None)
    ap.add_argument("--tracker", default="anyamber")
    ap.add_argument("--compare", default="oracle", help="second tracker ('' for none)")
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--seed", type=int, default=2000)
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    res = main(a.policy, a.tracker, a.episodes, a.seed, a.robots, a.compare or None,
               a.max_steps, a.json)
    s = res["summary"]
    print({k: v for k, v in s.items() if k != "compare"})
