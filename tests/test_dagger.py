"""agents.dagger: privileged imitation with the tracker in the loop, and the wrapper's truth
observations it labels from."""

import json

import numpy as np
import pytest
import torch

from agents.config import TrainConfig, load_train_config
from agents.dagger import collect_round, dagger
from agents.evaluate import PolicyRunner, load_policy
from agents.train import make_env_fn, make_model, make_vec_env, train
from amber_env import swarm_v0
from amber_loc.wrappers import LocalizationWrapper

pytestmark = pytest.mark.usefixtures("torch_one_thread")  # conftest

NOISY = {"tracker": "noisy-oracle", "tracker_kwargs": {"sigma_m": 0.3, "sigma_yaw": 0.1}}


def _cfg(tmp_path, **kw):
    base = {"out_dir": str(tmp_path), "save_path": str(tmp_path / "m.zip"), **NOISY,
            "dagger_teacher": "scripted", "dagger_episodes": 2, "dagger_epochs": 20,
            "dagger_learning_rate": 3e-3, "total_timesteps": 0}
    return load_train_config("tiny", **{**base, **kw})


def test_truth_observations_are_the_plain_envs_not_the_agents():
    """Over several steps ``truth_observations`` equal the unwrapped env's own observations
    of the same seed and actions, while a noisy tracker's agent observations differ."""
    plain = swarm_v0.parallel_env("cluttered_lab", num_robots=3, max_steps=10)
    wrapped = LocalizationWrapper(swarm_v0.parallel_env("cluttered_lab", num_robots=3,
                                                        max_steps=10),
                                 NOISY["tracker"], **NOISY["tracker_kwargs"])
    ref, _ = plain.reset(seed=4)
    obs, _ = wrapped.reset(seed=4)
    rng = np.random.default_rng(0)
    for _ in range(6):
        for a in ref:
            np.testing.assert_array_equal(wrapped.truth_observations[a], ref[a])
        assert max(np.abs(obs[a] - ref[a]).max() for a in ref) > 0.01
        act = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in plain.agents}
        ref, *_ = plain.step(act)
        obs, *_ = wrapped.step(act)


def test_dagger_fits_the_privileged_teacher_on_estimate_observations(tmp_path):
    """The student's actions on held-out estimate observations (noisy tracker) come much
    closer to the teacher's actions on the truth; round 0 is the teacher's, later rounds mix
    by beta ** round, the data aggregate, and train() records the rounds in the sidecar."""
    cfg = _cfg(tmp_path, dagger_rounds=3)
    held = _cfg(tmp_path, seed=9, dagger_rounds=1)
    model = make_model(cfg, make_vec_env(cfg))
    runner = PolicyRunner.from_model(model, {"config": cfg.to_dict()})
    x, y, _ = collect_round(runner, load_policy("scripted"), held, make_env_fn(held), 0)
    assert x.shape[0] == y.shape[0] == 2 * 40 * 2

    def error():
        with torch.no_grad():
            act = model.policy.get_distribution(torch.from_numpy(x)).distribution.mean
        return float(torch.mean((act - torch.from_numpy(y)) ** 2))
    before = error()
    rounds = dagger(model, cfg, make_env_fn(cfg))["rounds"]
    assert error() < 0.3 * before, (before, error())
    assert [r["samples"] for r in rounds] == [160, 320, 480]
    assert rounds[0]["teacher_share"] == 1.0 and 0.2 < rounds[1]["teacher_share"] < 0.8
    assert rounds[2]["beta"] == 0.25
    res = train(cfg, verbose=0)
    side = json.loads(res.path.with_suffix(".json").read_text())
    assert side["dagger"]["teacher"] == "scripted" and len(side["dagger"]["rounds"]) == 3


def test_dagger_with_a_policy_teacher_repeats_under_a_seed(tmp_path):
    """An SB3 checkpoint as teacher; two runs of one seed give equal weights, another seed
    other weights."""
    teacher = tmp_path / "teacher.zip"
    train(_cfg(tmp_path, save_path=str(teacher), tracker="oracle", tracker_kwargs={},
               dagger_teacher=None, total_timesteps=256), verbose=0)

    def run(seed):
        cfg = _cfg(tmp_path, seed=seed, dagger_rounds=2, dagger_teacher=str(teacher))
        model = make_model(cfg, make_vec_env(cfg))
        dagger(model, cfg, make_env_fn(cfg))
        return torch.cat([p.detach().flatten() for p in model.policy.parameters()])
    a, b, c = run(0), run(0), run(1)
    assert torch.equal(a, b) and not torch.equal(a, c)


@pytest.mark.parametrize("kw, field", [({"dagger_rounds": 2}, "dagger_teacher"),
                                       ({"dagger_teacher": "teacher.pt"}, "dagger_teacher"),
                                       ({"dagger_episodes": 101}, "dagger_episodes"),
                                       ({"dagger_beta": 1.5}, "dagger_beta")])
def test_dagger_config_errors_name_the_field(kw, field):
    with pytest.raises(ValueError, match=field):
        TrainConfig(**kw)


def test_estimate_view_labels_are_the_teachers_answer_to_the_same_estimates(tmp_path):
    """``dagger_teacher_view: estimate``: every label is the scripted controller on the very
    estimate observation recorded; with ``truth`` they differ (the tracker is noisy)."""
    from amber_env.scripted import scripted_action_array
    labels = {}
    for view in ("estimate", "truth"):
        cfg = _cfg(tmp_path, dagger_rounds=1, dagger_teacher_view=view)
        make = make_env_fn(cfg)
        runner = PolicyRunner.from_model(make_model(cfg, make_vec_env(cfg)),
                                         {"config": cfg.to_dict()})
        x, y, _ = collect_round(runner, load_policy("scripted"), cfg, make, 0)
        labels[view] = np.abs(y - scripted_action_array(make(2).unwrapped.cfg, x)).max()
    assert labels["estimate"] < 1e-6 < 0.05 < labels["truth"], labels


def test_a_teacher_with_another_observation_layout_is_refused(tmp_path):
    """A teacher trained with covariance features cannot read truth observations."""
    teacher = tmp_path / "cov.zip"
    train(_cfg(tmp_path, save_path=str(teacher), tracker="oracle", tracker_kwargs={},
               dagger_teacher=None, covariance_features=True, total_timesteps=64), verbose=0)
    cfg = _cfg(tmp_path, dagger_rounds=1, dagger_teacher=str(teacher))
    with pytest.raises(ValueError, match="covariance features"):
        dagger(make_model(cfg, make_vec_env(cfg)), cfg, make_env_fn(cfg))
