"""Range filter training: pretraining on corpus windows, one-trajectory fine-tuning, metrics.

Pretraining (:func:`range_windows`, :func:`train_range_epoch`): every corpus shard is cut into
windows of ``length`` frames (stride ``stride``) for every range slot; the causal filter runs over
the window from a fresh state and the range ML loss (eq. 6, :func:`~amber_loc.nn.range_filter.
range_nll`) is taken at every frame with a valid measurement against the true range
(``gt_range_true``). Sensor embeddings are OFF (a sensor-agnostic filter), as in the paper.

Fine-tuning (:func:`finetune_range_filter`): ONE trajectory, embeddings ON (they absorb the
pair-dependent bias), random crops of all slots at once.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from amber_env.checked import check_int
from amber_loc.data.corpus import read_manifest
from amber_loc.data.sequence import Sequence
from amber_loc.nn.range_filter import RangeFilter, range_nll
from amber_loc.nn.range_stream import filter_sequence, sensor_ids

from .optim import clipped_step

__all__ = ["RangeWindows", "range_windows", "sequence_windows", "train_range_epoch",
           "evaluate_range_windows", "finetune_range_filter", "range_rmse"]


@dataclass
class RangeWindows:
    """Per-slot windows: ``value``, ``valid``, ``truth`` (P, L), ``tx``, ``rx`` (P,) long,
    ``nlos`` (P, L) bool."""

    value: Tensor
    valid: Tensor
    truth: Tensor
    tx: Tensor
    rx: Tensor
    nlos: Tensor

    def __len__(self) -> int:
        return int(self.value.shape[0])

    def take(self, index: Tensor | np.ndarray) -> RangeWindows:
        idx = torch.as_tensor(index, dtype=torch.long)
        return RangeWindows(*(getattr(self, f)[idx] for f in
                              ("value", "valid", "truth", "tx", "rx", "nlos")))

    @staticmethod
    def cat(parts: list[RangeWindows]) -> RangeWindows:
        return RangeWindows(*(torch.cat([getattr(p, f) for p in parts]) for f in
                              ("value", "valid", "truth", "tx", "rx", "nlos")))


def sequence_windows(seq: Sequence, model: RangeFilter, length: int, stride: int,
                     min_valid: int = 4) -> RangeWindows:
    """Windows (slots x starts) of one sequence with at least ``min_valid`` valid ranges."""
    a = seq.arrays
    value = np.asarray(a["range_value"], np.float64)
    valid = np.asarray(a["range_valid"], bool) & np.isfinite(value) & (value >= 0)
    truth = np.asarray(a["gt_range_true"], np.float64)
    nlos = np.asarray(a["gt_range_nlos"], bool)
    t_len, m = value.shape
    tx, rx = sensor_ids(model, a["range_tx"], a["range_rx"])
    starts = list(range(0, max(t_len - length, 0) + 1, stride))
    if t_len < length or m == 0:
        starts = []
    parts = []
    for s in starts:
        sl = slice(s, s + length)
        parts.append((value[sl].T, valid[sl].T, truth[sl].T, nlos[sl].T))
    if not parts:
        empty = torch.zeros(0, length)
        return RangeWindows(empty, empty.bool(), empty, torch.zeros(0, dtype=torch.long),
                            torch.zeros(0, dtype=torch.long), empty.bool())
    v, ok, tr, nl = (np.concatenate([p[k] for p in parts]) for k in range(4))
    keep = ok.sum(1) >= min_valid
    reps = len(parts)
    return RangeWindows(torch.as_tensor(np.where(ok, v, 0.0)[keep], dtype=torch.float32),
                        torch.as_tensor(ok[keep]),
                        torch.as_tensor(truth_fill(tr, ok)[keep], dtype=torch.float32),
                        tx.repeat(reps)[torch.as_tensor(keep)],
                        rx.repeat(reps)[torch.as_tensor(keep)], torch.as_tensor(nl[keep]))


def truth_fill(truth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """True ranges with non-finite entries at invalid places set to 0."""
    return np.where(valid & np.isfinite(truth), truth, 0.0)


def range_windows(corpus_dir: str | os.PathLike, shards: Iterable[int], model: RangeFilter,
                  length: int = 64, stride: int = 32) -> RangeWindows:
    """Windows of every listed corpus shard (see :func:`sequence_windows`)."""
    manifest = read_manifest(corpus_dir)
    parts = []
    for k in shards:
        seq = Sequence.load(Path(corpus_dir) / manifest["shards"][k]["file"])
        w = sequence_windows(seq, model, length, stride)
        if len(w):
            parts.append(w)
    if not parts:
        raise ValueError(f"no range windows of length {length} in shards {list(shards)}")
    return RangeWindows.cat(parts)


def _loss(model: RangeFilter, w: RangeWindows) -> Tensor:
    d, var, _ = model.forward_sequence(w.value, w.valid, w.tx, w.rx)
    return range_nll(d, var, w.truth, w.valid)


def train_range_epoch(model: RangeFilter, opt: torch.optim.Optimizer, data: RangeWindows,
                      rng: np.random.Generator, batch_size: int = 512,
                      max_batches: int | None = None, clip: float = 5.0) -> float:
    """One shuffled pass (at most ``max_batches`` batches); returns the mean loss."""
    model.train()
    order = rng.permutation(len(data))
    total, count = 0.0, 0
    for lo in range(0, len(order), batch_size):
        if max_batches is not None and count >= max_batches:
            break
        loss = _loss(model, data.take(order[lo:lo + batch_size]))
        total, count = total + clipped_step(opt, loss, model.parameters(), clip), count + 1
    return total / max(count, 1)


def evaluate_range_windows(model: RangeFilter, data: RangeWindows, batch_size: int = 2048
                           ) -> dict[str, float]:
    """Mean eq.-6 loss and RMSE raw / filtered (all, LOS, NLOS) over valid window entries."""
    model.eval()
    loss_sum, n_sum = 0.0, 0
    sq: dict[str, list[Tensor]] = {"raw": [], "filt": []}
    nl: list[Tensor] = []
    with torch.no_grad():
        for lo in range(0, len(data), batch_size):
            w = data.take(np.arange(lo, min(lo + batch_size, len(data))))
            d, var, _ = model.forward_sequence(w.value, w.valid, w.tx, w.rx)
            n = int(w.valid.sum())
            loss_sum += float(range_nll(d, var, w.truth, w.valid)) * n
            n_sum += n
            sq["raw"].append((w.value - w.truth)[w.valid].square())
            sq["filt"].append((d - w.truth)[w.valid].square())
            nl.append(w.nlos[w.valid])
    model.train()
    nlos = torch.cat(nl)
    out = {"loss": loss_sum / max(n_sum, 1)}
    for k, v in sq.items():
        e = torch.cat(v)
        out[f"rmse_{k}"] = _rms(e)
        out[f"rmse_{k}_los"] = _rms(e[~nlos])
        out[f"rmse_{k}_nlos"] = _rms(e[nlos])
    return out


def _rms(sq: Tensor) -> float:
    return float(sq.mean().sqrt()) if sq.numel() else float("nan")


def range_rmse(model: RangeFilter | None, seq: Sequence) -> dict[str, float]:
    """RMSE (m) vs the true range of the raw (``model=None``) or streamed filtered ranges of
    ``seq``: all, LOS and NLOS valid entries, and ``*_clean`` without the simulated outliers
    (``gt_range_outlier``; the filter still sees them), plus counts."""
    a = seq.arrays
    raw = np.asarray(a["range_value"], np.float64)
    ok = np.asarray(a["range_valid"], bool) & np.isfinite(raw)
    value = raw if model is None else filter_sequence(model, seq)[0]
    truth = np.asarray(a["gt_range_true"], np.float64)
    nlos = np.asarray(a["gt_range_nlos"], bool)
    clean = ok & ~np.asarray(a["gt_range_outlier"], bool)
    err = np.where(ok, value - truth, np.nan)
    res = {}
    for name, sel in (("all", ok), ("los", ok & ~nlos), ("nlos", ok & nlos),
                      ("los_clean", clean & ~nlos), ("nlos_clean", clean & nlos)):
        e = err[sel]
        res[name] = float(np.sqrt(np.mean(e ** 2))) if e.size else float("nan")
        res[f"n_{name}"] = int(e.size)
    return res


def finetune_range_filter(model: RangeFilter, seq: Sequence, steps: int = 200,
                          lr: float = 1e-3, seed: int = 0, length: int = 64,
                          copy_model: bool = True) -> tuple[RangeFilter, dict[str, float]]:
    """Fine-tune on ONE trajectory with the sensor embeddings on.

    Every step takes a random crop of ``length`` frames of all range slots of ``seq`` and
    minimises eq. 6 against ``gt_range_true``. Returns the fine-tuned model (a copy unless
    ``copy_model=False``) and ``{"loss_first", "loss_last", "steps"}``.
    Raises:
        ValueError: bad steps / lr, or the sequence holds no valid range.
    """
    check_int("steps", steps, 0)
    if not lr > 0:
        raise ValueError(f"lr={lr!r} must be > 0")
    m = copy.deepcopy(model) if copy_model else model
    m.set_sensor_embeddings(True)
    length = min(length, len(seq))
    data = sequence_windows(seq, m, length, 1, min_valid=1)
    if not len(data):
        raise ValueError(f"sequence {seq.name!r} holds no valid range to fine-tune on")
    rng = np.random.default_rng(seed)
    opt = torch.optim.Adam(m.parameters(), lr=lr)
    m.train()
    first = last = float("nan")
    n_windows = len(data)
    batch = min(n_windows, 256)
    for k in range(steps):
        idx = torch.as_tensor(rng.choice(n_windows, batch, replace=False))
        loss = _loss(m, data.take(idx))
        last = clipped_step(opt, loss, m.parameters(), 5.0)
        first = last if k == 0 else first
    m.eval()
    return m, {"loss_first": first, "loss_last": last, "steps": float(steps)}
