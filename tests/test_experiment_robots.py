"""The robot-count generalisation experiment (paper Fig. 8 counterpart) at tiny sizes."""

import json
import math

import pytest

from amber_loc import experiment_robots as er

TINY = dict(scenes=2, trajectories=1, frames=30, test_scenes=2, test_frames=12, test_stride=3,
            chunk_steps=5, progress=False)


def test_tiny_run_writes_table(tmp_path, torch_one_thread):
    out = tmp_path / "fig8"
    doc = er.main(out, counts=[3, "2-4"], test_counts=[3, 6], egat_steps=20, **TINY)
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["results"] == doc["results"]
    rows = doc["results"]
    trained = ["3", "2-4", er.SHIPPED_LABEL]
    assert [(r["trained_on"], r["tested_on"]) for r in rows] == [
        (t, n) for t in trained for n in (3, 6)]
    for r in rows:
        assert {"trained_on", "tested_on", "egat_m", "prior_m", "pgo_m"} <= set(r)
        for key in ("egat_m", "prior_m", "pgo_m"):
            assert math.isfinite(r[key]) and r[key] >= 0, r
        assert r["problems"] > 0
    # Same test problems for every model: identical prior / PGO baselines per count.
    for n in (3, 6):
        assert len({r["prior_m"] for r in rows if r["tested_on"] == n}) == 1
    for label in ("3", "2-4"):
        m = doc["models"][label]
        assert m["chunks"] == 4 and m["steps"] > 0 and m["train_problems"] > 0
    table = (out / "results.md").read_text()
    assert "| 2-4 |" in table and "| 3 | 6 | mean |" in table
    # A re-run reuses the corpora and the finished models and gives the same numbers.
    again = er.main(out, counts=[3, "2-4"], test_counts=[3, 6], egat_steps=20, **TINY)
    assert again["results"] == doc["results"]


@pytest.mark.parametrize("kwargs, field", [
    ({"counts": [3, 17]}, "counts[1]"),
    ({"counts": ["0-4"]}, "counts[0]"),
    ({"counts": ["12-3"]}, "counts[0]"),
    ({"counts": ["x"]}, "counts[0]"),
    ({"counts": []}, "counts"),
    ({"test_counts": [3, 0]}, "test_counts[1]"),
    ({"test_counts": [17]}, "test_counts[0]"),
    ({"egat_steps": 0}, "egat_steps"),
    ({"frames": 1}, "frames"),
    ({"test_stride": -1}, "test_stride"),
    ({"reference": "/nonexistent.pt"}, "reference"),
    ({"bogus": 1}, "bogus"),
])
def test_invalid_arguments_raise(tmp_path, kwargs, field):
    with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("]", r"\]")):
        er.main(tmp_path / "x", **kwargs)
    assert not (tmp_path / "x").exists()


def test_parse_count():
    assert er.parse_count(5, "c") == (5, 5)
    assert er.parse_count("3-12", "c") == (3, 12)
    assert er.parse_count((1, 16), "c") == (1, 16)
    with pytest.raises(ValueError, match="c="):
        er.parse_count(True, "c")


def test_shipped_configs_match_the_experiment():
    for label in er.DEFAULT_COUNTS:
        lo, hi = er.parse_count(label, "c")
        cfg = er.corpus_config("train", lo, hi)
        assert cfg.generator.robots == (lo, hi) and cfg.name == f"robots_train_{label}"
    sizes = {(c.scenes, c.trajectories_per_scene, c.frames)
             for c in (er.corpus_config("train", *er.parse_count(x, "c"))
                       for x in er.DEFAULT_COUNTS)}
    assert len(sizes) == 1
    seeds = [er.corpus_config("train", *er.parse_count(x, "c")).seed for x in er.DEFAULT_COUNTS]
    seeds += [er.corpus_config("test", n, n).seed for n in er.DEFAULT_TEST_COUNTS]
    assert len(set(seeds)) == len(seeds)
