"""The evaluation suite behind ``amber eval``: scenes and real recordings x methods -> table.

Protocol (the paper's, for every method alike): each simulated scene has a ``finetune`` and a
``test`` trajectory (:mod:`amber_loc.data.scenes`); a real recording is split into a first part
(``finetune_fraction`` of its frames, or its first sequence when the loader returns several) and
the rest. Methods may calibrate on the fine-tuning part with its ground truth: the baselines
estimate one global range bias (median range error there), the standard calibration of a UWB
deployment. Scores are on the test part only; the Cramer-Rao bound is reported beside every
simulated result.

Methods: ``oracle`` (ground truth), ``ekf`` (per-robot map-frame EKF with anchors, the
relative information-form EKF without), ``pgo`` (nearest-neighbour
bearing association), ``pgo-truth`` (PGO with the ground-truth association: an upper bound for
the association step), ``pgo-pairs`` (PGO on ranges less per-pair offsets calibrated on the
fine-tuning part, :mod:`amber_loc.trackers.pair_offsets`: what learning the radios' pair biases
can give where they persist, real recordings or scenes with ``bias_seed``), ``pgo-<matcher>``
(PGO with a matcher of :mod:`amber_loc.matching`:
``handcraft@0.9``, ``likelihood``, ``gnn-win1``, ``tgnn-compact-win3``, and the last two with
``+track``, :mod:`amber_loc.matching.track`; ``pgo`` itself uses handcraft @ 0.99).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from collections.abc import Sequence as Seq
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from amber_env.atomic import atomic_write_text

from .crlb import sequence_crlb
from .data.sequence import Sequence
from .evaluate import (
    file_stem,
    frame_errors,
    markdown_table,
    plot_errors,
    plot_trajectories,
    run_tracker,
)
from .suite_anyamber import AnyAmberMethods, is_anyamber
from .trackers import EKFOptions, EKFTracker, OracleTracker, PGOOptions, PGOTracker, Tracker
from .trackers.pair_offsets import PairOffsets, PairOffsetTracker, pair_offsets, range_errors

__all__ = ["Calibration", "calibrate", "METHODS", "EvalCase", "scene_case", "real_cases",
           "run_suite", "write_json"]


@dataclass(frozen=True)
class Calibration:
    """What a baseline may learn from the fine-tuning part: a global range bias (m), and the
    per-pair offsets (``pgo-pairs`` only)."""

    bias: float = 0.0
    pairs: PairOffsets | None = None


def calibrate(seq: Sequence) -> Calibration:
    """Median of (measured - true) over valid, non-outlier ranges of ``seq``, overall and per
    range slot."""
    tx, rx, err, ok = range_errors([seq])
    if not ok.any():
        return Calibration(0.0)
    bias = float(np.median(err[ok]))
    return Calibration(bias, pair_offsets(tx, rx, err, ok, bias))


def _pgo_pairs(c: Calibration) -> Tracker:
    pairs = c.pairs if c.pairs is not None else PairOffsets(np.zeros(0), np.zeros(0),
                                                            np.zeros(0), c.bias)
    return PairOffsetTracker(PGOTracker(PGOOptions(bias=0.0)), pairs)


MethodFactory = Callable[[Calibration], Tracker]
METHODS: dict[str, tuple[MethodFactory, Callable[[Sequence], bool]]] = {
    "oracle": (lambda c: OracleTracker(), lambda s: True),
    "ekf": (lambda c: EKFTracker(EKFOptions(bias=c.bias)), lambda s: True),
    "pgo": (lambda c: PGOTracker(PGOOptions(bias=c.bias)), lambda s: True),
    "pgo-pairs": (_pgo_pairs, lambda s: True),
    "pgo-truth": (lambda c: PGOTracker(PGOOptions(bias=c.bias, association="truth")),
                  lambda s: bool(s.arrays["bearing_valid"].any())),
    # the joint-covariance prior in every view (PGOOptions.joint_prior); only scenes with
    # several robots differ from "pgo"
    "pgo-joint": (lambda c: PGOTracker(PGOOptions(bias=c.bias, joint_prior="all")),
                  lambda s: int(s.arrays["gt_position"].shape[1]) > 1),
}
for _m in ("handcraft@0.9", "likelihood", "gnn-win1", "tgnn-compact-win3",  # issue 5's
           "likelihood+track", "tgnn-compact-win3+track"):
    METHODS[f"pgo-{_m}"] = ((lambda m: lambda c: PGOTracker(PGOOptions(bias=c.bias,
                                                                       association=m)))(_m),
                            lambda s: bool(s.arrays["bearing_valid"].any()))


@dataclass(frozen=True)
class EvalCase:
    name: str
    finetune: Sequence
    test: Sequence


def scene_case(name: str, frames: int | None = None, bias_seed: int | None = None) -> EvalCase:
    """Simulate a test scene's two trajectories (``frames`` caps the test length). With
    ``bias_seed`` both share one draw of per-pair UWB biases (``UWBConfig.bias_seed``: one
    deployment's radios) instead of one draw each."""
    from .data.scenes import load_scene, simulate
    scene = load_scene(name)
    if bias_seed is not None:
        uwb = replace(scene.env.uwb, bias_seed=bias_seed)
        scene = replace(scene, env=replace(scene.env, uwb=uwb))
    test_frames = scene.split("test").frames
    cap = test_frames if frames is None else min(frames, test_frames)
    return EvalCase(name, simulate(scene, "finetune"), simulate(scene, "test", frames=cap))


def real_cases(spec: str, max_frames: int | None = None,
               finetune_fraction: float = 0.25) -> list[EvalCase]:
    """Fine-tune/test cases of one real recording spec (see :func:`~.data.real.load_real`)."""
    from .data.real import load_real
    seqs = load_real(spec)
    kind = seqs[0].meta.get("source", seqs[0].name)
    if len(seqs) >= 2:
        pairs = [(seqs[0], s) for s in seqs[1:]]
    else:
        cut = max(1, int(len(seqs[0]) * finetune_fraction))
        pairs = [(seqs[0].slice(0, cut), seqs[0].slice(cut))]
    out = []
    for k, (ft, te) in enumerate(pairs):
        if max_frames is not None and len(te) > max_frames:
            te = te.slice(0, max_frames, name=te.name)
        out.append(EvalCase(f"real:{kind}" + (f"#{k}" if len(pairs) > 1 else ""), ft, te))
    return out


def _factory(method: str, case: EvalCase, cal: Calibration, anyamber: Any):
    if is_anyamber(method):
        return anyamber.factory(method, case, cal.bias)
    factory = METHODS[method][0]
    return lambda: factory(cal)


def _applicable(method: str, seq: Sequence) -> bool:
    return True if is_anyamber(method) else METHODS[method][1](seq)


def _run_method(method: str, case: EvalCase, cal: Calibration, anyamber: Any):
    make = _factory(method, case, cal, anyamber)
    t0 = time.perf_counter()
    estimates = run_tracker(make(), case.test)
    seconds = time.perf_counter() - t0
    return estimates, frame_errors(estimates, case.test), seconds


def run_suite(cases: Seq[EvalCase], methods: Seq[str], plot_dir: Path | None = None,
              crlb_every: int = 5, log: Callable[[str], None] = print,
              anyamber: Any = None) -> list[dict[str, Any]]:
    """Every applicable method on every case: result rows (``scene, method, rmse_m, crlb_m,
    frames, valid_fraction, ms_per_frame``); plots per case when ``plot_dir`` is given.
    ``anyamber``: an :class:`~amber_loc.suite_anyamber.AnyAmberMethods` for the ``anyamber*``
    methods (default: pretrained checkpoint + fine-tuning)."""
    unknown = [m for m in methods if m not in METHODS and not is_anyamber(m)]
    if unknown:
        raise ValueError(f"unknown method(s) {unknown}; allowed: {sorted(METHODS)} and "
                         "anyamber, anyamber-pre, anyamber-scratch, anyamber-pairs, "
                         "anyamber:<stages>")
    if anyamber is None and any(is_anyamber(m) for m in methods):
        anyamber = AnyAmberMethods(log=log)
    rows: list[dict[str, Any]] = []
    for case in cases:
        cal = calibrate(case.finetune)
        crlb = sequence_crlb(case.test, every=crlb_every)
        ests, errs = {}, {}
        for m in methods:
            if not _applicable(m, case.test):
                log(f"  {case.name}: {m} not applicable")
                continue
            ests[m], errs[m], sec = _run_method(m, case, cal, anyamber)
            rows.append({"scene": case.name, "method": m, "rmse_m": errs[m].rmse,
                         "crlb_m": crlb, "frames": len(case.test),
                         "valid_fraction": errs[m].valid_fraction,
                         "ms_per_frame": 1000.0 * sec / max(len(case.test), 1),
                         "calibrated_bias_m": cal.bias})
            log(f"  {case.name}: {m} rmse {errs[m].rmse:.3f} m ({sec:.1f} s)")
        if plot_dir is not None and ests:
            safe = file_stem(case.name)
            plot_trajectories(case.test, ests, Path(plot_dir) / f"{safe}_trajectory.png")
            plot_errors(errs, case.test.arrays["time"], Path(plot_dir) / f"{safe}_error.png",
                        title=case.name)
    return rows


def write_json(rows: Seq[dict[str, Any]], path: str | Path) -> Path:
    """Atomically write ``{"results": rows}`` (and the markdown table) to ``path``."""
    return atomic_write_text(path, json.dumps({"results": list(rows),
                                               "table": markdown_table(rows)}, indent=2) + "\n")
