"""Loaders of the real recordings (amber_loc.data.real): shapes, sensor ids, ranges and bearings
against the motion-capture truth, the dispatcher, and a save/load round trip.

Dataset tests skip when the shared data folder is absent; the dispatcher, binning and synthetic
robustness tests run everywhere. Each recording is loaded once per module.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from amber_loc.data import Sequence
from amber_loc.data.real import (
    KINDS,
    available_real,
    default_real_root,
    detect_kind,
    load_lias_planar_rbl,
    load_mrclam_dataset6,
    load_murp_multirobot,
    load_rcv_uwb_drone,
    load_real,
    load_tiers_4robots,
)
from amber_loc.data.real._common import bin_latest, frame_index

ROOT = default_real_root()
AVAILABLE = available_real()


def _dir(kind: str) -> Path:
    if kind not in AVAILABLE:
        pytest.skip(f"shared real data for {kind} not found under {ROOT} "
                    f"(set AMBER_REAL_DATA to the folder holding {kind}/)")
    return AVAILABLE[kind]


def _one(seqs: list[Sequence]) -> Sequence:
    assert len(seqs) == 1, [s.name for s in seqs]
    return seqs[0]


@pytest.fixture(scope="module")
def lias() -> Sequence:
    return _one(load_lias_planar_rbl(_dir("lias_planar_rbl")))


@pytest.fixture(scope="module")
def rcv() -> Sequence:
    return _one(load_rcv_uwb_drone(_dir("rcv_uwb_drone")))


@pytest.fixture(scope="module")
def murp() -> Sequence:
    return _one(load_murp_multirobot(_dir("murp_multirobot")))


@pytest.fixture(scope="module")
def tiers() -> Sequence:
    return _one(load_tiers_4robots(_dir("tiers_4robots")))


@pytest.fixture(scope="module")
def mrclam() -> Sequence:
    return _one(load_mrclam_dataset6(_dir("mrclam_dataset6")))


# ---- helpers ----------------------------------------------------------------------------------
def residual_stats(seq: Sequence) -> tuple[float, float]:
    """(raw median of meas - true, median |residual| after a per-slot median bias)."""
    a = seq.arrays
    v, e = a["range_valid"], a["gt_range_error"]
    bias = np.array([np.median(e[v[:, m], m]) if v[:, m].any() else 0.0
                     for m in range(v.shape[1])])
    return float(np.median(e[v])), float(np.median(np.abs(e - bias)[v]))


def frame_time_distances(seq: Sequence) -> np.ndarray:
    """(F, M) antenna distances at the frame times, from the layout and truth positions only."""
    a, lay = seq.arrays, seq.layout
    owner, slot = lay.sensor_owner, lay.sensor_slot
    f = len(seq)

    def pos(ids: np.ndarray) -> np.ndarray:
        out = np.zeros((f, ids.size, 3))
        for c, s in enumerate(ids):
            out[:, c] = (a["anchor_positions"][slot[s]] if owner[s] < 0
                         else a["gt_tag_positions"][:, owner[s], slot[s]])
        return out
    return np.linalg.norm(pos(a["range_tx"]) - pos(a["range_rx"]), axis=-1)


def check_common(seq: Sequence, n: int, anchors: int, tags: int, m: int, rate: float) -> None:
    a = seq.arrays
    assert seq.layout.num_robots == n and seq.layout.num_anchors == anchors
    assert seq.layout.tags_per_robot == tags and a["range_tx"].shape == (m,)
    f = len(seq)
    assert a["range_value"].shape == (f, m) and a["gt_tag_positions"].shape == (f, n, tags, 3)
    np.testing.assert_array_equal(a["step"], np.arange(f))
    np.testing.assert_allclose(np.diff(a["time"]), 1.0 / rate, atol=1e-9)
    for key, v in a.items():
        if v.dtype.kind == "f":
            assert np.isfinite(v).all(), key
    v = a["range_valid"]
    assert (a["range_value"][~v] == 0).all() and (a["gt_range_error"][~v] == 0).all()
    assert (a["range_value"][v] > 0).all()
    np.testing.assert_allclose(a["gt_range_error"][v],
                               (a["range_value"] - a["gt_range_true"])[v], atol=1e-12)
    np.testing.assert_array_equal(a["gt_range_outlier"],
                                  v & (np.abs(a["gt_range_error"]) > 1.0))
    assert not a["gt_range_nlos"].any() and not a["gt_collisions"].any()
    assert not a["odom_valid"].any() and not a["odom_velocity"].any()
    assert (np.abs(a["gt_yaw"]) <= np.pi).all()
    meta = seq.meta
    assert meta["kind"] == "real" and meta["rate_hz"] == rate and meta["citation"]
    assert meta["source"] in KINDS
    # range ends are owned by the right robots / anchors (tx is always a tag)
    assert (seq.layout.sensor_owner[a["range_tx"]] >= 0).all()


def check_heading_is_course(seq: Sequence, min_speed: float = 0.1) -> None:
    """Ground vehicles drive forward: yaw (the pose convention, and the time base behind the
    velocity) agrees with the direction of travel."""
    a = seq.arrays
    v = a["gt_velocity"]
    moving = np.linalg.norm(v[..., :2], axis=-1) > min_speed
    course = np.arctan2(v[..., 1], v[..., 0])
    off = np.abs(np.angle(np.exp(1j * (course - a["gt_yaw"]))))[moving]
    assert moving.sum() > 20 and np.mean(off < np.radians(30)) > 0.9


def check_no_camera(seq: Sequence) -> None:
    a = seq.arrays
    assert a["bearing_valid"].shape[-1] == 1 and not a["bearing_valid"].any()
    assert not a["bearing_measured"].any() and (a["gt_bearing_robot"] == -2).all()
    assert not a["bearing_vectors"].any() and not a["gt_visible"].any()


def check_truth_geometry(seq: Sequence, max_speed: float) -> None:
    """range_true is the geometry of the layout's ids: exact at the frame time for invalid
    slots, within the motion of one frame period for valid ones (truth at the reading time)."""
    a = seq.arrays
    d = frame_time_distances(seq)
    v = a["range_valid"]
    np.testing.assert_allclose(a["gt_range_true"][~v], d[~v], atol=1e-9)
    assert np.abs(a["gt_range_true"] - d)[v].max() <= 2 * max_speed / seq.meta["rate_hz"] + 0.02


# ---- LIAS -----------------------------------------------------------------------------------
def test_lias_layout_and_ids(lias: Sequence) -> None:
    check_common(lias, n=1, anchors=8, tags=3, m=24, rate=10.0)
    check_no_camera(lias)
    a = lias.arrays
    assert abs(len(lias) - 1291) <= 2
    np.testing.assert_allclose(a["anchor_positions"][0], [-3.4203, 3.0053, 1.0442])
    np.testing.assert_allclose(a["tag_offsets"][2], [0.2034, 0.1451, -0.0008])
    anchor, tag = np.divmod(np.arange(24), 3)  # anchor-major, as the csv columns
    np.testing.assert_array_equal(a["range_tx"], 8 + tag)
    np.testing.assert_array_equal(a["range_rx"], anchor)
    assert (lias.layout.sensor_owner[a["range_rx"]] == -1).all()
    assert lias.meta["max_tilt_deg"] < 3.0  # roll/pitch ~0: yaw-only pose is fine
    assert a["range_valid"].mean() > 0.95
    speed = np.linalg.norm(a["gt_velocity"], axis=-1)
    assert 0.1 < np.median(speed[speed > 0.05]) < 0.5  # the "mid" run, ~0.23 m/s on average
    check_truth_geometry(lias, max_speed=float(speed.max()))
    check_heading_is_course(lias)


def test_lias_ranges_match_truth(lias: Sequence) -> None:
    raw, debiased = residual_stats(lias)
    assert 0.12 < raw < 0.22  # README: ranges read long, +0.17 m
    assert debiased <= 0.06  # measured 4.7 cm


def test_lias_calibration() -> None:
    seq = _one(load_lias_planar_rbl(_dir("lias_planar_rbl"), calibrated=True))
    cal = seq.meta["calibration"]
    assert sorted(cal) == ["bias", "sigma", "slope"] and all(len(v) == 24 for v in cal.values())
    raw, debiased = residual_stats(seq)
    e = seq.arrays["gt_range_error"][seq.arrays["range_valid"]]
    assert abs(raw) < 0.03 and np.median(np.abs(e)) <= 0.06  # README: 4.7 cm calibrated
    assert debiased <= 0.06


# ---- RCV ------------------------------------------------------------------------------------
def test_rcv_layout_and_outliers(rcv: Sequence) -> None:
    check_common(rcv, n=1, anchors=4, tags=1, m=4, rate=10.0)
    check_no_camera(rcv)
    a = rcv.arrays
    np.testing.assert_allclose(a["anchor_positions"][0], [0.941, 2.334, 1.092])
    np.testing.assert_array_equal(a["tag_offsets"], np.zeros((1, 3)))
    np.testing.assert_array_equal(a["range_tx"], [4, 4, 4, 4])
    np.testing.assert_array_equal(a["range_rx"], [0, 1, 2, 3])
    np.testing.assert_allclose(a["gt_tag_positions"][:, 0, 0], a["gt_position"][:, 0])
    assert rcv.meta["time_offset_s"] == -0.08
    out = a["gt_range_outlier"]
    assert 3 <= out.sum() <= 40 and a["range_value"][out].max() > 10.0  # kept, flagged
    speed = float(np.linalg.norm(a["gt_velocity"], axis=-1).max())
    check_truth_geometry(rcv, max_speed=speed)


def test_rcv_ranges_match_truth_and_offset_helps(rcv: Sequence) -> None:
    raw, debiased = residual_stats(rcv)
    assert 0.15 < raw < 0.28  # README: +0.22 m
    assert debiased <= 0.04  # measured 3.2 cm at -0.08 s
    _, at_zero = residual_stats(_one(load_rcv_uwb_drone(_dir("rcv_uwb_drone"), time_offset=0.0)))
    assert debiased < at_zero - 0.002  # measured 3.6 cm at 0 s


# ---- MURP -----------------------------------------------------------------------------------
def test_murp_layout_and_ids(murp: Sequence) -> None:
    check_common(murp, n=3, anchors=0, tags=6, m=216, rate=1.0)
    check_no_camera(murp)
    a, lay = murp.arrays, murp.layout
    assert len(murp) == 211
    np.testing.assert_allclose(np.linalg.norm(a["tag_offsets"], axis=1), 0.32)
    owner_tx, owner_rx = lay.sensor_owner[a["range_tx"]], lay.sensor_owner[a["range_rx"]]
    pairs = [tuple(p) for p in murp.meta["pairs"]]
    assert pairs == [(1, 2), (1, 3), (2, 1), (2, 3), (3, 1), (3, 2)]
    for p, (base, targ) in enumerate(pairs):
        sl = slice(36 * p, 36 * (p + 1))
        assert (owner_tx[sl] == base - 1).all() and (owner_rx[sl] == targ - 1).all()
    np.testing.assert_array_equal(lay.sensor_slot[a["range_tx"][:36]], np.repeat(np.arange(6), 6))
    np.testing.assert_array_equal(lay.sensor_slot[a["range_rx"][:36]], np.tile(np.arange(6), 6))
    check_heading_is_course(murp)


def test_murp_truth_reproduces_dataset_truth(murp: Sequence) -> None:
    """range_true (from poses + solved extrinsics) equals the files' own I_J_t columns."""
    path = next(Path(_dir("murp_multirobot")).rglob("*_base-2_targ-3_win-1_step-1.csv"))
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    col = {n: c for c, n in enumerate(rows[0])}
    truth = np.array([[float(r[col[f"{i}_{j}_t"]]) for i in range(1, 7) for j in range(1, 7)]
                      for r in rows[1:]])
    np.testing.assert_allclose(murp.arrays["gt_range_true"][:, 3 * 36:4 * 36], truth, atol=1e-9)


def test_murp_ranges_match_truth(murp: Sequence) -> None:
    raw, debiased = residual_stats(murp)
    e = murp.arrays["gt_range_error"][murp.arrays["range_valid"]]
    assert abs(raw) < 0.05 and 0.07 < np.median(np.abs(e)) < 0.14  # README: 10-12 cm
    assert debiased <= 0.08  # measured 6.0 cm


# ---- TIERS ----------------------------------------------------------------------------------
def test_tiers_layout_and_ids(tiers: Sequence) -> None:
    check_common(tiers, n=4, anchors=0, tags=1, m=6, rate=10.0)
    check_no_camera(tiers)
    a = tiers.arrays
    # robots 0..3 = turtle01, 03, 04, 05; slots 3_1, 4_1, 5_1, 4_3, 5_3, 5_4
    np.testing.assert_array_equal(a["range_tx"], [0, 0, 0, 1, 1, 2])
    np.testing.assert_array_equal(a["range_rx"], [1, 2, 3, 2, 3, 3])
    assert (a["gt_position"][..., 2] == 0).all()
    assert not a["range_valid"][0, [1, 4]].any()  # npz 0 = not yet received (4_1, 5_3)
    still = np.linalg.norm(a["gt_position"][:, 3] - a["gt_position"][0, 3], axis=-1)
    moved = np.linalg.norm(a["gt_position"][:, :3] - a["gt_position"][:1, :3], axis=-1)
    assert still.max() < 0.05 and (moved.max(0) > 1.0).all()  # turtle05 is static
    assert tiers.meta["sample_rate_hz"] == 7.31
    assert abs(a["time"][-1] - 1507 / 7.31) < 0.1
    speed = float(np.linalg.norm(a["gt_velocity"], axis=-1).max())
    check_truth_geometry(tiers, max_speed=speed)
    check_heading_is_course(tiers)


def test_tiers_ranges_match_truth(tiers: Sequence) -> None:
    raw, debiased = residual_stats(tiers)
    a = tiers.arrays
    v, e = a["range_valid"], a["gt_range_error"]
    biases = [np.median(e[v[:, m], m]) for m in range(6)]
    assert raw > 0.2 and min(biases) > 0.1 and max(biases) < 0.6  # README: +0.19 .. +0.49 m
    assert debiased <= 0.07  # measured 5.0 cm


# ---- MRCLAM ---------------------------------------------------------------------------------
def test_mrclam_layout(mrclam: Sequence) -> None:
    a = mrclam.arrays
    f = len(mrclam)
    assert mrclam.layout.num_robots == 5 and mrclam.layout.num_anchors == 0
    assert a["range_tx"].shape == (0,) and a["range_value"].shape == (f, 0)
    assert a["gt_range_true"].shape == (f, 0) and a["range_valid"].dtype == bool
    k = mrclam.meta["max_detections"]
    assert a["bearing_vectors"].shape == (f, 5, k, 3) and k >= 2
    assert abs(f - 7719) <= 2  # Robot1's Vicon ends at 771.9 s
    np.testing.assert_allclose(np.diff(a["time"]), 0.1, atol=1e-9)
    assert not a["odom_valid"].any()
    check_heading_is_course(mrclam, min_speed=0.05)
    for key, v in a.items():
        if v.dtype.kind == "f":
            assert np.isfinite(v).all(), key


def test_mrclam_bearings(mrclam: Sequence) -> None:
    a = mrclam.arrays
    v, vec, true = a["bearing_valid"], a["bearing_vectors"], a["gt_bearing_true"]
    robot = a["gt_bearing_robot"]
    assert v.sum() > 3000
    np.testing.assert_allclose(np.linalg.norm(vec[v], axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(true[v], axis=-1), 1.0, atol=1e-12)
    assert (vec[v][:, 2] == 0).all() and not vec[~v].any() and not true[~v].any()
    assert ((robot == -2) == ~v).all() and ((robot[v] >= 0) & (robot[v] < 5)).all()
    observer = np.broadcast_to(np.arange(5)[None, :, None], robot.shape)
    assert (robot[v] != observer[v]).all()
    # valid slots first, padding after
    assert (np.diff(v.astype(int), axis=-1) <= 0).all()
    angle = np.degrees(np.arccos(np.clip((vec[v] * true[v]).sum(-1), -1.0, 1.0)))
    assert np.median(angle) <= 0.5 and np.percentile(angle, 90) <= 1.5  # README 0.29 / 1.0
    assert (a["bearing_measured"] | ~v.any(-1)).all()
    # visible[i, j] exactly where i detected j
    vis = np.zeros_like(a["gt_visible"])
    fi, oi, ki = np.nonzero(v)
    vis[fi, oi, robot[fi, oi, ki]] = True
    np.testing.assert_array_equal(vis, a["gt_visible"])


def test_mrclam_anonymous(mrclam: Sequence) -> None:
    frame = mrclam.frame(100)
    assert set(vars(frame.bearings)) == {"vectors", "valid", "measured"}
    a = mrclam.arrays
    v, robot = a["bearing_valid"], a["gt_bearing_robot"]
    multi = np.argwhere(v.sum(-1) >= 2)
    assert len(multi) > 50
    ids = [robot[f, i][v[f, i]] for f, i in multi]
    ascending = np.mean([np.all(np.diff(x) > 0) for x in ids])
    descending = np.mean([np.all(np.diff(x) < 0) for x in ids])
    assert ascending < 0.8 and descending < 0.8  # shuffled, not ordered by identity


def test_mrclam_options() -> None:
    d = _dir("mrclam_dataset6")
    one = _one(load_mrclam_dataset6(d, duration=60.0, landmarks_as_clutter=True, seed=1))
    again = _one(load_mrclam_dataset6(d, duration=60.0, landmarks_as_clutter=True, seed=1))
    other = _one(load_mrclam_dataset6(d, duration=60.0, landmarks_as_clutter=True, seed=2))
    assert len(one) == 601
    a = one.arrays
    clutter = a["gt_bearing_robot"] == -1
    assert clutter.sum() > 100 and not a["gt_bearing_true"][clutter].any()
    assert a["bearing_valid"][clutter].all()
    for key in ("bearing_vectors", "gt_bearing_robot"):
        np.testing.assert_array_equal(a[key], again.arrays[key])
    assert not np.array_equal(a["gt_bearing_robot"], other.arrays["gt_bearing_robot"])
    np.testing.assert_array_equal(np.sort(a["gt_bearing_robot"], -1),
                                  np.sort(other.arrays["gt_bearing_robot"], -1))
    assert len(one.meta["landmarks"]) == 15


# ---- dispatcher -------------------------------------------------------------------------------
def test_detect_kind_on_shared_data() -> None:
    if not AVAILABLE:
        pytest.skip(f"no shared real data under {ROOT}")
    for kind, path in AVAILABLE.items():
        assert detect_kind(path) == kind


def test_load_real_specs(tiers: Sequence) -> None:
    d = _dir("tiers_4robots")
    for spec in (str(d), f"tiers_4robots={d}", "tiers_4robots"):
        seq = _one(load_real(spec))
        assert seq.name == tiers.name and len(seq) == len(tiers)
    assert len(_one(load_real(str(d), rate_hz=5.0))) == pytest.approx(len(tiers) / 2, abs=1)


def test_load_real_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="bogus") as e:
        load_real(f"bogus={tmp_path}")
    assert all(k in str(e.value) for k in KINDS)
    with pytest.raises(ValueError, match="cannot detect") as e:
        load_real(str(tmp_path))
    assert str(tmp_path) in str(e.value) and "Barcodes.dat" in str(e.value)
    assert all(k in str(e.value) for k in KINDS)
    for kind in KINDS:
        with pytest.raises(ValueError) as e:
            load_real(f"{kind}={tmp_path}")
        assert str(tmp_path) in str(e.value) and "allowed kinds" in str(e.value)
    with pytest.raises(ValueError, match="not a directory"):
        load_real(f"lias_planar_rbl={tmp_path / 'nope'}")
    with pytest.raises(ValueError, match="UWB_dynamic_exp"):
        load_lias_planar_rbl(tmp_path)


def test_default_root_and_available(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("AMBER_REAL_DATA", str(tmp_path))
    assert default_real_root() == tmp_path and available_real() == {}
    (tmp_path / "mrclam_dataset6").mkdir()
    (tmp_path / "mrclam_dataset6" / "Barcodes.dat").write_text("1 5\n")
    assert available_real() == {"mrclam_dataset6": tmp_path / "mrclam_dataset6"}
    monkeypatch.delenv("AMBER_REAL_DATA")
    assert default_real_root().parts[-3:] == ("shared", "data", "real")


# ---- binning and robustness (no shared data needed) -------------------------------------------
def test_bin_latest_keeps_latest_valid_reading() -> None:
    frames = np.array([0.0, 0.1, 0.2])
    stamp = np.array([-0.05, 0.0, 0.05, 0.1, 0.1, 0.15, 0.19, 0.3, -0.2])
    slot = np.array([0, 0, 0, 0, 0, 1, 1, 0, 0])
    value = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, np.nan, 8.0, 9.0])
    b = bin_latest(frames, stamp, slot, value, 2)
    np.testing.assert_array_equal(frame_index(frames, stamp), [0, 0, 1, 1, 1, 2, 2, -1, -1])
    np.testing.assert_array_equal(b.valid, [[True, False], [True, False], [False, True]])
    np.testing.assert_array_equal(b.value, [[2.0, 0.0], [5.0, 0.0], [0.0, 6.0]])  # tie: later
    np.testing.assert_array_equal(b.stamp[b.valid], [0.0, 0.1, 0.15])


def _write_fake_lias(d: Path) -> None:
    """1.5 s of a static trolley with ranges reading 0.1 m long, messy cells and stamps."""
    from amber_loc.data.real.lias_planar_rbl import ANCHORS, TAG_OFFSETS
    p = np.array([0.5, -0.2, 0.9])
    true = np.linalg.norm(p + TAG_OFFSETS[None, :, :] - ANCHORS[:, None, :], axis=-1).ravel()
    with (d / "motion_capture_dynamic_exp_mid.csv").open("w") as fh:
        fh.write("time,x,y,z,rotation,,,\n")
        for i in range(160):
            s = f"2022-08-15 9:00:{i * 0.01:06.3f}"
            row = f"{s},{p[0]},{p[1]},{p[2]},0,1,0,0\n"  # x, w, z, y: identity
            fh.write(row + (row if i % 7 == 0 else ""))  # duplicated stamps
            if i == 80:
                fh.write(f"{s},nan,{p[1]},,0,1,0,0\n")  # broken row
    with (d / "UWB_dynamic_exp_mid.csv").open("w") as fh:
        for i in range(150):
            cells = [f"{v:.3f}" for v in true + 0.1]
            if i >= 100:
                cells[5] = ""  # slot 5 goes silent
            if i % 10 == 3:
                cells[6] = "nan"
            fh.write(f"2022-08-15 9:00:{0.005 + i * 0.01:06.3f}," + ",".join(cells) + "\n")


def test_lias_synthetic_messy_files(tmp_path: Path) -> None:
    _write_fake_lias(tmp_path)
    seq = _one(load_real(str(tmp_path)))
    a = seq.arrays
    assert seq.meta["calibration"] is None and len(seq) == 15
    for key, v in a.items():
        if v.dtype.kind == "f":
            assert np.isfinite(v).all(), key
    v = a["range_valid"]
    np.testing.assert_allclose(a["gt_range_error"][v], 0.1, atol=2e-3)
    assert v[:11, 5].all() and not v[11:, 5].any()  # frame 10 holds the reading at 0.995 s
    assert v[:, 6].all() and v.sum() == v.size - (v.shape[0] - 11)
    np.testing.assert_allclose(a["gt_yaw"], 0.0, atol=1e-12)


def test_round_trip(tmp_path: Path) -> None:
    if "tiers_4robots" in AVAILABLE:
        seq = _one(load_tiers_4robots(AVAILABLE["tiers_4robots"])).slice(100, 160)
    else:
        _write_fake_lias(tmp_path)
        seq = _one(load_lias_planar_rbl(tmp_path)).slice(2, 12)
    back = Sequence.load(seq.save(tmp_path / "part.npz"))
    assert back.name == seq.name and back.meta == seq.meta and len(back) == len(seq)
    assert set(back.arrays) == set(seq.arrays)
    for key, v in seq.arrays.items():
        np.testing.assert_array_equal(back.arrays[key], v, err_msg=key)
        assert back.arrays[key].dtype == v.dtype, key
    f, g = back.frame(3), back.truth(3)
    assert f.time == seq.frame(3).time and np.array_equal(g.position, seq.truth(3).position)
