"""Generalisation across robot counts: the paper's Fig. 8 counterpart for the EGAT network.

The paper trains models on 3, 6, 9, 12 and 3-12 robots and tests them on 3-16 robots. Here the
robot-count-dependent part of AnyAmber, the EGAT localisation network, is pretrained on one
corpus per training set (``configs/data/robots/train_<set>.yaml``: the scene mix of
``configs/data/pretrain_small.yaml`` with ``generator.robots`` fixed to the set, every training
corpus the same size) with the same number of optimiser steps and seed, and each model is
tested on held-out corpora of 3, 6, 9, 12 and 16 robots (``configs/data/robots/test_<n>.yaml``,
other seeds). The range filter is per sensor pair and is not retrained (its phase is skipped).

Metric: on test problems with noisy-truth priors (the training prior mix, :class:`PriorNoise`;
map frame when the scene has anchors, else every robot as reference, as
:func:`amber_loc.train.report.truth_problems`), the mean position error (m, observable axes,
per robot) of the EGAT output, next to that of the prior itself and of one PGO solve from the
same prior (identical priors for every model). The shipped checkpoint
(``amber_loc/checkpoints/anyamber_pretrained.pt``, trained on 1-16 robots) is a reference row.

Outputs in ``out``: ``corpora/`` (generated once, reused), ``models/<set>.pt`` (pretraining
checkpoints; a re-run resumes or skips finished ones), ``results.json``
(``{"results": [{"trained_on", "tested_on", "egat_m", "prior_m", "pgo_m", ...}], ...}``,
written atomically) and ``results.md`` (rows: trained on; columns: tested on).

``python -m amber_loc.experiment_robots --out out/fig8 [--egat-steps N]``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from amber_env.atomic import atomic_write_text, write_json
from amber_env.checked import check_flag, check_int
from amber_loc.data.corpus import (
    CorpusConfig,
    generate_corpus,
    load_corpus_config,
    read_manifest,
)
from amber_loc.data.sequence import Sequence as AmberSequence
from amber_loc.nn.egat import HeteroEGAT
from amber_loc.problem import REF_MAP, Problem
from amber_loc.train.egat_train import (
    PriorNoise,
    egat_refine,
    noisy_truth_problems,
    position_errors,
)
from amber_loc.train.pretrain import PretrainConfig, load_pretrained, pretrain
from amber_loc.train.report import pgo_solve

__all__ = ["main", "ROBOTS_CONFIG_DIR", "SHIPPED_CHECKPOINT", "DEFAULT_COUNTS",
           "DEFAULT_TEST_COUNTS", "parse_count", "corpus_config", "build_test_problems",
           "evaluate_model", "markdown_table"]

ROBOTS_CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs" / "data" / "robots"
SHIPPED_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "anyamber_pretrained.pt"
DEFAULT_COUNTS: tuple[str, ...] = ("3", "6", "9", "12", "3-12")
DEFAULT_TEST_COUNTS: tuple[int, ...] = (3, 6, 9, 12, 16)
SHIPPED_LABEL = "1-16 (shipped)"
MAX_COUNT = 16
_FALLBACK_SEEDS = {"train": 20251000, "test": 20259000}


def _label(lo: int, hi: int) -> str:
    return str(lo) if lo == hi else f"{lo}-{hi}"


def parse_count(value: Any, field: str) -> tuple[int, int]:
    """A training set -> (lo, hi): an integer ``n`` (n robots), a string ``"n"`` or
    ``"lo-hi"``, or a pair ``(lo, hi)``; 1 <= lo <= hi <= 16 (``ValueError`` naming ``field``)."""
    pair: tuple[Any, ...]
    if isinstance(value, str):
        parts = value.strip().split("-")
        try:
            pair = tuple(int(p) for p in parts)
        except ValueError:
            pair = ()
    elif isinstance(value, int) and not isinstance(value, bool):
        pair = (value,)
    elif isinstance(value, (tuple, list)):
        pair = tuple(value)
    else:
        pair = ()
    if len(pair) == 1:
        pair = (pair[0], pair[0])
    ok = (len(pair) == 2 and all(isinstance(v, int) and not isinstance(v, bool) for v in pair)
          and 1 <= pair[0] <= pair[1] <= MAX_COUNT)
    if not ok:
        raise ValueError(f"{field}={value!r} must be a robot count n or a range 'lo-hi' with "
                         f"1 <= lo <= hi <= {MAX_COUNT}")
    return int(pair[0]), int(pair[1])


def corpus_config(kind: str, lo: int, hi: int, scenes: int | None = None,
                  trajectories: int | None = None, frames: int | None = None) -> CorpusConfig:
    """The corpus of a training set (``kind="train"``) or a test count (``kind="test"``,
    ``lo == hi``): ``configs/data/robots/<kind>_<label>.yaml`` when it exists, else the
    ``train_3-12`` / ``test_16`` scene mix with these robots and a seed derived from the counts;
    ``scenes`` / ``trajectories`` / ``frames`` override the sizes when given."""
    label = _label(lo, hi)
    path = ROBOTS_CONFIG_DIR / f"{kind}_{label}.yaml"
    if path.is_file():
        cfg = load_corpus_config(path)
    else:
        base = load_corpus_config(ROBOTS_CONFIG_DIR / ("train_3-12.yaml" if kind == "train"
                                                      else "test_16.yaml"))
        cfg = dataclasses.replace(
            base, name=f"robots_{kind}_{label}", seed=_FALLBACK_SEEDS[kind] + 100 * lo + hi,
            generator=dataclasses.replace(base.generator, robots=(lo, hi)))
    return dataclasses.replace(
        cfg, scenes=cfg.scenes if scenes is None else scenes,
        trajectories_per_scene=cfg.trajectories_per_scene if trajectories is None
        else trajectories, frames=cfg.frames if frames is None else frames)


def _corpus(cfg: CorpusConfig, root: Path, workers: int, progress: bool) -> Path:
    """Generate (or reuse) ``cfg`` under ``root/<name>-<hash8>``."""
    out = root / f"{cfg.name}-{cfg.hash[:8]}"
    try:
        if read_manifest(out).get("config_hash") == cfg.hash:
            return out
    except ValueError:
        pass
    generate_corpus(cfg, out, workers=workers, progress=progress)
    return out


def build_test_problems(corpus_dir: Path, seed: int, stride: int,
                  noise: PriorNoise | None = None) -> list[Problem]:
    """Noisy-truth-prior problems of every shard of a test corpus (as
    :func:`amber_loc.train.report.truth_problems`: map frame with anchors, else every robot as
    reference; frames ``0, stride, ...``); problems that cannot be built are skipped."""
    noise = PriorNoise() if noise is None else noise
    manifest = read_manifest(corpus_dir)
    out: list[Problem] = []
    for entry in manifest["shards"]:
        seq = AmberSequence.load(corpus_dir / entry["file"])
        rng = np.random.default_rng([seed, int(entry["index"])])
        lay = seq.layout
        refs = [REF_MAP] if lay.num_anchors else list(range(lay.num_robots))
        a = seq.arrays
        for t in range(0, len(seq), stride):
            frame = seq.frame(t)
            truth = np.column_stack([a["gt_position"][t], a["gt_yaw"][t]]).astype(float)
            assoc = a["gt_bearing_robot"][t].astype(np.int64)
            out += noisy_truth_problems(frame, refs, assoc, truth, noise, rng)
    return out


def _mean_error(problems: list[Problem], poses: np.ndarray) -> float:
    errs = []
    for k, p in enumerate(problems):
        assert p.truth is not None
        errs.append(position_errors(poses[k, :p.num_base], p.truth, p.observable))
    return float(np.mean(np.concatenate(errs))) if errs else float("nan")


def _prior_poses(problems: list[Problem]) -> np.ndarray:
    b_max = max((p.num_base for p in problems), default=0)
    prior = np.full((len(problems), b_max, 4), np.nan)
    for k, p in enumerate(problems):
        prior[k, :p.num_base] = p.prior
    return prior


def _pgo_error(problems: list[Problem], chunk: int = 256) -> float:
    errs = []
    for lo in range(0, len(problems), chunk):
        part = problems[lo:lo + chunk]
        poses = pgo_solve(part)
        errs.append(_mean_error(part, poses) * sum(p.num_base for p in part))
    total = sum(p.num_base for p in problems)
    return float(sum(errs) / total) if total else float("nan")


def evaluate_model(egat: HeteroEGAT, problems: list[Problem]) -> float:
    """Mean position error (m) of the EGAT output on the problems."""
    if not problems:
        return float("nan")
    poses, _ = egat_refine(egat, problems)
    return _mean_error(problems, poses)


def _finite(v: Any) -> Any:
    """``v`` with non-finite floats as None (JSON null), recursively."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _finite(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_finite(x) for x in v]
    return v


def _cell(v: float | None) -> str:
    return "—" if v is None or not math.isfinite(v) else f"{v:.3f}"


def markdown_table(results: list[dict[str, Any]], trained: list[str], tested: list[int],
                   steps: int | None = None) -> str:
    """Rows: trained on (then the prior and PGO rows); columns: tested on; cells: mean EGAT
    position error (m)."""
    cell = {(r["trained_on"], r["tested_on"]): r for r in results}
    head = "| trained on \\ tested on | " + " | ".join(str(n) for n in tested) + " | mean |"
    lines = ["## EGAT mean position error (m) on noisy-truth-prior test problems",
             "" if steps is None else f"(each trained model: {steps} EGAT steps, seed 0; "
                                      "lower is better)", "", head,
             "|---|" + "---|" * (len(tested) + 1)]

    def row(name: str, vals: list[float | None]) -> str:
        fin = [v for v in vals if v is not None and math.isfinite(v)]
        mean = float(np.mean(fin)) if fin else None
        return f"| {name} | " + " | ".join(_cell(v) for v in vals) + f" | {_cell(mean)} |"

    for t in trained:
        lines.append(row(t, [cell[(t, n)]["egat_m"] if (t, n) in cell else None
                             for n in tested]))
    any_t = trained[0] if trained else None
    for key, name in (("prior_m", "noisy-truth prior"), ("pgo_m", "one PGO solve")):
        vals: list[float | None] = []
        for n in tested:
            r = cell.get((any_t, n)) if any_t is not None else None
            vals.append(r.get(key) if r is not None else None)
        if any(v is not None for v in vals):
            lines.append(row(f"*{name}*", vals))
    return "\n".join(lines) + "\n"


def main(out: str | Path = "out/fig8", counts: Sequence[Any] = DEFAULT_COUNTS,
         test_counts: Sequence[int] = DEFAULT_TEST_COUNTS, egat_steps: int = 1000, *,
         chunk_steps: int = 25, scenes: int | None = None, trajectories: int | None = None,
         frames: int | None = None, test_scenes: int | None = None,
         test_frames: int | None = None, test_stride: int = 4, pgo: bool = True,
         reference: str | Path | None = SHIPPED_CHECKPOINT, seed: int = 0, workers: int = 2,
         egat_minutes: float | None = None, progress: bool = True,
         **unknown: Any) -> dict[str, Any]:
    """Run the experiment (module docstring); returns the results dict written to
    ``out/results.json``.

    Args:
        out: output folder.
        counts: training sets (``3``, ``"3-12"``, ``(3, 12)``); each 1 <= lo <= hi <= 16.
        test_counts: test robot counts (1-16).
        egat_steps: EGAT optimiser steps of every model (in chunks of ``chunk_steps``, each
            followed by validation; a chunk is at most one pass over the training problems).
        scenes, trajectories, frames: override the training corpora sizes (default: the YAML
            files); test_scenes, test_frames: the same for the test corpora.
        test_stride: frames between test problems.
        pgo: also report one PGO solve from the same priors.
        reference: a pretraining checkpoint evaluated as an extra row (None: none).
        seed: pretraining seed (the same for every model).
        workers: corpus generation processes.
        egat_minutes: optional wall-clock cap per model (default: none; steps decide).

    Raises:
        ValueError: an unknown or invalid argument (the message names it).
    """
    if unknown:
        raise ValueError(f"unknown argument(s) {sorted(unknown)} of experiment_robots.main")
    if isinstance(counts, (str, int)) or not isinstance(counts, Sequence) or not counts:
        raise ValueError(f"counts={counts!r} must be a non-empty list of training sets")
    sets = [parse_count(c, f"counts[{i}]") for i, c in enumerate(counts)]
    if len(set(sets)) != len(sets):
        raise ValueError(f"counts={counts!r} lists a training set twice")
    if isinstance(test_counts, (str, int)) or not isinstance(test_counts, Sequence) \
            or not test_counts:
        raise ValueError(f"test_counts={test_counts!r} must be a non-empty list of counts")
    tests: list[int] = []
    for i, n in enumerate(test_counts):
        tests.append(check_int(f"test_counts[{i}]", n, 1, MAX_COUNT))
    if len(set(tests)) != len(tests):
        raise ValueError(f"test_counts={test_counts!r} lists a count twice")
    for name, v, none_ok in (("egat_steps", egat_steps, False), ("chunk_steps", chunk_steps,
                                                                 False),
                             ("scenes", scenes, True), ("trajectories", trajectories, True),
                             ("frames", frames, True), ("test_scenes", test_scenes, True),
                             ("test_frames", test_frames, True),
                             ("test_stride", test_stride, False), ("workers", workers, False)):
        check_int(name, v, 1, optional=none_ok)
    check_int("seed", seed, 0)
    check_flag("pgo", pgo)
    if egat_minutes is not None and (isinstance(egat_minutes, bool)
                                     or not isinstance(egat_minutes, (int, float))
                                     or not egat_minutes > 0):
        raise ValueError(f"egat_minutes={egat_minutes!r} must be a number > 0 or None")
    if reference is not None and not Path(reference).is_file():
        raise ValueError(f"reference={str(reference)!r} is not a file")
    for name, v in (("frames", frames), ("test_frames", test_frames)):
        if v is not None and v < 2:
            raise ValueError(f"{name}={v!r} must be at least 2")

    torch.set_num_threads(1)
    t_all = time.perf_counter()
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    timing: dict[str, float] = {}

    # Corpora.
    t0 = time.perf_counter()
    train_cfgs = {_label(lo, hi): corpus_config("train", lo, hi, scenes, trajectories, frames)
                  for lo, hi in sets}
    test_cfgs = {n: corpus_config("test", n, n, test_scenes, 1 if test_scenes else None,
                                  test_frames) for n in tests}
    seeds = [c.seed for c in train_cfgs.values()] + [c.seed for c in test_cfgs.values()]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"corpus seeds {seeds} are not distinct")
    train_dirs = {k: _corpus(c, root / "corpora", workers, progress)
                  for k, c in train_cfgs.items()}
    test_dirs = {n: _corpus(c, root / "corpora", workers, progress)
                 for n, c in test_cfgs.items()}
    timing["corpora_s"] = time.perf_counter() - t0

    # Test problems (identical priors for every model) and the prior / PGO baselines.
    t0 = time.perf_counter()
    problems = {n: build_test_problems(test_dirs[n], 1000 + n, test_stride) for n in tests}
    prior_m = {n: _mean_error(problems[n], _prior_poses(problems[n])) if problems[n]
               else float("nan") for n in tests}
    pgo_m = {n: (_pgo_error(problems[n]) if problems[n] else float("nan")) if pgo else None
             for n in tests}
    timing["baselines_s"] = time.perf_counter() - t0

    # Models.
    chunks = math.ceil(egat_steps / chunk_steps)
    pcfg = PretrainConfig(range_minutes=0.0, range_chunks=0,
                          egat_minutes=1e9 if egat_minutes is None else float(egat_minutes),
                          egat_chunks=chunks, egat_steps=chunk_steps)
    models: dict[str, dict[str, Any]] = {}
    for label, cdir in train_dirs.items():
        t0 = time.perf_counter()
        ckpt = pretrain(cdir, root / "models" / f"{label}.pt", seed, pcfg, progress=progress)
        info = ckpt["train_info"]
        n_train = int(info.get("egat_samples", {}).get("train", 0))
        per_chunk = min(chunk_steps, math.ceil(n_train / pcfg.egat_batch)) if n_train else 0
        models[label] = {"checkpoint": str(root / "models" / f"{label}.pt"),
                         "train_problems": n_train,
                         "val_problems": int(info.get("egat_samples", {}).get("val", 0)),
                         "chunks": int(info["chunks"]["egat"]),
                         "steps": int(info["chunks"]["egat"]) * per_chunk,
                         "train_s": round(float(info["elapsed_s"]["egat"]), 1),
                         "best_chunk": info.get("best", {}).get("egat", {}).get("chunk"),
                         "wall_s": round(time.perf_counter() - t0, 1)}
    if reference is not None:
        models[SHIPPED_LABEL] = {"checkpoint": str(reference)}

    # Evaluation.
    t0 = time.perf_counter()
    results: list[dict[str, Any]] = []
    for label, m in models.items():
        _, egat, _ = load_pretrained(m["checkpoint"])
        for n in tests:
            row: dict[str, Any] = {"trained_on": label, "tested_on": n,
                                   "egat_m": evaluate_model(egat, problems[n]),
                                   "prior_m": prior_m[n]}
            if pgo:
                row["pgo_m"] = pgo_m[n]
            row["problems"] = len(problems[n])
            row["robots"] = int(sum(p.num_base for p in problems[n]))
            results.append(row)
    timing["eval_s"] = time.perf_counter() - t0
    timing["total_s"] = time.perf_counter() - t_all
    steps_used = sorted({int(m["steps"]) for m in models.values() if "steps" in m})
    results = _finite(results)
    doc: dict[str, Any] = {
        "results": results,
        "models": models,
        "config": {"counts": [_label(lo, hi) for lo, hi in sets], "test_counts": tests,
                   "egat_steps": egat_steps, "chunk_steps": chunk_steps, "seed": seed,
                   "test_stride": test_stride, "pgo": pgo,
                   "reference": None if reference is None else str(reference),
                   "train_corpora": {k: c.to_dict() for k, c in train_cfgs.items()},
                   "test_corpora": {str(n): c.to_dict() for n, c in test_cfgs.items()}},
        "timing_s": {k: round(v, 1) for k, v in timing.items()},
    }
    write_json(doc, root / "results.json", indent=1)
    table = markdown_table(results, list(models), tests,
                           steps_used[0] if len(steps_used) == 1 else None)
    atomic_write_text(root / "results.md", table)
    if progress:
        print(table)
    return doc


def cli(argv: list[str] | None = None) -> int:
    """``python -m amber_loc.experiment_robots --out out/fig8 [--egat-steps N] ...``."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m amber_loc.experiment_robots",
                                 description="EGAT generalisation across robot counts "
                                             "(paper Fig. 8 counterpart).")
    ap.add_argument("--out", default="out/fig8")
    ap.add_argument("--counts", nargs="+", default=list(DEFAULT_COUNTS),
                    help="training sets: n or lo-hi (default: 3 6 9 12 3-12)")
    ap.add_argument("--test-counts", nargs="+", type=int, default=list(DEFAULT_TEST_COUNTS))
    ap.add_argument("--egat-steps", type=int, default=1000)
    ap.add_argument("--chunk-steps", type=int, default=25)
    ap.add_argument("--scenes", type=int, default=None)
    ap.add_argument("--frames", type=int, default=None)
    ap.add_argument("--test-scenes", type=int, default=None)
    ap.add_argument("--test-frames", type=int, default=None)
    ap.add_argument("--test-stride", type=int, default=4)
    ap.add_argument("--no-pgo", action="store_true")
    ap.add_argument("--no-reference", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    try:
        main(args.out, args.counts, args.test_counts, args.egat_steps,
             chunk_steps=args.chunk_steps, scenes=args.scenes, frames=args.frames,
             test_scenes=args.test_scenes, test_frames=args.test_frames,
             test_stride=args.test_stride, pgo=not args.no_pgo,
             reference=None if args.no_reference else SHIPPED_CHECKPOINT, seed=args.seed,
             workers=args.workers, progress=not args.quiet)
    except ValueError as err:
        ap.error(str(err))
    return 0


if __name__ == "__main__":
    raise SystemExit(cli())
