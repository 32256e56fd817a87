"""Tests of the Sensor-Embedded GRU range filter and its range ML loss (eq. 6)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from amber_loc.nn import DEFAULT_LAMBDA_D, RangeFilter, RangeFilterConfig, range_nll

W = 16


def small_filter(**kw: object) -> RangeFilter:
    torch.manual_seed(0)
    fields: dict[str, object] = {"window": W, "num_sensor_ids": 6}
    fields.update(kw)
    return RangeFilter(RangeFilterConfig(**fields))  # type: ignore[arg-type]


def inputs(p: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    ranges = 5.0 + torch.randn(p, W, generator=g)
    mask = torch.rand(p, W, generator=g) > 0.2
    tx = torch.randint(0, 6, (p,), generator=g)
    rx = torch.randint(0, 6, (p,), generator=g)
    return ranges, mask, tx, rx


def test_shapes_dtypes_and_positive_variance() -> None:
    m = small_filter()
    d, v = m(*inputs(7))
    assert d.shape == v.shape == (7,)
    assert d.dtype == v.dtype == torch.float32
    assert bool((v > 0).all()) and bool((v <= m.config.var_max).all())
    assert torch.isfinite(d).all() and torch.isfinite(v).all()
    # the defaults are the paper's: 50 frames, 3-layer GRU with hidden 64
    c = RangeFilterConfig()
    assert (c.window, c.layers, c.hidden, c.conv_channels) == (50, 3, 64, (32, 64, 64, 64))
    assert "embeddings=off" in repr(RangeFilter(c)) and "gru=3x64" in repr(RangeFilter(c))


def test_window_sequence_and_step_agree() -> None:
    # the causal filter: the window form is the sequence form's last output; carrying the state
    # frame by frame gives the same numbers as one call over the whole stream
    m = small_filter()
    ranges, mask, tx, rx = inputs(5)
    d_seq, v_seq, _ = m.forward_sequence(ranges, mask, tx, rx)
    d_win, v_win = m(ranges, mask, tx, rx)
    torch.testing.assert_close(d_win, d_seq[:, -1])
    torch.testing.assert_close(v_win, v_seq[:, -1])
    state = None
    for t in range(W):
        d, v, state = m.step(ranges[:, t], mask[:, t], tx, rx, state)
        torch.testing.assert_close(d, d_seq[:, t])
        torch.testing.assert_close(v, v_seq[:, t])
    # two halves with the carried state equal one pass
    d1, _, st = m.forward_sequence(ranges[:, :7], mask[:, :7], tx, rx)
    d2, _, _ = m.forward_sequence(ranges[:, 7:], mask[:, 7:], tx, rx, st)
    torch.testing.assert_close(torch.cat([d1, d2], 1), d_seq)


def test_empty_batch() -> None:
    m = small_filter()
    ranges, mask, tx, rx = inputs(0)
    d, v = m(ranges, mask, tx, rx)
    assert d.shape == v.shape == (0,)
    loss = range_nll(d, v, torch.zeros(0), torch.zeros(0, dtype=torch.bool))
    assert float(loss) == 0.0


def test_all_invalid_window_finite_and_invalid_values_ignored() -> None:
    m = small_filter(use_sensor_embeddings=True)
    ranges, mask, tx, rx = inputs(4)
    mask[0] = False
    ranges[0] = float("nan")
    d, v = m(ranges, mask, tx, rx)
    assert torch.isfinite(d).all() and torch.isfinite(v).all() and bool((v > 0).all())
    # whatever sits under an invalid entry does not matter
    garbage = torch.where(mask, ranges, torch.full_like(ranges, 1e6))
    d2, v2 = m(garbage, mask, tx, rx)
    torch.testing.assert_close(d, d2)
    torch.testing.assert_close(v, v2)


def test_shift_equivariance_without_embeddings() -> None:
    # centring on the last valid value: shifting every range shifts the output by the same amount
    m = small_filter()
    ranges, mask, tx, rx = inputs(5)
    d, v = m(ranges, mask, tx, rx)
    d2, v2 = m(ranges + 3.0, mask, tx, rx)
    torch.testing.assert_close(d2, d + 3.0)
    torch.testing.assert_close(v2, v)


def test_sensor_embedding_switch() -> None:
    m = small_filter()
    ranges, mask, tx, rx = inputs(5)
    other_tx, other_rx = (tx + 1) % 6, (rx + 2) % 6
    d_off, v_off = m(ranges, mask, tx, rx)
    d_off2, v_off2 = m(ranges, mask, other_tx, other_rx)
    torch.testing.assert_close(d_off, d_off2)
    torch.testing.assert_close(v_off, v_off2)
    m.set_sensor_embeddings(True)
    assert "embeddings=on" in repr(m)
    d_on, _ = m(ranges, mask, tx, rx)
    d_on2, _ = m(ranges, mask, other_tx, other_rx)
    assert (d_on - d_on2).abs().max() > 1e-4
    # the embedding is a sum, symmetric in (tx, rx)
    torch.testing.assert_close(m(ranges, mask, rx, tx)[0], d_on)


def test_bad_sensor_id_raises() -> None:
    m = small_filter()
    ranges, mask, tx, rx = inputs(3)
    rx[1] = 6
    with pytest.raises(ValueError, match=r"sensor id 6 .*size 6"):
        m(ranges, mask, tx, rx)
    rx[1] = -1
    with pytest.raises(ValueError, match="sensor id -1"):
        m(ranges, mask, tx, rx)
    with pytest.raises(ValueError, match="integer"):
        m(ranges, mask, tx.float(), rx)
    with pytest.raises(ValueError, match="shape"):
        m(ranges[:, :-1], mask[:, :-1], tx, rx)


@pytest.mark.parametrize(
    "fields",
    [
        {"window": 0},
        {"hidden": -1},
        {"layers": 1.5},
        {"num_sensor_ids": True},
        {"scale": 0.0},
        {"scale": float("inf")},
        {"conv_channels": ()},
        {"conv_channels": [32, 64]},
        {"head_hidden": (32, 0)},
        {"var_min": 0.0},
        {"var_min": 10.0, "var_max": 1.0},
        {"center": "median"},
        {"embedding_init_std": -0.1},
    ],
)
def test_config_validation(fields: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        RangeFilterConfig(**fields)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "fields, words",
    [
        ({"window": 0}, ["RangeFilterConfig.window=0", "[1, inf]"]),  # num
        ({"use_sensor_embeddings": 1}, ["RangeFilterConfig.use_sensor_embeddings=1", "bool"]),
        ({"center": "median"}, ["RangeFilterConfig.center='median'", "'last', 'mean'"]),
        ({"var_min": 10.0, "var_max": 1.0},  # cross-field
         ["RangeFilterConfig.var_min=10.0", "var_max=1.0", "var_min < var_max"]),
        ({"head_hidden": (32, 0)},
         ["RangeFilterConfig.head_hidden=(32, 0)", "integers in [1, inf]"]),
        ({"conv_channels": ()}, ["RangeFilterConfig.conv_channels=()", "non-empty"]),
    ],
)
def test_config_errors_name_field_value_and_rule(fields: dict[str, object],
                                                 words: list[str]) -> None:
    with pytest.raises(ValueError) as err:
        RangeFilterConfig(**fields)  # type: ignore[arg-type]
    for w in words:
        assert w in str(err.value), (w, str(err.value))
    assert RangeFilterConfig(scale=2, var_max=1).scale == 2  # ints still pass for floats


def test_config_frozen_from_config_and_reset() -> None:
    cfg = RangeFilterConfig(window=W, num_sensor_ids=6, center="mean")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.window = 3  # type: ignore[misc]
    m = RangeFilter.from_config(cfg)
    m2 = RangeFilter.from_config({**m.config_dict(), "conv_channels": [32, 64, 64, 64]})
    assert m2.config == cfg
    before = [p.detach().clone() for p in m.parameters()]
    m.reset_parameters()
    changed = [not torch.equal(a, b) for a, b in zip(before, m.parameters())]
    assert all(changed)
    d, v = m(*inputs(3))
    assert torch.isfinite(d).all() and bool((v > 0).all())


def test_range_nll_values_and_empty_mask() -> None:
    pred = torch.tensor([1.0, 2.0, 3.0], requires_grad=True)
    var = torch.tensor([0.5, 2.0, 4.0], requires_grad=True)
    target = torch.tensor([1.5, float("nan"), 1.0])
    mask = torch.tensor([True, False, True])
    loss = range_nll(pred, var, target, mask)
    lam = DEFAULT_LAMBDA_D
    expected = (lam * torch.log(torch.tensor(0.5)) + 0.25 / 0.5
                + lam * torch.log(torch.tensor(4.0)) + 4.0 / 4.0) / 2
    torch.testing.assert_close(loss, expected)
    loss.backward()
    assert pred.grad is not None and var.grad is not None
    assert torch.isfinite(pred.grad).all() and float(pred.grad[1]) == 0.0
    assert lam == 0.04

    p2 = torch.tensor([1.0, 2.0], requires_grad=True)
    nan2 = torch.full((2,), float("nan"))
    empty = range_nll(p2, torch.ones(2), nan2, torch.zeros(2, dtype=torch.bool))
    assert float(empty.detach()) == 0.0 and empty.requires_grad
    empty.backward()
    assert p2.grad is not None and bool((p2.grad == 0).all())
    with pytest.raises(ValueError):
        range_nll(pred, var, target[:2])
    with pytest.raises(ValueError):
        range_nll(pred, var, target, mask, lambda_d=0.0)


def make_task(
    g: torch.Generator, n: int, bias: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Smooth true ranges; measurements = truth + per-sensor bias sum + noise, 10% dropouts."""
    n_ids = bias.numel()
    tx = torch.randint(0, n_ids, (n,), generator=g)
    rx = (tx + torch.randint(1, n_ids, (n,), generator=g)) % n_ids
    t = torch.arange(W, dtype=torch.float32)
    d0 = 2.0 + 8.0 * torch.rand(n, 1, generator=g)
    amp = 0.5 * torch.rand(n, 1, generator=g)
    freq = 0.05 + 0.1 * torch.rand(n, 1, generator=g)
    phase = 6.28 * torch.rand(n, 1, generator=g)
    truth = d0 + amp * torch.sin(freq * t + phase)
    meas = truth + (bias[tx] + bias[rx])[:, None] + 0.05 * torch.randn(n, W, generator=g)
    mask = torch.rand(n, W, generator=g) > 0.1
    mask[:, -1] = True  # the newest frame is measured, so the raw error is defined
    meas = torch.where(mask, meas, torch.full_like(meas, float("nan")))
    return meas, mask, tx, rx, truth[:, -1]




def train(embeddings: bool, steps: int = 120) -> tuple[float, float, float, float, float]:
    """Returns raw MAE, filtered MAE before/after, NLL before/after on a held-out batch."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    n_ids = 6
    bias = 0.3 * (2 * torch.rand(n_ids, generator=g) - 1)
    m = RangeFilter(RangeFilterConfig(window=W, num_sensor_ids=n_ids,
                                      use_sensor_embeddings=embeddings))
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    ev = make_task(g, 512, bias)

    def evaluate() -> tuple[float, float]:
        with torch.no_grad():
            d, v = m(*ev[:4])
            return float((d - ev[4]).abs().mean()), float(range_nll(d, v, ev[4]))

    raw_mae = float((ev[0][:, -1] - ev[4]).abs().mean())
    mae0, nll0 = evaluate()
    for _ in range(steps):
        ranges, mask, tx, rx, target = make_task(g, 128, bias)
        d, v = m(ranges, mask, tx, rx)
        loss = range_nll(d, v, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    mae1, nll1 = evaluate()
    return raw_mae, mae0, mae1, nll0, nll1


def test_learning_removes_noise_and_pair_bias(torch_one_thread: None) -> None:
    raw_mae, mae0, mae_on, nll0, nll1 = train(embeddings=True)
    # raw ~0.18 m (bias + noise); filtered ~0.04 m after 120 Adam steps
    assert mae_on < 0.5 * raw_mae, (raw_mae, mae0, mae_on)
    assert nll1 < nll0 - 0.1, (nll0, nll1)
    # a sensor-agnostic filter cannot know the pair bias: the embeddings are what learn it
    _, _, mae_off, _, _ = train(embeddings=False)
    assert mae_on < 0.6 * mae_off, (mae_on, mae_off)
    print(f"raw {raw_mae:.3f} m, init {mae0:.3f} m, on {mae_on:.3f} m, off {mae_off:.3f} m, "
          f"nll {nll0:.3f} -> {nll1:.3f}")
