"""Range-consistent bearing association: right or abstaining, from measurements alone."""

from dataclasses import replace

import numpy as np
import pytest

from amber_env.measurements import BearingMeasurements, RangeMeasurements, SensorLayout
from amber_loc.matching.data import simulate_corpus
from amber_loc.matching.ranges import (
    RangeAssociation,
    associate_by_ranges,
    merge_associations,
    range_matrix,
)
from amber_loc.trackers.pgo import PGOOptions


@pytest.fixture(scope="module")
def seq():
    return simulate_corpus([(6, 1.0, 555)], 60)[0]


def _scene(seq, xy, seen, extra=()):
    """Frame 0 of ``seq`` with robots at ``xy`` (6, 2) (all yaw 0), exact centre ranges, and
    observer 0 seeing robots ``seen`` (plus unit vectors ``extra``)."""
    frame = seq.frame(0)
    lay, r = frame.layout, frame.ranges
    owner = lay.sensor_owner
    dist = np.linalg.norm(xy[owner[r.tx]] - xy[owner[r.rx]], axis=1)
    ranges = RangeMeasurements(r.tx, r.rx, dist, np.ones_like(r.valid))
    n, k = frame.bearings.valid.shape
    vec, valid = np.zeros((n, k, 3)), np.zeros((n, k), bool)
    rows = [np.r_[(xy[j] - xy[0]) / np.linalg.norm(xy[j] - xy[0]), 0.0] for j in seen]
    rows += list(extra)
    vec[0, : len(rows)], valid[0, : len(rows)] = rows, True
    return replace(frame, ranges=ranges,
                   bearings=BearingMeasurements(vec, valid, np.ones(n, bool)))


XY = np.array([[0.0, 0.0], [2.0, 0.5], [1.0, -1.5], [3.0, 2.5], [-2.0, 3.0], [0.5, 4.0]])


def test_exact_scene_is_labelled_right(seq):
    frame = _scene(seq, XY, [3, 1, 2])
    out = associate_by_ranges(frame)
    assert out[0, :3].tolist() == [3, 1, 2] and (out[1:] == -2).all()
    over = associate_by_ranges(frame, opt=RangeAssociation(max_hypotheses=2))
    assert (over[0, :3] == -1).all()  # over the budget: abstain
    rng = range_matrix(frame)
    assert np.allclose(rng[0, 1], np.linalg.norm(XY[1])) and np.isnan(np.diag(rng)).all()


def test_one_or_two_detections_abstain_clutter_is_dropped(seq):
    """One bearing fits any robot at its range; two fit their swap as well (|r_j u - r_m w| is
    symmetric in r_j, r_m), so neither is labelled; a third robot breaks the tie, and a
    detection above the horizon is clutter."""
    assert associate_by_ranges(_scene(seq, XY, [1]))[0, 0] == -1
    assert (associate_by_ranges(_scene(seq, XY, [3, 1]))[0, :2] == -1).all()
    up = np.array([0.0, 0.2, 0.2]) / np.sqrt(0.08)
    out = associate_by_ranges(_scene(seq, XY, [3, 1, 2], extra=[up]))
    assert out[0, :4].tolist() == [3, 1, 2, -1]


def test_precision_on_a_simulated_scene(seq):
    tp = fp = 0
    for t in range(len(seq)):
        f, g = seq.frame(t), seq.truth(t)
        out = associate_by_ranges(f)
        lab = np.where(f.bearings.valid, g.bearing_robot, -2)
        tp += int(((out >= 0) & (out == lab)).sum())
        fp += int(((out >= 0) & (out != lab)).sum())
    assert tp >= 20 and fp <= 0.05 * tp


def test_multi_tag_layout_gives_nothing(seq):
    frame = seq.frame(3)
    lay = frame.layout
    two = SensorLayout(lay.num_robots, 2, lay.anchor_positions, np.zeros((2, 3)))
    assert np.isnan(range_matrix(replace(frame, layout=two))).all()
    assert (associate_by_ranges(replace(frame, layout=two)) < 0).all()


def test_merge_keeps_each_robot_once():
    prior = np.array([[1, 2, -1, -2], [0, -1, 2, -2]])
    ranged = np.array([[-1, 1, 3, -2], [-1, -1, -1, -2]])
    assert merge_associations(prior, ranged).tolist() == [[-1, 1, 3, -2], [0, -1, 2, -2]]


@pytest.mark.parametrize("field,value", [("sigma", 0.0), ("margin", -1.0),
                                         ("max_hypotheses", 0), ("spread", True),
                                         ("planar", 1), ("planar", "yes")])
def test_bad_settings_raise(field, value):
    with pytest.raises(ValueError, match=f"RangeAssociation.{field}={value!r}"):
        RangeAssociation(**{field: value})
    with pytest.raises(ValueError, match="range_association"):
        PGOOptions(range_association=1)


def _random_pairs(rng: np.random.Generator, d: int, r: int):
    pair = rng.normal(-1.0, 2.0, (d, r, d, r))
    pair[rng.random(pair.shape) < 0.3] = -3.0
    allowed = (pair.reshape(d, r, -1).max(-1) > 0.0) if d > 1 else np.zeros((d, r), bool)
    padded = np.zeros((d, r + 1, d, r + 1))
    padded[:, :r, :, :r] = pair
    return padded, allowed


@pytest.mark.parametrize("compiled", [True, False])
@pytest.mark.parametrize("budget", [40, 2000])
def test_compiled_enumeration_equals_numpy(compiled: bool, budget: int) -> None:
    """The compiled labelling enumeration gives the NumPy one's scores bit for bit, and gives
    up (None) exactly when it does; ``compiled=False`` runs the kernel's Python source."""
    from amber_loc.matching import ranges, ranges_kernels
    if compiled and not ranges_kernels.COMPILED:
        pytest.skip("numba not installed")
    kernel = ranges_kernels._KERNEL if compiled else ranges_kernels._KERNEL.py_func
    rng = np.random.default_rng(budget)
    given_up = scored = 0
    for _ in range(60 if compiled else 25):
        d, r = int(rng.integers(1, 9)), int(rng.integers(1, 7))
        if not compiled and d * r >= 20:
            continue  # the pure-Python loops are slow on big observers
        padded, allowed = _random_pairs(rng, d, r)
        ref = ranges.best_per_label_numpy(padded, allowed, budget)
        best = np.empty((d, r + 1))
        ok = kernel(padded, allowed, budget, best)
        assert ok == (ref is not None)
        if ok:
            assert np.array_equal(best, ref)
            scored += 1
        else:
            given_up += 1
    assert scored > 3 and (given_up > 0 or budget > 100 or not compiled)
