"""Run the baseline trackers on one test scene and print their RMSE beside the Cramer-Rao bound.

    python examples/track_scene.py --scene lab-los --frames 200
"""

from __future__ import annotations

import argparse

from amber_loc.evaluate import markdown_table
from amber_loc.suite import run_suite, scene_case


def main(scene: str = "square", frames: int = 200, methods: str = "oracle,ekf,pgo") -> list:
    """Returns the result rows (scene, method, rmse_m, crlb_m, frames, ...)."""
    rows = run_suite([scene_case(scene, frames=frames)], methods.split(","), log=lambda s: None)
    print(markdown_table(rows))
    return rows


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--scene", default="square")
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--methods", default="oracle,ekf,pgo")
    main(**vars(p.parse_args()))
