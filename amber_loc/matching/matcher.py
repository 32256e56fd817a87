"""Bearing association for trackers: handcraft, ground truth, or the matching network.

Every matcher has ``reset()`` and ``associate(frame, poses, cov=None, truth=None) -> (N, K)``
int array, exactly the output of :func:`amber_loc.trackers.pgo.associate_nearest`: the robot
index each detection shows, -1 unmatched (clutter), -2 padding. ``poses`` (N, 4) are the prior
(x, y, z, yaw) of all robots in the frame the tracker uses (the map frame, or a robot's own
frame with that robot at the origin: predicted bearings do not depend on the common frame);
``cov`` (N, 4, 4) their covariance (optional). After a call, ``last_scores`` (N, K) holds the
match probability (network), the cosine (handcraft) or 1 (truth) of each assigned detection,
0 elsewhere.

Methods (:data:`METHODS`, :func:`make_matcher`): ``truth``, ``handcraft@<cos>`` (e.g. 0.9,
0.99), ``likelihood`` (:class:`~amber_loc.matching.likelihood.LikelihoodMatcher`: Hungarian
assignment of bearing log-likelihood ratios with field of view and occlusion), ``gnn-win1``
(window 1, split), ``tgnn-{split,seq,compact}-win{3,5}``; any of them but ``truth`` with
``+joint`` (:mod:`~amber_loc.matching.joint`: re-associated on the frame's jointly corrected
prior) or ``+track`` (:mod:`~amber_loc.matching.track`: on a prior fused with the last frame's
corrected poses). All network methods share one
trained network (:data:`DEFAULT_CHECKPOINT`; under ``+track`` a smaller one of the same
architecture, :data:`TRACK_CHECKPOINT`); the window and strategy are inference-time choices of
the same weights (trained with all of them, see :mod:`amber_loc.matching.train`).
"""

from __future__ import annotations

import os
import re
from collections import deque
from pathlib import Path

import numpy as np
import torch

from amber_env.measurements import GroundTruth, MeasurementFrame
from amber_loc.nn.matching import MatchingNetwork, MatchInput
from amber_loc.trackers.pgo import associate_nearest

from .data import BENCH_NOISE, prior_bearings

__all__ = ["METHODS", "DEFAULT_CHECKPOINT", "TRACK_CHECKPOINT", "default_checkpoint", "Matcher",
           "WrappedMatcher", "HandcraftMatcher", "TruthMatcher", "NetworkMatcher",
           "make_matcher", "parse_method", "INFERENCE_SINKHORN_ITERS", "TRACK_GATE_SIGMAS"]

DEFAULT_CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "matching.pt"
TRACK_CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "matching_small.pt"
"""The network of ``+track`` network methods unless a checkpoint or network is given: the same
architecture with one (self, cross, seq) block instead of two (3 attention layers), trained by
the same command (``--blocks 1``). Under ``+track`` the prior is tight and it associates as
well as the default network on the validation scenes, in 0.6x its time (see the README)."""
METHODS = ("truth", "handcraft@0.9", "handcraft@0.99", "likelihood", "gnn-win1",
           "tgnn-split-win3", "tgnn-split-win5", "tgnn-seq-win3", "tgnn-seq-win5",
           "tgnn-compact-win3", "tgnn-compact-win5", "likelihood+joint",
           "tgnn-compact-win3+joint", "likelihood+track", "tgnn-compact-win3+track")
WRAPPERS = ("+joint", "+track")  # method suffixes: JointMatcher, TrackMatcher
_STRATEGY = {"split": "split", "seq": "sequential", "compact": "compact"}


class Matcher:
    """Interface (and the do-nothing base): see the module docstring.

    ``models_visibility``: the matcher itself knows that a robot hidden behind a nearer one
    or out of view shows no detection (``+track`` then skips its visibility check, see
    :mod:`~amber_loc.matching.visibility`)."""

    last_scores: np.ndarray | None = None
    models_visibility: bool = False

    def reset(self) -> None:
        """Forget the history (a new episode)."""
        self.last_scores = None

    def forget_last(self) -> None:
        """Drop the last ``associate`` call's frame from any history (it is about to be
        associated again on a corrected prior; :class:`~.joint.JointMatcher`)."""

    def associate(self, frame: MeasurementFrame, poses: np.ndarray,
                  cov: np.ndarray | None = None, truth: GroundTruth | None = None) -> np.ndarray:
        raise NotImplementedError


class WrappedMatcher(Matcher):
    """A matcher around another one, ``base`` (``+joint``, ``+track``): resetting it resets
    the base, and ``net`` is the base's network (None for a classical base), so that a
    tracker's views can share it."""

    base: Matcher

    @property
    def net(self) -> MatchingNetwork | None:
        return getattr(self.base, "net", None)

    def reset(self) -> None:
        super().reset()
        self.base.reset()


class HandcraftMatcher(Matcher):
    """Mutual nearest predicted bearing with cosine >= ``cos_threshold`` (paper's handcraft)."""

    def __init__(self, cos_threshold: float) -> None:
        if not -1.0 <= cos_threshold <= 1.0:
            raise ValueError(f"cos_threshold={cos_threshold!r} is not allowed; allowed: [-1, 1]")
        self.cos_threshold = float(cos_threshold)

    def __repr__(self) -> str:
        return f"HandcraftMatcher(cos_threshold={self.cos_threshold})"

    def associate(self, frame, poses, cov=None, truth=None) -> np.ndarray:
        out = associate_nearest(frame, np.asarray(poses, float), self.cos_threshold)
        vec, _, slot = prior_bearings(np.asarray(poses, float), np.zeros(len(poses)),
                                      np.zeros(len(poses)))
        scores = np.zeros(out.shape)
        obs, det = np.nonzero(out >= 0)
        if obs.size:
            full = np.zeros((len(poses), len(poses), 3))
            full[np.arange(len(poses))[:, None], slot] = vec
            scores[obs, det] = np.einsum("dc,dc->d", frame.bearings.vectors[obs, det],
                                         full[obs, out[obs, det]])
        self.last_scores = scores
        return out


class TruthMatcher(Matcher):
    """The true association (upper bound); needs ``truth``."""

    def __repr__(self) -> str:
        return "TruthMatcher()"

    def associate(self, frame, poses, cov=None, truth=None) -> np.ndarray:
        if truth is None:
            raise ValueError("method 'truth' needs truth=GroundTruth in associate()")
        out = np.where(frame.bearings.valid, truth.bearing_robot, -2).astype(np.int64)
        self.last_scores = (out >= 0).astype(float)
        return out


class NetworkMatcher(Matcher):
    """The matching network over the last W frames of every observer (batched over observers).

    Args:
        net: a trained :class:`MatchingNetwork` (its config gives W, strategy, threshold).
        pos_sigma, yaw_sigma: prior uncertainty used when ``cov`` is not given (m, rad).
    """

    def __init__(self, net: MatchingNetwork, pos_sigma: float = BENCH_NOISE.pos_sigma,
                 yaw_sigma: float = BENCH_NOISE.yaw_sigma) -> None:
        self.net = net.eval()
        self.pos_sigma, self.yaw_sigma = float(pos_sigma), float(yaw_sigma)
        self._hist: deque[dict[str, np.ndarray]] = deque(maxlen=net.config.window)

    def __repr__(self) -> str:
        c = self.net.config
        return (f"NetworkMatcher(strategy={c.strategy}, window={c.window}, "
                f"sinkhorn_iters={c.sinkhorn_iters}, threshold={c.threshold})")

    def reset(self) -> None:
        super().reset()
        self._hist.clear()

    def forget_last(self) -> None:
        if self._hist:
            self._hist.popleft()

    def _sigmas(self, n: int, cov: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        if cov is None:
            return np.full(n, self.pos_sigma), np.full(n, self.yaw_sigma)
        cov = np.asarray(cov, float)
        pos = np.sqrt(np.clip((cov[:, 0, 0] + cov[:, 1, 1]) / 2, 1e-8, None))
        return pos, np.sqrt(np.clip(cov[:, 3, 3], 1e-8, None))

    def _push(self, frame: MeasurementFrame, poses: np.ndarray,
              cov: np.ndarray | None) -> np.ndarray:
        n = poses.shape[0]
        vec, aux, slot = prior_bearings(np.asarray(poses, float), *self._sigmas(n, cov))
        b = frame.bearings
        item = {"prior_vec": vec, "prior_aux": aux, "cand_vec": b.vectors, "cand_mask": b.valid}
        if self._hist and self._hist[0]["cand_vec"].shape != b.vectors.shape:
            self._hist.clear()  # a different episode layout
        self._hist.appendleft(item)
        return slot

    def _input(self, n: int) -> MatchInput:
        """(N observers, W, ...) tensors of the history, cropped to the last used slot.

        Ages beyond the history are padding (masks False); built by stacking the history
        (no per-observer or per-frame loop), see ``tests/test_matching.py`` for the reference.
        """
        w = self.net.config.window
        h = list(self._hist)
        a = len(h)
        r = max(n - 1, 0)
        cm_all = np.stack([it["cand_mask"] for it in h], 1) if a else np.zeros((n, 0, 0), bool)
        used = np.nonzero(cm_all.any((0, 1)))[0]
        k = int(used[-1]) + 1 if used.size else 1
        pv, pa = np.zeros((n, w, r, 3), np.float32), np.zeros((n, w, r, 2), np.float32)
        pm = np.zeros((n, w, r), bool)
        cv, cm = np.zeros((n, w, k, 3), np.float32), np.zeros((n, w, k), bool)
        if a:
            pv[:, :a] = np.stack([it["prior_vec"] for it in h], 1)
            pa[:, :a] = np.stack([it["prior_aux"] for it in h], 1)
            pm[:, :a] = True
            kk = min(k, cm_all.shape[2])
            cv[:, :a, :kk] = np.stack([it["cand_vec"][:, :kk] for it in h], 1)
            cm[:, :a, :kk] = cm_all[:, :, :kk]
        t = torch.from_numpy
        return MatchInput(t(pv), t(pa), t(pm), t(cv), t(cm))

    def associate(self, frame, poses, cov=None, truth=None) -> np.ndarray:
        b = frame.bearings
        n, k = b.valid.shape
        slot = self._push(frame, poses, cov)
        out = np.where(b.valid, -1, -2).astype(np.int64)
        self.last_scores = np.zeros((n, k))
        if n < 2 or k == 0 or not b.valid.any():
            return out
        with torch.inference_mode():
            res = self.net(self._input(n))
        kk = res["assign"].shape[1]
        assign = np.full((n, k), -1, np.int64)
        prob = np.zeros((n, k))
        assign[:, :kk], prob[:, :kk] = res["assign"].numpy(), res["prob"].numpy()
        hit = (assign >= 0) & b.valid
        rows = np.nonzero(hit)
        out[rows] = slot[rows[0], assign[rows]]
        self.last_scores[rows] = prob[rows]
        return out


def parse_method(method: str) -> tuple[str, dict]:
    """'handcraft@0.99' -> ('handcraft', {cos}); 'tgnn-compact-win3' -> ('network', {strategy,
    window}); 'gnn-win1'; 'truth'; any of them but 'truth' + '+joint' or '+track' -> the same
    with ``{"joint": True}`` (:class:`~.joint.JointMatcher`) or ``{"track": True}``
    (:class:`~.track.TrackMatcher`), one suffix at most. ValueError lists the allowed
    methods."""
    for suffix in WRAPPERS:
        if method.endswith(suffix):
            try:
                kind, opts = parse_method(method[: -len(suffix)])
            except ValueError:
                kind, opts = "truth", {}
            if kind != "truth" and not any(w[1:] in opts for w in WRAPPERS):
                return kind, {**opts, suffix[1:]: True}
            _not_allowed(method)
    if method in ("truth", "likelihood"):
        return method, {}
    m = re.fullmatch(r"handcraft@([0-9.]+)", method)
    if m:
        return "handcraft", {"cos_threshold": float(m.group(1))}
    if method == "gnn-win1":
        return "network", {"strategy": "split", "window": 1}
    m = re.fullmatch(r"tgnn-(split|seq|compact)-win([1-5])", method)
    if m:
        return "network", {"strategy": _STRATEGY[m.group(1)], "window": int(m.group(2))}
    _not_allowed(method)
    raise AssertionError  # (unreachable)


def _not_allowed(method: str) -> None:
    raise ValueError(f"method={method!r} is not allowed; allowed: {list(METHODS)} "
                     f"(handcraft@<cos>, likelihood, tgnn-<split|seq|compact>-win<1..5>, "
                     f"each but truth optionally with one of {list(WRAPPERS)})")


INFERENCE_SINKHORN_ITERS = 30
"""Sinkhorn iterations of a network matcher unless overridden (the shipped network trains with
100). ``amber bench matching``'s F1-vs-iterations sweep (Fig. 12 counterpart) gives the same
F1 at 30 as at 100 within 0.01 points at 8 and 16 robots, for 9 % less time at 16 robots."""


TRACK_GATE_SIGMAS = 8.0
"""``gate_sigmas`` of a network matcher under ``+track`` unless overridden: the fused prior is
tight, so a prior with no detection within 8 of its sigmas (at least 2 deg) leaves the
problem. On the benchmark's and validation scenes F1 is unchanged on average (+0.02 points
over 9 scene sets) for fewer priors per problem (see the README, session 32)."""


def default_checkpoint(method: str) -> Path | None:
    """The checkpoint :func:`make_matcher` loads for ``method`` when given none (None: a
    method without a network)."""
    kind, opts = parse_method(method)
    if kind != "network":
        return None
    return TRACK_CHECKPOINT if opts.get("track") else DEFAULT_CHECKPOINT


def make_matcher(method: str, checkpoint: str | os.PathLike | None = None,
                 net: MatchingNetwork | None = None, **overrides) -> Matcher:
    """A matcher by method id (see :data:`METHODS`); network methods load ``checkpoint``
    (default :data:`DEFAULT_CHECKPOINT`, under ``+track`` :data:`TRACK_CHECKPOINT`) or use
    ``net``; ``overrides`` (``sinkhorn_iters``,
    default :data:`INFERENCE_SINKHORN_ITERS`, ``sinkhorn_tol``, ``threshold``, ``gate_deg``,
    ``gate_sigmas``, under ``+track`` default :data:`TRACK_GATE_SIGMAS`) change inference
    settings of the network."""
    kind, opts = parse_method(method)
    if checkpoint is None and net is None:
        checkpoint = default_checkpoint(method)
    if opts.pop("joint", False):
        from .joint import JointMatcher
        return JointMatcher(_make(kind, opts, checkpoint, net, overrides))
    if opts.pop("track", False):
        from .track import TrackMatcher
        if kind == "network":
            overrides.setdefault("gate_sigmas", TRACK_GATE_SIGMAS)
        return TrackMatcher(_make(kind, opts, checkpoint, net, overrides))
    return _make(kind, opts, checkpoint, net, overrides)


def _make(kind: str, opts: dict, checkpoint, net, overrides: dict) -> Matcher:
    if kind == "truth":
        return TruthMatcher()
    if kind == "handcraft":
        return HandcraftMatcher(**opts)
    if kind == "likelihood":
        from .likelihood import LikelihoodMatcher
        return LikelihoodMatcher()
    if net is None:
        assert checkpoint is not None  # make_matcher fills in the method's default
        path = Path(checkpoint)
        if not path.is_file():
            raise FileNotFoundError(f"matching checkpoint {path} not found; train one with "
                                    f"python -m amber_loc.matching.train --out {path}")
        net = MatchingNetwork.from_checkpoint(path)
    overrides.setdefault("sinkhorn_iters", INFERENCE_SINKHORN_ITERS)
    return NetworkMatcher(net.with_config(**opts, **overrides))

