"""A scripted formation in the cluttered lab, rendered to a GIF.

    python examples/scripted_formation.py --robots 5 --steps 300 --out out/formation.gif
"""

from __future__ import annotations

import argparse

from amber_env import swarm_v0
from amber_env.render import save_gif
from amber_env.scripted import scripted_actions


def main(robots: int = 5, steps: int = 300, out: str = "out/formation.gif",
         seed: int = 0) -> float:
    """Returns the final mean formation error (m)."""
    env = swarm_v0.parallel_env("cluttered_lab", num_robots=robots, max_steps=steps,
                                render_mode="rgb_array")
    obs, _ = env.reset(seed=seed)
    frames, err = [env.render()], float("nan")
    while env.agents:
        obs, _, _, _, infos = env.step(scripted_actions(env.unwrapped.cfg, obs))
        err = next(iter(infos.values()))["formation_error"]
        frames.append(env.render())
    save_gif(frames, out)
    print(f"final formation error {err:.2f} m; wrote {out}")
    return err


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--robots", type=int, default=5)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--out", default="out/formation.gif")
    main(**vars(p.parse_args()))
