"""``amber``: ``demo``, ``bench env``, ``bench pgo``, ``data generate``, ``eval``."""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from amber_env.atomic import write_json

__all__ = ["main", "build_parser"]


def _write_json(obj: dict, path: str | None) -> None:
    print(write_json(obj, path))


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import main as demo_main
    demo_main(scenario=args.scenario, steps=args.steps, num_robots=args.robots,
              out_dir=args.out, seed=args.seed, gif_every=args.gif_every,
              tracker=args.tracker, policy=args.policy)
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


def _prior_noise(text: str | None):
    """'0.2,2' -> PriorNoise(0.2 m, 2 deg, the bench's AR(1) correlation); None: the bench's."""
    from amber_loc.matching.data import BENCH_NOISE, PriorNoise
    if text is None:
        return BENCH_NOISE
    parts = _split(text)
    try:
        pos, deg = (float(x) for x in parts)
    except ValueError:
        raise ValueError(f"--prior-noise={text!r} is not allowed; allowed: 'POS_M,YAW_DEG', "
                         f"e.g. '0.1,1' (the default)") from None
    return PriorNoise(pos, float(math.radians(deg)), BENCH_NOISE.corr)


def _cmd_bench_matching(args: argparse.Namespace) -> int:
    from amber_loc.matching.bench import BENCH_SEEDS, METHODS, run_matching_bench
    methods = _split(args.methods) or list(METHODS)
    robots = [int(x) for x in _split(args.robots)] or [4, 8, 12, 16]
    res = run_matching_bench(methods=methods, robots=robots, checkpoint=args.checkpoint,
                             quick=args.quick, extras=not args.no_extras,
                             noise=_prior_noise(args.prior_noise),
                             seeds=[int(x) for x in _split(args.seeds)] or BENCH_SEEDS)
    _write_json(res, args.json)
    return 0


def _cmd_bench_tracker(args: argparse.Namespace) -> int:
    from amber_loc.bench_tracker import run_tracker_bench
    robots = tuple(int(x) for x in args.robots.split(","))
    res = run_tracker_bench(robots=robots, frames=args.frames, checkpoint=args.checkpoint)
    _write_json(res, args.json)
    return 0


def _cmd_pretrain(args: argparse.Namespace) -> int:
    from amber_loc.train.pretrain import PretrainConfig, pretrain
    budgets = {"range_minutes": args.range_minutes, "egat_minutes": args.egat_minutes}
    cfg = PretrainConfig(**{k: v for k, v in budgets.items() if v is not None})
    t0 = time.perf_counter()
    ckpt = pretrain(args.corpus, args.out, args.seed, cfg, resume=not args.no_resume)
    info = ckpt["train_info"]
    print(f"wrote {args.out} in {time.perf_counter() - t0:.0f} s (this call); chunks "
          f"{info.get('chunks')}, elapsed {info.get('elapsed_s')}")
    return 0


def _finetune_sequences(args: argparse.Namespace):
    """(fine-tuning sequence, name) of ``--scene``, ``--real`` or ``--env``."""
    if sum(map(bool, (args.scene, args.real, args.env))) != 1:
        raise ValueError("give exactly one of --scene NAME, --real SPEC or --env SCENARIO")
    if args.env:
        from amber_loc.data.env_episode import env_episode
        seq = env_episode(args.env, args.robots, args.env_seed, args.frames)
        return seq, seq.name
    if args.scene:
        from amber_loc.data.scenes import simulate
        return simulate(args.scene, "finetune"), args.scene
    from amber_loc.suite import real_cases
    case = real_cases(args.real)[0]
    return case.finetune, case.name


def _cmd_finetune(args: argparse.Namespace) -> int:
    from amber_loc.model import AnyAmberModel
    from amber_loc.suite import calibrate
    from amber_loc.suite_anyamber import AnyAmberMethods
    from amber_loc.train.finetune import FinetuneConfig, finetune
    seq, name = _finetune_sequences(args)
    model = AnyAmberModel() if args.scratch else AnyAmberModel.from_checkpoint(args.checkpoint)
    cfg = FinetuneConfig(rounds=args.rounds, epochs=args.epochs, seed=args.seed,
                         pair_offsets=bool(args.pair_offsets))
    info = finetune(model, seq, AnyAmberMethods.options({}, calibrate(seq).bias), cfg)
    model.save(args.out, case=name, scratch=bool(args.scratch))
    print(f"fine-tuned on {name} ({len(seq)} frames) in {info['seconds']:.0f} s -> {args.out}")
    return 0


def _cmd_experiment_curve(args: argparse.Namespace) -> int:
    from amber_loc.experiments import finetune_curve
    from amber_loc.train.finetune import FinetuneConfig
    rows = finetune_curve(_split(args.scenes), [int(c) for c in _split(args.counts)],
                          test_frames=args.max_frames, pretrained=args.checkpoint,
                          config=FinetuneConfig(rounds=args.rounds, epochs=args.epochs),
                          rpgo_prior=args.rpgo_prior)
    _write_json({"results": rows}, args.json)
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
        cases.append(scene_case(name, frames=args.max_frames, bias_seed=args.bias_seed))
    for spec in args.real or []:
        print(f"loading {spec}")
        cases.extend(real_cases(spec, max_frames=args.max_frames))
    from amber_loc.suite_anyamber import AnyAmberMethods
    anyamber = AnyAmberMethods(checkpoint=args.checkpoint, save_dir=args.save_finetuned,
                               range_mode=args.range_mode, association=args.association)
    rows = run_suite(cases, _split(args.methods), plot_dir=Path(args.plots) if args.plots
                     else None, anyamber=anyamber)
    print(markdown_table(rows))
    if args.json:
        write_json(rows, args.json)
        print(f"wrote {args.json}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="amber", description="AnyAmber Gym command line")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="run the main job: a swarm episode, sensor summary, GIF")
    d.add_argument("--scenario", default="anchored_lab")
    d.add_argument("--steps", type=int, default=200)
    d.add_argument("--robots", type=int, default=None)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--out", default="out/demo")
    d.add_argument("--gif-every", type=int, default=2, help="keep every k-th frame in the GIF")
    d.add_argument("--tracker", default="anyamber:range_mode=raw",
                   help="tracker in the loop: oracle, noisy-oracle, ekf, pgo, anyamber, with "
                        "options as name:key=value (as amber evaluate)")
    d.add_argument("--policy", default=None, help="SB3 zip (default: the shipped policy)")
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
    bm = bsub.add_parser("matching", help="bearing association P/R/F1 + ms/frame (Table X)")
    bm.add_argument("--json", default=None)
    bm.add_argument("--quick", action="store_true", help="short sequences, 8 and 16 robots")
    bm.add_argument("--checkpoint", default=None,
                    help="every network method's weights (default: the shipped matching.pt, "
                         "matching_small.pt under +track)")
    bm.add_argument("--methods", default=None, help="comma list (default: every method)")
    bm.add_argument("--robots", default=None, help="comma list (default: 4,8,12,16)")
    bm.add_argument("--no-extras", action="store_true",
                    help="skip the Sinkhorn sweep and the tight-prior rows")
    bm.add_argument("--prior-noise", default=None, metavar="POS_M,YAW_DEG",
                    help="every method's prior noise (default: 0.1,1)")
    bm.add_argument("--seeds", default=None,
                    help="comma list of the simulated scenes' seeds (default: 910001,910002)")
    bm.set_defaults(func=_cmd_bench_matching)
    bt = bsub.add_parser("tracker", help="AnyAmber ms per module and frame (Table IV)")
    bt.add_argument("--json", default=None)
    bt.add_argument("--robots", default="4,8,12,16")
    bt.add_argument("--frames", type=int, default=40)
    bt.add_argument("--checkpoint", default=None, help="default: the shipped pretrained one")
    bt.set_defaults(func=_cmd_bench_tracker)
    pt = sub.add_parser("pretrain", help="pretrain the range filter and EGAT on a corpus")
    pt.add_argument("--corpus", required=True, help="a corpus from `amber data generate`")
    pt.add_argument("--out", required=True)
    pt.add_argument("--seed", type=int, default=0)
    pt.add_argument("--range-minutes", type=float, default=None)
    pt.add_argument("--egat-minutes", type=float, default=None)
    pt.add_argument("--no-resume", action="store_true")
    pt.set_defaults(func=_cmd_pretrain)
    ft = sub.add_parser("finetune", help="fine-tune AnyAmber on ONE trajectory")
    ft.add_argument("--scene", default=None, help="a scene of configs/scenes (its finetune split)")
    ft.add_argument("--real", default=None, help="KIND=DIR, DIR or KIND: its first part")
    ft.add_argument("--env", default=None,
                    help="an amber_env scenario: one scripted episode of it (in-loop deployment)")
    ft.add_argument("--robots", type=int, default=4, help="with --env: robot count")
    ft.add_argument("--env-seed", type=int, default=7001,
                    help="with --env: the episode's seed (keep it off the evaluation's seeds)")
    ft.add_argument("--frames", type=int, default=None,
                    help="with --env: steps (default: the scenario's max_steps)")
    ft.add_argument("--checkpoint", default=None, help="start from (default: shipped pretrained)")
    ft.add_argument("--scratch", action="store_true", help="start from random weights")
    ft.add_argument("--out", required=True)
    ft.add_argument("--rounds", type=int, default=2)
    ft.add_argument("--epochs", type=int, default=4)
    ft.add_argument("--seed", type=int, default=0)
    ft.add_argument("--pair-offsets", action="store_true",
                    help="fit per-pair range offsets on the trajectory; the checkpoint keeps them "
                         "(for radios that persist: real recordings, scenes with uwb.bias_seed)")
    ft.set_defaults(func=_cmd_finetune)
    xp = sub.add_parser("experiment", help="paper-figure experiments (JSON out)")
    xsub = xp.add_subparsers(dest="experiment", required=True)
    xc = xsub.add_parser("finetune-curve", help="RMSE vs fine-tuning trajectories (Fig. 2)")
    xc.add_argument("--scenes", default="lab-los")
    xc.add_argument("--counts", default="1,2,3,4,5")
    xc.add_argument("--max-frames", type=int, default=300, help="test frames")
    xc.add_argument("--checkpoint", default=None, help="pretrained (default: shipped)")
    xc.add_argument("--rounds", type=int, default=2)
    xc.add_argument("--epochs", type=int, default=4)
    xc.add_argument("--rpgo-prior", default=None, choices=("map-fused", "egat", "fused"),
                    help="AnyAmberOptions.rpgo_prior (default: the tracker's, map-fused)")
    xc.add_argument("--json", default=None)
    xc.set_defaults(func=_cmd_experiment_curve)
    xr = xsub.add_parser("robots", help="EGAT trained on 3/6/9/12/3-12 robots, tested on 3-16 "
                         "(Fig. 8); options: python -m amber_loc.experiment_robots --help",
                         add_help=False)
    xr.add_argument("rest", nargs=argparse.REMAINDER)  # main() hands these to its own parser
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
    ev.add_argument("--checkpoint", default=None,
                    help="run this AnyAmber checkpoint as method 'anyamber' (no fine-tuning)")
    ev.add_argument("--range-mode", default="raw", choices=("filtered", "raw"),
                    help="AnyAmber: the GRU's ranges, or raw ranges vetted by the GRU")
    ev.add_argument("--association", default="nearest",
                    help="AnyAmber's bearing association at test time (a matcher id, e.g. "
                         "tgnn-compact-win3; its network is then fine-tuned with the rest)")
    ev.add_argument("--bias-seed", type=int, default=None,
                    help="scenes: both trajectories share one draw of per-pair UWB biases "
                         "(uwb.bias_seed, one deployment's radios); default: one draw each")
    ev.add_argument("--save-finetuned", default=None,
                    help="directory for the models fine-tuned by the anyamber methods")
    ev.set_defaults(func=_cmd_eval)
    from agents.cli import add_agent_commands  # train, evaluate, bench loop
    add_agent_commands(sub, bsub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:2] == ["experiment", "robots"]:  # its own parser takes every further option
        from amber_loc.experiment_robots import cli
        return cli(argv[2:])
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ValueError as err:
        print(f"amber: error: {err}", file=sys.stderr)
        return 2
