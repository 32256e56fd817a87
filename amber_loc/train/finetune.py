"""Scene fine-tuning on ONE trajectory, CPGO and RPGO in the loop (paper V-B, appendix C).

:func:`finetune` adapts an :class:`~amber_loc.model.AnyAmberModel` (pretrained, or random for the
from-scratch baseline) to one deployment from one recorded trajectory with ground truth:

1. **Range filter**, sensor embeddings on: the range ML loss (eq. 6) against the true ranges of
   the trajectory; the embeddings of each tx/rx id learn that deployment's per-pair biases.
   The matching network, when the model carries one, by its match loss (eq. 4) on the
   trajectory's true associations.
2. **Roll-outs**: the tracker (all stages, the model being tuned) runs over the trajectory; the
   EGAT input of every frame and view (the CPGO-refined prior, the filtered ranges, the
   associated bearings) is recorded with the true poses in that view's frame.
3. **EGAT + RPGO, end to end**: minibatches of recorded problems go through EGAT, then through
   an unrolled, differentiable RPGO whose pose prior is EGAT's poses weighted by EGAT's
   variances; the loss is the pose MSE of the RPGO output plus ``w_ml`` times EGAT's pose ML
   loss (eq. 5, log-det coefficient ``logdet``), over the observable state (``Problem.observable``
   mask). Gradients reach EGAT's pose *and covariance* heads through RPGO.

Steps 2-3 repeat ``rounds`` times so later roll-outs see the tuned network's own priors.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch

from amber_env.checked import Checked, flag, num

from ..data.sequence import Sequence
from ..model import AnyAmberModel, sensor_table
from ..pgo import LMOptions, PosePrior, solve_pgo
from ..problem import REF_MAP, Problem, batch_problems, to_reference
from ..trackers.anyamber import AnyAmberOptions, AnyAmberTracker, egat_forward
from ..trackers.pair_offsets import PairOffsets, offset_sequence, pair_offsets, range_errors
from ..trackers.pgo import batch_factors, single_thread
from .optim import clipped_step

__all__ = ["FinetuneConfig", "finetune", "pose_losses", "rpgo_differentiable",
           "record_problems"]


@dataclass(frozen=True)
class FinetuneConfig(Checked):
    """Fine-tuning hyperparameters (defaults sized for this project's 2-core CPU).

    Attributes:
        range_steps: optimizer steps of the range filter (0: leave it).
        range_lr: its learning rate.
        rounds: roll-out + EGAT/RPGO training rounds.
        epochs: passes over the recorded problems per round.
        batch_problems: problems (frame x view) per step.
        lr: EGAT learning rate (Adam, weight decay ``weight_decay``).
        rpgo_iterations: unrolled LM iterations in training.
        w_ml, logdet: weight of EGAT's pose ML loss and its log-det coefficient (paper: 0.1, 0.04).
        max_problems: cap on recorded problems per round (random subset).
        max_prior_error: robots whose recorded prior is farther (m) from the truth are left
            out of the loss (mirror-image or diverged priors).
        matcher_steps: match-loss steps of the model's matching network (when it carries one,
            :meth:`~amber_loc.model.AnyAmberModel.attach_matcher`).
        seed: seeds the minibatch order and the subset.
        pair_offsets: fit per-pair range offsets (median measured - true per (tx, rx) pair,
            beyond the options' global bias) on the trajectory first; the model keeps them
            (``AnyAmberModel.pair_offsets``, saved in its checkpoint) and its tracker subtracts
            them from every frame. For deployments whose radios persist (real recordings,
            scenes with ``UWBConfig.bias_seed``); off by default.
    """

    range_steps: int = num(200, 0, integer=True)
    range_lr: float = num(1e-3, 0.0, lo_open=True, finite=True)
    rounds: int = num(2, 0, integer=True)
    epochs: int = num(4, 0, integer=True)
    batch_problems: int = num(16, 1, integer=True)
    lr: float = num(1e-3, 0.0, lo_open=True, finite=True)
    weight_decay: float = num(5e-4, 0.0)
    rpgo_iterations: int = num(3, 1, integer=True)
    w_ml: float = num(0.1, 0.0, lo_open=True, finite=True)
    logdet: float = num(0.04, 0.0, lo_open=True, finite=True)
    max_problems: int = num(240, 1, integer=True)
    max_prior_error: float = num(1.5, 0.0, lo_open=True, finite=True)
    matcher_steps: int = num(100, 0, integer=True)
    seed: int = num(0, 0, integer=True)
    pair_offsets: bool = flag(False)


def _fit_pair_offsets(seqs: list[Sequence], bias: float) -> PairOffsets:
    """Per-pair offsets of ``seqs`` (one deployment: the same range slots) beyond ``bias``."""
    return pair_offsets(*range_errors(seqs), bias).residual(bias)


def _truth_poses(seq: Sequence, t: int) -> np.ndarray:
    g = seq.truth(t)
    return np.column_stack([g.position, g.yaw])


def _align_about_reference(truth: np.ndarray, prior: np.ndarray) -> np.ndarray:
    """``truth`` (B, 4) turned about the reference (the origin) onto ``prior``: where that
    rotation is unobservable, the prior's choice of it is as right as any."""
    cross = np.sum(truth[:, 0] * prior[:, 1] - truth[:, 1] * prior[:, 0])
    dot = np.sum(truth[:, 0] * prior[:, 0] + truth[:, 1] * prior[:, 1])
    a = np.arctan2(cross, dot)
    c, s = np.cos(a), np.sin(a)
    out = truth.copy()
    out[:, 0], out[:, 1] = c * truth[:, 0] - s * truth[:, 1], s * truth[:, 0] + c * truth[:, 1]
    out[:, 3] = np.arctan2(np.sin(truth[:, 3] + a), np.cos(truth[:, 3] + a))
    return out


def _with_truth(p: Problem, truth_world: np.ndarray) -> Problem:
    ref_pose = None if p.ref == REF_MAP else truth_world[p.ref]
    truth = to_reference(truth_world[p.base_robots], ref_pose)
    if p.rotation_gauge:
        truth = _align_about_reference(truth, np.asarray(p.prior, float))
    return replace(p, truth=truth)


def record_problems(tracker: AnyAmberTracker, seq: Sequence) -> list[Problem]:
    """Run ``tracker`` over ``seq``; every frame's EGAT-input problems, with truth attached
    (in the view's frame; where a rotation about the reference is free, ``rotation_gauge``,
    the truth is first turned about the reference onto the prior)."""
    out: list[Problem] = []
    tracker.reset()
    tracker.record = True
    try:
        for t in range(len(seq)):
            tracker.update(seq.frame(t), truth=seq.truth(t))
            tw = _truth_poses(seq, t)
            out += [_with_truth(p, tw) for p in tracker.recorded if p.num_base]
    finally:
        tracker.record = False
    return out


def _wrap(e: torch.Tensor) -> torch.Tensor:
    return torch.atan2(torch.sin(e), torch.cos(e))


def _pose_error(pose: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    e = pose - truth
    return torch.cat([e[..., :3], _wrap(e[..., 3:])], -1)


def pose_losses(pose: torch.Tensor, var: torch.Tensor | None, truth: torch.Tensor,
                mask: torch.Tensor, logdet: float = 0.04) -> tuple[torch.Tensor, torch.Tensor]:
    """(MSE, ML) over the masked entries of (..., 4) poses (yaw error wrapped).

    ML = mean of ``logdet * log(var) + e^2 / var`` (eq. 5 with a diagonal covariance); zero
    (connected to the inputs) without a masked entry. ``var=None`` gives ML = 0.
    """
    e = _pose_error(pose, truth)
    m = mask.to(pose.dtype)
    n = m.sum().clamp(min=1.0)
    mse = (e ** 2 * m).sum() / n
    if var is None:
        return mse, torch.zeros((), dtype=pose.dtype)
    v = torch.where(mask, var, torch.ones_like(var))
    ml = ((logdet * torch.log(v) + e ** 2 / v) * m).sum() / n
    return mse, ml


def _pad(parts: list[torch.Tensor], b: int, fill: float) -> torch.Tensor:
    out = []
    for p in parts:
        pad = torch.full((b - p.shape[0], *p.shape[1:]), fill, dtype=p.dtype)
        out.append(torch.cat([p, pad]))
    return torch.stack(out)


def rpgo_differentiable(tracker: AnyAmberTracker, problems: list[Problem],
                        poses: list[torch.Tensor], var: list[torch.Tensor],
                        iterations: int = 3) -> torch.Tensor:
    """Unrolled RPGO of ``problems`` with the pose prior ``poses`` / ``var`` (per problem
    (B_p, 4) tensors with grad): the solved Base poses (P, B_max, 4), differentiable w.r.t.
    both."""
    batch = batch_problems(problems)
    x0, factors, fixed = batch_factors(batch, tracker.opt, bias=0.0 if tracker.aopt.gru
                                       else None)
    b = batch.base_mask.shape[1]
    mean = _pad([p.double() for p in poses], b, 0.0)
    floor = tracker.aopt.egat_var_floor
    sigma = _pad([v.double().clamp(min=floor).sqrt() for v in var], b, 1.0)
    idx = torch.as_tensor(np.broadcast_to(np.arange(b), batch.base_mask.shape).copy())
    factors[0] = PosePrior(idx, mean, sigma=sigma, mask=torch.as_tensor(batch.base_mask))
    x0 = x0.clone()
    x0[:, :b] = mean.detach()
    out = solve_pgo(x0, factors, fixed, LMOptions(max_iterations=iterations, covariance=False),
                    differentiable=True)
    return out.x[:, :b]


def _trusted(p: Problem, max_error: float) -> np.ndarray:
    """(B, 4) loss mask: observable entries of robots whose prior is within ``max_error`` m of
    the truth (a prior on the wrong side of a mirror ambiguity teaches nothing local)."""
    assert p.truth is not None, "recorded problems carry their truth"
    near = np.linalg.norm(np.asarray(p.prior)[:, :3] - p.truth[:, :3], axis=1) <= max_error
    return np.asarray(p.observable, bool) & near[:, None]


def _targets(problems: list[Problem], max_error: float) -> tuple[torch.Tensor, torch.Tensor]:
    batch = batch_problems(problems)
    b = batch.base_mask.shape[1]
    truth = _pad([torch.as_tensor(p.truth, dtype=torch.float64) for p in problems], b, 0.0)
    mask = _pad([torch.as_tensor(_trusted(p, max_error)) for p in problems], b, 0.0).bool()
    return truth, mask & torch.as_tensor(batch.base_mask)[..., None]


def _egat_step(tracker: AnyAmberTracker, opt: torch.optim.Optimizer, problems: list[Problem],
               cfg: FinetuneConfig) -> float:
    poses, var = egat_forward(tracker.model, tracker._egat_inputs(problems))
    truth, mask = _targets(problems, cfg.max_prior_error)
    b = truth.shape[1]
    p_pad = _pad([p.double() for p in poses], b, 0.0)
    v_pad = _pad([v.double() for v in var], b, 1.0)
    _, ml = pose_losses(p_pad, v_pad, truth, mask, cfg.logdet)
    loss = cfg.w_ml * ml
    if tracker.aopt.rpgo:
        x = rpgo_differentiable(tracker, problems, poses, var, cfg.rpgo_iterations)
        mse, _ = pose_losses(x, None, truth, mask)
    else:
        mse, _ = pose_losses(p_pad, None, truth, mask)
    loss = loss + mse
    if not torch.isfinite(loss):
        return float("nan")  # a degenerate batch: skip, keep the weights
    clipped_step(opt, loss, tracker.model.egat.parameters(), 1.0)
    return float(mse.detach())


def _train_egat(tracker: AnyAmberTracker, problems: list[Problem], cfg: FinetuneConfig,
                rng: np.random.Generator, log: Callable[[str], None]) -> list[float]:
    model = tracker.model
    opt = torch.optim.Adam(model.egat.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    losses: list[float] = []
    model.egat.train()
    for epoch in range(cfg.epochs):
        order = rng.permutation(len(problems))
        vals = []
        for s in range(0, len(order), cfg.batch_problems):
            chunk = [problems[i] for i in order[s:s + cfg.batch_problems]]
            vals.append(_egat_step(tracker, opt, chunk, cfg))
        good = [v for v in vals if math.isfinite(v)]
        losses.append(float(np.mean(good)) if good else float("nan"))
        log(f"  egat epoch {epoch}: RPGO pose MSE {losses[-1]:.4f} over {len(vals)} steps")
    model.egat.eval()
    return losses


def _tune_range_filter(model: AnyAmberModel, seq: Sequence, cfg: FinetuneConfig, parts: int,
                       log: Callable[[str], None]) -> dict[str, float]:
    from .range_train import finetune_range_filter
    if not seq.arrays["range_valid"].any():
        log(f"  range filter: {seq.name!r} has no range; left as it is")
        return {"skipped": 1.0}
    table = sensor_table(seq.layout)
    if model.sensor_table is not None and model.range_filter.use_sensor_embeddings \
            and model.sensor_table != table:
        raise ValueError(f"trajectory {seq.name!r} has sensor layout {table}, but the model's "
                         f"embeddings belong to {model.sensor_table}: fine-tune on trajectories "
                         "of one deployment")
    model.range_filter.set_sensor_embeddings(True)
    model.sensor_table = table
    _, info = finetune_range_filter(model.range_filter, seq,
                                    steps=max(1, cfg.range_steps // parts), lr=cfg.range_lr,
                                    seed=cfg.seed, copy_model=False)
    model.range_filter.eval()
    log(f"  range filter: {info}")
    return dict(info)


def finetune(model: AnyAmberModel, seq: Sequence | list[Sequence],
             options: AnyAmberOptions | None = None, config: FinetuneConfig | None = None,
             log: Callable[[str], None] = print,
             truth_association: bool = True) -> dict[str, object]:
    """Fine-tune ``model`` in place on the trajectory ``seq`` (or several of one deployment;
    needs ground truth); returns a summary (losses per round, seconds). See the module
    docstring. ``truth_association``: roll out with the trajectory's true bearing association
    (training protocol) instead of ``options``' matcher."""
    seqs = list(seq) if isinstance(seq, list | tuple) else [seq]
    if not seqs:
        raise ValueError("finetune needs at least one trajectory")
    cfg = FinetuneConfig() if config is None else config
    opts = AnyAmberOptions() if options is None else options
    if truth_association:
        opts = replace(opts, pgo=replace(opts.pgo, association="truth"))
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    t0 = time.perf_counter()
    summary: dict[str, object] = {"trajectories": [s.name for s in seqs],
                                  "frames": sum(len(s) for s in seqs)}
    with single_thread():
        if cfg.pair_offsets:
            model.pair_offsets = _fit_pair_offsets(seqs, opts.pgo.bias)
            summary["pair_offsets"] = len(model.pair_offsets)
            log(f"  pair offsets: {model.pair_offsets!r}")
        range_seqs = seqs if model.pair_offsets is None else \
            [offset_sequence(s, model.pair_offsets) for s in seqs]  # as the tracker reads them
        if opts.gru and cfg.range_steps:
            summary["range"] = [_tune_range_filter(model, s, cfg, len(seqs), log)
                                for s in range_seqs]
        if model.matcher is not None and cfg.matcher_steps:
            from ..matching.train import finetune_matcher
            summary["matcher"] = finetune_matcher(model.matcher, seqs, cfg.matcher_steps,
                                                  seed=cfg.seed)
            log(f"  matcher: {summary['matcher']}")
        tracker = AnyAmberTracker(model, opts, seed=cfg.seed)
        rounds = []
        for r in range(cfg.rounds):
            problems = [p for s in seqs for p in record_problems(tracker, s)]
            if len(problems) > cfg.max_problems:
                keep = rng.choice(len(problems), cfg.max_problems, replace=False)
                problems = [problems[i] for i in np.sort(keep)]
            log(f" round {r}: {len(problems)} problems")
            if opts.egat and problems:
                rounds.append(_train_egat(tracker, problems, cfg, rng, log))
    summary["egat_mse"] = rounds
    summary["seconds"] = time.perf_counter() - t0
    model.train_info = {**model.train_info, "finetune": summary}
    model.eval()
    return summary
