"""The anchor-plane mirror check: a track on the wrong side of coplanar anchors is flipped,
one on the right side never is, and motion within the plane decides nothing."""

from types import SimpleNamespace

import numpy as np
import pytest

from amber_env.measurements import OdometryMeasurements
from amber_loc.trackers.pgo import PGOOptions, PGOTracker
from amber_loc.trackers.plane_mirror import AnchorMirrorCheck, anchor_plane

# a tunnel's two wall rows at two heights: all anchors on the plane z = 1.5 + y / 2.8
ANCHORS = np.array([[x, s * 2.8, 1.5 + s] for x in range(-20, 21, 8) for s in (-1.0, 1.0)])
DT = 0.1


def _flight(steps: int, vz: float, yaw: float = 0.4):
    """A robot flying straight at 0.7 m/s along its heading ``yaw`` while climbing at ``vz``:
    its poses (T, 4) and the frames' (noise-free) body-frame odometry."""
    t = np.arange(steps) * DT
    pos = np.column_stack([0.7 * np.cos(yaw) * t, -1.0 + 0.7 * np.sin(yaw) * t,
                           1.0 + vz * t])
    poses = np.column_stack([pos, np.full(steps, yaw)])
    odo = OdometryMeasurements(np.array([[0.7, 0.0, vz]]), np.zeros(1), np.ones(1, bool))
    return poses, SimpleNamespace(odometry=odo)


def _run(check, track, frame):
    flips = []
    for k in range(track.shape[0]):
        flips.append(bool(check.update(track[k:k + 1], frame, DT)[0]))
    return flips


def test_anchor_plane_and_mirror():
    c, n = anchor_plane(ANCHORS)
    assert abs(abs(n @ np.array([0.0, -1 / 2.8, 1.0])) / np.linalg.norm([1 / 2.8, 1]) - 1) < 1e-9
    check = AnchorMirrorCheck(ANCHORS)
    p = np.array([[3.0, -1.0, 2.4]])
    m = check.mirror(p)
    d_true = np.linalg.norm(ANCHORS[None] - p[:, None], axis=-1)
    d_mir = np.linalg.norm(ANCHORS[None] - m[:, None], axis=-1)
    np.testing.assert_allclose(d_true, d_mir, atol=1e-9)  # the same ranges on both sides
    np.testing.assert_allclose(check.mirror(m), p, atol=1e-12)
    cov = np.diag([0.1, 0.2, 0.3, 0.4])
    np.testing.assert_allclose(check.reflect_cov(check.reflect_cov(cov)), cov, atol=1e-12)


@pytest.mark.parametrize("yaw", [0.4, -2.0])
def test_a_mirrored_climb_is_flipped_and_the_true_one_is_not(yaw):
    truth, frame = _flight(80, vz=0.3, yaw=yaw)
    check = AnchorMirrorCheck(ANCHORS)
    mirrored = truth.copy()
    mirrored[:, :3] = check.mirror(truth[:, :3])
    flips = _run(check, mirrored, frame)
    assert any(flips) and flips.index(True) < 30  # decided within 3 s
    rng = np.random.default_rng(0)
    noisy = truth.copy()
    noisy[:, :3] += rng.normal(0.0, 0.03, (80, 3))
    assert not any(_run(AnchorMirrorCheck(ANCHORS), noisy, frame))


def test_motion_parallel_to_the_plane_decides_nothing():
    # level flight along the tunnel (x): no motion along the plane's normal
    truth, frame = _flight(100, vz=0.0, yaw=0.0)
    check = AnchorMirrorCheck(ANCHORS)
    mirrored = truth.copy()
    mirrored[:, :3] = check.mirror(truth[:, :3])
    assert not any(_run(check, mirrored, frame))


def test_pgo_option_is_checked_and_flips_in_the_tunnel():
    from amber_loc.data.scenes import load_scene, simulate
    from amber_loc.evaluate import frame_errors, run_tracker
    seq = simulate(load_scene("tunnel-fly"), "test", frames=60)
    errs = {}
    for on in (False, True):
        est = run_tracker(PGOTracker(PGOOptions(bias=0.2, plane_mirror_check=on)), seq)
        errs[on] = frame_errors(est, seq).per_frame_rmse[45:].mean()
    assert errs[True] < 0.5 < errs[False]
    with pytest.raises(ValueError, match="plane_mirror_check"):
        PGOOptions(plane_mirror_check=1)
