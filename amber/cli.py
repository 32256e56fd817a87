"""``amber``: ``demo``, ``bench env``, ``bench pgo``, ``data generate``, ``eval``."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from amber_env.atomic import atomic_write_text

__all__ = ["main", "build_parser"]


def _write_json(obj: dict, path: str | None) -> None:
    text = json.dumps(obj, indent=2)
    if path:
        atomic_write_text(path, text + "\n")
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


def _cmd_bench_pgo(args: argparse.Namespace) -> int:
    from amber_loc.pgo.bench import run_pgo_bench
    robots = tuple(int(x) for x in args.robots.split(","))
    batches = tuple(int(x) for x in args.batches.split(","))
    res = run_pgo_bench(robots=robots, batches=batches, iterations=args.iterations,
                        repeats=args.repeats)
    _write_json(res, args.json)
    return 0


def _cmd_data_generate(args: argparse.Namespace) -> int:
    from amber_loc.data.corpus import corpus_main
    manifest = corpus_main(args.config, args.out, workers=args.workers)
    print(f"wrote {manifest}")
    return 0


def _split(text: str | None) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()] if text else []


def _cmd_eval(args: argparse.Namespace) -> int:
    from amber_loc.data.scenes import list_scenes
    from amber_loc.evaluate import markdown_table
    from amber_loc.suite import real_cases, run_suite, scene_case, write_json
    scenes = list_scenes() if args.scenarios == "all" else _split(args.scenarios)
    cases = []
    for name in scenes:
        print(f"simulating {name}")
        cases.append(scene_case(name, frames=args.max_frames))
    for spec in args.real or []:
        print(f"loading {spec}")
        cases.extend(real_cases(spec, max_frames=args.max_frames))
    rows = run_suite(cases, _split(args.methods), plot_dir=Path(args.plots) if args.plots
                     else None)
    print(markdown_table(rows))
    if args.json:
        write_json(rows, args.json)
        print(f"wrote {args.json}")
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
    bp = bsub.add_parser("pgo", help="batched LM PGO ms/solve vs scipy least_squares")
    bp.add_argument("--json", default=None)
    bp.add_argument("--robots", default="4,8,12,16")
    bp.add_argument("--batches", default="1,64")
    bp.add_argument("--iterations", type=int, default=10)
    bp.add_argument("--repeats", type=int, default=5)
    bp.set_defaults(func=_cmd_bench_pgo)
    data = sub.add_parser("data", help="datasets")
    dsub = data.add_subparsers(dest="data", required=True)
    dg = dsub.add_parser("generate", help="write the pretraining corpus (deterministic shards)")
    dg.add_argument("--config", default="configs/data/pretrain.yaml")
    dg.add_argument("--out", required=True)
    dg.add_argument("--workers", type=int, default=2)
    dg.set_defaults(func=_cmd_data_generate)
    ev = sub.add_parser("eval", help="RMSE table of trackers on scenes and real recordings")
    ev.add_argument("--scenarios", default="all", help="comma list of scene names, or 'all'")
    ev.add_argument("--methods", default="oracle,ekf,pgo")
    ev.add_argument("--real", action="append", help="KIND=DIR, DIR or KIND (repeatable)")
    ev.add_argument("--json", default=None)
    ev.add_argument("--plots", default=None, help="directory for trajectory/error PNGs")
    ev.add_argument("--max-frames", type=int, default=None, help="cap test frames per case")
    ev.set_defaults(func=_cmd_eval)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ValueError as err:
        print(f"amber: error: {err}", file=sys.stderr)
        return 2
