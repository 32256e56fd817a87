from dataclasses import replace

import numpy as np
import pytest
import torch

from amber_env import swarm_v0
from amber_env.measurements import BearingMeasurements


def random_actions(env, rng):
    return {a: rng.uniform(-1, 1, env.action_space(a).shape).astype(np.float32)
            for a in env.agents}


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def frame_arrays(env):
    """Every array of the latest frame and ground truth, flattened to a dict."""
    f, g = env.unwrapped.measurements(), env.unwrapped.ground_truth()
    out = {"step": np.array(f.step)}
    for name, part in (("r", f.ranges), ("b", f.bearings), ("o", f.odometry)):
        for k, v in vars(part).items():
            out[f"{name}.{k}"] = v
    for k, v in vars(g).items():
        out[f"gt.{k}"] = np.asarray(v)
    return out


def make(**kw):
    return swarm_v0.parallel_env(**kw)


@pytest.fixture(scope="module")
def torch_one_thread():
    """Small tensor problems: one intra-op thread is faster and steadier on a shared box; the
    caller's setting is restored afterwards."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def bench_prior_scene(robots: int, seed: int, frames: int, noise_seed: int):
    """A cluttered matching scene with the bench's prior: (sequence, (T, N, 4) noisy poses,
    (N, 4, 4) their diagonal covariance)."""
    from amber_loc.matching.data import BENCH_NOISE, noisy_poses, simulate_corpus
    seq = simulate_corpus([(robots, 1.0, seed)], frames)[0]
    poses = noisy_poses(seq, BENCH_NOISE, np.random.default_rng(noise_seed))
    cov = np.zeros((robots, 4, 4))
    cov[:, [0, 1, 2, 3], [0, 1, 2, 3]] = [BENCH_NOISE.pos_sigma ** 2] * 3 + [
        BENCH_NOISE.yaw_sigma ** 2]
    return seq, poses, cov


def frame_seeing(seq, vectors):
    """Frame 0 of ``seq`` with observer 0 seeing ``vectors`` (D, 3) and nobody else anything."""
    frame = seq.frame(0)
    n, k = frame.bearings.valid.shape
    vec, valid = np.zeros((n, k, 3)), np.zeros((n, k), bool)
    vec[0, : len(vectors)], valid[0, : len(vectors)] = vectors, True
    return replace(frame, bearings=BearingMeasurements(vec, valid, np.ones(n, bool)))


def unit_bearings(deg):
    a = np.radians(np.atleast_1d(deg))
    return np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1)


def poses_ahead(xy):
    """Observer 0 at the origin facing +x, the others at ``xy`` or far behind it."""
    poses = np.zeros((6, 4))
    poses[1:, 0] = -4.0 - np.arange(5)  # behind the camera
    poses[1: 1 + len(xy), :2] = xy
    return poses
