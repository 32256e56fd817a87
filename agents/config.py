"""Training configuration: one frozen dataclass read strictly from YAML.

``configs/train/<name>.yaml`` holds the fields of :class:`TrainConfig`; unknown keys and bad
values raise ``ValueError`` naming the field, the value and what is allowed (ranges and choices
declared on the fields, :mod:`amber_env.checked`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from amber_env.checked import Checked, choice, flag, num

__all__ = ["TrainConfig", "load_train_config", "CONFIG_DIR"]

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs" / "train"
EXTRACTORS = ("deepsets", "attention")


def _check_teacher_spec(spec: str) -> None:
    """ValueError unless ``spec`` is a valid scripted spec or names an SB3 .zip."""
    from .specs import scripted_escape
    try:
        scripted = scripted_escape(spec) is not None
    except ValueError as err:
        raise ValueError(f"TrainConfig.dagger_teacher={spec!r}: {err}") from None
    if not scripted and not spec.endswith(".zip"):
        raise ValueError(f"TrainConfig.dagger_teacher={spec!r}; allowed None, 'scripted', "
                         "'scripted:escape=RAD' or a path to an SB3 .zip")


@dataclass(frozen=True)
class TrainConfig(Checked):
    """PPO on a swarm scenario with a tracker in the loop; one policy shared by every robot.

    ``init_policy`` starts from a saved policy's weights (e.g. fine-tune an oracle policy with
    a tracker in the loop); the first ``critic_warmup`` timesteps then train only its value
    function (:class:`~agents.callbacks.CriticWarmupCallback`). ``robots`` is the robot count
    of each curriculum stage (one entry: no curriculum); the policy sees ``slots`` agent slots
    throughout (copies x robots, padded dead slots), so ``slots`` must be at least the
    largest stage. ``neighbours`` is the padded neighbour-slot count the policy sees (the
    env's ``task.neighbours``). ``validate_every`` > 0 validates the policy every that many
    timesteps at the last stage (``validate_episodes`` deterministic episodes of the
    scenario's own length, seeds from ``validate_seed``, disjoint from ``amber evaluate``'s
    1000..) and saves the best one at ``save_path``, the last one beside it as ``*_last.zip``
    (:class:`~agents.callbacks.ValidationCallback`). ``bc_episodes`` > 0 first clones the
    scripted controller into the policy (that many episodes per robot count, ``bc_epochs``
    passes at ``bc_learning_rate``; :mod:`agents.bc`), after ``init_policy`` if one is set.
    ``guide_epochs`` > 0 keeps the scripted controller as a teacher during PPO: after every
    update, that many passes of the same fit on the rollout's own observations, Adam at
    ``guide_learning_rate`` (:class:`~agents.bc.GuideCallback`). ``dagger_rounds`` > 0
    trains the policy by privileged imitation with the tracker in the loop before PPO: the
    policy acts on its estimates and ``dagger_teacher`` (an SB3 zip, ``"scripted"`` or
    ``"scripted:escape=RAD"``), acting on the simulator's truth (``dagger_teacher_view:
    truth``) or on the same estimates (``estimate``), labels its states; ``dagger_episodes``
    episodes per round and robot count, teacher-driven steps with probability
    ``dagger_beta ** round``, ``dagger_epochs`` passes over the aggregated data at
    ``dagger_learning_rate`` (:mod:`agents.dagger`). ``lockstep`` steps the vec env's copies
    with their trackers in one batch (:class:`~agents.vec_env.SwarmVecEnv`; faster with a
    tracker in the loop, the same transitions up to float rounding). Every ``checkpoint_every``
    timesteps the policy is saved atomically as ``checkpoint.zip`` in the run's directory;
    ``keep_checkpoints`` keeps each one as ``checkpoint_<timesteps>.zip`` as well (to evaluate
    the policy against training time: ``curve.csv`` has the wall time of every rollout).
    """

    name: str = "run"
    scenario: str = "cluttered_lab"
    env: dict[str, Any] = field(default_factory=dict)
    robots: tuple[int, ...] = (4,)
    slots: int = num(16, 1, integer=True)
    tracker: str = "oracle"
    tracker_kwargs: dict[str, Any] = field(default_factory=dict)
    covariance_features: bool = False
    lockstep: bool = flag(False)
    neighbours: int = num(4, 0, integer=True)
    seed: int = num(0, 0, integer=True)
    total_timesteps: int = num(1_000_000, 0, integer=True)
    learning_rate: float = num(3e-4, 0.0, lo_open=True, finite=True)
    n_steps: int = num(128, 1, integer=True)
    batch_size: int = num(1024, 1, integer=True)
    n_epochs: int = num(5, 1, integer=True)
    gamma: float = num(0.98, 0.0, 1.0)
    gae_lambda: float = num(0.95, 0.0, 1.0)
    ent_coef: float = num(0.0, 0.0, finite=True)
    clip_range: float = num(0.2, 0.0, lo_open=True, finite=True)
    log_std_init: float = num(-0.5, finite=True)
    normalize_reward: bool = True
    extractor: str = choice("deepsets", *EXTRACTORS)
    hidden: int = num(64, 1, integer=True)
    features_dim: int = num(128, 1, integer=True)
    curriculum_threshold: float = num(0.8, 0.0, 1.0)
    curriculum_window: int = num(20, 1, integer=True)
    checkpoint_every: int = num(100_000, 1, integer=True)
    keep_checkpoints: bool = flag(False)
    out_dir: str = "out/train"
    save_path: str | None = None
    init_policy: str | None = None
    critic_warmup: int = num(0, 0, integer=True)
    validate_every: int = num(0, 0, integer=True)
    validate_episodes: int = num(10, 1, integer=True)
    validate_seed: int = num(5000, 0, integer=True)
    bc_episodes: int = num(0, 0, integer=True)
    bc_epochs: int = num(30, 1, integer=True)
    bc_learning_rate: float = num(1e-3, 0.0, lo_open=True, finite=True)
    guide_epochs: int = num(0, 0, integer=True)
    guide_learning_rate: float = num(1e-4, 0.0, lo_open=True, finite=True)
    dagger_teacher: str | None = None
    dagger_teacher_view: str = choice("truth", "truth", "estimate")
    dagger_rounds: int = num(0, 0, integer=True)
    dagger_episodes: int = num(10, 1, 100, integer=True)
    dagger_beta: float = num(0.5, 0.0, 1.0)
    dagger_epochs: int = num(10, 1, integer=True)
    dagger_learning_rate: float = num(3e-4, 0.0, lo_open=True, finite=True)

    def _check(self) -> None:
        try:
            object.__setattr__(self, "robots", tuple(int(r) for r in self.robots))
        except (TypeError, ValueError):
            raise ValueError(f"TrainConfig.robots={self.robots!r} must be a list of ints") from None
        if not self.robots or min(self.robots) < 2:
            raise ValueError(f"TrainConfig.robots={self.robots!r}: need >= 1 stage, each >= 2")
        if self.slots < max(self.robots):
            raise ValueError(f"TrainConfig.slots={self.slots!r} must be >= max(robots)="
                             f"{max(self.robots)}")
        if self.critic_warmup and not self.init_policy:
            raise ValueError(f"TrainConfig.critic_warmup={self.critic_warmup!r} needs "
                             "init_policy: it protects a loaded policy (0 without one)")
        if self.dagger_rounds and not self.dagger_teacher:
            raise ValueError(f"TrainConfig.dagger_rounds={self.dagger_rounds!r} needs "
                             "dagger_teacher: an SB3 zip, 'scripted' or 'scripted:escape=RAD'")
        if self.dagger_teacher is not None:
            _check_teacher_spec(str(self.dagger_teacher))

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
