"""Tracker variants on extra trajectories of the test scenes (seeds other than the test split).

One test trajectory per scene is a small sample: on the single-tag lab scenes a tracker's
error swings by metres with the first frames' orientation guess. This records ``trajectories``
more trajectories of each scene (seed = the test split's seed + 1000 k, k = 1, 2, ...) and
runs every tracker variant on each, with the range bias calibrated on the scene's fine-tuning
trajectory as in ``amber eval``. Variants are tracker specs as in ``amber evaluate``
(``name:key=value:...``; ``{scene}`` in a value is replaced by the scene name), e.g.::

    python examples/extra_trajectories.py --scenes lab-los,lab-nlos --trajectories 3 \\
        --variants "pgo;pgo:view_consensus=false:revote_margin=null;\\
anyamber:path=out/finetuned/{scene}-anyamber.pt"
"""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np
import torch

from amber_env.atomic import write_json


def trajectories(scene: str, count: int, frames: int, skip: int = 0) -> list[Any]:
    """``count`` extra trajectories of ``scene`` (test seed + 1000 k, k = skip + 1, ...)."""
    from amber_loc.data.scenes import load_scene, rollout
    sc = load_scene(scene)
    seed = sc.split("test").seed
    return [rollout(sc, seed + 1000 * k, frames, name=f"{scene}/extra{k}").sequence
            for k in range(skip + 1, skip + count + 1)]


def make(spec: str, scene: str, bias: float) -> Any:
    """A tracker from a spec, with the calibrated ``bias`` unless the spec sets one."""
    from agents.evaluate import parse_tracker
    from amber_loc.wrappers import get_tracker
    name, kw = parse_tracker(spec)
    kw = {k: v.replace("{scene}", scene) if isinstance(v, str) else v for k, v in kw.items()}
    if name in ("pgo", "ekf", "anyamber"):
        kw.setdefault("bias", bias)
    return get_tracker(name, **kw)


def _segment_rmse(errs: list[Any], cuts: list[int], frames: int) -> dict[str, Any]:
    """RMSE of the frames between consecutive ``cuts`` (0 and ``frames`` added), pooled over
    trajectories."""
    edges = sorted({0, frames, *[c for c in cuts if 0 < c < frames]})
    segments = list(zip(edges[:-1], edges[1:]))

    def pooled(a: int, b: int) -> float:
        sq = sum(float(e.sq[a:b].sum()) for e in errs)
        n = sum(int(e.count[a:b].sum()) for e in errs)
        return float(np.sqrt(sq / max(n, 1)))
    return {"segments": segments, "segment_rmse_m": [pooled(a, b) for a, b in segments]}


def main(scenes: str = "lab-los,lab-nlos", count: int = 3, frames: int = 250,
         variants: str = "pgo;pgo:view_consensus=false:revote_margin=null",
         json_path: str | None = None, with_test: bool = False,
         skip: int = 0, split: str = "") -> list[dict[str, Any]]:
    """Every variant on ``count`` extra trajectories of each scene (with ``with_test``, the
    scene's test trajectory, its first ``frames`` frames, comes first in ``rmse_m``); ``skip``
    leaves out the first ``skip`` extra trajectories (a held-out set: ``--skip 12``);
    ``split`` (frame numbers, ``"30,60"``) adds the RMSE of each segment of frames between
    them (``[0, 30)``, ``[30, 60)``, ``[60, frames)``), pooled over the trajectories
    (``segments``, ``segment_rmse_m``)."""
    cuts = [int(c) for c in split.split(",") if c.strip()]
    from amber_loc.evaluate import frame_errors, run_tracker
    from amber_loc.suite import calibrate, scene_case
    torch.set_num_threads(1)
    rows = []
    for scene in [s.strip() for s in scenes.split(",") if s.strip()]:
        case = scene_case(scene, frames if with_test else 1)
        seqs = ([case.test] if with_test else []) + trajectories(scene, count, frames, skip)
        bias = calibrate(case.finetune).bias
        for spec in [v.strip() for v in variants.split(";") if v.strip()]:
            errs = [frame_errors(run_tracker(make(spec, scene, bias), s), s) for s in seqs]
            rmse = [e.rmse for e in errs]
            row = {"scene": scene, "variant": spec, "rmse_m": rmse,
                   "mean_rmse_m": float(np.mean(rmse)), "frames": frames,
                   "with_test": with_test, "skip": skip}
            if cuts:
                row.update(_segment_rmse(errs, cuts, frames))
            rows.append(row)
            print(f"{scene:10s} {spec:60s} mean {np.mean(rmse):.3f} m  "
                  + " ".join(f"{r:.3f}" for r in rmse)
                  + ("  segments " + " ".join(f"{a}-{b}: {r:.3f}" for (a, b), r in
                                             zip(row["segments"], row["segment_rmse_m"]))
                     if cuts else ""), flush=True)
    if json_path:  # atomically, as the CLI writes its JSON
        write_json({"results": rows}, json_path)
    return rows


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="lab-los,lab-nlos")
    ap.add_argument("--trajectories", type=int, default=3)
    ap.add_argument("--frames", type=int, default=250)
    ap.add_argument("--variants", default="pgo;pgo:view_consensus=false:revote_margin=null")
    ap.add_argument("--json", default=None)
    ap.add_argument("--with-test", action="store_true",
                    help="run the scene's test trajectory too (first in each row)")
    ap.add_argument("--skip", type=int, default=0,
                    help="leave out the first SKIP extra trajectories (held-out sets)")
    ap.add_argument("--split", default="",
                    help="frame numbers (30,60): also the RMSE of each segment between them, "
                         "pooled over trajectories")
    a = ap.parse_args()
    main(a.scenes, a.trajectories, a.frames, a.variants, a.json, a.with_test, a.skip, a.split)
