"""Per-pair range offsets: the calibration table, the tracker wrapper, and deployment-fixed
biases in the evaluation scenes."""

from __future__ import annotations

import numpy as np
import pytest

from amber_loc.suite import calibrate, run_suite, scene_case
from amber_loc.trackers.pair_offsets import (
    PairOffsets,
    PairOffsetTracker,
    pair_offsets,
    range_errors,
)


def test_pair_offsets_are_per_slot_medians_with_the_default_for_sparse_slots():
    rng = np.random.default_rng(0)
    true = np.array([0.1, 0.3, -0.2])
    err = true + rng.normal(0.0, 0.01, (50, 3))
    ok = np.ones((50, 3), bool)
    ok[3:, 2] = False  # slot 2: three ranges only
    err[0, 0] = 40.0  # one wild error barely moves a median
    table = pair_offsets(np.array([5, 5, 6]), np.array([0, 1, 0]), err, ok, default=0.15)
    got = table(np.array([5, 5, 6, 7]), np.array([0, 1, 0, 0]))
    np.testing.assert_allclose(got[:2], true[:2], atol=0.01)
    assert got[2] == got[3] == 0.15 and len(table) == 2


def test_pair_offsets_refuse_bad_tables():
    with pytest.raises(ValueError, match="shapes"):
        PairOffsets(np.zeros(2), np.zeros(3), np.zeros(2), 0.0)
    with pytest.raises(ValueError, match="finite"):
        PairOffsets(np.zeros(1), np.zeros(1), np.array([np.nan]), 0.0)


class _Echo:
    """Returns nothing useful; keeps the frames it was given."""

    name = "echo"

    def __init__(self):
        self.frames, self.truths = [], []

    def reset(self):
        self.frames.clear()

    def update(self, frame, truth=None):
        self.frames.append(frame)
        self.truths.append(truth)
        return None


def test_the_wrapper_subtracts_each_valid_ranges_offset_and_passes_truth():
    case = scene_case("square", frames=3)
    frame = case.test.frame(0)
    r = frame.ranges
    offsets = PairOffsets(r.tx[:1], r.rx[:1], np.array([0.5]), default=0.1)
    inner = _Echo()
    tracker = PairOffsetTracker(inner, offsets)
    assert tracker.name == "echo-pairs"
    tracker.update(frame, truth="t")
    got = inner.frames[0].ranges.value
    want = np.where(r.valid, r.value - np.r_[0.5, np.full(r.value.size - 1, 0.1)], r.value)
    np.testing.assert_array_equal(got, want)
    assert inner.truths == ["t"] and frame.ranges.value is r.value  # the frame is not touched


def _slot_errors(seq):
    _, _, err, ok = range_errors([seq])
    return np.nanmedian(np.where(ok, err, np.nan), 0)


@pytest.mark.parametrize("bias_seed", [None, 11])
def test_bias_seed_gives_both_trajectories_one_deployments_biases(bias_seed):
    case = scene_case("square", frames=60, bias_seed=bias_seed)
    corr = np.corrcoef(_slot_errors(case.finetune), _slot_errors(case.test))[0, 1]
    assert (corr > 0.8) if bias_seed is not None else (corr < 0.6)


def test_pgo_with_pair_offsets_beats_the_global_bias_when_the_radios_persist():
    case = scene_case("square", frames=60, bias_seed=777)
    assert calibrate(case.finetune).pairs is not None
    rows = {r["method"]: r["rmse_m"] for r in run_suite([case], ["pgo", "pgo-pairs"],
                                                        log=lambda s: None)}
    assert rows["pgo-pairs"] < 0.8 * rows["pgo"]


def test_offset_sequence_shifts_only_valid_ranges():
    from amber_loc.trackers.pair_offsets import offset_sequence
    seq = scene_case("square", frames=5).test
    a = seq.arrays
    table = PairOffsets(a["range_tx"][:2], a["range_rx"][:2], np.array([0.3, -0.1]), 0.2)
    out = offset_sequence(seq, table).arrays
    off = np.r_[0.3, -0.1, np.full(a["range_tx"].size - 2, 0.2)]
    want = np.where(a["range_valid"], a["range_value"] - off, a["range_value"])
    np.testing.assert_allclose(out["range_value"], want, rtol=0, atol=1e-6)
    assert out["range_value"].dtype == a["range_value"].dtype
    assert not np.shares_memory(out["range_value"], a["range_value"])


def test_offsets_residual_and_round_trip():
    table = PairOffsets(np.array([3, 4]), np.array([0, 1]), np.array([0.3, 0.1]), 0.2)
    res = table.residual(0.2)
    np.testing.assert_allclose(res(np.array([3, 4, 9]), np.array([0, 1, 0])), [0.1, -0.1, 0.0],
                               atol=1e-12)
    back = PairOffsets.from_dict(table.to_dict())
    assert back.table == table.table and back.default == table.default
    with pytest.raises(ValueError, match="from_dict"):
        PairOffsets.from_dict({"tx": [1]})


def test_finetuned_pair_offsets_are_kept_saved_and_applied_by_the_tracker(tmp_path):
    from amber_loc.model import AnyAmberModel
    from amber_loc.suite_anyamber import AnyAmberMethods
    from amber_loc.trackers.anyamber import AnyAmberTracker
    from amber_loc.train.finetune import FinetuneConfig
    case = scene_case("square", frames=20, bias_seed=5)
    cal = calibrate(case.finetune)
    tiny = FinetuneConfig(range_steps=2, rounds=1, epochs=1, max_problems=8, matcher_steps=0)
    aa = AnyAmberMethods(config=tiny, log=lambda s: None)
    tracker = aa.factory("anyamber-pairs", case, cal.bias)()
    model = tracker.model
    assert model.pair_offsets is not None and tracker.opt.bias == cal.bias
    frame = case.test.frame(0)
    r = frame.ranges
    # global bias (the options) + the model's residual = pgo-pairs' per-pair offsets
    total = model.pair_offsets(r.tx, r.rx) + cal.bias
    np.testing.assert_allclose(total, cal.pairs(r.tx, r.rx), atol=1e-9)
    seen = tracker._measured(frame).ranges.value
    np.testing.assert_allclose(seen, np.where(r.valid, r.value - model.pair_offsets(r.tx, r.rx),
                                              r.value))
    assert AnyAmberTracker(AnyAmberModel())._measured(frame) is frame  # none: as it is
    path = model.save(tmp_path / "m.pt")
    again = AnyAmberModel.from_checkpoint(path)
    assert again.pair_offsets.table == model.pair_offsets.table
    rows = run_suite([case], ["anyamber-pairs"], anyamber=aa, log=lambda s: None)
    assert np.isfinite(rows[0]["rmse_m"])
