"""Position and heading errors of the trackers on control-loop episodes (the anchored lab).

Records ``episodes`` episodes of the shipped oracle formation policy driving on ground truth,
then replays every tracker on the same frames and prints, over all robot-frames, the median
and 90th percentile of the x-y position error and of the heading error, and the fraction of
headings more than 30 degrees off: what a controller that steers by its own heading feels;
and the median error of each follower's position in the leader's frame (estimated leader pose
versus true), what the formation controller acts on. Every tracker gets the range bias the
localization wrapper calibrates. ``anyamber`` is the default tracker (GRU-vetted raw ranges,
EGAT fused with the motion prior in this map-frame scene), ``anyamber-egat-prior`` takes EGAT's
output as RPGO's prior (the paper's), ``anyamber-filtered`` the paper's filtered ranges,
``anyamber-all-egat`` the filtered one taking EGAT's output on every coordinate
(``egat_observed_only=False``, EGAT prior).

    python examples/loop_headings.py --episodes 4
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

import numpy as np
import torch


def record(episodes: int, steps: int, scenario: str, seed: int) -> list[tuple[list, list]]:
    """(frames, truths) per episode of the oracle policy (episode i uses seed + i)."""
    from agents.evaluate import load_policy, make_env
    runner = load_policy("agents/checkpoints/formation_oracle.zip")
    out = []
    for e in range(episodes):
        env = make_env(runner, scenario, 4, "oracle", seed, steps)
        obs, _ = env.reset(seed=seed + e)
        u = env.unwrapped
        frames, truths = [u.measurements()], [u.ground_truth()]
        while env.agents:
            obs, *_ = env.step(runner.act(obs, u.k))
            frames.append(u.measurements())
            truths.append(u.ground_truth())
        out.append((frames, truths))
    return out


def trackers(bias: float = 0.0) -> dict[str, Callable[[], Any]]:
    """The replayed trackers, all with the range ``bias`` the localization wrapper would give
    them (its calibration, :func:`amber_loc.wrappers.calibrate_range_bias`)."""
    from amber_loc.trackers import PGOOptions, PGOTracker
    from amber_loc.trackers.anyamber import AnyAmberOptions, AnyAmberTracker
    pgo = PGOOptions(bias=bias)
    return {
        "pgo": lambda: PGOTracker(pgo),
        "anyamber": lambda: AnyAmberTracker(options=AnyAmberOptions(pgo=pgo)),
        "anyamber-egat-prior": lambda: AnyAmberTracker(
            options=AnyAmberOptions(pgo=pgo, rpgo_prior="egat")),
        "anyamber-filtered": lambda: AnyAmberTracker(
            options=AnyAmberOptions(pgo=pgo, range_mode="filtered")),
        "anyamber-all-egat": lambda: AnyAmberTracker(
            options=AnyAmberOptions(pgo=pgo, range_mode="filtered", egat_observed_only=False,
                                    rpgo_prior="egat")),
    }


def in_leader_frame(poses: np.ndarray) -> np.ndarray:
    """(N-1, 2) followers' x-y in robot 0's frame from poses (N, 4)."""
    from amber_loc.problem import to_reference
    return to_reference(poses[1:], poses[0])[:, :2]


def errors(make: Callable[[], Any], episodes: list[tuple[list, list]]) -> dict[str, float]:
    xy, yaw, lead = [], [], []
    for frames, truths in episodes:
        tracker = make()
        for f, g in zip(frames, truths):
            est = tracker.update(f)
            p = est.poses[0]
            xy.append(np.linalg.norm(p[:, :2] - g.position[:, :2], axis=1))
            yaw.append(np.abs(np.angle(np.exp(1j * (p[:, 3] - g.yaw)))))
            true = np.column_stack([g.position, g.yaw])
            lead.append(np.linalg.norm(in_leader_frame(p) - in_leader_frame(true), axis=1))
    e, h = np.concatenate(xy), np.degrees(np.concatenate(yaw))
    return {"leader_frame_median_m": float(np.median(np.concatenate(lead))),
            "xy_median_m": float(np.median(e)), "xy_p90_m": float(np.percentile(e, 90)),
            "yaw_median_deg": float(np.median(h)), "yaw_p90_deg": float(np.percentile(h, 90)),
            "yaw_over_30deg": float(np.mean(h > 30.0))}


def main(episodes: int = 4, steps: int = 200, scenario: str = "anchored_lab",
         seed: int = 1000,
         methods: str = "pgo,anyamber,anyamber-egat-prior,anyamber-filtered,anyamber-all-egat"
         ) -> dict[str, dict[str, float]]:
    torch.set_num_threads(1)
    from amber_env import swarm_v0
    from amber_loc.wrappers import calibrate_range_bias
    data = record(episodes, steps, scenario, seed)
    table = trackers(calibrate_range_bias(swarm_v0.parallel_env(scenario).cfg))
    out = {}
    for name in [m.strip() for m in methods.split(",") if m.strip()]:
        if name not in table:
            raise ValueError(f"methods: {name!r}; allowed {sorted(table)}")
        out[name] = errors(table[name], data)
        r = out[name]
        print(f"{name:20s} leader frame {r['leader_frame_median_m']:.3f} m; "
              f"x-y median {r['xy_median_m']:.3f} m, p90 {r['xy_p90_m']:.3f} m; "
              f"heading median {r['yaw_median_deg']:.1f} deg, p90 {r['yaw_p90_deg']:.1f} deg, "
              f"> 30 deg {100 * r['yaw_over_30deg']:.0f} %", flush=True)
    return out


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--scenario", default="anchored_lab")
    p.add_argument("--methods",
                   default="pgo,anyamber,anyamber-egat-prior,anyamber-filtered,anyamber-all-egat")
    main(**vars(p.parse_args()))
