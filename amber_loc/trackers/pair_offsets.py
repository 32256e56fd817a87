"""Per-pair UWB range offsets: a calibration table and a tracker wrapper that applies it.

A deployment's radios give each (tx, rx) pair its own systematic offset (``UWBConfig.bias_std``
in the simulator; +0.17 to +0.49 m in the real recordings). One global bias, the suite's
standard calibration, removes their mean; :func:`pair_offsets` estimates each pair's own from a
trajectory with ground truth (median of measured minus true over valid, non-outlier ranges),
and :class:`PairOffsetTracker` subtracts them from every frame's ranges before its inner
tracker sees them (``pgo-pairs`` of the evaluation suite). Pairs the table lacks fall back to
the global bias. An AnyAmber model fine-tuned with ``FinetuneConfig.pair_offsets`` keeps such a
table (less the global bias, :meth:`PairOffsets.residual`) and its tracker applies it to every
frame (:func:`apply_offsets`). Useful where the offsets persist from the calibration trajectory
to the tracked one (the same radios: real recordings, or simulated scenes with
``UWBConfig.bias_seed``); where the simulator draws new biases every episode it helps some
scenes and hurts others (README, Targets, "Session 34").
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from amber_env.measurements import GroundTruth, MeasurementFrame

from .base import Estimate, Tracker

__all__ = ["PairOffsets", "pair_offsets", "range_errors", "PairOffsetTracker",
           "offset_sequence", "apply_offsets"]


class PairOffsets:
    """Offsets (m) per (tx, rx) sensor id pair, with ``default`` for the pairs not listed.

    Args:
        tx, rx: (P,) sensor ids; offsets: (P,) their offsets; default: the rest's.
    """

    def __init__(self, tx: np.ndarray, rx: np.ndarray, offsets: np.ndarray,
                 default: float) -> None:
        tx, rx = np.asarray(tx, np.int64), np.asarray(rx, np.int64)
        offsets = np.asarray(offsets, float)
        if not (tx.shape == rx.shape == offsets.shape and tx.ndim == 1):
            raise ValueError(f"PairOffsets: tx {tx.shape}, rx {rx.shape} and offsets "
                             f"{offsets.shape} must be equal 1-D shapes")
        if not (np.isfinite(offsets).all() and np.isfinite(default)):
            raise ValueError("PairOffsets: offsets and default must be finite")
        self.default = float(default)
        self.table = {(int(a), int(b)): float(o) for a, b, o in zip(tx, rx, offsets)}
        self._last: tuple[tuple[bytes, bytes], np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.table)

    def __call__(self, tx: np.ndarray, rx: np.ndarray) -> np.ndarray:
        """(M,) offset of each slot (tx, rx) (a copy; the last slots' lookup is cached: they
        stay fixed within an episode)."""
        key = (np.asarray(tx).tobytes(), np.asarray(rx).tobytes())
        if self._last is None or self._last[0] != key:
            off = np.array([self.table.get((int(a), int(b)), self.default)
                            for a, b in zip(tx, rx)], dtype=float)
            self._last = (key, off)
        return self._last[1].copy()

    def __repr__(self) -> str:
        return f"PairOffsets({len(self)} pairs, default={self.default:.3f})"

    def residual(self, bias: float) -> PairOffsets:
        """The same table less ``bias`` everywhere (the default too): what remains for a
        tracker that already subtracts one global bias."""
        keys = list(self.table)
        return PairOffsets(np.array([k[0] for k in keys], np.int64),
                           np.array([k[1] for k in keys], np.int64),
                           np.array([self.table[k] - bias for k in keys]), self.default - bias)

    def to_dict(self) -> dict[str, Any]:
        """JSON- and checkpoint-able form (:meth:`from_dict` reads it back)."""
        keys = list(self.table)
        return {"tx": [k[0] for k in keys], "rx": [k[1] for k in keys],
                "offsets": [self.table[k] for k in keys], "default": self.default}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PairOffsets:
        try:
            return cls(np.asarray(d["tx"], np.int64).reshape(-1),
                       np.asarray(d["rx"], np.int64).reshape(-1),
                       np.asarray(d["offsets"], float).reshape(-1), float(d["default"]))
        except (KeyError, TypeError) as err:
            raise ValueError(f"PairOffsets.from_dict: needs tx, rx, offsets, default ({err})"
                             ) from None


def _less(value: np.ndarray, valid: np.ndarray, off: np.ndarray) -> np.ndarray:
    """``value`` less ``off`` (broadcast over slots) where ``valid``, as it is elsewhere."""
    return np.where(valid, value - off, value)


def apply_offsets(frame: MeasurementFrame, offsets: PairOffsets) -> MeasurementFrame:
    """``frame`` with every valid range less its pair's offset (the frame is not changed)."""
    r = frame.ranges
    return replace(frame, ranges=replace(r, value=_less(r.value, r.valid,
                                                        offsets(r.tx, r.rx))))


def range_errors(seqs: list[Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The range slots (tx, rx) (M,) of recordings of one deployment, their errors measured
    minus true (T, M) and which to use (T, M: valid, not an outlier), frames of all ``seqs``
    stacked; ValueError when their slots differ."""
    first = seqs[0].arrays
    for s in seqs[1:]:
        if not (np.array_equal(s.arrays["range_tx"], first["range_tx"])
                and np.array_equal(s.arrays["range_rx"], first["range_rx"])):
            raise ValueError(f"pair offsets: trajectories {seqs[0].name!r} and {s.name!r} have "
                             "different range slots; fit the offsets on one deployment")
    err = np.concatenate([s.arrays["range_value"] - s.arrays["gt_range_true"] for s in seqs])
    ok = np.concatenate([s.arrays["range_valid"] & ~s.arrays["gt_range_outlier"] for s in seqs])
    return first["range_tx"], first["range_rx"], err, ok


def pair_offsets(tx: np.ndarray, rx: np.ndarray, error: np.ndarray, ok: np.ndarray,
                 default: float, min_count: int = 5) -> PairOffsets:
    """Median range error per slot of a recording: ``tx``, ``rx`` (M,) the slots' pairs,
    ``error`` (T, M) measured minus true, ``ok`` (T, M) the ranges to use (valid, not an
    outlier); slots with fewer than ``min_count`` of them keep ``default``."""
    err = np.where(ok, error, np.nan)
    count = ok.sum(0)
    keep = count >= min_count
    med = np.full(err.shape[1], float(default))
    if keep.any():
        med[keep] = np.nanmedian(err[:, keep], axis=0)
    return PairOffsets(np.asarray(tx)[keep], np.asarray(rx)[keep], med[keep], default)


class PairOffsetTracker:
    """``inner`` fed every frame with each range less its pair's offset (``inner`` should
    then run with zero bias of its own)."""

    def __init__(self, inner: Tracker, offsets: PairOffsets) -> None:
        self.inner, self.offsets = inner, offsets
        self.name = f"{inner.name}-pairs"

    def reset(self) -> None:
        self.inner.reset()

    def update(self, frame: MeasurementFrame, truth: GroundTruth | None = None) -> Estimate:
        return self.inner.update(apply_offsets(frame, self.offsets), truth)


def offset_sequence(seq: Any, offsets: PairOffsets) -> Any:
    """A copy of the :class:`~amber_loc.data.sequence.Sequence` ``seq`` whose valid ranges are
    less their pair's offset (what :class:`PairOffsetTracker` feeds its inner tracker, for a
    whole recording: fine-tuning on the ranges the tracker will see)."""
    from ..data.sequence import Sequence
    a = seq.arrays
    value = _less(a["range_value"], a["range_valid"], offsets(a["range_tx"], a["range_rx"]))
    return Sequence(seq.name, {**a, "range_value": value.astype(a["range_value"].dtype)},
                    dict(seq.meta))
