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
import warnings
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from amber_env.checked import Checked, num
from amber_loc.problem import EDGE_TYPES, NODE_TYPES

__all__ = ["segment_softmax", "EdgePlan", "EdgeGATConv", "HeteroEGATLayer", "HeteroEGAT",
           "EGATConfig", "graph_from_problem", "graphs_from_problems", "batch_graphs",
           "relation_key", "NODE_DIMS", "EDGE_DIMS", "PRIOR_KEYS", "gauss_newton_hint"]

from .egat_graph import (  # noqa: F401  (the graph format, re-exported here)
    EDGE_DIMS,
    GN_BEARING_SIGMA,
    GN_HUBER,
    NODE_DIMS,
    PRIOR_KEYS,
    EdgeDict,
    EdgeType,
    batch_graphs,
    gauss_newton_hint,
    graph_from_problem,
    graphs_from_problems,
)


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


def _csr(crow: Tensor, col: Tensor, values: Tensor, size: tuple[int, int]) -> Tensor:
    """A sparse CSR matrix (torch's one-time "beta" notice silenced)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        return torch.sparse_csr_tensor(crow, col, values, size, check_invariants=False)


@dataclass(frozen=True)
class EdgePlan:
    """The edges of one relation grouped by (destination, head) as compressed sparse rows, for
    the inference path of :class:`EdgeGATConv` (built once per forward, shared by the layers).

    Row ``i * H + h`` of the attention matrix holds the edges into ``i`` (by edge index) for
    head ``h``; ``value_index`` picks their weights from the flattened (E, H) attention,
    ``col_src`` is ``src * H + h`` (columns of the per-head source features (N_src * H, C)) and
    ``col_edge`` the edge (columns of the edge features (E, d)), ``col_node`` the source node
    (columns of the source embeddings (N_src, F)). ``has_edge`` (N_dst,) float is
    1 where a destination has an incoming edge.
    """

    crow: Tensor
    col_src: Tensor
    col_edge: Tensor
    col_node: Tensor
    value_index: Tensor
    has_edge: Tensor
    num_src: int
    num_dst: int

    @staticmethod
    def build(edge_index: Tensor, num_src: int, num_dst: int, heads: int,
              dtype: torch.dtype = torch.float32) -> EdgePlan:
        """The plan of ``edge_index`` (2, E) (host NumPy: a few small integer ops)."""
        dev = edge_index.device
        src, dst = edge_index[0].cpu().numpy(), edge_index[1].cpu().numpy()
        e, h = int(src.size), heads
        perm = np.argsort(dst, kind="stable")  # edges by destination, in edge order
        counts = np.bincount(dst, minlength=num_dst)
        starts = np.cumsum(counts) - counts
        ds = dst[perm]
        rank = np.arange(e) - starts[ds]  # position among the edges into the same node
        row0 = h * starts[:, None] + np.arange(h) * counts[:, None]  # (N_dst, H) row starts
        pos = row0[ds] + rank[:, None]  # (E, H) slot of sorted edge r, head h
        e_sorted = np.empty(e * h, np.int64)
        h_of = np.empty(e * h, np.int64)
        e_sorted[pos] = perm[:, None]
        h_of[pos] = np.arange(h)
        crow = np.append(row0.reshape(-1), e * h)

        def t(a: np.ndarray) -> Tensor:
            return torch.from_numpy(np.ascontiguousarray(a, np.int64)).to(dev)

        return EdgePlan(t(crow), t(src[e_sorted] * h + h_of), t(e_sorted), t(src[e_sorted]),
                        t(e_sorted * h + h_of),
                        torch.from_numpy(counts > 0).to(device=dev, dtype=dtype),
                        num_src, num_dst)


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
                return_attention: bool = False, plan: EdgePlan | None = None
                ) -> Tensor | tuple[Tensor, Tensor]:
        """See the class docstring; ``x_dst=None`` uses ``x_src`` (homogeneous relation).

        ``plan`` (:class:`EdgePlan` of ``edge_index``) selects the inference path, used without
        autograd and without active dropout: the attention-weighted sums are sparse matrix
        products, and the edge term is summed before its projection
        (sum_j alpha_ji Theta_edge e_ji = Theta_edge sum_j alpha_ji e_ji), so nothing of size
        (E, heads * out_channels) is formed. Equal to the plain path up to float rounding
        (about 1e-6 relative in float32).
        """
        x_dst = x_src if x_dst is None else x_dst
        if edge_index.dim() != 2 or edge_index.shape[0] != 2:
            raise ValueError(f"edge_index has shape {tuple(edge_index.shape)}; expected (2, E)")
        if edge_attr.shape != (edge_index.shape[1], self.edge_dim):
            raise ValueError(f"edge_attr has shape {tuple(edge_attr.shape)}; expected "
                             f"({edge_index.shape[1]}, {self.edge_dim})")
        if plan is not None and not return_attention and not torch.is_grad_enabled() and \
                not (self.training and self.dropout > 0) and edge_index.shape[1] > 0:
            return self._forward_planned(x_src, x_dst, edge_index, edge_attr, plan)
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

    def _forward_planned(self, x_src: Tensor, x_dst: Tensor, edge_index: Tensor,
                         edge_attr: Tensor, plan: EdgePlan) -> Tensor:
        h, c, d, n_dst = self.heads, self.out_channels, self.edge_dim, x_dst.shape[0]
        e = edge_index.shape[1]
        src, dst = edge_index[0], edge_index[1]
        n_src, f_src = x_src.shape
        xs = self.lin_self(x_dst).view(-1, h, c)
        w_edge = self.lin_edge.weight.view(h, c, d)
        a_self = (xs * self.att_self).sum(-1)            # (N_dst, H)
        few_dst = n_dst < n_src  # then sum the source embeddings first, project after
        if few_dst:
            w_neigh = self.lin_neigh.weight.view(h, c, f_src)
            a_neigh = x_src @ (w_neigh * self.att_neigh.view(h, c, 1)).sum(1).t()  # (N_src, H)
        else:
            xn = self.lin_neigh(x_src).view(-1, h, c)
            a_neigh = (xn * self.att_neigh).sum(-1)      # (N_src, H)
        a_edge = edge_attr @ (w_edge * self.att_edge.view(h, c, 1)).sum(1).t()  # (E, H)
        logits = a_self.index_select(0, dst) + a_neigh.index_select(0, src) + a_edge
        logits = nn.functional.leaky_relu(logits, self.negative_slope)
        alpha = segment_softmax(logits, dst, n_dst)
        vals = alpha.reshape(-1).index_select(0, plan.value_index)
        if few_dst:
            att_x = _csr(plan.crow, plan.col_node, vals, (n_dst * h, n_src))
            agg_x = (att_x @ x_src).view(n_dst, h, f_src)  # alpha-weighted source embeddings
            out = torch.bmm(agg_x.transpose(0, 1), w_neigh.transpose(1, 2)).transpose(0, 1)
        else:
            att_src = _csr(plan.crow, plan.col_src, vals, (n_dst * h, n_src * h))
            out = (att_src @ xn.reshape(-1, c)).view(n_dst, h, c)
        att_edge = _csr(plan.crow, plan.col_edge, vals, (n_dst * h, e))
        agg = (att_edge @ edge_attr).view(n_dst, h, d)  # alpha-weighted edge features
        out = out + torch.bmm(agg.transpose(0, 1), w_edge.transpose(1, 2)).transpose(0, 1)
        mask = plan.has_edge.to(xs.dtype).view(-1, 1, 1)
        out = out + xs * mask
        res = out.reshape(n_dst, h * c) if self.concat else out.mean(1)
        if self.bias is not None:
            res = res + self.bias * mask.view(-1, 1)
        return res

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
                edge_dict: Mapping[EdgeType, tuple[Tensor, Tensor]],
                plans: Mapping[EdgeType, EdgePlan] | None = None,
                dst_types: Collection[str] | None = None) -> dict[str, Tensor]:
        """``plans``: :class:`EdgePlan` per relation (the convolutions' inference path);
        ``dst_types``: update only these node types (the others pass through unchanged; default
        all)."""
        sums: dict[str, Tensor] = {}
        counts: dict[str, Tensor] = {}
        for et, (edge_index, edge_attr) in edge_dict.items():
            key = relation_key(et)
            if key not in self.convs:
                raise ValueError(f"unknown relation {et}; known: {self.edge_types}")
            if edge_index.shape[1] == 0 or (dst_types is not None and et[2] not in dst_types):
                continue
            s, _, d = et
            plan = None if plans is None else plans.get(et)
            out = self.convs[key](x_dict[s], x_dict[d], edge_index, edge_attr, plan=plan)
            if plan is not None:
                present = plan.has_edge.to(out.dtype)
            else:
                present = torch.zeros(x_dict[d].shape[0], dtype=out.dtype, device=out.device)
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
class EGATConfig(Checked):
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

    hidden: int = num(64, 1, integer=True)
    heads: int = num(3, 1, integer=True)
    layers: int = num(4, 1, integer=True)
    head_hidden: int = num(32, 1, integer=True)
    negative_slope: float = num(0.2, 0.0)
    dropout: float = num(0.0, 0.0, 1.0, hi_open=True)
    var_min: float = num(1e-4, 0.0, lo_open=True, finite=True)
    var_max: float = num(10.0, 0.0, lo_open=True, finite=True)
    correction_init_scale: float = num(0.01, 0.0, 1.0)
    max_position_correction: float = num(3.0, 0.0, lo_open=True, finite=True)
    max_yaw_correction: float = num(0.6, 0.0, lo_open=True, finite=True)

    def _check(self) -> None:
        if not self.var_min < self.var_max:
            raise ValueError(f"EGATConfig.var_min={self.var_min!r} is not allowed with "
                             f"var_max={self.var_max!r}; allowed var_min < var_max")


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
                edge_dict: Mapping[EdgeType, tuple[Tensor, Tensor]],
                base_only: bool = False) -> dict[str, Tensor]:
        """See the class docstring. ``base_only``: only the Base outputs (``base_delta``,
        ``base_pose``, ``base_var``; the same values), skipping what only the Moving outputs
        need (the Moving heads and, in the last layers, the relations whose results no Base
        embedding reads)."""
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
        plans = None
        if not torch.is_grad_enabled() and not (self.training and self.config.dropout > 0):
            plans = {et: EdgePlan.build(ei, x_dict[et[0]].shape[0], x_dict[et[2]].shape[0],
                                        self.config.heads, h["Base"].dtype)
                     for et, (ei, _) in edge_dict.items() if ei.shape[1] > 0}
        needed = self._needed_types(edge_dict, base_only)
        for layer, dst_types in zip(self.layers, needed):
            h = layer(h, edge_dict, plans, dst_types)
        cfg = self.config
        base, moving = x_dict["Base_prior"], x_dict["Moving_prior"]
        observable = x_dict["Base"][:, 6:10]
        raw = self.base_delta(h["Base"])
        cp, cy = cfg.max_position_correction, cfg.max_yaw_correction
        d_base = torch.cat([cp * torch.tanh(raw[:, :3] / cp), cy * torch.tanh(raw[:, 3:] / cy)],
                           -1) * observable
        yaw = base[:, 3] + d_base[:, 3]
        yaw = torch.atan2(torch.sin(yaw), torch.cos(yaw))
        out = {"base_delta": d_base,
               "base_pose": torch.cat([base[:, :3] + d_base[:, :3], yaw.unsqueeze(-1)], -1),
               "base_var": self._variance(self.base_var(h["Base"]))}
        if base_only:
            return out
        d_mov = cp * torch.tanh(self.moving_delta(h["Moving"]) / cp)
        out.update({"moving_delta": d_mov, "moving_position": moving + d_mov,
                    "moving_var": self._variance(self.moving_var(h["Moving"]))})
        return out

    def _needed_types(self, edge_dict: Mapping[EdgeType, tuple[Tensor, Tensor]],
                      base_only: bool) -> list[set[str] | None]:
        """Per layer, the node types whose update a later read needs (None: all): backwards
        from the Base outputs, a layer must update the destinations the next layer reads as
        its relations' sources or destinations."""
        n = len(self.layers)
        if not base_only:
            return [None] * n
        out: list[set[str] | None] = [None] * n
        need = {"Base"}
        for k in range(n - 1, -1, -1):
            out[k] = set(need)
            rels = [et for et, (ei, _) in edge_dict.items() if et[2] in need and ei.shape[1]]
            need = need | {et[0] for et in rels}
        return out

    def __repr__(self) -> str:
        c = self.config
        return (f"{self.__class__.__name__}(hidden={c.hidden}, heads={c.heads}, "
                f"layers={c.layers})")
