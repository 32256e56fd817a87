"""Pose-graph-optimization tracker: a sliding prior plus this frame's ranges and bearings.

Per frame and per view (the map frame with anchors; otherwise every robot's own frame, all views
solved in ONE batched Levenberg-Marquardt call):

1. prior: the last estimate propagated by odometry (:func:`~.init.propagate`), covariance grown
   by process noise; on the first frame, after a gap of ``reinit_gap`` s, or after divergence,
   re-initialized by multilateration (map) or MDS + bearings (robot frame); in map-frame views
   with coplanar anchors a robot whose track fits its odometry clearly worse than the track's
   mirror image across the anchor plane is reflected across it (``plane_mirror_check``,
   :class:`~.plane_mirror.AnchorMirrorCheck`: ranges cannot tell the two sides apart;
   tunnel-fly PGO 1.277 -> 1.162 m, the other scenes and recordings unchanged);
2. association of the anonymous bearings: ``nearest`` (each detection to the robot whose
   predicted bearing is closest in cosine, mutual best, above ``cos_threshold``: the paper's
   "handcraft" matcher), ``truth`` (upper bound, reads the ground truth), ``none``, or any
   matcher id of :mod:`amber_loc.matching` (``likelihood``, the network's); with
   ``range_association`` (on) in robot-frame views the labels that single-tag robots' ranges
   decide without any estimate override those
   (:func:`~amber_loc.matching.ranges.associate_by_ranges`; three samples of 12-13 300-frame
   lab trajectories: PGO lower on all six, AnyAmber on five of six; README, "Session 14");
3. the unified problem (:func:`~amber_loc.problem.build_problem`) turned into factors: a pose
   prior per base robot, a robust (Huber) range factor per range, a bearing factor per associated
   detection; the reference robot is an extra pose held fixed at the identity;
   With ``resolve=True`` a single-tag robot-frame view first checks whether a rotation or
   reflection about its reference explains the reference's own bearings clearly better (ranges
   cannot tell those apart); off by default: on the lab scenes it switched more often to a wrong
   candidate than to the right one (measured: lab-los 4.65 m with it, 2.26 m without);
   ranges whose innovation against the prior exceeds ``gate_sigma`` predicted sigmas are dropped
   (``gate_frames="map"``: in map-frame views only; measured on the eight scenes: tunnel-drive
   2.03 -> 0.42 m, tunnel-fly 2.84 -> 1.05, sim-circle 0.66 -> 0.51, while gating robot-frame
   views hurt the lab scenes, 1.80 -> 2.84 m; a map-frame robot whose anchor ranges are mostly
   dropped for ``lost_frames`` frames in a row is located afresh by multilateration, so a wrong
   fix cannot gate out the truth for good); robot-frame views whose tags all lie on the body
   x-axis are flipped to their mirror image when the bearings clearly prefer it
   (``mirror_check``, :func:`~.init.resolve_mirror`);
   single-tag robot-frame views only (ranges say nothing about rotations and headings there):
   a robot whose own detections a different heading explains at least ``revote_margin`` (2)
   better, in ``revote_frames`` (2) frames proposing the same turn, gets that heading
   (:meth:`PGOTracker._vote_uncertain_yaws`, :class:`~.revote.PendingRevotes`: clutter lined
   up with two robots rarely repeats; lab-nlos, test + 12 extra trajectories, 1.865 -> 1.083
   m, lab-los 0.921 -> 0.987, README); optionally the reference's own detections re-vote
   its heading the same way, which turns the whole view about it (``revote_reference``,
   :meth:`PGOTracker._revote_reference`; off: passively 0.993 / 0.903 m there, but in the
   anchor-free lab's control loop AnyAmber's task success fell from 0.55 to 0.17, README),
   and a view that explains
   clearly fewer of the frame's detections than the best view restarts from the best view
   re-expressed in its own frame (``view_consensus``, :meth:`PGOTracker._share_views`); both
   measured on lab-los / lab-nlos over three extra trajectories each (README); and a view
   whose solves fit clearly worse than the best view's while disagreeing with it (a view whose
   reference sees nothing, its rotation fixed only by motion) restarts from the best view
   (``cost_consensus``, :meth:`PGOTracker._share_by_cost`; lab-los / lab-nlos, six extra
   300-frame trajectories each: mean 1.626 / 2.087 -> 1.184 / 1.916 m, README);
   ``single_tag_heading_check`` (on) runs the motion-heading fit in robot-frame views of
   single-tag robots too, ``view_heading_check`` (off) in every robot-frame view
   (:class:`~.heading.ViewHeadingCheck`; lab-los / lab-nlos, test + 12 extra trajectories:
   PGO 0.987 / 1.083 -> 0.845 / 1.011 m; with two tags, sim-spiral, mixed; README);
   ``heading_fit_misfit`` (off: ``None``) leaves unjudged a motion fit whose track is no
   rotated copy of the odometry (relative misfit above it, :class:`~.heading.MotionHeadingCheck`;
   README "Session 22" in the loop section);
   ``range_odometry`` (on) in single-tag robot-frame views whose robots all report
   odometry: every 5 frames a window of up to ``range_odometry_frames`` frames of ranges,
   dead-reckoned tracks and anonymous detections places each robot relative to the
   reference (:class:`~.range_odometry.RangeOdometryCheck`; motion makes a single-tag pair's
   relative pose observable), and a robot that fit puts more than a metre elsewhere, with
   clearly more bearing support, is moved there (README, Table II baselines, "Session 12");
   ``soft_orientation`` (on): a single-tag view starts from the rotation/reflection of its
   initial layout that :func:`~.view_rotation.rotation_score` prefers (soft count of the
   reference's explained detections, less the robots it puts in view undetected) instead of
   the hard count of explained detections (README, Table II baselines, "Session 13");
   robot-frame views of collinear-tag robots instead restart a view that left the majority
   of views from the view most others agree with (``majority_consensus``,
   :meth:`PGOTracker._share_by_majority`; sim-spiral, test + 12 extra trajectories: PGO
   1.321 -> 0.800 m, README);
4. LM (``iterations``), then poses and marginal covariances become the new estimate. A problem
   whose mean whitened squared residual exceeds ``divergence_cost`` is re-initialized next frame.

``joint_prior`` (``"none"`` by default; ``"ring"``, ``"weak"``, ``"all"``: which views) keeps
each view's whole covariance instead (:mod:`.joint_state`): the prior of step 3 becomes one
dense :class:`~amber_loc.pgo.JointPrior` predicted by :func:`~.init.propagate_joint`, and step
4 keeps the solve's whole :math:`H^{-1}`. Measured (README, test + 12 extra trajectories):
sim-spiral PGO 1.321 -> 1.061 m, lab-los 0.921 -> 1.042, lab-nlos 1.865 -> 1.846, plane 0.234
-> 0.351 (worse on every trajectory: its per-pair range biases, which the tracker models as
white noise, are trusted more by a prior that keeps more of the past), hence off by default.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from amber_env.checked import Checked, choice, flag, num
from amber_env.geometry import body_to_world, wrap_angle
from amber_env.measurements import GroundTruth, MeasurementFrame

from ..pgo import (
    BearingFactor,
    Factor,
    JointPrior,
    LMOptions,
    PosePrior,
    RangeFactor,
    RobustLoss,
    solve_pgo,
)
from ..problem import REF_MAP, ProblemBatch, batch_problems, build_problem, to_reference
from .base import UNKNOWN_VAR, Estimate, sanitize
from .ekf import anchors_coplanar
from .heading import MotionHeadingCheck, ViewHeadingCheck
from .init import (
    TURNS,
    explained_counts,
    init_map_poses,
    init_relative_poses,
    locate_robots,
    mirror_ambiguous,
    pick_turn,
    propagate,
    resolve_mirror,
    resolve_rotation,
    rotate_view,
    rotation_scores,
    yaw_vote,
)
from .joint_state import ViewJointCovariance
from .multistart import StartHypotheses
from .plane_mirror import AnchorMirrorCheck
from .range_odometry import RangeOdometryCheck
from .revote import PendingRevotes

__all__ = ["PGOTracker", "PGOOptions", "batch_factors", "associate_nearest",
           "associate_nearest_views", "single_thread",
           "solve_problems", "view_in_frame"]


@contextmanager
def single_thread() -> Iterator[None]:
    """Run torch ops on one intra-op thread, restoring the caller's setting afterwards."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@dataclass(frozen=True)
class PGOOptions(Checked):
    """PGO tracker settings (see the module docstring for each step); ranges and choices are
    declared on the fields (:mod:`amber_env.checked`), the rest checked in ``_check``."""

    range_sigma: float = num(0.1, 0.0, lo_open=True, finite=True)
    bias: float = num(0.0, finite=True)
    bearing_sigma_deg: float = num(1.0, 0.0, lo_open=True, finite=True)
    huber_scale: float = num(2.0, 0.0, lo_open=True, finite=True)
    iterations: int = num(10, 1, integer=True)
    association: str = "nearest"
    cos_threshold: float = num(0.99, 0.0, 1.0, lo_open=True)
    decentralized: bool = flag(True)
    q_vel: float = num(0.1, 0.0, finite=True)
    q_yaw: float = num(0.1, 0.0, finite=True)
    q_walk: float = num(1.0, 0.0, finite=True)
    q_walk_yaw: float = num(1.0, 0.0, finite=True)
    init_sigma: tuple[float, float] = (2.0, 3.14)
    divergence_cost: float = num(50.0, 0.0, lo_open=True, finite=True)
    reinit_gap: float = num(2.5, 0.0, lo_open=True, finite=True)
    resolve: bool = flag(False)
    mirror_check: bool = flag(True)
    method: str = choice("lm", "lm", "gauss_newton")
    robust: bool = flag(True)
    gate_sigma: float | None = num(4.0, 0.0, lo_open=True, finite=True, optional=True)
    gate_frames: str = choice("map", "map", "all")
    lost_frames: int = num(3, 1, integer=True)
    heading_check: bool = flag(True)
    plane_mirror_check: bool = flag(True)
    view_consensus: bool = flag(True)
    cost_consensus: bool = flag(True)
    majority_consensus: bool = flag(True)
    view_heading_check: bool = flag(False)
    single_tag_heading_check: bool = flag(True)
    heading_fit_misfit: float | None = num(None, 0.0, lo_open=True, finite=True,
                                           optional=True)
    range_odometry: bool = flag(True)
    range_odometry_frames: int = num(50, 4, integer=True)
    soft_orientation: bool = flag(True)
    range_association: bool = flag(True)
    revote_margin: int | None = num(2, 1, integer=True, optional=True)
    revote_frames: int = num(2, 1, integer=True)
    revote_reference: bool = flag(False)
    warmup_frames: int = num(5, 0, integer=True)
    start_rank: int = num(0, 0, 7, integer=True)
    start_hypotheses: int = num(6, 1, 8, integer=True)
    start_frames: int = num(30, 1, integer=True)
    start_weight: float = num(1.5, 0.0, finite=True)
    joint_prior: str = choice("none", "none", "ring", "weak", "all")

    def _check(self) -> None:
        s = self.init_sigma
        if len(s) != 2 or not all(isinstance(x, int | float) and 0 < x < np.inf for x in s):
            raise ValueError(f"PGOOptions.init_sigma={s!r}; allowed (position m, yaw rad), "
                             "both > 0")
        if self.association not in ("nearest", "truth", "none"):
            from ..matching.matcher import parse_method
            try:
                parse_method(self.association)
            except ValueError as err:
                raise ValueError(f"PGOOptions.association={self.association!r}; allowed "
                                 f"'nearest', 'truth', 'none' or a matcher method: {err}"
                                 ) from None


def associate_nearest(frame: MeasurementFrame, poses: np.ndarray,
                      cos_threshold: float, observer: int | None = None) -> np.ndarray:
    """(N, K) robot index per detection from predicted bearings of ``poses`` (N, 4) (any common
    frame): mutual best cosine above the threshold, else -1 (unmatched); -2 padding. With
    ``observer``, only that robot's detections, (K,) (the same row, computed alone)."""
    rows = None if observer is None else np.array([observer])
    out = associate_nearest_views(frame, np.asarray(poses)[None], cos_threshold, rows)[0]
    return out if observer is None else out[0]


def associate_nearest_views(frame: MeasurementFrame, poses: np.ndarray, cos_threshold: float,
                            rows: np.ndarray | None = None) -> np.ndarray:
    """:func:`associate_nearest` of several views at once: ``poses`` (V, N, 4), each view's
    poses in its own frame, gives (V, N, K) (or (V, len(rows), K) for the observers ``rows``),
    view ``v``'s labels exactly those of ``associate_nearest(frame, poses[v], ...)``."""
    b = frame.bearings
    n, k = b.valid.shape
    views = poses.shape[0]
    rows = np.arange(n) if rows is None else rows
    valid = b.valid[rows]
    out = np.broadcast_to(np.where(valid, -1, -2), (views,) + valid.shape).copy()
    if k == 0 or not valid.any() or views == 0:
        return out
    d = poses[:, None, :, :3] - poses[:, rows, None, :3]  # (view, obs, tgt, 3)
    c, s = np.cos(poses[:, rows, 3])[..., None], np.sin(poses[:, rows, 3])[..., None]
    body = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]],
                    -1)
    unit = body / np.maximum(np.linalg.norm(body, axis=-1, keepdims=True), 1e-9)
    cos = np.einsum("okc,votc->vokt", b.vectors[rows], unit)  # (view, obs, det, tgt)
    cos[:, np.arange(rows.size), :, rows] = -2.0  # no robot detects itself
    cos = np.where(valid[None, ..., None], cos, -2.0)
    best_t = cos.argmax(3)
    best_d = cos.argmax(2)  # (view, obs, tgt)
    obs, det = np.nonzero(valid)
    for v in range(views):
        tgt = best_t[v, obs, det]
        mutual = best_d[v, obs, tgt] == det
        ok = mutual & (cos[v, obs, det, tgt] >= cos_threshold)
        out[v, obs[ok], det[ok]] = tgt[ok]
    return out


CONSENSUS_COS = 0.99
"""Cosine within which a detection counts as explained for :meth:`PGOTracker._share_views`."""
CONSENSUS_MIN_OWN = 2
"""Detections of a view's own reference that the best view must match before the view is
taken from it (:meth:`PGOTracker._share_views`)."""
CONSENSUS_EMA = 0.2
"""Weight of the newest solve in a view's running mean cost (:meth:`PGOTracker._share_views`)."""
COST_RATIO = 2.5
"""Running mean cost, as a multiple of the best view's (plus one), above which a view is taken
from the best view by :meth:`PGOTracker._share_by_cost`."""
COST_OFFSET = 1.0
"""Whitened cost added to the threshold of :meth:`PGOTracker._share_by_cost` (near-zero costs
make ratios noisy)."""
COST_GAP = 1.0
"""Mean disagreement (m) with the best view, re-expressed in the view's frame, above which
:meth:`PGOTracker._share_by_cost` replaces a view."""
MAJORITY_AGREE = 0.5
"""Mean gap (m) within which two views agree for :meth:`PGOTracker._share_by_majority`."""
MAJORITY_GAP = 1.0
"""Mean gap (m) to the majority's view beyond which :meth:`PGOTracker._share_by_majority`
restarts a view."""
AGREE_GAIN = 0.3
"""Metres of mean disagreement a warm-up view must shed to take the other views' rotation
(:meth:`PGOTracker._agree_turn`)."""


def view_in_frame(poses: np.ndarray, cov: np.ndarray, ref: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """A robot-frame view's poses (N, 4) and covariances (N, 4, 4) re-expressed in robot
    ``ref``'s frame (``ref`` at the origin): position blocks rotated, the new reference's own
    position variance added to every other robot (the uncertainty of the new origin)."""
    out = to_reference(poses, poses[ref])  # ref itself lands on the identity
    c, s = np.cos(poses[ref, 3]), np.sin(poses[ref, 3])
    rot = np.eye(4)
    rot[:2, :2] = [[c, s], [-s, c]]
    new = rot @ cov @ rot.T
    extra = np.zeros((4, 4))
    extra[:3, :3] = (rot @ cov[ref] @ rot.T)[:3, :3]
    extra[3, 3] = cov[ref, 3, 3]
    new = new + extra
    new[ref] = 1e-9 * np.eye(4)
    return out, new


def single_tag(tag_offsets: np.ndarray) -> bool:
    """Body tag offsets (T, 3) without planar spread (one tag, or tags stacked vertically):
    ranges leave a robot-frame view's rotation about its reference and every heading free."""
    off = tag_offsets
    return off.shape[0] < 2 or float(np.ptp(off[:, :2], axis=0).max()) < 1e-3


def view_gaps(poses: np.ndarray, refs: np.ndarray) -> np.ndarray:
    """(V, V) mean planar distance (m), over the robots other than view ``v``'s reference,
    between view ``v`` and view ``w`` re-expressed in ``v``'s frame (:func:`view_in_frame`);
    ``poses`` (V, N, 4), ``refs`` (V,) robot indices."""
    n = poses.shape[1]
    origin = poses[:, refs]  # (W, V, 4): view w's pose of view v's reference
    d = poses[:, None, :, :2] - origin[:, :, None, :2]  # (W, V, N, 2)
    c, s = np.cos(origin[..., 3])[..., None], np.sin(origin[..., 3])[..., None]
    local = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)
    dist = np.linalg.norm(local.swapaxes(0, 1) - poses[:, None, :, :2], axis=-1)  # (V, W, N)
    keep = np.arange(n)[None, :] != refs[:, None]  # (V, N)
    return (dist * keep[:, None]).sum(-1) / max(n - 1, 1)


def batch_factors(batch: ProblemBatch, opt: PGOOptions, dtype=torch.float64,
                  bias: float | None = None, pose_prior: bool = True):
    """Initial poses (P, B+1, 4), factors and the fixed mask for a problem batch. Pose ``B`` of
    every problem is its reference (identity, fixed). ``bias`` (default ``opt.bias``) is
    subtracted from every range. ``pose_prior=False`` leaves out the per-pose prior (the
    caller passes a :class:`~amber_loc.pgo.JointPrior` instead)."""
    bias = opt.bias if bias is None else bias
    t = lambda a: torch.as_tensor(a, dtype=dtype)  # noqa: E731 - local shorthand
    p, b = batch.base_mask.shape
    ref = b
    x0 = torch.zeros((p, b + 1, 4), dtype=dtype)
    x0[:, :b] = t(batch.prior)
    fixed = torch.ones((p, b + 1), dtype=torch.bool)
    fixed[:, :b] = torch.as_tensor(~batch.base_mask)
    factors: list[Factor] = []
    if pose_prior:
        cov = batch.prior_cov + np.eye(4) * 1e-9
        sqrt_info = np.linalg.cholesky(np.linalg.inv(cov)).swapaxes(-1, -2)
        idx = torch.as_tensor(np.broadcast_to(np.arange(b), (p, b)).copy())
        factors.append(PosePrior(idx, t(batch.prior), sqrt_info=t(sqrt_info),
                                 mask=torch.as_tensor(batch.base_mask)))
    huber = RobustLoss("huber", opt.huber_scale) if opt.robust else None
    factors.append(RangeFactor(torch.as_tensor(batch.range_i), torch.as_tensor(batch.range_j),
                               t(batch.range_value - bias), t(batch.range_sigma),
                               a=t(batch.range_a), b=t(batch.range_b),
                               mask=torch.as_tensor(batch.range_mask), loss=huber))
    if batch.bearing_mask.any():
        ob = np.where(batch.bearing_obs < 0, ref, batch.bearing_obs)
        tg = np.where(batch.bearing_tgt < 0, ref, batch.bearing_tgt)
        vec = np.where(batch.bearing_mask[..., None], batch.bearing_vec, [1.0, 0.0, 0.0])
        factors.append(BearingFactor(torch.as_tensor(ob), torch.as_tensor(tg), t(vec),
                                     float(np.radians(opt.bearing_sigma_deg)),
                                     mask=t(batch.bearing_mask * batch.bearing_weight),
                                     loss=huber))
    return x0, factors, fixed


class PGOTracker:
    """Sliding-window-of-one PGO over every view, batched; see the module docstring."""

    name = "pgo"

    def __init__(self, options: PGOOptions | None = None, seed: int = 0,
                 matcher_net: Any = None) -> None:
        self.opt = options or PGOOptions()
        self.seed = seed
        self.matcher_net = matcher_net  # network for matcher-method associations (None: shipped)
        self.reset()

    def reset(self) -> None:
        self.poses = np.zeros((0, 0, 4))
        self.cov = np.zeros((0, 0, 4, 4))
        self.alive = np.zeros(0, bool)  # per view
        self.refs = np.zeros(0, np.int64)
        self.t_prev: float | None = None
        self._rng = np.random.default_rng(self.seed)
        self._matchers: dict[int, object] = {}  # per view, for matcher-method associations
        self._lost = np.zeros((0, 0), np.int64)  # per view and robot: frames gated out in a row
        self._cost_ema = np.zeros(0)  # per view: running mean of the solve cost
        self._age = np.zeros(0, np.int64)  # per view: frames since it (re)started
        self._turn_score = np.zeros((0, TURNS.size))  # per view: warm-up rotation votes
        self._headings: dict[int, MotionHeadingCheck] = {}  # per map-frame view
        self._plane_mirrors: dict[int, AnchorMirrorCheck] = {}  # per map view, coplanar anchors
        self._joint: ViewJointCovariance | None = None  # joint_prior: per-view covariances
        self._revotes = PendingRevotes(0, 0, self.opt.revote_frames)
        self._range_odo = RangeOdometryCheck(self.opt.range_odometry_frames, self.opt.bias)
        self._starts = StartHypotheses(self)

    def _sibling(self, rank: int) -> PGOTracker:
        """A start hypothesis (:mod:`~.multistart`): this tracker but for ``start_rank``."""
        return self._with_options(replace(self.opt, start_rank=rank, start_hypotheses=1))

    def replica(self) -> PGOTracker:
        """A fresh tracker with this one's options, seed and networks (shared, not copied):
        one that :func:`~.batch.update_many` batches with this one."""
        return self._with_options(self.opt)

    def _with_options(self, opt: PGOOptions) -> PGOTracker:
        """A new tracker like this one (its class, seed and networks) with PGO options ``opt``."""
        return PGOTracker(opt, self.seed, self.matcher_net)

    def _views(self, frame: MeasurementFrame) -> np.ndarray:
        n = frame.layout.num_robots
        if frame.layout.num_anchors:
            return np.array([REF_MAP])
        return np.arange(n) if self.opt.decentralized else np.array([0])

    def _measured(self, frame: MeasurementFrame) -> MeasurementFrame:
        """The frame as this tracker reads it (AnyAmber: less a fine-tuned model's per-pair
        range offsets); the PGO tracker reads it as it is."""
        return frame

    def update(self, frame: MeasurementFrame, truth: GroundTruth | None = None) -> Estimate:
        """The estimate of ``frame``: this tracker and its running start hypotheses advanced
        as one batch (:func:`~.batch.update_many`)."""
        from .batch import update_many
        return update_many([self], [frame], [truth])[0]

    @staticmethod
    def _advance(members: list) -> list[Estimate]:
        """Advance ``(tracker, frame, truth)`` members of this class by their frames in one
        batch, start hypotheses aside (:func:`~.batch.advance_pgo`)."""
        from .batch import advance_pgo
        return advance_pgo(members)

    def _warming(self, frame: MeasurementFrame, v: int) -> bool:
        """A :meth:`_ring_view` in its first ``warmup_frames`` frames: its bearings are not
        associated yet. Matched on the rough first estimate, anonymous detections turn the
        headings the tag ranges are still settling (sim-spiral: 35-50 deg off with them, 6-20
        without; development measurement)."""
        return self._ring_view(frame, v) and self._age[v] < self.opt.warmup_frames

    def _ring_view(self, frame: MeasurementFrame, v: int) -> bool:
        """A robot-frame view whose robots carry collinear tags (``mirror_ambiguous``: two tags,
        say), so ranges fix a robot's heading and the view's rotation only weakly, and whose
        bearings are anonymous: the views the warm-up is for."""
        return (self.refs[v] != REF_MAP and self.opt.association != "truth"
                and mirror_ambiguous(frame.layout.tag_offsets))

    def _end_warmup(self, frame: MeasurementFrame) -> None:
        """:meth:`_ring_view` views in their warm-up collect, every frame, how well each
        rotation about the reference (:data:`~.init.TURNS`) explains the reference's own
        detections (:func:`~.init.rotation_scores`); at its end the view turns by the best
        (:func:`~.init.pick_turn`). Rotating a whole view about its reference changes no
        other observer's relative bearings, so only the reference's detections (and its tag
        pair) see that rotation, which the initialization leaves 10-30 deg off on sim-spiral."""
        k = self.opt.warmup_frames
        ending = []
        for v, ref in enumerate(self.refs):
            if not k or not self.alive[v] or not self._ring_view(frame, v):
                continue
            if self._age[v] < k:
                self._turn_score[v] += rotation_scores(self.poses[v], frame, int(ref))
            elif self._age[v] == k:
                ending.append(v)
        for v in ending:
            theta = pick_turn(self._turn_score[v])
            if theta:
                self.poses[v], self.cov[v] = rotate_view(self.poses[v], self.cov[v],
                                                         int(self.refs[v]), theta)
                self._moved_view(v)
        for v in ending:  # a view far from where the others put its robots takes their turn
            self._agree_turn(v, [w for w in ending if w != v])
        self._age += 1

    def _agree_turn(self, v: int, others: list[int]) -> None:
        """Turn view ``v`` to the rotation about its reference (:data:`~.init.TURNS`) that best
        matches the ``others`` views' robots re-expressed in its frame (:func:`view_in_frame`),
        when that lowers the mean disagreement by more than ``AGREE_GAIN`` m: a view whose vote
        sat on the wrong plateau of a symmetric formation."""
        if len(others) < 2:
            return
        ref = int(self.refs[v])
        views = np.stack([view_in_frame(self.poses[w], self.cov[w], ref)[0][:, :2]
                          for w in others])  # (W, N, 2)
        p = self.poses[v][:, :2]
        c, s = np.cos(TURNS), np.sin(TURNS)
        turned = np.stack([c[:, None] * p[:, 0] - s[:, None] * p[:, 1],
                           s[:, None] * p[:, 0] + c[:, None] * p[:, 1]], -1)  # (T, N, 2)
        gap = np.linalg.norm(turned[:, None] - views[None], axis=-1).mean((1, 2))  # (T,)
        best = int(gap.argmin())
        if gap[np.argmin(np.abs(TURNS))] - gap[best] > AGREE_GAIN:
            self.poses[v], self.cov[v] = rotate_view(self.poses[v], self.cov[v], ref,
                                                     float(TURNS[best]))
            self._moved_view(v)

    def _begin(self, frame: MeasurementFrame) -> np.ndarray:
        """Views of this frame; state resized on a layout change, re-initialized after a gap,
        then predicted (odometry) to the frame time. Returns the view references (V,)."""
        n = frame.layout.num_robots
        refs = self._views(frame)
        if not np.array_equal(refs, self.refs) or self.poses.shape[1] != n:
            self.refs = refs
            self._matchers = {}
            self.poses = np.zeros((refs.size, n, 4))
            self.cov = np.tile(UNKNOWN_VAR * np.eye(4), (refs.size, n, 1, 1))
            self.alive = np.zeros(refs.size, bool)
            self._lost = np.zeros((refs.size, n), np.int64)
            self._headings = {}
            self._plane_mirrors = {}
            self._cost_ema = np.zeros(refs.size)
            self._age = np.zeros(refs.size, np.int64)
            self._turn_score = np.zeros((refs.size, TURNS.size))
            self._joint = None
            self._revotes = PendingRevotes(refs.size, n, self.opt.revote_frames)
        self._revotes.tick()
        dt = 0.0 if self.t_prev is None else frame.time - self.t_prev
        self.t_prev = frame.time
        if dt > self.opt.reinit_gap or dt < 0:
            self.alive[:] = False
            self._range_odo.reset()
        self._check_headings(frame, dt)
        self._check_plane_mirror(frame, dt)
        self._predict(frame, dt)
        self._check_range_odometry(frame, dt)
        self._recover_lost(frame)
        self._share_views(frame)
        self._end_warmup(frame)
        self._sync_joint(frame)
        return refs

    def _joint_views(self, frame: MeasurementFrame) -> np.ndarray:
        """(V,) bool: views whose solves take a joint prior (``joint_prior``): none, every view
        (``"all"``), the robot-frame views whose robots carry a collinear tag pair
        (``"ring"``: ``mirror_ambiguous``, the tags fix headings and the view's rotation
        only weakly), or those and the single-tag ones (``"weak"``: :func:`single_tag`)."""
        mode = self.opt.joint_prior
        if mode in ("none", "all"):
            return np.full(self.refs.size, mode == "all")
        off = frame.layout.tag_offsets
        weak = mirror_ambiguous(off) or (mode == "weak" and single_tag(off))
        return (self.refs != REF_MAP) & weak

    def _sync_joint(self, frame: MeasurementFrame) -> None:
        """Reconcile the joint covariances with the marginals the steps above edited
        (:meth:`~.joint_state.ViewJointCovariance.sync`)."""
        views = self._joint_views(frame)
        if not views.any():
            return
        if self._joint is None:
            self._joint = ViewJointCovariance(self.refs.size, self.poses.shape[1])
        for v in np.flatnonzero(views):
            self._joint.sync(int(v), self.cov[v])

    def _share_views(self, frame: MeasurementFrame) -> None:
        """Robot-frame views with ``view_consensus``: a view whose prior explains clearly
        fewer of the frame's detections one-to-one (mutual nearest, cos >= ``CONSENSUS_COS``,
        all observers) than the best view, while its solves fit worse (running mean of the
        whitened cost), takes the best view's estimate re-expressed in its own reference's
        frame (:func:`view_in_frame`). Every view sees the same ranges and detections, so the
        counts compare; a view stuck in a wrong rotation, mirror image or set of headings
        (which no range and no local solve can undo) is restarted from one that is not.
        Switch rule: at least ``2 +`` and ``1.25 x`` the view's own count, and at least
        ``CONSENSUS_MIN_OWN`` of the view's own reference's detections matched in the best
        view (its heading there turns the whole re-expressed view).

        Single-tag layouts only: there the ranges leave each view's rotation about its
        reference and every heading free, so a view that lost them never gets them back from
        its own solves. With several tags per robot the tag geometry pins headings locally,
        and re-expressing views through another view's heading (in sim-spiral often wrong
        while still explaining the detections) made PGO worse there (2.68 -> 4.8 m); there
        :meth:`_share_by_majority` runs instead."""
        if not self.opt.view_consensus or self.refs.size < 2 or REF_MAP in self.refs \
                or not self.alive.all():
            return
        if not self._single_tag(frame):
            if self.opt.majority_consensus and mirror_ambiguous(frame.layout.tag_offsets):
                self._share_by_majority()
            return
        if self.opt.cost_consensus:
            self._share_by_cost()
        if not frame.bearings.valid.any():
            return
        assoc = associate_nearest_views(frame, self.poses, CONSENSUS_COS) >= 0
        score = assoc.sum((1, 2))
        best = int(score.argmax())
        worse = (score[best] >= score + 2) & (score[best] >= 1.25 * score)
        worse &= self._cost_ema > self._cost_ema[best]
        for v in np.flatnonzero(worse):
            ref = int(self.refs[v])
            if assoc[best][ref].sum() < CONSENSUS_MIN_OWN:
                continue
            self._take_view(int(v), best)

    def _share_by_majority(self) -> None:
        """``majority_consensus``, robot-frame views of collinear-tag robots: when more than
        half of the views agree with one view (mean gap below ``MAJORITY_AGREE`` m both ways,
        :func:`view_gaps`; ties to the lower running cost), every view farther than
        ``MAJORITY_GAP`` m from it restarts from it re-expressed. There the tag baseline fixes
        each view's rotation and headings only weakly, so a view can settle in a wrong
        configuration that fits its own frames as well as the right one (the costs do not rank
        them), while most views settle right. Three or more views, all past the warm-up."""
        if self.refs.size < 3 or (self._age <= self.opt.warmup_frames).any():
            return
        gaps = view_gaps(self.poses, self.refs)
        gaps = np.maximum(gaps, gaps.T)
        agree = (gaps < MAJORITY_AGREE).sum(1)
        best = int(np.lexsort((self._cost_ema, -agree))[0])
        if 2 * agree[best] <= self.refs.size:
            return
        for v in np.flatnonzero(gaps[:, best] > MAJORITY_GAP):
            self._take_view(int(v), best)

    def _share_by_cost(self) -> None:
        """``cost_consensus``: a view whose solves fit clearly worse than the best view's
        (running mean cost above ``COST_RATIO`` x the best's + ``COST_OFFSET``) and that
        disagrees with it (more than ``COST_GAP`` m mean, the best re-expressed in the view's
        frame) takes the best view re-expressed. It catches what the detection count of
        :meth:`_share_views` cannot: a view whose own reference sees nothing, so that its
        rotation about the reference is fixed only by the reference's motion, which its
        marginal covariances do not carry. (Requiring a third view to confirm the best one
        measured worse: lab-los / lab-nlos 1.364 / 2.110 m one way, 1.367 / 2.313 both ways,
        against 1.288 / 2.099 without; test and six extra trajectories each.)"""
        best = int(self._cost_ema.argmin())
        bad = self._cost_ema > COST_RATIO * self._cost_ema[best] + COST_OFFSET
        if not bad.any():  # the usual frame: no view-by-view comparison needed
            return
        bad &= view_gaps(self.poses, self.refs)[:, best] > COST_GAP
        for v in np.flatnonzero(bad):
            self._take_view(int(v), best)

    def _take_view(self, v: int, best: int) -> None:
        """View ``v`` restarts from view ``best`` re-expressed in its frame, with its running
        cost (the view consensus rules)."""
        self.poses[v], self.cov[v] = view_in_frame(self.poses[best], self.cov[best],
                                                   int(self.refs[v]))
        self._cost_ema[v] = self._cost_ema[best]
        self._moved_view(v)

    def _check_headings(self, frame: MeasurementFrame, dt: float) -> None:
        """Map-frame views with ``heading_check`` (robot-frame views too with
        ``view_heading_check``, :class:`~.heading.ViewHeadingCheck`, and those of single-tag
        robots with ``single_tag_heading_check``, the default: there no range fixes a heading,
        README "Session 11" under the baselines): headings that disagree
        with the direction the robot actually moved (:class:`~.heading.MotionHeadingCheck`: a
        fit of the estimated track to dead-reckoned odometry; > 10 deg after 0.25 m while a
        robot's heading is not yet confirmed by such a fit, > 20 deg after 0.5 m once it is)
        are turned by the mismatch, their variance reset to 0.1 rad^2 and their correlations
        dropped."""
        in_robot_frames = self.opt.view_heading_check or (self.opt.single_tag_heading_check
                                                           and self._single_tag(frame))
        for v, ref in enumerate(self.refs):
            if not self.opt.heading_check or (ref != REF_MAP and not in_robot_frames):
                continue
            check = self._headings.get(v)
            if check is None:
                fit = self.opt.heading_fit_misfit
                check = MotionHeadingCheck(max_misfit=fit) if ref == REF_MAP else \
                    ViewHeadingCheck(int(ref), max_misfit=fit)
                self._headings[v] = check
            if not self.alive[v]:
                check.restart(self.poses[v])
                continue
            turn = check.update(self.poses[v], frame, dt)
            hit = np.flatnonzero(np.isfinite(turn))
            self._fresh_heading(v, hit, self.poses[v][hit, 3] + turn[hit])

    def _check_plane_mirror(self, frame: MeasurementFrame, dt: float) -> None:
        """Map-frame views with coplanar anchors and ``plane_mirror_check``: a robot whose
        estimated track fits its odometry much worse than the track's mirror image across the
        anchor plane (:class:`~.plane_mirror.AnchorMirrorCheck`) is reflected across it (its
        position covariance with it); its motion-heading window restarts."""
        lay = frame.layout
        if not self.opt.plane_mirror_check or lay.num_anchors < 3 \
                or not anchors_coplanar(lay.anchor_positions):  # ~10 us
            return
        for v, ref in enumerate(self.refs):
            if ref != REF_MAP:
                continue
            check = self._plane_mirrors.get(v)
            if check is None:
                check = self._plane_mirrors[v] = AnchorMirrorCheck(lay.anchor_positions)
            if not self.alive[v]:
                check.restart(self.poses[v])
                continue
            hit = np.flatnonzero(check.update(self.poses[v], frame, dt))
            for i in hit:
                self.poses[v][i, :3] = check.mirror(self.poses[v][i, :3])
                self.cov[v][i] = check.reflect_cov(self.cov[v][i])
            if hit.size and v in self._headings:
                self._headings[v].restart(self.poses[v], hit)

    def _check_range_odometry(self, frame: MeasurementFrame, dt: float) -> None:
        """Single-tag robot-frame views with ``range_odometry``: robots that a window of
        ranges, odometry and anonymous bearings places more than a metre elsewhere, with more
        bearing support, are moved there (:class:`~.range_odometry.RangeOdometryCheck`; the
        pose's covariance from the fit, correlations dropped, its motion-heading window
        restarted)."""
        lay = frame.layout
        if not self.opt.range_odometry or lay.num_anchors or not self._single_tag(frame) \
                or self.opt.association == "truth" or not lay.num_robots > 1:
            return
        for v, j, pose, var in self._range_odo.update(frame, dt, self.poses, self.refs,
                                                      self.alive & (self.refs != REF_MAP)):
            self.poses[v][j, [0, 1, 3]] = pose
            c = np.zeros((4, 4))
            c[[0, 1, 3], [0, 1, 3]] = var
            c[2, 2] = self.cov[v][j, 2, 2]
            self.cov[v][j] = c
            if v in self._headings:
                self._headings[v].restart(self.poses[v], np.array([j]))

    def _moved_view(self, v: int) -> None:
        """View ``v``'s poses were replaced as a whole (copied from another view, turned or
        mirrored): its motion-heading windows start again."""
        if v in self._headings:
            self._headings[v].restart(self.poses[v])
        self._revotes.clear(v)

    def _fresh_heading(self, v: int, robots, yaw) -> None:
        """Give ``robots`` of view ``v`` a new heading ``yaw``: uncorrelated, variance 0.1 rad^2
        (0.3 rad)."""
        self.poses[v][robots, 3] = np.angle(np.exp(1j * np.asarray(yaw, float)))
        self.cov[v][robots, 3, :] = 0.0
        self.cov[v][robots, :, 3] = 0.0
        self.cov[v][robots, 3, 3] = 0.1

    def _recover_lost(self, frame: MeasurementFrame) -> None:
        """Map-frame views: a robot whose tag-anchor ranges the gate rejects (at least 3
        received, more than half rejected) for ``lost_frames`` frames in a row is located
        afresh from this frame's anchor ranges. Without this, one wrong fix (a first frame with
        an outlier, a 4-anchor solve with no redundancy) gates away every correct range after
        it and is never corrected."""
        if self.opt.gate_sigma is None:
            return
        lay, r = frame.layout, frame.ranges
        for v, ref in enumerate(self.refs):
            if ref != REF_MAP or not self.alive[v]:
                continue
            rejected = np.isnan(self._gated_view(frame, v, None, None))
            ok = r.valid & (r.rx < lay.num_anchors) & (r.tx < lay.num_sensors)
            owner = lay.sensor_owner[np.where(ok, r.tx, 0)]
            got = np.bincount(owner[ok], minlength=lay.num_robots)
            bad = np.bincount(owner[ok & rejected], minlength=lay.num_robots)
            lost = (got >= 3) & (2 * bad > got)
            self._lost[v] = np.where(lost, self._lost[v] + 1, 0)
            for i in np.flatnonzero(self._lost[v] >= self.opt.lost_frames):
                self._relocate(frame, v, int(i))

    def _relocate(self, frame: MeasurementFrame, v: int, i: int) -> None:
        """Robot ``i`` of map view ``v`` from this frame's anchor ranges (its covariance at
        ``init_sigma``; left in place with that covariance when no fix is found)."""
        s_pos, s_yaw = self.opt.init_sigma
        fix = locate_robots(frame, [i], self._rng)[i]
        if fix is not None:
            yaw = self.poses[v][i, 3] if fix[1][3] > 1.0 else fix[0][3]  # single tag: no yaw
            self.poses[v][i] = [*fix[0][:3], yaw]
        self.cov[v][i] = np.diag([s_pos ** 2] * 3 + [s_yaw ** 2])
        self._lost[v, i] = 0
        if v in self._headings:  # the position jumped: the motion window starts again
            self._headings[v].restart(self.poses[v], np.array([i]))

    def _problems(self, frame: MeasurementFrame, truth: GroundTruth | None,
                  values: np.ndarray | list[np.ndarray] | None,
                  sigma: np.ndarray | float, ranged: Any = ...) -> list:
        """One :class:`~amber_loc.problem.Problem` per view from the predicted state;
        ``values`` (M,) or one (M,) array per view (NaN: dropped). ``ranged``: this frame's
        :meth:`_ranged_labels` where the caller has them (a batch shares them: they depend on
        the frame and the options alone)."""
        problems = []
        ranged = self._ranged_labels(frame) if ranged is ... else ranged
        nearest = None  # every view's nearest-neighbour labels in one call
        if self.opt.association == "nearest":
            nearest = associate_nearest_views(frame, self.poses, self.opt.cos_threshold)
        for v, ref in enumerate(self.refs):
            val = values[v] if isinstance(values, list) else values
            assoc = self._association(frame, v, truth, ranged,
                                      None if nearest is None else nearest[v])
            problems.append(build_problem(frame, ref=int(ref), association=assoc,
                                          prior=self.poses[v], prior_cov=self.cov[v],
                                          ref_pose=None if ref == REF_MAP else np.zeros(4),
                                          range_sigma=sigma, range_value=val,
                                          bearing_weight=self._bearing_weight(v)))
        return problems

    def _bearing_weight(self, v: int) -> np.ndarray | None:
        """The network matcher's match probabilities as bearing weights (1 otherwise)."""
        m = self._matchers.get(v)
        if m is None or not hasattr(m, "net"):
            return None
        return getattr(m, "last_scores", None)

    def _gated(self, frame: MeasurementFrame, values: np.ndarray | None = None,
               sigma: np.ndarray | float | None = None) -> list[np.ndarray]:
        """Per view, range ``values`` (default: measured) with innovations beyond
        ``gate_sigma`` predicted sigmas set to NaN (dropped): the EKF's outlier gate against the
        propagated prior."""
        return [self._gated_view(frame, v, values, sigma) for v in range(self.refs.size)]

    def _gated_view(self, frame: MeasurementFrame, v: int, values: np.ndarray | None,
                    sigma: np.ndarray | float | None) -> np.ndarray:
        lay, r = frame.layout, frame.ranges
        value = r.value if values is None else values
        if self.opt.gate_frames == "map" and self.refs[v] != REF_MAP:
            return value
        bias = self.opt.bias if values is None else 0.0
        tags = body_to_world(self.poses[v][:, :3], self.poses[v][:, 3], lay.tag_offsets)
        pos = np.concatenate([lay.anchor_positions, tags.reshape(-1, 3)])
        var = np.concatenate([np.zeros(lay.num_anchors),
                              np.repeat(np.trace(self.cov[v][:, :3, :3], axis1=1, axis2=2),
                                        lay.tags_per_robot)])
        ok = (r.tx < lay.num_sensors) & (r.rx < lay.num_sensors)
        tx, rx = np.where(ok, r.tx, 0), np.where(ok, r.rx, 0)
        pred = np.linalg.norm(pos[tx] - pos[rx], axis=1)
        s0 = self.opt.range_sigma if sigma is None else sigma
        sd = np.sqrt(np.asarray(s0) ** 2 + var[tx] + var[rx])
        assert self.opt.gate_sigma is not None
        bad = np.abs(value - bias - pred) > self.opt.gate_sigma * sd
        return np.where(bad & ok, np.nan, value)

    def _predict(self, frame: MeasurementFrame, dt: float) -> None:
        o = self.opt
        for v, ref in enumerate(self.refs):
            if not self.alive[v]:
                self._initialize(frame, v, int(ref))
            elif dt > 0:
                before, cov_before = self.poses[v].copy(), self.cov[v].copy()
                q = (o.q_vel, o.q_yaw, o.q_walk, o.q_walk_yaw)
                self.poses[v], self.cov[v] = propagate(self.poses[v], self.cov[v], frame, dt,
                                                       int(ref), *q)
                if self._joint is not None:
                    self._joint.propagate(v, before, cov_before, self.cov[v], frame, dt,
                                          int(ref), q)
            if ref != REF_MAP and self.alive[v] and self._single_tag(frame) and self.opt.resolve:
                self.poses[v] = resolve_rotation(self.poses[v], frame, int(ref))
            if ref != REF_MAP and self.alive[v] and self.opt.mirror_check \
                    and mirror_ambiguous(frame.layout.tag_offsets):
                self._check_mirror(frame, v)
            self._vote_uncertain_yaws(frame, v, int(ref))

    @staticmethod
    def _single_tag(frame: MeasurementFrame) -> bool:
        """Ranges leave the rotation about the reference free (:func:`single_tag`)."""
        return single_tag(frame.layout.tag_offsets)

    def _check_mirror(self, frame: MeasurementFrame, v: int) -> None:
        """Flip view ``v`` to its mirror image when the bearings clearly prefer it."""
        poses, flipped = resolve_mirror(self.poses[v], frame)
        if flipped:
            self.poses[v] = poses
            flip = np.diag([1.0, -1.0, 1.0, -1.0])
            self.cov[v] = flip @ self.cov[v] @ flip
            self._moved_view(v)

    def _vote_uncertain_yaws(self, frame: MeasurementFrame, v: int, ref: int) -> None:
        """Headings from the robots' own bearings (:func:`~.init.yaw_vote`): those still
        unknown (variance above 0.25 rad^2) take the best proposal explaining at least two
        detections; with ``revote_margin``, a known heading is replaced when a proposal
        explains at least ``revote_margin`` more of the robot's detections than it does
        (a confident but wrong heading never matches its detections again, so nothing else
        would correct it), once ``revote_frames`` proposals within a few frames agree on
        the turn (:class:`~.revote.PendingRevotes`). The re-vote runs in single-tag
        robot-frame views only (map-frame views have the motion check, ``heading_check``),
        where headings rest on bearings alone; with several tags the tag ranges fix
        headings, and re-voting them from anonymous detections made PGO worse on sim-spiral
        (4.48 -> 5.15 m, three extra trajectories)."""
        n = frame.layout.num_robots
        margin = self.opt.revote_margin
        seen = frame.bearings.valid.sum(1)
        unsure_all = self.cov[v][:, 3, 3] > 0.25
        todo = unsure_all & (seen > 0)
        if margin is not None and ref != REF_MAP and self._single_tag(frame):
            # only a robot with at least ``margin`` unexplained detections can switch
            todo |= seen - explained_counts(self.poses[v], frame) >= margin
        for j in np.flatnonzero(todo):
            if j == ref:
                self._revote_reference(frame, v, ref)
                continue
            unsure = bool(unsure_all[j])
            yaw, best, now = yaw_vote(self.poses[v], frame, int(j))
            if unsure:
                ok = best >= 2 or (n == 2 and best >= 1)
            else:
                ok = self._revote_agreed(v, int(j), yaw, best, now)
            if ok and yaw != self.poses[v][j, 3]:
                self._fresh_heading(v, j, yaw)

    def _revote_agreed(self, v: int, j: int, yaw: float, best: int, now: int) -> bool:
        """A confident heading of robot ``j`` in view ``v`` turns to ``yaw`` when the proposal
        explains at least ``revote_margin`` more of its detections than the current heading
        (``now``; ``best`` at least 2) and the turn repeats (:class:`~.revote.PendingRevotes`)."""
        margin = self.opt.revote_margin
        return margin is not None and best >= max(2, now + margin) and \
            self._revotes.propose(v, j, float(wrap_angle(yaw - self.poses[v][j, 3])))

    def _revote_reference(self, frame: MeasurementFrame, v: int, ref: int) -> None:
        """``revote_reference``: the reference's own detections re-vote its heading like any
        other robot's (:func:`~.init.yaw_vote`, ``revote_margin``, ``revote_frames``); the
        reference's heading is the view's frame, so the view turns about it instead
        (:func:`~.init.rotate_view`): a view rotated about its reference by more than the
        association gate never matches those detections again."""
        if not self.opt.revote_reference:
            return
        yaw, best, now = yaw_vote(self.poses[v], frame, ref)
        if self._revote_agreed(v, ref, yaw, best, now):  # (the reference's own yaw is 0)
            self.poses[v], self.cov[v] = rotate_view(self.poses[v], self.cov[v], ref, -yaw)
            self._moved_view(v)

    def _initialize(self, frame: MeasurementFrame, v: int, ref: int) -> None:
        s_pos, s_yaw = self.opt.init_sigma
        if ref == REF_MAP:
            poses, found = init_map_poses(frame, self._rng)
            sig = np.where(found, s_pos, 10.0)
        else:
            poses = init_relative_poses(frame, ref, soft=self.opt.soft_orientation,
                                        rank=self.opt.start_rank)
            sig = np.full(frame.layout.num_robots, s_pos)
        self.poses[v] = poses
        self.cov[v] = np.zeros_like(self.cov[v])
        self.cov[v][:, [0, 1, 2], [0, 1, 2]] = (sig ** 2)[:, None]
        self.cov[v][:, 3, 3] = s_yaw ** 2
        if ref != REF_MAP:
            self.poses[v][ref] = 0.0
            self.cov[v][ref] = 1e-9 * np.eye(4)
        self.alive[v] = True
        self._age[v] = 0
        self._turn_score[v] = 0.0
        self._revotes.clear(v)

    def adopt_view(self, other: PGOTracker, v: int) -> None:
        """Take view ``v``'s whole state from ``other``, a tracker of the same options bar
        ``start_rank`` that has run on the same frames (one of
        :class:`~.multistart.StartHypotheses`); ``other`` must not be
        used afterwards (its per-view objects move here)."""
        if other.refs.shape != self.refs.shape or other.poses.shape != self.poses.shape:
            raise ValueError(f"adopt_view: views {other.refs.tolist()} x {other.poses.shape[1]} "
                             f"robots, this tracker has {self.refs.tolist()} x "
                             f"{self.poses.shape[1]}; both must have run on the same frames")
        for name in ("poses", "cov", "alive", "_lost", "_cost_ema", "_age", "_turn_score"):
            getattr(self, name)[v] = getattr(other, name)[v]
        for name in ("_matchers", "_headings", "_plane_mirrors"):
            mine, theirs = getattr(self, name), getattr(other, name)
            mine.pop(v, None)
            if v in theirs:
                mine[v] = theirs[v]
        self._revotes.adopt(other._revotes, v)
        if (self._joint is None) != (other._joint is None):
            raise ValueError("adopt_view: one tracker keeps joint covariances, the other not")
        if self._joint is not None and other._joint is not None:
            self._joint.adopt(other._joint, v)

    def _association(self, frame: MeasurementFrame, v: int, truth: GroundTruth | None,
                     ranged: np.ndarray | None = None, nearest: np.ndarray | None = None
                     ) -> np.ndarray | None:
        """View ``v``'s association (module docstring, step 2); ``ranged``: the frame's
        range-consistent labels (:meth:`_ranged_labels`), which override it in robot-frame
        views; ``nearest``: the view's nearest-neighbour labels where the caller computed
        them (:func:`associate_nearest_views`)."""
        mode = self.opt.association
        if mode == "none" or self._warming(frame, v):  # (never with the true association)
            return None
        if mode == "truth":
            if truth is None:
                raise ValueError("association='truth' needs truth=GroundTruth in update()")
            return truth.bearing_robot
        if mode == "nearest":
            out = associate_nearest(frame, self.poses[v], self.opt.cos_threshold) \
                if nearest is None else nearest
        else:
            out = self._matcher(v).associate(frame, self.poses[v], self.cov[v], truth=truth)
        if ranged is None or self.refs[v] == REF_MAP:
            return out
        from ..matching.ranges import merge_associations
        return merge_associations(out, ranged)

    def _ranged_labels(self, frame: MeasurementFrame) -> np.ndarray | None:
        """``range_association``: the labels single-tag robots' ranges decide this frame
        (:func:`~amber_loc.matching.ranges.associate_by_ranges`; one call for every view, as
        they depend on no estimate), or None where they cannot act (option off, the true or no
        association, no robot-frame view, no detection, more than one tag per robot)."""
        if not self.opt.range_association or self.opt.association in ("truth", "none") \
                or (self.refs == REF_MAP).all() or not frame.bearings.valid.any() \
                or frame.layout.tags_per_robot != 1:
            return None
        from ..matching.ranges import associate_by_ranges
        return associate_by_ranges(frame, self.opt.bias)

    def _matcher(self, v: int):
        """View ``v``'s matcher (each view matches with its own prior and keeps its own
        window of past frames)."""
        if v not in self._matchers:
            from ..matching.matcher import make_matcher
            shared = next(iter(self._matchers.values()), None)  # one network for all views
            net = getattr(shared, "net", None) or self.matcher_net
            self._matchers[v] = make_matcher(self.opt.association, net=net)
        return self._matchers[v]

    def _solve(self, problems, iterations: int | None = None, bias: float | None = None,
               joint_prior: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Solve the views' problems in one batch and write the result into the state;
        returns sanitized (poses, cov, valid) copies. With joint covariances (``joint_prior``
        option) the views' priors enter jointly (unless ``joint_prior=False``: the problems'
        own per-robot priors, as AnyAmber's RPGO takes EGAT's) and the solve's joint
        covariances are kept."""
        info = self._joint_information(problems) if joint_prior else None
        x, cov, cost, joint = solve_problems_joint(
            problems, self.opt, iterations, bias, info,
            joint_covariance=self._joint is not None and bool(self._joint.expected))
        return self._absorb(problems, x, cov, cost, joint)

    def _joint_information(self, problems) -> list | None:
        """Per problem the joint information of its base robots (None where a view keeps
        per-robot priors or its covariance is singular); None without joint covariances."""
        if self._joint is None or self.opt.joint_prior == "none":
            return None
        views = self._joint.expected.keys()
        info = [self._joint.information(v, prob.base_robots) if v in views else None
                for v, prob in enumerate(problems)]
        return info if any(i is not None for i in info) else None

    def _absorb(self, problems, x: np.ndarray, cov: np.ndarray, mean_cost: np.ndarray,
                joint: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Write solved poses (P, B+1, 4) / covariances into the state (a view whose solve
        diverged is re-initialized next frame), and ``joint`` covariances (P, 4(B+1), 4(B+1))
        into the joint state of the views that keep one; returns sanitized copies."""
        for v, prob in enumerate(problems):
            nb = prob.num_base
            ok = np.isfinite(x[v, :nb]).all() and mean_cost[v] < self.opt.divergence_cost
            if not ok:
                self.alive[v] = False
                continue
            self._cost_ema[v] += CONSENSUS_EMA * (float(mean_cost[v]) - self._cost_ema[v])
            self.poses[v][prob.base_robots] = x[v, :nb]
            c = cov[v, :nb]
            good = np.isfinite(c).all((-1, -2))
            self.cov[v][prob.base_robots] = np.where(good[:, None, None], c,
                                                     self.cov[v][prob.base_robots])
            if joint is not None and self._joint is not None and v in self._joint.expected:
                k = 4 * nb
                self._joint.absorb(v, prob.base_robots, joint[v, :k, :k], self.cov[v])
        return self._snapshot()

    def _snapshot(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Sanitized copies of the state (every robot of a live view valid); the state keeps
        the wrapped yaws."""
        valid = np.repeat(self.alive[:, None], self.poses.shape[1], 1)
        poses, cov_out, valid = sanitize(self.poses.copy(), self.cov.copy(), valid)
        self.poses[:, :, 3] = poses[:, :, 3]
        return poses, cov_out, valid


def solve_problems(problems, opt: PGOOptions, iterations: int | None = None,
                   bias: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One batched LM solve of ``problems``: poses (P, B+1, 4), marginal covariances and the
    mean whitened squared residual per problem (P,) (the divergence test)."""
    return solve_problems_joint(problems, opt, iterations, bias)[:3]


def solve_problems_joint(problems, opt: PGOOptions, iterations: int | None = None,
                         bias: float | None = None, information: list | None = None,
                         joint_covariance: bool = False
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """:func:`solve_problems`; with ``information`` (per problem a (4K, 4K) joint information
    of its K base robots, or None for its per-robot priors) the priors enter as one
    :class:`~amber_loc.pgo.JointPrior`. With ``information`` or ``joint_covariance`` the
    solve's joint covariances (P, 4(B+1), 4(B+1)) come back as a fourth result (else None)."""
    batch = batch_problems(problems)
    x0, factors, fixed = batch_factors(batch, opt, bias=bias, pose_prior=information is None)
    prior = None if information is None else _joint_prior(batch, information)
    iters = opt.iterations if iterations is None else iterations
    lm = LMOptions(max_iterations=iters, method=opt.method,  # type: ignore[arg-type]
                   joint_covariance=prior is not None or joint_covariance)
    with single_thread():  # tiny dense systems: threading only adds contention
        out = solve_pgo(x0, factors, fixed, lm, joint_prior=prior)
    rows = batch.base_mask.sum(1) * 4 + batch.range_mask.sum(1) + 3 * batch.bearing_mask.sum(1)
    mean_cost = 2.0 * out.cost.numpy() / np.maximum(rows, 1)
    joint = None if out.joint_covariance is None else out.joint_covariance.numpy()
    return out.x.numpy(), out.covariance.numpy(), mean_cost, joint


def _joint_prior(batch: ProblemBatch, information: list) -> JointPrior:
    """The batch's priors as one JointPrior over its B base slots: each problem's joint
    information, or its per-robot prior covariances inverted (padded slots: zero)."""
    p, b = batch.base_mask.shape
    info = np.zeros((p, 4 * b, 4 * b))
    for k, lam in enumerate(information):
        nb = int(batch.base_mask[k].sum())
        if lam is None:
            c = batch.prior_cov[k, :nb] + np.eye(4) * 1e-9
            for a, blk in enumerate(np.linalg.inv(c)):
                info[k, 4 * a:4 * a + 4, 4 * a:4 * a + 4] = 0.5 * (blk + blk.T)
        else:
            info[k, :4 * nb, :4 * nb] = lam
    return JointPrior(torch.as_tensor(batch.prior, dtype=torch.float64), torch.from_numpy(info))
