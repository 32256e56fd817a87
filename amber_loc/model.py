"""The AnyAmber network as one module, and its checkpoint format.

:class:`AnyAmberModel` holds the two learned parts of the tracker (paper Fig. 3): the
sensor-embedded GRU range filter (:class:`~amber_loc.nn.RangeFilter`) and the heterogeneous EGAT
localizer (:class:`~amber_loc.nn.HeteroEGAT`). The pose-graph optimizers (CPGO, RPGO) have no
weights; they live in :class:`~amber_loc.trackers.anyamber.AnyAmberTracker`.

Checkpoint (a ``torch.save`` dict, written atomically)::

    {"format": "anyamber-checkpoint", "version": 1,
     "range_filter_config": {...}, "range_filter_state": {...},
     "egat_config": {...}, "egat_state": {...},
     "sensor_table": None | {"num_anchors", "num_robots", "tags_per_robot"},
     "train_info": {...}}

``sensor_table`` is set by fine-tuning with sensor embeddings: embedding row ``k`` then belongs
to sensor id ``k`` of that deployment (anchors ``0..A-1``, tag ``t`` of robot ``i`` at
``A + i*T + t``), and :meth:`AnyAmberModel.check_layout` refuses a frame of another layout with
an error naming what differs. A pretrained (sensor-agnostic) checkpoint accepts any layout.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
from pathlib import Path
from typing import Any

import torch
from torch import nn

from amber_env.atomic import atomic_write
from amber_env.measurements import SensorLayout

from .nn.egat import EGATConfig, HeteroEGAT
from .nn.range_filter import RangeFilter, RangeFilterConfig

__all__ = ["AnyAmberModel", "CHECKPOINT_FORMAT", "CHECKPOINT_VERSION", "PRETRAINED_PATH",
           "sensor_table"]

CHECKPOINT_FORMAT = "anyamber-checkpoint"
PRETRAIN_FORMAT = "anyamber-pretrained"  # what `amber pretrain` writes (same fields)
CHECKPOINT_VERSION = 1
PRETRAINED_PATH = Path(__file__).parent / "checkpoints" / "anyamber_pretrained.pt"


def sensor_table(layout: SensorLayout) -> dict[str, int]:
    """The id table of a deployment: what sensor id ``k`` means is fixed by these counts."""
    return {"num_anchors": int(layout.num_anchors), "num_robots": int(layout.num_robots),
            "tags_per_robot": int(layout.tags_per_robot)}


def _egat_config(d: dict[str, Any]) -> EGATConfig:
    known = {f.name for f in dataclasses.fields(EGATConfig)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"checkpoint egat_config has unknown keys {unknown}; this version "
                         f"knows {sorted(known)}: the checkpoint is from another version")
    fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    return EGATConfig(**fields)


class AnyAmberModel(nn.Module):
    """Range filter + EGAT. Constructor is pure (random init); weights load through
    :meth:`from_checkpoint`.

    Args:
        range_config: :class:`RangeFilterConfig` (default: paper sizes).
        egat_config: :class:`EGATConfig` (default: paper sizes).
    """

    def __init__(self, range_config: RangeFilterConfig | None = None,
                 egat_config: EGATConfig | None = None) -> None:
        super().__init__()
        self.range_filter = RangeFilter(range_config)
        self.egat = HeteroEGAT(egat_config)
        self.sensor_table: dict[str, int] | None = None
        self.train_info: dict[str, Any] = {}
        self.matcher: Any = None  # an optional MatchingNetwork, fine-tuned with the rest
        # per-pair range offsets beyond the global bias, fitted in fine-tuning
        # (FinetuneConfig.pair_offsets; :class:`~.trackers.pair_offsets.PairOffsets`), or None
        self.pair_offsets: Any = None

    def attach_matcher(self, path: str | os.PathLike | None = None) -> AnyAmberModel:
        """Carry a copy of the bearing matching network (default: the shipped one) so that it
        is fine-tuned and saved with this model; returns self."""
        from .matching.matcher import DEFAULT_CHECKPOINT
        from .nn.matching import MatchingNetwork
        self.matcher = MatchingNetwork.from_checkpoint(path or DEFAULT_CHECKPOINT)
        return self

    def __repr__(self) -> str:
        n = sum(p.numel() for p in self.parameters())
        table = "any layout" if self.sensor_table is None else str(self.sensor_table)
        return (f"AnyAmberModel({self.range_filter!r}, {self.egat!r}, sensors={table}, "
                f"params={n})")

    # -- layout ---------------------------------------------------------------------------------
    def check_layout(self, layout: SensorLayout) -> None:
        """With fine-tuned sensor embeddings, raise ``ValueError`` if the layout is not the one
        they were tuned on or has more sensor ids than the embedding table."""
        if self.sensor_table is None or not self.range_filter.use_sensor_embeddings:
            return
        rows = self.range_filter.config.num_sensor_ids
        if layout.num_sensors > rows:
            raise ValueError(f"the frame has {layout.num_sensors} sensor ids but the range "
                             f"filter's embedding table has {rows} rows (num_sensor_ids); "
                             "train a model with a larger RangeFilterConfig.num_sensor_ids")
        have = sensor_table(layout)
        diff = {k: (self.sensor_table.get(k), v) for k, v in have.items()
                if self.sensor_table.get(k) != v}
        if diff:
            text = ", ".join(f"{k}: checkpoint {a} vs frame {b}" for k, (a, b) in diff.items())
            raise ValueError(f"checkpoint sensor embeddings were fine-tuned on another sensor "
                             f"layout ({text}); fine-tune on this deployment or use the "
                             "pretrained checkpoint")

    # -- checkpoints ----------------------------------------------------------------------------
    def checkpoint(self, **train_info: Any) -> dict[str, Any]:
        info = {**self.train_info, **train_info}
        return {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
                "range_filter_config": self.range_filter.config_dict(),
                "range_filter_state": self.range_filter.state_dict(),
                "range_filter_embeddings": bool(self.range_filter.use_sensor_embeddings),
                "egat_config": dataclasses.asdict(self.egat.config),
                "egat_state": self.egat.state_dict(),
                "sensor_table": self.sensor_table, "train_info": info,
                "matcher_config": (None if self.matcher is None
                                   else dataclasses.asdict(self.matcher.config)),
                "matcher_state": None if self.matcher is None else self.matcher.state_dict(),
                "pair_offsets": (None if self.pair_offsets is None
                                 else self.pair_offsets.to_dict())}

    def save(self, path: str | os.PathLike, **train_info: Any) -> Path:
        """Write the checkpoint atomically (no half-written file survives a crash)."""
        obj = self.checkpoint(**train_info)
        return atomic_write(path, lambda p: torch.save(obj, p))

    @classmethod
    def from_state(cls, ckpt: dict[str, Any], source: str = "checkpoint") -> AnyAmberModel:
        if not isinstance(ckpt, dict) or ckpt.get("format") not in (CHECKPOINT_FORMAT,
                                                                    PRETRAIN_FORMAT):
            raise ValueError(f"{source} is not an AnyAmber checkpoint (format "
                             f"{ckpt.get('format') if isinstance(ckpt, dict) else type(ckpt)})")
        if ckpt.get("version") != CHECKPOINT_VERSION:
            raise ValueError(f"{source} has checkpoint version {ckpt.get('version')}; this "
                             f"library reads version {CHECKPOINT_VERSION}")
        model = cls(RangeFilter.from_config(ckpt["range_filter_config"]).config,
                    _egat_config(ckpt["egat_config"]))
        for name, part in (("range_filter", model.range_filter), ("egat", model.egat)):
            missing, unexpected = part.load_state_dict(ckpt[f"{name}_state"], strict=False)
            if missing or unexpected:
                raise ValueError(f"{source}: {name} weights do not match this architecture "
                                 f"(missing {list(missing)[:5]}, unexpected "
                                 f"{list(unexpected)[:5]})")
        model.range_filter.set_sensor_embeddings(bool(ckpt.get("range_filter_embeddings")))
        model.sensor_table = ckpt.get("sensor_table")
        if ckpt.get("matcher_state") is not None:
            from .nn.matching import MatchingConfig, MatchingNetwork
            cfg: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v
                                   for k, v in ckpt["matcher_config"].items()}
            model.matcher = MatchingNetwork(MatchingConfig(**cfg))
            model.matcher.load_state_dict(ckpt["matcher_state"])
            model.matcher.eval()
        model.train_info = dict(ckpt.get("train_info") or {})
        if ckpt.get("pair_offsets") is not None:  # (absent from older checkpoints: None)
            from .trackers.pair_offsets import PairOffsets
            model.pair_offsets = PairOffsets.from_dict(ckpt["pair_offsets"])
        return model

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike | None = None) -> AnyAmberModel:
        """Load ``path`` (default: the pretrained checkpoint shipped in the package)."""
        p = Path(PRETRAINED_PATH if path is None else path)
        if not p.is_file():
            raise ValueError(f"checkpoint {str(p)!r} does not exist"
                             + ("; the package ships none yet: run `amber pretrain`"
                                if path is None else ""))
        try:
            ckpt = torch.load(p, map_location="cpu", weights_only=False)
        except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as err:
            raise ValueError(f"{str(p)!r} cannot be read as a checkpoint: {err}") from err
        return cls.from_state(ckpt, source=str(p))
