r"""Relative poses of single-tag robots from a window of ranges and odometry.

With one tag per robot and no anchors a range says nothing about directions, and a robot-frame
view gets its rotation and every heading from anonymous bearings alone, which a wrong first
association can leave metres off for a hundred frames (lab-nlos). Motion removes that
ambiguity: over a window of frames the reference robot :math:`i` moves along its dead-reckoned
track :math:`a(s)` (complex, in its own body frame at the window's start) and robot :math:`j`
along its own, :math:`b(s)` in *its* start frame. With :math:`j`'s start pose in :math:`i`'s
start frame :math:`(g, \psi)` unknown,

.. math::  r_{ij}(s) = |g + e^{i\psi} b(s) - a(s)|,

three unknowns per robot, fitted to every range of the window: for each :math:`\psi` of a grid
the points :math:`c(s) = a(s) - e^{i\psi} b(s)` are virtual anchors and :math:`g` their
multilateration (linear least squares after differencing), then Gauss-Newton with Huber
weights on :math:`(g, \psi)` from every grid start (:func:`fit_pairs`). Straight motion
leaves the mirror image across the track as good a fit, so the window's anonymous detections
choose among the range-plausible starts (:func:`bearing_hits`), and the fit's lead in hits
over its other basins says how sure that choice is.

:class:`RangeOdometryWindow` keeps the dead-reckoned tracks and the pair ranges of the last
``frames`` frames; :meth:`RangeOdometryWindow.fit` gives, for a reference robot, every other
robot's pose in the reference's current frame with its quality
(:class:`~.pgo.PGOTracker` uses it, ``PGOOptions.range_odometry``).

The refinement of every start and the bearing count run as compiled loops where numba is
installed (:mod:`.range_odometry_kernels`, switch :data:`USE_KERNELS`); :func:`refine_numpy`
and :func:`bearing_hits_numpy` are the NumPy versions they are tested against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from amber_env.measurements import MeasurementFrame

from . import range_odometry_kernels as kernels
from .init import pair_ranges

__all__ = ["RangeOdometryWindow", "PairFit", "fit_pairs", "refine_numpy", "bearing_hits_numpy"]

GRID = np.linspace(-np.pi, np.pi, 36, endpoint=False)
"""Start headings :math:`\\psi` of the fit (10 deg apart)."""
CANDIDATES = 16
"""Refined starts with the least range cost that the bearings choose among."""


@dataclass(frozen=True)
class PairFit:
    """Per robot ``j`` (J,): start pose of ``j`` in the reference's start frame, quality.

    Attributes:
        g: (J,) complex start position; psi: (J,) start heading (rad).
        rms: (J,) robust RMS range residual (m) of the best fit.
        ratio: (J,) with bearings, the fit's lead in bearing hits over the best other
            plausible basin; without, the cost of the best fit in another basin over the
            best cost (>= 1; inf when no other basin exists).
        count: (J,) ranges in the window.
        cov: (J, 3, 3) Gauss-Newton covariance of (x, y, psi) at ``sigma``.
        cost: (J,) robust range cost of the best fit; hits: (J,) its bearing hits (0
            without bearings).
    """

    g: np.ndarray
    psi: np.ndarray
    rms: np.ndarray
    ratio: np.ndarray
    count: np.ndarray
    cov: np.ndarray
    cost: np.ndarray
    hits: np.ndarray


def _residuals(g: np.ndarray, psi: np.ndarray, a: np.ndarray, b: np.ndarray, r: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Residuals (J, M, W) and their Jacobian (J, M, W, 3) in (x, y, psi)."""
    rot = np.exp(1j * psi)[..., None]
    d = g[..., None] + rot * b[:, None, :] - a[:, None, :]
    dist = np.maximum(np.abs(d), 1e-6)
    u = d / dist
    db = 1j * rot * b[:, None, :]
    jac = np.stack([u.real, u.imag, (np.conj(u) * db).real], -1)
    return dist - r[:, None, :], jac


def refine_numpy(a: np.ndarray, b: np.ndarray, r: np.ndarray, huber: float,
                 iterations: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every grid start multilaterated and refined: g, psi, cost (J, M). The reference
    version of the compiled :func:`.range_odometry_kernels.refine_starts`."""
    ok = np.isfinite(r)
    rr = np.where(ok, r, 0.0)
    count = ok.sum(1)
    rot = np.exp(1j * GRID)  # (M,)
    c = a[:, None, :] - rot[None, :, None] * b[:, None, :]  # (J, M, W)
    wgt = ok[:, None, :].astype(float)
    n = np.maximum(count, 1)[:, None, None]
    cm = (c * wgt).sum(-1, keepdims=True) / n
    q = (rr ** 2)[:, None, :] - np.abs(c) ** 2
    qm = (q * wgt).sum(-1, keepdims=True) / n
    dc, dq = (c - cm) * wgt, (q - qm) * wgt
    # -2 (c - cm) . g = ... + |g|^2 cancels: 2 Re(conj(dc) g) = -dq  ->  normal equations
    ax, ay = 2 * dc.real, 2 * dc.imag
    m11, m12, m22 = (ax * ax).sum(-1), (ax * ay).sum(-1), (ay * ay).sum(-1)
    v1, v2 = (ax * -dq).sum(-1), (ay * -dq).sum(-1)
    det = m11 * m22 - m12 ** 2 + 1e-9
    g = ((m22 * v1 - m12 * v2) + 1j * (m11 * v2 - m12 * v1)) / det  # (J, M)
    psi = np.broadcast_to(GRID, g.shape).copy()
    for _ in range(iterations):
        e, jac = _residuals(g, psi, a, b, rr)
        hw = np.where(np.abs(e) <= huber, 1.0, huber / np.maximum(np.abs(e), 1e-12)) * wgt
        jw = jac * hw[..., None]
        h = np.swapaxes(jw, -1, -2) @ jac + 1e-6 * np.eye(3)
        gr = (jw * e[..., None]).sum(-2)
        step = np.linalg.solve(h, -gr[..., None])[..., 0]
        g = g + step[..., 0] + 1j * step[..., 1]
        psi = np.angle(np.exp(1j * (psi + step[..., 2])))
    e, _ = _residuals(g, psi, a, b, rr)
    return g, psi, _huber_cost(e, wgt, huber)


USE_KERNELS = True
"""Run the compiled loops of :mod:`.range_odometry_kernels` where numba is installed (module
switch for tests and benchmarks; the NumPy versions otherwise)."""


def _compiled() -> bool:
    return USE_KERNELS and kernels.COMPILED


def _refine(a: np.ndarray, b: np.ndarray, r: np.ndarray, huber: float, iterations: int
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """g, psi, cost (J, M) of every grid start (:func:`refine_numpy`, compiled where it can)."""
    if _compiled():
        return kernels.refine_starts(a, b, r, GRID, huber, iterations)
    return refine_numpy(a, b, r, huber, iterations)


def _huber_cost(e: np.ndarray, weight: np.ndarray, huber: float) -> np.ndarray:
    """Mean Huber loss over the last axis of residuals ``e``, counting where ``weight`` > 0."""
    ae = np.abs(e)
    loss = np.where(ae <= huber, 0.5 * ae ** 2, huber * (ae - 0.5 * huber)) * weight
    return loss.sum(-1) / np.maximum((weight > 0).sum(-1), 1)


def _pick(g: np.ndarray, psi: np.ndarray, cost: np.ndarray, score: np.ndarray | None,
          basin_m: float, basin_rad: float, keep: float) -> tuple[np.ndarray, np.ndarray]:
    """Index of the chosen start per robot (J,) and its margin: without ``score``, the least
    cost and the ratio of the best other basin's cost to it; with ``score`` (J, M bearing
    hits), the most hits among the starts within ``keep`` times the least cost (ties: least
    cost) and its lead in hits over the best other plausible basin."""
    rows = np.arange(g.shape[0])
    low = cost.min(1, keepdims=True)
    if score is None:
        best = cost.argmin(1)
    else:
        plausible = cost <= keep * low + 1e-4
        key = np.where(plausible, score - 1e-3 * cost / np.maximum(low, 1e-9), -np.inf)
        best = key.argmax(1)
    gb, pb = g[rows, best], psi[rows, best]
    far = (np.abs(g - gb[:, None]) > basin_m) | (
        np.abs(np.angle(np.exp(1j * (psi - pb[:, None])))) > basin_rad)
    if score is None:
        other = np.where(far, cost, np.inf).min(1)
        return best, other / np.maximum(cost[rows, best], 1e-9)
    rival = np.where(far & plausible, score, -np.inf).max(1)
    return best, score[rows, best] - np.maximum(rival, 0.0)


def bearing_hits(g: np.ndarray, psi: np.ndarray, a: np.ndarray, ya: np.ndarray, b: np.ndarray,
                 yb: np.ndarray, det_ref: np.ndarray, det: np.ndarray,
                 tol: float = float(np.radians(5.0))) -> np.ndarray:
    """:func:`bearing_hits_numpy`, compiled where it can
    (:func:`.range_odometry_kernels.hit_counts`)."""
    if _compiled():
        return kernels.hit_counts(g, psi, a, ya, b, yb, det_ref, det, tol)
    return bearing_hits_numpy(g, psi, a, ya, b, yb, det_ref, det, tol)


def bearing_hits_numpy(g: np.ndarray, psi: np.ndarray, a: np.ndarray, ya: np.ndarray,
                       b: np.ndarray, yb: np.ndarray, det_ref: np.ndarray, det: np.ndarray,
                       tol: float = float(np.radians(5.0))) -> np.ndarray:
    """(J, M) frames of the window in which the reference sees a detection within ``tol`` of
    where start ``(g, psi)`` puts robot j, plus those in which j sees one where it puts the
    reference. ``a`` (J, W) the reference's track per pair; ``ya``, ``yb`` (J, W) heading
    increments of the tracks; ``det_ref`` and ``det`` (J, W, K) detection azimuths of the
    reference and of j in their body frames (NaN: none)."""
    pj = g[..., None] + np.exp(1j * psi)[..., None] * b[:, None, :]  # (J, M, W)
    d = pj - a[:, None, :]
    az_ij = np.angle(d) - ya[:, None, :]
    az_ji = np.angle(-d) - (psi[..., None] + yb[:, None, :])

    def hit(az: np.ndarray, dets: np.ndarray) -> np.ndarray:
        err = np.abs((az[..., None] - dets + np.pi) % (2 * np.pi) - np.pi)
        return (np.nan_to_num(err, nan=np.inf).min(-1) <= tol).sum(-1)
    return hit(az_ij, det_ref[:, None]) + hit(az_ji, det[:, None])


def fit_pairs(a: np.ndarray, b: np.ndarray, r: np.ndarray, huber: float = 0.2,
              sigma: float = 0.1, iterations: int = 6, basin_m: float = 0.5,
              basin_rad: float = float(np.radians(30.0)), bearings: tuple | None = None,
              keep: float = 2.0) -> PairFit:
    r"""Fit :math:`(g, \psi)` of every robot to its window of ranges (module docstring).

    Args:
        a: (J, W) complex track of the pair's reference in its start frame.
        b: (J, W) complex tracks of the other robots, each in its own start frame.
        r: (J, W) horizontal ranges reference-robot (NaN where none).
        huber: Huber threshold (m) of the robust cost; sigma: range sigma (m) of ``cov``.
        basin_m, basin_rad: how far another solution must lie to count as another basin.
        bearings: ``(ya, yb, det_ref, det)`` of :func:`bearing_hits`: choose among the
            range-plausible starts (within ``keep`` times the least cost) by bearing hits;
            ``ratio`` is then the lead in hits over another basin.

    Returns:
        :class:`PairFit`; robots with fewer than 4 ranges get ``rms = inf``.
    """
    g, psi, cost = _refine(a, b, r, huber, iterations)
    ok = np.isfinite(r)
    count = ok.sum(1)
    rows = np.arange(g.shape[0])[:, None]
    top = np.argsort(cost, 1)[:, :CANDIDATES]  # the least-cost starts only
    g, psi, cost = g[rows, top], psi[rows, top], cost[rows, top]
    score = None if bearings is None else bearing_hits(g, psi, a, bearings[0], b,
                                                        *bearings[1:])
    best, ratio = _pick(g, psi, cost, score, basin_m, basin_rad, keep)
    rows = rows[:, 0]
    rms = np.where(count >= 4, np.sqrt(2 * cost[rows, best]), np.inf)
    _, jac = _residuals(g[rows, best, None], psi[rows, best, None], a, b, np.where(ok, r, 0.0))
    jb = jac[:, 0] * ok[..., None]
    info = np.einsum("jwa,jwb->jab", jb, jb) / sigma ** 2 + 1e-9 * np.eye(3)
    hits = np.zeros(rows.size) if score is None else score[rows, best].astype(float)
    return PairFit(g[rows, best], psi[rows, best], rms, ratio.astype(float), count,
                   np.linalg.inv(info), cost[rows, best], hits)


class RangeOdometryWindow:
    """Dead-reckoned tracks and robot-robot ranges of the last ``frames`` frames.

    Each robot's odometry is integrated from the first frame (its own odometry frame); the fit
    re-expresses every track in the robot's pose at the window's start, so integration drift
    before the window does not enter. ``bias`` is subtracted from every range.
    """

    def __init__(self, frames: int = 30, bias: float = 0.0) -> None:
        if frames < 4:
            raise ValueError(f"RangeOdometryWindow frames={frames!r}; allowed: >= 4")
        self.frames, self.bias = int(frames), float(bias)
        self._z: np.ndarray = np.zeros(0, complex)  # dead-reckoned position per robot
        self._yaw: np.ndarray = np.zeros(0)
        self._tracks: list[np.ndarray] = []  # per frame (N,) complex positions
        self._yaws: list[np.ndarray] = []
        self._ranges: list[np.ndarray] = []  # per frame (N, N), NaN unmeasured
        self._dets: list[np.ndarray] = []  # per frame (N, K) detection azimuths, NaN none

    def clear(self, robots: int | None = None) -> None:
        """Forget the window (``robots``: a new robot count)."""
        n = self._z.shape[0] if robots is None else robots
        self._z, self._yaw = np.zeros(n, complex), np.zeros(n)
        self._tracks, self._yaws, self._ranges, self._dets = [], [], [], []

    @property
    def full(self) -> bool:
        return len(self._tracks) >= self.frames

    def __len__(self) -> int:
        return len(self._tracks)

    def push(self, frame: MeasurementFrame, dt: float) -> None:
        """Dead-reckon the frame's odometry over ``dt`` and record its ranges; a robot
        without odometry, or a new robot count, restarts the window."""
        o = frame.odometry
        n = frame.layout.num_robots
        if n != self._z.shape[0] or not o.valid.all():
            self.clear(n)
        if self._tracks:
            self._z = self._z + dt * np.exp(1j * self._yaw) * (o.velocity[:, 0]
                                                                + 1j * o.velocity[:, 1])
            self._yaw = self._yaw + dt * o.yaw_rate
        self._tracks.append(self._z.copy())
        self._yaws.append(self._yaw.copy())
        self._ranges.append(pair_ranges(frame) - self.bias)
        bv = frame.bearings
        self._dets.append(np.where(bv.valid, np.arctan2(bv.vectors[..., 1], bv.vectors[..., 0]),
                                   np.nan))
        if len(self._tracks) > self.frames:
            del self._tracks[0], self._yaws[0], self._ranges[0], self._dets[0]

    def pairs(self, refs: np.ndarray, heights: np.ndarray | None = None) -> dict:
        """The window for every pair (reference of ``refs``, other robot), references in
        order: tracks in their own start frames, heading increments, horizontal ranges
        (``heights`` (V, N) per reference's view) and detection azimuths; ``ref`` and
        ``other`` (P,) name each pair's robots, ``view`` (P,) its index into ``refs``."""
        z, yaw = np.stack(self._tracks), np.stack(self._yaws)  # (W, N)
        n = z.shape[1]
        local = ((z - z[0]) * np.exp(-1j * yaw[0])).T  # (N, W) each in its start frame
        dyaw = (yaw - yaw[0]).T
        k = max(max(d.shape[1] for d in self._dets), 1)
        dets = np.full((n, len(self._dets), k), np.nan)
        for s, d in enumerate(self._dets):
            dets[:, s, : d.shape[1]] = d
        rng = np.stack(self._ranges)  # (W, N, N)
        view = np.repeat(np.arange(len(refs)), n - 1)
        ref = np.repeat(np.asarray(refs, np.int64), n - 1)
        other = np.concatenate([[j for j in range(n) if j != i] for i in refs]).astype(np.int64)
        r = rng[:, ref, other].T  # (P, W)
        if heights is not None:
            dz2 = (heights[view, other] - heights[view, ref]) ** 2
            r = np.sqrt(np.maximum(r ** 2 - dz2[:, None], 0.0))
        return {"a": local[ref], "b": local[other], "r": r, "ya": dyaw[ref],
                "yb": dyaw[other], "det_ref": dets[ref], "det": dets[other], "ref": ref,
                "other": other, "view": view}

    def fit(self, refs: np.ndarray, heights: np.ndarray | None = None, bearings: bool = True,
            pairs: dict | None = None, **kw) -> tuple[np.ndarray, PairFit, dict]:
        """Every robot's pose (V, N, 3: x, y, yaw) in each reference's current frame from the
        window (the reference at the origin; zeros for pairs not fitted), the fit of every
        pair and the pairs (:meth:`pairs`, or a subset of them: ``pairs``). ``bearings``:
        choose among the range-plausible fits by the window's anonymous detections
        (:func:`bearing_hits`). ``kw`` go to :func:`fit_pairs`."""
        w = self.pairs(refs, heights) if pairs is None else pairs
        bear = (w["ya"], w["yb"], w["det_ref"], w["det"]) if bearings else None
        fit = fit_pairs(w["a"], w["b"], w["r"], bearings=bear, **kw)
        out = np.zeros((len(refs), self._z.shape[0], 3))
        out[w["view"], w["other"]] = self._now(w, fit.g, fit.psi)
        return out, fit, w

    @staticmethod
    def subset(w: dict, keep: np.ndarray) -> dict:
        """The pairs ``keep`` (indices or a mask) of :meth:`pairs` ``w``."""
        return {key: v[keep] for key, v in w.items()}

    @staticmethod
    def _start(w: dict, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P,) start poses (g, psi) that odometry carries to ``poses`` (V, N, 3) now: the
        inverse of :meth:`_now`."""
        p = poses[w["view"], w["other"]]
        pos = w["a"][:, -1] + np.exp(1j * w["ya"][:, -1]) * (p[:, 0] + 1j * p[:, 1])
        psi = p[:, 2] + w["ya"][:, -1] - w["yb"][:, -1]
        return pos - np.exp(1j * psi) * w["b"][:, -1], psi

    @staticmethod
    def _now(w: dict, g: np.ndarray, psi: np.ndarray) -> np.ndarray:
        """(P, 3) start poses (g, psi) carried to the window's end, in the references' frames."""
        pos = g + np.exp(1j * psi) * w["b"][:, -1]
        rel = (pos - w["a"][:, -1]) * np.exp(-1j * w["ya"][:, -1])
        yaw = psi + w["yb"][:, -1] - w["ya"][:, -1]
        return np.column_stack([rel.real, rel.imag, np.angle(np.exp(1j * yaw))])

    @staticmethod
    def score(w: dict, poses: np.ndarray, huber: float = 0.2) -> tuple[np.ndarray, np.ndarray]:
        """Robust range cost and bearing hits (P,) over the window :meth:`pairs` ``w`` of the
        hypothesis that the robots are now at ``poses`` (V, N, 3: x, y, yaw) in the
        references' frames and moved as their odometry says (the start poses that odometry
        carries there)."""
        g, psi = RangeOdometryWindow._start(w, poses)
        ok = np.isfinite(w["r"])
        e, _ = _residuals(g[:, None], psi[:, None], w["a"], w["b"], np.where(ok, w["r"], 0.0))
        cost = _huber_cost(e[:, 0], ok.astype(float), huber)
        hits = bearing_hits(g[:, None], psi[:, None], w["a"], w["ya"], w["b"], w["yb"],
                            w["det_ref"], w["det"])[:, 0]
        return cost, hits


RO_EVERY = 5
"""Frames between two checks (:class:`RangeOdometryCheck`) in the first
:data:`RO_EARLY_FRAMES` frames after a (re)start, :data:`RO_EVERY_LATE` after them (the
starts are where it acts; a check of every view's pairs costs about as much as a solve)."""
RO_EARLY_FRAMES = 100
RO_EVERY_LATE = 20
RO_MIN_FRAMES = 15
"""Frames the window must hold before the first check (it grows to its full length)."""
RO_HITS = 12
"""Bearing hits over the window by which a fit must beat the view's current estimate."""
RO_LEAD = 3
"""Bearing hits by which the fit must lead every other plausible basin of its own."""
RO_JUMP = 1.0
"""Distance (m) between the fit and the current estimate below which nothing is replaced."""
RO_SIGMA = (0.3, 0.3)
"""Floors of the replaced pose's position (m) and heading (rad) sigmas."""


class RangeOdometryCheck:
    """Replace robots of single-tag robot-frame views that a window of ranges, odometry and
    anonymous bearings places elsewhere (``PGOOptions.range_odometry``).

    Every :data:`RO_EVERY` frames once the window holds :data:`RO_MIN_FRAMES` frames (every
    :data:`RO_EVERY_LATE` after :data:`RO_EARLY_FRAMES`), for each view and
    every other robot: the window's fit (:meth:`RangeOdometryWindow.fit`) replaces the view's
    estimate when the two lie more than :data:`RO_JUMP` m apart, the fit explains the window's
    ranges at least as well (robust cost) as the estimate carried back along the odometry, it
    has :data:`RO_HITS` more bearing hits over the window, and it leads its own other basins
    by :data:`RO_LEAD` hits. Development measurement (lab-los and lab-nlos, test and three
    extra trajectories, PGO tracker, open loop): of the 256 replacements this rule made 90 %
    lowered the robot's error (mean gain 2.2 m), 15 of 611 estimates > 1 m off were broken
    from < 0.5 m and 166 of them mended to < 0.5 m.
    """

    def __init__(self, frames: int = 50, bias: float = 0.0) -> None:
        self.window = RangeOdometryWindow(frames, bias)
        self._since = self._age = 0

    def reset(self) -> None:
        self.window.clear(0)
        self._since = self._age = 0

    def update(self, frame: MeasurementFrame, dt: float, poses: np.ndarray,
               refs: np.ndarray, alive: np.ndarray) -> list[tuple[int, int, np.ndarray,
                                                                 np.ndarray]]:
        """Push the frame and, when due, check the views ``poses`` (V, N, 4) of references
        ``refs`` (V,) (the ``alive`` ones). Returns ``(view, robot, pose (3: x, y, yaw),
        variances (3,))`` replacements."""
        self.window.push(frame, dt)
        self._age = self._age + 1 if len(self.window) > 1 else 1
        self._since += 1
        every = RO_EVERY if self._age <= RO_EARLY_FRAMES else RO_EVERY_LATE
        if len(self.window) < RO_MIN_FRAMES or self._since < every:
            return []
        self._since = 0
        views = np.flatnonzero(alive)
        if not views.size:
            return []
        refs = refs[views].astype(np.int64)
        mine = poses[views][..., [0, 1, 3]]
        w_all = self.window.pairs(refs, poses[views][..., 2])
        c_cost, c_hits = self.window.score(w_all, mine)
        # a fit's hits cannot exceed the frames in which the two robots detect anything
        most = (np.isfinite(w_all["det_ref"]).any(-1).sum(-1)
                + np.isfinite(w_all["det"]).any(-1).sum(-1))
        need = np.flatnonzero(c_hits + RO_HITS <= most)
        if not need.size:
            return []
        fit_pose, fit, w = self.window.fit(refs, pairs=self.window.subset(w_all, need))
        gap = np.linalg.norm(fit_pose[w["view"], w["other"], :2]
                             - mine[w["view"], w["other"], :2], axis=1)
        take = ((gap > RO_JUMP) & (fit.cost <= c_cost[need] + 1e-3)
                & (fit.hits >= c_hits[need] + RO_HITS) & (fit.ratio >= RO_LEAD)
                & np.isfinite(fit.rms))
        out = []
        for q in np.flatnonzero(take):
            var = np.maximum(np.diag(fit.cov[q]), [RO_SIGMA[0] ** 2] * 2 + [RO_SIGMA[1] ** 2])
            v, j = int(w["view"][q]), int(w["other"][q])
            out.append((int(views[v]), j, fit_pose[v, j].copy(), var))
        return out
