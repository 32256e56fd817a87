"""Start hypotheses for single-tag robot-frame views: several starts, kept until the data decide.

With one tag per robot and no anchors, ranges fix a view's layout only up to a rotation and
reflection about its reference; the reference's own anonymous detections choose among them
(:func:`~.init.init_relative_poses`), and in a symmetric layout a wrong choice explains the
first frames as well as the right one. A wrong start is then tracked for tens of frames, and
those frames carry most of the error: on the lab scenes (PGO, test trajectory and four extra
ones, 300 frames, one start) the RMSE of frames 0-29 is 1.87 m on lab-los against 0.13 m after
them, and the truth-chosen rotation/reflection of each start removes most of it (README,
Table II baselines, "Session 14"): the shape is right, its orientation is not.

:class:`StartHypotheses` (``PGOOptions.start_hypotheses`` H, on by default) runs H - 1
sibling trackers beside the tracker that owns it, identical but for the start each single-tag
view takes (``PGOOptions.start_rank``: the second best, third best, ... distinct orientation
of :func:`~.init.ranked_orientations`; the owner takes the best). Each runs its whole pipeline
(association, consensus, solves) on its own. Every frame each view is reported from the
hypothesis that explains it best so far: the lowest running mean of the whitened solve cost
(``_cost_ema``) plus ``start_weight`` times the running mean of the reference's own detections
that no prior explains (mutual nearest, cos >= ``CONSENSUS_COS``: a start that explains less
also fits less, so the cost alone favours it), switching only by a margin
(:data:`SWITCH_MARGIN`, :data:`SWITCH_RATIO`). After ``start_frames`` frames each view's state
moves into the owner (:meth:`~.pgo.PGOTracker.adopt_view`) and the siblings are dropped: H
times the tracker's cost for the first ``start_frames`` frames only. A time gap longer than
``reinit_gap`` starts the hypotheses again. Layouts whose start is not ambiguous this way
(anchors, several tags per robot, the true association) never start them.

Pipeline per frame while they run (:func:`~.batch.update_many` drives it; the owner and its
siblings advance as one batch of views there):

1. :meth:`StartHypotheses.begin_frame`: start a run where the frame calls for one;
2. the owner and every sibling advance on the frame;
3. :meth:`StartHypotheses.finish`: per view, each hypothesis's score, the reported hypothesis
   switching to the best one when it is better by the margin; the estimate from the reported
   views; at frame ``start_frames``, the collapse.

Measured (PGO, lab test trajectory + 4 extra, 300 frames, the development sample; README,
Table II baselines "Sessions 15-16", for the commands and the held-out figures): lab-los
0.595 -> 0.376 m, lab-nlos 0.845 -> 0.477 m with 6 hypotheses; the cost alone as the score
(``start_weight=0``): 0.504 / 0.521.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from amber_env.measurements import MeasurementFrame

from .base import Estimate

if TYPE_CHECKING:
    from .pgo import PGOTracker

__all__ = ["StartHypotheses", "applies", "SWITCH_MARGIN", "SWITCH_RATIO"]

SWITCH_MARGIN = 0.3
"""Score by which another hypothesis must beat the reported one to replace it (and ..."""
SWITCH_RATIO = 0.8
"""... below this fraction of the reported one's score)."""
SCORE_EMA = 0.2
"""Rate of the running mean of unexplained detections (the cost's: ``CONSENSUS_EMA``)."""


def applies(frame: MeasurementFrame, association: str) -> bool:
    """Single-tag robots, no anchors, two or more robots, anonymous bearings: the start of
    every robot-frame view is ambiguous."""
    from .pgo import single_tag
    lay = frame.layout
    return (not lay.num_anchors and lay.num_robots > 1 and single_tag(lay.tag_offsets)
            and association not in ("truth", "none"))


class StartHypotheses:
    """The start hypotheses of one tracker (module docstring).

    Args:
        owner: the tracker (its ``opt.start_hypotheses``, ``start_frames``, ``start_weight``;
            its ``_sibling(rank)`` builds a sibling).
    """

    def __init__(self, owner: PGOTracker) -> None:
        self.owner = owner
        self._t_prev: float | None = None
        self._begin([])

    def _begin(self, siblings: list[PGOTracker]) -> None:
        """Start a run with ``siblings`` (none: not running)."""
        self.siblings = siblings
        self.chosen = np.zeros(0, np.int64)  # (V,) reported hypothesis per view (0: owner)
        self._missed = np.zeros((0, 0))  # (H, V) running mean of unexplained detections
        self._count = 0

    @property
    def active(self) -> bool:
        return bool(self.siblings)

    def begin_frame(self, frame: MeasurementFrame) -> list[PGOTracker]:
        """Step 0 of a frame: start a run (the first frame, or after a gap the owner
        re-initializes on) where the layout calls for one; returns the siblings to advance on
        ``frame`` beside the owner (none when not running)."""
        if self._starts(frame):
            self._begin(self._make_siblings() if self._applies(frame) else [])
        self._t_prev = frame.time
        return self.siblings

    def _applies(self, frame: MeasurementFrame) -> bool:
        o = self.owner.opt
        return o.start_hypotheses > 1 and applies(frame, o.association)

    def _starts(self, frame: MeasurementFrame) -> bool:
        """The first frame, or the first after a gap the owner re-initializes on."""
        t = self._t_prev
        return t is None or not 0 <= frame.time - t <= self.owner.opt.reinit_gap

    def finish(self, frame: MeasurementFrame, est: Estimate,
               sibling_estimates: list[Estimate]) -> Estimate:
        """Steps 2-3: the owner's estimate ``est`` of ``frame``, its views replaced by the
        reported hypotheses' while they run (``sibling_estimates``: of :meth:`begin_frame`'s
        siblings, in order, after they advanced on ``frame``)."""
        if not self.active:
            return est
        assert len(sibling_estimates) == len(self.siblings)
        ests = [est, *sibling_estimates]
        self._choose(self._scores(frame))
        views = np.arange(self.chosen.size)
        poses, cov, valid = (np.stack([getattr(ests[h], a)[v] for v, h in zip(views, self.chosen)])
                             for a in ("poses", "cov", "valid"))
        info = dict(est.info, start_hypotheses=len(ests), start_chosen=self.chosen.tolist())
        self._count += 1
        if self._count >= self.owner.opt.start_frames:
            self._collapse()
        return Estimate(est.time, est.refs.copy(), poses, cov, valid, info)

    def _make_siblings(self) -> list[PGOTracker]:
        return [self.owner._sibling(rank) for rank in range(1, self.owner.opt.start_hypotheses)]

    def _scores(self, frame: MeasurementFrame) -> np.ndarray:
        """(H, V) running cost + ``start_weight`` x running unexplained detections (inf:
        a dead view)."""
        from .pgo import CONSENSUS_COS, associate_nearest_views
        members = [self.owner, *self.siblings]
        valid = frame.bearings.valid
        missed = np.zeros((len(members), members[0].refs.size))
        for h, m in enumerate(members):  # each view's own reference's detections
            refs = m.refs.astype(np.int64)
            matched = associate_nearest_views(frame, m.poses, CONSENSUS_COS) >= 0  # (V, N, K)
            missed[h] = valid[refs].sum(1) - matched[np.arange(refs.size), refs].sum(1)
        if self._missed.shape != missed.shape:
            self._missed = np.zeros_like(missed)
        self._missed += SCORE_EMA * (missed - self._missed)
        cost = np.stack([m._cost_ema for m in members])
        alive = np.stack([m.alive for m in members])
        return np.where(alive, cost + self.owner.opt.start_weight * self._missed, np.inf)

    def _choose(self, score: np.ndarray) -> None:
        views = np.arange(score.shape[1])
        if self.chosen.shape != views.shape:
            self.chosen = np.zeros(views.size, np.int64)
        best = score.argmin(0)  # the first of equal scores
        now, low = score[self.chosen, views], score[best, views]
        switch = ~np.isfinite(now) | ((low < now - SWITCH_MARGIN) & (low < SWITCH_RATIO * now))
        self.chosen = np.where(switch, best, self.chosen)

    def _collapse(self) -> None:
        for v, h in enumerate(self.chosen):
            if h:
                self.owner.adopt_view(self.siblings[int(h) - 1], v)
        self.siblings = []
