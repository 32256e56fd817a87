"""RangeStream: streaming equals offline filtering, NaN exactly where no valid range, speed."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from amber_loc.data.scenes import simulate
from amber_loc.nn.range_filter import RangeFilter, RangeFilterConfig
from amber_loc.nn.range_stream import RangeStream, filter_sequence

pytestmark = pytest.mark.usefixtures("torch_one_thread")  # conftest


@pytest.fixture(scope="module")
def seq():
    return simulate("lab-nlos", "test", 40)


def model(window: int = 12) -> RangeFilter:
    torch.manual_seed(0)
    return RangeFilter(RangeFilterConfig(window=window)).eval()


@pytest.mark.parametrize("mode", ["incremental", "window"])
def test_stream_equals_offline_and_nan_pattern(seq, mode: str) -> None:
    m = model()
    stream = RangeStream(m, window=12, mode=mode)  # type: ignore[arg-type]
    out = [stream.update(seq.frame(t)) for t in range(len(seq))]
    values = np.stack([o[0] for o in out])
    sigma = np.stack([o[1] for o in out])
    off_v, off_s = filter_sequence(m, seq, window=12, mode=mode)  # type: ignore[arg-type]
    np.testing.assert_allclose(values, off_v, atol=1e-4, equal_nan=True)
    np.testing.assert_allclose(sigma, off_s, atol=1e-5, equal_nan=True)
    a = seq.arrays
    ok = a["range_valid"] & np.isfinite(a["range_value"])
    np.testing.assert_array_equal(np.isfinite(values), ok)
    assert (sigma[ok] > 0).all()
    # an untrained filter starts close to the raw value (correction head scaled down)
    assert np.nanmedian(np.abs(values - a["range_value"])[ok]) < 0.5


def test_reset_and_layout_change(seq) -> None:
    m = model()
    stream = RangeStream(m, window=12)
    first = [stream.update(seq.frame(t))[0] for t in range(5)]
    stream.reset()
    again = [stream.update(seq.frame(t))[0] for t in range(5)]
    np.testing.assert_allclose(np.stack(first), np.stack(again), equal_nan=True)
    other = simulate("sim-circle", "test", 3)
    v, s = stream.update(other.frame(0))  # new slots: the stream restarts by itself
    assert v.shape == s.shape == (other.frame(0).ranges.value.size,)


def test_never_nan_for_valid_garbage(seq) -> None:
    """Huge, zero and repeated values on valid slots still give finite outputs there."""
    m = model()
    stream = RangeStream(m, window=12)
    frame = seq.frame(0)
    rng = np.random.default_rng(0)
    for k in range(20):
        r = frame.ranges
        value = np.where(rng.random(r.value.shape) < 0.3, 1e4, r.value) if k % 2 else r.value
        value = np.where(rng.random(r.value.shape) < 0.2, np.nan, value)
        f = frame.__class__(frame.step, frame.time, frame.layout,
                            r.__class__(r.tx, r.rx, value, r.valid), frame.bearings,
                            frame.odometry)
        v, s = stream.update(f)
        ok = r.valid & np.isfinite(value)
        assert np.isfinite(v[ok]).all() and np.isfinite(s[ok]).all()
        assert np.isnan(v[~ok]).all()


def test_bad_arguments() -> None:
    with pytest.raises(TypeError):
        RangeStream(object())  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        RangeStream(model(), window=0)
    with pytest.raises(ValueError):
        RangeStream(model(), mode="batch")  # type: ignore[arg-type]


def test_incremental_step_is_fast() -> None:
    """One GRU step for 300 slots (16 robots x 2 tags + 8 anchors scale)."""
    m = RangeFilter().eval()
    p = 300
    st = None
    val, ok = torch.rand(p) * 10, torch.ones(p, dtype=torch.bool)
    ids = torch.zeros(p, dtype=torch.long)
    with torch.no_grad():
        for _ in range(3):
            _, _, st = m.step(val, ok, ids, ids, st)
        t0 = time.perf_counter()
        for _ in range(20):
            _, _, st = m.step(val, ok, ids, ids, st)
    ms = (time.perf_counter() - t0) / 20 * 1e3
    print(f"{ms:.2f} ms per frame for {p} slots")
    assert ms < 25.0  # generous: shared CPU; ~2-3 ms unloaded
