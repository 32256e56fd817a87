"""Held-out measurements of pretrained modules on the eight test scenes (``configs/scenes``).

* :func:`range_report`: RMSE (m) of the ranges of each scene's test split against the true
  ranges, raw vs pretrained filter vs pretrained + fine-tuned on the scene's fine-tuning split
  (all, LOS, NLOS valid entries).
* :func:`egat_report`: mean position error (m, observable axes) of the prior, the EGAT output,
  one PGO solve from the same prior, and PGO initialised from EGAT (EGAT poses as the prior,
  covariance ``lambda_d * var``), on test-split problems with (a) noisy-truth priors from the
  training mix and (b) the PGO tracker's previous estimate as the prior.

``python -m amber_loc.train.report --checkpoint CKPT --out DIR [--frames N]`` writes
``DIR/report.json`` and ``DIR/report.md``.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from amber_env.atomic import write_json
from amber_loc.data.scenes import list_scenes, simulate
from amber_loc.data.sequence import Sequence
from amber_loc.nn.egat import HeteroEGAT
from amber_loc.nn.range_filter import DEFAULT_LAMBDA_D, RangeFilter
from amber_loc.pgo import LMOptions, solve_pgo
from amber_loc.problem import REF_MAP, Problem, batch_problems, build_problem
from amber_loc.trackers.pgo import PGOOptions, PGOTracker, batch_factors, single_thread

from .egat_train import PriorNoise, egat_refine, position_errors
from .range_train import finetune_range_filter, range_rmse

__all__ = ["range_report", "egat_report", "pgo_solve", "tracker_problems", "truth_problems"]


def range_report(rf: RangeFilter, scenes: list[str], frames: int | None = None,
                 finetune_steps: int = 80, seed: int = 0, lr: float = 2e-3
                 ) -> dict[str, dict[str, Any]]:
    """Per scene: raw / filtered / fine-tuned (``finetune_steps`` Adam steps at ``lr`` on the
    fine-tuning split) RMSE of the test split's ranges."""
    out: dict[str, dict[str, Any]] = {}
    for name in scenes:
        test = simulate(name, "test", frames)
        ft_seq = simulate(name, "finetune")
        tuned, info = finetune_range_filter(rf, ft_seq, steps=finetune_steps, lr=lr, seed=seed)
        out[name] = {"raw": range_rmse(None, test), "filtered": range_rmse(rf, test),
                     "finetuned": range_rmse(tuned, test), "finetune": info}
    return out


def pgo_solve(problems: list[Problem], opt: PGOOptions | None = None) -> np.ndarray:
    """One batched LM solve per problem from its prior -> poses (P, Bmax, 4) (NaN padding)."""
    opt = PGOOptions() if opt is None else opt
    batch = batch_problems(problems)
    x0, factors, fixed = batch_factors(batch, opt)
    with single_thread():
        res = solve_pgo(x0, factors, fixed, LMOptions(max_iterations=opt.iterations,
                                                      method=opt.method))  # type: ignore[arg-type]
    x = res.x.numpy()[:, :-1]
    return np.where(batch.base_mask[..., None], x, np.nan)


def _truth(seq: Sequence, t: int) -> np.ndarray:
    a = seq.arrays
    return np.column_stack([a["gt_position"][t], a["gt_yaw"][t]]).astype(float)


def truth_problems(seq: Sequence, rng: np.random.Generator, stride: int = 4,
                   noise: PriorNoise | None = None) -> list[Problem]:
    """Problems (map frame with anchors, else every robot as reference) with noisy priors."""
    from .egat_train import noisy_truth_problems

    noise = PriorNoise() if noise is None else noise
    out: list[Problem] = []
    lay = seq.layout
    refs = [REF_MAP] if lay.num_anchors else list(range(lay.num_robots))
    for t in range(0, len(seq), stride):
        assoc = seq.arrays["gt_bearing_robot"][t].astype(np.int64)
        out += noisy_truth_problems(seq.frame(t), refs, assoc, _truth(seq, t), noise, rng)
    return out


def tracker_problems(seq: Sequence, stride: int = 4, warmup: int = 10) -> list[Problem]:
    """Problems whose prior is the PGO tracker's previous estimate (truth association)."""
    tracker = PGOTracker(PGOOptions(association="truth"))
    out: list[Problem] = []
    prev = None
    for t in range(len(seq)):
        frame, g = seq.frame(t), seq.truth(t)
        if prev is not None and t >= warmup and t % stride == 0:
            truth = _truth(seq, t)
            for v, ref in enumerate(prev.refs):
                if not prev.valid[v].all():
                    continue
                p = build_problem(frame, int(ref), association=g.bearing_robot,
                                  prior=prev.poses[v], prior_cov=prev.cov[v],
                                  ref_pose=None if ref == REF_MAP else np.zeros(4), truth=truth)
                if p.num_base and not p.rotation_gauge:
                    out.append(p)
        prev = tracker.update(frame, g)
    return out


def _problem_truth(p: Problem) -> np.ndarray:
    assert p.truth is not None, "report problems carry their truth"
    return p.truth


def _errors(problems: list[Problem], poses: np.ndarray) -> float:
    errs = [position_errors(poses[k, :p.num_base], _problem_truth(p), p.observable)
            for k, p in enumerate(problems)]
    return float(np.mean(np.concatenate(errs))) if errs else float("nan")


def _compare(egat: HeteroEGAT, problems: list[Problem]) -> dict[str, float]:
    if not problems:
        return {"problems": 0}
    b_max = max(p.num_base for p in problems)
    prior = np.full((len(problems), b_max, 4), np.nan)
    for k, p in enumerate(problems):
        prior[k, :p.num_base] = p.prior
    t0 = time.perf_counter()
    poses, var = egat_refine(egat, problems)
    t_egat = time.perf_counter() - t0
    pgo = pgo_solve(problems)
    refined = []
    for k, p in enumerate(problems):
        nb = p.num_base
        cov = np.zeros((nb, 4, 4))
        cov[:, np.arange(4), np.arange(4)] = DEFAULT_LAMBDA_D * var[k, :nb]
        refined.append(dataclasses.replace(p, prior=poses[k, :nb], prior_cov=cov))
    egat_pgo = pgo_solve(refined)
    return {"problems": len(problems), "robots": int(sum(p.num_base for p in problems)),
            "prior": _errors(problems, prior), "egat": _errors(problems, poses),
            "pgo": _errors(problems, pgo), "egat_pgo": _errors(problems, egat_pgo),
            "egat_ms_per_problem": 1e3 * t_egat / len(problems)}


def egat_report(egat: HeteroEGAT, scenes: list[str], frames: int | None = None,
                seed: int = 0, stride: int = 4) -> dict[str, dict[str, Any]]:
    """Per scene: prior / EGAT / PGO / EGAT+PGO errors for noisy-truth and tracker priors."""
    out: dict[str, dict[str, Any]] = {}
    for name in scenes:
        seq = simulate(name, "test", frames)
        rng = np.random.default_rng(seed)
        out[name] = {"noisy_truth": _compare(egat, truth_problems(seq, rng, stride)),
                     "tracker": _compare(egat, tracker_problems(seq, stride))}
    return out


def _markdown(rep: dict[str, Any]) -> str:
    lines = ["## Range RMSE (m), test splits: raw / pretrained filter / + fine-tuned",
             "(LOS, NLOS: every valid range; LOS*, NLOS*: without the simulated outliers)",
             "", "| scene | raw LOS | filt LOS | ft LOS | raw NLOS | filt NLOS | ft NLOS "
             "| raw LOS* | filt LOS* | ft LOS* | raw NLOS* | filt NLOS* | ft NLOS* |",
             "|---|" + "---|" * 12]
    for name, r in rep.get("range", {}).items():
        vals = [r[k][s] for s in ("los", "nlos", "los_clean", "nlos_clean")
                for k in ("raw", "filtered", "finetuned")]
        lines.append(f"| {name} | " + " | ".join(f"{v:.3f}" for v in vals) + " |")
    lines += ["", "## Mean position error (m): prior / EGAT / PGO / EGAT+PGO", "",
              "| scene | prior kind | problems | prior | EGAT | PGO | EGAT+PGO |",
              "|---|---|---|---|---|---|---|"]
    for name, r in rep.get("egat", {}).items():
        for kind, c in r.items():
            if c.get("problems", 0):
                lines.append(f"| {name} | {kind} | {c['problems']} | {c['prior']:.3f} | "
                             f"{c['egat']:.3f} | {c['pgo']:.3f} | {c['egat_pgo']:.3f} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    import argparse

    from .pretrain import load_pretrained

    ap = argparse.ArgumentParser(prog="python -m amber_loc.train.report")
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--scenes", nargs="*", default=None)
    ap.add_argument("--skip", choices=["range", "egat"], default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    rf, egat, _ = load_pretrained(args.checkpoint)
    scenes = args.scenes or list_scenes()
    rep: dict[str, Any] = {"checkpoint": args.checkpoint, "frames": args.frames}
    if args.skip != "range":
        rep["range"] = range_report(rf, scenes, args.frames)
    if args.skip != "egat":
        rep["egat"] = egat_report(egat, scenes, args.frames)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(rep, out / "report.json", indent=1)  # atomic: no half-written report
    (out / "report.md").write_text(_markdown(rep))
    print(_markdown(rep))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
