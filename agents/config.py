"""Training configuration: one frozen dataclass read strictly from YAML.

``configs/train/<name>.yaml`` holds the fields of :class:`TrainConfig`; unknown keys and bad
values raise ``ValueError`` naming the field, the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

__all__ = ["TrainConfig", "load_train_config", "CONFIG_DIR"]

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs" / "train"
EXTRACTORS = ("deepsets", "attention")


@dataclass(frozen=True)
class TrainConfig:
    """PPO on a swarm scenario with a tracker in the loop; one policy shared by every robot.

    ``init_policy`` starts from a saved policy's weights (e.g. fine-tune an oracle policy with
    a tracker in the loop). ``robots`` is the robot count of each curriculum stage (one entry:
    no curriculum); the policy sees ``slots`` agent slots throughout (copies x robots, padded
    dead slots), so ``slots`` must be at least the largest stage. ``neighbours`` is the
    padded neighbour-slot count the policy sees (the env's ``task.neighbours``).
    """

    name: str = "run"
    scenario: str = "cluttered_lab"
    env: dict[str, Any] = field(default_factory=dict)
    robots: tuple[int, ...] = (4,)
    slots: int = 16
    tracker: str = "oracle"
    tracker_kwargs: dict[str, Any] = field(default_factory=dict)
    covariance_features: bool = False
    neighbours: int = 4
    seed: int = 0
    total_timesteps: int = 1_000_000
    learning_rate: float = 3e-4
    n_steps: int = 128
    batch_size: int = 1024
    n_epochs: int = 5
    gamma: float = 0.98
    gae_lambda: float = 0.95
    ent_coef: float = 0.0
    clip_range: float = 0.2
    log_std_init: float = -0.5
    normalize_reward: bool = True
    extractor: str = "deepsets"
    hidden: int = 64
    features_dim: int = 128
    curriculum_threshold: float = 0.8
    curriculum_window: int = 20
    checkpoint_every: int = 100_000
    out_dir: str = "out/train"
    save_path: str | None = None
    init_policy: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "robots", tuple(int(r) for r in self.robots))
        if not self.robots or min(self.robots) < 2:
            raise ValueError(f"TrainConfig.robots={self.robots!r}: need >= 1 stage, each >= 2")
        if self.slots < max(self.robots):
            raise ValueError(f"TrainConfig.slots={self.slots!r} must be >= max(robots)="
                             f"{max(self.robots)}")
        if self.extractor not in EXTRACTORS:
            raise ValueError(f"TrainConfig.extractor={self.extractor!r}; allowed {EXTRACTORS}")
        for name in ("total_timesteps", "n_steps", "batch_size", "n_epochs", "hidden",
                     "features_dim", "curriculum_window", "checkpoint_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"TrainConfig.{name}={v!r} must be an int >= 1")
        if not 0.0 <= self.curriculum_threshold <= 1.0:
            raise ValueError(f"TrainConfig.curriculum_threshold={self.curriculum_threshold!r} "
                             "must lie in [0, 1]")
        if self.neighbours < 0:
            raise ValueError(f"TrainConfig.neighbours={self.neighbours!r} must be >= 0")

    def env_kwargs(self, robots: int) -> dict[str, Any]:
        """Keyword arguments of ``swarm_v0.parallel_env`` for one stage."""
        kw = dict(self.env)
        kw.setdefault("task", {})
        task = dict(kw["task"]) if isinstance(kw["task"], dict) else {"name": kw["task"]}
        task["neighbours"] = self.neighbours
        kw["task"] = task
        return {**kw, "num_robots": robots}

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["robots"] = list(self.robots)
        return d


def load_train_config(path: str | Path, **overrides: Any) -> TrainConfig:
    """A :class:`TrainConfig` from a YAML file (or a name in ``configs/train/``)."""
    p = Path(path)
    if not p.exists() and (CONFIG_DIR / f"{path}.yaml").exists():
        p = CONFIG_DIR / f"{path}.yaml"
    if not p.exists():
        raise ValueError(f"train config {str(path)!r} not found (nor in {CONFIG_DIR})")
    data = yaml.safe_load(p.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"train config {p} must be a mapping, got {type(data).__name__}")
    data.update(overrides)
    allowed = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise ValueError(f"train config {p}: unknown keys {unknown}; allowed {sorted(allowed)}")
    return TrainConfig(**data)
