"""The main job (``make demo`` / ``amber demo``).

Runs the shipped formation policy (``agents/checkpoints/formation_oracle.zip``; scripted
controllers when it is missing) in a cluttered scene (default ``anchored_lab``: the cluttered
lab with four wall anchors) with a tracker in the loop (``tracker``, a spec as in ``amber
evaluate``; default ``anyamber:range_mode=raw``, the shipped AnyAmber tracker with GRU-vetted
raw ranges, which the controller tolerates better than the filtered ones): every robot acts on
its own tracker view. Prints what every
sensor produced against the ground truth (per-sensor summary), the tracker's RMSE beside PGO and
the oracle (run passively on the same frames), the task outcome, and writes a GIF and a PNG of
the run with truth, view-0 estimates and covariance ellipses.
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
        fin = np.isfinite(pairs)  # a pair never measured has no bias (and no residual)
        bias = np.where(fin, pairs, 0.0).sum(0) / np.maximum(fin.sum(0), 1)
        resid = (pairs - bias)[fin]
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


def _policy_runner(policy: str | Path | None) -> Any:
    """The shipped (or given) policy, or ``None`` (scripted controllers) when it is missing."""
    from agents.evaluate import DEFAULT_POLICY, PolicyRunner
    path = Path(policy or DEFAULT_POLICY)
    if not path.exists():
        if policy is not None:
            raise ValueError(f"policy={str(policy)!r} does not exist")
        print(f"no policy at {path}: scripted controllers drive the robots")
        return None
    return PolicyRunner(path)


def main(scenario: str = "anchored_lab", steps: int = 200, num_robots: int | None = None,
         out_dir: str | Path = "out/demo", seed: int = 0, gif_every: int = 2,
         tracker: str = "anyamber:range_mode=raw",
         policy: str | Path | None = None) -> dict[str, Any]:
    """Run one episode of the shipped formation policy with ``tracker`` in the loop; print and
    return the sensor summary, the RMSE of ``tracker`` beside PGO and the oracle and the task
    outcome; write ``demo.gif`` and ``final.png`` (truth, estimates, covariance ellipses)."""
    import torch

    from agents.demo_loop import TrackerPanel, overlay_in_world
    from agents.evaluate import parse_tracker
    from amber_env.geometry import world_to_body
    from amber_loc.wrappers import LocalizationWrapper, calibrate_range_bias
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    runner = _policy_runner(policy)
    task = {"neighbours": runner.k_max} if runner is not None else {}
    base = swarm_v0.parallel_env(scenario, num_robots=num_robots, max_steps=steps,
                                 render_mode="rgb_array", task=task)
    name, kwargs = parse_tracker(tracker)
    env = LocalizationWrapper(base, name, covariance_features=bool(runner and runner.cov),
                              seed=seed, **kwargs)
    panel = TrackerPanel([t for t in ("pgo", "oracle") if t != tracker], seed=seed,
                         range_bias=calibrate_range_bias(base.cfg))
    obs, _ = env.reset(seed=seed)
    panel.reset()
    u, log = env.unwrapped, SensorLog()
    frames: list[np.ndarray] = []
    infos: dict = {}
    collisions = 0
    while env.agents:
        acts = runner.act(obs, u.k) if runner is not None else scripted_actions(u.cfg, obs)
        obs, _, _, _, infos = env.step(acts)
        g = u.ground_truth()
        log.add(u.measurements(), g, world_to_body(g.velocity, g.yaw))
        panel.update(u.measurements(), g)
        est = env.estimate
        assert est is not None  # set by every step
        panel.add(tracker, est, g)
        collisions += int(g.collisions.sum())
        u.set_render_estimate(*overlay_in_world(est, g))
        if u._step % max(gif_every, 1) == 0:
            frames.append(_frame(env))
    out = Path(out_dir)
    gif = save_gif(frames, out / "demo.gif", fps=10.0 / max(gif_every, 1))
    png = save_png(_frame(env), out / "final.png")
    info = next(iter(infos.values())) if infos else {}
    summary = log.summary()
    rmse = panel.rmse()
    summary["localization"] = {f"{name}_rmse_m": rmse[name]
                               for name in (tracker, *[t for t in rmse if t != tracker])}
    summary["task"] = {"name": u.cfg.task.name, "robots": u.cfg.num_robots, "steps": u._step,
                       "controller": runner.name if runner is not None else "scripted",
                       "tracker_in_loop": tracker,
                       u.task.metric: float(info.get(u.task.metric, float("nan"))),
                       "success": bool(info.get("success", False)),
                       "collision_contacts": collisions}
    print(f"AnyAmber Gym demo: scenario={scenario} robots={u.cfg.num_robots} steps={u._step} "
          f"seed={seed} tracker={tracker}")
    _print(summary)
    print(f"wrote {gif} and {png} in {time.perf_counter() - t0:.1f} s")
    return summary
