"""Pretraining data: the scene generator covers its ranges and never yields a test scene; the
corpus is deterministic for any worker count, resumable and crash-safe; windows batch across
scenes with padding and masks."""

import dataclasses
import json
import multiprocessing as mp
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from torch.utils.data import DataLoader

from amber_env.config import EnvConfig
from amber_env.swarm import SwarmEnv
from amber_loc.data import corpus as corpus_mod
from amber_loc.data import generator as gen
from amber_loc.data.corpus import (
    CorpusConfig,
    WindowDataset,
    collate_windows,
    generate_corpus,
    load_corpus_config,
    read_manifest,
)
from amber_loc.data.generator import (
    LAYOUT_FAMILIES,
    RANGES,
    SEED_HIGH,
    SEED_LOW,
    GeneratorConfig,
    excluded_scene_keys,
    is_test_scene,
    random_scene,
    scene_rng,
    trajectory_seed,
)
from amber_loc.data.scenes import (
    MAX_SCENE_SEED,
    TEST_SCENES,
    load_scene,
    scene_fingerprint,
    scene_signature,
)
from amber_loc.data.sequence import Sequence
from amber_loc.data.trajectories import KINDS

DRAWS = 400


@pytest.fixture(scope="module")
def drawn():
    return [random_scene(scene_rng(123, i), name=f"g{i}") for i in range(DRAWS)]


def _anchors(scene) -> int:
    return scene_signature(scene)[2]


# ---- generator ----------------------------------------------------------------------------------

def test_generator_spans_its_count_ranges(drawn):
    robots = [s.env.num_robots for s in drawn]
    tags = [len(s.env.robot.tag_offsets) for s in drawn]
    anchors = [_anchors(s) for s in drawn]
    assert (min(robots), max(robots)) == (1, 16)
    assert (min(tags), max(tags)) == (1, 6)
    assert (min(anchors), max(anchors)) == (0, 36)
    assert len(set(robots)) == 16 and len(set(tags)) == 6
    for s in drawn:  # zero anchors only with several robots; a lone robot has >= 3
        if _anchors(s) == 0:
            assert s.env.num_robots >= 2
        if s.env.num_robots == 1:
            assert _anchors(s) >= 3


def test_generator_covers_platforms_layouts_sensors_and_trajectories(drawn):
    assert {(s.env.robot.kind, s.env.robot.drive) for s in drawn} == {
        ("ground", "unicycle"), ("ground", "holonomic"), ("aerial", "unicycle"),
        ("aerial", "holonomic")}
    assert {s.env.camera.enabled for s in drawn} == {True, False}
    assert {s.env.odometry.enabled for s in drawn} == {True, False}
    families = {s.description.split(":")[1].split(",")[0].strip() for s in drawn}
    assert families == set(LAYOUT_FAMILIES)
    assert {s.trajectory.kind for s in drawn} == set(KINDS)
    assert {s.trajectory.fast for s in drawn} == {True, False}
    assert {s.trajectory.layout for s in drawn} == {"shared", "tiled"}
    assert any(s.env.world.obstacles for s in drawn) and any(not s.env.world.obstacles
                                                             for s in drawn)
    assert len({s.env.camera.max_detections for s in drawn}) > 1


@pytest.mark.parametrize("key", [k for k in RANGES if k.split(".")[0] in ("uwb", "camera")])
def test_noise_levels_stay_in_and_spread_over_their_ranges(drawn, key):
    section, field = key.split(".")
    field = field.replace("(log)", "")
    values = np.array([getattr(getattr(s.env, section), field) for s in drawn])
    lo, hi = RANGES[key]
    assert values.min() >= lo and values.max() <= hi
    assert values.min() < lo + 0.2 * (hi - lo) and values.max() > hi - 0.2 * (hi - lo), key


def test_generated_scenes_are_valid_and_simulate(drawn):
    for s in drawn[:25]:  # every drawn config builds an env whose reset finds free space
        env = SwarmEnv(config=s.env)
        env.reset(seed=0)
        assert isinstance(s.env, EnvConfig)
        assert env.ground_truth().position.shape == (s.env.num_robots, 3)


def test_generator_never_yields_a_test_scene(drawn):
    sigs, prints = excluded_scene_keys()
    assert len(sigs) == len(TEST_SCENES) and len(prints) == len(TEST_SCENES)
    for s in drawn:
        assert scene_signature(s) not in sigs
        assert scene_fingerprint(s) not in prints
        assert not is_test_scene(s)
    for name in TEST_SCENES:  # the check recognises every test scene
        assert is_test_scene(load_scene(name))


def test_generator_rejects_draws_that_match_a_test_scene(monkeypatch):
    first = gen._draw(np.random.default_rng(5), GeneratorConfig(), "x")
    assert random_scene(np.random.default_rng(5), name="x") == first  # not excluded: kept
    monkeypatch.setattr(gen, "excluded_scene_keys",
                        lambda: (frozenset({scene_signature(first)}), frozenset()))
    again = random_scene(np.random.default_rng(5), name="x")
    assert scene_signature(again) != scene_signature(first)  # redrawn
    monkeypatch.setattr(gen, "is_test_scene", lambda scene: True)
    with pytest.raises(ValueError, match="test scene"):
        random_scene(np.random.default_rng(5))


def test_pretraining_seeds_are_disjoint_from_test_seeds():
    seeds = {trajectory_seed(s, i, j) for s in (0, 1, 2**40) for i in range(50) for j in range(4)}
    assert len(seeds) == 600
    assert min(seeds) >= SEED_LOW and max(seeds) < SEED_HIGH
    test_seeds = {sp.seed for n in TEST_SCENES for sp in load_scene(n).splits}
    assert max(test_seeds) < MAX_SCENE_SEED < SEED_LOW


def test_generator_is_deterministic_and_respects_narrow_ranges():
    g = GeneratorConfig(robots=(3, 3), tags=(2, 2), anchors=(5, 5), p_aerial=0.0,
                        layouts=("open",), kinds=("circle",))
    a = [random_scene(scene_rng(9, i), g) for i in range(20)]
    b = [random_scene(scene_rng(9, i), g) for i in range(20)]
    assert a == b
    assert {(s.env.num_robots, len(s.env.robot.tag_offsets), _anchors(s), s.env.robot.kind,
             s.trajectory.kind) for s in a} == {(3, 2, 5, "ground", "circle")}
    assert not any(s.env.world.obstacles for s in a)


@pytest.mark.parametrize("kw, words", [
    (dict(robots=(0, 4)), ["robots", "(0, 4)"]),
    (dict(tags=(1, 7)), ["tags", "6"]),
    (dict(anchors=(0, 2)), ["single_robot_min_anchors"]),
    (dict(p_fast=1.5), ["p_fast", "1.5"]),
    (dict(kinds=("zigzag",)), ["kinds", "zigzag"]),
])
def test_generator_config_rejects_bad_values(kw, words):
    with pytest.raises(ValueError) as err:
        GeneratorConfig(**kw)
    for w in words:
        assert w in str(err.value), (w, str(err.value))


@pytest.mark.parametrize("cls, kw, words", [
    (GeneratorConfig, dict(max_arena=5), ["GeneratorConfig.max_arena=5", "[10.0, 500.0]"]),
    (GeneratorConfig, dict(single_robot_min_anchors=0),
     ["GeneratorConfig.single_robot_min_anchors=0", "[1, 36]"]),
    (GeneratorConfig, dict(robots=(1, 4), anchors=(0, 2)),  # cross-field
     ["GeneratorConfig.anchors=(0, 2)", "robots=(1, 4)", "single_robot_min_anchors=3"]),
    (GeneratorConfig, dict(dt=(0.01,)), ["GeneratorConfig.dt=(0.01,)", "[0.02, 0.5]"]),
    (CorpusConfig, dict(frames=1), ["CorpusConfig.frames=1", "[2, 1000000]"]),  # num
    (CorpusConfig, dict(seed=-1), ["CorpusConfig.seed=-1", "[0, "]),
    (CorpusConfig, dict(float32=1), ["CorpusConfig.float32=1", "bool"]),  # flag
    (CorpusConfig, dict(name="a/b"), ["CorpusConfig.name='a/b'", "without '/'"]),
])
def test_config_errors_name_field_value_and_rule(cls, kw, words):
    with pytest.raises(ValueError) as err:
        cls(**kw)
    for w in words:
        assert w in str(err.value), (w, str(err.value))
    assert GeneratorConfig(p_fast=1, max_arena=10).p_fast == 1  # ints still pass for floats


# ---- corpus -------------------------------------------------------------------------------------

TINY = load_corpus_config("tiny")


def _arrays(corpus_dir: Path) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for e in read_manifest(corpus_dir)["shards"]:
        seq = Sequence.load(corpus_dir / e["file"])
        out[e["file"]] = {**seq.arrays, "__meta__": np.array(json.dumps(seq.meta))}
    return out


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for f in a:
        assert a[f].keys() == b[f].keys()
        for k in a[f]:
            assert a[f][k].dtype == b[f][k].dtype, (f, k)
            np.testing.assert_array_equal(a[f][k], b[f][k], err_msg=f"{f}:{k}")


def _leftovers(d: Path) -> list[Path]:
    return [p for p in d.rglob("*") if p.name.endswith(".tmp")]


@pytest.fixture(scope="module")
def tiny_ref(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("tiny_ref")
    generate_corpus(TINY, d, workers=1, progress=False)
    return d


def test_default_corpus_config_has_paper_scale():
    cfg = load_corpus_config("pretrain")
    assert cfg.scenes >= 100 and cfg.num_shards >= 200
    assert cfg.num_shards * cfg.frames >= 100_000
    assert cfg.generator.robots == (1, 16) and cfg.generator.anchors == (0, 36)


def test_manifest_lists_every_shard(tiny_ref):
    m = read_manifest(tiny_ref)
    assert m["config"] == TINY.to_dict() and m["config_hash"] == TINY.hash
    assert m["num_shards"] == TINY.num_shards == len(m["shards"])
    assert m["total_frames"] == TINY.num_shards * TINY.frames
    assert [e["index"] for e in m["shards"]] == list(range(TINY.num_shards))
    files = sorted(p.name for p in (tiny_ref / "shards").iterdir())
    assert files == sorted(Path(e["file"]).name for e in m["shards"])
    _, prints = excluded_scene_keys()
    assert len(m["scenes"]) == TINY.scenes
    assert not {s["fingerprint"] for s in m["scenes"]} & prints
    seq = Sequence.load(tiny_ref / m["shards"][0]["file"])
    assert seq.meta["kind"] == "sim" and seq.meta["split"] == "pretrain"
    assert seq.meta["seed"] >= SEED_LOW
    assert seq.arrays["gt_position"].dtype == np.float32
    assert seq.arrays["time"].dtype == np.float64
    assert m["total_bytes"] == sum(p.stat().st_size for p in (tiny_ref / "shards").iterdir())


def test_same_corpus_for_one_and_two_workers(tiny_ref, tmp_path):
    generate_corpus(TINY, tmp_path, workers=2, progress=False)
    assert read_manifest(tmp_path) == read_manifest(tiny_ref)
    assert (tmp_path / "manifest.json").read_bytes() == (tiny_ref / "manifest.json").read_bytes()
    _assert_same(_arrays(tmp_path), _arrays(tiny_ref))


def test_other_seed_gives_other_data(tiny_ref, tmp_path):
    other = dataclasses.replace(TINY, seed=TINY.seed + 1)
    generate_corpus(other, tmp_path, workers=1, progress=False)
    a = Sequence.load(tmp_path / "shards" / "shard-00000.npz").arrays["gt_position"]
    b = Sequence.load(tiny_ref / "shards" / "shard-00000.npz").arrays["gt_position"]
    assert a.shape != b.shape or not np.array_equal(a, b)


def test_resume_regenerates_only_missing_shards(tiny_ref, tmp_path, monkeypatch):
    generate_corpus(TINY, tmp_path, workers=1, progress=False)
    shards = tmp_path / "shards"
    victim = shards / "shard-00003.npz"
    victim.unlink()
    mtimes = {p.name: p.stat().st_mtime_ns for p in shards.iterdir()}
    made = []
    real = corpus_mod._make_shard
    monkeypatch.setattr(corpus_mod, "_make_shard",
                        lambda cfg, out, i: made.append(i) or real(cfg, out, i))
    generate_corpus(TINY, tmp_path, workers=1, progress=False)
    assert made == [3]
    assert {p.name: p.stat().st_mtime_ns for p in shards.iterdir() if p != victim} == mtimes
    _assert_same(_arrays(tmp_path), _arrays(tiny_ref))
    made.clear()
    generate_corpus(TINY, tmp_path, workers=2, progress=False)  # complete: nothing to do
    assert made == []


def test_directory_of_another_config_is_refused(tiny_ref, tmp_path):
    generate_corpus(TINY, tmp_path, workers=1, progress=False)
    other = dataclasses.replace(TINY, frames=TINY.frames + 1)
    with pytest.raises(ValueError, match="another config"):
        generate_corpus(other, tmp_path, workers=1, progress=False)


def _failing_savez(after: int):
    """np.savez_compressed that writes a partial file then fails on its ``after``-th call."""
    real = np.savez_compressed
    calls = [0]

    def fake(fh, *args, **kwargs):
        calls[0] += 1
        if calls[0] >= after:
            fh.write(b"PK\x03\x04 half a zip")
            raise OSError("simulated crash: disk full")
        return real(fh, *args, **kwargs)
    return fake


@pytest.mark.parametrize("workers", [1, 2])
def test_crash_leaves_no_partial_files_and_resume_completes(tiny_ref, tmp_path, monkeypatch,
                                                            workers):
    if workers > 1 and "fork" not in mp.get_all_start_methods():
        pytest.skip("the failure is injected into forked workers")
    monkeypatch.setattr(np, "savez_compressed", _failing_savez(after=3))
    with pytest.raises(OSError, match="simulated crash"):
        generate_corpus(TINY, tmp_path, workers=workers, progress=False)
    assert _leftovers(tmp_path) == []
    assert not (tmp_path / "manifest.json").exists()
    left = list((tmp_path / "shards").iterdir())
    assert 0 < len(left) < TINY.num_shards
    for p in left:  # whatever survived is complete
        assert len(Sequence.load(p)) == TINY.frames
    monkeypatch.undo()
    generate_corpus(TINY, tmp_path, workers=workers, progress=False)
    _assert_same(_arrays(tmp_path), _arrays(tiny_ref))
    assert _leftovers(tmp_path) == []


def test_stale_temporaries_of_a_killed_run_are_removed(tiny_ref, tmp_path):
    (tmp_path / "shards").mkdir(parents=True)
    stale = tmp_path / "shards" / ".shard-00001.npz.abc123.tmp"
    stale.write_bytes(b"half")
    generate_corpus(TINY, tmp_path, workers=1, progress=False)
    assert not stale.exists() and _leftovers(tmp_path) == []


def test_corpus_config_file_is_strict(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"seed": 1, "sceens": 3}))
    with pytest.raises(ValueError, match="sceens"):
        load_corpus_config(bad)
    bad.write_text(yaml.safe_dump({"generator": {"robots": [1, 40]}}))
    with pytest.raises(ValueError, match="robots"):
        load_corpus_config(bad)
    with pytest.raises(ValueError, match="frames"):
        CorpusConfig(frames=1)
    with pytest.raises(ValueError, match="no_such"):
        load_corpus_config("no_such")


def test_corpus_main_writes_the_manifest(tmp_path):
    small = tmp_path / "small.yaml"
    small.write_text(yaml.safe_dump({"name": "s", "seed": 3, "scenes": 1,
                                     "trajectories_per_scene": 1, "frames": 4,
                                     "generator": {"robots": [2, 2], "max_arena": 20.0}}))
    path = corpus_mod.corpus_main(small, tmp_path / "out", workers=1, progress=False)
    assert path == tmp_path / "out" / "manifest.json"
    assert read_manifest(tmp_path / "out")["total_frames"] == 4


# ---- dataset ------------------------------------------------------------------------------------

def test_windows_cover_each_trajectory_and_match_the_shards(tiny_ref):
    w, s = 5, 3
    ds = WindowDataset(tiny_ref, window=w, stride=s)
    m = read_manifest(tiny_ref)
    assert len(ds) == sum((e["frames"] - w) // s + 1 for e in m["shards"])
    for i in (0, len(ds) - 1):
        item = ds[i]
        e = m["shards"][int(item["shard"])]
        seq = Sequence.load(tiny_ref / e["file"])
        st = int(item["start"])
        assert st % s == 0 and st + w <= e["frames"]
        n, k = e["num_robots"], e["detection_slots"]
        assert item["gt_position"].shape == (w, n, 3)
        assert item["bearing_vectors"].shape == (w, n, k, 3)
        assert item["range_value"].shape == (w, e["range_slots"])
        for key in ("gt_position", "range_value", "bearing_valid", "gt_bearing_robot",
                    "gt_range_nlos"):
            np.testing.assert_array_equal(item[key].numpy(), seq.arrays[key][st:st + w])
        lay = seq.layout
        np.testing.assert_array_equal(item["range_tx_robot"].numpy(),
                                      lay.sensor_owner[seq.arrays["range_tx"]])
        assert (item["range_rx_robot"][item["range_is_anchor"]] == -1).all()
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_collate_pads_mixed_scenes_with_masks(tiny_ref):
    ds = WindowDataset(tiny_ref, window=4, stride=4)
    m = read_manifest(tiny_ref)["shards"]
    first = {}
    for i in range(len(ds)):  # one window per shard: scenes with different sizes
        first.setdefault(ds.index[i][0], i)
    items = [ds[i] for i in first.values()]
    sizes = {(e["num_robots"], e["range_slots"], e["detection_slots"]) for e in m}
    assert len(sizes) > 1, "the tiny corpus must mix scene sizes"
    b = collate_windows(items)
    B = len(items)
    N = max(int(it["num_robots"]) for it in items)
    M = max(int(it["num_ranges"]) for it in items)
    K = max(int(it["num_detections"]) for it in items)
    T = max(int(it["num_tags"]) for it in items)
    A = max(int(it["num_anchors"]) for it in items)
    assert b["gt_position"].shape == (B, 4, N, 3)
    assert b["range_value"].shape == (B, 4, M) and b["range_tx"].shape == (B, M)
    assert b["bearing_vectors"].shape == (B, 4, N, K, 3)
    assert b["gt_visible"].shape == (B, 4, N, N)
    assert b["gt_tag_positions"].shape == (B, 4, N, T, 3)
    assert b["anchor_positions"].shape == (B, A, 3)
    for j, it in enumerate(items):
        n, mm, k = int(it["num_robots"]), int(it["num_ranges"]), int(it["num_detections"])
        assert b["robot_mask"][j].sum() == n and b["robot_mask"][j, :n].all()
        assert b["range_mask"][j].sum() == mm and b["detection_mask"][j].sum() == k
        torch.testing.assert_close(b["gt_position"][j, :, :n], it["gt_position"])
        assert (b["gt_position"][j, :, n:] == 0).all()
        assert not b["range_valid"][j, :, mm:].any() and not b["bearing_valid"][j, :, n:].any()
        assert (b["range_tx"][j, mm:] == -1).all() and (b["range_tx_robot"][j, mm:] == -1).all()
        assert (b["gt_bearing_robot"][j, :, :, k:] == -2).all()
    loader = DataLoader(ds, batch_size=4, shuffle=True, collate_fn=collate_windows,
                        generator=torch.Generator().manual_seed(0))
    batch = next(iter(loader))
    assert batch["robot_mask"].shape[0] == 4 and batch["gt_position"].dtype == torch.float32
    with pytest.raises(ValueError, match="lengths"):
        collate_windows([ds[0], WindowDataset(tiny_ref, window=3)[0]])
