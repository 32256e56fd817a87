"""Reference trajectories for every robot and a tracking controller that follows them.

Data generation drives the simulator with scripted motion: each robot gets a reference path
(position as a function of time) and a controller turns the reference and the robot's TRUE
state into the env's normalized actions (truth is fine here: this is how data are made, not how
a tracker runs).

Reference kinds (:data:`KINDS`)
    ``circle``      a circle, radius ``size`` times the half of the region's smaller side.
    ``spiral``      a circle whose radius breathes between ``spiral_inner`` and 1 (period
                    ``spiral_period``); aerial robots also climb and descend as a triangle wave
                    over the whole altitude band (period ``z_period``): helices up and down.
    ``figure8``     a lemniscate (x = a sin u, y = b sin 2u) spanning ``size`` of the region.
    ``rectangle``   the rectangle ``size`` times the region, driven as a loop (sharp corners).
    ``lawnmower``   ``lanes`` parallel lanes along the long side of the robot's cell, driven
                    back and forth (boustrophedon, reversing at the ends).
    ``waypoints``   straight legs between random waypoints sampled in free space (clear of
                    boxes by ``margin``, legs that do not cross an inflated box where possible),
                    starting at the robot's spawn position.

    ``fast=True`` makes the fast variant of a kind: the speed is at least :data:`FAST_SPEED`
    of ``robot.max_speed`` (the paper's lab scenes: quick hand-held / robot motion).

Multi-robot layout
    With ``layout="shared"`` circle, spiral, figure8 and rectangle are one big closed path that
    all robots drive in the same direction, evenly spaced in arc length (a carousel: they never
    meet head on; a figure-eight uses an odd number of slots so that no two robots reach the
    crossing together). If the path is too short for the robots' spacing it falls back to
    ``tiled``. With ``layout="tiled"`` the region is cut into a grid of cells (one per robot,
    aspect ratio close to square) and each robot drives its own copy of the path in its cell.
    Lawnmower is always tiled, waypoints always independent. Cells and slots are assigned to
    robots so that each starts near its spawn position (short homing).

Speed and limits
    References move at constant speed ``speed * robot.max_speed`` along the path. For unicycle
    robots the speed is lowered where needed so that the heading rate of smooth curves stays
    below 70 % of ``max_yaw_rate``. Altitude references stay inside ``[z_min, z_max]`` of aerial
    robots with vertical speed at most 80 % of ``max_vz``. The path lies in the arena shrunk by
    ``margin`` + robot radius, so references never leave the arena.

Controller (:class:`TrackingController`)
    Desired planar velocity = reference displacement of this step / dt + ``gain`` x position
    error + repulsion (from robots closer than ``repulsion_range`` of clearance, from boxes and
    walls), clipped to ``max_speed``. Holonomic robots command it in the body frame and turn
    towards the reference heading; unicycles turn towards the desired velocity and drive at
    ``|v| cos(heading error)`` (turning on the spot when the target is behind). Aerial robots
    add the vertical channel. Everything is vectorized over robots.

All randomness comes from an explicit ``np.random.Generator``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from amber_env.checked import Checked, choice, flag, num
from amber_env.config import EnvConfig
from amber_env.geometry import Boxes, points_in_boxes_margin, segments_hit_boxes, wrap_angle

__all__ = ["KINDS", "LAYOUTS", "FAST_SPEED", "TrajectoryConfig", "Reference",
           "build_reference", "TrackingController", "region_of"]

KINDS = ("circle", "spiral", "figure8", "rectangle", "lawnmower", "waypoints")
LAYOUTS = ("shared", "tiled")
FAST_SPEED = 0.9
_CLOSED = ("circle", "spiral", "figure8", "rectangle")
_SMOOTH = ("circle", "spiral", "figure8")
_CURVE_POINTS = 256


@dataclass(frozen=True)
class TrajectoryConfig(Checked):
    """Reference path and controller gains (see the module docstring for the kinds).

    Units: ``speed`` is a fraction of ``robot.max_speed``; ``size`` a fraction of the region
    (or cell); ``margin`` / ``repulsion_range`` / ``min_leg`` in m; periods in s; ``gain`` in
    1/s; ``z_amplitude`` a fraction of half the altitude band (aerial robots only).
    """

    kind: str = choice("circle", *KINDS)
    fast: bool = flag(False)
    speed: float = num(0.5, 0.0, 1.0, lo_open=True)
    size: float = num(0.8, 0.0, 1.0, lo_open=True)
    layout: str = choice("shared", *LAYOUTS)
    margin: float = num(1.0, 0.0, 50.0)
    lanes: int = num(4, 1, 64, integer=True)
    min_leg: float = num(2.0, 0.0, 1000.0)
    z_amplitude: float = num(0.5, 0.0, 1.0)
    z_period: float = num(20.0, 0.0, 1e4, lo_open=True)
    spiral_inner: float = num(0.35, 0.0, 1.0, lo_open=True)
    spiral_period: float = num(30.0, 0.0, 1e4, lo_open=True)
    gain: float = num(2.0, 0.0, 9.0, lo_open=True)
    yaw_gain: float = num(3.0, 0.0, 20.0, lo_open=True)
    repulsion_range: float = num(0.5, 0.0, 10.0)
    repulsion_gain: float = num(1.0, 0.0, 10.0)

    @property
    def label(self) -> str:
        """The kind, with ``-fast`` for the fast variant (e.g. ``figure8-fast``)."""
        return f"{self.kind}-fast" if self.fast else self.kind

    @property
    def effective_speed(self) -> float:
        """Speed as a fraction of ``robot.max_speed`` after the fast variant's floor."""
        return max(self.speed, FAST_SPEED) if self.fast else self.speed


@dataclass(frozen=True)
class Reference:
    """Reference states at the control steps ``k = 0 .. S-1`` (time ``k * dt`` after start).

    Attributes:
        dt: control period.
        position: (S, N, 3) reference positions in the world frame.
        heading: (S, N) planar direction of the reference motion from step k to k+1 (the last
            entry repeated; held where the reference stands still).
    """

    dt: float
    position: np.ndarray
    heading: np.ndarray = field(repr=False)

    def __len__(self) -> int:
        return int(self.position.shape[0])

    def displacement(self, k: int) -> np.ndarray:
        """(N, 3) reference motion over step k -> k+1 (zero past the end)."""
        if k + 1 >= len(self):
            return np.zeros_like(self.position[0])
        return self.position[k + 1] - self.position[k]

    def heading_rate(self, k: int) -> np.ndarray:
        """(N,) feed-forward heading rate of step k."""
        if k + 1 >= len(self):
            return np.zeros(self.heading.shape[1])
        return np.asarray(wrap_angle(self.heading[k + 1] - self.heading[k])) / self.dt


# ---------------------------------------------------------------------------------------------
# Geometry of the drivable region.

def region_of(cfg: EnvConfig, margin: float) -> tuple[float, float, float, float]:
    """The arena shrunk by ``margin`` + robot radius + half the wall thickness (never below 20 %
    of each side): where reference paths may run. Returns (xmin, ymin, xmax, ymax)."""
    w, r = cfg.world, cfg.robot
    inset = margin + r.radius + w.wall_thickness / 2
    ix = min(inset, 0.4 * w.width)
    iy = min(inset, 0.4 * w.depth)
    return (-w.width / 2 + ix, -w.depth / 2 + iy, w.width / 2 - ix, w.depth / 2 - iy)


def _cells(region: tuple[float, float, float, float], n: int) -> np.ndarray:
    """(n, 4) grid cells (xmin, ymin, xmax, ymax) covering the region, aspect close to 1."""
    x0, y0, x1, y1 = region
    wid, dep = x1 - x0, y1 - y0
    best: tuple[float, int, int] | None = None
    for cols in range(1, n + 1):
        rows = math.ceil(n / cols)
        a = (wid / cols) / (dep / rows)
        score = max(a, 1 / a) + 0.3 * (cols * rows - n)
        if best is None or score < best[0]:
            best = (score, cols, rows)
    assert best is not None
    _, cols, rows = best
    cw, ch = wid / cols, dep / rows
    out = [(x0 + c * cw, y0 + r * ch, x0 + (c + 1) * cw, y0 + (r + 1) * ch)
           for r in range(rows) for c in range(cols)]
    return np.array(out[:n], float)


def _assign(cost: np.ndarray) -> np.ndarray:
    """Greedy assignment of robots (rows) to places (cols): perm[i] = place of robot i."""
    n = cost.shape[0]
    perm = np.full(n, -1)
    used = np.zeros(cost.shape[1], bool)
    for flat in np.argsort(cost, axis=None, kind="stable"):
        i, j = divmod(int(flat), cost.shape[1])
        if perm[i] < 0 and not used[j]:
            perm[i], used[j] = j, True
    return perm


# ---------------------------------------------------------------------------------------------
# ---------------------------------------------------------------------------------------------
# Paths: polylines driven at constant speed, with a pause at sharp corners for unicycles.

class _Motion:
    """One robot's motion along a polyline.

    ``mode``: ``loop`` (closed, repeated), ``pingpong`` (there and back, repeated) or ``open``
    (once, then standing at the end). The path is expanded to one cycle (an open polyline);
    time maps to arc length piecewise linearly: ``speed`` along segments and, where
    ``turn_rate`` is given, a pause of ``|turn| / turn_rate`` at every vertex turning more than
    10 degrees (so a unicycle can turn on the spot, as a real one does).
    """

    def __init__(self, vertices: np.ndarray, mode: str, speed: float,
                 turn_rate: float | None) -> None:
        v = np.asarray(vertices, float)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(v, axis=0), axis=1) > 1e-9])
        v = v[keep]
        self.mode = mode
        self.periodic = mode != "open" and len(v) > 1
        if mode == "loop" and len(v) > 1:
            v = np.concatenate([v, v[:1]])
        elif mode == "pingpong" and len(v) > 1:
            v = np.concatenate([v, v[-2::-1]])
        self.cycle = v
        seg = np.linalg.norm(np.diff(v, axis=0), axis=1)
        self.cum = np.concatenate([[0.0], np.cumsum(seg)])
        self.speed = float(speed)
        self._knots(seg, turn_rate)

    @property
    def length(self) -> float:
        return float(self.cum[-1])

    def _turns(self) -> np.ndarray:
        """Absolute turn angle at each vertex of the cycle (the wrap vertex at index 0)."""
        d = np.diff(self.cycle, axis=0)
        if d.shape[0] == 0:
            return np.zeros(1)
        ang = np.arctan2(d[:, 1], d[:, 0])
        inner = np.abs(np.asarray(wrap_angle(np.diff(ang))))
        wrap = abs(float(wrap_angle(ang[0] - ang[-1]))) if self.periodic else 0.0
        return np.concatenate([[wrap], inner, [0.0]])

    def _knots(self, seg: np.ndarray, turn_rate: float | None) -> None:
        turns = self._turns()
        dwell = np.where(turns > math.radians(10.0), turns / turn_rate, 0.0) \
            if turn_rate else np.zeros_like(turns)
        t, s = [0.0], [0.0]
        v = max(self.speed, 1e-9)
        for i, length in enumerate(seg):
            t.append(t[-1] + length / v)
            s.append(s[-1] + length)
            d = dwell[i + 1] if i + 1 < len(seg) else (dwell[0] if self.periodic else 0.0)
            if d > 0:
                t.append(t[-1] + d)
                s.append(s[-1])
        self.t_knots, self.s_knots = np.array(t), np.array(s)
        self.period = float(self.t_knots[-1])

    def s_at(self, t: np.ndarray) -> np.ndarray:
        """Arc length on the cycle at times ``t`` (periodic or held at the end)."""
        if self.period <= 0:
            return np.zeros_like(t)
        tt = np.mod(t, self.period) if self.periodic else np.clip(t, 0.0, self.period)
        return np.interp(tt, self.t_knots, self.s_knots)

    def point(self, s: np.ndarray) -> np.ndarray:
        """Points (len(s), 2) at arc lengths ``s`` (wrapped on periodic cycles)."""
        s = np.mod(s, max(self.length, 1e-9)) if self.periodic else np.clip(s, 0.0, self.length)
        c = self.cycle
        return np.column_stack([np.interp(s, self.cum, c[:, 0]), np.interp(s, self.cum, c[:, 1])])

    def at(self, t: np.ndarray) -> np.ndarray:
        return self.point(self.s_at(t))

    def nearest_time(self, p: np.ndarray, samples: int = 512) -> tuple[float, float]:
        """Time in the cycle at which the motion is nearest ``p`` (2,), and the distance."""
        t = np.linspace(0.0, max(self.period, 1e-9), samples, endpoint=False)
        d = np.linalg.norm(self.at(t) - p, axis=1)
        i = int(np.argmin(d))
        return float(t[i]), float(d[i])

    def max_curvature(self) -> float:
        """Largest turn angle per arc length over the vertices (meaningful for smooth curves)."""
        seg = np.diff(self.cum)
        turns = self._turns()[1:-1]
        if turns.size == 0:
            return 0.0
        return float(np.max(turns / np.maximum(0.5 * (seg[:-1] + seg[1:]), 1e-9)))


def _unit_curve(kind: str, a: float, b: float, center: np.ndarray) -> np.ndarray:
    """(P, 2) vertices of a closed smooth curve or the rectangle."""
    if kind == "rectangle":
        sx, sy = np.array([-1, 1, 1, -1.0]), np.array([-1, -1, 1, 1.0])
        return center + np.column_stack([a * sx, b * sy])
    u = np.linspace(0.0, 2 * math.pi, _CURVE_POINTS, endpoint=False)
    if kind == "figure8":
        xy = np.column_stack([a * np.sin(u), b * np.sin(2 * u)])
    else:  # circle, spiral
        r = min(a, b)
        xy = np.column_stack([r * np.cos(u), r * np.sin(u)])
    return center + xy


def _shape_extent(kind: str, size: float, half: np.ndarray) -> tuple[float, float]:
    """Half extents (a, b) of a shape drawn in a box of half size ``half``."""
    if kind in ("circle", "spiral"):
        r = size * float(min(half))
        return r, r
    return size * float(half[0]), size * float(half[1])


def _lawnmower(cell: np.ndarray, size: float, lanes: int) -> np.ndarray:
    """Boustrophedon vertices in a cell, lanes along its long side."""
    x0, y0, x1, y1 = cell
    c = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
    half = size * np.array([(x1 - x0) / 2, (y1 - y0) / 2])
    along_x = half[0] >= half[1]
    long_h, short_h = (half[0], half[1]) if along_x else (half[1], half[0])
    offs = np.linspace(-short_h, short_h, lanes) if lanes > 1 else np.zeros(1)
    pts = []
    for k, o in enumerate(offs):
        ends = (-long_h, long_h) if k % 2 == 0 else (long_h, -long_h)
        for e in ends:
            pts.append((e, o) if along_x else (o, e))
    return c + np.array(pts, float)


# ---------------------------------------------------------------------------------------------
# Building a reference.

def _detour_box(pts: np.ndarray, boxes: Boxes, j: int, grow: float,
                closed: bool) -> tuple[np.ndarray, bool]:
    """Replace the runs of ``pts`` inside box ``j`` grown by ``grow`` with walks along its
    boundary. Returns the new points and whether anything changed."""
    hx, hy = (float(h) for h in boxes.half[j] + grow)
    c, s = math.cos(boxes.angle[j]), math.sin(boxes.angle[j])
    d = pts - boxes.center[j]
    local = np.column_stack([c * d[:, 0] + s * d[:, 1], c * d[:, 1] - s * d[:, 0]])
    inside = (np.abs(local[:, 0]) < hx) & (np.abs(local[:, 1]) < hy)
    if not inside.any() or inside.all():
        return pts, False
    shift = 0
    if closed:  # start the scan at an outside vertex so that no run wraps around
        shift = int(np.flatnonzero(~inside)[0])
        local, inside = np.roll(local, -shift, 0), np.roll(inside, -shift)
    perim = 4 * hx + 4 * hy
    corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    corner_u = np.array([0.0, 2 * hx, 2 * hx + 2 * hy, 4 * hx + 2 * hy])

    def to_u(q: np.ndarray) -> float:
        """Perimeter coordinate of the boundary point nearest ``q`` (counter-clockwise from
        the (-hx, -hy) corner)."""
        x, y = float(np.clip(q[0], -hx, hx)), float(np.clip(q[1], -hy, hy))
        gaps = [y + hy, hx - x, hy - y, x + hx]  # bottom, right, top, left
        face = int(np.argmin(gaps))
        return [x + hx, 2 * hx + y + hy, 2 * hx + 2 * hy + hx - x, 4 * hx + 2 * hy + hy - y][face]

    def at_u(u: float) -> np.ndarray:
        u = u % perim
        k = int(np.searchsorted(corner_u, u, side="right") - 1)
        a, b = corners[k], corners[(k + 1) % 4]
        length = 2 * hx if k % 2 == 0 else 2 * hy
        return a + (b - a) * ((u - corner_u[k]) / length)

    pieces: list[np.ndarray] = []
    i, n = 0, len(local)
    while i < n:
        if not inside[i]:
            pieces.append(local[i:i + 1])
            i += 1
            continue
        k = i
        while k < n and inside[k]:
            k += 1
        u0, u1 = to_u(local[i]), to_u(local[k - 1])
        fwd = (u1 - u0) % perim
        step = fwd if fwd <= perim / 2 else fwd - perim
        walk = [u0]
        for cu in corner_u:  # corners passed on the way, in order
            off = (cu - u0) % perim if step >= 0 else (u0 - cu) % perim
            if 0 < off < abs(step):
                walk.append(u0 + (off if step >= 0 else -off))
        walk = sorted(walk, reverse=step < 0)
        walk.append(u0 + step)
        pieces.append(np.array([at_u(u) for u in walk]))
        i = k
    new_local = np.concatenate(pieces)  # a closed path stays rotated: it has no start
    world = boxes.center[j] + np.column_stack([c * new_local[:, 0] - s * new_local[:, 1],
                                               s * new_local[:, 0] + c * new_local[:, 1]])
    return world, True


class _Builder:
    """Builds the per-robot motions of one episode (internal; see :func:`build_reference`)."""

    def __init__(self, traj: TrajectoryConfig, cfg: EnvConfig, boxes: Boxes,
                 start_xy: np.ndarray, rng: np.random.Generator, duration: float) -> None:
        self.traj, self.cfg, self.boxes, self.rng = traj, cfg, boxes, rng
        self.start = np.asarray(start_xy, float).reshape(-1, 2)
        self.n = cfg.num_robots
        self.region = region_of(cfg, traj.margin)
        self.v = traj.effective_speed * cfg.robot.max_speed
        self.need_length = self.v * duration + 1.0  # waypoint legs must cover the episode
        r = cfg.robot
        # Unicycles pause at sharp corners to turn on the spot (70 % of the yaw-rate limit).
        self.turn_rate = 0.7 * r.max_yaw_rate if r.drive == "unicycle" else None

    def motions(self) -> tuple[list[_Motion], np.ndarray]:
        """Per-robot motions and start times (N,) in their cycles."""
        kind, layout = self.traj.kind, self.traj.layout
        if kind == "waypoints":
            return [self._waypoints(i) for i in range(self.n)], np.zeros(self.n)
        if kind in _CLOSED and layout == "shared" and self.n > 1:
            shared = self._shared()
            if shared is not None:
                return shared
        return self._tiled()

    def _motion(self, verts: np.ndarray, mode: str) -> _Motion:
        """A motion at the reference speed, bent around obstacles. On smooth curves unicycles
        slow down so that the heading rate stays below 70 % of ``max_yaw_rate`` (spirals: at the
        inner radius); they pause to turn at sharp corners (and at kinks the bending made)."""
        kind = self.traj.kind
        v = self.v
        if kind in _SMOOTH and self.turn_rate is not None:
            inner = self.traj.spiral_inner if kind == "spiral" else 1.0
            kappa = _Motion(verts, mode, v, None).max_curvature() / inner
            v = min(v, self.turn_rate / max(kappa, 1e-9))
        if len(self.boxes) and kind != "spiral":  # a spiral scales its circle: not bent
            verts = self._avoid(verts, closed=mode == "loop")
        return _Motion(verts, mode, v, self.turn_rate)

    def _avoid(self, verts: np.ndarray, closed: bool) -> np.ndarray:
        """Densify the polyline (<= 0.25 m steps) and replace every run of vertices within
        ``radius + margin / 2`` of a box by a detour along that inflated box's boundary (the
        shorter way round, through its corners)."""
        pts = np.concatenate([verts, verts[:1]]) if closed else verts
        dense = [pts[:1]]
        for a, b in zip(pts[:-1], pts[1:]):
            k = max(1, int(math.ceil(np.linalg.norm(b - a) / 0.25)))
            dense.append(a + (b - a) * (np.arange(1, k + 1) / k)[:, None])
        out = np.concatenate(dense)
        if closed:
            out = out[:-1]
        grow = self.cfg.robot.radius + 0.5 * self.traj.margin
        for _ in range(3):  # inflated boxes may overlap: a detour can enter a neighbour
            changed = False
            for j in range(len(self.boxes)):
                out, hit = _detour_box(out, self.boxes, j, grow, closed)
                changed |= hit
            if not changed:
                break
        x0, y0, x1, y1 = self.region
        return np.column_stack([np.clip(out[:, 0], x0, x1), np.clip(out[:, 1], y0, y1)])
    def _shared(self) -> tuple[list[_Motion], np.ndarray] | None:
        x0, y0, x1, y1 = self.region
        center = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        half = np.array([(x1 - x0) / 2, (y1 - y0) / 2])
        a, b = _shape_extent(self.traj.kind, self.traj.size, half)
        verts = _unit_curve(self.traj.kind, a, b, center)
        if self.rng.random() < 0.5:
            verts = verts[::-1].copy()
        m = self._motion(verts, "loop")
        slots = self.n + (1 if self.traj.kind == "figure8" and self.n % 2 == 0 else 0)
        gap = m.period / slots
        inner = self.traj.spiral_inner if self.traj.kind == "spiral" else 1.0
        # the smallest arc distance between neighbours (pauses at corners eat into it)
        t = np.linspace(0.0, m.period, 256, endpoint=False)
        ds = np.mod(m.s_at(t + gap) - m.s_at(t), max(m.length, 1e-9))
        if float(ds.min()) * inner < 2 * self.cfg.robot.radius + 0.5:
            return None
        t_near = np.array([m.nearest_time(p)[0] for p in self.start])
        order = np.argsort(t_near, kind="stable")
        best, best_cost = 0.0, math.inf
        for shift in np.linspace(0.0, m.period, 128, endpoint=False):
            t0 = np.empty(self.n)
            t0[order] = shift + gap * np.arange(self.n)
            cost = float(np.max(np.linalg.norm(m.at(t0) - self.start, axis=1)))
            if cost < best_cost:
                best, best_cost = float(shift), cost
        t0 = np.empty(self.n)
        t0[order] = best + gap * np.arange(self.n)
        return [m] * self.n, t0

    def _tiled(self) -> tuple[list[_Motion], np.ndarray]:
        cells = _cells(self.region, self.n)
        centers = (cells[:, :2] + cells[:, 2:]) / 2
        perm = _assign(np.linalg.norm(self.start[:, None] - centers[None], axis=-1))
        kind = self.traj.kind
        motions: list[_Motion] = []
        t0 = np.zeros(self.n)
        for i in range(self.n):
            cell = cells[perm[i]]
            if kind == "lawnmower":
                verts, mode = _lawnmower(cell, self.traj.size, self.traj.lanes), "pingpong"
            else:
                a, b = _shape_extent(kind, self.traj.size, (cell[2:] - cell[:2]) / 2)
                verts, mode = _unit_curve(kind, a, b, centers[perm[i]]), "loop"
            if self.rng.random() < 0.5:
                verts = verts[::-1].copy()
            m = self._motion(verts, mode)
            t0[i] = m.nearest_time(self.start[i])[0]
            motions.append(m)
        return motions, t0

    def _free(self, pts: np.ndarray, clearance: float) -> np.ndarray:
        if len(self.boxes) == 0:
            return np.ones(len(pts), bool)
        inside = np.asarray(points_in_boxes_margin(pts, self.boxes, clearance).any(1))
        return np.logical_not(inside)

    def _waypoints(self, i: int) -> _Motion:
        """Random legs in free space from the spawn point, long enough for the episode."""
        x0, y0, x1, y1 = self.region
        clear = self.cfg.robot.radius + 0.5 * self.traj.margin
        b = self.boxes
        inflated = Boxes(b.center, b.half + clear, b.angle, np.full(len(b), np.inf)) \
            if len(b) else None
        min_leg = min(self.traj.min_leg, 0.3 * math.hypot(x1 - x0, y1 - y0))
        pts = [self.start[i]]
        total = 0.0
        while total < self.need_length and len(pts) < 4000:
            cand = self.rng.uniform((x0, y0), (x1, y1), (64, 2))
            free = self._free(cand, clear)
            ok = free & (np.linalg.norm(cand - pts[-1], axis=1) >= min_leg)
            if inflated is not None and ok.any():
                p0 = np.zeros((64, 3))
                p0[:, :2] = pts[-1]
                p1 = np.zeros((64, 3))
                p1[:, :2] = cand
                ok &= ~segments_hit_boxes(p0, p1, inflated).any(1)
            idx = np.flatnonzero(ok)
            if idx.size == 0:  # best effort: a free point, else any point
                idx = np.flatnonzero(free) if free.any() else np.arange(64)
            nxt = cand[idx[0]]
            total += float(np.linalg.norm(nxt - pts[-1]))
            pts.append(nxt)
        return _Motion(np.array(pts), "open", self.v, self.turn_rate)

    # ---- altitude --------------------------------------------------------------------------
    def altitude(self, t: np.ndarray) -> np.ndarray:
        """(S, N) reference altitude."""
        r, traj = self.cfg.robot, self.traj
        if r.kind != "aerial":
            return np.full((t.size, self.n), r.z_ground)
        lo = r.z_min + 0.1 * (r.z_max - r.z_min)
        hi = r.z_max - 0.1 * (r.z_max - r.z_min)
        mid, half = (lo + hi) / 2, (hi - lo) / 2
        vmax = 0.8 * r.max_vz
        phase = self.rng.uniform(0.0, 1.0, self.n)
        if traj.kind == "spiral":  # triangle wave over the band: climb and descend
            period = max(traj.z_period, 4 * half / vmax) if vmax > 0 else math.inf
            u = np.mod(t[:, None] / period + phase, 1.0)
            return mid + half * (1.0 - 4.0 * np.abs(u - 0.5))
        amp = traj.z_amplitude * half
        if amp <= 0 or vmax <= 0:
            return np.full((t.size, self.n), mid)
        period = max(traj.z_period, 2 * math.pi * amp / vmax)
        return mid + amp * np.sin(2 * math.pi * (t[:, None] / period + phase))


def build_reference(traj: TrajectoryConfig, cfg: EnvConfig, boxes: Boxes, start_xy: np.ndarray,
                    steps: int, rng: np.random.Generator) -> Reference:
    """Reference of every robot for ``steps`` control steps.

    Args:
        traj: the trajectory spec.
        cfg: the env config (arena, robot limits, number of robots, ``world.dt``).
        boxes: the episode's obstacles (``env.unwrapped.world.boxes`` after ``reset``).
        start_xy: (N, 2) robot positions at the start (slots and cells are assigned to be near).
        steps: number of reference samples S (frames + 1 for a rollout of ``frames`` frames).
        rng: source of phases, directions and waypoints.
    """
    if steps < 1:
        raise ValueError(f"steps={steps} must be >= 1")
    dt = cfg.world.dt
    t = np.arange(steps) * dt
    b = _Builder(traj, cfg, boxes, start_xy, rng, (steps + 1) * dt)
    motions, t0 = b.motions()
    n = cfg.num_robots
    xy = np.empty((steps, n, 2))
    # One breathing phase per distinct motion: robots sharing a spiral keep their spacing.
    phases = {id(m): rng.uniform(0.0, 2 * math.pi) for m in motions}
    for i, m in enumerate(motions):
        if traj.kind == "spiral":
            xy[:, i] = _spiral_track(m, traj, t0[i], t, phases[id(m)])
        else:
            xy[:, i] = m.at(t0[i] + t)
    pos = np.concatenate([xy, b.altitude(t)[..., None]], axis=2)
    return Reference(dt, pos, _headings(pos))


def _spiral_track(m: _Motion, traj: TrajectoryConfig, t0: float, t: np.ndarray,
                  phase: float) -> np.ndarray:
    """The circle of ``m`` scaled about its centre by a breathing factor rho(t) in
    [spiral_inner, 1], driven at planar speed ~m.speed (arc progress speed / rho), radial speed
    kept below 30 % of it."""
    verts = m.cycle[:-1]
    center = verts.mean(axis=0)
    radius = float(np.linalg.norm(verts[0] - center))
    inner, v = traj.spiral_inner, m.speed
    period = max(traj.spiral_period, math.pi * (1 - inner) * radius / max(0.3 * v, 1e-9))
    rho = inner + (1 - inner) * (0.5 + 0.5 * np.cos(2 * math.pi * t / period + phase))
    dt = float(t[1] - t[0]) if t.size > 1 else 0.0
    s = v * t0 + np.concatenate([[0.0], np.cumsum(v / rho[:-1] * dt)])
    return center + rho[:, None] * (m.point(s) - center)


def _headings(pos: np.ndarray) -> np.ndarray:
    """(S, N) direction of the displacement k -> k+1, held where (nearly) stationary."""
    d = np.diff(pos[..., :2], axis=0)
    if d.shape[0] == 0:
        return np.zeros(pos.shape[:2])
    head = np.arctan2(d[..., 1], d[..., 0])
    moving = np.hypot(d[..., 0], d[..., 1]) > 1e-6
    out = np.empty(pos.shape[:2])
    for i in range(pos.shape[1]):
        idx = np.flatnonzero(moving[:, i])
        if idx.size == 0:
            out[:, i] = 0.0
            continue
        # forward-fill the last moving heading (backward-fill before the first one)
        last = np.maximum.accumulate(np.where(moving[:, i], np.arange(len(head)), -1))
        h = head[np.where(last < 0, idx[0], last), i]
        out[:-1, i] = h
        out[-1, i] = h[-1]
    return out


# ---------------------------------------------------------------------------------------------
# Tracking controller.

class TrackingController:
    """Normalized env actions that follow a :class:`Reference` from the true state.

    Args:
        cfg: env config (drive type, limits, dt, arena).
        traj: gains and repulsion parameters.
        boxes: the episode's obstacles.
    """

    def __init__(self, cfg: EnvConfig, traj: TrajectoryConfig, boxes: Boxes) -> None:
        self.cfg, self.traj, self.boxes = cfg, traj, boxes
        w = cfg.world
        self.bounds = (-w.width / 2, -w.depth / 2, w.width / 2, w.depth / 2)

    def track(self, ref: Reference, k: int, position: np.ndarray, yaw: np.ndarray) -> np.ndarray:
        """Actions (N, d) for step k -> k+1 given the true position (N, 3) and yaw (N,)."""
        k = min(k, len(ref) - 1)
        dt = ref.dt
        ff = ref.displacement(k) / dt
        return self._command(ref.position[k], ff, ref.heading[k], ref.heading_rate(k),
                             position, yaw)

    def home(self, ref: Reference, position: np.ndarray, yaw: np.ndarray) -> np.ndarray:
        """Actions that bring every robot to its reference start, facing its start heading."""
        zero = np.zeros_like(ref.position[0])
        return self._command(ref.position[0], zero, ref.heading[0], np.zeros(len(yaw)),
                             position, yaw)

    def at_start(self, ref: Reference, position: np.ndarray, yaw: np.ndarray,
                 tol: float = 0.1, yaw_tol: float = 0.3) -> bool:
        """Every robot within ``tol`` (m, and 0.1 m in z) of its start and ``yaw_tol`` of its
        start heading."""
        err = position - ref.position[0]
        ok = np.hypot(err[:, 0], err[:, 1]) < tol
        if self.cfg.robot.kind == "aerial":
            ok &= np.abs(err[:, 2]) < 0.1
        ok &= np.abs(wrap_angle(ref.heading[0] - yaw)) < yaw_tol
        return bool(ok.all())

    # ---- internals -------------------------------------------------------------------------
    def _command(self, target: np.ndarray, ff: np.ndarray, ref_heading: np.ndarray,
                 ff_yaw: np.ndarray, position: np.ndarray, yaw: np.ndarray) -> np.ndarray:
        r, traj = self.cfg.robot, self.traj
        u = ff[:, :2] + traj.gain * (target[:, :2] - position[:, :2])
        u = self.slide(position[:, :2], u) + self.repulsion(position[:, :2])
        speed = np.linalg.norm(u, axis=1)
        over = speed > r.max_speed
        u[over] *= (r.max_speed / speed[over])[:, None]
        speed = np.minimum(speed, r.max_speed)
        slow = speed < 0.05 * r.max_speed
        if r.drive == "unicycle":
            want = np.where(slow, ref_heading, np.arctan2(u[:, 1], u[:, 0]))
            err = np.asarray(wrap_angle(want - yaw))
            v = np.where(slow, 0.0, speed * np.maximum(np.cos(err), 0.0))
            w = np.where(np.cos(err) > 0.7, ff_yaw, 0.0) + traj.yaw_gain * err
            act = [v / r.max_speed, w / r.max_yaw_rate]
        else:
            err = np.asarray(wrap_angle(ref_heading - yaw))
            c, s = np.cos(yaw), np.sin(yaw)
            bx, by = c * u[:, 0] + s * u[:, 1], -s * u[:, 0] + c * u[:, 1]
            w = ff_yaw + traj.yaw_gain * err
            act = [bx / r.max_speed, by / r.max_speed, w / r.max_yaw_rate]
        if r.kind == "aerial":
            vz = ff[:, 2] + traj.gain * (target[:, 2] - position[:, 2])
            act.append(vz / r.max_vz if r.max_vz > 0 else np.zeros_like(vz))
        return np.clip(np.stack(act, axis=1), -1.0, 1.0)

    def _box_normals(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Outward unit normals (N, B, 2) from every box to every robot, and clearances (N, B)
        (distance from the box minus the robot radius)."""
        b = self.boxes
        local = b.to_local(xy)  # (N, B, 2)
        diff = local - np.clip(local, -b.half, b.half)
        dist = np.linalg.norm(diff, axis=-1)
        # inside a box (rare: solver overlap): push out through the nearest face
        inside = dist < 1e-9
        if inside.any():
            pen = b.half - np.abs(local)
            axis = np.argmin(pen, axis=-1)
            face = np.zeros_like(local)
            np.put_along_axis(face, axis[..., None], np.sign(np.take_along_axis(
                local, axis[..., None], -1)) + (np.take_along_axis(local, axis[..., None], -1)
                                                == 0), -1)
            diff = np.where(inside[..., None], face, diff)
        unit_l = diff / np.maximum(np.linalg.norm(diff, axis=-1), 1e-12)[..., None]
        c, s = np.cos(b.angle), np.sin(b.angle)
        unit = np.stack([c * unit_l[..., 0] - s * unit_l[..., 1],
                         s * unit_l[..., 0] + c * unit_l[..., 1]], -1)
        return unit, dist - self.cfg.robot.radius

    def slide(self, xy: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Turn the part of the desired velocity ``u`` (N, 2) that points into the nearest box
        along its face (fully at contact, fading out at ``repulsion_range`` clearance), so that
        robots slide around obstacles instead of pushing into them."""
        rng_ = self.traj.repulsion_range
        if len(self.boxes) == 0 or rng_ <= 0:
            return u
        unit, clear = self._box_normals(xy)
        j = np.argmin(clear, axis=1)
        rows = np.arange(xy.shape[0])
        n, c = unit[rows, j], clear[rows, j]
        w = np.clip(1.0 - c / rng_, 0.0, 1.0)
        un = np.einsum("ij,ij->i", u, n)
        into = np.where(un < 0, -un, 0.0) * w
        tangent = np.column_stack([-n[:, 1], n[:, 0]])
        side = np.where(np.einsum("ij,ij->i", u, tangent) >= 0, 1.0, -1.0)
        return u + into[:, None] * (n + side[:, None] * tangent)

    def repulsion(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) velocity pushing robots away from robots, boxes and walls closer than
        ``repulsion_range`` of clearance (linear ramp up to ``repulsion_gain * max_speed``)."""
        traj, r = self.traj, self.cfg.robot
        rng_ = traj.repulsion_range
        out = np.zeros_like(xy)
        if rng_ <= 0 or traj.repulsion_gain <= 0:
            return out
        amp = traj.repulsion_gain * r.max_speed

        def push(direction: np.ndarray, clearance: np.ndarray) -> np.ndarray:
            w = amp * np.clip(1.0 - clearance / rng_, 0.0, 1.0)
            return direction * w[..., None]

        if xy.shape[0] > 1:
            d = xy[:, None] - xy[None]
            dist = np.linalg.norm(d, axis=-1)
            np.fill_diagonal(dist, np.inf)
            unit = d / np.maximum(dist, 1e-9)[..., None]
            out += push(unit, dist - 2 * r.radius).sum(1)
        if len(self.boxes):
            unit, clear = self._box_normals(xy)
            out += push(unit, clear).sum(1)
        x0, y0, x1, y1 = self.bounds
        walls = np.stack([xy[:, 0] - x0, x1 - xy[:, 0], xy[:, 1] - y0, y1 - xy[:, 1]], 1)
        dirs = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
        out += push(np.broadcast_to(dirs, (xy.shape[0], 4, 2)), walls - r.radius).sum(1)
        return out
