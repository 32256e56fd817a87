"""The command line, the demo and the examples at tiny sizes."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from amber.cli import main as cli_main
from amber.demo import main as demo_main

ROOT = Path(__file__).parents[1]


def test_bench_env_json(tmp_path):
    out = tmp_path / "bench.json"
    assert cli_main(["bench", "env", "--robots", "2,16", "--seconds", "0.05", "--repeats", "2",
                     "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    systems = {(r["system"], r["robots"]) for r in res["results"]}
    assert {("amber", 2), ("amber", 16), ("mpe2", 3), ("mpe2", 10)} <= systems
    assert all(r["agent_steps_per_s"] > 0 and r["batch"] == 1 for r in res["results"])
    assert res["ratio_amber16_over_mpe2_10"] > 0


def test_bench_tracker_json(tmp_path):
    """``amber bench tracker`` (Table IV): every module and the total per robot count, the PGO
    tracker on the same frames, and the solver path recorded."""
    out = tmp_path / "tracker.json"
    assert cli_main(["bench", "tracker", "--robots", "3", "--frames", "8", "--json",
                     str(out)]) == 0
    res = json.loads(out.read_text())
    modules = {r["module"] for r in res["results"] if r["robots"] == 3}
    assert {"gru", "problem", "cpgo", "egat", "rpgo", "total", "pgo-total",
            "pgo-joint-total"} <= modules
    ms = {r["module"]: r["ms"] for r in res["results"]}
    assert all(v > 0 for v in ms.values()) and ms["total"] >= ms["egat"]
    assert isinstance(res["pgo_compiled_kernels"], bool)


def test_demo_writes_gif_png_and_summary(tmp_path):
    summary = demo_main(steps=12, out_dir=tmp_path, gif_every=3)
    gif = Image.open(tmp_path / "demo.gif")
    assert gif.n_frames >= 2
    assert (tmp_path / "final.png").exists()
    assert 0.0 < summary["uwb"]["valid_fraction"] <= 1.0
    assert summary["camera"]["frames"] > 0
    assert summary["task"]["steps"] == 12
    assert summary["task"]["tracker_in_loop"] == "anyamber:range_mode=raw"  # shipped, by default


def test_cli_reports_bad_input():
    assert cli_main(["demo", "--robots", "99", "--steps", "2"]) == 2


def _load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_example_has_main_and_runs_tiny(tmp_path):
    names = sorted(p.stem for p in (ROOT / "examples").glob("*.py"))
    assert {"quickstart", "scripted_formation", "track_scene"} <= set(names)
    rows = _load("track_scene").main(scene="square", frames=10, methods="oracle,ekf")
    assert {r["method"] for r in rows} == {"oracle", "ekf"}
    _load("quickstart").main(robots=3, steps=5)
    _load("scripted_formation").main(robots=3, steps=5, out=str(tmp_path / "f.gif"))
    rows = _load("loop_headings").main(episodes=1, steps=5, methods="pgo")
    assert 0.0 <= rows["pgo"]["yaw_over_30deg"] <= 1.0
    res = _load("heading_corrections").main(episodes=1, steps=40, tracker="pgo",
                                            json_path=str(tmp_path / "hc.json"))
    assert len(res["success"]) == 1 and len(res["counts"]) == 8
    assert sum(r["n"] for r in res["counts"]) > 0  # 40 frames of the lab set some headings
    assert all(r["helpful"] + r["harmful"] <= r["n"] for r in res["counts"])
    out = tmp_path / "extra.json"
    rows = _load("extra_trajectories").main(scenes="square", count=2, frames=6,
                                            variants="pgo;pgo:revote_margin=null",
                                            json_path=str(out))
    assert [r["variant"] for r in rows] == ["pgo", "pgo:revote_margin=null"]
    assert all(len(r["rmse_m"]) == 2 and np.isfinite(r["mean_rmse_m"]) for r in rows)
    assert json.loads(out.read_text())["results"][0]["scene"] == "square"
    rows = _load("extra_trajectories").main(scenes="square", count=1, frames=6, variants="pgo",
                                            with_test=True)
    assert len(rows[0]["rmse_m"]) == 2 and rows[0]["with_test"]
    held = _load("extra_trajectories").main(scenes="square", count=1, frames=6, variants="pgo",
                                            skip=1)  # extra trajectory 2 only
    assert held[0]["skip"] == 1
    cut = _load("extra_trajectories").main(scenes="square", count=2, frames=6, variants="pgo",
                                           split="2,4")[0]
    assert cut["segments"] == [(0, 2), (2, 4), (4, 6)]
    whole = np.sqrt(np.mean(np.square(cut["segment_rmse_m"])))
    assert np.isclose(whole, np.sqrt(np.mean(np.square(cut["rmse_m"]))), rtol=1e-9)
    both = _load("extra_trajectories").main(scenes="square", count=2, frames=6, variants="pgo")
    assert held[0]["rmse_m"] == both[0]["rmse_m"][1:]  # skip 1 = the second of two
    fails = _load("formation_failures")
    res = fails.main(episodes=2, robots=3, max_steps=10, json_path=str(tmp_path / "ff.json"))
    assert [r["seed"] for r in res["episodes"]] == [1000, 1001]
    assert all(r["mean_floor_m"] >= 0.0 and r["max_floor_m"] >= r["mean_floor_m"] - 1e-12
               for r in res["episodes"])
    assert json.loads((tmp_path / "ff.json").read_text())["summary"] == res["summary"]
    for r in res["episodes"]:  # on the oracle a follower believes its true slot offset
        assert r["belief_error_m"] < 1e-5
        assert abs(r["believed_offset_m"] - r["mean_error_m"]) < 1e-4
    noisy = fails.main(tracker="noisy-oracle:sigma_m=0.3", episodes=1, robots=3, max_steps=10)
    assert noisy["episodes"][0]["belief_error_m"] > 0.05
    scripted = fails.main(policy="scripted:escape=1.5", episodes=1, robots=3, max_steps=10)
    assert scripted["policy"] == "scripted:escape=1.5" and len(scripted["episodes"]) == 1
    rows = [{"success": True, "mean_floor_m": 0.0, "max_floor_m": 0.0},
            {"success": False, "mean_floor_m": 0.1, "max_floor_m": 0.3},
            {"success": False, "mean_floor_m": 0.4, "max_floor_m": 0.9},
            {"success": False, "mean_floor_m": 0.0, "max_floor_m": 0.0}]
    s = fails.summarize(rows, tolerance=0.3)
    assert (s["success_rate"], s["blocked"], s["unwinnable"]) == (0.25, 0.5, 0.25)
    assert (s["failures"], s["failures_blocked"], s["failures_unwinnable"]) == (3, 2, 1)
    assert s["won_belief_error_m"] is None  # rows without the split: None, not 0
    rows[3]["pinned"] = rows[0]["pinned"] = True  # a won episode's pin is no failure
    assert fails.summarize(rows, tolerance=0.3)["failures_pinned"] == 1
    with pytest.raises(ValueError, match="formation task"):
        fails.main(episodes=1, scenario="open_field", max_steps=2)
    views = _load("formation_views").main(tracker="noisy-oracle:sigma_m=0.3", episodes=1,
                                          robots=3, max_steps=8)["summary"]
    assert all(f["median"] > 0.05 for f in views["belief_error_m"])  # 0.3 m noise shows
    assert all(f["median"] > 0.05 for f in views["leader_position_error_m"])
    assert all(f["mean"] < 1e-9 for f in views["compare"]["leader_position_error_m"])
    assert all(f["mean"] == 0.0 for f in views["compare"]["belief_error_m"])  # the oracle
    assert 0.0 <= views["leader_speed_dev"]["min"] <= views["leader_speed_dev"]["max"] <= 2.0
    speed = _load("range_odometry_speed").main(tracker="pgo", robots=3, repeats=0,
                                               equal_steps=20)["equality"]
    assert speed["checks"] > 0 and speed["max_diff"] < 1e-4
    diag = _load("association_diagnostics")
    rows = diag.main(study="start", scene="lab-los", count=0, frames=6, truth_frames="2")
    assert [r["variant"] for r in rows] == ["truth-first-2", "oracle-start"]
    assert all(np.isfinite(r["mean_rmse_m"]) for r in rows)
    rows = diag.main(study="labels", scene="lab-los", count=0, frames=6, robots="4")
    assert 0.0 <= rows[0]["recall"] <= 1.0 and rows[1]["ms_per_frame"] > 0
    rows = diag.main(study="in-loop", scene="lab-los", frames=6, specs="pgo")
    assert rows[0]["robot_detections"] >= rows[0]["right"] + rows[0]["wrong"]
    rows = diag.main(study="breakdown", robots="4", frames=5,
                     specs="handcraft@0.99;likelihood:robot_radius=0")
    assert [r["spec"] for r in rows] == ["handcraft@0.99", "likelihood:robot_radius=0"]
    rows = diag.main(study="reorient", scene="lab-los", count=0, frames=6, truth_frames="3")
    assert len(rows[0]["restarts"]) == 1
    rows = diag.main(study="loop-speed", robots="3", seconds=0.2, repeats=1)
    assert rows[0]["labels_on_steps_per_s"] > 0
    for n in names:
        assert hasattr(_load(n), "main"), n


def test_data_generate_and_bench_pgo_commands(tmp_path):
    assert cli_main(["data", "generate", "--config", str(ROOT / "configs/data/tiny.yaml"),
                     "--out", str(tmp_path / "c"), "--workers", "1"]) == 0
    manifest = json.loads((tmp_path / "c" / "manifest.json").read_text())
    assert len(manifest["shards"]) == 6
    out = tmp_path / "pgo.json"
    assert cli_main(["bench", "pgo", "--robots", "4", "--batches", "1,2", "--iterations", "2",
                     "--repeats", "1", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["results"]
    assert {r["solver"] for r in rows} == {"amber", "scipy"}
    assert all(r["ms_per_problem"] > 0 for r in rows)


def test_experiment_finetune_curve_tiny(tmp_path, monkeypatch):
    """``amber experiment finetune-curve`` at a tiny size: one trajectory, pretrained and
    scratch rows, ``--rpgo-prior`` reaching the tracker's options."""
    import amber_loc.experiments as ex
    seen = []
    real = ex.finetune

    def spy(model, seqs, opts, config=None, **kw):
        seen.append(opts.rpgo_prior)
        small = ex.FinetuneConfig(range_steps=0, matcher_steps=0, rounds=1, epochs=1,
                                  max_problems=8)
        return real(model, [s.slice(0, 20) for s in seqs], opts, small, **kw)
    monkeypatch.setattr(ex, "finetune", spy)
    out = tmp_path / "curve.json"
    assert cli_main(["experiment", "finetune-curve", "--scenes", "plane", "--counts", "1",
                     "--max-frames", "15", "--rpgo-prior", "egat", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())["results"]
    assert [(r["trajectories"], r["init"]) for r in rows] == [(1, "pretrained"), (1, "scratch")]
    assert all(np.isfinite(r["rmse_m"]) for r in rows) and seen == ["egat", "egat"]


def test_cli_choices_match_the_tracker_options():
    """The parser lists AnyAmberOptions' choices literally (building it imports no torch);
    they must stay the dataclass's."""
    import dataclasses

    from amber.cli import build_parser
    from amber_loc.trackers.anyamber import AnyAmberOptions
    allowed = {f.name: set(f.metadata["choices"]) for f in dataclasses.fields(AnyAmberOptions)
               if "choices" in f.metadata}
    sub = build_parser()._subparsers._group_actions[0].choices  # type: ignore[union-attr]
    curve = sub["experiment"]._subparsers._group_actions[0].choices["finetune-curve"]
    opts = {a.dest: a for p in (sub["eval"], curve) for a in p._actions}
    assert set(opts["range_mode"].choices) == allowed["range_mode"]
    assert set(opts["rpgo_prior"].choices) == allowed["rpgo_prior"]


def test_eval_bias_seed_and_pair_offsets_from_the_command_line(tmp_path):
    """``amber eval --bias-seed`` with ``pgo-pairs``: both rows land in the JSON, and the
    per-pair offsets beat the global bias when both trajectories share the radios."""
    out = tmp_path / "e.json"
    assert cli_main(["eval", "--scenarios", "square", "--methods", "pgo,pgo-pairs",
                     "--max-frames", "60", "--bias-seed", "777", "--json", str(out)]) == 0
    rows = {r["method"]: r["rmse_m"] for r in json.loads(out.read_text())["results"]}
    assert set(rows) == {"pgo", "pgo-pairs"} and rows["pgo-pairs"] < rows["pgo"]


def test_finetune_pair_offsets_flag_reaches_the_config(tmp_path, monkeypatch):
    """``amber finetune --pair-offsets`` sets ``FinetuneConfig.pair_offsets`` (the fitting
    itself is tested in tests/test_pair_offsets.py); without it, off."""
    import amber_loc.train.finetune as ft
    seen = []

    def spy(model, seq, options=None, config=None, **kw):
        seen.append(config.pair_offsets)
        return {"seconds": 0.0}
    monkeypatch.setattr(ft, "finetune", spy)
    for flag in (["--pair-offsets"], []):
        assert cli_main(["finetune", "--scene", "square", "--out", str(tmp_path / "m.pt"),
                         *flag]) == 0
    assert seen == [True, False]
