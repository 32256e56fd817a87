r"""Temporal graph matching network: ID-aware priors vs anonymous detections (paper IV-C, app. B).

One matching problem is one observer camera over a window of ``W`` frames (age 0 = current):

* priors: the predicted bearings of the other robots (known identity) in the observer's body
  frame, from the tracker's propagated estimate, with the predicted range and an angular
  uncertainty (``aux``: log range, log sigma);
* candidates: the anonymous detections of the same frames.

The tensors of a batch of B problems (see :class:`MatchInput`): priors (B, W, R, 3) + aux
(B, W, R, 2) + mask (B, W, R); candidates (B, W, K, 3) + mask (B, W, K); labels (B, W, K) the
prior slot each detection shows, -1 clutter (or a robot without a prior), only for training.

Edge kinds (eq. 2), all attention over the flattened node set of one problem:
self = same set, same frame; cross = other set, same frame; seq = same set, other frame.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from amber_env.checked import Checked, choice, flag, num

from .sinkhorn import NEG, log_optimal_transport, mutual_matches

__all__ = ["MatchingConfig", "MatchInput", "MatchingNetwork", "match_targets", "match_loss",
           "gate_priors", "STRATEGIES", "WINDOWS", "CHECKPOINT_VERSION"]

STRATEGIES = ("split", "sequential", "compact")
WINDOWS = (1, 2, 3, 4, 5)
CHECKPOINT_VERSION = 1
AUX_DIM = 2


@dataclass(frozen=True)
class MatchingConfig(Checked):
    """Hyper-parameters of :class:`MatchingNetwork` (validated; ValueError names the field).

    Attributes:
        dim: embedding width d.
        heads: attention heads (divides ``dim``).
        blocks: number of (self, cross, seq) layer triples (L = 3 * blocks attention layers).
        window: W frames per problem (1 .. 5); W = 1 has no seq edges.
        strategy: 'split' (frame to frame), 'sequential' (two stages), 'compact' (one matrix).
        sinkhorn_iters: Sinkhorn iterations at inference and training.
        sinkhorn_tol: inference only: stop the iterations early once the row marginals are
            within this relative error (0: always ``sinkhorn_iters``).
        threshold: keep a mutual match when its probability exceeds this.
        use_aux: feed the prior's range and uncertainty to the encoder.
        dustbin_init: initial dustbin score.
        geometric: add the prior's own likelihood ``beta * (cos - 1) / sigma^2`` (sigma the
            prior's angular uncertainty, beta learned) to same-frame scores, and a learned
            offset to cross-frame pairs of the compact matrix (our addition to the paper's pure
            dot product: the network only learns the context, not the angle kernel).
        gate_deg: step 0, a prior takes part in a frame only when some detection of that frame
            lies within this angle of it (None: all priors); gated priors are packed out of
            the tensors (the main saving at 16 robots) and count as unmatched.
        gate_sigmas: tighter gate, angle <= max(gate_sigmas * sigma, 2 deg) with sigma the
            prior's angular uncertainty (aux), within ``gate_deg`` (None: off).
    """

    dim: int = num(32, 8, 1024, integer=True)
    heads: int = num(4, 1, integer=True)
    blocks: int = num(2, 1, 16, integer=True)
    window: int = num(3, min(WINDOWS), max(WINDOWS), integer=True)
    strategy: str = choice("compact", *STRATEGIES)
    sinkhorn_iters: int = num(100, 0, 10_000, integer=True)
    sinkhorn_tol: float = num(1e-3, 0.0, 1.0, hi_open=True)
    threshold: float = num(0.2, 0.0, 1.0, hi_open=True)
    use_aux: bool = flag(True)
    dustbin_init: float = 1.0
    gate_deg: float | None = num(35.0, 0.0, 180.0, lo_open=True, optional=True)
    gate_sigmas: float | None = num(None, 0.0, 100.0, lo_open=True, optional=True)
    geometric: bool = flag(True)

    def _check(self) -> None:
        if self.dim % self.heads:
            raise ValueError(f"MatchingConfig.heads={self.heads!r} is not allowed; allowed: a "
                             f"divisor of dim={self.dim}")

    def replace(self, **changes: Any) -> MatchingConfig:
        return MatchingConfig(**{**asdict(self), **changes})


@dataclass
class MatchInput:
    """A padded batch of matching problems; age index 0 is the current frame.

    Attributes:
        prior_vec: (B, W, R, 3) predicted unit bearings of the other robots.
        prior_aux: (B, W, R, 2) [log predicted range, log angular sigma].
        prior_mask: (B, W, R) bool.
        cand_vec: (B, W, K, 3) detected unit bearings.
        cand_mask: (B, W, K) bool.
        labels: (B, W, K) long prior slot shown by each detection, -1 none (training only).
    """

    prior_vec: torch.Tensor
    prior_aux: torch.Tensor
    prior_mask: torch.Tensor
    cand_vec: torch.Tensor
    cand_mask: torch.Tensor
    labels: torch.Tensor | None = None

    def window(self, w: int) -> MatchInput:
        """The newest ``w`` frames."""
        lab = None if self.labels is None else self.labels[:, :w]
        return MatchInput(self.prior_vec[:, :w], self.prior_aux[:, :w], self.prior_mask[:, :w],
                          self.cand_vec[:, :w], self.cand_mask[:, :w], lab)


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class AttentionalPropagation(nn.Module):
    """Masked multi-head attention message + residual merge ``f + MLP([f || m])`` (eq. 2).

    Shapes: x (B, T, d) with T = Tp + Tc (priors first); ``groups`` = (pairs, has_key) with
    pairs a list of (query slice, key slice, bias (B*h, Tq, Tk) additive mask: 0 allowed, NEG
    not) whose query slices tile [0, T) in order, and has_key (B, T, 1) float. Every edge kind
    connects one set to one set (self / seq: P->P and C->C; cross: P->C and C->P), so
    attention runs per set pair instead of over T x T. A query with no allowed key gets a
    zero message.
    """

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.dim, self.heads = dim, heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.merge = _mlp([2 * dim, 2 * dim, dim])

    def forward(self, x: torch.Tensor, groups: tuple[list, torch.Tensor],
                nodes: tuple[torch.Tensor, int, int] | None = None,
                ws: dict | None = None) -> torch.Tensor:
        """x (B, T, d); or, with ``nodes`` = (index (N,) of the valid nodes in the flattened
        (B*T) order, B, T), x (N, d) holds only the valid nodes and has_key is (N, 1): the
        per-node maps (qkv, out, merge) then skip the padding, which never reaches a valid
        node (its keys are masked) and is zeroed at the end. ``ws`` (inference only, with
        ``nodes``): buffers reused by all layers of one forward (same kernels, no fresh
        allocations of the large per-layer temporaries)."""
        h_ = self.heads
        d = x.shape[-1]
        dh = d // h_
        qkv = self.qkv(x)
        if nodes is None:
            b, t, _ = x.shape
        else:
            idx, b, t = nodes
            if ws is None:
                qkv = qkv.new_zeros((b * t, 3 * d)).index_copy(0, idx, qkv)
            else:  # padding rows of the buffer stay zero
                qkv = ws["qkv"].index_copy_(0, idx, qkv)
        heads = qkv.view(b, t, 3, h_, dh).permute(2, 0, 3, 1, 4)
        if ws is None:
            q, k, v = heads.reshape(3, b * h_, t, dh)
        else:
            q, k, v = ws["qkvh"].copy_(heads).view(3, b * h_, t, dh)
        pairs, has_key = groups
        scale = 1.0 / math.sqrt(dh)
        parts = []
        for qs, ks, bias in pairs:
            kt = k[:, ks].transpose(1, 2)
            if ws is None:
                att = torch.baddbmm(bias, q[:, qs], kt, alpha=scale).softmax(-1)
            else:
                key = tuple(bias.shape)
                if key not in ws:
                    ws[key] = (bias.new_empty(key), bias.new_empty(key))
                s_buf, p_buf = ws[key]
                torch.baddbmm(bias, q[:, qs], kt, alpha=scale, out=s_buf)
                att = torch._softmax(s_buf, -1, False, out=p_buf)
            parts.append(torch.bmm(att, v[:, ks]))
        msg = parts[0] if len(parts) == 1 else torch.cat(parts, 1)  # (B*h, T, dh)
        msg = msg.view(b, h_, t, dh).transpose(1, 2)
        msg = msg.reshape(b, t, d) if nodes is None else msg.reshape(b * t, d)[nodes[0]]
        return x + self.merge(torch.cat([x, self.out(msg * has_key)], -1))


def _attention_groups(prior_mask: torch.Tensor, cand_mask: torch.Tensor, heads: int,
                      dtype: torch.dtype
                      ) -> tuple[torch.Tensor, dict[str, tuple[list, torch.Tensor]]]:
    """Node validity (B, T) and, per edge kind, the ([(query slice, key slice, bias
    (B*heads, Tq, Tk))], has_key (B, T, 1)) groups of :class:`AttentionalPropagation`, for the
    flattened node order [priors (w, r) ..., candidates (w, k) ...] (computed once per
    forward, shared by all layers of a kind).

    Edges: self = same set, same frame; cross = other set, same frame; seq = same set, other
    frame; all between valid nodes. Only the four set-pair blocks are built (P->P, C->C, P->C,
    C->P), as 0 / 1 float products (exact), never the full (B, T, T) boolean masks."""
    b, w, r = prior_mask.shape
    k = cand_mask.shape[2]
    dev = prior_mask.device
    pv, cv = prior_mask.reshape(b, w * r), cand_mask.reshape(b, w * k)
    valid = torch.cat([pv, cv], 1)
    pf, cf = pv.to(dtype), cv.to(dtype)
    fr = torch.arange(w, device=dev)
    fr_p, fr_c = fr.repeat_interleave(r), fr.repeat_interleave(k)
    same_pp = (fr_p[:, None] == fr_p[None, :]).to(dtype)
    same_cc = (fr_c[:, None] == fr_c[None, :]).to(dtype)
    same_pc = (fr_p[:, None] == fr_c[None, :]).to(dtype)
    pair_pp, pair_cc = pf[:, :, None] * pf[:, None, :], cf[:, :, None] * cf[:, None, :]
    cross_pc = pf[:, :, None] * cf[:, None, :] * same_pc
    allowed = {"self": (pair_pp * same_pp, pair_cc * same_cc),
               "cross": (cross_pc, cross_pc.transpose(1, 2)),
               "seq": (pair_pp * (1.0 - same_pp), pair_cc * (1.0 - same_cc))}
    sp, sc = slice(0, w * r), slice(w * r, w * (r + k))
    keys = {"self": (sp, sc), "cross": (sc, sp), "seq": (sp, sc)}
    out = {}
    for kind, (m_p, m_c) in allowed.items():
        groups = []
        for qs, ks, m in ((sp, keys[kind][0], m_p), (sc, keys[kind][1], m_c)):
            tq, tk = m.shape[1:]
            # allowed 1 -> 0, not allowed 0 -> NEG (exactly), one copy per head
            bias = (m[:, None].expand(b, heads, tq, tk) - 1.0).mul_(-NEG)
            groups.append((qs, ks, bias.reshape(b * heads, tq, tk).contiguous()))
        has_key = torch.cat([m_p.sum(-1, keepdim=True), m_c.sum(-1, keepdim=True)], 1) > 0
        out[kind] = (groups, has_key.to(dtype))
    return valid, out


def gate_priors(x: MatchInput, gate_deg: float | None, gate_sigmas: float | None = None
                ) -> tuple[MatchInput, torch.Tensor]:
    """Step 0: drop priors farther than ``gate_deg`` from every detection of their frame and
    pack the rest to the front, cropped to the largest count.

    Returns the packed input (labels remapped, a gated-out true prior's detections -> -1) and
    slots (B, W, R') the original prior slot of each packed one (-1 empty).
    """
    b, w, r = x.prior_mask.shape
    keep = x.prior_mask
    if gate_deg is not None and r and x.cand_vec.shape[2]:
        cos = torch.einsum("bwrc,bwkc->bwrk", x.prior_vec, x.cand_vec)
        best = torch.where(x.cand_mask[:, :, None, :], cos, torch.full_like(cos, -2.0)).amax(-1)
        lim = torch.full_like(best, math.radians(gate_deg))
        if gate_sigmas is not None:
            sig = torch.exp(x.prior_aux[..., 1]) * gate_sigmas
            lim = torch.minimum(lim, sig.clamp(min=math.radians(2.0)))
        keep = keep & (best >= torch.cos(lim.clamp(max=math.pi)))
    order = torch.argsort((~keep).to(torch.int8), dim=2, stable=True)
    r_new = int(keep.sum(2).max()) if keep.numel() else 0
    order = order[:, :, :r_new]
    kept = torch.gather(keep, 2, order)
    slots = torch.where(kept, order, torch.full_like(order, -1))
    g = lambda t: torch.gather(t, 2, order[..., None].expand(-1, -1, -1, t.shape[-1]))  # noqa: E731
    labels = x.labels
    if labels is not None:
        inv = torch.full((b, w, r + 1), -1, dtype=torch.long, device=keep.device)
        src = torch.where(kept, torch.arange(r_new, device=keep.device).expand_as(order),
                          torch.full_like(order, -1))
        inv.scatter_(2, torch.where(kept, order, torch.full_like(order, r)), src)
        lab = torch.where(labels >= 0, labels, torch.full_like(labels, r))
        labels = torch.gather(inv, 2, lab)
    return MatchInput(g(x.prior_vec), g(x.prior_aux), kept, x.cand_vec, x.cand_mask,
                      labels), slots


def match_targets(prior_mask: torch.Tensor, cand_mask: torch.Tensor, labels: torch.Tensor,
                  compact: bool) -> torch.Tensor:
    """Boolean target of the augmented assignment.

    Args:
        prior_mask: (B, W, R); cand_mask, labels: (B, W, K).
        compact: one (W*R+1) x (W*K+1) target (matches only within a frame); else per frame
            (B*W, R+1, K+1).
    """
    b, w, r = prior_mask.shape
    k = cand_mask.shape[2]
    lab = torch.where(cand_mask & (labels >= 0), labels, torch.full_like(labels, -1))
    ok = lab >= 0
    lab = torch.where(ok, lab, torch.zeros_like(lab))
    ok = ok & torch.gather(prior_mask, 2, lab)  # the labelled prior exists
    hit = torch.zeros((b, w, r, k), dtype=torch.bool, device=labels.device)
    hit.scatter_(2, lab[:, :, None, :], ok[:, :, None, :])
    if compact:
        eye = torch.eye(w, dtype=torch.bool, device=labels.device)
        core = hit[:, :, :, None, :] & eye[None, :, None, :, None]  # (B, W, R, W, K)
        core = core.reshape(b, w * r, w * k)
        pm, cm = prior_mask.reshape(b, w * r), cand_mask.reshape(b, w * k)
    else:
        core = hit.reshape(b * w, r, k)
        pm, cm = prior_mask.reshape(b * w, r), cand_mask.reshape(b * w, k)
    return _augment_target(core, pm, cm)


def _augment_target(core: torch.Tensor, row_mask: torch.Tensor,
                    col_mask: torch.Tensor) -> torch.Tensor:
    """(B, M, N) bool matches -> (B, M+1, N+1) with unmatched valid rows/cols on the dustbins."""
    row_bin = row_mask & ~core.any(2)
    col_bin = col_mask & ~core.any(1)
    top = torch.cat([core, row_bin[:, :, None]], 2)
    bottom = torch.cat([col_bin, torch.zeros_like(col_bin[:, :1])], 1)[:, None]
    return torch.cat([top, bottom], 1)


def match_loss(log_p: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Eq. 4 averaged over supervised entries: -mean(log_p over true matches and dustbin
    entries of unmatched rows / columns). log_p, target: (B, M+1, N+1). 0 if nothing to
    supervise."""
    picked = torch.where(target, log_p, torch.zeros_like(log_p))
    return -picked.sum() / target.sum().clamp(min=1)


class MatchingNetwork(nn.Module):
    """Temporal attentional GNN + multi-frame Sinkhorn matching.

    Pipeline (:meth:`forward`):

    0. Gate: priors far from every detection of their frame are dropped (``gate_deg``).
    1. Encode: a shared MLP embeds every bearing (3) [+ aux (2) for priors, zeros for
       candidates]; learned set-type and frame-age embeddings are added -> (B, T, d) with
       T = W * (R + K).
    2. Aggregate: ``blocks`` x (self, cross, seq) masked attention layers with residuals (eq. 2).
    3. Project: final linear maps; scores = <f_P, f_C> / sqrt(d).
    4. Assign: log-space Sinkhorn with a learnable dustbin, by strategy:
       split = one (R+1) x (K+1) problem per frame; compact = one (W*R+1) x (W*K+1) problem;
       sequential = stage 1 camera frame-to-frame Sinkhorn (current vs each older frame) whose
       soft assignment aggregates each current detection's track, priors averaged over frames
       (identities known), then stage 2 prior-sequence vs camera-sequence Sinkhorn.
    5. Decide: mutual matches above ``threshold`` in the current frame's block; others -1.

    The constructor only builds modules (no I/O); :meth:`reset_parameters` re-initializes.
    """

    def __init__(self, config: MatchingConfig | None = None) -> None:
        super().__init__()
        self.config = config or MatchingConfig()
        c = self.config
        d = c.dim
        self.encoder = _mlp([3 + AUX_DIM + 1, 32, 64, 64, d])  # paper: 3 -> 32 -> 64 -> 64 -> 64
        self.set_emb = nn.Embedding(2, d)
        self.age_emb = nn.Embedding(max(WINDOWS), d)
        kinds = ("self", "cross", "seq")
        self.layers = nn.ModuleList(AttentionalPropagation(d, c.heads)
                                    for _ in range(c.blocks) for _ in kinds)
        self.kinds = [kind for _ in range(c.blocks) for kind in kinds]
        self.proj_p = nn.Linear(d, d)
        self.proj_c = nn.Linear(d, d)
        self.proj_seq = nn.Linear(d, d)  # stage-1 camera-camera (sequential)
        self.agg = _mlp([2 * d, 2 * d, d])  # sequence aggregation (sequential)
        self.bin_score = nn.Parameter(torch.tensor(float(c.dustbin_init)))
        self.geo_scale = nn.Parameter(torch.tensor(0.5))
        self.cross_bias = nn.Parameter(torch.tensor(-2.0))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Default PyTorch init for linear layers, N(0, 0.1) embeddings, the dustbin score."""
        for mod in self.modules():
            if isinstance(mod, nn.Linear):
                mod.reset_parameters()
            elif isinstance(mod, nn.Embedding):
                nn.init.normal_(mod.weight, std=0.1)
        with torch.no_grad():
            self.bin_score.fill_(float(self.config.dustbin_init))
            self.geo_scale.fill_(0.5)
            self.cross_bias.fill_(-2.0)

    def extra_repr(self) -> str:
        c = self.config
        n = sum(p.numel() for p in self.parameters())
        return (f"strategy={c.strategy}, window={c.window}, dim={c.dim}, heads={c.heads}, "
                f"layers={3 * c.blocks}, sinkhorn_iters={c.sinkhorn_iters}, "
                f"threshold={c.threshold}, params={n}")

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, **overrides: Any) -> MatchingNetwork:
        """Load a checkpoint written by :mod:`amber_loc.matching.train` (config + weights);
        ``overrides`` replace config fields that do not change the weights (window, strategy,
        sinkhorn_iters, sinkhorn_tol, threshold, gate_deg, gate_sigmas)."""
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        if not isinstance(ckpt, dict) or ckpt.get("version") != CHECKPOINT_VERSION:
            raise ValueError(f"{path}: not a matching checkpoint of version "
                             f"{CHECKPOINT_VERSION} (got {ckpt.get('version')!r})"
                             if isinstance(ckpt, dict) else f"{path}: not a checkpoint dict")
        allowed = {"window", "strategy", "sinkhorn_iters", "sinkhorn_tol", "threshold",
                   "gate_deg", "gate_sigmas"}
        bad = sorted(set(overrides) - allowed)
        if bad:
            raise ValueError(f"from_checkpoint overrides {bad} not allowed; allowed: "
                             f"{sorted(allowed)}")
        cfg = MatchingConfig(**ckpt["config"]).replace(**overrides)
        net = cls(cfg)
        net.load_state_dict(ckpt["state_dict"])
        net.eval()
        return net

    def with_config(self, **changes: Any) -> MatchingNetwork:
        """A view sharing these weights with another window / strategy / iterations."""
        other = MatchingNetwork.__new__(MatchingNetwork)
        nn.Module.__init__(other)
        other.__dict__.update({k: v for k, v in self.__dict__.items()})
        other.config = self.config.replace(**changes)
        return other

    # -- forward ---------------------------------------------------------------------------
    def encode(self, x: MatchInput) -> tuple[torch.Tensor, torch.Tensor]:
        """Steps 1-3: (B, W, R, d) prior and (B, W, K, d) candidate features."""
        b, w, r, _ = x.prior_vec.shape
        k = x.cand_vec.shape[2]
        dev, dt = x.prior_vec.device, x.prior_vec.dtype
        aux = x.prior_aux if self.config.use_aux else torch.zeros_like(x.prior_aux)
        p_in = torch.cat([x.prior_vec, aux, torch.ones((b, w, r, 1), dtype=dt, device=dev)], -1)
        c_in = torch.cat([x.cand_vec, torch.zeros((b, w, k, AUX_DIM + 1), dtype=dt,
                                                  device=dev)], -1)
        # one encoder pass over both sets; node order [priors (w, r) ..., candidates (w, k)]
        h = self.encoder(torch.cat([p_in.reshape(b, w * r, -1), c_in.reshape(b, w * k, -1)], 1))
        ages = self.age_emb.weight[:w]
        set_emb = torch.cat([self.set_emb.weight[:1].expand(w * r, -1),
                             self.set_emb.weight[1:].expand(w * k, -1)])
        age_emb = torch.cat([ages.repeat_interleave(r, 0), ages.repeat_interleave(k, 0)])
        h = h + set_emb + age_emb
        valid, masks = _attention_groups(x.prior_mask, x.cand_mask, self.config.heads, h.dtype)
        # only the valid nodes go through the per-node maps (see AttentionalPropagation)
        t, d = h.shape[1], h.shape[2]
        idx = valid.reshape(-1).nonzero()[:, 0]
        nodes = (idx, b, t)
        packed = {kind: (groups, has_key.reshape(b * t, 1)[idx])
                  for kind, (groups, has_key) in masks.items()}
        hp = h.reshape(b * t, d)[idx]
        ws = None
        if not torch.is_grad_enabled():
            heads = self.config.heads
            ws = {"qkv": h.new_zeros((b * t, 3 * d)),
                  "qkvh": h.new_empty((3, b, heads, t, d // heads))}
        for layer, kind in zip(self.layers, self.kinds, strict=True):
            if kind == "seq" and w == 1:
                continue
            hp = layer(hp, packed[kind], nodes, ws)
        h = hp.new_zeros((b * t, d)).index_copy(0, idx, hp).view(b, t, d)
        return h[:, : w * r].reshape(b, w, r, -1), h[:, w * r:].reshape(b, w, k, -1)

    def _scores(self, fp: torch.Tensor, fc: torch.Tensor, x: MatchInput | None = None,
                frames: tuple[int, int] | None = None) -> torch.Tensor:
        """(B', M, d), (B', N, d) -> (B', M, N) scores <f_P, f_C> / sqrt(d) [+ geometric term
        from ``x`` flattened like fp / fc; ``frames`` = (W, W) when rows and columns span W
        frames (compact), None when they are one frame each]."""
        s = self.proj_p(fp) @ self.proj_c(fc).transpose(-1, -2) / math.sqrt(self.config.dim)
        if x is None or not self.config.geometric:
            return s
        b, w, r, _ = x.prior_vec.shape
        k = x.cand_vec.shape[2]
        shape = (-1, fp.shape[1], 3), (-1, fc.shape[1], 3)
        cos = x.prior_vec.reshape(shape[0]) @ x.cand_vec.reshape(shape[1]).transpose(-1, -2)
        sig2 = torch.exp(2.0 * x.prior_aux[..., 1]).reshape(-1, fp.shape[1], 1)
        if not self.config.use_aux:
            sig2 = torch.full_like(sig2, math.radians(5.0) ** 2)
        geo = (self.geo_scale * (cos - 1.0) / sig2).clamp(min=-50.0)
        if frames is None:
            return s + geo
        fr = torch.arange(w, device=s.device)
        same = fr.repeat_interleave(r)[:, None] == fr.repeat_interleave(k)[None, :]
        return s + torch.where(same, geo, self.cross_bias.expand_as(geo))

    def forward(self, x: MatchInput, strategy: str | None = None) -> dict[str, torch.Tensor]:
        """Steps 0-5.

        Returns a dict: ``assign`` (B, K) long prior slot per current detection (-1 none),
        ``prob`` (B, K) its match probability (0 where none), ``log_p`` the strategy's log
        assignment, ``loss`` (scalar, eq. 4; only when ``x.labels`` is given).
        """
        return self.run(x, (strategy or self.config.strategy,))[0]

    def run(self, x: MatchInput, strategies: tuple[str, ...]) -> list[dict[str, torch.Tensor]]:
        """:meth:`forward` for several strategies sharing one gate + encoder pass (training)."""
        for st in strategies:
            if st not in STRATEGIES:
                raise ValueError(f"strategy={st!r} is not allowed; allowed: {list(STRATEGIES)}")
        x, slots = gate_priors(x, self.config.gate_deg, self.config.gate_sigmas)
        b, w, r, _ = x.prior_vec.shape
        k = x.cand_vec.shape[2]
        if b == 0 or r == 0 or k == 0:
            return [self._empty(b, k, x.prior_vec) for _ in strategies]
        fp, fc = self.encode(x)
        fn = {"split": self._split, "compact": self._compact, "sequential": self._sequential}
        outs = []
        for st in strategies:
            out = fn[st](x, fp, fc)
            orig = torch.gather(slots[:, 0], 1, out["assign"].clamp(min=0))
            out["assign"] = torch.where(out["assign"] >= 0, orig, out["assign"])
            outs.append(out)
        return outs

    def _empty(self, b: int, k: int, ref: torch.Tensor) -> dict[str, torch.Tensor]:
        zero = ref.sum() * 0.0
        return {"assign": torch.full((b, k), -1, dtype=torch.long, device=ref.device),
                "prob": torch.zeros((b, k), dtype=ref.dtype, device=ref.device),
                "log_p": torch.zeros((b, 1, k + 1), dtype=ref.dtype, device=ref.device),
                "loss": zero + self.bin_score * 0.0}

    def _sinkhorn(self, s: torch.Tensor, rm: torch.Tensor, cm: torch.Tensor) -> torch.Tensor:
        c = self.config
        return log_optimal_transport(s, self.bin_score, c.sinkhorn_iters, rm, cm, c.sinkhorn_tol)

    def _decide(self, block: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, R+1, K+1) current-frame log assignment -> assign (B, K), prob (B, K)."""
        idx = mutual_matches(block.transpose(1, 2), self.config.threshold)
        lp = torch.gather(block[:, :-1, :-1], 1, idx.clamp(min=0)[:, None, :])[:, 0]
        prob = torch.where(idx >= 0, lp.exp(), torch.zeros_like(lp))
        return idx, prob

    def _finish(self, block: torch.Tensor, log_p: torch.Tensor,
                loss: torch.Tensor | None) -> dict[str, torch.Tensor]:
        assign, prob = self._decide(block)
        out = {"assign": assign, "prob": prob, "log_p": log_p}
        if loss is not None:
            out["loss"] = loss
        return out

    def _split(self, x: MatchInput, fp: torch.Tensor, fc: torch.Tensor
               ) -> dict[str, torch.Tensor]:
        b, w, r, d = fp.shape
        k = fc.shape[2]
        s = self._scores(fp.reshape(b * w, r, d), fc.reshape(b * w, k, d), x)
        log_p = self._sinkhorn(s, x.prior_mask.reshape(b * w, r), x.cand_mask.reshape(b * w, k))
        loss = None
        if x.labels is not None:
            loss = match_loss(log_p, match_targets(x.prior_mask, x.cand_mask, x.labels, False))
        log_p = log_p.view(b, w, r + 1, k + 1)
        return self._finish(log_p[:, 0], log_p, loss)

    def _compact(self, x: MatchInput, fp: torch.Tensor, fc: torch.Tensor
                 ) -> dict[str, torch.Tensor]:
        b, w, r, d = fp.shape
        k = fc.shape[2]
        s = self._scores(fp.reshape(b, w * r, d), fc.reshape(b, w * k, d), x, (w, w))
        log_p = self._sinkhorn(s, x.prior_mask.reshape(b, w * r), x.cand_mask.reshape(b, w * k))
        loss = None
        if x.labels is not None:
            loss = match_loss(log_p, match_targets(x.prior_mask, x.cand_mask, x.labels, True))
        block = torch.cat([torch.cat([log_p[:, :r, :k], log_p[:, :r, -1:]], 2),
                           torch.cat([log_p[:, -1:, :k], log_p[:, -1:, -1:]], 2)], 1)
        return self._finish(block, log_p, loss)

    def _sequential(self, x: MatchInput, fp: torch.Tensor, fc: torch.Tensor
                    ) -> dict[str, torch.Tensor]:
        b, w, r, d = fp.shape
        k = fc.shape[2]
        cur, loss1 = fc[:, 0], None
        track = torch.zeros_like(cur)
        if w > 1:  # stage 1: current detections vs each older frame's detections
            g = self.proj_seq(fc)
            s1 = g[:, :1] @ g[:, 1:].transpose(-1, -2) / math.sqrt(d)  # (B, W-1, K, K)
            rm = x.cand_mask[:, :1].expand(b, w - 1, k).reshape(-1, k)
            lp1 = self._sinkhorn(s1.reshape(-1, k, k), rm, x.cand_mask[:, 1:].reshape(-1, k))
            soft = lp1[:, :k, :k].exp().view(b, w - 1, k, k)
            track = torch.einsum("bwij,bwjd->bid", soft, fc[:, 1:]) / (w - 1)
            if x.labels is not None:
                loss1 = match_loss(lp1, self._track_targets(x))
        c_seq = cur + self.agg(torch.cat([cur, track], -1))
        pm = x.prior_mask[..., None].to(fp.dtype)
        p_mean = (fp * pm).sum(1) / pm.sum(1).clamp(min=1.0)
        p_seq = fp[:, 0] + self.agg(torch.cat([fp[:, 0], p_mean], -1))
        s2 = self._scores(p_seq, c_seq, x.window(1))
        log_p = self._sinkhorn(s2, x.prior_mask[:, 0], x.cand_mask[:, 0])
        loss = None
        if x.labels is not None:
            t2 = match_targets(x.prior_mask[:, :1], x.cand_mask[:, :1], x.labels[:, :1], False)
            loss = match_loss(log_p, t2) + (0.0 if loss1 is None else 0.5 * loss1)
        return self._finish(log_p, log_p, loss)

    @staticmethod
    def _track_targets(x: MatchInput) -> torch.Tensor:
        """Stage-1 target ((B*(W-1)), K+1, K+1): current detection i = older detection j when
        both show the same prior slot."""
        assert x.labels is not None
        b, w, k = x.labels.shape
        lab = torch.where(x.cand_mask, x.labels, torch.full_like(x.labels, -1))
        cur, old = lab[:, :1, :, None], lab[:, 1:, None, :]
        core = (cur == old) & (cur >= 0)
        rm = x.cand_mask[:, :1].expand(b, w - 1, k).reshape(-1, k)
        return _augment_target(core.reshape(-1, k, k), rm, x.cand_mask[:, 1:].reshape(-1, k))
