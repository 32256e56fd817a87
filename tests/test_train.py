"""Training code: range filter and EGAT learn on a tiny corpus, pretraining driver round trips."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from amber_loc.data.corpus import generate_corpus, load_corpus_config, read_manifest
from amber_loc.data.sequence import Sequence
from amber_loc.nn.egat import EGATConfig, HeteroEGAT
from amber_loc.nn.range_filter import RangeFilter, RangeFilterConfig
from amber_loc.train.egat_train import (
    PriorNoise,
    build_egat_samples,
    egat_refine,
    evaluate_egat,
    problems_from_sequence,
    train_egat_epoch,
)
from amber_loc.train.pretrain import PretrainConfig, load_pretrained, pretrain, split_shards
from amber_loc.train.range_train import (
    evaluate_range_windows,
    finetune_range_filter,
    range_rmse,
    range_windows,
    train_range_epoch,
)

W = 8


pytestmark = pytest.mark.usefixtures("torch_one_thread")  # conftest


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("corpus")
    cfg = dataclasses.replace(load_corpus_config("tiny"), scenes=8, frames=40)
    generate_corpus(cfg, out, workers=1, progress=False)
    return out


def small_rf() -> RangeFilter:
    torch.manual_seed(0)
    return RangeFilter(RangeFilterConfig(window=W, conv_channels=(16, 16), hidden=16, layers=1,
                                         head_hidden=(16,)))


def tiny_config(**kw: object) -> PretrainConfig:
    fields: dict[str, object] = dict(
        range_chunks=2, egat_chunks=2, range_steps=3, egat_steps=3, range_window=W,
        range_stride=4, range_batch=64, egat_stride=6, egat_batch=8, val_fraction=0.25,
        range_filter=RangeFilterConfig(window=W, conv_channels=(8,), hidden=8, layers=1,
                                       head_hidden=(8,)),
        egat=EGATConfig(hidden=8, heads=1, layers=1, head_hidden=8))
    fields.update(kw)
    return PretrainConfig(**fields)  # type: ignore[arg-type]


def test_range_pretraining_lowers_validation_loss(corpus: Path) -> None:
    train, val = split_shards(read_manifest(corpus), 0.25)
    m = small_rf()
    tr = range_windows(corpus, train, m, W, 2)
    va = range_windows(corpus, val, m, W, 2)
    before = evaluate_range_windows(m, va)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    for _ in range(8):
        train_range_epoch(m, opt, tr, rng, 128, 10)
    after = evaluate_range_windows(m, va)
    assert after["loss"] < before["loss"] - 0.05, (before, after)
    assert np.isfinite(after["rmse_filt"])


def test_range_finetune_on_one_trajectory(corpus: Path) -> None:
    seq = Sequence.load(corpus / read_manifest(corpus)["shards"][0]["file"])
    m = small_rf()
    tuned, info = finetune_range_filter(m, seq, steps=30, lr=3e-3, seed=0, length=W)
    assert tuned is not m and tuned.use_sensor_embeddings and not m.use_sensor_embeddings
    assert info["loss_last"] < info["loss_first"]
    raw, filt = range_rmse(None, seq), range_rmse(tuned, seq)
    assert raw["n_all"] == filt["n_all"] > 0 and np.isfinite(filt["all"])
    with pytest.raises(ValueError):
        finetune_range_filter(m, seq, steps=-1)


def test_egat_learns_to_correct_priors_on_held_out_scene(corpus: Path) -> None:
    train, val = split_shards(read_manifest(corpus), 0.25)
    noise = PriorNoise(position_sigmas=(0.5,), yaw_sigmas=(0.05,), outlier_prob=0.0)
    tr = build_egat_samples(corpus, train, 0, stride=2, robot_refs=2, noise=noise)
    va = build_egat_samples(corpus, val, 1, stride=2, robot_refs=2, noise=noise)
    torch.manual_seed(0)
    m = HeteroEGAT(EGATConfig(hidden=16, heads=2, layers=2, head_hidden=16))
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    rng = np.random.default_rng(0)
    before = evaluate_egat(m, va)
    for _ in range(8):
        train_egat_epoch(m, opt, tr, rng, 16)
    after = evaluate_egat(m, va)
    print(before, after)
    # held-out scenes: about 0.62 m -> 0.40 m after 8 epochs (~8 s)
    assert after["egat_error"] < 0.85 * after["prior_error"], after
    assert after["loss"] < before["loss"]


def test_egat_refine_shapes_and_agreement(corpus: Path) -> None:
    seq = Sequence.load(corpus / read_manifest(corpus)["shards"][1]["file"])
    probs = problems_from_sequence(seq, np.random.default_rng(0), stride=4, robot_refs=2)
    assert probs
    torch.manual_seed(0)
    m = HeteroEGAT(EGATConfig(hidden=8, heads=1, layers=1))
    poses, var = egat_refine(m, probs, batch_size=2)
    b_max = max(p.num_base for p in probs)
    assert poses.shape == var.shape == (len(probs), b_max, 4)
    for k, p in enumerate(probs):
        assert np.isfinite(poses[k, :p.num_base]).all() and (var[k, :p.num_base] > 0).all()
        assert np.isnan(poses[k, p.num_base:]).all()
    one, _ = egat_refine(m, probs[:1])
    np.testing.assert_allclose(one[0, :probs[0].num_base], poses[0, :probs[0].num_base],
                               atol=1e-5)
    assert egat_refine(m, [])[0].shape == (0, 0, 4)


def _states_close(a: dict, b: dict) -> None:
    for key in ("range_filter_state", "egat_state"):
        for name, t in a[key].items():
            torch.testing.assert_close(t, b[key][name], atol=1e-5, rtol=1e-5)


def test_pretrain_checkpoint_round_trip_and_resume(corpus: Path, tmp_path: Path) -> None:
    straight = pretrain(corpus, tmp_path / "a" / "ckpt.pt", seed=3,
                        config=tiny_config(range_chunks=4, egat_chunks=4), progress=False)
    assert straight["version"] == 1 and straight["train_info"]["chunks"] == {"range": 4,
                                                                               "egat": 4}
    rf, egat, ckpt = load_pretrained(tmp_path / "a" / "ckpt.pt")
    assert not rf.use_sensor_embeddings and isinstance(egat, HeteroEGAT)
    for name, t in rf.state_dict().items():
        torch.testing.assert_close(t, straight["range_filter_state"][name])
    # two chunks, then extended to four: the same result as four at once
    out = tmp_path / "b" / "ckpt.pt"
    pretrain(corpus, out, seed=3, config=tiny_config(), progress=False)
    resumed = pretrain(corpus, out, seed=3, config=tiny_config(range_chunks=4, egat_chunks=4),
                       progress=False)
    _states_close(straight, resumed)
    with open(out.with_suffix(".csv")) as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["phase"], r["chunk"]) for r in rows] == (
        [("range", "1"), ("range", "2"), ("egat", "1"), ("egat", "2"), ("range", "3"),
         ("range", "4"), ("egat", "3"), ("egat", "4")])
    with pytest.raises(ValueError, match="another pretraining run"):
        pretrain(corpus, out, seed=4, config=tiny_config(), progress=False)
    with pytest.raises(ValueError):
        load_pretrained(out.with_suffix(".csv"))
    with pytest.raises(ValueError):
        dataclasses.replace(tiny_config(), val_fraction=1.5)
