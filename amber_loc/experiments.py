"""Paper-figure experiments that need more than one fine-tuning run (``amber experiment ...``).

* :func:`finetune_curve` (Fig. 2 counterpart): test RMSE of AnyAmber fine-tuned on 1..k
  trajectories of a scene, from the pretrained checkpoint and from random weights. Trajectory 1
  is the scene's ``finetune`` split; trajectory ``j > 1`` is the same scene simulated with seed
  ``finetune_seed + 7919 (j - 1)`` (never the test seed).
"""

from __future__ import annotations

from collections.abc import Callable
from collections.abc import Sequence as Seq
from dataclasses import replace
from typing import Any

from .data.scenes import load_scene, rollout
from .data.sequence import Sequence
from .evaluate import frame_errors, run_tracker
from .model import AnyAmberModel
from .suite import calibrate, scene_case
from .suite_anyamber import AnyAmberMethods
from .trackers.anyamber import ABLATIONS, AnyAmberTracker
from .train.finetune import FinetuneConfig, finetune

__all__ = ["finetune_trajectories", "finetune_curve"]

SEED_STRIDE = 7919


def finetune_trajectories(scene: str, count: int) -> list[Sequence]:
    """The scene's fine-tuning split plus ``count - 1`` more trajectories (module doc)."""
    sc = load_scene(scene)
    sp = sc.split("finetune")
    test_seed = sc.split("test").seed
    seeds = [sp.seed + SEED_STRIDE * j for j in range(count)]
    if test_seed in seeds:
        raise ValueError(f"scene {scene!r}: a fine-tuning seed equals the test seed {test_seed}")
    return [rollout(sc, s, sp.frames, name=f"{sc.name}/finetune{j}").sequence
            for j, s in enumerate(seeds)]


def finetune_curve(scenes: Seq[str], counts: Seq[int] = (1, 2, 3, 4, 5),
                   test_frames: int | None = 300, pretrained: str | None = None,
                   config: FinetuneConfig | None = None,
                   log: Callable[[str], None] = print,
                   rpgo_prior: str | None = None) -> list[dict[str, Any]]:
    """Rows ``{scene, trajectories, init, rmse_m}`` for init in (pretrained, scratch);
    ``rpgo_prior`` overrides :attr:`AnyAmberOptions.rpgo_prior` (fine-tuning and test)."""
    rows = []
    for scene in scenes:
        test = scene_case(scene, frames=test_frames).test
        pool = finetune_trajectories(scene, max(counts))
        bias = calibrate(pool[0]).bias
        opts = AnyAmberMethods.options(ABLATIONS["full"], bias)
        if rpgo_prior is not None:
            opts = replace(opts, rpgo_prior=rpgo_prior)
        for k in counts:
            for init in ("pretrained", "scratch"):
                model = (AnyAmberModel() if init == "scratch"
                         else AnyAmberModel.from_checkpoint(pretrained))
                finetune(model, pool[:k], opts, config, log=lambda s: None)
                rmse = frame_errors(run_tracker(AnyAmberTracker(model, opts), test), test).rmse
                rows.append({"scene": scene, "trajectories": int(k), "init": init,
                             "rmse_m": float(rmse)})
                log(f"  {scene}: {k} trajectories, {init}: {rmse:.3f} m")
    return rows
