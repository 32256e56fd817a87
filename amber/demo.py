"""The main job (``make demo`` / ``amber demo``).

Runs a swarm episode with scripted controllers in a cluttered scene, prints what every sensor
produced against the ground truth (per-sensor summary) and writes a GIF and a PNG of the run.
Later work upgrades it to run the shipped tracker and policy.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from amber_env import swarm_v0
from amber_env.measurements import GroundTruth, MeasurementFrame
from amber_env.render import save_gif, save_png
from amber_env.scripted import scripted_actions

__all__ = ["main", "SensorLog"]


class SensorLog:
    """Accumulates per-sensor error statistics of an episode."""

    def __init__(self) -> None:
        self.los_err: list[np.ndarray] = []
        self.nlos_err: list[np.ndarray] = []
        self.err_by_pair: list[np.ndarray] = []
        self.slots = self.valid = self.nlos_valid = self.outliers = 0
        self.los_due = self.los_dropped = 0
        self.bearing_err: list[np.ndarray] = []
        self.true_det = self.clutter = self.visible = 0
        self.frames = 0
        self.odo_v: list[np.ndarray] = []
        self.odo_w: list[np.ndarray] = []

    def add(self, f: MeasurementFrame, g: GroundTruth, velocity_body: np.ndarray) -> None:
        r, ok = f.ranges, f.ranges.valid & ~g.range_outlier
        self.slots += r.valid.size
        self.valid += int(r.valid.sum())
        self.outliers += int(g.range_outlier.sum())
        self.nlos_valid += int((r.valid & g.range_nlos).sum())
        self.los_err.append(g.range_error[ok & ~g.range_nlos])
        self.nlos_err.append(g.range_error[ok & g.range_nlos])
        self.err_by_pair.append(np.where(ok & ~g.range_nlos, g.range_error, np.nan))
        b = f.bearings
        if b.measured.any():
            self.frames += int(b.measured.sum())
            true = g.bearing_robot >= 0
            self.true_det += int(true.sum())
            self.clutter += int((g.bearing_robot == -1).sum())
            self.visible += int(g.visible[b.measured].sum())
            cos = np.clip((b.vectors[true] * g.bearing_true[true]).sum(-1), -1, 1)
            self.bearing_err.append(np.degrees(np.arccos(cos)))
        self.odo_v.append(f.odometry.velocity - velocity_body)
        self.odo_w.append(f.odometry.yaw_rate - g.yaw_rate)

    def summary(self) -> dict[str, Any]:
        los = np.concatenate(self.los_err) if self.los_err else np.zeros(0)
        nlos = np.concatenate(self.nlos_err) if self.nlos_err else np.zeros(0)
        pairs = np.stack(self.err_by_pair) if self.err_by_pair else np.zeros((0, 0))
        with np.errstate(all="ignore"):
            bias = np.nanmean(pairs, 0) if pairs.size else np.zeros(0)
            resid = (pairs - bias)[np.isfinite(pairs)] if pairs.size else np.zeros(0)
        ang = np.concatenate(self.bearing_err) if self.bearing_err else np.zeros(0)
        return {
            "uwb": {"slots": self.slots, "valid_fraction": self.valid / max(self.slots, 1),
                    "los_error_median_m": _median(los), "los_error_std_m": float(los.std())
                    if los.size else float("nan"),
                    "residual_after_pair_bias_median_abs_m": _median(np.abs(resid)),
                    "nlos_fraction_of_valid": self.nlos_valid / max(self.valid, 1),
                    "nlos_error_median_m": _median(nlos), "outliers": self.outliers},
            "camera": {"frames": self.frames, "true_per_frame": self.true_det / max(self.frames, 1),
                       "clutter_per_frame": self.clutter / max(self.frames, 1),
                       "miss_rate": 1 - self.true_det / max(self.visible, 1),
                       "bearing_error_median_deg": _median(ang),
                       "bearing_error_p90_deg": float(np.percentile(ang, 90)) if ang.size
                       else float("nan")},
            "odometry": {"velocity_rms_m_s": float(np.sqrt(np.mean(np.concatenate(self.odo_v)
                                                                   ** 2))),
                         "yaw_rate_rms_rad_s": float(np.sqrt(np.mean(np.concatenate(self.odo_w)
                                                                     ** 2)))},
        }


def _frame(env) -> np.ndarray:
    img = env.render()
    assert img is not None  # rgb_array mode
    return img


def _median(x: np.ndarray) -> float:
    return float(np.median(x)) if x.size else float("nan")


def _print(summary: dict[str, Any]) -> None:
    for sensor, stats in summary.items():
        print(f"[{sensor}]")
        for k, v in stats.items():
            print(f"  {k:40s} {v:.4g}" if isinstance(v, float) else f"  {k:40s} {v}")


def main(scenario: str = "cluttered_lab", steps: int = 200, num_robots: int | None = None,
         out_dir: str | Path = "out/demo", seed: int = 0, gif_every: int = 2) -> dict[str, Any]:
    """Run one episode; print and return the summary; write ``demo.gif`` and ``final.png``."""
    from amber_env.geometry import world_to_body
    t0 = time.perf_counter()
    env = swarm_v0.parallel_env(scenario, num_robots=num_robots, max_steps=steps,
                                render_mode="rgb_array")
    obs, _ = env.reset(seed=seed)
    u, log = env.unwrapped, SensorLog()
    frames: list[np.ndarray] = []
    infos: dict = {}
    collisions = 0
    while env.agents:
        obs, _, _, _, infos = env.step(scripted_actions(u.cfg, obs))
        g = u.ground_truth()
        log.add(u.measurements(), g, world_to_body(g.velocity, g.yaw))
        collisions += int(g.collisions.sum())
        if u._step % max(gif_every, 1) == 0:
            frames.append(_frame(env))
    out = Path(out_dir)
    gif = save_gif(frames, out / "demo.gif", fps=10.0 / max(gif_every, 1))
    png = save_png(_frame(env), out / "final.png")
    info = next(iter(infos.values())) if infos else {}
    summary = log.summary()
    summary["task"] = {"name": u.cfg.task.name, "robots": u.cfg.num_robots, "steps": u._step,
                       u.task.metric: float(info.get(u.task.metric, float("nan"))),
                       "success": bool(info.get("success", False)),
                       "collision_contacts": collisions}
    print(f"AnyAmber Gym demo: scenario={scenario} robots={u.cfg.num_robots} steps={u._step} "
          f"seed={seed}")
    _print(summary)
    print(f"wrote {gif} and {png} in {time.perf_counter() - t0:.1f} s")
    return summary
