"""Sensor-Embedded GRU range filter (paper section IV-B, Fig. 5) and its range ML loss (eq. 6).

For every sensor pair ``p = (tx, rx)`` the filter reads a window of the last ``W`` raw ranges
``r_p[1..W]`` (oldest first, paper: ``W = 50`` frames) with a validity mask ``m_p[1..W]`` and
predicts the denoised, de-biased range of the newest frame together with its variance::

    c_p      = r_p[last valid frame]                    (0 when the window holds no valid range)
    x_p[t]   = (m_p[t] (r_p[t] - c_p) / s,  m_p[t])     two input channels, s = ``scale`` metres
    f_p[t]   = ConvMLP(x_p[t])                          pointwise (kernel 1) 1-D convolutions
    h_p      = GRU(f_p[1..W])[W] + [E(tx) + E(rx)]      E: sensor embedding table (fine-tuning)
    d_hat_p  = c_p + s * head_d(h_p)                    metres
    u_hat_p  = min(u_min + softplus(head_u(h_p)), u_max)   m^2, in [u_min, u_max] = [1e-4, 10]

Centring on the last valid value (rather than the mean of the valid values; ``center="mean"``
selects that) makes the network predict a correction to the newest measurement, independent of
the absolute distance; the division by ``s`` keeps the features of order one. The mask is an
input channel, so missing data is explicit and never confused with a range equal to ``c_p``.
The authors' public code feeds raw metres in one channel instead; the output is in metres either
way. The sensor embeddings are off during pretraining (a sensor-agnostic filter) and on during
per-scene fine-tuning, where ``E(tx) + E(rx)`` absorbs the pair-dependent ranging bias.

The range loss (eq. 6) is the one-dimensional maximum-likelihood loss over the valid targets D::

    L_range = 1/|D| sum_{i in D}  lambda_d log(u_hat_i) + (d_i - d_hat_i)^2 / u_hat_i

with ``lambda_d = 0.04`` (paper appendix, inherited from Mr. Virgil; public-code-facts "log-det
coefficient 0.04"). Note that for ``lambda_d != 1`` its minimiser over ``u_hat`` is
``e^2 / lambda_d``, so ``u_hat`` is a variance only up to that factor (25 for 0.04).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["RangeFilter", "RangeFilterConfig", "range_nll", "DEFAULT_LAMBDA_D"]

DEFAULT_LAMBDA_D = 0.04
"""Log-variance coefficient of eq. 6 (paper appendix: lambda_d = 0.04)."""


@dataclass(frozen=True)
class RangeFilterConfig:
    """Hyperparameters of :class:`RangeFilter` (defaults: paper / authors' code).

    Attributes:
        window: frames per input window W (paper: 50).
        scale: metres per normalised unit s (inputs are divided by it, outputs multiplied).
        conv_channels: output widths of the pointwise convolutions (input has 2 channels).
        hidden: GRU hidden size, also the sensor embedding width.
        layers: GRU layers.
        head_hidden: hidden widths of each of the two heads (range, variance).
        num_sensor_ids: rows of the sensor embedding table; ids must lie in [0, num_sensor_ids).
        use_sensor_embeddings: initial state of the switch (False: pretraining, sensor-agnostic).
        var_min, var_max: variance bounds in m^2 (authors: [1e-4, 10]).
        center: "last" (last valid value of the window) or "mean" (mean of the valid values).
        embedding_init_std: std of the normal initialisation of the embedding table.
    """

    window: int = 50
    scale: float = 10.0
    conv_channels: tuple[int, ...] = (32, 64, 64, 64)
    hidden: int = 64
    layers: int = 3
    head_hidden: tuple[int, ...] = (32, 16)
    num_sensor_ids: int = 64
    use_sensor_embeddings: bool = False
    var_min: float = 1e-4
    var_max: float = 10.0
    center: Literal["last", "mean"] = "last"
    embedding_init_std: float = 0.1

    def __post_init__(self) -> None:
        def positive_int(name: str, value: Any) -> None:
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"RangeFilterConfig.{name} must be a positive int, got {value!r}")

        for name in ("window", "hidden", "layers", "num_sensor_ids"):
            positive_int(name, getattr(self, name))
        for name in ("conv_channels", "head_hidden"):
            widths = getattr(self, name)
            if not isinstance(widths, tuple):
                raise ValueError(f"RangeFilterConfig.{name} must be a tuple, got {widths!r}")
            for w in widths:
                positive_int(name, w)
        if not self.conv_channels:
            raise ValueError("RangeFilterConfig.conv_channels must not be empty")
        if not (isinstance(self.scale, int | float) and 0 < self.scale < float("inf")):
            raise ValueError(f"RangeFilterConfig.scale must be finite and > 0, got {self.scale!r}")
        if not (0 < self.var_min < self.var_max < float("inf")):
            raise ValueError(
                f"RangeFilterConfig needs 0 < var_min < var_max < inf, got "
                f"var_min={self.var_min!r}, var_max={self.var_max!r}"
            )
        if self.center not in ("last", "mean"):
            raise ValueError(
                f"RangeFilterConfig.center must be 'last' or 'mean', got {self.center!r}"
            )
        if not isinstance(self.use_sensor_embeddings, bool):
            raise ValueError("RangeFilterConfig.use_sensor_embeddings must be a bool")
        if not self.embedding_init_std >= 0:
            raise ValueError(
                "RangeFilterConfig.embedding_init_std must be >= 0, "
                f"got {self.embedding_init_std!r}"
            )


def _mlp_head(width_in: int, hidden: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for w in hidden:
        layers += [nn.Linear(width_in, w), nn.ReLU()]
        width_in = w
    layers.append(nn.Linear(width_in, 1))
    return nn.Sequential(*layers)


class RangeFilter(nn.Module):
    """Sensor-Embedded GRU range filter (SuperGlue-style pipeline, P pairs, window W).

    Pipeline:
        1. Normalise: centre ``c`` (P,) = last valid range of each window (``center="mean"``:
           mean of the valid ranges; 0 for an all-invalid window); features
           ``where(mask, (ranges - c) / scale, 0)`` (P, W) stacked with ``mask`` -> (P, 2, W).
           Invalid entries may hold anything (NaN included); they never reach the network.
        2. Pointwise (kernel-1) ``Conv1d`` 2 -> 32 -> 64 -> 64 -> 64, each followed by ReLU
           -> (P, 64, W), transposed to (P, W, 64).
        3. ``layers``-layer GRU (hidden 64, batch first) over the window; last time step's output
           -> (P, 64).
        4. If ``use_sensor_embeddings``: add ``E(tx) + E(rx)`` with ``E = nn.Embedding(
           num_sensor_ids, 64)`` -> (P, 64). Ids are checked either way (ValueError).
        5. Two MLP heads 64 -> 32 -> 16 -> 1 (ReLU): range ``c + scale * head_d`` (P,) in metres,
           variance ``min(var_min + softplus(head_u), var_max)`` (P,) in m^2, positive by
           construction (softplus + floor, then the authors' upper clamp at 10).

    Shapes:
        ranges (P, W) float, mask (P, W) bool, tx (P,) long, rx (P,) long
        -> range (P,), var (P,) in the parameters' dtype. P = 0 gives empty outputs.
    """

    def __init__(self, config: RangeFilterConfig | None = None) -> None:
        super().__init__()
        cfg = RangeFilterConfig() if config is None else config
        if not isinstance(cfg, RangeFilterConfig):
            raise ValueError(f"config must be a RangeFilterConfig, got {type(cfg).__name__}")
        self.config = cfg
        self.use_sensor_embeddings = cfg.use_sensor_embeddings
        convs: list[nn.Module] = []
        width = 2
        for w in cfg.conv_channels:
            convs += [nn.Conv1d(width, w, kernel_size=1), nn.ReLU()]
            width = w
        self.encoder = nn.Sequential(*convs)
        self.gru = nn.GRU(width, cfg.hidden, num_layers=cfg.layers, batch_first=True)
        self.sensor_embedding = nn.Embedding(cfg.num_sensor_ids, cfg.hidden)
        self.range_head = _mlp_head(cfg.hidden, cfg.head_hidden)
        self.var_head = _mlp_head(cfg.hidden, cfg.head_hidden)
        self.reset_parameters()

    @classmethod
    def from_config(cls, config: RangeFilterConfig | dict[str, Any]) -> RangeFilter:
        """Build from a config or a plain dict of its fields (lists become tuples)."""
        if isinstance(config, dict):
            fields: dict[str, Any] = {
                k: tuple(v) if isinstance(v, list) else v for k, v in config.items()
            }
            config = RangeFilterConfig(**fields)
        return cls(config)

    def reset_parameters(self) -> None:
        """Re-initialise every parameter (PyTorch defaults; embeddings N(0, embedding_init_std))."""
        for module in self.modules():
            if module is not self and module is not self.sensor_embedding:
                reset = getattr(module, "reset_parameters", None)
                if callable(reset):
                    reset()
        nn.init.normal_(self.sensor_embedding.weight, std=self.config.embedding_init_std)

    def set_sensor_embeddings(self, enabled: bool) -> RangeFilter:
        """Switch the sensor embeddings on (fine-tuning) or off (pretraining); returns self."""
        self.use_sensor_embeddings = bool(enabled)
        return self

    def __repr__(self) -> str:
        c = self.config
        n_params = sum(p.numel() for p in self.parameters())
        conv = "-".join(str(w) for w in (2, *c.conv_channels))
        head = "-".join(str(w) for w in (c.hidden, *c.head_hidden, 1))
        return (
            f"RangeFilter(window={c.window}, scale={c.scale} m, center={c.center}, conv={conv}, "
            f"gru={c.layers}x{c.hidden}, heads={head}, sensor_ids={c.num_sensor_ids}, "
            f"embeddings={'on' if self.use_sensor_embeddings else 'off'}, "
            f"var=[{c.var_min:g}, {c.var_max:g}], params={n_params})"
        )

    def config_dict(self) -> dict[str, Any]:
        """The config as a plain dict (for checkpoints); inverse of :meth:`from_config`."""
        return asdict(self.config)

    def _check_ids(self, ids: Tensor, name: str, n_pairs: int) -> Tensor:
        if ids.shape != (n_pairs,):
            raise ValueError(f"{name} must have shape ({n_pairs},), got {tuple(ids.shape)}")
        if ids.dtype.is_floating_point or ids.dtype.is_complex or ids.dtype == torch.bool:
            raise ValueError(f"{name} must be an integer tensor, got {ids.dtype}")
        n = self.config.num_sensor_ids
        bad = (ids < 0) | (ids >= n)
        if bool(bad.any()):
            first = int(ids[bad][0])
            raise ValueError(
                f"sensor id {first} in {name} is outside the embedding table of size {n} "
                f"(valid ids: 0..{n - 1})"
            )
        return ids.long()

    def forward(
        self, ranges: Tensor, mask: Tensor, tx: Tensor, rx: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Filter ``ranges`` (P, W) with ``mask`` (P, W) for pairs ``(tx, rx)`` -> (range, var)."""
        cfg = self.config
        if ranges.dim() != 2 or ranges.shape[1] != cfg.window:
            raise ValueError(
                f"ranges must have shape (P, {cfg.window}), got {tuple(ranges.shape)}"
            )
        if mask.shape != ranges.shape:
            raise ValueError(f"mask shape {tuple(mask.shape)} != ranges {tuple(ranges.shape)}")
        n_pairs = ranges.shape[0]
        tx = self._check_ids(tx, "tx", n_pairs)
        rx = self._check_ids(rx, "rx", n_pairs)
        weight = self.sensor_embedding.weight
        dtype, device = weight.dtype, weight.device
        if n_pairs == 0:
            empty = torch.zeros(0, dtype=dtype, device=device)
            return empty, empty.clone()

        # 1. normalise: centre, scale, zero invalid entries, mask as a second channel
        valid = mask.to(device=device, dtype=torch.bool)
        r = torch.where(valid, ranges.to(device=device, dtype=dtype), torch.zeros((), dtype=dtype))
        any_valid = valid.any(dim=1)
        if cfg.center == "last":
            pos = torch.arange(1, cfg.window + 1, device=device).expand_as(valid)
            last = torch.where(valid, pos, torch.zeros_like(pos)).argmax(dim=1, keepdim=True)
            center = torch.where(any_valid, r.gather(1, last).squeeze(1), torch.zeros_like(r[:, 0]))
        else:
            count = valid.sum(dim=1).clamp(min=1).to(dtype)
            center = r.sum(dim=1) / count
        x = torch.where(valid, (r - center[:, None]) / cfg.scale, torch.zeros((), dtype=dtype))
        x = torch.stack([x, valid.to(dtype)], dim=1)  # (P, 2, W)

        # 2. pointwise convolutions -> (P, W, C)
        feats = self.encoder(x).transpose(1, 2)
        # 3. GRU over the window, last output -> (P, hidden)
        out, _ = self.gru(feats)
        h = out[:, -1]
        # 4. sensor embeddings (fine-tuning)
        if self.use_sensor_embeddings:
            h = h + self.sensor_embedding(tx) + self.sensor_embedding(rx)
        # 5. heads
        d_hat = center + cfg.scale * self.range_head(h).squeeze(1)
        var = (cfg.var_min + F.softplus(self.var_head(h).squeeze(1))).clamp(max=cfg.var_max)
        return d_hat, var


def range_nll(
    pred: Tensor,
    var: Tensor,
    target: Tensor,
    mask: Tensor | None = None,
    lambda_d: float = DEFAULT_LAMBDA_D,
) -> Tensor:
    """Range ML loss, eq. 6: ``mean_{valid} lambda_d log(var) + (target - pred)^2 / var``.

    ``pred``, ``var``, ``target`` and ``mask`` (bool, None = all valid) share one shape. Invalid
    entries may hold anything (NaN included) and get zero gradient. With no valid entry the result
    is a zero that is still connected to ``pred`` and ``var`` (backward works, no NaN).
    """
    if not (pred.shape == var.shape == target.shape):
        raise ValueError(
            f"pred {tuple(pred.shape)}, var {tuple(var.shape)} and target "
            f"{tuple(target.shape)} must share one shape"
        )
    if not lambda_d > 0:
        raise ValueError(f"lambda_d must be > 0, got {lambda_d!r}")
    if mask is None:
        valid = torch.ones_like(pred, dtype=torch.bool)
    else:
        if mask.shape != pred.shape:
            raise ValueError(f"mask shape {tuple(mask.shape)} != pred {tuple(pred.shape)}")
        valid = mask.to(device=pred.device, dtype=torch.bool)
    # sanitise invalid entries before any arithmetic, so NaN there cannot leak into gradients
    one = torch.ones((), dtype=var.dtype, device=var.device)
    p = torch.where(valid, pred, torch.zeros_like(pred))
    t = torch.where(valid, target.to(pred.dtype), torch.zeros_like(pred))
    u = torch.where(valid, var, one)
    terms = lambda_d * torch.log(u) + (t - p) ** 2 / u
    terms = torch.where(valid, terms, torch.zeros_like(terms))
    return terms.sum() / valid.sum().clamp(min=1).to(terms.dtype)
