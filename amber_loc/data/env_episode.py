"""One fine-tuning trajectory recorded in a task scenario of the env (the deployment itself).

The paper fine-tunes the pretrained network on ONE trajectory of the deployment it will run in.
For localization in the loop that deployment is an ``amber_env`` scenario (``cluttered_lab``,
...) with its task, not a scene of ``configs/scenes``: :func:`env_episode` runs the scenario's
env with ``robots`` robots under the scripted controller (:mod:`amber_env.scripted`, acting on
the env's own ground-truth observations, so the motion is the task's: a formation following its
leader, robots driving to their goals) and records every step's measurements with the
simulator's truth as a :class:`~amber_loc.data.sequence.Sequence`, the input of
:func:`amber_loc.train.finetune.finetune`.

Pick a ``seed`` the evaluation never uses (``amber evaluate`` draws episode seeds from its
``--seed``, 1000 by default, upwards; the range-bias calibration from ``CALIBRATION_SEED``).
"""

from __future__ import annotations

from typing import Any

from amber_env import swarm_v0
from amber_env.checked import check_int
from amber_env.scripted import scripted_actions

from .sequence import Sequence

__all__ = ["env_episode"]


def env_episode(scenario: str, robots: int, seed: int, frames: int | None = None,
                **env_kwargs: Any) -> Sequence:
    """``frames`` steps (default: the scenario's ``max_steps``) of ``scenario`` with ``robots``
    robots driven by the scripted controller on ground truth, seeded by ``seed``; extra
    keyword arguments go to ``swarm_v0.parallel_env``."""
    check_int("robots", robots, 1)
    check_int("seed", seed, 0)
    check_int("frames", frames, 2, optional=True, what="None: the scenario's max_steps")
    env = swarm_v0.parallel_env(scenario, num_robots=robots, **env_kwargs)
    if frames is not None and frames > env.cfg.max_steps:
        raise ValueError(f"env_episode: frames={frames} exceeds the scenario's max_steps="
                         f"{env.cfg.max_steps}; pass max_steps={frames} or fewer frames")
    obs, _ = env.reset(seed=seed)
    n = env.cfg.max_steps if frames is None else frames
    measured, truths = [env.measurements()], [env.ground_truth()]
    while len(measured) < n and env.agents:
        obs, *_ = env.step(scripted_actions(env.cfg, obs))
        measured.append(env.measurements())
        truths.append(env.ground_truth())
    meta = {"kind": "env", "scenario": scenario, "robots": robots, "seed": seed,
            "frames": len(measured), "controller": "scripted", "env_kwargs": env_kwargs}
    return Sequence.from_frames(f"{scenario}-{robots}/{seed}", measured, truths, meta)
