"""Permutation-invariant features over the neighbour slots (DeepSets or attention).

Observation layout (see :mod:`amber_env.tasks.base` and :mod:`amber_loc.wrappers`)::

    [ base 16: own 5 | odometry 4 | target 4 | extra 3 ] [ K x 5: dx, dy, dz, dist, mask ]
    [ optional covariance features: own std, leader std, K x neighbour std ]

Each neighbour slot (its 5 values, plus its std with covariance features) goes through a shared
MLP ``phi``; masked mean and max pooling (DeepSets) or masked attention pooling with a query
from the agent's own features make the result independent of the slot order and of how many
slots are filled, so one policy runs on any robot count.
"""

from __future__ import annotations

import gymnasium
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from amber_env.belief import NEIGHBOUR_FEATURES

from .vec_env import BASE_DIM

__all__ = ["NeighbourSetExtractor", "infer_k"]


def infer_k(dim: int, cov: bool) -> int:
    """Neighbour-slot count of an observation of length ``dim``."""
    per, fixed = (NEIGHBOUR_FEATURES + 1, BASE_DIM + 2) if cov else (NEIGHBOUR_FEATURES, BASE_DIM)
    k, rem = divmod(dim - fixed, per)
    if rem or k < 0:
        raise ValueError(f"observation length {dim} does not fit the layout (cov={cov})")
    return k


def _mlp(inp: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(inp, hidden), nn.Tanh(), nn.Linear(hidden, out), nn.Tanh())


class NeighbourSetExtractor(BaseFeaturesExtractor):
    """SB3 features extractor; ``mode`` is ``"deepsets"`` or ``"attention"``.

    Args:
        observation_space: a flat ``Box`` in the layout above.
        cov: the observation carries covariance features.
        hidden: width of the MLPs; ``features_dim``: output width.
        scale: inputs are multiplied by it (distances in m become O(1)).
    """

    def __init__(self, observation_space: gymnasium.spaces.Box, cov: bool = False,
                 mode: str = "deepsets", hidden: int = 64, features_dim: int = 128,
                 scale: float = 0.5) -> None:
        super().__init__(observation_space, features_dim)
        if mode not in ("deepsets", "attention"):
            raise ValueError(f"mode={mode!r}; allowed 'deepsets', 'attention'")
        self.cov, self.mode, self.scale = cov, mode, scale
        self.k = infer_k(int(observation_space.shape[0]), cov)
        own_in = BASE_DIM + (2 if cov else 0)
        slot_in = NEIGHBOUR_FEATURES + (1 if cov else 0)
        self.own = _mlp(own_in, hidden, hidden)
        self.phi = _mlp(slot_in, hidden, hidden)
        if mode == "attention":
            self.query = nn.Linear(hidden, hidden)
            self.key = nn.Linear(hidden, hidden)
        pooled = hidden if mode == "attention" else 2 * hidden
        self.head = nn.Sequential(nn.Linear(hidden + pooled, features_dim), nn.Tanh())

    def split(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Own features (B, own_in), slots (B, K, slot_in) and masks (B, K)."""
        k, nb_end = self.k, BASE_DIM + self.k * NEIGHBOUR_FEATURES
        own = obs[:, :BASE_DIM]
        slots = obs[:, BASE_DIM:nb_end].reshape(-1, k, NEIGHBOUR_FEATURES)
        mask = slots[..., NEIGHBOUR_FEATURES - 1] > 0.5
        if self.cov:
            own = torch.cat([own, obs[:, nb_end:nb_end + 2]], 1)
            slots = torch.cat([slots, obs[:, nb_end + 2:nb_end + 2 + k, None]], 2)
        return own, slots, mask

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        own, slots, mask = self.split(obs)
        h_own = self.own(own * self.scale)
        if self.k == 0:
            pooled = torch.zeros(obs.shape[0], self.head[0].in_features - h_own.shape[1],
                                 device=obs.device)
            return self.head(torch.cat([h_own, pooled], 1))
        h = self.phi(slots * self.scale)
        m = mask.unsqueeze(-1).to(h.dtype)
        if self.mode == "deepsets":
            mean = (h * m).sum(1) / m.sum(1).clamp_min(1.0)
            mx = torch.where(m > 0, h, torch.full_like(h, -1.0)).amax(1)
            pooled = torch.cat([mean, mx], 1)
        else:
            score = (self.key(h) * self.query(h_own).unsqueeze(1)).sum(-1) / h.shape[-1] ** 0.5
            score = score.masked_fill(~mask, -1e9)
            w = torch.softmax(score, 1) * mask.to(h.dtype)
            pooled = (w.unsqueeze(-1) * h).sum(1)
        return self.head(torch.cat([h_own, pooled], 1))
