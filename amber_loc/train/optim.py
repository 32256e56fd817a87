"""The one optimizer step every training loop here takes."""

from __future__ import annotations

from collections.abc import Iterable

import torch

__all__ = ["clipped_step"]


def clipped_step(opt: torch.optim.Optimizer, loss: torch.Tensor,
                 params: Iterable[torch.nn.Parameter], clip: float) -> float:
    """Backpropagate ``loss``, clip the gradient norm of ``params`` to ``clip``, step ``opt``;
    returns the loss value."""
    opt.zero_grad()
    loss.backward()
    torch.nn.utils.clip_grad_norm_(params, clip)
    opt.step()
    return float(loss.detach())
