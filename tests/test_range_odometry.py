"""The range-odometry window: pair fits, bearing choice, and the tracker check."""

import numpy as np
import pytest

from amber_loc.problem import to_reference
from amber_loc.trackers import PGOOptions
from amber_loc.trackers.range_odometry import RangeOdometryCheck, RangeOdometryWindow, fit_pairs

from helpers_sim import record


def _track(speed, rate, w=40, dt=0.1, yaw0=0.0):
    """A unicycle track (W,) complex from the origin and its heading increments (W,)."""
    yaw = yaw0 + rate * dt * np.arange(w)
    z = np.concatenate([[0], np.cumsum(speed * dt * np.exp(1j * yaw[:-1]))])
    return z, yaw - yaw0


def _ranges(a, b, g, psi):
    return np.abs(g + np.exp(1j * psi) * b - a)


@pytest.mark.parametrize("noise", [0.0, 0.05])
def test_fit_pairs_recovers_start_poses_of_turning_robots(noise):
    rng = np.random.default_rng(0)
    a = np.stack([_track(1.0, 0.6)[0], _track(0.8, -0.4)[0], _track(1.2, 0.9)[0]])
    b = np.stack([_track(0.9, -0.5)[0], _track(1.1, 0.3)[0], _track(0.7, 0.0)[0]])
    g = np.array([2.0 + 1.0j, -1.5 + 2.5j, 3.0 - 2.0j])
    psi = np.array([0.7, -2.0, 2.9])
    r = _ranges(a, b, g[:, None], psi[:, None]) + noise * rng.standard_normal(a.shape)
    r[1, ::7] = np.nan  # dropouts
    fit = fit_pairs(a, b, r)
    tol = 0.02 if noise == 0 else 0.3
    assert np.abs(fit.g - g).max() < tol
    assert np.abs(np.angle(np.exp(1j * (fit.psi - psi)))).max() < (0.01 if noise == 0 else 0.15)
    assert (fit.rms < 0.01 + 2 * noise).all()
    assert fit.count.tolist() == [40, 34, 40]
    assert fit.cov.shape == (3, 3, 3) and (np.linalg.eigvalsh(fit.cov) > 0).all()


def test_bearings_choose_between_mirror_fits_of_straight_motion():
    # both robots drive straight along x: ranges cannot tell j from its mirror across the track
    a, ya = _track(1.0, 0.0)
    b, yb = _track(0.5, 0.0)
    g, psi = 1.0 + 2.0j, 0.3
    r = _ranges(a, b, g, psi)[None]
    no_bearing = fit_pairs(a[None], b[None], r)
    assert no_bearing.ratio[0] < 1.5  # the mirror image fits as well
    pj = g + np.exp(1j * psi) * b
    det_ref = np.angle(pj - a) - ya  # what the reference sees of j, in its body frame
    det_j = np.angle(a - pj) - (psi + yb)
    clutter = np.random.default_rng(1).uniform(-np.pi, np.pi, (a.size, 2))
    dets_ref = np.column_stack([det_ref, clutter[:, 0]])[None]
    dets_j = np.column_stack([det_j, clutter[:, 1]])[None]
    fit = fit_pairs(a[None], b[None], r, bearings=(ya[None], yb[None], dets_ref, dets_j))
    assert abs(fit.g[0] - g) < 0.05 and abs(fit.psi[0] - psi) < 0.02
    assert fit.hits[0] >= 2 * a.size - 2 and fit.ratio[0] >= 10


@pytest.fixture(scope="module")
def moving_lab():
    return record("cluttered_lab", steps=45, seed=3, camera={"clutter_rate": 0.5})


def _truth_in(seq, t, ref):
    g = seq.truth(t)
    world = np.column_stack([g.position, g.yaw])
    return to_reference(world, world[ref])


def _push(window, seq, upto):
    for t in range(upto + 1):
        dt = 0.0 if t == 0 else seq.frame(t).time - seq.frame(t - 1).time
        window.push(seq.frame(t), dt)


def test_window_fit_places_the_robots_of_a_simulated_lab(moving_lab):
    seq, t = moving_lab, 40
    win = RangeOdometryWindow(30, bias=0.15)  # the scenario's mean UWB bias
    _push(win, seq, t)
    assert win.full and len(win) == 30
    refs = np.arange(seq.num_robots)
    poses, fit, pairs = win.fit(refs)
    err = np.linalg.norm(poses[pairs["view"], pairs["other"], :2] - np.stack(
        [_truth_in(seq, t, v) for v in refs])[pairs["view"], pairs["other"], :2], axis=1)
    sure = fit.ratio >= 10  # a wide lead in bearing hits over every other basin
    assert sure.sum() >= err.size // 4
    assert np.median(err[sure]) < 0.3 and np.median(err) < 0.8
    assert pairs["ref"].size == fit.g.size == seq.num_robots * (seq.num_robots - 1)


def test_check_keeps_right_estimates_and_moves_a_far_off_robot(moving_lab):
    seq = moving_lab
    n = seq.num_robots
    truth = np.stack([_truth_in(seq, 40, v) for v in range(n)])
    check = RangeOdometryCheck(frames=30, bias=0.15)
    for t in range(41):
        dt = 0.0 if t == 0 else seq.frame(t).time - seq.frame(t - 1).time
        check.window.push(seq.frame(t), dt)
    check._since = 10**6  # due now: one more frame-free check on the same window
    check.window.push = lambda frame, dt: None  # type: ignore[method-assign]
    refs, alive = np.arange(n), np.ones(n, bool)
    assert check.update(seq.frame(40), 0.1, truth, refs, alive) == []
    off = truth.copy()
    # a pair the window fits with a wide lead (seed 3), turned 60 deg about its reference
    z = (off[1, 3, 0] + 1j * off[1, 3, 1]) * np.exp(1j * np.pi / 3)
    off[1, 3, [0, 1, 3]] = [z.real, z.imag, off[1, 3, 3] + np.pi / 3]
    check._since = 10**6
    moved = check.update(seq.frame(40), 0.1, off, refs, alive)
    assert [(v, j) for v, j, _, _ in moved] == [(1, 3)]
    pose, var = moved[0][2], moved[0][3]
    assert np.linalg.norm(pose[:2] - truth[1, 3, :2]) < 0.5
    assert (var >= 0.3 ** 2 - 1e-12).all()


def test_range_odometry_options_are_validated():
    with pytest.raises(ValueError, match="range_odometry"):
        PGOOptions(range_odometry="yes")
    with pytest.raises(ValueError, match="range_odometry_frames"):
        PGOOptions(range_odometry_frames=2)
    with pytest.raises(ValueError, match="frames"):
        RangeOdometryWindow(3)


def test_checks_run_every_5_frames_early_and_every_20_later(moving_lab, monkeypatch):
    import amber_loc.trackers.range_odometry as ro
    monkeypatch.setattr(ro, "RO_EARLY_FRAMES", 20)
    check = RangeOdometryCheck(frames=30)
    due = []
    monkeypatch.setattr(check.window, "pairs", lambda *a, **k: due.append(t) or {
        "det_ref": np.zeros((0, 1, 1)), "det": np.zeros((0, 1, 1))})
    monkeypatch.setattr(check.window, "score", lambda w, p: (np.zeros(0), np.zeros(0)))
    n = moving_lab.num_robots
    for t in range(45):
        check.update(moving_lab.frame(t), 0.1, np.zeros((n, n, 4)), np.arange(n),
                     np.ones(n, bool))
    assert due == [14, 19, 39]  # 15 frames in, then every 5 up to frame 20, then every 20
