"""agents: the slot VecEnv, the set extractor, PPO learning, seeding, curriculum, checkpoints,
evaluation and the CLI at tiny sizes."""

import json

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from agents.callbacks import (
    CriticWarmupCallback,
    CurriculumCallback,
    ProgressCallback,
    ValidationCallback,
    atomic_save,
    value_parameter_names,
)
from agents.config import CONFIG_DIR, TrainConfig, load_train_config
from agents.evaluate import (
    PolicyRunner,
    evaluate,
    mean_interval,
    parse_env_overrides,
    parse_tracker,
    validate,
    wilson_interval,
)
from agents.policy import NeighbourSetExtractor
from agents.train import make_env_fn, make_model, make_vec_env, train
from agents.vec_env import SwarmVecEnv, obs_dim
from amber.cli import main as cli_main
from amber_env import swarm_v0

pytestmark = pytest.mark.usefixtures("torch_one_thread")  # conftest


def _tiny(tmp_path, **kw):
    return load_train_config("tiny", out_dir=str(tmp_path), save_path=str(tmp_path / "m.zip"),
                             **kw)


def _params(model):
    return {k: v.detach().clone() for k, v in model.policy.state_dict().items()}


def test_config_is_strict(tmp_path):
    with pytest.raises(ValueError, match="unknown keys"):
        _tiny(tmp_path, bogus=1)
    with pytest.raises(ValueError, match="extractor"):
        TrainConfig(extractor="mlp")
    with pytest.raises(ValueError, match="slots"):
        TrainConfig(robots=(2, 16), slots=8)
    for name in ("formation_4_oracle", "formation_4_pgo", "formation_4_anyamber", "curriculum",
                 "tiny"):
        assert load_train_config(name).name.startswith(name.split("_4")[0])


@pytest.mark.parametrize("path", sorted(CONFIG_DIR.glob("*.yaml")), ids=lambda p: p.stem)
def test_every_train_config_loads_and_builds_its_env(path):
    """Every committed train config (discovered, as the scenario tests discover scenarios)
    parses strictly and its env overrides build the env of its first stage."""
    cfg = load_train_config(path)
    assert cfg.name == path.stem
    env = swarm_v0.parallel_env(cfg.scenario, **cfg.env_kwargs(cfg.robots[0]))
    obs, _ = env.reset(seed=0)
    assert len(obs) == cfg.robots[0]
    env.close()


def test_vec_env_slots_padding_and_dead_slots(tmp_path):
    cfg = _tiny(tmp_path)
    venv = SwarmVecEnv(make_env_fn(cfg), slots=5, robots=2, k_max=4)
    venv.seed(0)
    obs = venv.reset()
    assert obs.shape == (5, obs_dim(4, False)) and venv.live_slots == 4
    assert not obs[4].any()  # dead slot
    assert not obs[:4, 16 + 5:].any()  # K=1 of the env padded to 4 empty slots
    for _ in range(45):
        obs, rew, done, infos = venv.step(np.zeros((5, 2), np.float32))
        assert rew[4] == 0 and not done[4]
        if done[:4].any():
            assert all("episode" in infos[s] and "terminal_observation" in infos[s]
                       for s in range(4))
    venv.set_robots(4)
    assert venv.reset().shape == (5, obs_dim(4, False)) and venv.live_slots == 4


def test_vec_env_in_lockstep_batches_the_copies_and_keeps_the_transitions(tmp_path):
    """``lockstep=True``: the copies are replicas of the first wrapper (one tracker batch per
    step) and give the transitions of the unbatched vec env (PGO in the loop, through an
    episode end and reset); a non-bool raises."""
    from dataclasses import replace

    from amber_loc.lockstep import batch_key
    cfg = replace(_tiny(tmp_path), tracker="pgo", env={"max_steps": 12})
    runs, members = [], []
    for lockstep in (False, True):
        venv = SwarmVecEnv(make_env_fn(cfg), slots=6, robots=2, k_max=4, lockstep=lockstep)
        venv.seed(3)
        seen = [venv.reset()]
        for t in range(16):
            obs, rew, done, _ = venv.step(np.full((6, 2), 0.3 * np.sin(t), np.float32))
            seen += [obs, rew[:, None], done[:, None]]
        runs.append(np.concatenate(seen, 1))
        assert len({batch_key(e.tracker) for e in venv.envs}) == 1
        members.append(venv.envs[0].estimate.info["batched"])
    assert members[1] == 3 * members[0]  # the three copies' trackers in one batch
    np.testing.assert_allclose(runs[1], runs[0], atol=1e-5)
    with pytest.raises(TypeError, match="lockstep"):
        SwarmVecEnv(make_env_fn(cfg), slots=6, robots=2, k_max=4, lockstep=1)


def test_extractor_is_permutation_invariant_and_ignores_empty_slots():
    import gymnasium
    space = gymnasium.spaces.Box(-50, 50, (obs_dim(4, True),), np.float32)
    for mode in ("deepsets", "attention"):
        fe = NeighbourSetExtractor(space, cov=True, mode=mode)
        x = torch.randn(3, space.shape[0])
        nb = x[:, 16:36].reshape(3, 4, 5)
        nb[:, :, 4] = torch.tensor([1.0, 1.0, 1.0, 0.0])
        x[:, 16:36] = nb.reshape(3, 20)
        perm = [2, 0, 1, 3]
        y = x.clone()
        y[:, 16:36] = nb[:, perm].reshape(3, 20)
        y[:, 38:42] = x[:, 38:42][:, perm]
        torch.testing.assert_close(fe(x), fe(y))
        z = x.clone()
        z[:, 31:35] = 7.0  # contents of the masked slot do not matter
        z[:, 41] = 3.0
        torch.testing.assert_close(fe(x), fe(z))


def test_tiny_ppo_learns(tmp_path):
    res = train(_tiny(tmp_path, total_timesteps=4096, learning_rate=1e-3), verbose=0)
    ret = [r["ep_return"] for r in res.curve if np.isfinite(r["ep_return"])]
    assert np.mean(ret[-3:]) > ret[0] + 2.0, ret
    assert res.path.exists() and res.path.with_suffix(".json").exists()
    assert (tmp_path / "tiny" / "curve.csv").exists()


def test_seeding_gives_the_same_first_update(tmp_path):
    def first_update(seed):
        cfg = _tiny(tmp_path, seed=seed, total_timesteps=256)
        model = make_model(cfg, make_vec_env(cfg))
        model.learn(256)
        return _params(model)
    a, b, c = first_update(3), first_update(3), first_update(4)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert any(not torch.equal(a[k], c[k]) for k in a)


def test_curriculum_stage_change_keeps_the_policy(tmp_path):
    cfg = _tiny(tmp_path, robots=[2, 4], slots=8, total_timesteps=512)
    venv = make_vec_env(cfg)
    model = make_model(cfg, venv)
    cb = CurriculumCallback(cfg.robots, threshold=0.0, window=1)
    cb.init_callback(model)
    policy, before = model.policy, _params(model)
    cb._switch(1)
    assert model.policy is policy and venv.robots == 4 and venv.num_envs == 8
    assert all(torch.equal(before[k], v) for k, v in _params(model).items())
    assert model._last_obs.shape == (8, obs_dim(cfg.neighbours, False))
    # in training: a stage with success >= 0 advances after its first finished episode
    model2 = make_model(cfg, make_vec_env(cfg))
    cb2 = CurriculumCallback(cfg.robots, threshold=0.0, window=1)
    policy2 = model2.policy
    model2.learn(8 * 64 * 2, callback=cb2)
    assert cb2.robots == 4 and model2.policy is policy2
    assert [h["robots"] for h in cb2.history] == [2.0, 4.0]


def test_a_curriculum_run_repeats_across_its_stage_change(tmp_path):
    """Multi-update determinism through a curriculum switch: the new stage's env copies are
    seeded from the run's seed (they drew OS entropy before), so two runs of one seed agree
    on every weight after updates at the second stage, and another seed does not."""
    def run(seed):
        cfg = _tiny(tmp_path, seed=seed, robots=[2, 4], slots=8, total_timesteps=8 * 64 * 4,
                    curriculum_threshold=0.0, curriculum_window=1)
        res = train(cfg, verbose=0)
        assert [s["robots"] for s in res.stages] == [2.0, 4.0]
        assert res.stages[1]["timesteps"] <= 8 * 64 * 2  # >= 2 updates at 4 robots
        return _params(res.model), [r["ep_return"] for r in res.curve]
    (a, ca), (b, cb), (c, _) = run(3), run(3), run(4)
    assert all(torch.equal(a[k], b[k]) for k in a) and ca == cb
    assert any(not torch.equal(a[k], c[k]) for k in a)


def test_critic_warmup_trains_only_the_value_function_then_everything(tmp_path):
    cfg = _tiny(tmp_path, total_timesteps=512, learning_rate=1e-3)
    model = make_model(cfg, make_vec_env(cfg))
    value = value_parameter_names(model.policy)
    assert value and all(k.startswith(("value_net", "mlp_extractor.value_net")) for k in value)
    before = _params(model)
    cb = CriticWarmupCallback(256)
    model.learn(256, callback=cb)  # one rollout, all of it in the warm-up
    after = _params(model)
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and changed <= value
    assert all(p.requires_grad for p in model.policy.parameters())  # released at its end
    model.learn(256, reset_num_timesteps=False, callback=CriticWarmupCallback(256))
    assert "action_net.weight" in {k for k, v in _params(model).items()
                                   if not torch.equal(after[k], v)}
    with pytest.raises(ValueError, match="timesteps"):
        CriticWarmupCallback(-1)
    with pytest.raises(ValueError, match="critic_warmup=512 needs init_policy"):
        TrainConfig(critic_warmup=512)


def test_save_load_round_trip_and_evaluate(tmp_path):
    cfg = _tiny(tmp_path, total_timesteps=256)
    model = make_model(cfg, make_vec_env(cfg))
    model.learn(256)
    path = atomic_save(model, tmp_path / "p.zip")
    loaded = PPO.load(path, device="cpu")
    x = np.random.default_rng(0).normal(size=(6, obs_dim(4, False))).astype(np.float32)
    np.testing.assert_array_equal(model.predict(x, deterministic=True)[0],
                                  loaded.predict(x, deterministic=True)[0])
    res = evaluate(path, ["oracle", "noisy-oracle:sigma_m=0.5"], episodes=2, robots=[2, 3],
                   max_steps=15)
    rows = res["results"]
    assert len(rows) == 4
    keys = {"policy", "tracker", "tracker_options", "robots", "episodes", "success_rate",
            "success_ci95", "return", "collisions", "rmse_m"}
    assert all(keys <= set(r) for r in rows)
    assert all(len(r["episode_success"]) == 2 and set(r["episode_success"]) <= {0, 1}
               and np.mean(r["episode_success"]) == r["success_rate"] for r in rows)
    assert rows[0]["rmse_m"] == pytest.approx(0.0, abs=1e-9)
    assert rows[1]["rmse_m"] > 0.3


def test_statistics_helpers():
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-3) and hi == pytest.approx(0.9433, abs=1e-3)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    m, lo, hi = mean_interval(np.array([1.0, 2.0, 3.0, np.nan]))
    assert m == 2.0 and lo < 2.0 < hi
    assert parse_tracker("noisy-oracle:sigma_m=0.5") == ("noisy-oracle", {"sigma_m": 0.5})
    with pytest.raises(ValueError):
        parse_tracker("pgo:iterations")


def test_cli_train_evaluate_and_bench_loop(tmp_path):
    save = tmp_path / "cli.zip"
    assert cli_main(["train", "--config", "tiny", "--timesteps", "256", "--save", str(save),
                     "--quiet"]) == 0
    out = tmp_path / "ev.json"
    assert cli_main(["evaluate", "--policy", str(save), "--trackers", "oracle", "--episodes",
                     "1", "--robots", "2", "--max-steps", "5", "--json", str(out),
                     "--plots", str(tmp_path), "--quiet"]) == 0
    assert json.loads(out.read_text())["results"][0]["episodes"] == 1
    assert (tmp_path / "success_vs_tracker.png").exists()
    out = tmp_path / "bench.json"
    assert cli_main(["bench", "loop", "--robots", "3", "--tracker", "oracle", "--seconds",
                     "0.2", "--repeats", "1", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    assert {r["system"] for r in res["results"]} == {"plain", "wrapped"}
    assert res["ratio_wrapped_over_plain"] > 0
    assert cli_main(["train", "--config", "nope-not-a-config"]) == 2


def test_bench_loop_rounds_are_whole_episodes_by_default():
    """``amber bench loop``'s default round is one whole episode: the plain and the wrapped env,
    stepped with the same actions from the same seed, cover the same steps (the wrapper changes
    observations only), which a timed round would not; bad sizes raise."""
    from agents.bench import run_loop_bench
    res = run_loop_bench(robots=2, tracker="oracle", repeats=2)
    plain, wrapped = res["results"]
    assert res["round"] == "episode" and res["seconds"] is None and res["tracker_options"] == {}
    assert plain["steps"] == wrapped["steps"] and min(plain["steps"]) > 1
    assert len(wrapped["rounds"]) == 2 and res["ratio_wrapped_over_plain"] > 0
    with pytest.raises(ValueError, match="seconds"):
        run_loop_bench(robots=2, tracker="oracle", seconds=0.0)
    with pytest.raises(ValueError, match="repeats"):
        run_loop_bench(robots=2, tracker="oracle", repeats=0)
    with pytest.raises(ValueError, match="envs"):
        run_loop_bench(robots=2, tracker="oracle", envs=0)


def test_bench_loop_with_several_envs_counts_every_copy():
    """``envs=2``: two copies side by side, their PGO trackers in one batch; a round is one
    episode of each, so each system covers twice an episode's steps."""
    from agents.bench import run_loop_bench
    res = run_loop_bench(robots=2, tracker="pgo:start_hypotheses=1", repeats=1, envs=2,
                         scenario="open_field")
    plain, wrapped = res["results"]
    assert res["envs"] == 2 and plain["steps"] == wrapped["steps"]
    one = run_loop_bench(robots=2, tracker="oracle", repeats=1, scenario="open_field")
    assert plain["steps"][0] == 2 * one["results"][0]["steps"][0]


def test_evaluate_with_workers_gives_the_serial_results():
    """``evaluate(workers=2)``: episodes in two spawned processes give the serial run's rows,
    episode for episode (an episode depends only on its seed); bad counts raise."""
    kw = dict(episodes=3, robots=[2], max_steps=25, seed=7)
    serial = evaluate("scripted", ["pgo", "noisy-oracle"], **kw)
    parallel = evaluate("scripted", ["pgo", "noisy-oracle"], workers=2, **kw)
    for a, b in zip(serial["results"], parallel["results"], strict=True):
        a.pop("wall_s"), b.pop("wall_s")
        assert a == b
    assert serial["results"][0]["rmse_m"] > 0  # a tracker that errs: the check can fail
    pgo, noisy = parallel["results"]  # the options each tracker got, from the workers too
    assert set(pgo["tracker_options"]) == {"bias"} and 0.1 < pgo["tracker_options"]["bias"] < 0.2
    assert noisy["tracker_options"] == {}
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="workers"):
            evaluate("scripted", ["pgo"], workers=bad, **kw)
    for bad in (4, "4", [4.0], [True]):  # a bare int is the usual slip for robots=[4]
        with pytest.raises(TypeError, match=r"robots=.* must be a list of robot counts"):
            evaluate("scripted", ["pgo"], episodes=1, robots=bad)
    with pytest.raises(ValueError, match=r"robots=0 must be an integer >= 1"):
        evaluate("scripted", ["pgo"], episodes=1, robots=[0])


def test_evaluate_in_lockstep_gives_the_one_by_one_rows():
    """``evaluate(lockstep=2)``: three episodes two at a time (the last alone), the PGO trackers
    of the copies batched, give the one-by-one rows here (equal up to rounding by contract);
    the noisy oracle's seeded errors too; bad counts raise."""
    kw = dict(episodes=3, robots=[2], max_steps=25, seed=7)
    one = evaluate("scripted", ["pgo", "noisy-oracle"], **kw)
    two = evaluate("scripted", ["pgo", "noisy-oracle"], lockstep=2, **kw)
    assert (one["lockstep"], two["lockstep"]) == (1, 2)
    for a, b in zip(one["results"], two["results"], strict=True):
        a.pop("wall_s"), b.pop("wall_s")
        for key in ("return", "rmse_m", "collisions"):
            assert b[key] == pytest.approx(a[key], rel=1e-6)
        assert b["episode_success"] == a["episode_success"]
        assert b["tracker_options"] == a["tracker_options"]
    for bad in (0, 2.0, False):
        with pytest.raises(ValueError, match="lockstep"):
            evaluate("scripted", ["pgo"], lockstep=bad, **kw)


def test_scripted_baseline_policy_runs_on_estimates():
    """``--policy scripted``: the scripted controller on the wrapper's observations; ground
    truth holds the formation better than a 1 m noisy belief."""
    res = evaluate("scripted", ["oracle", "noisy-oracle:sigma_m=1.0"], episodes=2, robots=[3],
                   max_steps=120)
    oracle, noisy = res["results"]
    assert oracle["policy"] == "scripted" and oracle["rmse_m"] == pytest.approx(0.0, abs=1e-9)
    assert oracle["return"] > noisy["return"] + 10


def test_evaluate_env_overrides_reach_the_env(tmp_path):
    """``amber evaluate --env KEY=VALUE``: dotted config overrides, parsed as YAML scalars, reach
    the evaluated env (a 1 m UWB noise makes PGO's RMSE grow) and the JSON; bad ones raise."""
    assert parse_env_overrides(["task.feasible_turns=false", "uwb.noise_std=0.2"]) == {
        "task.feasible_turns": False, "uwb.noise_std": 0.2}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_env_overrides(["task.feasible_turns"])
    kw = dict(episodes=1, robots=[3], max_steps=30, scenario="anchored_lab")
    base = evaluate("scripted", ["pgo"], **kw)
    noisy = evaluate("scripted", ["pgo"], env={"uwb.noise_std": 1.0}, **kw)
    assert noisy["env_overrides"] == {"uwb.noise_std": 1.0} and "env_overrides" not in base
    assert noisy["results"][0]["rmse_m"] > base["results"][0]["rmse_m"] + 0.1
    with pytest.raises(ValueError, match="no_such_field"):
        evaluate("scripted", ["oracle"], env={"task.no_such_field": 1}, **kw)
    out = tmp_path / "ev.json"
    assert cli_main(["evaluate", "--policy", "scripted", "--trackers", "oracle", "--episodes",
                     "1", "--robots", "2", "--max-steps", "5", "--env",
                     "task.feasible_turns=true", "--json", str(out), "--quiet"]) == 0
    assert json.loads(out.read_text())["env_overrides"] == {"task.feasible_turns": True}


def test_progress_curve_write_is_atomic_under_a_concurrent_run(tmp_path):
    """Two runs of one config share ``out_dir``: a fixed temporary name (``curve.tmp``) let
    one run's rename pull the file from under the other (session 17); now each write uses
    its own temporary file and leaves none behind."""
    cb = ProgressCallback(tmp_path)
    (tmp_path / "curve.tmp").mkdir()  # another run's temporary file in the way
    cb.rows = [dict.fromkeys(ProgressCallback.FIELDS, 1.0)]
    cb._write()
    cb.rows.append(dict.fromkeys(ProgressCallback.FIELDS, 2.0))
    cb._write()
    lines = (tmp_path / "curve.csv").read_text().splitlines()
    assert lines[0].split(",") == list(ProgressCallback.FIELDS) and len(lines) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["curve.csv", "curve.tmp"]


def test_validation_keeps_the_best_policy(tmp_path):
    """Success first, return on ties; only a better row saves, and what it saves is the
    policy that was validated."""
    cfg = _tiny(tmp_path, total_timesteps=256 * 5)
    model = make_model(cfg, make_vec_env(cfg))
    scores = iter([(0.2, -5.0), (0.5, -9.0), (0.5, -4.0), (0.1, 0.0), (0.5, -4.0)])
    seen = []

    def fake(m):
        seen.append(_params(m))
        s, r = next(scores)
        return {"success_rate": s, "return": r}
    cb = ValidationCallback(fake, every=256, path=tmp_path / "best.zip")
    model.learn(256 * 5, callback=cb)
    assert [h["best"] for h in cb.history] == [1.0, 1.0, 1.0, 0.0, 0.0]
    saved = PPO.load(tmp_path / "best.zip", device="cpu").policy.state_dict()
    assert all(torch.equal(saved[k], seen[2][k]) for k in saved)
    assert not all(torch.equal(seen[2][k], seen[4][k]) for k in saved)  # training went on
    with pytest.raises(ValueError, match="every=0"):
        ValidationCallback(fake, every=0, path=tmp_path / "x.zip")


def test_train_with_validation_saves_best_and_last(tmp_path):
    cfg = _tiny(tmp_path, total_timesteps=1024, validate_every=512, validate_episodes=1,
                validate_seed=7)
    res = train(cfg, verbose=0)
    meta = json.loads((tmp_path / "m.json").read_text())
    hist = meta["validation"]
    assert [h["timesteps"] for h in hist] == [512.0, 1024.0]
    assert (tmp_path / "m_last.zip").exists() and res.path == tmp_path / "m.zip"
    best = max(hist, key=lambda h: (h["success_rate"], h["return"]))
    again = validate(PolicyRunner(res.path), cfg.scenario, 2, "oracle", {}, 1, 7)
    assert again["return"] == pytest.approx(best["return"], rel=1e-6)
    assert again["success_rate"] == best["success_rate"]


def test_keep_checkpoints_saves_each_one(tmp_path):
    """``keep_checkpoints``: every checkpoint also as ``checkpoint_<timesteps>.zip``, the
    last of them the policy in ``checkpoint.zip``; training went on between them."""
    cfg = _tiny(tmp_path, total_timesteps=1024, checkpoint_every=512, keep_checkpoints=True)
    train(cfg, verbose=0)
    run = tmp_path / cfg.name
    kept = sorted(run.glob("checkpoint_*.zip"), key=lambda f: int(f.stem.split("_")[1]))
    steps = [int(f.stem.split("_")[1]) for f in kept]
    assert len(kept) == 2 and 512 <= steps[0] < steps[1] == 1024

    def weights(path):
        return PPO.load(path, device="cpu").policy.state_dict()
    first, last, latest = weights(kept[0]), weights(kept[1]), weights(run / "checkpoint.zip")
    assert all(torch.equal(latest[k], last[k]) for k in latest)
    assert not all(torch.equal(first[k], last[k]) for k in first)
    off = _tiny(tmp_path / "off", total_timesteps=512, checkpoint_every=256)
    train(off, verbose=0)
    assert not list((tmp_path / "off" / off.name).glob("checkpoint_*.zip"))
    assert (tmp_path / "off" / off.name / "checkpoint.zip").exists()


def test_behaviour_cloning_fits_the_scripted_controller(tmp_path):
    """``bc_episodes``: the cloned policy's deterministic actions are much closer to the
    scripted controller's on episodes it did not see (another seed) than the fresh policy's."""
    from agents.bc import clone, scripted_dataset
    cfg = _tiny(tmp_path, bc_episodes=3, bc_epochs=20, total_timesteps=256)
    held_out = _tiny(tmp_path, seed=9)
    x, y = scripted_dataset(held_out, make_env_fn(held_out), 2)
    assert x.shape == (len(y), obs_dim(cfg.neighbours, False)) and len(y) == 2 * 40 * 2
    model = make_model(cfg, make_vec_env(cfg))

    def error():
        with torch.no_grad():
            act = model.policy.get_distribution(torch.from_numpy(x)).distribution.mean
        return float(torch.mean((act - torch.from_numpy(y)) ** 2))
    before = error()
    info = clone(model, cfg, make_env_fn(cfg))
    assert info["samples"] == 3 * 40 * 2 and info["loss"][-1] < 0.5 * info["loss"][0]
    assert error() < 0.3 * before, (before, error())
    res = train(cfg, verbose=0)  # through train(): the sidecar records it
    assert json.loads(res.path.with_suffix(".json").read_text())["bc"]["samples"] == 240


def test_guide_keeps_ppo_near_the_scripted_controller(tmp_path):
    """``guide_epochs``: the same PPO run with the scripted teacher ends with deterministic
    actions much closer to the scripted controller's on held-out episodes than without it;
    one guide step per PPO update, its loss falling, recorded in the sidecar."""
    from agents.bc import scripted_dataset
    held_out = _tiny(tmp_path, seed=9)
    x, y = map(torch.from_numpy, scripted_dataset(held_out, make_env_fn(held_out), 2))
    errors = {}
    for epochs in (0, 20):
        cfg = load_train_config("tiny", out_dir=str(tmp_path), total_timesteps=2048,
                                guide_epochs=epochs, guide_learning_rate=3e-3,
                                save_path=str(tmp_path / f"g{epochs}.zip"))
        res = train(cfg, verbose=0)
        with torch.no_grad():
            act = res.model.policy.get_distribution(x).distribution.mean
        errors[epochs] = float(torch.mean((act - y) ** 2))
    assert errors[20] < 0.3 * errors[0], errors
    loss = json.loads((tmp_path / "g20.json").read_text())["guide_loss"]
    updates = 2048 // (cfg.n_steps * cfg.slots)
    assert len(loss) == updates and loss[-1] < 0.5 * loss[0], loss


def test_scripted_action_array_matches_the_dict_form_and_ignores_padding():
    from agents.vec_env import pad_observations
    from amber_env.scripted import scripted_action_array, scripted_actions
    env = swarm_v0.parallel_env("cluttered_lab", num_robots=4)
    obs, _ = env.reset(seed=3)
    d = scripted_actions(env.unwrapped.cfg, obs)
    x = np.stack(list(obs.values()))
    padded = pad_observations(x, env.unwrapped.k, env.unwrapped.k + 3, False)
    for arr in (scripted_action_array(env.unwrapped.cfg, x),
                scripted_action_array(env.unwrapped.cfg, padded)):
        np.testing.assert_array_equal(arr, np.stack(list(d.values())))
    with pytest.raises(ValueError, match="obs shape"):
        scripted_action_array(env.unwrapped.cfg, x[0])


def test_cli_train_set_overrides_fields_and_one_env_key(tmp_path):
    """``amber train --set``: a field replaced, one key set inside ``env`` with the rest of the
    config's env kept (its sidecar records the config the run used); bad items raise."""
    save = tmp_path / "set.zip"
    assert cli_main(["train", "--config", "tiny", "--timesteps", "128", "--save", str(save),
                     "--quiet", "--set", "learning_rate=1e-5",
                     "--set", "env.task.collision_penalty=0.05"]) == 0
    cfg = json.loads(save.with_suffix(".json").read_text())["config"]
    assert cfg["learning_rate"] == 1e-5
    assert cfg["env"] == {"max_steps": 40, "world": {"random_obstacles": 0},
                          "task": {"collision_penalty": 0.05}}
    assert cli_main(["train", "--config", "tiny", "--set", "bogus=1"]) == 2
    assert cli_main(["train", "--config", "tiny", "--set", "no-equals-sign"]) == 2
    assert cli_main(["train", "--config", "tiny", "--set", "env.max_steps.x=1"]) == 2


def test_every_shipped_policy_loads_with_its_sidecar():
    """Each ``agents/checkpoints/*.zip`` has a ``.json`` sidecar whose config names only
    TrainConfig fields, and its policy takes the observation that config gives."""
    shipped = sorted((CONFIG_DIR.parents[1] / "agents" / "checkpoints").glob("*.zip"))
    assert len(shipped) >= 10 and {"formation_oracle_1200k", "formation_anyamber_dagger_escape"} \
        <= {p.stem for p in shipped}
    fields = set(TrainConfig.__dataclass_fields__)
    for path in shipped:
        meta = json.loads(path.with_suffix(".json").read_text())
        assert set(meta["config"]) <= fields, path.name
        cfg = TrainConfig(**{**meta["config"], "robots": tuple(meta["config"]["robots"])})
        model = PPO.load(path, device="cpu")
        assert model.observation_space.shape == (obs_dim(cfg.neighbours,
                                                         cfg.covariance_features),), path.name
