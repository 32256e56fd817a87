"""EGAT pretraining on corpus problems, the pose ML loss (eq. 5) and batched inference.

Data (:func:`build_egat_samples`): corpus frames every ``stride`` frames; per frame the map-frame
problem (when the scene has anchors) and robot-frame problems for ``robot_refs`` random
references, with the true bearing association (training only), the raw ranges and a noisy-truth
prior. The prior noise is drawn per problem from a mix (:class:`PriorNoise`): position sigma from
``position_sigmas`` (paper 0.1 m, ablation 0.4 m, plus tracker-like 0.05 / 0.2 / 0.8 m), yaw sigma
from ``yaw_sigmas`` (0.2 deg = 0.0035 rad, 0.04 rad, 0.1, 0.2 rad), a heavy tail (a robot's noise
x3 with probability ``outlier_prob``) and a reported ``prior_cov`` that is the true one times a
log-normal factor (trackers' covariances are not exact). Problems with a rotation gauge (x, y not
individually observable) or no Base node are skipped. Every problem becomes tensors once
(:class:`EGATSample`), cached with ``torch.save``, batched with :func:`batch_graphs`.

Loss (:func:`pose_loss`, eq. 5 without RPGO, per observable DoF with the state mask
``Problem.observable``)::

    ML  = mean_{observable i, k} lambda_d log var_ik + e_ik^2 / var_ik        (diagonal Sigma)
    MSE = mean_i |t_i - t_hat_i|^2 + lambda_q dyaw_i^2 (+ tag positions)
    L   = w_ml (ML_base + ML_tag) + w_mse (MSE_base + MSE_tag)

with ``lambda_d = 0.04``, ``lambda_q = 1`` and the public code's weights (covariance ML 0.1,
position / rotation / tag position 1).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from amber_env.atomic import atomic_write
from amber_loc.data.corpus import read_manifest
from amber_loc.data.sequence import Sequence as AmberSequence
from amber_loc.nn.egat import HeteroEGAT, batch_graphs, graph_from_problem
from amber_loc.nn.range_filter import DEFAULT_LAMBDA_D
from amber_loc.problem import REF_MAP, Problem, build_problem

from .optim import clipped_step

__all__ = ["PriorNoise", "EGATSample", "EGATLossWeights", "noisy_prior", "sample_from_problem",
           "problems_from_sequence", "build_egat_samples", "collate_samples", "pose_loss",
           "egat_refine", "position_errors", "train_egat_epoch", "evaluate_egat"]


@dataclass(frozen=True)
class PriorNoise:
    """Mix of noisy-truth priors (module docstring)."""

    position_sigmas: tuple[float, ...] = (0.05, 0.1, 0.2, 0.4, 0.8)
    yaw_sigmas: tuple[float, ...] = (0.0035, 0.04, 0.1, 0.2)
    outlier_prob: float = 0.1
    outlier_factor: float = 3.0
    cov_jitter: float = 0.3

    def __post_init__(self) -> None:
        for name in ("position_sigmas", "yaw_sigmas"):
            v = getattr(self, name)
            if not isinstance(v, tuple) or not v or not all(x > 0 for x in v):
                raise ValueError(f"PriorNoise.{name}={v!r} must be a non-empty tuple of > 0")
        if not 0.0 <= self.outlier_prob <= 1.0:
            raise ValueError(f"PriorNoise.outlier_prob={self.outlier_prob!r}; allowed [0, 1]")
        if not self.outlier_factor >= 1.0 or not self.cov_jitter >= 0.0:
            raise ValueError("PriorNoise needs outlier_factor >= 1 and cov_jitter >= 0, got "
                             f"{self.outlier_factor!r}, {self.cov_jitter!r}")


@dataclass(frozen=True)
class EGATLossWeights:
    """Weights of :func:`pose_loss` (public code: covariance ML 0.1, others 1)."""

    ml: float = 0.1
    mse: float = 1.0
    yaw: float = 1.0
    tag: float = 1.0
    lambda_d: float = DEFAULT_LAMBDA_D


@dataclass
class EGATSample:
    """One problem as tensors: ``graph`` = (x_dict, edge_dict) of :func:`graph_from_problem`,
    ``truth`` (B, 4), ``observable`` (B, 4) float, ``tag_truth`` (B T, 3), ``scene`` index."""

    graph: tuple[dict[str, Tensor], dict[tuple[str, str, str], tuple[Tensor, Tensor]]]
    truth: Tensor
    observable: Tensor
    tag_truth: Tensor
    scene: int = -1


def noisy_prior(truth: np.ndarray, noise: PriorNoise, rng: np.random.Generator
                ) -> tuple[np.ndarray, np.ndarray]:
    """Noisy-truth prior (B, 4) and reported covariance (B, 4, 4) of one problem."""
    b = truth.shape[0]
    sp = float(rng.choice(noise.position_sigmas))
    sy = float(rng.choice(noise.yaw_sigmas))
    scale = np.where(rng.random(b) < noise.outlier_prob, noise.outlier_factor, 1.0)
    prior = np.array(truth, float)
    prior[:, :3] += rng.normal(0.0, sp, (b, 3)) * scale[:, None]
    prior[:, 3] = np.angle(np.exp(1j * (prior[:, 3] + rng.normal(0.0, sy, b) * scale)))
    jitter = np.exp(rng.normal(0.0, noise.cov_jitter, b))
    cov = np.zeros((b, 4, 4))
    cov[:, [0, 1, 2], [0, 1, 2]] = (sp * jitter)[:, None] ** 2
    cov[:, 3, 3] = (sy * jitter) ** 2
    return prior, cov


def _tag_positions(poses: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    c, s = np.cos(poses[:, 3]), np.sin(poses[:, 3])
    rot = np.stack([c[:, None] * offsets[None, :, 0] - s[:, None] * offsets[None, :, 1],
                    s[:, None] * offsets[None, :, 0] + c[:, None] * offsets[None, :, 1],
                    np.broadcast_to(offsets[None, :, 2], (poses.shape[0], offsets.shape[0]))],
                   -1)
    return (poses[:, None, :3] + rot).reshape(-1, 3)


def sample_from_problem(problem: Problem, scene: int = -1) -> EGATSample:
    """Tensors of a problem that carries ``truth``."""
    if problem.truth is None:
        raise ValueError("sample_from_problem needs a Problem with truth")
    truth = np.asarray(problem.truth, float)
    return EGATSample(graph_from_problem(problem), torch.as_tensor(truth, dtype=torch.float32),
                      torch.as_tensor(problem.observable, dtype=torch.float32),
                      torch.as_tensor(_tag_positions(truth, problem.tag_offsets),
                                      dtype=torch.float32), scene)


def _truth_poses(seq: AmberSequence, t: int) -> np.ndarray:
    a = seq.arrays
    return np.column_stack([a["gt_position"][t], a["gt_yaw"][t]]).astype(float)


def _keep_ranges(frame_valid: np.ndarray, max_ranges: int | None,
                 rng: np.random.Generator) -> np.ndarray | None:
    """NaN-mask for range values keeping at most ``max_ranges`` random valid slots (None: all)."""
    idx = np.nonzero(frame_valid)[0]
    if max_ranges is None or idx.size <= max_ranges:
        return None
    drop = rng.choice(idx, idx.size - max_ranges, replace=False)
    mask = np.ones(frame_valid.shape, bool)
    mask[drop] = False
    return mask


def noisy_truth_problems(frame, refs: list[int], assoc: np.ndarray, truth: np.ndarray,
                         noise: PriorNoise, rng: np.random.Generator,
                         range_value: np.ndarray | None = None) -> list[Problem]:
    """One problem per reference of ``refs`` with a noisy-truth prior (:func:`noisy_prior`);
    problems that cannot be built (fewer fixed points than tags), have no Base robot or leave a
    rotation gauge are skipped."""
    out: list[Problem] = []
    for ref in refs:
        try:
            p = build_problem(frame, ref, association=assoc, prior=truth, truth=truth,
                              range_value=range_value)
        except IndexError:  # problem._range_edges with fewer fixed points than tags
            continue
        if p.num_base == 0 or p.rotation_gauge:
            continue
        prior, cov = noisy_prior(p.truth, noise, rng)  # type: ignore[arg-type]
        out.append(dataclasses.replace(p, prior=prior, prior_cov=cov))
    return out


def problems_from_sequence(seq: AmberSequence, rng: np.random.Generator, stride: int = 5,
                           robot_refs: int = 1, noise: PriorNoise | None = None,
                           start: int = 0, max_ranges: int | None = 256) -> list[Problem]:
    """Training problems with noisy-truth priors from frames ``start, start + stride, ...``;
    at most ``max_ranges`` random ranges per frame (speed and dropout augmentation)."""
    noise = PriorNoise() if noise is None else noise
    out: list[Problem] = []
    lay = seq.layout
    n = lay.num_robots
    for t in range(start, len(seq), stride):
        frame, truth = seq.frame(t), _truth_poses(seq, t)
        assoc = seq.arrays["gt_bearing_robot"][t].astype(np.int64)
        refs = [REF_MAP] if lay.num_anchors else []
        if n >= 2:
            k = robot_refs if lay.num_anchors else max(robot_refs, 2)
            refs += [int(r) for r in rng.choice(n, size=min(k, n), replace=False)]
        keep = _keep_ranges(frame.ranges.valid, max_ranges, rng)
        values = None if keep is None else np.where(keep, frame.ranges.value, np.nan)
        out += noisy_truth_problems(frame, refs, assoc, truth, noise, rng, values)
    return out


def build_egat_samples(corpus_dir: str | os.PathLike, shards: Iterable[int], seed: int,
                       stride: int = 5, robot_refs: int = 1, noise: PriorNoise | None = None,
                       cache: str | os.PathLike | None = None,
                       max_ranges: int | None = 256) -> list[EGATSample]:
    """Samples of the given corpus shards (cached in ``cache`` when given)."""
    shards = list(shards)
    key = (str(corpus_dir), shards, seed, stride, robot_refs, noise, max_ranges)
    if cache is not None and Path(cache).is_file():
        blob = torch.load(cache, weights_only=False)
        if blob.get("key") == key:
            return blob["samples"]
    manifest = read_manifest(corpus_dir)
    samples: list[EGATSample] = []
    for k in shards:
        entry = manifest["shards"][k]
        seq = AmberSequence.load(Path(corpus_dir) / entry["file"])
        rng = np.random.default_rng([seed, k])
        for p in problems_from_sequence(seq, rng, stride, robot_refs, noise,
                                        int(rng.integers(stride)), max_ranges):
            samples.append(sample_from_problem(p, int(entry["scene_index"])))
    if cache is not None:
        atomic_write(Path(cache), lambda q: torch.save({"key": key, "samples": samples}, q))
    return samples


def collate_samples(samples: Sequence[EGATSample]) -> dict[str, object]:
    """One disjoint graph of the samples plus stacked truth / observable / tag truth."""
    x, e, index = batch_graphs([s.graph for s in samples])
    return {"x": x, "e": e, "index": index,
            "truth": torch.cat([s.truth for s in samples]),
            "observable": torch.cat([s.observable for s in samples]),
            "tag_truth": torch.cat([s.tag_truth for s in samples]),
            "tags": torch.tensor([s.tag_truth.shape[0] // max(s.truth.shape[0], 1)
                                  for s in samples])}


def _ml(err: Tensor, var: Tensor, mask: Tensor, lambda_d: float) -> Tensor:
    terms = (lambda_d * torch.log(var) + err.square() / var) * mask
    return terms.sum() / mask.sum().clamp(min=1.0)


def pose_loss(out: dict[str, Tensor], batch: dict[str, object],
              w: EGATLossWeights | None = None) -> tuple[Tensor, dict[str, float]]:
    """Eq. 5 without RPGO (module docstring) -> (loss, parts as floats)."""
    w = EGATLossWeights() if w is None else w
    truth, obs = batch["truth"], batch["observable"]
    tag_truth, tags = batch["tag_truth"], batch["tags"]
    assert isinstance(truth, Tensor) and isinstance(obs, Tensor)
    assert isinstance(tag_truth, Tensor) and isinstance(tags, Tensor)
    err = out["base_pose"] - truth
    err = torch.cat([err[:, :3], torch.atan2(torch.sin(err[:, 3:]), torch.cos(err[:, 3:]))], 1)
    n_b = max(truth.shape[0], 1)
    ml = _ml(err, out["base_var"], obs, w.lambda_d)
    mse = ((err[:, :3].square() * obs[:, :3]).sum() + w.yaw * (err[:, 3].square()
                                                              * obs[:, 3]).sum()) / n_b
    index = batch["index"]
    assert isinstance(index, dict)
    tag_obs = torch.repeat_interleave(obs[:, :3], tags[index["Base"]], 0)
    terr = out["moving_position"] - tag_truth
    tag_ml = _ml(terr, out["moving_var"], tag_obs, w.lambda_d)
    tag_mse = (terr.square() * tag_obs).sum() / max(terr.shape[0], 1)
    loss = w.ml * (ml + tag_ml) + w.mse * (mse + w.tag * tag_mse)
    return loss, {"ml": float(ml.detach()), "mse": float(mse.detach()),
                  "tag_mse": float(tag_mse.detach())}


def position_errors(poses: np.ndarray, truth: np.ndarray, observable: np.ndarray
                    ) -> np.ndarray:
    """(B,) Euclidean position error over the observable position axes."""
    d = (np.asarray(poses)[:, :3] - np.asarray(truth)[:, :3]) * np.asarray(observable)[:, :3]
    return np.linalg.norm(d, axis=1)


def egat_refine(model: HeteroEGAT, problems: list[Problem], batch_size: int = 256
                ) -> tuple[np.ndarray, np.ndarray]:
    """Batched EGAT inference on problems (priors and measurements as built).

    Returns:
        poses (P, Bmax, 4) and var (P, Bmax, 4) numpy float64 in each problem's reference
        frame (x, y, z, yaw); rows past a problem's ``num_base`` are NaN. Unobservable DoF keep
        the prior (zero correction) with their variance as predicted.
    """
    b_max = max((p.num_base for p in problems), default=0)
    poses = np.full((len(problems), b_max, 4), np.nan)
    var = np.full((len(problems), b_max, 4), np.nan)
    was_training = model.training
    model.eval()
    dtype = next(model.parameters()).dtype
    try:
        with torch.no_grad():
            for lo in range(0, len(problems), batch_size):
                chunk = [p for p in problems[lo:lo + batch_size]]
                todo = [k for k, p in enumerate(chunk) if p.num_base > 0]
                if not todo:
                    continue
                x, e, index = batch_graphs([graph_from_problem(chunk[k], dtype) for k in todo])
                out = model(x, e)
                bp, bv = out["base_pose"].double().numpy(), out["base_var"].double().numpy()
                rows = index["Base"].numpy()
                for g, k in enumerate(todo):
                    sel = rows == g
                    poses[lo + k, :chunk[k].num_base] = bp[sel]
                    var[lo + k, :chunk[k].num_base] = bv[sel]
    finally:
        model.train(was_training)
    return poses, var


def train_egat_epoch(model: HeteroEGAT, opt: torch.optim.Optimizer, samples: list[EGATSample],
                     rng: np.random.Generator, batch_size: int = 64,
                     weights: EGATLossWeights | None = None, max_batches: int | None = None,
                     clip: float = 5.0) -> float:
    """One pass over shuffled samples; returns the mean loss."""
    model.train()
    order = rng.permutation(len(samples))
    total, count = 0.0, 0
    for lo in range(0, len(order), batch_size):
        if max_batches is not None and count >= max_batches:
            break
        batch = collate_samples([samples[i] for i in order[lo:lo + batch_size]])
        x, e = batch["x"], batch["e"]
        assert isinstance(x, dict) and isinstance(e, dict)
        loss, _ = pose_loss(model(x, e), batch, weights)
        total, count = total + clipped_step(opt, loss, model.parameters(), clip), count + 1
    return total / max(count, 1)


def evaluate_egat(model: HeteroEGAT, samples: list[EGATSample], batch_size: int = 128,
                  weights: EGATLossWeights | None = None) -> dict[str, float]:
    """Mean loss and mean position error of prior and EGAT output over samples."""
    model.eval()
    losses, prior_err, egat_err, n = 0.0, 0.0, 0.0, 0
    with torch.no_grad():
        for lo in range(0, len(samples), batch_size):
            chunk = samples[lo:lo + batch_size]
            batch = collate_samples(chunk)
            x, e = batch["x"], batch["e"]
            assert isinstance(x, dict) and isinstance(e, dict)
            out = model(x, e)
            loss, _ = pose_loss(out, batch, weights)
            truth, obs = batch["truth"], batch["observable"]
            assert isinstance(truth, Tensor) and isinstance(obs, Tensor)
            losses += float(loss) * len(chunk)
            prior_err += float(position_errors(x["Base_prior"].numpy(), truth.numpy(),
                                               obs.numpy()).sum())
            egat_err += float(position_errors(out["base_pose"].numpy(), truth.numpy(),
                                              obs.numpy()).sum())
            n += truth.shape[0]
    model.train()
    return {"loss": losses / max(len(samples), 1), "prior_error": prior_err / max(n, 1),
            "egat_error": egat_err / max(n, 1), "count": float(n)}
