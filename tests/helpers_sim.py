"""Small recording helper shared by tracker and evaluation tests."""

import numpy as np

from amber_env import swarm_v0
from amber_env.scripted import scripted_actions
from amber_loc.data import Sequence


def record(scenario, steps=120, seed=0, **kw):
    env = swarm_v0.parallel_env(scenario, max_steps=steps, **kw)
    obs, _ = env.reset(seed=seed)
    u = env.unwrapped
    frames, truths = [u.measurements()], [u.ground_truth()]
    while env.agents:
        obs, *_ = env.step(scripted_actions(u.cfg, obs))
        frames.append(u.measurements())
        truths.append(u.ground_truth())
    return Sequence.from_frames(scenario, frames, truths, {"kind": "sim"})


def perturb_frame(frame, rng):
    """A frame with random NaN/inf/negative values, random validity and bogus sensor ids."""
    from dataclasses import replace
    r = frame.ranges
    value = r.value.copy()
    pick = rng.random(value.size)
    value[pick < 0.1] = np.nan
    value[(pick >= 0.1) & (pick < 0.15)] = np.inf
    value[(pick >= 0.15) & (pick < 0.2)] = -3.0
    valid = r.valid | (rng.random(value.size) < 0.3)
    rx = r.rx.copy()
    if rx.size:
        rx[rng.integers(0, rx.size)] = 10_000
    return replace(frame, ranges=replace(r, value=value, valid=valid, rx=rx))
