"""Sensor-Embedded GRU range filter (paper section IV-B, Fig. 5) and its range ML loss (eq. 6).

For every sensor pair ``p = (tx, rx)`` the filter reads the raw ranges ``r_p[t]`` with validity
``m_p[t]`` (a window of ``W`` frames, paper: 50, or a whole stream) and predicts, at every step,
the denoised, de-biased range together with its variance. It is a *causal recurrent* filter, so
the same network runs over a fixed window (:meth:`RangeFilter.forward`, the paper's form), over a
whole sequence (:meth:`RangeFilter.forward_sequence`) or one frame at a time with a carried state
(:meth:`RangeFilter.step`, what :class:`~amber_loc.nn.range_stream.RangeStream` uses)::

    c_p[t]   = median of the valid r_p in frames t-K+1..t (K = 5), else the last valid r_p
    i_p[t]   = (r_p[t] - c_p[t-1]) / s                  increment to the previous centre
    x_p[t]   = m_p[t] (clip(i_p[t], +-k), sign(i) log1p|i|, 1, min(gap_p[t], G) / G)
    f_p[t]   = ConvMLP(x_p[t])                          pointwise (kernel 1) 1-D convolutions
    h_p[t]   = GRU(f_p[1..t]) + [E(tx) + E(rx)]         E: sensor embedding table (fine-tuning)
    d_hat_p  = c_p[t] + s * head_d(h_p[t])              metres
    u_hat_p  = min(u_min + softplus(head_u(h_p[t])), u_max)   in [u_min, u_max] = [1e-4, 10]

The median centre makes the output robust to isolated outliers (0.5 % of the simulated ranges
are uniform in [0, 60] m and dominate any RMSE); ``gap_p[t]`` is the number of frames since the
previous valid range (``G`` = ``window``; the first valid range of a stream has increment 0 and
gap ``G``). The input is the *increment* to the previous centre, so nothing depends on the
future and the hidden state can be carried frame to frame (a window form that re-centres on the
newest value, as a first version did, must re-run all ``W`` GRU steps every frame: 50x the
cost). The output is a correction to the robust centre of the newest
measurement: shift-equivariant, independent of the absolute distance. The mask is an input
channel, so missing data is explicit. The authors' public code feeds raw metres of a 50-frame
window instead; the output is in metres either way. The sensor embeddings are off during
pretraining (a sensor-agnostic filter) and on during per-scene fine-tuning, where
``E(tx) + E(rx)`` absorbs the pair-dependent ranging bias.

The range loss (eq. 6) is the one-dimensional maximum-likelihood loss over the valid targets D::

    L_range = 1/|D| sum_{i in D}  lambda_d log(u_hat_i) + (d_i - d_hat_i)^2 / u_hat_i

with ``lambda_d = 0.04`` (paper appendix, inherited from Mr. Virgil; public-code-facts "log-det
coefficient 0.04"). For ``lambda_d != 1`` its minimiser over ``u_hat`` is ``e^2 / lambda_d``, so
``lambda_d * u_hat`` (not ``u_hat``) estimates the error variance: :meth:`RangeFilter.sigma`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from amber_env.checked import Checked, choice, flag, num, seq

__all__ = ["RangeFilter", "RangeFilterConfig", "FilterState", "range_nll", "DEFAULT_LAMBDA_D"]

DEFAULT_LAMBDA_D = 0.04
"""Log-variance coefficient of eq. 6 (paper appendix: lambda_d = 0.04)."""


@dataclass(frozen=True)
class RangeFilterConfig(Checked):
    """Hyperparameters of :class:`RangeFilter` (defaults: paper / authors' code where given).

    Attributes:
        window: frames per input window W of :meth:`RangeFilter.forward` (paper: 50); also the
            gap normaliser G.
        scale: metres per normalised unit s (increments are divided by it, outputs multiplied).
        conv_channels: output widths of the pointwise convolutions (input has 3 channels).
        hidden: GRU hidden size, also the sensor embedding width.
        layers: GRU layers.
        head_hidden: hidden widths of each of the two heads (range, variance).
        num_sensor_ids: rows of the sensor embedding table; ids must lie in [0, num_sensor_ids)
            (the corpus uses ids up to 36 anchors + 16 robots x 6 tags = 132).
        use_sensor_embeddings: initial state of the switch (False: pretraining, sensor-agnostic).
        var_min, var_max: variance bounds (authors: [1e-4, 10]).
        input_clip: increments are clipped to +-input_clip (normalised units) in the first
            input channel; the second carries sign * log1p(|increment|) unclipped.
        median_frames: the centre is the median of the valid ranges among the newest
            ``median_frames`` frames (robust to isolated outliers; 1 = the newest valid value).
        center: kept for checkpoint compatibility; only "last" (the newest valid value) is used
            by the causal filter ("mean" is accepted and treated as "last").
        embedding_init_std: std of the normal initialisation of the embedding table.
    """

    window: int = num(50, 1, integer=True)
    scale: float = num(1.0, 0.0, lo_open=True, finite=True)
    conv_channels: tuple[int, ...] = seq((32, 64, 64, 64), 1, integer=True)
    hidden: int = num(64, 1, integer=True)
    layers: int = num(3, 1, integer=True)
    head_hidden: tuple[int, ...] = seq((32, 16), 1, integer=True, nonempty=False)
    num_sensor_ids: int = num(256, 1, integer=True)
    use_sensor_embeddings: bool = flag(False)
    var_min: float = num(1e-4, 0.0, lo_open=True, finite=True)
    var_max: float = num(10.0, 0.0, lo_open=True, finite=True)
    input_clip: float = num(5.0, 0.0, lo_open=True, finite=True)
    median_frames: int = num(5, 1, integer=True)
    center: Literal["last", "mean"] = choice("last", "last", "mean")
    embedding_init_std: float = num(0.1, 0.0)

    def _check(self) -> None:
        if not self.var_min < self.var_max:
            raise ValueError(f"RangeFilterConfig.var_min={self.var_min!r} is not allowed with "
                             f"var_max={self.var_max!r}; allowed var_min < var_max")


IN_CHANNELS = 4
"""Input channels per frame: clipped increment, log-compressed increment, validity, gap."""


def buf_slice(k: int) -> slice:
    """The newest ``k`` columns (none for k = 0)."""
    return slice(-k, None) if k > 0 else slice(0, 0)


@dataclass
class FilterState:
    """Carried state of a stream of P pairs (see :meth:`RangeFilter.step`).

    Attributes:
        hidden: (layers, P, hidden) GRU state.
        last: (P,) last valid raw range (0 before the first one).
        centre: (P,) centre of the newest frame (0 before the first valid range).
        gap: (P,) frames since the last valid range (``window`` before the first one).
        seen: (P,) bool, a valid range has been seen.
        buf_value, buf_valid: (P, median_frames - 1) the newest raw values and validities.
    """

    hidden: Tensor
    last: Tensor
    centre: Tensor
    gap: Tensor
    seen: Tensor
    buf_value: Tensor
    buf_valid: Tensor


def _mlp_head(width_in: int, hidden: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for w in hidden:
        layers += [nn.Linear(width_in, w), nn.ReLU()]
        width_in = w
    layers.append(nn.Linear(width_in, 1))
    return nn.Sequential(*layers)


class RangeFilter(nn.Module):
    """Sensor-Embedded causal GRU range filter (P pairs, T frames; module docstring).

    Pipeline per frame:
        1. Features (P, 4): increment to the previous centre / scale (clipped, and
           log-compressed), validity, gap / window (all zero where invalid). Invalid entries
           may hold anything (NaN included); they never reach the network.
        2. Pointwise (kernel-1) ``Conv1d`` 4 -> 32 -> 64 -> 64 -> 64, each followed by ReLU.
        3. ``layers``-layer GRU (hidden 64) over time; the output at every step (P, T, 64).
        4. If ``use_sensor_embeddings``: add ``E(tx) + E(rx)`` (``nn.Embedding(num_sensor_ids,
           64)``). Ids are checked either way (ValueError).
        5. Two MLP heads 64 -> 32 -> 16 -> 1 (ReLU): range ``c + scale * head_d`` in metres,
           variance ``min(var_min + softplus(head_u), var_max)``, positive by construction.

    Shapes:
        :meth:`forward`: ranges (P, W), mask (P, W) bool, tx (P,), rx (P,) long
        -> range (P,), var (P,) at the newest frame (state starts at zero at the window start).
        :meth:`forward_sequence`: (P, T) -> (P, T), (P, T), final :class:`FilterState`.
        :meth:`step`: (P,) -> (P,), (P,), new state. P = 0 gives empty outputs.
    """

    def __init__(self, config: RangeFilterConfig | None = None) -> None:
        super().__init__()
        cfg = RangeFilterConfig() if config is None else config
        if not isinstance(cfg, RangeFilterConfig):
            raise ValueError(f"config must be a RangeFilterConfig, got {type(cfg).__name__}")
        self.config = cfg
        self.use_sensor_embeddings = cfg.use_sensor_embeddings
        convs: list[nn.Module] = []
        width = IN_CHANNELS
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
        """Re-initialise every parameter (PyTorch defaults; embeddings N(0, embedding_init_std);
        the range head's last layer scaled by 0.1 so an untrained filter returns ~the raw value)."""
        for module in self.modules():
            if module is not self and module is not self.sensor_embedding:
                reset = getattr(module, "reset_parameters", None)
                if callable(reset):
                    reset()
        nn.init.normal_(self.sensor_embedding.weight, std=self.config.embedding_init_std)
        with torch.no_grad():
            last = self.range_head[-1]
            assert isinstance(last, nn.Linear)
            last.weight.mul_(0.1)

    def set_sensor_embeddings(self, enabled: bool) -> RangeFilter:
        """Switch the sensor embeddings on (fine-tuning) or off (pretraining); returns self."""
        self.use_sensor_embeddings = bool(enabled)
        return self

    def __repr__(self) -> str:
        c = self.config
        n_params = sum(p.numel() for p in self.parameters())
        conv = "-".join(str(w) for w in (IN_CHANNELS, *c.conv_channels))
        head = "-".join(str(w) for w in (c.hidden, *c.head_hidden, 1))
        return (
            f"RangeFilter(window={c.window}, scale={c.scale} m, causal, conv={conv}, "
            f"gru={c.layers}x{c.hidden}, heads={head}, sensor_ids={c.num_sensor_ids}, "
            f"embeddings={'on' if self.use_sensor_embeddings else 'off'}, "
            f"var=[{c.var_min:g}, {c.var_max:g}], params={n_params})"
        )

    def config_dict(self) -> dict[str, Any]:
        """The config as a plain dict (for checkpoints); inverse of :meth:`from_config`."""
        return asdict(self.config)

    def sigma(self, var: Tensor, lambda_d: float = DEFAULT_LAMBDA_D) -> Tensor:
        """Error standard deviation (m) from the eq.-6 output: ``sqrt(lambda_d * var)``."""
        return torch.sqrt(lambda_d * var)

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

    def initial_state(self, n_pairs: int) -> FilterState:
        """Zero state of ``n_pairs`` streams."""
        w = self.sensor_embedding.weight
        c = self.config
        zeros = torch.zeros(n_pairs, dtype=w.dtype, device=w.device)
        k = c.median_frames - 1
        return FilterState(torch.zeros(c.layers, n_pairs, c.hidden, dtype=w.dtype,
                                       device=w.device), zeros, zeros.clone(),
                           torch.full_like(zeros, float(c.window)),
                           torch.zeros(n_pairs, dtype=torch.bool, device=w.device),
                           torch.zeros(n_pairs, k, dtype=w.dtype, device=w.device),
                           torch.zeros(n_pairs, k, dtype=torch.bool, device=w.device))

    def _centres(self, r: Tensor, valid: Tensor, state: FilterState) -> tuple[Tensor, Tensor]:
        """Per frame: the median of the valid ranges among the newest ``median_frames``
        frames, else the last valid range (P, T); and the last valid range (P, T)."""
        n, t = r.shape
        pos = torch.arange(t, device=r.device).expand(n, t)
        last_idx = torch.where(valid, pos, torch.full_like(pos, -1)).cummax(dim=1).values
        last = torch.where(last_idx >= 0, r.gather(1, last_idx.clamp(min=0)),
                           state.last[:, None])
        k = self.config.median_frames
        if k == 1:
            return last, last
        full_v = torch.cat([state.buf_value, r], 1).unfold(1, k, 1)  # (P, T, k)
        full_ok = torch.cat([state.buf_valid, valid], 1).unfold(1, k, 1)
        nan = torch.full((), float("nan"), dtype=r.dtype, device=r.device)
        med = torch.nanmedian(torch.where(full_ok, full_v, nan), dim=-1).values
        return torch.where(full_ok.any(-1), med, last), last

    def _features(self, ranges: Tensor, valid: Tensor, state: FilterState
                  ) -> tuple[Tensor, Tensor, FilterState]:
        """Inputs (P, T, 4), centres (P, T) and the state after the T frames (vectorised)."""
        cfg = self.config
        n, t = ranges.shape
        zero = torch.zeros((), dtype=ranges.dtype, device=ranges.device)
        r = torch.where(valid, ranges, zero)
        centre, last = self._centres(r, valid, state)
        pos = torch.arange(t, device=ranges.device).expand(n, t)
        seen = (valid.cumsum(1) > 0) | state.seen[:, None]
        prev_c = torch.cat([state.centre[:, None], centre[:, :-1]], 1)
        prev_seen = torch.cat([state.seen[:, None], seen[:, :-1]], 1)
        last_idx = torch.where(valid, pos, torch.full_like(pos, -1)).cummax(dim=1).values
        prev_idx = torch.cat([torch.full_like(last_idx[:, :1], -1), last_idx[:, :-1]], 1)
        gap = torch.where(prev_idx >= 0, (pos - prev_idx).to(r.dtype),
                          state.gap[:, None] + pos.to(r.dtype) + 1)
        gap = torch.where(prev_seen, gap, torch.full_like(gap, float(cfg.window)))
        delta = torch.where(prev_seen, (r - prev_c) / cfg.scale, zero)
        vf = valid.to(r.dtype)
        x = torch.stack([vf * delta.clamp(-cfg.input_clip, cfg.input_clip),
                         vf * torch.sign(delta) * torch.log1p(delta.abs()), vf,
                         vf * gap.clamp(max=cfg.window) / cfg.window], -1)
        new_gap = torch.where(valid[:, -1], torch.zeros_like(gap[:, -1]), gap[:, -1])
        k = cfg.median_frames - 1
        buf_v = torch.cat([state.buf_value, r], 1)[:, buf_slice(k)]
        buf_ok = torch.cat([state.buf_valid, valid], 1)[:, buf_slice(k)]
        centre = torch.where(seen, centre, zero)
        new_state = FilterState(state.hidden, last[:, -1], centre[:, -1], new_gap, seen[:, -1],
                                buf_v, buf_ok)
        return x, centre, new_state

    def forward_sequence(self, ranges: Tensor, mask: Tensor, tx: Tensor, rx: Tensor,
                         state: FilterState | None = None
                         ) -> tuple[Tensor, Tensor, FilterState]:
        """Filter whole streams: ranges, mask (P, T) -> range (P, T), var (P, T), final state.

        ``state`` continues earlier calls (default: fresh streams). Outputs at frames before the
        first valid range are centred on 0 and meaningless (callers mask them).
        """
        if ranges.dim() != 2 or mask.shape != ranges.shape:
            raise ValueError(f"ranges {tuple(ranges.shape)} and mask {tuple(mask.shape)} "
                             "must share one (P, T) shape")
        n_pairs = ranges.shape[0]
        tx = self._check_ids(tx, "tx", n_pairs)
        rx = self._check_ids(rx, "rx", n_pairs)
        weight = self.sensor_embedding.weight
        dtype, device = weight.dtype, weight.device
        st = self.initial_state(n_pairs) if state is None else state
        if n_pairs == 0 or ranges.shape[1] == 0:
            empty = torch.zeros(ranges.shape, dtype=dtype, device=device)
            return empty, empty.clone(), st
        valid = mask.to(device=device, dtype=torch.bool)
        x, centre, new_state = self._features(ranges.to(device=device, dtype=dtype), valid, st)
        feats = self.encoder(x.transpose(1, 2)).transpose(1, 2)  # (P, T, C)
        out, hidden = self.gru(feats, st.hidden.contiguous())
        if self.use_sensor_embeddings:
            out = out + (self.sensor_embedding(tx) + self.sensor_embedding(rx))[:, None]
        cfg = self.config
        d_hat = centre + cfg.scale * self.range_head(out).squeeze(-1)
        var = (cfg.var_min + F.softplus(self.var_head(out).squeeze(-1))).clamp(max=cfg.var_max)
        new_state.hidden = hidden
        return d_hat, var, new_state

    def step(self, value: Tensor, valid: Tensor, tx: Tensor, rx: Tensor,
             state: FilterState | None = None) -> tuple[Tensor, Tensor, FilterState]:
        """One frame of P streams: value, valid (P,) -> range (P,), var (P,), new state."""
        d, v, st = self.forward_sequence(value[:, None], valid[:, None], tx, rx, state)
        return d[:, 0], v[:, 0], st

    def forward(
        self, ranges: Tensor, mask: Tensor, tx: Tensor, rx: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Filter ``ranges`` (P, W) with ``mask`` (P, W) for pairs ``(tx, rx)`` -> (range, var)
        of the newest frame, from a fresh state at the window start."""
        cfg = self.config
        if ranges.dim() != 2 or ranges.shape[1] != cfg.window:
            raise ValueError(
                f"ranges must have shape (P, {cfg.window}), got {tuple(ranges.shape)}"
            )
        if mask.shape != ranges.shape:
            raise ValueError(f"mask shape {tuple(mask.shape)} != ranges {tuple(ranges.shape)}")
        d, v, _ = self.forward_sequence(ranges, mask, tx, rx)
        return d[:, -1], v[:, -1]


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
