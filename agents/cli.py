"""The agents' subcommands of ``amber``: ``train``, ``evaluate`` and ``bench loop``.

:func:`add_agent_commands` registers them on ``amber``'s parser; heavy imports (SB3, torch)
happen only when a command runs.
"""

from __future__ import annotations

import argparse
from typing import Any

__all__ = ["add_agent_commands"]


def _split(text: str | None) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()] if text else []


def _write_json(obj: dict, path: str | None) -> None:
    from amber_env.atomic import write_json
    print(write_json(obj, path))


def _settings(env: dict[str, Any], items: list[str]) -> dict[str, Any]:
    """``--set`` items -> TrainConfig overrides; ``env.a.b=v`` sets one key inside the
    config's ``env`` mapping (the rest of it kept), other keys replace a field."""
    import copy

    from .specs import key_values
    out: dict[str, Any] = {}
    merged = copy.deepcopy(env)
    for key, value in key_values(items, "train --set (KEY=VALUE, e.g. learning_rate=1e-5 "
                                         "or env.task.collision_penalty=0.05)").items():
        value = _number(value)
        if not key.startswith("env."):
            out[key] = value
            continue
        *parents, leaf = key.split(".")[1:]
        node = merged
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ValueError(f"train --set {key}: env.{part} is not a mapping")
        node[leaf] = value
        out["env"] = merged
    return out


def _number(value: Any) -> Any:
    """YAML reads ``1e-5`` as a string (1.1 wants ``1.0e-5``): such strings as floats."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def _cmd_train(args: argparse.Namespace) -> int:
    from .config import load_train_config
    from .train import train
    overrides: dict[str, Any] = {}
    if args.seed is not None:
        overrides["seed"] = args.seed
    if args.timesteps is not None:
        overrides["total_timesteps"] = args.timesteps
    if args.save is not None:
        overrides["save_path"] = args.save
    cfg = load_train_config(args.config, **overrides)
    if args.set:
        cfg = load_train_config(args.config, **overrides, **_settings(cfg.env, args.set))
    res = train(cfg, verbose=0 if args.quiet else 1)
    last = res.curve[-1] if res.curve else {}
    print(f"saved {res.path} after {res.wall_s:.1f} s; last rollout: "
          + "  ".join(f"{k}={v:.4g}" for k, v in last.items()))
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from .evaluate import DEFAULT_POLICY, evaluate, parse_env_overrides, plot_results
    robots = [int(x) for x in _split(args.robots)] if args.robots else None
    res = evaluate(args.policy or DEFAULT_POLICY, _split(args.trackers), episodes=args.episodes,
                   robots=robots, scenario=args.scenario, seed=args.seed,
                   max_steps=args.max_steps, progress=not args.quiet,
                   env=parse_env_overrides(args.env or []), workers=args.workers,
                   lockstep=args.lockstep)
    if args.plots:
        plot_results(res, args.plots)
    _write_json(res, args.json)
    return 0


def _cmd_bench_loop(args: argparse.Namespace) -> int:
    from .bench import run_loop_bench
    res = run_loop_bench(robots=args.robots, tracker=args.tracker, seconds=args.seconds,
                         repeats=args.repeats, scenario=args.scenario, envs=args.envs)
    _write_json(res, args.json)
    return 0


def add_agent_commands(sub: Any, bench_sub: Any) -> None:
    """Add ``train`` and ``evaluate`` to ``sub`` and ``loop`` to the ``bench`` subparsers."""
    t = sub.add_parser("train", help="PPO, one policy shared by all robots (configs/train)")
    t.add_argument("--config", required=True, help="YAML path or a name in configs/train/")
    t.add_argument("--seed", type=int, default=None)
    t.add_argument("--timesteps", type=int, default=None, help="override total_timesteps")
    t.add_argument("--save", default=None, help="override save_path")
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field, repeatable (learning_rate=1e-5, "
                        "env.task.collision_penalty=0.05 sets one key inside env)")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=_cmd_train)
    e = sub.add_parser("evaluate", help="task success per tracker with 95%% CIs (JSON out)")
    e.add_argument("--policy", default=None,
                   help="SB3 zip, 'scripted' or 'scripted:escape=RAD' (default: the shipped "
                        "policy)")
    e.add_argument("--trackers", default="oracle,noisy-oracle,ekf,pgo")
    e.add_argument("--episodes", type=int, default=20)
    e.add_argument("--robots", default=None, help="comma list (default: 4)")
    e.add_argument("--scenario", default="cluttered_lab")
    e.add_argument("--seed", type=int, default=1000, help="episode i uses seed + i")
    e.add_argument("--max-steps", type=int, default=None)
    e.add_argument("--workers", type=int, default=1,
                   help="processes for the episodes (the same results; default 1)")
    e.add_argument("--lockstep", type=int, default=1,
                   help="episodes run side by side per process, trackers batched (equal up "
                        "to float rounding; default 1)")
    e.add_argument("--env", action="append", metavar="KEY=VALUE",
                   help="env config override by dotted path, repeatable "
                        "(e.g. task.feasible_turns=false)")
    e.add_argument("--json", default=None)
    e.add_argument("--plots", default=None, help="directory for success PNGs")
    e.add_argument("--quiet", action="store_true")
    e.set_defaults(func=_cmd_evaluate)
    bl = bench_sub.add_parser("loop", help="env + LocalizationWrapper steps/s vs the plain env")
    bl.add_argument("--json", default=None)
    bl.add_argument("--robots", type=int, default=8)
    bl.add_argument("--tracker", default="pgo")
    bl.add_argument("--scenario", default="cluttered_lab")
    bl.add_argument("--seconds", type=float, default=None,
                    help="timed rounds of this many seconds (default: whole episodes)")
    bl.add_argument("--repeats", type=int, default=3)
    bl.add_argument("--envs", type=int, default=1,
                    help="envs side by side, the wrapped ones' trackers batched (default 1)")
    bl.set_defaults(func=_cmd_bench_loop)
