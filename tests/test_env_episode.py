"""A fine-tuning trajectory recorded in an env task scenario, and ``amber finetune --env``."""

import dataclasses

import numpy as np
import pytest

from amber.cli import main as cli_main
from amber_loc.data.env_episode import env_episode


def test_env_episode_records_the_scripted_task_deterministically():
    a = env_episode("cluttered_lab", 3, 11, frames=30)
    b = env_episode("cluttered_lab", 3, 11, frames=30)
    c = env_episode("cluttered_lab", 3, 12, frames=30)
    assert len(a) == 30 and a.meta["scenario"] == "cluttered_lab" and a.meta["robots"] == 3
    assert a.arrays["gt_position"].shape[:2] == (30, 3)
    for key in a.arrays:
        np.testing.assert_array_equal(a.arrays[key], b.arrays[key], err_msg=key)
    assert not np.array_equal(a.arrays["gt_position"], c.arrays["gt_position"])
    moved = np.linalg.norm(a.arrays["gt_position"][-1] - a.arrays["gt_position"][0], axis=1)
    assert moved.max() > 0.1  # the scripted controller drives the formation


def test_env_episode_defaults_to_the_scenario_length_and_refuses_bad_input():
    assert len(env_episode("cluttered_lab", 2, 0, max_steps=15)) == 15
    for kw, field in (({"robots": 0}, "robots=0"), ({"seed": -1}, "seed=-1"),
                      ({"frames": 1}, "frames=1"), ({"frames": 10_000}, "max_steps")):
        args = {"scenario": "cluttered_lab", "robots": 2, "seed": 0, **kw}
        with pytest.raises(ValueError, match=field):
            env_episode(**args)


def test_cli_finetune_env_writes_a_checkpoint(tmp_path, monkeypatch):
    import amber_loc.train.finetune as ft
    real, seen = ft.finetune, []

    def small(model, seq, opts, config=None, **kw):
        seen.append(len(seq))
        cfg = dataclasses.replace(config, range_steps=0, matcher_steps=0, max_problems=8)
        return real(model, seq, opts, cfg, **kw)
    monkeypatch.setattr(ft, "finetune", small)
    out = tmp_path / "ft.pt"
    assert cli_main(["finetune", "--env", "cluttered_lab", "--robots", "3", "--frames", "12",
                     "--rounds", "1", "--epochs", "1", "--out", str(out)]) == 0
    assert out.is_file() and seen == [12]
    assert cli_main(["finetune", "--env", "cluttered_lab", "--scene", "plane",
                     "--out", str(out)]) == 2
