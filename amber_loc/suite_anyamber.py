"""AnyAmber methods of the evaluation suite (``amber eval --methods anyamber,...``).

Method names (each fine-tunes on the case's fine-tuning trajectory only; its ground truth is
what fine-tuning may read, as the baselines' bias calibration does):

* ``anyamber``: the pretrained checkpoint + one-trajectory fine-tuning (paper's protocol);
* ``anyamber-pre``: the pretrained checkpoint, no fine-tuning;
* ``anyamber-scratch``: the same network from random weights, fine-tuned on that trajectory only;
* ``anyamber-pairs``: ``anyamber`` fine-tuned with ``FinetuneConfig(pair_offsets=True)``:
  per-pair range offsets fitted on the fine-tuning trajectory (as ``pgo-pairs``'s,
  :mod:`~amber_loc.trackers.pair_offsets`) kept by the model, which then tunes and tracks on
  ranges less them;
* ``<variant>:<stages>`` (e.g. ``anyamber:egat``): that variant's model run with only some stages
  (:data:`~amber_loc.trackers.anyamber.ABLATIONS`: ``egat``, ``egat+cpgo+rpgo``,
  ``egat+gru+rpgo``, ``egat+gru+cpgo``, ``full``; paper Table III);
* with ``checkpoint=PATH`` (``amber eval --checkpoint``), ``anyamber`` runs that checkpoint as is.

Fine-tuning association: the ground truth (bearings enter training with their true identity
until the matching network lands); at test time the handcraft nearest-neighbour matcher.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from .evaluate import file_stem
from .model import AnyAmberModel
from .trackers.anyamber import ABLATIONS, AnyAmberOptions, AnyAmberTracker
from .train.finetune import FinetuneConfig, finetune

__all__ = ["AnyAmberMethods", "is_anyamber"]

VARIANTS = ("anyamber", "anyamber-pre", "anyamber-scratch", "anyamber-pairs")


def is_anyamber(name: str) -> bool:
    return name.split(":", 1)[0] in VARIANTS


def _parse(name: str) -> tuple[str, dict[str, bool]]:
    variant, _, stages = name.partition(":")
    stages = stages or "full"
    if stages not in ABLATIONS:
        raise ValueError(f"method {name!r}: unknown stages {stages!r}; allowed: "
                         f"{sorted(ABLATIONS)}")
    return variant, ABLATIONS[stages]


class AnyAmberMethods:
    """Builds (and caches per case) the models behind the AnyAmber method names.

    Args:
        checkpoint: run this checkpoint as ``anyamber`` (no fine-tuning); default: pretrain+tune.
        pretrained: the pretrained checkpoint (default: the shipped one).
        config: :class:`~amber_loc.train.finetune.FinetuneConfig`.
        save_dir: write every fine-tuned model there (``<case>-<variant>.pt``).
    """

    def __init__(self, checkpoint: str | None = None, pretrained: str | None = None,
                 config: FinetuneConfig | None = None, save_dir: str | Path | None = None,
                 log: Callable[[str], None] = print, range_mode: str = "raw",
                 association: str = "nearest") -> None:
        self.checkpoint, self.pretrained = checkpoint, pretrained
        self.range_mode, self.association = range_mode, association
        self.config = FinetuneConfig() if config is None else config
        self.save_dir = None if save_dir is None else Path(save_dir)
        self.log = log
        self._models: dict[tuple[str, str], AnyAmberModel] = {}
        self.info: dict[tuple[str, str], Any] = {}

    def _tuned(self, variant: str, case: Any, bias: float) -> AnyAmberModel:
        key = (case.name, variant)
        if key in self._models:
            return self._models[key]
        config = replace(self.config, pair_offsets=True) if variant == "anyamber-pairs" \
            else self.config
        if variant == "anyamber" and self.checkpoint:
            model = AnyAmberModel.from_checkpoint(self.checkpoint)
        elif variant == "anyamber-scratch":
            model = AnyAmberModel()
        else:
            model = AnyAmberModel.from_checkpoint(self.pretrained)
        if self.association not in ("nearest", "truth", "none") and model.matcher is None:
            model.attach_matcher()  # the shipped matching network, tuned with the rest
        if variant != "anyamber-pre" and not (variant == "anyamber" and self.checkpoint):
            self.log(f"  {case.name}: fine-tuning {variant} on {len(case.finetune)} frames")
            self.info[key] = finetune(model, case.finetune,
                                      self._options(ABLATIONS["full"], bias), config,
                                      log=self.log)
            if self.save_dir is not None:
                model.save(self.save_dir / f"{file_stem(case.name)}-{variant}.pt",
                           case=case.name)
        self._models[key] = model
        return model

    @staticmethod
    def options(stages: dict[str, bool], bias: float,
                range_mode: str = "raw") -> AnyAmberOptions:
        base = AnyAmberOptions(range_mode=range_mode)
        flags: dict[str, Any] = dict(stages)
        return replace(base, pgo=replace(base.pgo, bias=bias), **flags)

    def factory(self, name: str, case: Any, bias: float) -> Callable[[], AnyAmberTracker]:
        variant, stages = _parse(name)
        model = self._tuned(variant, case, bias)
        opts = self._options(stages, bias)
        return lambda: AnyAmberTracker(model, opts)

    def _options(self, stages: dict[str, bool], bias: float) -> AnyAmberOptions:
        o = self.options(stages, bias, self.range_mode)
        return replace(o, pgo=replace(o.pgo, association=self.association))
