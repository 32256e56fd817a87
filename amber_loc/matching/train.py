"""Pretraining of the matching network on simulated cluttered scenes (one seeded command).

``python -m amber_loc.matching.train --out amber_loc/checkpoints/matching.pt --seed 0``

Data: ``sequences`` cluttered-lab rollouts (:func:`~.data.cluttered_scene`) with 4-16 robots,
clutter rate U(0.3, 2.0), prior noise per sequence U(0.02, 0.3) m and U(0.2, ``max_yaw_deg``)
deg (default 5; :class:`~.data.PriorNoise`, AR(1) 0.9), plus ``val_sequences`` for
validation; all seeds drawn from ``[10**6, 2**31)`` by the run's generator (the benchmark uses
910_000 + ...).

Loop: Adam (lr, weight decay, cosine decay to 0.1 lr); every step one batch with a window
drawn from {1, 3, 5} and the summed eq.-4 losses of the split, compact and sequential
assignments (one shared encoder pass: one network serves every method). Every ``val_every``
steps the compact-win3 validation loss is measured; the best weights are kept and written
atomically with their config, the version, the training config and the history. At the end
the keep-threshold is chosen on the validation set (best compact-win3 F1 over a grid) and
stored in the checkpoint's config.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from amber_env.atomic import atomic_write
from amber_env.checked import Checked, check_int, num
from amber_loc.nn.matching import CHECKPOINT_VERSION, MatchingConfig, MatchingNetwork
from amber_loc.train.optim import clipped_step

from .data import MatchDataset, PriorNoise, simulate_corpus

__all__ = ["TrainConfig", "scene_specs", "build_datasets", "train", "save_checkpoint",
           "pick_threshold", "finetune_matcher"]

R_MAX, K_MAX = 15, 16
THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7)


@dataclass(frozen=True)
class TrainConfig(Checked):
    """Pretraining settings (validated).

    ``vary_camera``: training scenes' cameras drawn from 90-360 deg and 4-12 m instead of the
    bench's 120 deg / 6 m; ``camera_share``: with it, the share of the sequences (training and
    validation each) that get a drawn camera, the rest keep the default (1.0: all).
    """

    seed: int = num(0, 0, integer=True)
    steps: int = num(1000, 0, integer=True)
    batch: int = num(64, 0, integer=True)
    lr: float = 1e-3
    weight_decay: float = 5e-4
    sequences: int = num(24, 0, integer=True)
    val_sequences: int = num(4, 0, integer=True)
    frames: int = num(150, 0, integer=True)
    min_robots: int = num(4, 0, integer=True)
    max_robots: int = num(16, 0, integer=True)
    train_iters: int = num(20, 0, integer=True)
    val_every: int = num(50, 0, integer=True)
    val_batches: int = num(6, 0, integer=True)
    time_limit_s: float = 1180.0
    cosine: bool = True
    max_yaw_deg: float = num(5.0, 0.2, 57.0)
    vary_camera: bool = False
    camera_share: float = num(1.0, 0.0, 1.0)

    def _check(self) -> None:
        if not 2 <= self.min_robots <= self.max_robots <= R_MAX + 1:
            raise ValueError(f"TrainConfig.min_robots/max_robots={self.min_robots}/"
                             f"{self.max_robots} not allowed; allowed: 2 <= min <= max <= 16")
        if not 0 < self.lr < 1:
            raise ValueError(f"TrainConfig.lr={self.lr!r} is not allowed; allowed: (0, 1)")


def scene_specs(cfg: TrainConfig, count: int, rng: np.random.Generator) -> list[tuple]:
    """``count`` (robots, clutter rate, seed[, (fov deg, range m)]) specs of
    :func:`~.data.simulate_corpus`: the camera for the first ``camera_share`` of them when
    ``vary_camera`` (drawn after the scene specs, so the default data stay the same)."""
    specs: list[tuple] = [(int(rng.integers(cfg.min_robots, cfg.max_robots + 1)),
                           float(rng.uniform(0.3, 2.0)), int(rng.integers(10**6, 2**31)))
                          for _ in range(count)]
    if not cfg.vary_camera:
        return specs
    cams = [(float(rng.uniform(90.0, 360.0)), float(rng.uniform(4.0, 12.0))) for _ in specs]
    varied = int(round(cfg.camera_share * count))
    return [sp + (cam,) if i < varied else sp
            for i, (sp, cam) in enumerate(zip(specs, cams, strict=True))]


def build_datasets(cfg: TrainConfig, rng: np.random.Generator) -> tuple[MatchDataset,
                                                                         MatchDataset]:
    """Simulate and featurize the training and validation sequences."""
    def make(count: int) -> MatchDataset:
        ds = MatchDataset(R_MAX, K_MAX)
        for seq in simulate_corpus(scene_specs(cfg, count, rng), cfg.frames):
            noise = PriorNoise(float(rng.uniform(0.02, 0.3)),
                               float(np.radians(rng.uniform(0.2, cfg.max_yaw_deg))), 0.9)
            ds.add_sequence(seq, noise, rng)
        return ds.finalize()
    return make(cfg.sequences), make(cfg.val_sequences)


def save_checkpoint(path: str | Path, net: MatchingNetwork, state: dict | None = None,
                    meta: dict | None = None) -> Path:
    """Atomic ``torch.save`` of {version, config, state_dict, meta}."""
    obj = {"version": CHECKPOINT_VERSION, "config": asdict(net.config),
           "state_dict": state if state is not None else net.state_dict(),
           "meta": dict(meta or {})}
    return atomic_write(path, lambda p: torch.save(obj, p))


def _val_loss(net: MatchingNetwork, val: MatchDataset, idx: list[np.ndarray]) -> float:
    net.eval()
    with torch.no_grad():
        losses = [float(net(val.batch(i, 3), "compact")["loss"]) for i in idx]
    net.train()
    return float(np.mean(losses))


def pick_threshold(net: MatchingNetwork, val: MatchDataset, idx: list[np.ndarray]) -> float:
    """The keep-threshold with the best compact-win3 F1 on the validation items."""
    net.eval()
    stats = np.zeros((len(THRESHOLDS), 3))  # tp, fp, positives
    with torch.no_grad():
        for i in idx:
            x = val.batch(i, 3)
            out = net(x, "compact")
            assert x.labels is not None
            lab = torch.where(x.cand_mask[:, 0], x.labels[:, 0], torch.full_like(x.labels[:, 0],
                                                                                  -2))
            for t, th in enumerate(THRESHOLDS):
                a = torch.where(out["prob"] > th, out["assign"], torch.full_like(out["assign"],
                                                                                 -1))
                stats[t] += [int(((a == lab) & (a >= 0)).sum()),
                             int(((a != lab) & (a >= 0)).sum()), int((lab >= 0).sum())]
    p = stats[:, 0] / np.maximum(stats[:, 0] + stats[:, 1], 1)
    r = stats[:, 0] / np.maximum(stats[:, 2], 1)
    f1 = 2 * p * r / np.maximum(p + r, 1e-12)
    return float(THRESHOLDS[int(np.argmax(f1))])


def _lr_factor(cfg: TrainConfig, step: int) -> float:
    """Cosine decay from 1 to 0.1 over ``steps`` (constant 1 without ``cosine``)."""
    if not cfg.cosine:
        return 1.0
    return 0.1 + 0.45 * (1.0 + float(np.cos(np.pi * min(step / max(cfg.steps, 1), 1.0))))


def train(cfg: TrainConfig, model: MatchingConfig | None = None, out: str | Path | None = None,
          log=None) -> tuple[MatchingNetwork, dict]:
    """Run the pretraining (see module docstring); returns the best network and the history."""
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    rng = np.random.default_rng(cfg.seed)
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    mcfg = model or MatchingConfig()
    net = MatchingNetwork(mcfg.replace(threshold=0.0)).train()
    with torch.random.fork_rng():
        torch.manual_seed(int(torch.randint(0, 2**31 - 1, (1,), generator=gen)))
        net.reset_parameters()
    train_ds, val_ds = build_datasets(cfg, rng)
    vidx = [rng.integers(0, len(val_ds), cfg.batch) for _ in range(cfg.val_batches)]
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: _lr_factor(cfg, s))
    fast = net.with_config(sinkhorn_iters=cfg.train_iters)
    hist: dict[str, Any] = {"step": [], "train_loss": [], "val_loss": [], "seconds": [],
            "data_seconds": time.perf_counter() - t_start}
    best, best_state, running = float("inf"), None, []
    hist["initial_val_loss"] = _val_loss(net, val_ds, vidx)
    for step in range(1, cfg.steps + 1):
        w = int(rng.choice([1, 3, 5], p=[0.2, 0.5, 0.3]))
        x = train_ds.batch(rng.integers(0, len(train_ds), cfg.batch), w)
        outs = fast.run(x, ("split", "compact", "sequential"))
        loss: torch.Tensor = torch.stack([o["loss"] for o in outs]).sum()
        running.append(clipped_step(opt, loss, net.parameters(), 5.0))
        sched.step()
        timeout = time.perf_counter() - t_start > cfg.time_limit_s
        if step % cfg.val_every == 0 or step == cfg.steps or timeout:
            vl = _val_loss(net, val_ds, vidx)
            for key, v in (("step", step), ("train_loss", float(np.mean(running))),
                           ("val_loss", vl), ("seconds", time.perf_counter() - t_start)):
                hist[key].append(v)
            running = []
            if log:
                log(f"step {step} train {hist['train_loss'][-1]:.4f} val {vl:.4f} "
                    f"t {hist['seconds'][-1]:.0f}s")
            if vl < best:
                best, best_state = vl, {k: v.clone() for k, v in net.state_dict().items()}
                if out is not None:
                    save_checkpoint(out, net, best_state, {"partial": True, "step": step})
        if timeout:
            break
    if best_state is not None:
        net.load_state_dict(best_state)
    th = pick_threshold(net, val_ds, vidx)
    net.config = net.config.replace(threshold=th)
    hist.update(best_val_loss=best, threshold=th, seconds_total=time.perf_counter() - t_start,
                train_items=len(train_ds), val_items=len(val_ds))
    if out is not None:
        save_checkpoint(out, net, None, {"train_config": asdict(cfg), "history": hist})
    return net.eval(), hist


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m amber_loc.matching.train",
                                description="pretrain the bearing matching network")
    p.add_argument("--out", required=True)
    for f in dataclasses.fields(TrainConfig):
        kind = (lambda v: v.lower() in ("1", "true", "yes")) if isinstance(f.default, bool) \
            else type(f.default)
        p.add_argument(f"--{f.name.replace('_', '-')}", type=kind, default=f.default)
    p.add_argument("--dim", type=int, default=MatchingConfig.dim)
    p.add_argument("--blocks", type=int, default=MatchingConfig.blocks)
    return p


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    cfg = TrainConfig(**{f.name: getattr(a, f.name) for f in dataclasses.fields(TrainConfig)})
    _, hist = train(cfg, MatchingConfig(dim=a.dim, blocks=a.blocks), a.out,
                    log=lambda s: print(s, flush=True))
    print(json.dumps({k: hist[k] for k in ("best_val_loss", "threshold", "seconds_total",
                                           "data_seconds", "train_items")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


def finetune_matcher(net: MatchingNetwork, seqs: list, steps: int = 100, lr: float = 3e-4,
                     batch: int = 32, seed: int = 0, noise: PriorNoise | None = None
                     ) -> dict[str, float]:
    """Fine-tune ``net`` in place on recorded trajectories of one deployment (with their true
    association) by the match loss, every strategy of the net's window; keeps the threshold.
    Returns ``{"loss_first", "loss_last", "steps", "items"}`` (``steps = 0``: nothing to learn
    from, e.g. no detection in the trajectories)."""
    check_int("steps", steps, 0)
    rng = np.random.default_rng(seed)
    ds = MatchDataset(R_MAX, K_MAX)
    for seq in seqs:
        if seq.arrays["bearing_valid"].any() and 2 <= seq.num_robots <= R_MAX + 1:
            ds.add_sequence(seq, noise or PriorNoise(), rng)
    ds.finalize()
    if not len(ds) or steps == 0:
        return {"loss_first": float("nan"), "loss_last": float("nan"), "steps": 0.0,
                "items": float(len(ds))}
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    fast = net.with_config(sinkhorn_iters=20)
    net.train()
    losses = []
    for _ in range(steps):
        x = ds.batch(rng.integers(0, len(ds), min(batch, len(ds))), net.config.window)
        loss = torch.stack([o["loss"] for o in fast.run(x, ("split", "compact",
                                                             "sequential"))]).sum()
        losses.append(clipped_step(opt, loss, net.parameters(), 5.0))
    net.eval()
    return {"loss_first": losses[0], "loss_last": float(np.mean(losses[-10:])),
            "steps": float(steps), "items": float(len(ds))}
