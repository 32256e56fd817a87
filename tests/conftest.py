import numpy as np
import pytest
import torch

from amber_env import swarm_v0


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
