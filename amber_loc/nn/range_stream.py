"""Frame-by-frame range filtering for trackers: :class:`RangeStream` and :func:`filter_sequence`.

:class:`RangeStream` keeps, per range slot ``m`` of the frames (M slots, fixed by the layout),
the :class:`~amber_loc.nn.range_filter.RangeFilter` state and the last ``window`` raw values and
validities. :meth:`RangeStream.update` runs ONE batched model call over all M slots per frame.

Two modes (same network, same weights):

* ``"incremental"`` (default): the GRU state is carried from frame to frame (one GRU step per
  frame; about 1 ms for a few hundred slots on one thread). The filter is causal, so this is the
  filter run over the whole stream since :meth:`RangeStream.reset`.
* ``"window"``: every frame re-runs the filter over the last ``window`` frames from a fresh state
  (the paper's fixed 50-frame window; ``window`` GRU steps per frame, ~50x slower).

Outputs per frame: the filtered range (M,) in metres, NaN where the slot has no valid finite
range this frame (``build_problem`` drops NaN range values, see ``problem._range_edges``), and its
standard deviation (M,) ``sqrt(lambda_d * var)`` (see :meth:`RangeFilter.sigma`), NaN where the
value is NaN. Sensor ids outside the embedding table are folded modulo its size (irrelevant while
the embeddings are off).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch

from amber_env.checked import check_int
from amber_env.measurements import MeasurementFrame
from amber_loc.data.sequence import Sequence

from .range_filter import FilterState, RangeFilter

__all__ = ["RangeStream", "filter_sequence", "sensor_ids"]

Mode = Literal["incremental", "window"]


def sensor_ids(model: RangeFilter, tx: np.ndarray, rx: np.ndarray
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Slot sensor ids (M,) as long tensors folded into ``[0, num_sensor_ids)``."""
    n = model.config.num_sensor_ids
    fold = [torch.as_tensor(np.mod(np.asarray(a, np.int64), n)) for a in (tx, rx)]
    return fold[0], fold[1]


def _clean(value: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    value = np.asarray(value, np.float64)
    ok = np.asarray(valid, bool) & np.isfinite(value) & (value >= 0)
    return np.where(ok, value, 0.0), ok


class RangeStream:
    """Streaming range filter over the range slots of successive frames (module docstring).

    Args:
        model: a :class:`RangeFilter` (its embeddings switch is used as set).
        window: frames kept per slot (and the window of ``mode="window"``); default 50.
        mode: ``"incremental"`` (carried GRU state) or ``"window"`` (re-run the last window).
    Raises:
        TypeError: model is not a RangeFilter. ValueError: bad window or mode.
    """

    def __init__(self, model: RangeFilter, window: int = 50, mode: Mode = "incremental") -> None:
        if not isinstance(model, RangeFilter):
            raise TypeError(f"model must be a RangeFilter, got {type(model).__name__}")
        check_int("window", window, 1, what="frames kept per slot")
        if mode not in ("incremental", "window"):
            raise ValueError(f"mode={mode!r}; allowed: 'incremental', 'window'")
        self.model, self.window, self.mode = model, window, mode
        self.reset()

    def reset(self) -> None:
        """Forget every slot (call at a new episode or a layout change)."""
        self._tx: np.ndarray | None = None
        self._rx: np.ndarray | None = None
        self._ids: tuple[torch.Tensor, torch.Tensor] | None = None
        self._state: FilterState | None = None
        self.values = np.zeros((0, 0))  # (window, M) raw values, oldest first
        self.valid = np.zeros((0, 0), bool)

    def _ensure_slots(self, frame: MeasurementFrame) -> None:
        tx, rx = np.asarray(frame.ranges.tx), np.asarray(frame.ranges.rx)
        if (self._tx is not None and self._rx is not None and np.array_equal(tx, self._tx)
                and np.array_equal(rx, self._rx)):
            return
        self.reset()
        self._tx, self._rx = tx.copy(), rx.copy()
        self._ids = sensor_ids(self.model, tx, rx)
        self.values = np.zeros((self.window, tx.size))
        self.valid = np.zeros((self.window, tx.size), bool)

    def update(self, frame: MeasurementFrame) -> tuple[np.ndarray, np.ndarray]:
        """Filter one frame -> (value (M,), sigma (M,)); NaN where the slot has no valid range."""
        self._ensure_slots(frame)
        value, ok = _clean(frame.ranges.value, frame.ranges.valid)
        self.values = np.roll(self.values, -1, axis=0)
        self.valid = np.roll(self.valid, -1, axis=0)
        self.values[-1], self.valid[-1] = value, ok
        if value.size == 0:
            return np.zeros(0), np.zeros(0)
        assert self._ids is not None
        tx, rx = self._ids
        dtype = self.model.sensor_embedding.weight.dtype
        with torch.no_grad():
            if self.mode == "incremental":
                d, v, self._state = self.model.step(torch.as_tensor(value, dtype=dtype),
                                                    torch.as_tensor(ok), tx, rx, self._state)
            else:
                dd, vv, _ = self.model.forward_sequence(
                    torch.as_tensor(self.values.T.copy(), dtype=dtype),
                    torch.as_tensor(self.valid.T.copy()), tx, rx)
                d, v = dd[:, -1], vv[:, -1]
            sigma = self.model.sigma(v)
        return _finish(d.double().numpy(), sigma.double().numpy(), ok)


def _finish(d: np.ndarray, sigma: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    good = ok & np.isfinite(d) & np.isfinite(sigma)
    return np.where(good, d, np.nan), np.where(good, sigma, np.nan)


def filter_sequence(model: RangeFilter, seq: Sequence, window: int = 50,
                    mode: Mode = "incremental") -> tuple[np.ndarray, np.ndarray]:
    """Offline filtering of a whole :class:`~amber_loc.data.sequence.Sequence`.

    Returns values (T, M) and sigma (T, M), NaN where a slot has no valid range that frame;
    equal to feeding the frames one by one to ``RangeStream(model, window, mode)``.
    """
    a = seq.arrays
    value, ok = _clean(a["range_value"], a["range_valid"])
    t_len, m = value.shape
    if m == 0 or t_len == 0:
        return np.zeros((t_len, m)), np.zeros((t_len, m))
    tx, rx = sensor_ids(model, a["range_tx"], a["range_rx"])
    dtype = model.sensor_embedding.weight.dtype
    r = torch.as_tensor(value.T.copy(), dtype=dtype)
    v_ok = torch.as_tensor(ok.T.copy())
    with torch.no_grad():
        if mode == "incremental":
            d, var, _ = model.forward_sequence(r, v_ok, tx, rx)
        else:
            d, var = _windowed(model, r, v_ok, tx, rx, window)
        sigma = model.sigma(var)
    return _finish(d.double().numpy().T, sigma.double().numpy().T, ok)


def _windowed(model: RangeFilter, r: torch.Tensor, ok: torch.Tensor, tx: torch.Tensor,
              rx: torch.Tensor, window: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Window mode offline: every frame from a fresh state over its last ``window`` frames
    (zero-padded at the start, as the stream's buffer). (M, T) -> (M, T), (M, T)."""
    m, t_len = r.shape
    pad_r = torch.cat([r.new_zeros(m, window - 1), r], 1)
    pad_ok = torch.cat([ok.new_zeros(m, window - 1), ok], 1)
    wins_r = pad_r.unfold(1, window, 1).reshape(m * t_len, window)
    wins_ok = pad_ok.unfold(1, window, 1).reshape(m * t_len, window)
    d, v, _ = model.forward_sequence(wins_r, wins_ok, tx.repeat_interleave(t_len),
                                     rx.repeat_interleave(t_len))
    return d[:, -1].reshape(m, t_len), v[:, -1].reshape(m, t_len)
