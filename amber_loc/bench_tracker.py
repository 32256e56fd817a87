"""``amber bench tracker``: milliseconds per module and per frame of the AnyAmber tracker (paper
Table IV counterpart), every robot as reference, on one CPU process.

Frames come from the ``open_field`` scenario without anchors (every robot a view: the
decentralized case, the most expensive one) with ``robots`` robots, 2 tags each, cameras on,
driven by the scripted controller. The PGO baseline runs on the same frames in the same process
(``module = "pgo-total"``), and again with its joint-covariance prior (``PGOOptions(joint_prior=
"all")``, ``module = "pgo-joint-total"``). Medians over frames after ``warmup`` frames.
"""

from __future__ import annotations

import time
from collections.abc import Sequence as Seq
from typing import Any

import numpy as np
import torch

from amber_env import swarm_v0
from amber_env.measurements import MeasurementFrame
from amber_env.scripted import scripted_actions

from .model import PRETRAINED_PATH, AnyAmberModel
from .trackers.anyamber import AnyAmberTracker
from .trackers.pgo import PGOOptions, PGOTracker

__all__ = ["run_tracker_bench", "bench_frames"]


def bench_frames(robots: int, frames: int, seed: int = 0) -> list[MeasurementFrame]:
    env = swarm_v0.parallel_env("open_field", num_robots=robots, num_anchors=0, task="formation",
                                tags_per_robot=2, max_steps=frames + 1)
    obs, _ = env.reset(seed=seed)
    u = env.unwrapped
    out = [u.measurements()]
    while env.agents and len(out) < frames:
        obs, *_ = env.step(scripted_actions(u.cfg, obs))
        out.append(u.measurements())
    return out


def _time_tracker(tracker, frames: list[MeasurementFrame], warmup: int) -> dict[str, float]:
    tracker.reset()
    per: dict[str, list[float]] = {}
    for k, f in enumerate(frames):
        t0 = time.perf_counter()
        est = tracker.update(f)
        total = (time.perf_counter() - t0) * 1e3
        if k < warmup:
            continue
        for name, ms in est.info.get("ms", {}).items():
            per.setdefault(name, []).append(ms)
        per.setdefault("total", []).append(total)
    return {k: float(np.median(v)) for k, v in per.items()}


def run_tracker_bench(robots: Seq[int] = (4, 8, 12, 16), frames: int = 40, warmup: int = 5,
                      checkpoint: str | None = None) -> dict[str, Any]:
    """JSON-able ``{"results": [{"robots", "module", "ms"}...], ...}`` (see module doc)."""
    torch.set_num_threads(1)
    path = checkpoint or (str(PRETRAINED_PATH) if PRETRAINED_PATH.is_file() else None)
    model = AnyAmberModel.from_checkpoint(path) if path else AnyAmberModel()
    rows = []
    for n in robots:
        fr = bench_frames(int(n), frames)
        res = _time_tracker(AnyAmberTracker(model), fr, warmup)
        rows += [{"robots": int(n), "module": k, "ms": v} for k, v in res.items()]
        base = _time_tracker(PGOTracker(), fr, warmup)
        rows.append({"robots": int(n), "module": "pgo-total", "ms": base["total"]})
        joint = _time_tracker(PGOTracker(PGOOptions(joint_prior="all")), fr, warmup)
        rows.append({"robots": int(n), "module": "pgo-joint-total", "ms": joint["total"]})
    from .pgo import np_gram
    return {"results": rows, "checkpoint": path or "random init (no checkpoint)",
            "frames": frames, "warmup": warmup, "threads": torch.get_num_threads(),
            "pgo_compiled_kernels": np_gram.COMPILED, "target_ms_16_robots": 20.0}
