"""``amber``: subcommands ``demo`` and ``bench env`` (later: tracker training and evaluation)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

__all__ = ["main", "build_parser"]


def _write_json(obj: dict, path: str | None) -> None:
    text = json.dumps(obj, indent=2)
    if path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(text + "\n")
        tmp.replace(p)
    print(text)


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import main as demo_main
    demo_main(scenario=args.scenario, steps=args.steps, num_robots=args.robots,
              out_dir=args.out, seed=args.seed, gif_every=args.gif_every)
    return 0


def _cmd_bench_env(args: argparse.Namespace) -> int:
    from amber_env.bench import run_env_bench
    robots = tuple(int(x) for x in args.robots.split(","))
    res = run_env_bench(robots=robots, seconds=args.seconds, repeats=args.repeats)
    _write_json(res, args.json)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="amber", description="AnyAmber Gym command line")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="run the main job: a swarm episode, sensor summary, GIF")
    d.add_argument("--scenario", default="cluttered_lab")
    d.add_argument("--steps", type=int, default=200)
    d.add_argument("--robots", type=int, default=None)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--out", default="out/demo")
    d.add_argument("--gif-every", type=int, default=2, help="keep every k-th frame in the GIF")
    d.set_defaults(func=_cmd_demo)
    b = sub.add_parser("bench", help="benchmarks (JSON out)")
    bsub = b.add_subparsers(dest="bench", required=True)
    be = bsub.add_parser("env", help="env agent-steps/s vs PettingZoo MPE simple_spread")
    be.add_argument("--json", default=None, help="write the results here too")
    be.add_argument("--robots", default="4,8,16")
    be.add_argument("--seconds", type=float, default=2.0, help="seconds per round")
    be.add_argument("--repeats", type=int, default=5, help="interleaved rounds (median)")
    be.set_defaults(func=_cmd_bench_env)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ValueError as err:
        print(f"amber: error: {err}", file=sys.stderr)
        return 2
