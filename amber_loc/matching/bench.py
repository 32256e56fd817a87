"""Matching benchmark (Table X and Fig. 12 counterparts): ``amber bench matching``.

Datasets:

* ``sim-cluttered`` with 4, 8, 12 and 16 robots: the cluttered lab of
  :func:`~amber_loc.matching.data.cluttered_scene` (10 x 10 m, random boxes, 120 deg camera to
  6 m, Poisson(1.0) clutter per camera frame), test seeds disjoint from training's;
* ``mrclam`` and ``mrclam+landmarks``: UTIAS MRCLAM dataset 6 (5 robots, real monocular
  detections; barcodes give the truth), without and with the landmark detections kept as
  anonymous clutter (if ``../shared/data/real/mrclam_dataset6`` exists).

Every method gets the same prior: true poses + AR(1) noise (:data:`~.data.BENCH_NOISE`: 0.1 m
per axis, 1 deg, correlation 0.9 per frame; fixed seed) and its diagonal covariance.
Precision = correct assignments / assignments, recall = correct assignments / true robot
detections, F1 their harmonic mean, over all valid detections of all observers and frames.
``ms_per_frame``: wall time of one ``associate`` call (all observers of a frame), one thread;
``cpu_ms_per_frame``: its process CPU time (what the call costs when the shared CPU is busy).
"""

from __future__ import annotations

import time
from collections.abc import Sequence as Seq
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from amber_loc.data.sequence import Sequence
from amber_loc.nn.matching import MatchingNetwork

from .data import BENCH_NOISE, PriorNoise, noisy_poses, simulate_corpus
from .matcher import DEFAULT_CHECKPOINT, METHODS, default_checkpoint, make_matcher

__all__ = ["run_matching_bench", "run_tight_prior", "evaluate_matcher", "bench_sequences",
           "markdown_tables", "BENCH_SEEDS", "MRCLAM_DIR", "TIGHT_NOISE"]

BENCH_SEEDS = (910_001, 910_002)  # training draws seeds from [10**6, 2**31)
MRCLAM_DIR = Path(__file__).resolve().parents[3] / "shared" / "data" / "real" / "mrclam_dataset6"


def bench_sequences(robots: Seq[int], frames: int, clutter: float = 1.0,
                    seeds: Seq[int] = BENCH_SEEDS, mrclam_s: float | None = 300.0
                    ) -> dict[tuple[str, int], list[Sequence]]:
    """{(dataset, robots): sequences} for the simulated scenes and MRCLAM (when present)."""
    out = {("sim-cluttered", n): simulate_corpus([(n, clutter, s + n) for s in seeds], frames)
           for n in robots}
    if MRCLAM_DIR.is_dir() and mrclam_s:
        from amber_loc.data.real import load_mrclam_dataset6
        for name, clut in (("mrclam", False), ("mrclam+landmarks", True)):
            out[(name, 5)] = load_mrclam_dataset6(MRCLAM_DIR, duration=mrclam_s,
                                                  landmarks_as_clutter=clut)
    return out


def evaluate_matcher(matcher, sequences: Seq[Sequence], noise: PriorNoise = BENCH_NOISE,
                     seed: int = 0) -> dict[str, float]:
    """Precision, recall, F1 and ms per frame of one matcher over sequences (see module doc)."""
    tp = fp = pos = 0
    times: list[float] = []
    cpu: list[float] = []
    for si, seq in enumerate(sequences):
        poses = noisy_poses(seq, noise, np.random.default_rng([seed, si]))
        n = seq.num_robots
        cov = np.zeros((n, 4, 4))
        cov[:, [0, 1, 2, 3], [0, 1, 2, 3]] = [noise.pos_sigma ** 2] * 3 + [noise.yaw_sigma ** 2]
        matcher.reset()
        for t in range(len(seq)):
            frame, truth = seq.frame(t), seq.truth(t)
            t0, c0 = time.perf_counter(), time.process_time()
            pred = matcher.associate(frame, poses[t], cov, truth)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
            valid = frame.bearings.valid
            lab = np.where(valid, truth.bearing_robot, -2)
            tp += int(((pred == lab) & (pred >= 0)).sum())
            fp += int(((pred != lab) & (pred >= 0)).sum())
            pos += int((lab >= 0).sum())
    prec = tp / max(tp + fp, 1)
    rec = tp / max(pos, 1)
    f1 = 2 * prec * rec / max(prec + rec, 1e-12)
    return {"precision": prec, "recall": rec, "f1": f1,
            "ms_per_frame": 1e3 * float(np.mean(times)) if times else 0.0,
            "cpu_ms_per_frame": 1e3 * float(np.mean(cpu)) if cpu else 0.0,
            "detections": pos}


TIGHT_NOISE = PriorNoise(0.02, float(np.radians(0.2)), 0.9)  # authors' training prior yaw
TIGHT_METHODS = ("handcraft@0.9", "handcraft@0.99", "likelihood", "gnn-win1",
                 "tgnn-compact-win3")


def run_tight_prior(robots: Seq[int] = (8, 16), frames: int = 150, checkpoint: str | None = None,
                    methods: Seq[str] = TIGHT_METHODS, seeds: Seq[int] = BENCH_SEEDS) -> list:
    """Rows of the simulated scenes with a tight prior (:data:`TIGHT_NOISE`, 2 cm, 0.2 deg:
    the accuracy the paper's F1 levels presuppose), dataset ``sim-cluttered@tight``."""
    torch.set_num_threads(1)
    net = MatchingNetwork.from_checkpoint(Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT)
    rows = []
    for n in robots:
        seqs = simulate_corpus([(n, 1.0, s + n) for s in seeds], frames)
        for method in methods:
            res = evaluate_matcher(make_matcher(method, net=net), seqs, TIGHT_NOISE)
            rows.append({"method": method, "dataset": "sim-cluttered@tight", "robots": n, **res})
    return rows


def run_matching_bench(methods: Seq[str] = METHODS, robots: Seq[int] = (4, 8, 12, 16),
                       frames: int = 150, checkpoint: str | None = None,
                       sinkhorn_iters: Seq[int] = (1, 3, 10, 30, 100),
                       sweep_robots: Seq[int] = (8, 16), quick: bool = False,
                       extras: bool = True, noise: PriorNoise = BENCH_NOISE,
                       seeds: Seq[int] = BENCH_SEEDS) -> dict:
    """The benchmark; returns ``{"results": [...], "sinkhorn": [...], "settings": {...}}``.

    ``results`` rows: method, dataset, robots, precision, recall, f1, ms_per_frame (and the
    number of true detections); ``sinkhorn`` rows: F1 of ``tgnn-compact-win3`` versus
    Sinkhorn iterations on the simulated scenes with ``sweep_robots`` robots. ``quick``: 40
    frames, one seed, 60 s of MRCLAM, 8 and 16 robots, iterations (3, 10, 100). ``extras=False``
    skips the Sinkhorn sweep and the tight-prior rows (a timing run of a few methods).
    ``noise``: every method's prior noise on every dataset (default :data:`~.data.BENCH_NOISE`;
    the tight-prior rows keep :data:`TIGHT_NOISE`); ``seeds``: of the simulated scenes (default
    :data:`BENCH_SEEDS`; other seeds below ``10**6`` give a validation set disjoint from them
    and from training's).
    """
    torch.set_num_threads(1)
    seeds = tuple(int(x) for x in seeds)
    mrclam_s = 300.0
    if quick:
        frames, mrclam_s = 40, 60.0
        seeds = seeds[:1]
        robots = [r for r in robots if r in (8, 16)] or list(robots)
        sinkhorn_iters = (3, 10, 100)
    ckpt = Path(checkpoint) if checkpoint else DEFAULT_CHECKPOINT
    nets = _networks(methods, checkpoint)
    net = nets.get(ckpt)
    data = bench_sequences(robots, frames, seeds=seeds, mrclam_s=mrclam_s)
    results = []
    for (dataset, n), seqs in data.items():
        for method in methods:
            path = _checkpoint_of(method, checkpoint)
            m = make_matcher(method, net=None if path is None else nets[path])
            results.append({"method": method, "dataset": dataset, "robots": n,
                            **evaluate_matcher(m, seqs, noise)})
    sweep = []
    if extras and net is None and any(_checkpoint_of(m, checkpoint) for m in methods):
        net = nets[ckpt] = MatchingNetwork.from_checkpoint(ckpt)  # the sweep's network
    if net is not None and extras:
        for (dataset, n), seqs in data.items():
            if not dataset.startswith("sim") or n not in sweep_robots:
                continue
            for it in sinkhorn_iters:
                m = make_matcher("tgnn-compact-win3", net=net, sinkhorn_iters=int(it),
                                 sinkhorn_tol=0.0)
                res = evaluate_matcher(m, seqs, noise)
                sweep.append({"method": "tgnn-compact-win3", "dataset": dataset, "robots": n,
                              "sinkhorn_iters": int(it), **res})
    if not quick and net is not None and extras:
        results += run_tight_prior(frames=frames, checkpoint=str(ckpt), seeds=seeds)
    settings = {"frames": frames, "tight_noise": asdict(TIGHT_NOISE), "seeds": list(seeds),
                "noise": asdict(noise),
                "checkpoint": str(ckpt), "networks": {str(k): asdict(v.config)
                                                      for k, v in nets.items()},
                "clutter_rate": 1.0, "mrclam_seconds": mrclam_s,
                "threads": 1, "network": asdict(net.config) if net is not None else None}
    return {"results": results, "sinkhorn": sweep, "settings": settings}


def _checkpoint_of(method: str, checkpoint: str | None) -> Path | None:
    """The checkpoint ``method`` runs with (``checkpoint`` for every network method, else
    each method's default); None for methods without a network."""
    default = default_checkpoint(method)
    return None if default is None else (Path(checkpoint) if checkpoint else default)


def _networks(methods: Seq[str], checkpoint: str | None) -> dict[Path, MatchingNetwork]:
    """Each checkpoint the methods run with, loaded once."""
    paths = {p for m in methods if (p := _checkpoint_of(m, checkpoint)) is not None}
    return {p: MatchingNetwork.from_checkpoint(p) for p in paths}


def markdown_tables(res: dict) -> str:
    """Table X counterpart (P/R/F1 % per method and dataset), ms/frame per robot count and F1
    versus Sinkhorn iterations, as markdown."""
    rows = res["results"]
    cols = sorted({(r["dataset"], r["robots"]) for r in rows}, key=lambda c: (c[0], c[1]))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    get = {(r["method"], r["dataset"], r["robots"]): r for r in rows}
    head = "| method | " + " | ".join(f"{d}({n}) P / R / F1 %" for d, n in cols) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 1)]
    for m in methods:
        cells = []
        for d, n in cols:
            r = get.get((m, d, n))
            cells.append("-" if r is None else
                         f"{100 * r['precision']:.2f} / {100 * r['recall']:.2f} / "
                         f"{100 * r['f1']:.2f}")
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    sims = sorted(n for d, n in cols if d == "sim-cluttered")
    lines += ["", "| method | " + " | ".join(f"{n} robots ms (cpu ms)" for n in sims) + " |",
              "|" + "---|" * (len(sims) + 1)]
    for m in methods:
        timing: list[dict[str, Any]] = [get[(m, "sim-cluttered", n)] for n in sims]
        lines.append(f"| {m} | " + " | ".join(
            f"{c['ms_per_frame']:.1f} ({c.get('cpu_ms_per_frame', 0.0):.1f})" for c in timing)
            + " |")
    if res.get("sinkhorn"):
        its = sorted({r["sinkhorn_iters"] for r in res["sinkhorn"]})
        lines += ["", "| robots | " + " | ".join(f"F1 % @{i} it" for i in its) + " |",
                  "|" + "---|" * (len(its) + 1)]
        for n in sorted({r["robots"] for r in res["sinkhorn"]}):
            f = {r["sinkhorn_iters"]: r for r in res["sinkhorn"] if r["robots"] == n}
            cells = [f"{100 * f[i]['f1']:.2f} ({f[i]['ms_per_frame']:.1f} ms)" for i in its]
            lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
