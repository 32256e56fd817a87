"""The AnyAmber tracker (paper Fig. 3): GRU range filter -> CPGO -> EGAT -> RPGO, every view
batched.

Per frame, every view (the map frame with anchors; otherwise every robot's own frame) in one
batched call per stage:

1. **Prior**: the last estimate propagated by odometry (the PGO tracker's prediction; first
   frame, a gap of ``reinit_gap`` s or a diverged solve re-initializes by multilateration or
   MDS + bearings).
2. **Ranges**: the sensor-embedded GRU filters each range slot's last ``window`` raw values into
   a range and a variance (:class:`~amber_loc.nn.range_stream.RangeStream`); by default
   (``range_mode="raw"``) a raw range (minus the calibrated bias) is kept when it lies within
   ``raw_gate`` sigmas of the GRU's range (the sigma of the difference: the GRU's and the raw
   range's, ``raw_gate_noise``), with ``filtered`` the GRU's range and variance
   replace it (the paper); ranges whose innovation against the prior exceeds ``gate_sigma`` are
   dropped. Without the GRU the raw ranges minus the calibrated bias are used with a fixed
   sigma.
3. **Association** of the anonymous bearings (``pgo.association``: ``truth`` in training and as
   an upper bound, ``nearest`` handcraft matcher, ``none``); the estimate's ``info`` says which.
4. **CPGO**: ``cpgo_iterations`` LM iterations from the prior with this frame's observations
   (the PGO tracker's full count while a warm-up view settles, ``settle_frames``): a refined
   prior for the network.
5. **EGAT** on the unified graph of each view
   (:func:`~amber_loc.nn.egat_graph.graphs_from_problems`): corrections to the prior poses and
   their variances, taken only on coordinates the frame observes (:func:`keep_unobservable`).
6. **RPGO**: LM from the EGAT poses with the EGAT poses as a prior weighted by the EGAT
   variances (in map-frame and single-tag robot-frame views by default fused with the
   propagated prior of step 1, ``rpgo_prior``, ``fuse_single_tag``, :func:`fuse_prior`), plus
   the observations; its poses and marginal
   covariances are the estimate.

Stages can be switched off (:data:`ABLATIONS`, the paper's Table III). No NaN leaves
:meth:`AnyAmberTracker.update`: a non-finite network output falls back to the stage's input, and
so does EGAT on a view without any range (bearings only leave the scale free; measured on
MRCLAM, which has no UWB, EGAT's corrections otherwise accumulated to 178 m).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import torch

from amber_env.checked import Checked, choice, flag, num
from amber_env.measurements import GroundTruth, MeasurementFrame

from ..model import AnyAmberModel
from ..nn.egat import graphs_from_problems
from ..problem import REF_MAP, Problem
from .base import Estimate
from .pgo import PGOOptions, PGOTracker, single_tag

__all__ = ["AnyAmberOptions", "AnyAmberTracker", "ABLATIONS", "egat_forward", "egat_taken",
           "fuse_prior", "keep_unobservable"]


@dataclass(frozen=True)
class AnyAmberOptions(Checked):
    """Which stages run and how (see the module docstring).

    Attributes:
        gru, cpgo, egat, rpgo: stage switches (at least one of cpgo / egat / rpgo).
        cpgo_iterations, rpgo_iterations: LM iterations of the two optimizers (>= 1).
        settle_frames: while a live view that takes the PGO warm-up (collinear tags, robot
            frame: ``PGOTracker._ring_view``) is in its first ``settle_frames`` frames since
            it (re)started, CPGO runs the PGO tracker's ``pgo.iterations`` instead of
            ``cpgo_iterations``: the initialization is still far off, 3 iterations leave it
            there and the warm-up's rotation vote reads those poses (sim-spiral: README
            design alternative (e)). 0 turns it off.
        range_sigma_floor: lower bound (m) on the GRU's range sigma in the optimizers.
        egat_var_floor: lower bound (m^2, rad^2) on EGAT's variances in the RPGO prior.
        egat_observed_only: take EGAT's output only on coordinates the frame observes
            (:func:`keep_unobservable`); ``False`` takes all of it (the paper's pipeline).
        egat_gate: a robot whose EGAT correction exceeds ``egat_gate`` CPGO sigmas on some
            coordinate keeps the CPGO pose and covariance as its RPGO prior; ``None`` (default,
            the paper's pipeline): no gate. Measured in the README (filtered ranges): 1.0
            helps EGATs tuned on one trajectory (Table II mean 1.042 m vs 1.188) but blocks
            what more tuning data buys (Fig. 2: 5 trajectories 0.59 m with it, 0.21 without)
            and RCV.
        egat_range_sigma: range sigma (m) written into EGAT's graph (it was pretrained with the
            fixed 0.1 m of raw ranges; the GRU's own sigmas would be out of its training
            distribution); ``None`` passes the GRU's sigmas through.
        range_mode: ``"raw"`` (default: the raw range minus the calibrated bias with
            ``pgo.range_sigma``, kept only within ``raw_gate`` sigmas of the GRU's range: the
            GRU vets, no filter lag) or ``"filtered"`` (the paper: the GRU's range and sigma
            replace the raw range). Raw was better on all eight test scenes (README, Table II
            and design alternative (a)) and in the control loop.
        raw_gate_noise: the vetting gate's sigma is that of the difference raw - GRU range,
            ``sqrt(sigma_gru^2 + pgo.range_sigma^2)`` (the default), not the GRU's sigma
            alone: after one trajectory of tuning the GRU's sigmas shrink below its test
            errors (sim-circle: median 0.039 m against 0.099 m of error) and a gate on them
            alone dropped 30 % of good raw ranges (README, design alternative (g)).
        rpgo_prior: ``"egat"`` (the paper): RPGO's pose prior is EGAT's output with
            EGAT's variances; ``"fused"``: EGAT's output enters as a measurement of the pose,
            fused in information form with the odometry-propagated prior (CPGO's input)
            (:func:`fuse_prior`), so an uncertain EGAT leaves the motion prior in place instead
            of replacing it by its own loose one; ``"map-fused"``: fused in map-frame views
            (anchors fix the frame, and the motion prior is as good as odometry), EGAT's in
            robot-frame views (where the prior carries a view's wrong rotation or mirror image
            forward and EGAT's replacement lets it escape), single-tag ones excepted with
            ``fuse_single_tag``; the default. Measured in the README (design alternatives (d)
            and (f)). Without RPGO the estimate is EGAT's (no fusion).
        fuse_single_tag: with ``"map-fused"``, robot-frame views of single-tag robots fuse
            too (the default): there ranges fix neither a view's rotation about its reference
            nor any heading, EGAT's replacement of the prior dropped what the motion prior had
            carried of both, and the views' solve costs, nearly equal under EGAT's loose
            variances, could not rank them for the PGO tracker's cost consensus (lab-los /
            lab-nlos, six extra 300-frame trajectories each: 1.422 / 2.332 m without, 1.333 /
            1.565 with; README design alternative (f)).
        pgo: prediction, initialization, association, gating, divergence
            (:class:`~amber_loc.trackers.pgo.PGOOptions`).
    """

    gru: bool = flag(True)
    cpgo: bool = flag(True)
    egat: bool = flag(True)
    rpgo: bool = flag(True)
    cpgo_iterations: int = num(3, 1, integer=True)
    rpgo_iterations: int = num(5, 1, integer=True)
    settle_frames: int = num(5, 0, integer=True)
    range_sigma_floor: float = num(0.03, 0.0, lo_open=True, finite=True)
    egat_var_floor: float = num(1e-3, 0.0, lo_open=True, finite=True)
    egat_range_sigma: float | None = num(0.1, 0.0, lo_open=True, finite=True, optional=True)
    range_mode: str = choice("raw", "filtered", "raw")
    raw_gate: float = num(3.0, 0.0, lo_open=True)
    raw_gate_noise: bool = flag(True)
    egat_observed_only: bool = flag(True)
    egat_gate: float | None = num(None, 0.0, lo_open=True, finite=True, optional=True)
    rpgo_prior: str = choice("map-fused", "egat", "fused", "map-fused")
    fuse_single_tag: bool = flag(True)
    pgo: PGOOptions = field(default_factory=PGOOptions)

    def _check(self) -> None:
        if not (self.cpgo or self.egat or self.rpgo):
            raise ValueError("AnyAmberOptions: cpgo, egat and rpgo are all False; at least one "
                             "estimation stage must run")
        if not isinstance(self.pgo, PGOOptions):
            raise ValueError(f"AnyAmberOptions.pgo must be a PGOOptions, got {type(self.pgo)}")

    @property
    def stages(self) -> str:
        names = [n for n in ("egat", "gru", "cpgo", "rpgo") if getattr(self, n)]
        return "+".join(names)


ABLATIONS: dict[str, dict[str, bool]] = {  # paper Table III rows
    "egat": {"gru": False, "cpgo": False, "egat": True, "rpgo": False},
    "egat+cpgo+rpgo": {"gru": False, "cpgo": True, "egat": True, "rpgo": True},
    "egat+gru+rpgo": {"gru": True, "cpgo": False, "egat": True, "rpgo": True},
    "egat+gru+cpgo": {"gru": True, "cpgo": True, "egat": True, "rpgo": False},
    "full": {"gru": True, "cpgo": True, "egat": True, "rpgo": True},
}


def egat_taken(prob: Problem, pose: np.ndarray, enabled: bool = True,
               gate: float | None = None) -> np.ndarray:
    """(B, 4) bool: the coordinates of EGAT's poses ``pose`` (B, 4) that RPGO's prior takes
    (see :func:`keep_unobservable`)."""
    obs = prob.observable.astype(bool) if enabled else np.ones(pose.shape, bool)
    if gate is not None:
        var_in = np.diagonal(prob.prior_cov, axis1=1, axis2=2)
        d = pose - prob.prior
        d[:, 3] = np.angle(np.exp(1j * d[:, 3]))
        far = (np.abs(d) > gate * np.sqrt(np.maximum(var_in, 1e-12))) & obs
        obs = obs & ~far.any(1, keepdims=True)
    return obs


def keep_unobservable(prob: Problem, pose: np.ndarray, var: np.ndarray, floor: float,
                      enabled: bool = True, gate: float | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
    """The RPGO prior from EGAT's poses (B, 4) and variances (B, 4): a diagonal covariance
    (variances at least ``floor``), except on coordinates this frame cannot observe
    (``prob.observable`` False, e.g. the yaw of a single-tag robot that sees no one), which keep
    the input prior and its variance: EGAT's confident guess there would override what
    odometry and earlier frames know (``examples/loop_headings.py``: in the anchored lab,
    headings more than 30 deg off in 32 % of robot-frames without this, 14 % with it).
    ``enabled=False`` takes EGAT's output on every coordinate. With ``gate``, a robot whose
    correction exceeds ``gate`` input sigmas on some coordinate keeps its input entirely."""
    obs = egat_taken(prob, pose, enabled, gate)
    var_in = np.diagonal(prob.prior_cov, axis1=1, axis2=2)
    cov = np.zeros((pose.shape[0], 4, 4))
    idx = np.arange(4)
    cov[:, idx, idx] = np.where(obs, np.maximum(var, floor), var_in)
    return np.where(obs, pose, prob.prior), cov


def fuse_prior(prob: Problem, prior: Problem, pose: np.ndarray, var: np.ndarray, floor: float,
               enabled: bool = True, gate: float | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    r"""RPGO's prior with ``rpgo_prior="fused"``: the propagated prior of ``prior`` (CPGO's input
    problem; poses (B, 4), covariances (B, 4, 4)) times EGAT's estimate ``pose`` (B, 4) with
    variances ``var`` (B, 4) (at least ``floor``) on the coordinates ``m`` that
    :func:`keep_unobservable` would take from EGAT (``prob`` is EGAT's input problem), where
    EGAT's variance is below the prior's and whose robot passes the Kalman innovation gate
    (chi-square 0.999): EGAT sees the same measurements as the prior's last update, so its
    output is not an independent measurement; fused on every coordinate each frame, a small
    EGAT bias on a weakly observed coordinate (a ground robot's height in the tunnel) adds up
    over frames (tunnel-drive 0.34 -> 0.90 m in development). In information form:

    .. math::
        \Lambda = \Sigma_p^{-1} + \operatorname{diag}(m / \sigma_e^2), \qquad
        \mu = \mu_p + \Lambda^{-1} \operatorname{diag}(m / \sigma_e^2)\,(\mu_e - \mu_p)

    (yaw differences wrapped). Returns the mean (B, 4) and
    covariance :math:`\Lambda^{-1}` (B, 4, 4)."""
    taken = egat_taken(prob, pose, enabled, gate)
    mu_p = np.asarray(prior.prior, float)
    cov_p = np.asarray(prior.prior_cov, float) + 1e-9 * np.eye(4)
    d = np.where(taken, pose, mu_p) - mu_p
    d[:, 3] = np.angle(np.exp(1j * d[:, 3]))
    r = np.maximum(var, floor)
    taken &= r < np.diagonal(cov_p, axis1=1, axis2=2)  # only where EGAT knows more
    taken &= ~_innovation_outlier(d, cov_p, r, taken)[:, None]
    info_e = np.where(taken, 1.0 / r, 0.0)
    lam = np.linalg.inv(cov_p) + info_e[:, :, None] * np.eye(4)
    cov = np.linalg.inv(lam)
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    mean = mu_p + np.einsum("bij,bj->bi", cov, info_e * d)
    mean[:, 3] = np.angle(np.exp(1j * mean[:, 3]))
    return mean, cov


FUSE_CHI2 = (0.0, 10.83, 13.82, 16.27, 18.47)  # chi-square 0.999 quantiles, 0-4 dof


def _innovation_outlier(d: np.ndarray, cov_p: np.ndarray, r: np.ndarray,
                        taken: np.ndarray) -> np.ndarray:
    """(B,) robots whose EGAT innovation ``d`` (B, 4) on the ``taken`` coordinates is beyond
    the 0.999 chi-square gate of its covariance :math:`H P H^T + R` (the Kalman filter's
    outlier test): a confident EGAT output the motion prior cannot explain is not fused."""
    out = np.zeros(d.shape[0], bool)
    for b in np.flatnonzero(taken.any(1)):
        t = taken[b]
        s = cov_p[b][np.ix_(t, t)] + np.diag(r[b][t])
        nu = d[b][t]
        out[b] = float(nu @ np.linalg.solve(s, nu)) > FUSE_CHI2[int(t.sum())]
    return out


def egat_forward(model: AnyAmberModel, problems: list[Problem]) -> tuple[list[torch.Tensor],
                                                                          list[torch.Tensor]]:
    """EGAT over a list of problems in one batched graph (grad enabled if the caller's is).

    Returns per problem the Base poses (B_p, 4) and variances (B_p, 4) as float32 tensors.
    The graph is built for all problems at once (:func:`~amber_loc.nn.egat.graphs_from_problems`,
    the same as batching :func:`~amber_loc.nn.egat.graph_from_problem` of each).
    """
    x, e = graphs_from_problems(problems)  # (sigma override: AnyAmberTracker)
    out = model.egat(x, e, base_only=True)
    counts = [p.num_base for p in problems]
    return list(torch.split(out["base_pose"], counts)), list(torch.split(out["base_var"], counts))


class AnyAmberTracker(PGOTracker):
    """The AnyAmber tracker; see the module docstring.

    Args:
        model: an :class:`~amber_loc.model.AnyAmberModel` (default: the shipped pretrained
            checkpoint).
        options: :class:`AnyAmberOptions`.
        seed: seeds the re-initialization's random restarts.
    """

    name = "anyamber"

    def __init__(self, model: AnyAmberModel | None = None,
                 options: AnyAmberOptions | None = None, seed: int = 0) -> None:
        self.model = AnyAmberModel.from_checkpoint() if model is None else model
        self.model.eval()
        self.aopt = AnyAmberOptions() if options is None else options
        self._stream: Any = None  # a RangeStream while the GRU stage runs
        self.record = False  # keep each frame's EGAT-input problems in ``recorded`` (training)
        self.recorded: list[Problem] = []
        super().__init__(self.aopt.pgo, seed, matcher_net=self.model.matcher)

    @classmethod
    def from_checkpoint(cls, path: str | None = None, options: AnyAmberOptions | None = None,
                        seed: int = 0) -> AnyAmberTracker:
        """Tracker with the weights of ``path`` (default: the shipped pretrained checkpoint)."""
        return cls(AnyAmberModel.from_checkpoint(path), options, seed)

    def reset(self) -> None:
        super().reset()
        if self.aopt.gru:
            from ..nn.range_stream import RangeStream
            self._stream = RangeStream(self.model.range_filter,
                                       window=self.model.range_filter.config.window)
        self.timings: dict[str, float] = {}

    # -- stages ---------------------------------------------------------------------------------
    def _ranges(self, frame: MeasurementFrame):
        """Per-view gated range values, their sigma and the bias still to subtract."""
        if not self.aopt.gru:
            values = None if self.opt.gate_sigma is None else self._gated(frame)
            return values, self.opt.range_sigma, None
        assert self._stream is not None
        with torch.no_grad():
            value, sigma = self._stream.update(frame)
        sigma = np.maximum(np.nan_to_num(sigma, nan=1.0), self.aopt.range_sigma_floor)
        if self.aopt.range_mode == "raw":  # the GRU vets each raw range instead of replacing it
            raw = frame.ranges.value - self.opt.bias
            gate = np.hypot(sigma, self.opt.range_sigma) if self.aopt.raw_gate_noise else sigma
            off = np.abs(raw - np.nan_to_num(value, nan=np.inf)) > self.aopt.raw_gate * gate
            value = np.where(np.isnan(value) | off, np.nan, raw)
            sigma = np.full_like(sigma, self.opt.range_sigma)
        if self.opt.gate_sigma is None:
            return value, sigma, 0.0  # the GRU's ranges carry no bias to subtract
        return self._gated(frame, value, sigma), sigma, 0.0

    def _fuses(self, prob: Problem) -> bool:
        """RPGO's prior for ``prob`` fuses EGAT with the motion prior (``rpgo_prior``)."""
        a = self.aopt
        return a.rpgo and (a.rpgo_prior == "fused"
                           or (a.rpgo_prior == "map-fused"
                               and (prob.ref == REF_MAP
                                    or (a.fuse_single_tag and single_tag(prob.tag_offsets)))))

    def _egat(self, problems: list[Problem], propagated: list[Problem]) -> list[Problem]:
        """Problems whose prior is EGAT's output, or where :meth:`_fuses`, EGAT fused with the
        ``propagated`` problems' priors (falls back to the input where not finite)."""
        with torch.inference_mode():
            poses, var = egat_forward(self.model, self._egat_inputs(problems))
        out = []
        a = self.aopt
        for prob, pre, pt, st in zip(problems, propagated, poses, var):
            p, s = pt.double().numpy(), st.double().numpy()
            if not (np.isfinite(p).all() and np.isfinite(s).all()) or prob.range_i.size == 0:
                out.append(prob)  # no range: nothing fixes the scale EGAT corrects against
                continue
            if self._fuses(prob):
                prior, cov = fuse_prior(prob, pre, p, s, a.egat_var_floor, a.egat_observed_only,
                                        a.egat_gate)
            else:
                prior, cov = keep_unobservable(prob, p, s, a.egat_var_floor,
                                               a.egat_observed_only, a.egat_gate)
            out.append(replace(prob, prior=prior, prior_cov=cov))
        return out

    def _egat_inputs(self, problems: list[Problem]) -> list[Problem]:
        """The problems as EGAT reads them (range sigma fixed to ``egat_range_sigma``)."""
        s = self.aopt.egat_range_sigma
        if s is None:
            return problems
        return [replace(p, range_sigma=np.full_like(np.asarray(p.range_sigma, float), s))
                for p in problems]

    def _from_state(self, problems: list[Problem]) -> list[Problem]:
        """Problems with the current state (after a solve) as their prior."""
        return [replace(p, prior=self.poses[v][p.base_robots].copy(),
                        prior_cov=self.cov[v][p.base_robots].copy())
                for v, p in enumerate(problems)]

    def _write(self, problems: list[Problem]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Take the problems' priors as the estimate (no RPGO)."""
        for v, p in enumerate(problems):
            self.poses[v][p.base_robots] = p.prior
            self.cov[v][p.base_robots] = p.prior_cov
        return self._snapshot()

    def _cpgo_iterations(self, frame: MeasurementFrame) -> int:
        """CPGO's LM iterations this frame (``settle_frames``; a view's age is 1 in the frame
        it starts, :meth:`_begin`)."""
        young = (self._age <= self.aopt.settle_frames) & self.alive
        if any(self._ring_view(frame, int(v)) for v in np.flatnonzero(young)):
            return self.opt.iterations
        return self.aopt.cpgo_iterations

    def finetune_step(self, buffer: list[tuple[MeasurementFrame, GroundTruth]],
                      epochs: int = 1, max_problems: int = 64, lr: float = 3e-4) -> float:
        """One bounded online fine-tuning step of EGAT (through RPGO) on recent frames with
        simulator ground truth (the localization wrapper's buffer); the tracker's own state is
        untouched. Returns the RPGO pose MSE of the step (NaN with nothing to learn from)."""
        from ..data.sequence import Sequence
        from ..train.finetune import FinetuneConfig, finetune
        if len(buffer) < 2 or not self.aopt.egat:
            return float("nan")
        frames, truths = zip(*buffer)
        seq = Sequence.from_frames("online", list(frames), list(truths), {"kind": "online"})
        cfg = FinetuneConfig(range_steps=0, matcher_steps=0, rounds=1, epochs=epochs,
                             max_problems=max_problems, lr=lr)
        info = finetune(self.model, seq, self.aopt, cfg, log=lambda _: None,
                        truth_association=False)
        rounds: list[list[float]] = info["egat_mse"]  # type: ignore[assignment]
        losses = [x for r in rounds for x in r]
        return float(losses[-1]) if losses else float("nan")

    # -- the frame ------------------------------------------------------------------------------
    def _measured(self, frame: MeasurementFrame) -> MeasurementFrame:
        """``frame`` less the model's per-pair range offsets, where fine-tuning fitted them
        (``FinetuneConfig.pair_offsets``; on top of ``pgo.bias``)."""
        if self.model.pair_offsets is None:
            return frame
        from .pair_offsets import apply_offsets
        return apply_offsets(frame, self.model.pair_offsets)

    @staticmethod
    def _advance(members: list) -> list[Estimate]:
        """Steps 1-6 for ``(tracker, frame, truth)`` members in one batch of views
        (:func:`~.batch.advance_anyamber`); ``update`` is the PGO tracker's (batched with the
        start hypotheses)."""
        from .batch import advance_anyamber
        return advance_anyamber(members)

    def _with_options(self, opt: PGOOptions) -> AnyAmberTracker:
        """A new tracker with the same model and options but PGO options ``opt`` (a start
        hypothesis: :meth:`~.pgo.PGOTracker._sibling`)."""
        return AnyAmberTracker(self.model, replace(self.aopt, pgo=opt), self.seed)

