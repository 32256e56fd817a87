"""The compiled range-odometry loops against their NumPy reference versions (float64)."""

from __future__ import annotations

import numpy as np
import pytest

from amber_loc.trackers import range_odometry as ro
from amber_loc.trackers import range_odometry_kernels as kernels

pytestmark = pytest.mark.skipif(not kernels.COMPILED, reason="numba not installed")


def _window(rng: np.random.Generator, pairs: int, frames: int, missing: float = 0.2):
    """Random pair tracks (J, W) and noisy ranges of a random true start, some missing."""
    steps = rng.normal(0.0, 0.1, (2, pairs, frames)) + 1j * rng.normal(0.0, 0.1, (2, pairs,
                                                                                    frames))
    a, b = np.cumsum(steps[0], 1), np.cumsum(steps[1], 1)
    a, b = a - a[:, :1], b - b[:, :1]
    g = rng.uniform(-3, 3, pairs) + 1j * rng.uniform(-3, 3, pairs)
    psi = rng.uniform(-np.pi, np.pi, pairs)
    r = np.abs(g[:, None] + np.exp(1j * psi)[:, None] * b - a) + rng.normal(0, 0.05, a.shape)
    r[rng.random(r.shape) < missing] = np.nan
    return a, b, r


@pytest.mark.parametrize("pairs,frames", [(1, 4), (3, 20), (7, 50)])
def test_refine_starts_matches_numpy(pairs: int, frames: int) -> None:
    a, b, r = _window(np.random.default_rng(pairs * 100 + frames), pairs, frames)
    r[0, : frames // 2] = np.nan  # a sparse pair beside dense ones
    ref = ro.refine_numpy(a, b, r, 0.2, 6)
    got = kernels.refine_starts(a, b, r, ro.GRID, 0.2, 6)
    for x, y in zip(got, ref):
        assert x.shape == y.shape == (pairs, ro.GRID.size)
    assert np.allclose(got[0], ref[0], rtol=1e-7, atol=1e-7)
    assert np.allclose(np.exp(1j * got[1]), np.exp(1j * ref[1]), atol=1e-7)
    assert np.allclose(got[2], ref[2], rtol=1e-7, atol=1e-10)


def test_refine_starts_without_ranges_stays_finite() -> None:
    a, b, r = _window(np.random.default_rng(1), 2, 6, missing=1.0)
    g, psi, cost = kernels.refine_starts(a, b, r, ro.GRID, 0.2, 6)
    ref = ro.refine_numpy(a, b, r, 0.2, 6)
    assert np.array_equal(g, ref[0]) and np.array_equal(cost, ref[2])  # all zero
    assert np.allclose(psi, ref[1]) and np.isfinite(psi).all()
    empty = kernels.refine_starts(a[:0], b[:0], r[:0], ro.GRID, 0.2, 6)
    assert [x.shape for x in empty] == [(0, ro.GRID.size)] * 3


def test_hit_counts_match_numpy() -> None:
    rng = np.random.default_rng(7)
    j, m, w, k = 5, 16, 30, 4
    a, b, _ = _window(rng, j, w)
    g = rng.uniform(-3, 3, (j, m)) + 1j * rng.uniform(-3, 3, (j, m))
    psi = rng.uniform(-np.pi, np.pi, (j, m))
    ya, yb = rng.normal(0, 0.5, (j, w)), rng.normal(0, 0.5, (j, w))
    # detections near the true azimuths of half the starts, the rest random or missing
    d = g[:, :1, None] + np.exp(1j * psi[:, :1, None]) * b[:, None] - a[:, None]
    det_ref = rng.uniform(-np.pi, np.pi, (j, w, k))
    det_ref[..., 0] = np.angle(d[:, 0]) - ya + rng.normal(0, 0.05, (j, w))
    det = rng.uniform(-np.pi, np.pi, (j, w, k))
    det_ref[rng.random(det_ref.shape) < 0.3] = np.nan
    det[rng.random(det.shape) < 0.5] = np.nan
    ref = ro.bearing_hits_numpy(g, psi, a, ya, b, yb, det_ref, det)
    got = kernels.hit_counts(g, psi, a, ya, b, yb, det_ref, det, float(np.radians(5.0)))
    assert got.shape == (j, m) and np.array_equal(got, ref)
    assert ref[:, 0].sum() > ref[:, 1:].mean(1).sum()  # the planted start is found


def test_fit_pairs_same_with_and_without_kernels(monkeypatch) -> None:
    rng = np.random.default_rng(3)
    a, b, r = _window(rng, 6, 40)
    ya, yb = rng.normal(0, 0.3, (2, 6, 40))
    dets = rng.uniform(-np.pi, np.pi, (2, 6, 40, 3))
    fast = ro.fit_pairs(a, b, r, bearings=(ya, yb, dets[0], dets[1]))
    monkeypatch.setattr(ro, "USE_KERNELS", False)
    slow = ro.fit_pairs(a, b, r, bearings=(ya, yb, dets[0], dets[1]))
    for name in ("g", "psi", "rms", "cost", "cov"):
        assert np.allclose(getattr(fast, name), getattr(slow, name), rtol=1e-6, atol=1e-9), name
    assert np.array_equal(fast.hits, slow.hits) and np.array_equal(fast.count, slow.count)
