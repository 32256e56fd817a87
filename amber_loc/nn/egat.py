r"""Heterogeneous edge-featured graph attention (EGAT) localization network (paper IV-D, eq. 8).

Plain PyTorch (``index_select`` / ``index_add_`` / segment softmax), no torch_geometric.

**Graph.** Node types :data:`~amber_loc.problem.NODE_TYPES` = (Ref, Fixed, Base, Moving) and
typed edges ``(src, rel, dst)`` of :data:`~amber_loc.problem.EDGE_TYPES`. All features are in the
reference frame and *relative to the prior*: no absolute position enters the network, so it is
translation invariant and independent of the scene's size (the first version fed raw positions
in metres, as the authors' code, fitted a training set and did not generalize). Node features
(:data:`NODE_DIMS`, built by :func:`graph_from_problem`):

* Ref (5): constant ``(0, 0, 0, 1, 0)`` (the identity pose);
* Fixed (3): ``(1, map reference, 0)``;
* Base (18): ``(cos yaw, sin yaw)`` of the prior, ``log10`` prior standard deviations of
  (x, y, z, yaw) from ``prior_cov``, the observability flags (x, y, z, yaw), and a
  *Gauss-Newton hint* (:func:`gauss_newton_hint`): the block-diagonal (per robot, the others at
  their priors) Huber-weighted Gauss-Newton step from the prior (4) and the ``log10`` of its
  standard deviations (4);
* Moving (3): the rotated tag offset ``R(yaw) t`` (tag prior minus base prior).

Edge features (:data:`EDGE_DIMS`) carry the measurement *residuals against the prior*:

* ext (6): ``R t`` and ``d(R t)/d yaw = (-(R t)_y, (R t)_x, 0)``;
* range (13): residual ``r - |p_dst - p_src|`` clipped to +-5 m, ``tanh(residual / 0.3)``, the
  unit vector ``u = (p_dst - p_src) / |.|`` (3) of the prior geometry, both residuals times
  ``u`` (6: a linear layer cannot form these products, and they are the direction the
  destination should move), ``log1p`` of the prior distance / 3 and ``log10`` of the sigma;
* bearing (10): the measured bearing rotated into the reference frame by the observer's prior
  yaw (3), the prior-predicted unit vector (3), the lateral residual ``d (measured - predicted)``
  clipped to +-5 m (3) and ``log1p(d) / 3`` (bearings point body centre to body centre; a Base
  robot that sees the reference points at its origin).

The priors themselves travel in ``x_dict["Base_prior"]`` (B, 4) and ``x_dict["Moving_prior"]``
(M, 3) (no projections; :func:`batch_graphs` stacks them like node types).

**Layer (eq. 8).** For one relation with source features :math:`n_j`, destination features
:math:`n_i` and edge features :math:`e_{j,i}`, per head :math:`h`:

.. math::

    s_{j,i}^h &= \mathrm{LeakyReLU}_{0.2}\big(a_{self}^{h\top}\Theta_{self}^h n_i
        + a_{neigh}^{h\top}\Theta_{neigh}^h n_j + a_{edge}^{h\top}\Theta_{edge}^h e_{j,i}\big)\\
    \alpha_{j,i}^h &= \operatorname{softmax}_{j \in \mathcal N(i)} s_{j,i}^h\\
    n_i'^h &= \Theta_{self}^h n_i + \sum_{j \in \mathcal N(i)} \alpha_{j,i}^h
        \big(\Theta_{neigh}^h n_j + \Theta_{edge}^h e_{j,i}\big) + b^h

(:math:`a^\top[\cdot\|\cdot\|\cdot]` of eq. 8 split into its three blocks), heads concatenated
(3 x 64 = 192). A destination without incoming edges of that relation gets exactly zero.

**Heterogeneous layer.** Every relation has its own :class:`EdgeGATConv` (the three range
sub-types are independent). Per destination node :math:`i` of type :math:`\tau`, with
:math:`R_i` the relations that have at least one edge into :math:`i`:

.. math::

    m_i = \frac{1}{|R_i|}\sum_{r \in R_i} n_i'^{(r)}, \qquad
    h_i \leftarrow \mathrm{LeakyReLU}_{0.2}\big(h_i + \mathrm{MLP}_\tau(m_i)\big)

with the merge MLP 192 -> 64 -> 64 (one per destination type, LeakyReLU between). Nodes with no
incoming edge (``|R_i| = 0``, e.g. Ref always) pass through unchanged. Averaging only over the
relations present at the node keeps each graph's output independent of what else is batched.

**Heads** (64 -> 32 -> k on the final embeddings), outputs are *corrections* of the priors,
squashed to at most ``max_position_correction`` metres / ``max_yaw_correction`` radians
(``c tanh(z / c)``) and zeroed on unobservable DoF (the Base observability flags):

* Base: ``base_delta`` (dx, dy, dz, dyaw) with dyaw a plain angle (radians): corrections are
  small, so no wrap-around problem arises, and the pose-graph optimizer consumes (x, y, z, yaw);
  ``base_pose`` = prior + delta (yaw wrapped to (-pi, pi]); ``base_var`` (4,) diagonal
  covariance of (x, y, z, yaw).
* Moving: ``moving_delta`` (3,), ``moving_position`` = prior + delta, ``moving_var`` (3,).

Variances are ``var_min + (var_max - var_min) * sigmoid(z)`` (the authors' sigmoid clamp to
[1e-4, 10]). The last layer of each correction head is initialized scaled by
``correction_init_scale`` so an untrained network starts close to the prior.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from amber_loc.problem import EDGE_TYPES, NODE_TYPES, Problem

__all__ = ["segment_softmax", "EdgeGATConv", "HeteroEGATLayer", "HeteroEGAT", "EGATConfig",
           "graph_from_problem", "batch_graphs", "relation_key", "NODE_DIMS", "EDGE_DIMS",
           "PRIOR_KEYS", "gauss_newton_hint"]

EdgeType = tuple[str, str, str]
EdgeDict = dict[EdgeType, tuple[Tensor, Tensor]]

NODE_DIMS: dict[str, int] = {"Ref": 5, "Fixed": 3, "Base": 18, "Moving": 3}
EDGE_DIMS: dict[str, int] = {"ext": 6, "range": 13, "bearing": 10}
GN_BEARING_SIGMA = 0.02
"""Bearing standard deviation (rad) assumed by the Gauss-Newton hint feature."""
GN_HUBER = 0.2
"""Huber threshold (m) on range residuals in the Gauss-Newton hint feature."""
PRIOR_KEYS = {"Base": "Base_prior", "Moving": "Moving_prior"}
"""x_dict keys of the priors the corrections apply to (Base (B, 4), Moving (M, 3))."""


def relation_key(edge_type: EdgeType) -> str:
    """``("Moving", "range", "Fixed")`` -> ``"Moving__range__Fixed"`` (ModuleDict key)."""
    return "__".join(edge_type)


def segment_softmax(scores: Tensor, index: Tensor, num_segments: int) -> Tensor:
    r"""Softmax of ``scores`` over the entries that share a segment ``index``.

    :math:`\alpha_e = \exp(s_e - \max_{e' : g(e') = g(e)} s_{e'}) / \sum_{e' : g(e') = g(e)}
    \exp(s_{e'} - \max)`, numerically stable (per-segment max via ``scatter_reduce("amax")``).

    Args:
        scores: (E, *) scores; trailing dimensions (e.g. heads) are independent.
        index: (E,) segment of each entry in ``0 .. num_segments - 1``.
        num_segments: number of segments (segments without entries are simply unused).
    Returns:
        (E, *) weights summing to 1 over each non-empty segment.
    """
    if index.dim() != 1 or index.numel() != scores.shape[0]:
        raise ValueError(f"index has shape {tuple(index.shape)}; expected ({scores.shape[0]},)")
    if scores.shape[0] == 0:
        return scores.clone()
    shape = (num_segments,) + tuple(scores.shape[1:])
    idx = index.view((-1,) + (1,) * (scores.dim() - 1)).expand_as(scores)
    seg_max = scores.new_full(shape, -math.inf).scatter_reduce(0, idx, scores, "amax",
                                                                include_self=True)
    ex = (scores - seg_max.detach().gather(0, idx)).exp()
    den = scores.new_zeros(shape).index_add_(0, index, ex)
    return ex / den.gather(0, idx)


class EdgeGATConv(nn.Module):
    r"""Edge-featured graph attention for one relation (paper eq. 8).

    .. math::

        \alpha_{j,i}^h = \operatorname{softmax}_{j \in \mathcal N(i)}\mathrm{LeakyReLU}\big(
            a_{self}^{h\top}\Theta_{self}^h n_i + a_{neigh}^{h\top}\Theta_{neigh}^h n_j
            + a_{edge}^{h\top}\Theta_{edge}^h e_{j,i}\big)

        n_i'^h = \Theta_{self}^h n_i + \sum_{j \in \mathcal N(i)} \alpha_{j,i}^h
            (\Theta_{neigh}^h n_j + \Theta_{edge}^h e_{j,i}) + b^h

    Heads are concatenated (``concat=True``) or averaged. Destinations without incoming edges
    get zeros (no self term, no bias, no NaN).

    Args:
        in_channels: source feature size, or ``(source, destination)`` sizes.
        out_channels: size per head (default 64).
        edge_dim: edge feature size (default 1).
        heads: number of attention heads (default 3).
        concat: concatenate heads (``heads * out_channels``) or average them (default True).
        negative_slope: LeakyReLU slope of the attention logits (default 0.2).
        dropout: dropout on the attention weights while training (default 0.0).
        bias: learn the additive bias :math:`b` (default True).

    Shapes:
        - **input:** source features (N_src, F_src), destination features (N_dst, F_dst),
          ``edge_index`` (2, E) long rows (source, destination), ``edge_attr`` (E, edge_dim)
        - **output:** (N_dst, heads * out_channels) if ``concat`` else (N_dst, out_channels);
          with ``return_attention=True`` also the weights (E, heads)
    """

    def __init__(self, in_channels: int | tuple[int, int], out_channels: int = 64,
                 edge_dim: int = 1, heads: int = 3, concat: bool = True,
                 negative_slope: float = 0.2, dropout: float = 0.0, bias: bool = True) -> None:
        super().__init__()
        src_dim, dst_dim = ((in_channels, in_channels) if isinstance(in_channels, int)
                            else in_channels)
        self.in_channels = (src_dim, dst_dim)
        self.out_channels, self.edge_dim, self.heads = out_channels, edge_dim, heads
        self.concat, self.negative_slope, self.dropout = concat, negative_slope, dropout
        hc = heads * out_channels
        self.lin_self = nn.Linear(dst_dim, hc, bias=False)
        self.lin_neigh = nn.Linear(src_dim, hc, bias=False)
        self.lin_edge = nn.Linear(edge_dim, hc, bias=False)
        self.att_self = nn.Parameter(torch.empty(1, heads, out_channels))
        self.att_neigh = nn.Parameter(torch.empty(1, heads, out_channels))
        self.att_edge = nn.Parameter(torch.empty(1, heads, out_channels))
        self.bias = nn.Parameter(torch.empty(hc if concat else out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Glorot weights and attention vectors, zero bias."""
        for lin in (self.lin_self, self.lin_neigh, self.lin_edge):
            nn.init.xavier_uniform_(lin.weight)
        for att in (self.att_self, self.att_neigh, self.att_edge):
            bound = math.sqrt(6.0 / (self.heads + self.out_channels))
            nn.init.uniform_(att, -bound, bound)
        if self.bias is not None:
            nn.init.zeros_(self.bias)

    def forward(self, x_src: Tensor, x_dst: Tensor | None, edge_index: Tensor, edge_attr: Tensor,
                return_attention: bool = False) -> Tensor | tuple[Tensor, Tensor]:
        """See the class docstring; ``x_dst=None`` uses ``x_src`` (homogeneous relation)."""
        x_dst = x_src if x_dst is None else x_dst
        if edge_index.dim() != 2 or edge_index.shape[0] != 2:
            raise ValueError(f"edge_index has shape {tuple(edge_index.shape)}; expected (2, E)")
        if edge_attr.shape != (edge_index.shape[1], self.edge_dim):
            raise ValueError(f"edge_attr has shape {tuple(edge_attr.shape)}; expected "
                             f"({edge_index.shape[1]}, {self.edge_dim})")
        h, c, n_dst = self.heads, self.out_channels, x_dst.shape[0]
        src, dst = edge_index[0], edge_index[1]
        xs = self.lin_self(x_dst).view(-1, h, c)
        xn = self.lin_neigh(x_src).view(-1, h, c)
        xe = self.lin_edge(edge_attr).view(-1, h, c)
        a_self = (xs * self.att_self).sum(-1)            # (N_dst, H)
        a_neigh = (xn * self.att_neigh).sum(-1)          # (N_src, H)
        a_edge = (xe * self.att_edge).sum(-1)            # (E, H)
        logits = a_self.index_select(0, dst) + a_neigh.index_select(0, src) + a_edge
        logits = nn.functional.leaky_relu(logits, self.negative_slope)
        alpha = segment_softmax(logits, dst, n_dst)
        alpha_d = nn.functional.dropout(alpha, self.dropout, self.training)
        msg = (xn.index_select(0, src) + xe) * alpha_d.unsqueeze(-1)
        out = xs.new_zeros(n_dst, h, c).index_add_(0, dst, msg)
        has_edge = torch.zeros(n_dst, dtype=torch.bool, device=xs.device)
        has_edge[dst] = True
        mask = has_edge.to(xs.dtype).view(-1, 1, 1)
        out = out + xs * mask
        res = out.reshape(n_dst, h * c) if self.concat else out.mean(1)
        if self.bias is not None:
            res = res + self.bias * mask.view(-1, 1)
        return (res, alpha) if return_attention else res

    def __repr__(self) -> str:
        return (f"{self.__class__.__name__}({self.in_channels}, {self.out_channels}, "
                f"edge_dim={self.edge_dim}, heads={self.heads}, concat={self.concat})")


class HeteroEGATLayer(nn.Module):
    """One heterogeneous EGAT layer: a conv per relation, mean per destination, merge MLP.

    ``h_i <- LeakyReLU(h_i + MLP_type(mean over relations with edges into i of conv_r))`` with
    the merge MLP ``heads * hidden -> hidden -> hidden``; nodes with no incoming edge pass
    through unchanged.

    Args:
        hidden: embedding size (default 64), also the per-head size.
        heads: attention heads (default 3).
        edge_types: relations ``(src, rel, dst)`` (default :data:`EDGE_TYPES`).
        edge_dims: feature size per ``rel`` name (default :data:`EDGE_DIMS`).
        negative_slope: LeakyReLU slope (default 0.2).
        dropout: attention dropout (default 0.0).

    Shapes:
        - **input:** ``x_dict`` {type: (N_type, hidden)}, ``edge_dict`` {(src, rel, dst):
          (edge_index (2, E), edge_attr (E, edge_dim))}
        - **output:** {type: (N_type, hidden)}
    """

    def __init__(self, hidden: int = 64, heads: int = 3,
                 edge_types: Sequence[EdgeType] = EDGE_TYPES,
                 edge_dims: Mapping[str, int] | None = None, negative_slope: float = 0.2,
                 dropout: float = 0.0) -> None:
        super().__init__()
        dims = dict(EDGE_DIMS if edge_dims is None else edge_dims)
        self.edge_types: tuple[EdgeType, ...] = tuple((et[0], et[1], et[2]) for et in edge_types)
        self.hidden, self.heads, self.negative_slope = hidden, heads, negative_slope
        self.convs = nn.ModuleDict({
            relation_key(et): EdgeGATConv(hidden, hidden, dims[et[1]], heads, True,
                                          negative_slope, dropout)
            for et in self.edge_types})
        dst_types = sorted({et[2] for et in self.edge_types})
        self.merge = nn.ModuleDict({
            t: nn.Sequential(nn.Linear(heads * hidden, hidden), nn.LeakyReLU(negative_slope),
                             nn.Linear(hidden, hidden)) for t in dst_types})

    def reset_parameters(self) -> None:
        for conv in self.convs.values():
            conv.reset_parameters()  # type: ignore[operator]
        for mlp in self.merge.values():
            for m in mlp.modules():
                if isinstance(m, nn.Linear):
                    m.reset_parameters()

    def forward(self, x_dict: Mapping[str, Tensor],
                edge_dict: Mapping[EdgeType, tuple[Tensor, Tensor]]) -> dict[str, Tensor]:
        sums: dict[str, Tensor] = {}
        counts: dict[str, Tensor] = {}
        for et, (edge_index, edge_attr) in edge_dict.items():
            key = relation_key(et)
            if key not in self.convs:
                raise ValueError(f"unknown relation {et}; known: {self.edge_types}")
            if edge_index.shape[1] == 0:
                continue
            s, _, d = et
            out = self.convs[key](x_dict[s], x_dict[d], edge_index, edge_attr)
            n_dst = x_dict[d].shape[0]
            present = torch.zeros(n_dst, dtype=out.dtype, device=out.device)
            present[edge_index[1]] = 1.0
            sums[d] = sums[d] + out if d in sums else out
            counts[d] = counts[d] + present if d in counts else present
        new = dict(x_dict)
        for t, total in sums.items():
            cnt = counts[t]
            agg = total / cnt.clamp(min=1.0).unsqueeze(-1)
            upd = nn.functional.leaky_relu(x_dict[t] + self.merge[t](agg), self.negative_slope)
            new[t] = torch.where((cnt > 0).unsqueeze(-1), upd, x_dict[t])
        return new

    def __repr__(self) -> str:
        return (f"{self.__class__.__name__}(hidden={self.hidden}, heads={self.heads}, "
                f"relations={len(self.edge_types)})")


@dataclass(frozen=True)
class EGATConfig:
    """Hyperparameters of :class:`HeteroEGAT` (defaults: the paper's appendix / authors' code).

    Attributes:
        hidden: embedding and per-head size (64).
        heads: attention heads (3).
        layers: EGAT layers (4).
        head_hidden: hidden size of the output heads (32).
        negative_slope: LeakyReLU slope (0.2).
        dropout: attention dropout (0.0).
        var_min, var_max: variance range of the sigmoid clamp ([1e-4, 10]).
        correction_init_scale: scale of the correction heads' last-layer initial weights (0.01).
        max_position_correction: bound c of the position corrections ``c tanh(z / c)`` (m).
        max_yaw_correction: bound of the yaw correction (rad).
    Raises:
        ValueError: on non-positive sizes, dropout outside [0, 1), a negative slope or a bad
            variance range.
    """

    hidden: int = 64
    heads: int = 3
    layers: int = 4
    head_hidden: int = 32
    negative_slope: float = 0.2
    dropout: float = 0.0
    var_min: float = 1e-4
    var_max: float = 10.0
    correction_init_scale: float = 0.01
    max_position_correction: float = 3.0
    max_yaw_correction: float = 0.6

    def __post_init__(self) -> None:
        for name in ("hidden", "heads", "layers", "head_hidden"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"EGATConfig.{name}={v!r} must be a positive integer")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"EGATConfig.dropout={self.dropout} must be in [0, 1)")
        if not self.negative_slope >= 0.0:
            raise ValueError(f"EGATConfig.negative_slope={self.negative_slope} must be >= 0")
        if not 0.0 < self.var_min < self.var_max or not math.isfinite(self.var_max):
            raise ValueError(f"EGATConfig needs 0 < var_min < var_max < inf; got "
                             f"var_min={self.var_min}, var_max={self.var_max}")
        if not 0.0 <= self.correction_init_scale <= 1.0:
            raise ValueError(f"EGATConfig.correction_init_scale={self.correction_init_scale} "
                             "must be in [0, 1]")
        for name in ("max_position_correction", "max_yaw_correction"):
            v = getattr(self, name)
            if not 0.0 < v < math.inf:
                raise ValueError(f"EGATConfig.{name}={v!r} must be finite and > 0")


def _head(hidden: int, head_hidden: int, out: int, slope: float) -> nn.Sequential:
    return nn.Sequential(nn.Linear(hidden, head_hidden), nn.LeakyReLU(slope),
                         nn.Linear(head_hidden, out))


class HeteroEGAT(nn.Module):
    """The heterogeneous EGAT localization network: projections, L layers, Base/Moving heads.

    Args:
        config: :class:`EGATConfig` (default: paper hyperparameters).

    Shapes:
        - **input:** ``x_dict`` {"Ref": (1, 5), "Fixed": (F, 3), "Base": (B, 10),
          "Moving": (M, 3), "Base_prior": (B, 4), "Moving_prior": (M, 3)} (see
          :data:`NODE_DIMS`; batched graphs just have more rows),
          ``edge_dict`` {(src, rel, dst): (edge_index (2, E), edge_attr (E, d_rel))}
        - **output:** {"base_delta": (B, 4), "base_pose": (B, 4), "base_var": (B, 4),
          "moving_delta": (M, 3), "moving_position": (M, 3), "moving_var": (M, 3)}
    """

    def __init__(self, config: EGATConfig | None = None) -> None:
        super().__init__()
        cfg = EGATConfig() if config is None else config
        self.config = cfg
        h, s = cfg.hidden, cfg.negative_slope
        self.proj = nn.ModuleDict({t: nn.Linear(NODE_DIMS[t], h) for t in NODE_TYPES})
        self.layers = nn.ModuleList([
            HeteroEGATLayer(h, cfg.heads, EDGE_TYPES, EDGE_DIMS, s, cfg.dropout)
            for _ in range(cfg.layers)])
        self.base_delta = _head(h, cfg.head_hidden, 4, s)
        self.base_var = _head(h, cfg.head_hidden, 4, s)
        self.moving_delta = _head(h, cfg.head_hidden, 3, s)
        self.moving_var = _head(h, cfg.head_hidden, 3, s)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Linear):
                m.reset_parameters()
        for layer in self.layers:
            layer.reset_parameters()  # type: ignore[operator]
        with torch.no_grad():
            for head in (self.base_delta, self.moving_delta):
                last = head[-1]
                assert isinstance(last, nn.Linear)
                last.weight.mul_(self.config.correction_init_scale)
                last.bias.zero_()

    def _variance(self, z: Tensor) -> Tensor:
        lo, hi = self.config.var_min, self.config.var_max
        return lo + (hi - lo) * torch.sigmoid(z)

    def forward(self, x_dict: Mapping[str, Tensor],
                edge_dict: Mapping[EdgeType, tuple[Tensor, Tensor]]) -> dict[str, Tensor]:
        for t in NODE_TYPES:
            if t not in x_dict:
                raise ValueError(f"x_dict lacks node type {t!r}")
            if x_dict[t].dim() != 2 or x_dict[t].shape[1] != NODE_DIMS[t]:
                raise ValueError(f"x_dict[{t!r}] has shape {tuple(x_dict[t].shape)}; expected "
                                 f"(N, {NODE_DIMS[t]})")
        for key, width in (("Base_prior", 4), ("Moving_prior", 3)):
            if key not in x_dict:
                raise ValueError(f"x_dict lacks {key!r} (build graphs with graph_from_problem)")
            if x_dict[key].shape != (x_dict[key.split("_")[0]].shape[0], width):
                raise ValueError(f"x_dict[{key!r}] has shape {tuple(x_dict[key].shape)}")
        h = {t: self.proj[t](x_dict[t]) for t in NODE_TYPES}
        for layer in self.layers:
            h = layer(h, edge_dict)
        cfg = self.config
        base, moving = x_dict["Base_prior"], x_dict["Moving_prior"]
        observable = x_dict["Base"][:, 6:10]
        raw = self.base_delta(h["Base"])
        cp, cy = cfg.max_position_correction, cfg.max_yaw_correction
        d_base = torch.cat([cp * torch.tanh(raw[:, :3] / cp), cy * torch.tanh(raw[:, 3:] / cy)],
                           -1) * observable
        yaw = base[:, 3] + d_base[:, 3]
        yaw = torch.atan2(torch.sin(yaw), torch.cos(yaw))
        d_mov = cp * torch.tanh(self.moving_delta(h["Moving"]) / cp)
        return {"base_delta": d_base,
                "base_pose": torch.cat([base[:, :3] + d_base[:, :3], yaw.unsqueeze(-1)], -1),
                "base_var": self._variance(self.base_var(h["Base"])),
                "moving_delta": d_mov, "moving_position": moving + d_mov,
                "moving_var": self._variance(self.moving_var(h["Moving"]))}

    def __repr__(self) -> str:
        c = self.config
        return (f"{self.__class__.__name__}(hidden={c.hidden}, heads={c.heads}, "
                f"layers={c.layers})")


def _unit(vec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.linalg.norm(vec, axis=-1)
    return vec / np.maximum(d, 1e-6)[..., None], d


def _node_features(problem: Problem) -> dict[str, np.ndarray]:
    """Features and priors of every node type (module docstring), float64."""
    prior = np.asarray(problem.prior, float).reshape(-1, 4)
    b = prior.shape[0]
    c, s = np.cos(prior[:, 3]), np.sin(prior[:, 3])
    offs = np.asarray(problem.tag_offsets, float).reshape(-1, 3)
    rot = np.stack([c[:, None] * offs[None, :, 0] - s[:, None] * offs[None, :, 1],
                    s[:, None] * offs[None, :, 0] + c[:, None] * offs[None, :, 1],
                    np.broadcast_to(offs[None, :, 2], (b, offs.shape[0]))], -1).reshape(-1, 3)
    cov = np.asarray(problem.prior_cov, float).reshape(-1, 4, 4)
    std = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 1e-8, 1e8))
    obs = np.asarray(problem.observable, float).reshape(-1, 4)
    n_fixed = np.asarray(problem.fixed_points).reshape(-1, 3).shape[0]
    fixed = np.zeros((n_fixed, 3))
    fixed[:, 0], fixed[:, 1] = 1.0, float(problem.ref < 0)
    step, gn_std = gauss_newton_hint(problem)
    return {"Ref": np.array([[0.0, 0.0, 0.0, 1.0, 0.0]]), "Fixed": fixed,
            "Base": np.column_stack([c, s, np.log10(std), obs, step,
                                     np.log10(gn_std)]).reshape(-1, 18),
            "Moving": rot, "Base_prior": prior,
            "Moving_prior": (prior[:, None, :3] + rot.reshape(b, -1, 3)).reshape(-1, 3)}


def _rotated(yaw: np.ndarray, pts: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.column_stack([c * pts[:, 0] - s * pts[:, 1], s * pts[:, 0] + c * pts[:, 1],
                            pts[:, 2]])


def _add_range_terms(problem: Problem, prior: np.ndarray, h: np.ndarray, g: np.ndarray) -> None:
    """Accumulate the block-diagonal Gauss-Newton terms of every range (Huber weighted)."""
    i = np.asarray(problem.range_i, np.int64).reshape(-1)
    if i.size == 0:
        return
    j = np.asarray(problem.range_j, np.int64).reshape(-1)
    a = np.asarray(problem.range_a, float).reshape(-1, 3)
    b = np.asarray(problem.range_b, float).reshape(-1, 3)
    ra = _rotated(prior[i, 3], a)
    to_fixed = j < 0
    jj = np.where(to_fixed, 0, j)
    rb = _rotated(prior[jj, 3], b)
    p_b = np.where(to_fixed[:, None], b, prior[jj, :3] + rb)
    u, d = _unit(prior[i, :3] + ra - p_b)
    res = np.asarray(problem.range_value, float).reshape(-1) - d
    sig = np.maximum(np.asarray(problem.range_sigma, float).reshape(-1), 1e-3)
    w = np.minimum(1.0, GN_HUBER / np.maximum(np.abs(res), 1e-9)) / sig ** 2
    jac_i = np.column_stack([u, u[:, 0] * -ra[:, 1] + u[:, 1] * ra[:, 0]])
    jac_j = -np.column_stack([u, u[:, 0] * -rb[:, 1] + u[:, 1] * rb[:, 0]])
    for idx, jac, sel in ((i, jac_i, np.ones_like(to_fixed)), (jj, jac_j, ~to_fixed)):
        np.add.at(h, idx[sel], (w[sel, None, None] * jac[sel, :, None] * jac[sel, None, :]))
        np.add.at(g, idx[sel], (w[sel] * res[sel])[:, None] * jac[sel])


def _add_bearing_terms(problem: Problem, prior: np.ndarray, h: np.ndarray,
                       g: np.ndarray) -> None:
    """Each bearing as a position measurement of its target (observer at its prior)."""
    obs = np.asarray(problem.bearing_obs, np.int64).reshape(-1)
    tgt = np.asarray(problem.bearing_tgt, np.int64).reshape(-1)
    sel = tgt >= 0
    if not sel.any():
        return
    obs, tgt = obs[sel], tgt[sel]
    vec = np.asarray(problem.bearing_vec, float).reshape(-1, 3)[sel]
    o_pose = np.where((obs >= 0)[:, None], prior[np.maximum(obs, 0)], 0.0)
    w = _rotated(o_pose[:, 3], vec)
    u, d = _unit(prior[tgt, :3] - o_pose[:, :3])
    proj = np.eye(3)[None] - u[:, :, None] * u[:, None, :]
    info = proj / (np.maximum(d, 0.3) * GN_BEARING_SIGMA)[:, None, None] ** 2
    lateral = d[:, None] * (w - u)
    np.add.at(h, (tgt, slice(0, 3), slice(0, 3)), info)  # type: ignore[arg-type]
    np.add.at(g, (tgt, slice(0, 3)),  # type: ignore[arg-type]
              np.einsum("eij,ej->ei", info, lateral))


def gauss_newton_hint(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    """Block-diagonal (per robot, others at their priors) Gauss-Newton step from the prior.

    Returns the step (B, 4) (x, y, z clipped to +-5 m, yaw to +-1 rad; zero on unobservable
    DoF) and its standard deviations (B, 4) ``sqrt(diag((H + P^-1)^-1))``.
    """
    prior = np.asarray(problem.prior, float).reshape(-1, 4)
    b = prior.shape[0]
    h, g = np.zeros((b, 4, 4)), np.zeros((b, 4))
    _add_range_terms(problem, prior, h, g)
    _add_bearing_terms(problem, prior, h, g)
    cov = np.asarray(problem.prior_cov, float).reshape(-1, 4, 4) + 1e-9 * np.eye(4)
    obs = np.asarray(problem.observable, bool).reshape(-1, 4)
    info = h + np.linalg.inv(cov) + np.where(obs, 0.0, 1e6)[:, :, None] * np.eye(4)[None]
    step = np.linalg.solve(info, g[..., None])[..., 0] * obs
    std = np.sqrt(np.clip(np.diagonal(np.linalg.inv(info), axis1=1, axis2=2), 1e-10, 1e8))
    step = np.clip(step, [-5.0, -5.0, -5.0, -1.0], [5.0, 5.0, 5.0, 1.0])
    return step, std


def _range_sigmas(problem: Problem) -> dict[str, np.ndarray]:
    """Range sigma per edge in the order of :meth:`Problem.edges` (per destination type)."""
    sig = np.asarray(problem.range_sigma, float).reshape(-1)
    fixed = np.asarray(problem.range_j).reshape(-1) < 0
    return {"Fixed": sig[fixed],
            "Moving": np.concatenate([sig[~fixed], sig[~fixed]])}


def _range_features(value: np.ndarray, p_src: np.ndarray, p_dst: np.ndarray,
                    sigma: np.ndarray) -> np.ndarray:
    """(E, 13): clipped residual, tanh(residual / 0.3), unit vector src -> dst (3), the two
    residuals times the unit vector (6: the direction the destination should move), log
    distance, log10 sigma."""
    u, d = _unit(p_dst - p_src)
    res = value.reshape(-1) - d
    rc, rt = np.clip(res, -5.0, 5.0), np.tanh(res / 0.3)
    return np.column_stack([rc, rt, u, rc[:, None] * u, rt[:, None] * u, np.log1p(d) / 3.0,
                            np.log10(np.maximum(sigma, 1e-4))])


def _bearing_features(vec: np.ndarray, obs_pose: np.ndarray, tgt_pos: np.ndarray
                      ) -> np.ndarray:
    """(G, 10): measured bearing in the reference frame, predicted unit vector, lateral
    residual (m, clipped) and log distance."""
    c, s = np.cos(obs_pose[:, 3]), np.sin(obs_pose[:, 3])
    v = np.asarray(vec, float).reshape(-1, 3)
    w = np.column_stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1], v[:, 2]])
    u, d = _unit(tgt_pos - obs_pose[:, :3])
    lateral = np.clip(d[:, None] * (w - u), -5.0, 5.0)
    return np.column_stack([w, u, lateral, np.log1p(d) / 3.0])


def _edge_features(problem: Problem, nodes: dict[str, np.ndarray], et: EdgeType,
                   src: np.ndarray, dst: np.ndarray, feat: np.ndarray,
                   sig: dict[str, np.ndarray]) -> np.ndarray:
    mov, base = nodes["Moving_prior"], nodes["Base_prior"]
    fixed = np.asarray(problem.fixed_points, float).reshape(-1, 3)
    rel = et[1]
    if rel == "ext":
        rt = nodes["Moving"][src]
        return np.column_stack([rt, -rt[:, 1], rt[:, 0], np.zeros(len(src))])
    if rel == "range":
        pos = {"Moving": mov, "Fixed": fixed}
        key = "Moving" if et == ("Moving", "range", "Moving") else "Fixed"
        return _range_features(feat, pos[et[0]][src], pos[et[2]][dst], sig[key])
    ref_pose = np.zeros((len(src), 4))
    obs_pose = ref_pose if et[0] == "Ref" else base[src]
    tgt = np.zeros((len(src), 3)) if et[2] == "Fixed" else base[dst][:, :3]
    return _bearing_features(feat, obs_pose, tgt)


def graph_from_problem(problem: Problem, dtype: torch.dtype = torch.float32
                       ) -> tuple[dict[str, Tensor], EdgeDict]:
    """Tensors of one :class:`~amber_loc.problem.Problem` (features: module docstring).

    Returns:
        ``x_dict`` {type: (N_type, NODE_DIMS[type])} plus ``"Base_prior"`` (B, 4) and
        ``"Moving_prior"`` (B T, 3), and ``edge_dict`` {(src, rel, dst): (edge_index (2, E)
        long, edge_attr (E, EDGE_DIMS[rel]))} for every relation of :data:`EDGE_TYPES`
        (possibly with E = 0).
    """
    nodes = _node_features(problem)
    sig = _range_sigmas(problem)
    x_dict = {k: torch.as_tensor(v, dtype=dtype) for k, v in nodes.items()}
    edge_dict: EdgeDict = {}
    for et, (src, dst, feat) in problem.edges().items():
        src = np.asarray(src, np.int64).reshape(-1)
        dst = np.asarray(dst, np.int64).reshape(-1)
        attr = _edge_features(problem, nodes, et, src, dst, np.asarray(feat, float), sig)
        index = torch.as_tensor(np.stack([src, dst]))
        edge_dict[et] = (index, torch.as_tensor(attr.reshape(-1, EDGE_DIMS[et[1]]), dtype=dtype))
    return x_dict, edge_dict


def batch_graphs(graphs: Sequence[tuple[Mapping[str, Tensor],
                                        Mapping[EdgeType, tuple[Tensor, Tensor]]]]
                 ) -> tuple[dict[str, Tensor], EdgeDict, dict[str, Tensor]]:
    """Concatenate graphs into one disjoint graph (PyG-style batching).

    Node rows are stacked per type and every edge index is shifted by the node counts of the
    preceding graphs (source and destination types separately).

    Returns:
        ``x_dict``, ``edge_dict`` and ``batch_index_dict`` {type: (N_type,) graph of each node}.
    Raises:
        ValueError: on an empty list.
    """
    if not graphs:
        raise ValueError("batch_graphs needs at least one graph")
    types = list(dict.fromkeys(t for x, _ in graphs for t in x))
    rels = list(dict.fromkeys(et for _, e in graphs for et in e))
    offsets = {t: 0 for t in types}
    xs: dict[str, list[Tensor]] = {t: [] for t in types}
    batch: dict[str, list[Tensor]] = {t: [] for t in types}
    idx: dict[EdgeType, list[Tensor]] = {et: [] for et in rels}
    attr: dict[EdgeType, list[Tensor]] = {et: [] for et in rels}
    for g, (x_dict, edge_dict) in enumerate(graphs):
        for et, (ei, ea) in edge_dict.items():
            shift = torch.tensor([[offsets.get(et[0], 0)], [offsets.get(et[2], 0)]],
                                 dtype=ei.dtype, device=ei.device)
            idx[et].append(ei + shift)
            attr[et].append(ea)
        for t, x in x_dict.items():
            xs[t].append(x)
            batch[t].append(torch.full((x.shape[0],), g, dtype=torch.long, device=x.device))
            offsets[t] += x.shape[0]
    return ({t: torch.cat(v) for t, v in xs.items()},
            {et: (torch.cat(idx[et], 1), torch.cat(attr[et])) for et in rels},
            {t: torch.cat(v) for t, v in batch.items()})
