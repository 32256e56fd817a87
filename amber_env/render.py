"""Fast top-down renderer for amber_env scenes, built on PIL ``ImageDraw``.

A :class:`RenderScene` holds everything one frame shows, in world metres
(x right, y up).  :class:`Renderer` turns it into an ``(H, W, 3)`` ``uint8``
RGB array; the world-to-pixel transform keeps the aspect ratio and flips y so
that +y points to the top of the image.  :func:`save_gif` and :func:`save_png`
write frames atomically (temporary file in the target directory, then
``os.replace``).

Drawing order (later items are drawn on top) and colour legend:

* background ``BACKGROUND`` (white), arena bounds outlined in ``ARENA_OUTLINE``;
* obstacles: filled ``OBSTACLE_FILL`` (grey) polygons outlined ``OBSTACLE_OUTLINE``;
* LOS UWB links: thin ``LOS_COLOR`` (faint blue-grey) lines;
* NLOS UWB links: thick ``NLOS_COLOR`` (pure red) lines;
* camera bearing rays: thin ``BEARING_COLOR`` (sea green) lines, clutter rays
  in ``CLUTTER_COLOR`` (magenta);
* goals / formation slots: crosses in the robot's colour;
* robots: discs filled with ``ROBOT_PALETTE[i % len(ROBOT_PALETTE)]``, outlined
  ``ROBOT_OUTLINE``, with a ``HEADING_COLOR`` heading line towards the rim (it
  starts a little off the centre so the centre pixel keeps the robot's colour);
  when the robots' altitudes differ, ``z`` is written next to each in ``TEXT_COLOR``;
* UWB tags: small ``TAG_COLOR`` (near-black) dots;
* anchors: ``ANCHOR_FILL`` (gold) triangles outlined ``ANCHOR_OUTLINE``;
* estimates: hollow circles in the robot's colour with a heading tick, plus the
  95 % (2.45 sigma, ``sqrt(5.991)``) covariance ellipse in the robot's colour;
  non-finite, non-symmetric-enough or non-positive-definite covariances are skipped;
* title in ``TEXT_COLOR`` at the top-left.

No antialiasing is used, so every element is drawn in its exact colour.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from .atomic import atomic_write

__all__ = [
    "ANCHOR_FILL",
    "ANCHOR_OUTLINE",
    "ARENA_OUTLINE",
    "BACKGROUND",
    "BEARING_COLOR",
    "CLUTTER_COLOR",
    "COV_SCALE",
    "HEADING_COLOR",
    "LOS_COLOR",
    "NLOS_COLOR",
    "OBSTACLE_FILL",
    "OBSTACLE_OUTLINE",
    "ROBOT_OUTLINE",
    "ROBOT_PALETTE",
    "TAG_COLOR",
    "TEXT_COLOR",
    "RenderScene",
    "Renderer",
    "save_gif",
    "save_png",
]

Color = tuple[int, int, int]

#: Per-robot colours (tab10 without its grey, plus teal); index ``i % len``.
ROBOT_PALETTE: tuple[Color, ...] = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (188, 189, 34),
    (23, 190, 207),
    (0, 110, 110),
)
BACKGROUND: Color = (255, 255, 255)
ARENA_OUTLINE: Color = (40, 40, 40)
OBSTACLE_FILL: Color = (150, 150, 150)
OBSTACLE_OUTLINE: Color = (60, 60, 60)
LOS_COLOR: Color = (190, 205, 225)
NLOS_COLOR: Color = (255, 0, 0)
BEARING_COLOR: Color = (0, 160, 120)
CLUTTER_COLOR: Color = (255, 0, 255)
ROBOT_OUTLINE: Color = (20, 20, 20)
HEADING_COLOR: Color = (20, 20, 20)
TAG_COLOR: Color = (30, 30, 30)
ANCHOR_FILL: Color = (255, 200, 0)
ANCHOR_OUTLINE: Color = (0, 0, 0)
TEXT_COLOR: Color = (0, 0, 0)
#: Covariance ellipse scale: sqrt of the chi-square 95 % quantile with 2 dof.
COV_SCALE: float = float(np.sqrt(5.991))

_SAFE_PX = 1.0e5  # pixel coordinates beyond this are clipped before PIL sees them
_ELLIPSE_VERTICES = 48
_TAG_RADIUS_PX = 2.0
_ANCHOR_SIZE_PX = 7.0
_NLOS_WIDTH = 3
_Z_SPREAD_MIN = 1.0e-3


# --------------------------------------------------------------------------- validation


def _fmt_expected(expected: tuple[int | None, ...], labels: tuple[str, ...]) -> str:
    parts = [lab if n is None else (str(n) if lab.isdigit() else f"{lab}={n}")
             for n, lab in zip(expected, labels, strict=True)]
    return "(" + ", ".join(parts) + ("," if len(parts) == 1 else "") + ")"


def _as_array(name: str, value: object, expected: tuple[int | None, ...],
              labels: tuple[str, ...], dtype: type = float) -> np.ndarray:
    """Coerce ``value`` to an array and check it against ``expected`` (None = any)."""
    try:
        arr: np.ndarray = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"RenderScene.{name}: cannot convert to a {dtype.__name__} array "
                         f"({exc}); expected shape {_fmt_expected(expected, labels)}") from exc
    lead_ok = expected[0] in (None, 0)
    if arr.size == 0 and arr.ndim != len(expected) and lead_ok:
        # e.g. ``[]`` or ``np.array([])`` for "no anchors"
        arr = arr.reshape((0, *[0 if n is None else n for n in expected[1:]]))
    ok = arr.ndim == len(expected) and all(
        n is None or n == s for n, s in zip(expected, arr.shape, strict=True))
    if not ok:
        raise ValueError(f"RenderScene.{name}: got shape {arr.shape}, "
                         f"expected {_fmt_expected(expected, labels)}")
    return arr


def _optional_rows(name: str, value: object, n: int, trailing: tuple[int, ...],
                   labels: tuple[str, ...]) -> np.ndarray | None:
    """Optional per-robot array: ``n`` rows, or 0 rows meaning "nothing to draw"."""
    if value is None:
        return None
    arr = _as_array(name, value, (None, *trailing), labels)
    if arr.shape[0] not in (0, n):
        raise ValueError(f"RenderScene.{name}: got shape {arr.shape}, "
                         f"expected {_fmt_expected((n, *trailing), labels)} (or 0 rows)")
    return arr


def _check_bounds(bounds: object) -> tuple[float, float, float, float]:
    b = np.asarray(bounds, dtype=float).reshape(-1)
    if b.shape != (4,) or not np.all(np.isfinite(b)) or b[2] <= b[0] or b[3] <= b[1]:
        raise ValueError(f"RenderScene.bounds: got {bounds!r}, expected finite "
                         "(xmin, ymin, xmax, ymax) with xmax > xmin and ymax > ymin")
    return (float(b[0]), float(b[1]), float(b[2]), float(b[3]))


def _check_obstacles(obstacles: object) -> list[np.ndarray]:
    out: list[np.ndarray] = []
    for k, poly in enumerate(list(obstacles or [])):  # type: ignore[call-overload]
        arr = _as_array(f"obstacles[{k}]", poly, (None, 2), ("V", "2"))
        if arr.shape[0] < 2:
            raise ValueError(f"RenderScene.obstacles[{k}]: got shape {arr.shape}, "
                             "expected (V, 2) with V >= 2")
        out.append(arr)
    return out


# --------------------------------------------------------------------------- scene


@dataclass(frozen=True, eq=False)
class RenderScene:
    """Everything one frame shows, all in world metres (x right, y up), numpy arrays.

    Arrays are coerced with ``np.asarray`` and validated at construction; a wrong
    shape raises ``ValueError`` naming the field, the shape given and the one
    expected.  ``N`` is taken from ``robot_xy``.  Empty inputs may be given as
    ``np.zeros((0, 2))`` or just ``[]`` (``obstacles`` may be None).  The optional
    per-robot arrays (``goals_xy``, ``est_*``) have ``N`` rows or 0 rows (nothing
    drawn); the ``est_yaw`` / ``est_cov`` rows must match ``est_xy``.  Scenes
    compare by identity (``eq=False``) because their fields are arrays.
    """

    bounds: tuple[float, float, float, float]
    obstacles: list[np.ndarray]
    robot_xy: np.ndarray
    robot_yaw: np.ndarray
    robot_z: np.ndarray
    robot_radius: float
    tag_xy: np.ndarray
    anchor_xy: np.ndarray
    bearing_segments: np.ndarray
    bearing_is_clutter: np.ndarray | None = None
    nlos_segments: np.ndarray | None = None
    los_segments: np.ndarray | None = None
    goals_xy: np.ndarray | None = None
    est_xy: np.ndarray | None = None
    est_yaw: np.ndarray | None = None
    est_cov: np.ndarray | None = None
    title: str = ""

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "bounds", _check_bounds(self.bounds))
        set_(self, "obstacles", _check_obstacles(self.obstacles))
        xy = _as_array("robot_xy", self.robot_xy, (None, 2), ("N", "2"))
        n = xy.shape[0]
        set_(self, "robot_xy", xy)
        set_(self, "robot_yaw", _as_array("robot_yaw", self.robot_yaw, (n,), ("N",)))
        set_(self, "robot_z", _as_array("robot_z", self.robot_z, (n,), ("N",)))
        radius = float(self.robot_radius)
        if not np.isfinite(radius) or radius < 0:
            raise ValueError(f"RenderScene.robot_radius: got {self.robot_radius!r}, "
                             "expected a finite float >= 0")
        set_(self, "robot_radius", radius)
        set_(self, "tag_xy", _as_array("tag_xy", self.tag_xy, (n, None, 2), ("N", "T", "2")))
        set_(self, "anchor_xy", _as_array("anchor_xy", self.anchor_xy, (None, 2), ("A", "2")))
        self._post_init_segments()
        self._post_init_estimates(n)
        set_(self, "title", str(self.title))

    def _post_init_segments(self) -> None:
        seg = _as_array("bearing_segments", self.bearing_segments, (None, 2, 2),
                        ("B", "2", "2"))
        object.__setattr__(self, "bearing_segments", seg)
        if self.bearing_is_clutter is not None:
            clutter = _as_array("bearing_is_clutter", self.bearing_is_clutter,
                                (seg.shape[0],), ("B",), dtype=bool)
            object.__setattr__(self, "bearing_is_clutter", clutter)
        for name, labels in (("nlos_segments", ("L", "2", "2")),
                             ("los_segments", ("L2", "2", "2"))):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _as_array(name, value, (None, 2, 2), labels))

    def _post_init_estimates(self, n: int) -> None:
        set_ = object.__setattr__
        set_(self, "goals_xy", _optional_rows("goals_xy", self.goals_xy, n, (2,), ("N", "2")))
        est = _optional_rows("est_xy", self.est_xy, n, (2,), ("N", "2"))
        set_(self, "est_xy", est)
        m = n if est is None else est.shape[0]
        if self.est_yaw is not None:
            set_(self, "est_yaw", _as_array("est_yaw", self.est_yaw, (m,), ("N",)))
        if self.est_cov is not None:
            set_(self, "est_cov", _as_array("est_cov", self.est_cov, (m, 2, 2),
                                            ("N", "2", "2")))


# --------------------------------------------------------------------------- geometry


def _clip_segments(p0: np.ndarray, p1: np.ndarray, lo: float, hi_x: float,
                   hi_y: float) -> tuple[np.ndarray, np.ndarray]:
    """Liang-Barsky clip of pixel segments (K, 2) to a box; drops non-finite/outside."""
    ok = np.all(np.isfinite(p0), axis=1) & np.all(np.isfinite(p1), axis=1)
    p0, p1 = np.where(ok[:, None], p0, 0.0), np.where(ok[:, None], p1, 0.0)
    d = p1 - p0
    t0, t1 = np.zeros(len(p0)), np.ones(len(p0))
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis, hi in ((0, hi_x), (1, hi_y)):
            for p, q in ((-d[:, axis], p0[:, axis] - lo), (d[:, axis], hi - p0[:, axis])):
                ok &= ~((p == 0) & (q < 0))
                r = q / p
                t0 = np.where(p < 0, np.maximum(t0, r), t0)
                t1 = np.where(p > 0, np.minimum(t1, r), t1)
    ok &= t0 <= t1
    return (p0 + t0[:, None] * d)[ok], (p0 + t1[:, None] * d)[ok]


def _ellipse_points(center: np.ndarray, cov: np.ndarray) -> np.ndarray | None:
    """World-frame vertices of the 95 % ellipse, or None for an unusable covariance."""
    if not (np.all(np.isfinite(cov)) and np.all(np.isfinite(center))):
        return None
    scale = max(float(np.max(np.abs(cov))), 1e-300)
    if abs(cov[0, 1] - cov[1, 0]) > 1e-6 * scale:
        return None
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    if vals[0] <= 1e-12 * scale or vals[1] <= 0:
        return None
    t = np.linspace(0.0, 2.0 * np.pi, _ELLIPSE_VERTICES + 1)
    unit = np.stack([np.cos(t), np.sin(t)], axis=1)
    return center + COV_SCALE * (unit * np.sqrt(vals)) @ vecs.T


def _robot_color(i: int) -> Color:
    return ROBOT_PALETTE[i % len(ROBOT_PALETTE)]


# --------------------------------------------------------------------------- renderer


class Renderer:
    """Draws :class:`RenderScene` objects into ``(H, W, 3)`` uint8 RGB arrays.

    ``height=None`` keeps the aspect ratio of the scene bounds (then the frame
    height depends on the scene); otherwise the arena is fitted inside
    ``width x height`` minus ``margin_px`` on each side and centred.
    """

    def __init__(self, width: int = 640, height: int | None = None, margin_px: int = 10):
        if int(margin_px) < 0:
            raise ValueError(f"Renderer: margin_px must be >= 0, got {margin_px!r}")
        if int(width) <= 2 * int(margin_px):
            raise ValueError(f"Renderer: width {width!r} must exceed 2 * margin_px")
        if height is not None and int(height) <= 2 * int(margin_px):
            raise ValueError(f"Renderer: height {height!r} must exceed 2 * margin_px")
        self.width = int(width)
        self.height = None if height is None else int(height)
        self.margin_px = int(margin_px)
        self._font = ImageFont.load_default()

    # ---- transform -------------------------------------------------------------------

    def frame_size(self, bounds: tuple[float, float, float, float]) -> tuple[int, int]:
        """``(width, height)`` in pixels of frames drawn for these bounds."""
        if self.height is not None:
            return self.width, self.height
        xmin, ymin, xmax, ymax = bounds
        inner = self.width - 2 * self.margin_px
        return self.width, max(1, round(inner * (ymax - ymin) / (xmax - xmin))) + 2 * self.margin_px

    def _transform(self, bounds: tuple[float, float, float, float]) -> tuple[float, float, float]:
        """Scale (px per metre) and pixel offsets of the world point (xmin, ymax)."""
        xmin, ymin, xmax, ymax = bounds
        w, h = self.frame_size(bounds)
        m = self.margin_px
        s = min((w - 2 * m) / (xmax - xmin), (h - 2 * m) / (ymax - ymin))
        ox = m + 0.5 * ((w - 2 * m) - s * (xmax - xmin))
        oy = m + 0.5 * ((h - 2 * m) - s * (ymax - ymin))
        return s, ox, oy

    def world_to_pixel(self, bounds: tuple[float, float, float, float],
                       xy: np.ndarray) -> np.ndarray:
        """Map world points ``(..., 2)`` to float pixel ``(col, row)``; +y goes up."""
        s, ox, oy = self._transform(bounds)
        xy = np.asarray(xy, dtype=float)
        col = ox + (xy[..., 0] - bounds[0]) * s
        row = oy + (bounds[3] - xy[..., 1]) * s
        return np.stack([col, row], axis=-1)

    # ---- drawing ---------------------------------------------------------------------

    def draw(self, scene: RenderScene) -> np.ndarray:
        """Render ``scene``; returns a fresh ``(H, W, 3)`` uint8 array."""
        w, h = self.frame_size(scene.bounds)
        img = Image.new("RGB", (w, h), BACKGROUND)
        ctx = _Ctx(ImageDraw.Draw(img), self, scene, w, h)
        ctx.arena()
        ctx.obstacles()
        ctx.links()
        ctx.bearings()
        ctx.goals()
        ctx.robots()
        ctx.tags_and_anchors()
        ctx.estimates()
        if scene.title:
            ctx.draw.text((self.margin_px + 3, self.margin_px + 2), scene.title,
                          fill=TEXT_COLOR, font=self._font)
        return np.array(img, dtype=np.uint8)


class _Ctx:
    """Per-frame drawing helper (pixel transform bound to one scene and image)."""

    def __init__(self, draw: ImageDraw.ImageDraw, renderer: Renderer, scene: RenderScene,
                 w: int, h: int):
        self.draw, self.scene, self.w, self.h = draw, scene, w, h
        self.font = renderer._font
        self.bounds = scene.bounds
        self.renderer = renderer
        self.scale = renderer._transform(scene.bounds)[0]
        self.r_px = max(2.0, scene.robot_radius * self.scale)

    def px(self, xy: np.ndarray) -> np.ndarray:
        return self.renderer.world_to_pixel(self.bounds, xy)

    def segments(self, seg_world: np.ndarray, color: Color, width: int = 1) -> None:
        if len(seg_world) == 0:
            return
        seg = self.px(seg_world)
        pad = float(max(self.w, self.h))
        a, b = _clip_segments(seg[:, 0], seg[:, 1], -pad, self.w + pad, self.h + pad)
        for (x0, y0), (x1, y1) in zip(a.tolist(), b.tolist(), strict=True):
            self.draw.line([(x0, y0), (x1, y1)], fill=color, width=width)

    def polyline(self, pts_world: np.ndarray, color: Color, width: int = 1) -> None:
        pts = self.px(pts_world)
        if np.all(np.abs(pts) < _SAFE_PX):
            self.draw.line([tuple(p) for p in pts.tolist()], fill=color, width=width)
        else:
            self.segments(np.stack([pts_world[:-1], pts_world[1:]], axis=1), color, width)

    def disc(self, c: np.ndarray, r: float, **kw: object) -> None:
        x, y = float(c[0]), float(c[1])
        self.draw.ellipse([x - r, y - r, x + r, y + r], **kw)  # type: ignore[arg-type]

    def arena(self) -> None:
        xmin, ymin, xmax, ymax = self.bounds
        (x0, y0), (x1, y1) = self.px(np.array([[xmin, ymax], [xmax, ymin]])).tolist()
        self.draw.rectangle([x0, y0, x1, y1], outline=ARENA_OUTLINE, width=1)

    def obstacles(self) -> None:
        for poly in self.scene.obstacles:
            pts = self.px(poly)
            if not np.all(np.isfinite(pts)) or np.any(np.abs(pts) >= _SAFE_PX):
                continue
            if len(pts) == 2:
                self.draw.line([tuple(p) for p in pts.tolist()], fill=OBSTACLE_OUTLINE, width=3)
                continue
            self.draw.polygon([tuple(p) for p in pts.tolist()], fill=OBSTACLE_FILL,
                              outline=OBSTACLE_OUTLINE)

    def links(self) -> None:
        if self.scene.los_segments is not None:
            self.segments(self.scene.los_segments, LOS_COLOR, 1)
        if self.scene.nlos_segments is not None:
            self.segments(self.scene.nlos_segments, NLOS_COLOR, _NLOS_WIDTH)

    def bearings(self) -> None:
        seg, clutter = self.scene.bearing_segments, self.scene.bearing_is_clutter
        if clutter is None:
            self.segments(seg, BEARING_COLOR, 1)
            return
        self.segments(seg[~clutter], BEARING_COLOR, 1)
        self.segments(seg[clutter], CLUTTER_COLOR, 1)

    def goals(self) -> None:
        goals = self.scene.goals_xy
        if goals is None:
            return
        k = max(3.0, 0.5 * self.r_px)
        for i, (x, y) in enumerate(self.px(goals).tolist()):
            if np.isfinite(x) and np.isfinite(y) and abs(x) < _SAFE_PX and abs(y) < _SAFE_PX:
                col = _robot_color(i)
                self.draw.line([(x - k, y - k), (x + k, y + k)], fill=col, width=2)
                self.draw.line([(x - k, y + k), (x + k, y - k)], fill=col, width=2)

    def _finite_centres(self, xy: np.ndarray) -> list[tuple[int, np.ndarray]]:
        pts = self.px(xy)
        ok = np.all(np.isfinite(pts), axis=1) & np.all(np.abs(pts) < _SAFE_PX, axis=1)
        return [(int(i), pts[i]) for i in np.flatnonzero(ok)]

    def robots(self) -> None:
        r = self.r_px
        yaw, z = self.scene.robot_yaw, self.scene.robot_z
        zf = z[np.isfinite(z)]
        show_z = zf.size > 1 and float(np.ptp(zf)) > _Z_SPREAD_MIN
        for i, c in self._finite_centres(self.scene.robot_xy):
            self.disc(c, r, fill=_robot_color(i), outline=ROBOT_OUTLINE, width=1)
            if np.isfinite(yaw[i]):
                u = np.array([np.cos(yaw[i]), -np.sin(yaw[i])])  # image rows grow downwards
                a, b = c + 0.35 * r * u, c + r * u
                self.draw.line([tuple(a), tuple(b)], fill=HEADING_COLOR, width=2)
            if show_z and np.isfinite(z[i]):
                self.draw.text((c[0] + r + 2, c[1] - r - 8), f"z={z[i]:.1f}",
                               fill=TEXT_COLOR, font=self.font)

    def tags_and_anchors(self) -> None:
        for _, c in self._finite_centres(self.scene.tag_xy.reshape(-1, 2)):
            self.disc(c, _TAG_RADIUS_PX, fill=TAG_COLOR)
        k = _ANCHOR_SIZE_PX
        for _, (x, y) in self._finite_centres(self.scene.anchor_xy):
            tri = [(x, y - k), (x - 0.87 * k, y + 0.5 * k), (x + 0.87 * k, y + 0.5 * k)]
            self.draw.polygon(tri, fill=ANCHOR_FILL, outline=ANCHOR_OUTLINE)

    def estimates(self) -> None:
        est, yaw, cov = self.scene.est_xy, self.scene.est_yaw, self.scene.est_cov
        if est is None or len(est) == 0:
            return
        r = self.r_px
        for i, c in self._finite_centres(est):
            col = _robot_color(i)
            self.disc(c, r, outline=col, width=2)
            if yaw is not None and np.isfinite(yaw[i]):
                u = np.array([np.cos(yaw[i]), -np.sin(yaw[i])])
                self.draw.line([tuple(c), tuple(c + r * u)], fill=col, width=2)
            if cov is not None:
                pts = _ellipse_points(est[i], cov[i])
                if pts is not None:
                    self.polyline(pts, col, 1)


# --------------------------------------------------------------------------- saving


def _check_frame(frame: object, index: int | None = None) -> np.ndarray:
    arr = np.asarray(frame)
    where = "frame" if index is None else f"frames[{index}]"
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"{where}: got shape {arr.shape}, expected (H, W, 3)")
    if arr.dtype != np.uint8:
        raise ValueError(f"{where}: got dtype {arr.dtype}, expected uint8")
    return arr


def save_gif(frames: Sequence[np.ndarray], path: str | os.PathLike[str],
             fps: float = 10.0) -> Path:
    """Write an animated, looping GIF atomically; returns the final path.

    Frames must be ``(H, W, 3)`` uint8 of one shape.  Note that PIL merges a
    frame identical to its predecessor into it (summing the durations).
    """
    arrays = [_check_frame(f, k) for k, f in enumerate(frames)]
    if not arrays:
        raise ValueError("save_gif: frames is empty, expected at least one (H, W, 3) frame")
    for k, arr in enumerate(arrays):
        if arr.shape != arrays[0].shape:
            raise ValueError(f"frames[{k}]: got shape {arr.shape}, expected {arrays[0].shape} "
                             "like frames[0]")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"save_gif: fps must be a finite number > 0, got {fps!r}")
    duration = max(1, round(1000.0 / fps))
    images = [Image.fromarray(a) for a in arrays]

    def write(tmp: Path) -> None:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=duration, loop=0)

    return atomic_write(path, write)


def save_png(frame: np.ndarray, path: str | os.PathLike[str]) -> Path:
    """Write one ``(H, W, 3)`` uint8 frame as PNG atomically; returns the final path."""
    image = Image.fromarray(_check_frame(frame))
    return atomic_write(path, lambda tmp: image.save(tmp, format="PNG"))
