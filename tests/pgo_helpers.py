"""Pose geometry shared by the pose-graph tests (independent of the solver's own code)."""

import torch


def world_points(x, off):
    """Body offsets ``off`` (..., 3) on poses ``x`` (..., 4) in the world frame."""
    c, s = torch.cos(x[..., 3]), torch.sin(x[..., 3])
    return x[..., :3] + torch.stack((c * off[..., 0] - s * off[..., 1],
                                     s * off[..., 0] + c * off[..., 1], off[..., 2]), -1)


def to_body(x, v):
    """World vectors ``v`` (..., 3) into the body frames of poses ``x`` (..., 4)."""
    c, s = torch.cos(x[..., 3]), torch.sin(x[..., 3])
    return torch.stack((c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1],
                        v[..., 2]), -1)
