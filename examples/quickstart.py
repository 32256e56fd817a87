"""Quick start: step a swarm with random actions and look at what the robots sensed.

    python examples/quickstart.py --robots 8 --steps 50
"""

from __future__ import annotations

import argparse

import numpy as np

from amber_env import swarm_v0


def main(robots: int = 8, steps: int = 50, seed: int = 0) -> dict[str, float]:
    env = swarm_v0.parallel_env("open_field", num_robots=robots, max_steps=steps)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    n_ranges = n_bearings = 0
    while env.agents:
        env.step({a: rng.uniform(-1, 1, 2) for a in env.agents})
        frame = env.unwrapped.measurements()
        n_ranges += int(frame.ranges.valid.sum())
        n_bearings += int(frame.bearings.valid.sum())
    out = {"ranges_per_step": n_ranges / steps, "bearings_per_step": n_bearings / steps}
    print(f"{robots} robots, {steps} steps: {out['ranges_per_step']:.1f} UWB ranges and "
          f"{out['bearings_per_step']:.1f} anonymous bearings per step")
    return out


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--robots", type=int, default=8)
    p.add_argument("--steps", type=int, default=50)
    main(**vars(p.parse_args()))
