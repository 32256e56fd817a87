"""Turns the env's current state into a :class:`~amber_env.render.RenderScene` and a frame."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .camera_rays import bearing_segments
from .render import Renderer, RenderScene

if TYPE_CHECKING:
    from .swarm import SwarmEnv

__all__ = ["scene_of", "render_env_frame"]


def scene_of(env: SwarmEnv) -> RenderScene:
    """Truth, tags, anchors, obstacles, detections, NLOS links, goals and any estimate overlay."""
    state, frame, truth = env._state, env.measurements(), env.ground_truth()
    assert state is not None
    sensor_xy = np.concatenate([env.layout.anchor_positions[:, :2],
                                truth.tag_positions.reshape(-1, 3)[:, :2]])
    r = frame.ranges
    links = np.stack([sensor_xy[r.tx], sensor_xy[r.rx]], 1)
    nlos = r.valid & truth.range_nlos
    rays, clutter = bearing_segments(frame, truth, env.cfg.camera.max_range)
    overlay = env._overlay
    step = f"{env.cfg.task.name}  step {frame.step}  t={frame.time:.1f}s"
    return RenderScene(
        bounds=env.world.bounds, obstacles=list(env.world.boxes.corners()),
        robot_xy=state.position[:, :2], robot_yaw=state.yaw, robot_z=state.position[:, 2],
        robot_radius=env.cfg.robot.radius, tag_xy=truth.tag_positions[..., :2],
        anchor_xy=env.layout.anchor_positions[:, :2], bearing_segments=rays,
        bearing_is_clutter=clutter, nlos_segments=links[nlos],
        goals_xy=env.task.render_targets(state), est_xy=overlay.get("est_xy"),
        est_yaw=overlay.get("est_yaw"), est_cov=overlay.get("est_cov"), title=step)


def render_env_frame(env: SwarmEnv) -> np.ndarray | None:
    if env._renderer is None:
        env._renderer = Renderer(width=640)
    img = env._renderer.draw(scene_of(env))
    if env.render_mode == "human":
        _show(env, img)
        return None
    return img


def _show(env: SwarmEnv, img: np.ndarray) -> None:
    try:
        import matplotlib.pyplot as plt
    except ImportError as err:
        raise RuntimeError("render_mode='human' needs matplotlib (pip install matplotlib); "
                           "use render_mode='rgb_array' to get frames as arrays") from err
    if getattr(env, "_figure", None) is None:
        plt.ion()
        env._figure = plt.figure("swarm_v0")
        env._image = plt.imshow(img)
        plt.axis("off")
    else:
        env._image.set_data(img)
    plt.pause(1.0 / float(env.metadata["render_fps"]))
