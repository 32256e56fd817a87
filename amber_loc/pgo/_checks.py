"""Input validation shared by the factors and the solver (every failure is a ``ValueError``).

Messages name the argument, what was given (shape, dtype or offending value) and what is allowed.
Rows whose mask is off are never checked: they may hold NaN or garbage, and are replaced by benign
values (see :func:`clean`) before any arithmetic, so nothing of theirs reaches a result or a
gradient.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

__all__ = ["FLOAT_DTYPES", "check_tensor", "check_shape", "check_finite", "check_positive", "clean",
           "as_sigma", "as_mask"]

FLOAT_DTYPES = (torch.float32, torch.float64)


def _fmt(shape: Sequence[int | str]) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ")"


def check_tensor(name: str, value: object) -> Tensor:
    """``value`` must be a torch tensor."""
    if not isinstance(value, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    return value


def check_shape(name: str, t: Tensor, shape: Sequence[int | str]) -> None:
    """``t.shape`` must equal ``shape``; string entries (e.g. ``"B"``) are documentation only and
    must already have been resolved to ints by the caller."""
    want = tuple(int(s) for s in shape)
    if tuple(t.shape) != want:
        raise ValueError(f"{name} has shape {tuple(t.shape)}; expected {_fmt(want)}")


def check_float(name: str, t: Tensor, dtype: torch.dtype | None = None) -> None:
    """Floating dtype (float32/float64), equal to ``dtype`` when given."""
    if t.dtype not in FLOAT_DTYPES:
        raise ValueError(f"{name} has dtype {t.dtype}; expected torch.float32 or torch.float64")
    if dtype is not None and t.dtype != dtype:
        raise ValueError(f"{name} has dtype {t.dtype}; expected {dtype} like the other inputs")


def _active(t: Tensor, mask: Tensor | None) -> Tensor:
    """Entries of ``t`` (B, K, ...) in rows where ``mask`` (B, K) is on."""
    if mask is None:
        return t
    return t[mask]


def check_finite(name: str, t: Tensor, mask: Tensor | None = None) -> None:
    """No NaN/inf in the active rows of ``t``."""
    vals = _active(t.detach(), mask)
    bad = ~torch.isfinite(vals)
    if bool(bad.any()):
        first = vals[bad].flatten()[0].item()
        raise ValueError(f"{name} has {int(bad.sum())} non-finite entries (e.g. {first}) in rows "
                         "whose mask is on; only rows with mask 0 may hold NaN/inf")


def check_positive(name: str, t: Tensor, mask: Tensor | None = None) -> None:
    """Finite and > 0 in the active rows."""
    check_finite(name, t, mask)
    vals = _active(t.detach(), mask)
    bad = vals <= 0
    if bool(bad.any()):
        raise ValueError(f"{name} must be > 0 in active rows; got {vals[bad].flatten()[0].item()}")


def clean(t: Tensor, mask: Tensor, fill: float | Tensor) -> Tensor:
    """``t`` with inactive rows replaced by ``fill`` (``torch.where``: no NaN leaks, not even into
    gradients)."""
    m = mask.reshape(mask.shape + (1,) * (t.dim() - mask.dim()))
    fill_t = fill if isinstance(fill, Tensor) else torch.tensor(fill, dtype=t.dtype)
    return torch.where(m, t, fill_t.to(t.dtype))


def as_mask(mask: Tensor | None, batch: int, rows: int, dtype: torch.dtype,
            device: torch.device) -> tuple[Tensor, Tensor]:
    """Parse a row mask or weight (B, K) into (active bool (B, K), weight float (B, K)).

    ``None`` means all rows on with weight 1; a bool mask gives weights 0/1; a float tensor is a
    per-row weight that must be finite and >= 0 (0 switches the row off).
    """
    if mask is None:
        active = torch.ones(batch, rows, dtype=torch.bool, device=device)
        return active, torch.ones(batch, rows, dtype=dtype, device=device)
    check_tensor("mask", mask)
    check_shape("mask", mask, (batch, rows))
    if mask.dtype == torch.bool:
        return mask, mask.to(dtype)
    if mask.dtype not in FLOAT_DTYPES:
        raise ValueError(f"mask has dtype {mask.dtype}; expected bool or a float weight")
    check_finite("mask", mask)
    if bool((mask < 0).any()):
        raise ValueError(f"mask (weight) must be >= 0; got {mask[mask < 0].flatten()[0].item()}")
    return mask > 0, mask.to(dtype)


def as_sigma(name: str, sigma: Tensor | float, batch: int, rows: int, dim: int,
             dtype: torch.dtype, device: torch.device, active: Tensor) -> Tensor:
    """Standard deviations as (B, K, dim): a float, an isotropic (B, K) or a per-axis (B, K, dim)
    tensor; must be finite and > 0 in active rows. Inactive rows become 1."""
    if not isinstance(sigma, Tensor):
        if not isinstance(sigma, (int, float)) or not sigma > 0 or sigma == float("inf"):
            raise ValueError(f"{name} must be a positive finite float or a tensor; got {sigma!r}")
        return torch.full((batch, rows, dim), float(sigma), dtype=dtype, device=device)
    check_float(name, sigma, dtype)
    if tuple(sigma.shape) == (batch, rows):
        sigma = sigma.unsqueeze(-1).expand(batch, rows, dim)
    elif tuple(sigma.shape) != (batch, rows, dim):
        allowed = f"({batch}, {rows}) or ({batch}, {rows}, {dim})" if dim > 1 else \
            f"({batch}, {rows})"
        raise ValueError(f"{name} has shape {tuple(sigma.shape)}; expected {allowed} or a float")
    check_positive(name, sigma, active)
    return clean(sigma, active, 1.0)
