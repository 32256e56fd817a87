"""The physical world: a pymunk space with walls, static boxes and disc robots.

Ground robots are planar (unicycle or holonomic drive). Aerial robots use the same planar pymunk
dynamics (they collide with each other and with obstacles at any altitude: obstacles are taken
as floor-to-ceiling in physics) plus a kinematic altitude channel clipped to ``[z_min, z_max]``.
Each control period ``dt`` the commanded body velocity is rate-limited by ``max_accel``, clipped
to ``max_speed`` / ``max_yaw_rate`` and held for ``substeps`` physics steps (more when needed,
so that a robot moves at most a quarter radius per physics step; walls are thick and a robot
centre never leaves the arena). A unicycle moves along its mid-period heading, the second-order
discretization of its arc. Robots have infinite
moment of inertia: collisions push but never spin them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pymunk
import pymunk.batch

from .config import EnvConfig
from .geometry import Boxes, points_in_boxes_margin, wrap_angle

__all__ = ["World", "WorldState", "action_dim"]

_F = pymunk.batch.BodyFields
# One field per batch call: pymunk's (experimental) batch API has changed the order in which it
# packs several fields (7.3: position, angle, ...; 7.4: angle, position, ...).
_READ = ((_F.POSITION, 2), (_F.ANGLE, 1), (_F.VELOCITY, 2), (_F.ANGULAR_VELOCITY, 1))


def action_dim(cfg: EnvConfig) -> int:
    """Unicycle: (v, w); holonomic: (vx, vy, w); aerial adds vz as the last entry."""
    n = 2 if cfg.robot.drive == "unicycle" else 3
    return n + (1 if cfg.robot.kind == "aerial" else 0)


@dataclass
class WorldState:
    """Arrays of the true state (world frame): position (N, 3), yaw (N,), velocity (N, 3),
    yaw_rate (N,), collisions (N,) contacts in the last step."""

    position: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    yaw_rate: np.ndarray
    collisions: np.ndarray


class World:
    """Owns the pymunk space. ``reset`` builds a scene, ``step`` applies normalized actions."""

    def __init__(self, cfg: EnvConfig) -> None:
        self.cfg = cfg
        w = cfg.world
        self.bounds = (-w.width / 2, -w.depth / 2, w.width / 2, w.depth / 2)
        self.boxes = Boxes(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0))
        self.space: pymunk.Space | None = None
        self.bodies: list[pymunk.Body] = []
        self._n_batch = 0  # bodies pymunk.batch iterates (robots first, then static)
        self._yaw = np.zeros(cfg.num_robots)
        self.z = np.zeros(cfg.num_robots)
        self.vz = np.zeros(cfg.num_robots)
        self.cmd = np.zeros((cfg.num_robots, 3))  # body-frame vx, vy, w in force after limits
        # At least the configured substeps, and enough that a robot at full speed moves at most
        # a quarter of its radius per physics step (pymunk has no continuous collision).
        r = cfg.robot
        self.substeps = max(cfg.world.substeps,
                            math.ceil(r.max_speed * cfg.world.dt / (0.25 * r.radius)))

    # ---- scene construction -----------------------------------------------------------
    def reset(self, rng: np.random.Generator, spawn_xy: np.ndarray | None = None,
              spawn_yaw: np.ndarray | None = None) -> WorldState:
        """Rebuild the space: configured + random obstacles, robots at ``spawn_xy`` (or random
        free positions)."""
        cfg = self.cfg
        self.boxes = self._make_boxes(rng)
        n = cfg.num_robots
        xy = self.sample_free(rng, n) if spawn_xy is None else np.asarray(spawn_xy, float)
        yaw = rng.uniform(-np.pi, np.pi, n) if spawn_yaw is None else np.asarray(spawn_yaw, float)
        self._build_space(xy, yaw)
        r = cfg.robot
        self.z = np.full(n, r.z_ground if r.kind == "ground" else 0.5 * (r.z_min + r.z_max))
        self.vz = np.zeros(n)
        self.cmd = np.zeros((n, 3))
        return self.state()

    def _make_boxes(self, rng: np.random.Generator) -> Boxes:
        w = self.cfg.world
        cen = [o.center for o in w.obstacles]
        half = [(o.size[0] / 2, o.size[1] / 2) for o in w.obstacles]
        ang = [math.radians(o.angle_deg) for o in w.obstacles]
        hgt = [o.height for o in w.obstacles]
        lo, hi = w.random_obstacle_size
        for _ in range(w.random_obstacles):
            size = rng.uniform(lo, hi, 2)
            cx = rng.uniform(self.bounds[0] + size[0], self.bounds[2] - size[0])
            cy = rng.uniform(self.bounds[1] + size[1], self.bounds[3] - size[1])
            cen.append((cx, cy))
            half.append((size[0] / 2, size[1] / 2))
            ang.append(rng.uniform(-np.pi, np.pi))
            hgt.append(w.ceiling)
        return Boxes(np.array(cen, float).reshape(-1, 2), np.array(half, float).reshape(-1, 2),
                     np.array(ang, float), np.array(hgt, float))

    def sample_free(self, rng: np.random.Generator, n: int, center: np.ndarray | None = None,
                    radius: float | None = None, clearance: float = 0.3) -> np.ndarray:
        """Rejection-sample ``n`` robot positions clear of walls, boxes and each other, uniform
        in the arena or, with ``center`` (2,) or (n, 2) and ``radius``, within ``radius`` of the
        centre (per robot when (n, 2))."""
        r = self.cfg.robot.radius
        xmin, ymin, xmax, ymax = self.bounds
        m = r + clearance + self.cfg.world.wall_thickness / 2
        centers = None if center is None else np.broadcast_to(np.asarray(center, float), (n, 2))
        out: list[np.ndarray] = []
        for attempt in range(20000):
            if centers is None or radius is None or attempt > 10000:
                p = rng.uniform((xmin + m, ymin + m), (xmax - m, ymax - m))
            else:
                p = centers[len(out)] + rng.uniform(-radius, radius, 2)
                if not (xmin + m < p[0] < xmax - m and ymin + m < p[1] < ymax - m):
                    continue
            if points_in_boxes_margin(p[None], self.boxes, r + clearance).any():
                continue
            if out and np.min(np.linalg.norm(np.array(out) - p, axis=1)) < 2 * r + clearance:
                continue
            out.append(p)
            if len(out) == n:
                return np.array(out)
        raise ValueError(f"could not place {n} robots of radius {r} in the free space of the "
                         f"{self.cfg.world.width}x{self.cfg.world.depth} m arena; enlarge the "
                         f"world or reduce num_robots / obstacles")

    def _build_space(self, xy: np.ndarray, yaw: np.ndarray) -> None:
        cfg = self.cfg
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.iterations = 10
        space.collision_slop = 0.002  # pymunk's default (0.1) is 10 cm at our scale
        space.collision_bias = (1.0 - 0.5) ** 60  # overlap fraction left after 1 s
        sb = space.static_body
        xmin, ymin, xmax, ymax = self.bounds
        t = max(cfg.world.wall_thickness, 4.0 * cfg.robot.radius + 1.0)  # thick: no tunnelling
        outer = [((xmin - t, ymin - t), (xmax + t, ymin)), ((xmin - t, ymax), (xmax + t, ymax + t)),
                 ((xmin - t, ymin), (xmin, ymax)), ((xmax, ymin), (xmax + t, ymax))]
        for (x0, y0), (x1, y1) in outer:
            wall = pymunk.Poly(sb, [(x0, y0), (x1, y0), (x1, y1), (x0, y1)])
            wall.friction = 0.0
            space.add(wall)
        for poly in self.boxes.corners():
            shape = pymunk.Poly(sb, [tuple(v) for v in poly])
            shape.friction = 0.0
            space.add(shape)
        self.bodies = []
        for p, a in zip(xy, yaw):
            body = pymunk.Body(1.0, math.inf)
            body.position = (float(p[0]), float(p[1]))
            body.angle = float(a)
            disc = pymunk.Circle(body, cfg.robot.radius)
            disc.friction, disc.elasticity = 0.0, 0.0
            space.add(body, disc)
            self.bodies.append(body)
        self.space = space
        buf = pymunk.batch.Buffer()
        pymunk.batch.get_space_bodies(space, _F.BODY_ID, buf)
        ids = np.frombuffer(buf.int_buf(), dtype=np.uintp).tolist()
        # pymunk iterates dynamic bodies in insertion order, then the static ones.
        assert ids[: len(self.bodies)] == [b.id for b in self.bodies], "pymunk body order"
        self._n_batch = len(ids)
        self._yaw = np.asarray(yaw, float).copy()

    # ---- dynamics -----------------------------------------------------------------------
    def step(self, actions: np.ndarray) -> WorldState:
        """Apply normalized actions (N, action_dim) in [-1, 1] for one control period."""
        cfg, r = self.cfg, self.cfg.robot
        dt = cfg.world.dt
        target = self._target_cmd(actions)
        dv = target[:, :2] - self.cmd[:, :2]
        norm = np.linalg.norm(dv, axis=1, keepdims=True)
        scale = np.minimum(1.0, r.max_accel * dt / np.maximum(norm, 1e-12))
        self.cmd[:, :2] += dv * scale
        self.cmd[:, 2] = target[:, 2]
        # Unicycle arcs: hold the velocity along the mid-period heading (second-order accurate).
        yaw_mid = self._yaw + (0.5 * dt * self.cmd[:, 2] if r.drive == "unicycle" else 0.0)
        c, s_ = np.cos(yaw_mid), np.sin(yaw_mid)
        vx, vy = self.cmd[:, 0], self.cmd[:, 1]
        self._write(np.column_stack([c * vx - s_ * vy, s_ * vx + c * vy, self.cmd[:, 2]]))
        assert self.space is not None
        h = dt / self.substeps
        for _ in range(self.substeps):
            self.space.step(h)
        self._clamp_to_arena()
        if r.kind == "aerial":
            vz = np.clip(actions[:, -1], -1.0, 1.0) * r.max_vz
            z_new = np.clip(self.z + vz * dt, r.z_min, r.z_max)
            self.vz = (z_new - self.z) / dt
            self.z = z_new
        return self.state()

    def _target_cmd(self, actions: np.ndarray) -> np.ndarray:
        r = self.cfg.robot
        a = np.clip(actions, -1.0, 1.0)
        out = np.zeros((a.shape[0], 3))
        if r.drive == "unicycle":
            out[:, 0], out[:, 2] = a[:, 0] * r.max_speed, a[:, 1] * r.max_yaw_rate
        else:
            v = a[:, :2] * r.max_speed
            n = np.linalg.norm(v, axis=1, keepdims=True)
            out[:, :2] = v * np.minimum(1.0, r.max_speed / np.maximum(n, 1e-12))
            out[:, 2] = a[:, 2] * r.max_yaw_rate
        return out

    def _clamp_to_arena(self) -> None:
        """Last resort against solver push-through in pile-ups: keep centres inside the walls."""
        r = self.cfg.robot.radius
        xmin, ymin, xmax, ymax = self.bounds
        for body in self.bodies:
            x, y = body.position
            cx, cy = min(max(x, xmin + r), xmax - r), min(max(y, ymin + r), ymax - r)
            if cx != x or cy != y:
                body.position = (cx, cy)

    def _read(self) -> np.ndarray:
        """(N, 6) x, y, angle, vx, vy, angular velocity of the robot bodies (one C call)."""
        assert self.space is not None
        n, cols = len(self.bodies), []
        for field_, width in _READ:
            buf = pymunk.batch.Buffer()
            pymunk.batch.get_space_bodies(self.space, field_, buf)
            data = np.frombuffer(buf.float_buf(), dtype=np.float64)
            cols.append(data.reshape(self._n_batch, width)[:n])
        return np.concatenate(cols, axis=1)

    def _write(self, vel: np.ndarray) -> None:
        """Set (N, 3) world velocity vx, vy and angular velocity of the robot bodies."""
        assert self.space is not None
        n = len(self.bodies)
        for field_, part in ((_F.VELOCITY, vel[:, :2]), (_F.ANGULAR_VELOCITY, vel[:, 2:])):
            full = np.zeros((self._n_batch, part.shape[1]))  # static bodies keep zero velocity
            full[:n] = part
            buf = pymunk.batch.Buffer()
            buf.set_float_buf(full.ravel())
            pymunk.batch.set_space_bodies(self.space, field_, buf)

    def state(self) -> WorldState:
        flat = self._read()
        self._yaw = flat[:, 2].copy()  # heading at the start of the next step
        pos = np.column_stack([flat[:, 0], flat[:, 1], self.z])
        vel = np.column_stack([flat[:, 3], flat[:, 4], self.vz])
        return WorldState(pos, wrap_angle(flat[:, 2]), vel, flat[:, 5].copy(), self.contacts(pos))

    def contacts(self, pos: np.ndarray) -> np.ndarray:
        """(N,) number of bodies (robots, walls, boxes) each robot touches."""
        r = self.cfg.robot.radius
        eps = 0.01
        xy = pos[:, :2]
        d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        count = (d < 2 * r + eps).sum(1)
        xmin, ymin, xmax, ymax = self.bounds
        walls = np.stack([xy[:, 0] - xmin, xmax - xy[:, 0], xy[:, 1] - ymin, ymax - xy[:, 1]], 1)
        count += (walls < r + eps).sum(1)
        count += points_in_boxes_margin(xy, self.boxes, r + eps).sum(1)
        return count.astype(np.int64)
