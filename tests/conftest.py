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
