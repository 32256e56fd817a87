"""Property tests for amber_env.render (PIL top-down renderer and frame writers)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from amber_env import render
from amber_env.render import ROBOT_PALETTE as PALETTE
from amber_env.render import Renderer, RenderScene

# bounds (0, 0, 20, 10) at width 640, margin 10 -> 31 px per metre, frame 640 x 330
BOUNDS = (0.0, 0.0, 20.0, 10.0)
PX_PER_M = 31.0


def pixel(frame: np.ndarray, x: float, y: float) -> tuple[int, ...]:
    """Colour at world (x, y), computed independently of Renderer.world_to_pixel."""
    col = round(10 + x * PX_PER_M)
    row = round(10 + (BOUNDS[3] - y) * PX_PER_M)
    return tuple(int(v) for v in frame[row, col])


def make_scene(n: int = 3, **overrides: object) -> RenderScene:
    xs = np.linspace(2.0, 18.0, max(n, 1))[:n]
    robot_xy = np.stack([xs, np.full(n, 2.0)], axis=1)
    fields: dict[str, object] = dict(
        bounds=BOUNDS,
        obstacles=[],
        robot_xy=robot_xy,
        robot_yaw=np.zeros(n),
        robot_z=np.zeros(n),
        robot_radius=0.3,
        # tags off the centre so the centre pixel shows the robot's own colour
        tag_xy=robot_xy[:, None, :] + np.array([[[-0.2, 0.0]]]),
        anchor_xy=np.zeros((0, 2)),
        bearing_segments=np.zeros((0, 2, 2)),
    )
    fields.update(overrides)
    return RenderScene(**fields)  # type: ignore[arg-type]


def colour_mask(frame: np.ndarray, colour: tuple[int, int, int]) -> np.ndarray:
    return np.all(frame == np.array(colour, dtype=np.uint8), axis=-1)


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    return Renderer(width=640)


# --------------------------------------------------------------------------- frames


def test_shape_dtype_and_aspect(renderer: Renderer) -> None:
    frame = renderer.draw(make_scene())
    assert frame.shape == (330, 640, 3) and frame.dtype == np.uint8
    fixed = Renderer(width=200, height=150, margin_px=5).draw(make_scene())
    assert fixed.shape == (150, 200, 3) and fixed.dtype == np.uint8


def test_robot_centre_has_palette_colour_and_palette_cycles(renderer: Renderer) -> None:
    n = len(PALETTE) + 2
    xy = np.stack([1.0 + 1.5 * np.arange(n) % 18.0, 1.0 + np.arange(n) // 12 * 3.0], axis=1)
    scene = make_scene(n, robot_xy=xy, tag_xy=np.zeros((n, 0, 2)),
                       robot_yaw=np.linspace(-3.0, 3.0, n))
    frame = renderer.draw(scene)
    for i, (x, y) in enumerate(xy):
        assert pixel(frame, x, y) == PALETTE[i % len(PALETTE)], i
    assert len(set(PALETTE)) == len(PALETTE)


def test_world_to_pixel_flips_y(renderer: Renderer) -> None:
    top, bottom = renderer.world_to_pixel(BOUNDS, np.array([[0.0, 10.0], [0.0, 0.0]]))
    assert top[1] < bottom[1]
    assert np.allclose(top, [10.0, 10.0]) and np.allclose(bottom, [10.0, 320.0])


def test_high_y_robot_is_near_the_top(renderer: Renderer) -> None:
    xy = np.array([[5.0, 9.0], [15.0, 1.0]])
    frame = renderer.draw(make_scene(2, robot_xy=xy, tag_xy=np.zeros((2, 0, 2))))
    half = frame.shape[0] // 2
    rows0 = np.nonzero(colour_mask(frame, PALETTE[0]))[0]
    rows1 = np.nonzero(colour_mask(frame, PALETTE[1]))[0]
    assert rows0.size and rows1.size
    assert rows0.max() < half < rows1.min()


def test_obstacle_centre_is_grey(renderer: Renderer) -> None:
    box = np.array([[8.0, 5.0], [12.0, 5.0], [12.0, 8.0], [8.0, 8.0]])
    frame = renderer.draw(make_scene(obstacles=[box]))
    assert pixel(frame, 10.0, 6.5) == render.OBSTACLE_FILL
    assert pixel(frame, 10.0, 4.0) == render.BACKGROUND


@pytest.mark.parametrize("nlos", [None, np.zeros((0, 2, 2)), np.array([[[1.0, 8.0], [19.0, 6.0]]])])
def test_nlos_colour_appears_iff_links(renderer: Renderer, nlos: np.ndarray | None) -> None:
    los = np.array([[[1.0, 9.0], [19.0, 9.0]]])
    frame = renderer.draw(make_scene(nlos_segments=nlos, los_segments=los))
    has_nlos = nlos is not None and len(nlos) > 0
    assert colour_mask(frame, render.NLOS_COLOR).any() == has_nlos
    assert colour_mask(frame, render.LOS_COLOR).any()


def test_clutter_rays_use_their_own_colour(renderer: Renderer) -> None:
    rays = np.array([[[1.0, 5.0], [9.0, 9.0]], [[11.0, 5.0], [19.0, 9.0]]])
    clean = renderer.draw(make_scene(bearing_segments=rays))
    mixed = renderer.draw(make_scene(bearing_segments=rays,
                                     bearing_is_clutter=np.array([False, True])))
    assert colour_mask(clean, render.BEARING_COLOR).any()
    assert not colour_mask(clean, render.CLUTTER_COLOR).any()
    assert colour_mask(mixed, render.BEARING_COLOR).any()
    assert colour_mask(mixed, render.CLUTTER_COLOR).any()


# --------------------------------------------------------------------------- estimates


def _rotated_cov(angle: float, sig_major: float, sig_minor: float) -> tuple[np.ndarray, np.ndarray]:
    major = np.array([np.cos(angle), np.sin(angle)])
    minor = np.array([-major[1], major[0]])
    rot = np.stack([major, minor], axis=1)
    return rot @ np.diag([sig_major**2, sig_minor**2]) @ rot.T, major


def _near(frame: np.ndarray, point: np.ndarray, colour: tuple[int, int, int],
          radius_px: int = 2) -> bool:
    x, y = float(point[0]), float(point[1])
    col = round(10 + x * PX_PER_M)
    row = round(10 + (BOUNDS[3] - y) * PX_PER_M)
    win = frame[row - radius_px: row + radius_px + 1, col - radius_px: col + radius_px + 1]
    return bool(colour_mask(win, colour).any())


def test_covariance_ellipse_at_2_45_sigma(renderer: Renderer) -> None:
    cov, major = _rotated_cov(np.deg2rad(30.0), 1.0, 0.3)
    est = np.array([[10.0, 5.0]])
    scene = make_scene(1, robot_xy=np.array([[2.0, 9.0]]), tag_xy=np.zeros((1, 0, 2)),
                       est_xy=est, est_yaw=np.zeros(1), est_cov=cov[None])
    frame = renderer.draw(scene)
    colour = PALETTE[0]
    k = np.sqrt(5.991)
    for sign in (1.0, -1.0):
        on = est[0] + sign * k * major
        inside = est[0] + sign * 0.6 * k * major
        outside = est[0] + sign * 1.3 * k * major
        assert _near(frame, on, colour), sign
        assert not _near(frame, inside, colour), sign
        assert not _near(frame, outside, colour), sign
    no_cov = renderer.draw(make_scene(1, robot_xy=np.array([[2.0, 9.0]]),
                                      tag_xy=np.zeros((1, 0, 2)), est_xy=est))
    assert not _near(no_cov, est[0] + k * major, colour)


@pytest.mark.parametrize("bad", [
    np.full((2, 2), np.nan),
    np.array([[1.0, np.inf], [np.inf, 1.0]]),
    np.zeros((2, 2)),
    np.diag([1.0, -1.0]),
    np.array([[1.0, 1.0], [1.0, 1.0]]),  # singular: a line, not an ellipse
    np.array([[1.0, 0.5], [-0.5, 1.0]]),  # not symmetric
])
def test_unusable_covariance_is_skipped(renderer: Renderer, bad: np.ndarray) -> None:
    est = np.array([[10.0, 5.0]])
    kwargs = dict(robot_xy=np.array([[2.0, 9.0]]), tag_xy=np.zeros((1, 0, 2)), est_xy=est)
    frame = renderer.draw(make_scene(1, est_cov=bad[None], **kwargs))
    assert _near(frame, np.array([10.0, 5.3]), PALETTE[0], radius_px=1)  # hollow circle rim
    assert np.array_equal(frame, renderer.draw(make_scene(1, **kwargs)))


def test_huge_covariance_does_not_crash(renderer: Renderer) -> None:
    scene = make_scene(1, est_xy=np.array([[10.0, 5.0]]), est_cov=(np.eye(2) * 1e14)[None])
    assert renderer.draw(scene).shape == (330, 640, 3)


def test_empty_scene_and_empty_estimates(renderer: Renderer) -> None:
    empty = make_scene(0, tag_xy=[], anchor_xy=[], bearing_segments=[],
                       bearing_is_clutter=[], nlos_segments=[], los_segments=[],
                       goals_xy=np.zeros((0, 2)), est_xy=[], est_yaw=[],
                       est_cov=np.zeros((0, 2, 2)), title="empty")
    frame = renderer.draw(empty)
    assert frame.shape == (330, 640, 3)
    no_est = make_scene(3, est_xy=np.zeros((0, 2)), anchor_xy=np.array([[1.0, 1.0]]))
    assert colour_mask(renderer.draw(no_est), render.ANCHOR_FILL).any()


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(("field", "value", "given"), [
    ("robot_xy", np.zeros((3, 3)), "(3, 3)"),
    ("robot_yaw", np.zeros(4), "(4,)"),
    ("robot_z", np.zeros((3, 1)), "(3, 1)"),
    ("tag_xy", np.zeros((3, 2)), "(3, 2)"),
    ("anchor_xy", np.zeros((2, 3)), "(2, 3)"),
    ("bearing_segments", np.zeros((5, 2)), "(5, 2)"),
    ("bearing_is_clutter", np.zeros(7, dtype=bool), "(7,)"),
    ("nlos_segments", np.zeros((2, 3, 2)), "(2, 3, 2)"),
    ("los_segments", np.zeros((2, 2)), "(2, 2)"),
    ("goals_xy", np.zeros((2, 2)), "(2, 2)"),
    ("est_xy", np.zeros((3, 3)), "(3, 3)"),
    ("est_yaw", np.zeros(2), "(2,)"),
    ("est_cov", np.zeros((3, 2)), "(3, 2)"),
])
def test_bad_shape_names_field_given_and_expected(field: str, value: np.ndarray,
                                                  given: str) -> None:
    extra: dict[str, object] = {field: value}
    if field in ("est_yaw", "est_cov"):
        extra["est_xy"] = np.zeros((3, 2))
    with pytest.raises(ValueError, match="expected") as info:
        make_scene(3, **extra)
    message = str(info.value)
    assert field in message and given in message


def test_bad_obstacle_bounds_and_radius_raise() -> None:
    with pytest.raises(ValueError, match=r"obstacles\[1\].*\(4, 3\)"):
        make_scene(obstacles=[np.zeros((4, 2)), np.zeros((4, 3))])
    with pytest.raises(ValueError, match="bounds"):
        make_scene(bounds=(0.0, 0.0, -1.0, 1.0))
    with pytest.raises(ValueError, match="robot_radius"):
        make_scene(robot_radius=float("nan"))


def _frames(k: int) -> list[np.ndarray]:
    frames = []
    for i in range(k):
        f = np.zeros((20, 30, 3), dtype=np.uint8)
        f[:, : 5 * (i + 1)] = (200, 40 * i, 10)
        frames.append(f)
    return frames


def test_save_gif_round_trip_atomic(tmp_path: Path) -> None:
    target = tmp_path / "nested" / "dir" / "anim.gif"
    out = render.save_gif(_frames(4), target, fps=5.0)
    assert out == target and target.is_file()
    with Image.open(target) as im:
        assert im.format == "GIF" and getattr(im, "n_frames", 1) == 4 and im.size == (30, 20)
        assert im.info.get("duration") == 200 and im.info.get("loop") == 0
    assert sorted(p.name for p in target.parent.iterdir()) == ["anim.gif"]


def test_save_gif_rejects_bad_input(tmp_path: Path) -> None:
    target = tmp_path / "bad.gif"
    with pytest.raises(ValueError, match="empty"):
        render.save_gif([], target)
    frames = [*_frames(2), np.zeros((21, 30, 3), dtype=np.uint8)]
    with pytest.raises(ValueError, match=r"frames\[2\].*\(21, 30, 3\)"):
        render.save_gif(frames, target)
    with pytest.raises(ValueError, match="uint8"):
        render.save_gif([np.zeros((4, 4, 3))], target)
    assert list(tmp_path.iterdir()) == []


def test_failed_write_leaves_no_temp_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*args: object, **kwargs: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(Image.Image, "save", boom)
    with pytest.raises(OSError, match="disk full"):
        render.save_gif(_frames(2), tmp_path / "x.gif")
    with pytest.raises(OSError, match="disk full"):
        render.save_png(_frames(1)[0], tmp_path / "x.png")
    assert list(tmp_path.iterdir()) == []


def test_save_png_round_trip(tmp_path: Path, renderer: Renderer) -> None:
    frame = renderer.draw(make_scene(title="png"))
    target = tmp_path / "sub" / "frame.png"
    assert render.save_png(frame, str(target)) == target
    with Image.open(target) as im:
        assert np.array_equal(np.asarray(im.convert("RGB")), frame)
    assert sorted(p.name for p in target.parent.iterdir()) == ["frame.png"]
