"""Pretraining driver: the range filter and the EGAT network, trained separately (paper V-B).

``pretrain(corpus_dir, out_path, seed, ...)`` runs two phases, each in "chunks" of a fixed number
of optimiser steps followed by a validation pass:

1. range filter (sensor embeddings off) on windows of every shard (eq. 6 against true ranges);
2. EGAT on cached problem tensors with noisy-truth priors (eq. 5 without RPGO).

Validation uses the shards of the last ``val_fraction`` of the corpus scenes (whole scenes held
out). Each phase stops at its time budget (minutes) or chunk limit. Artifacts next to
``out_path``:

* ``out_path``: the best checkpoint (each network's state with its lowest validation loss),
  written atomically; a dict ``{"version", "format", "range_filter_config",
  "range_filter_state", "egat_config", "egat_state", "train_info", "sensor_ids"}``;
* ``<stem>.state.pt``: the resumable training state (models, optimisers, generator states,
  counters, best states), written atomically after every chunk; ``pretrain`` resumes from it
  when it exists (same config up to the budgets, which may grow: a run can be extended)
  unless ``resume=False``;
* ``<stem>.csv``: one row per chunk (:data:`CSV_FIELDS`: phase, chunk, elapsed seconds, train
  and validation loss, validation metrics as JSON); ``<stem>.cache/``: cached EGAT samples.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import pickle
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from amber_env.atomic import atomic_write
from amber_env.checked import Checked, num
from amber_loc.data.corpus import read_manifest
from amber_loc.nn.egat import EGATConfig, HeteroEGAT
from amber_loc.nn.range_filter import RangeFilter, RangeFilterConfig

from .egat_train import PriorNoise, build_egat_samples, evaluate_egat, train_egat_epoch
from .range_train import evaluate_range_windows, range_windows, train_range_epoch

__all__ = ["PretrainConfig", "pretrain", "load_pretrained", "CHECKPOINT_FORMAT",
           "CHECKPOINT_VERSION", "split_shards"]

CHECKPOINT_FORMAT = "anyamber-pretrained"
CHECKPOINT_VERSION = 1
PHASES = ("range", "egat")


@dataclass(frozen=True)
class PretrainConfig(Checked):
    """What and how long to pretrain (defaults: the shipped checkpoint).

    Attributes:
        range_minutes, egat_minutes: wall-clock budget of each phase.
        range_chunks, egat_chunks: chunk limits (each ``*_steps`` optimiser steps).
        range_window, range_stride, range_batch: range windows (frames) and batch size.
        egat_stride, egat_robot_refs, egat_max_ranges, egat_batch: EGAT problem sampling.
        lr, weight_decay: Adam (paper: 1e-3, 5e-4).
        val_fraction: share of the corpus scenes held out for validation.
        range_filter, egat: network configs.
        prior_noise: the EGAT training prior mix.
    """

    range_minutes: float = num(7.0, 0.0)
    egat_minutes: float = num(18.0, 0.0)
    range_chunks: int = num(1000, 0, integer=True)
    egat_chunks: int = num(1000, 0, integer=True)
    range_steps: int = num(25, 0, integer=True)
    egat_steps: int = num(50, 0, integer=True)
    range_window: int = num(64, 0, integer=True)
    range_stride: int = num(32, 0, integer=True)
    range_batch: int = num(512, 0, integer=True)
    egat_stride: int = num(5, 0, integer=True)
    egat_robot_refs: int = num(1, 0, integer=True)
    egat_max_ranges: int = num(256, 0, integer=True)
    egat_batch: int = num(64, 0, integer=True)
    lr: float = num(1e-3, 0.0, lo_open=True)
    weight_decay: float = num(5e-4, 0.0)
    val_fraction: float = num(0.1, 0.0, 1.0, lo_open=True)
    range_filter: RangeFilterConfig = field(default_factory=RangeFilterConfig)
    egat: EGATConfig = field(default_factory=lambda: EGATConfig(hidden=32, heads=2, layers=3))
    prior_noise: PriorNoise = field(default_factory=PriorNoise)

    def _check(self) -> None:
        if self.val_fraction == 1.0:
            raise ValueError(f"PretrainConfig.val_fraction={self.val_fraction!r}; allowed (0, 1)")


def split_shards(manifest: dict[str, Any], val_fraction: float) -> tuple[list[int], list[int]]:
    """(train, validation) shard indices; validation = the last scenes (whole scenes)."""
    n_scenes = int(manifest["num_scenes"])
    n_val = max(1, int(round(val_fraction * n_scenes))) if n_scenes > 1 else 0
    first_val = n_scenes - n_val
    train = [int(e["index"]) for e in manifest["shards"] if e["scene_index"] < first_val]
    val = [int(e["index"]) for e in manifest["shards"] if e["scene_index"] >= first_val]
    if not val:  # a one-scene corpus: its last trajectory validates
        train, val = train[:-1] or train, train[-1:]
    return train, val


_EXTENSIBLE = ("range_minutes", "egat_minutes", "range_chunks", "egat_chunks")
"""Fields a resumed run may change (budgets: a run can be extended)."""


def _config_key(cfg: PretrainConfig, corpus_hash: str, seed: int) -> str:
    fields = {k: v for k, v in asdict(cfg).items() if k not in _EXTENSIBLE}
    return repr((fields, corpus_hash, seed))


def _remaining(cfg: PretrainConfig, run: _Run, phase: str) -> bool:
    budget = 60.0 * (cfg.range_minutes if phase == "range" else cfg.egat_minutes)
    limit = cfg.range_chunks if phase == "range" else cfg.egat_chunks
    return run.chunks[phase] < limit and run.elapsed[phase] < budget


class _Run:
    """State of one pretraining run (models, optimisers, counters, best states)."""

    def __init__(self, cfg: PretrainConfig, seed: int, key: str) -> None:
        torch.manual_seed(seed)
        self.cfg, self.seed, self.key = cfg, seed, key
        self.models: dict[str, torch.nn.Module] = {
            "range": RangeFilter(dataclasses.replace(cfg.range_filter,
                                                     use_sensor_embeddings=False)),
            "egat": HeteroEGAT(cfg.egat)}
        self.opts = {k: torch.optim.Adam(m.parameters(), lr=cfg.lr,
                                         weight_decay=cfg.weight_decay)
                     for k, m in self.models.items()}
        self.rngs = {k: np.random.default_rng([seed, i]) for i, k in enumerate(PHASES)}
        self.chunks = {k: 0 for k in PHASES}
        self.elapsed = {k: 0.0 for k in PHASES}
        self.best: dict[str, dict[str, Any]] = {}

    def state(self) -> dict[str, Any]:
        return {"key": self.key, "models": {k: m.state_dict() for k, m in self.models.items()},
                "opts": {k: o.state_dict() for k, o in self.opts.items()},
                "rngs": {k: r.bit_generator.state for k, r in self.rngs.items()},
                "chunks": self.chunks, "elapsed": self.elapsed, "best": self.best}

    def load(self, st: dict[str, Any]) -> None:
        for k in PHASES:
            self.models[k].load_state_dict(st["models"][k])
            self.opts[k].load_state_dict(st["opts"][k])
            self.rngs[k].bit_generator.state = st["rngs"][k]
        self.chunks, self.elapsed = dict(st["chunks"]), dict(st["elapsed"])
        self.best = dict(st["best"])


def _paths(out_path: Path) -> dict[str, Path]:
    stem = out_path.with_suffix("")
    return {"state": Path(f"{stem}.state.pt"), "csv": Path(f"{stem}.csv"),
            "cache": Path(f"{stem}.cache")}


CSV_FIELDS = ("phase", "chunk", "elapsed_s", "train_loss", "val_loss", "metrics")


def _log(path: Path, row: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    new = not path.is_file()
    with open(path, "a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


def _save_torch(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda p: torch.save(obj, p))


def _checkpoint(run: _Run, info: dict[str, Any]) -> dict[str, Any]:
    cfg = run.cfg
    rf_state = run.best.get("range", {}).get("state", run.models["range"].state_dict())
    eg_state = run.best.get("egat", {}).get("state", run.models["egat"].state_dict())
    return {"version": CHECKPOINT_VERSION, "format": CHECKPOINT_FORMAT,
            "range_filter_config": asdict(dataclasses.replace(cfg.range_filter,
                                                              use_sensor_embeddings=False)),
            "range_filter_state": rf_state, "egat_config": asdict(cfg.egat),
            "egat_state": eg_state,
            "sensor_ids": {"num_sensor_ids": cfg.range_filter.num_sensor_ids,
                           "rule": "anchors 0..A-1, tag k of robot i = A + i*T + k; ids >= "
                                   "num_sensor_ids fold modulo num_sensor_ids"},
            "train_info": info}


def _phase(run: _Run, phase: str, train_data: Any, val_data: Any, paths: dict[str, Path],
           out_path: Path, info: dict[str, Any], progress: bool) -> None:
    cfg = run.cfg
    budget = 60.0 * (cfg.range_minutes if phase == "range" else cfg.egat_minutes)
    limit = cfg.range_chunks if phase == "range" else cfg.egat_chunks
    model, opt, rng = run.models[phase], run.opts[phase], run.rngs[phase]
    bar = tqdm(total=limit, initial=run.chunks[phase], desc=f"pretrain {phase}",
               disable=not progress, dynamic_ncols=True)
    try:
        while run.chunks[phase] < limit and run.elapsed[phase] < budget:
            t0 = time.perf_counter()
            if phase == "range":
                loss = train_range_epoch(model, opt, train_data, rng,  # type: ignore[arg-type]
                                         cfg.range_batch, cfg.range_steps)
                metrics = evaluate_range_windows(model, val_data)  # type: ignore[arg-type]
            else:
                loss = train_egat_epoch(model, opt, train_data, rng,  # type: ignore[arg-type]
                                        cfg.egat_batch, max_batches=cfg.egat_steps)
                metrics = evaluate_egat(model, val_data)  # type: ignore[arg-type]
            run.elapsed[phase] += time.perf_counter() - t0
            run.chunks[phase] += 1
            val = float(metrics["loss"])
            best = run.best.get(phase)
            if np.isfinite(val) and (best is None or val < best["val_loss"]):
                run.best[phase] = {"val_loss": val, "chunk": run.chunks[phase],
                                   "metrics": metrics,
                                   "state": {k: v.detach().clone()
                                             for k, v in model.state_dict().items()}}
            _log(paths["csv"], {"phase": phase, "chunk": run.chunks[phase],
                                "elapsed_s": round(run.elapsed[phase], 1),
                                "train_loss": round(loss, 6), "val_loss": round(val, 6),
                                "metrics": json.dumps({k: round(float(v), 5)
                                                       for k, v in metrics.items()})})
            bar.update(1)
            bar.set_postfix(train=f"{loss:.4f}", val=f"{val:.4f}")
            _save_torch(paths["state"], run.state())
            _save_torch(out_path, _checkpoint(run, _info(run, info)))
    finally:
        bar.close()


def _info(run: _Run, base: dict[str, Any]) -> dict[str, Any]:
    return {**base, "chunks": dict(run.chunks), "elapsed_s": dict(run.elapsed),
            "best": {k: {kk: vv for kk, vv in v.items() if kk != "state"}
                     for k, v in run.best.items()}}


def pretrain(corpus_dir: str | os.PathLike, out_path: str | os.PathLike, seed: int = 0,
             config: PretrainConfig | None = None, resume: bool = True,
             progress: bool = True) -> dict[str, Any]:
    """Pretrain both networks on a corpus; writes the best checkpoint to ``out_path``.

    Returns the checkpoint dict. Resumes from ``<stem>.state.pt`` when it exists with the same
    config, corpus and seed (``ValueError`` when it belongs to another run).
    """
    cfg = PretrainConfig() if config is None else config
    if not isinstance(cfg, PretrainConfig):
        raise TypeError(f"config must be a PretrainConfig, got {type(cfg).__name__}")
    torch.set_num_threads(1)
    out = Path(out_path)
    paths = _paths(out)
    manifest = read_manifest(corpus_dir)
    key = _config_key(cfg, manifest["config_hash"], seed)
    run = _Run(cfg, seed, key)
    if resume and paths["state"].is_file():
        st = torch.load(paths["state"], weights_only=False)
        if st.get("key") != key:
            raise ValueError(f"{paths['state']} belongs to another pretraining run (config, "
                             "corpus or seed differ); remove it or pass resume=False")
        run.load(st)
    elif paths["csv"].is_file():
        paths["csv"].unlink()
    train, val = split_shards(manifest, cfg.val_fraction)
    info = {"corpus": str(corpus_dir), "corpus_hash": manifest["config_hash"], "seed": seed,
            "config": repr(cfg), "train_shards": len(train), "val_shards": len(val)}
    t_start = time.perf_counter()
    if _remaining(cfg, run, "range"):
        rf = run.models["range"]
        assert isinstance(rf, RangeFilter)
        tr = range_windows(corpus_dir, train, rf, cfg.range_window, cfg.range_stride)
        va = range_windows(corpus_dir, val, rf, cfg.range_window, cfg.range_window)
        _phase(run, "range", tr, va, paths, out, info, progress)
        del tr, va
    if _remaining(cfg, run, "egat"):
        paths["cache"].mkdir(parents=True, exist_ok=True)
        tag = f"{manifest['config_hash']}-{seed}"
        tr_s = build_egat_samples(corpus_dir, train, seed, cfg.egat_stride, cfg.egat_robot_refs,
                                  cfg.prior_noise, paths["cache"] / f"train-{tag}.pt",
                                  cfg.egat_max_ranges)
        va_s = build_egat_samples(corpus_dir, val, seed + 1, cfg.egat_stride * 2,
                                  cfg.egat_robot_refs, cfg.prior_noise,
                                  paths["cache"] / f"val-{tag}.pt", cfg.egat_max_ranges)
        info["egat_samples"] = {"train": len(tr_s), "val": len(va_s)}
        _phase(run, "egat", tr_s, va_s, paths, out, info, progress)
    info["wall_s_this_call"] = round(time.perf_counter() - t_start, 1)
    ckpt = _checkpoint(run, _info(run, info))
    _save_torch(out, ckpt)
    return ckpt


def load_pretrained(path: str | os.PathLike) -> tuple[RangeFilter, HeteroEGAT, dict[str, Any]]:
    """(range filter, EGAT, checkpoint dict) from a pretraining checkpoint (eval mode).

    Raises:
        ValueError: not a pretraining checkpoint or of another version.
    """
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as err:
        raise ValueError(f"{path} cannot be read as a checkpoint: {err}") from err
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not an {CHECKPOINT_FORMAT} checkpoint")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise ValueError(f"{path}: checkpoint version {ckpt.get('version')!r}, this code reads "
                         f"version {CHECKPOINT_VERSION}")
    rf = RangeFilter.from_config(ckpt["range_filter_config"])
    rf.load_state_dict(ckpt["range_filter_state"])
    eg_cfg = ckpt["egat_config"]
    egat = HeteroEGAT(EGATConfig(**eg_cfg))
    egat.load_state_dict(ckpt["egat_state"])
    return rf.eval(), egat.eval(), ckpt


def main(argv: list[str] | None = None) -> int:
    """``python -m amber_loc.train.pretrain --corpus DIR --out CKPT [--seed S]
    [--range-minutes M] [--egat-minutes M] [--no-resume]``."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m amber_loc.train.pretrain",
                                 description="Pretrain the range filter and EGAT on a corpus.")
    ap.add_argument("--corpus", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--range-minutes", type=float, default=PretrainConfig.range_minutes)
    ap.add_argument("--egat-minutes", type=float, default=PretrainConfig.egat_minutes)
    ap.add_argument("--no-resume", action="store_true")
    args = ap.parse_args(argv)
    cfg = PretrainConfig(range_minutes=args.range_minutes, egat_minutes=args.egat_minutes)
    ckpt = pretrain(args.corpus, args.out, args.seed, cfg, resume=not args.no_resume)
    info = ckpt["train_info"]
    print(f"wrote {args.out}: chunks {info['chunks']}, elapsed {info['elapsed_s']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
