r"""Factor (residual) types of the pose graph, each with an analytic Jacobian, all batched.

Poses are ``(x, y, z, yaw)`` rows of ``x`` (B, M, 4); ``p`` is the position, :math:`R =
R(\psi)` the yaw rotation (:mod:`amber_loc.pgo.geometry`). A factor holds K rows per problem; row
``k`` of problem ``b`` touches one pose (``arity`` 1) or two (``arity`` 2) through integer indices
(B, K). For two-pose factors the second index may be ``-1``: the *world frame*, a constant
identity pose, so a body offset on it is a world point (an anchor).

Every row gives a whitened residual :math:`r = L\,e` (:math:`L` the sqrt-information, from a
per-row sigma as :math:`\mathrm{diag}(1/\sigma)` or given in full) and its Jacobian with respect
to the 4-vectors of the poses it touches. The cost of a factor is :math:`\tfrac12\sum_k w_k
\rho(\|r_k\|^2)` with row weight :math:`w_k` (the ``mask``) and robust loss :math:`\rho`
(:mod:`amber_loc.pgo.losses`). Rows with mask 0 may hold NaN: they are replaced by benign values
with ``torch.where`` at construction and contribute exactly nothing.

Residuals (the :math:`e` before whitening):

* :class:`PosePrior`: :math:`e = (p_i - \bar p,\ \mathrm{wrap}(\psi_i - \bar\psi))`, 4 rows.
* :class:`PointFactor` (tag extrinsic): :math:`e = p_i + R_i a - m`, 3 rows.
* :class:`RangeFactor`: :math:`e = \|p_i + R_i a - p_j - R_j b\| - d`, 1 row (world ``j``:
  :math:`\|p_i + R_i a - b\| - d`).
* :class:`BearingFactor`: :math:`v = \mathrm{normalize}(R_i^T(p_j + R_j t - p_i - R_i c))`;
  ``"chordal"`` (default) :math:`e = v - u`, or ``"cross"`` :math:`e = u \times v`, 3 rows,
  :math:`u` the measured unit vector in the observer's body frame.
* :class:`RelativePositionFactor` (mutual state): :math:`e = R_i^T (p_j - p_i) - z`, 3 rows.

Jacobian layout: ``(B, K, dim, arity, 4)``: derivative of residual row ``dim`` w.r.t. component
``(x, y, z, yaw)`` of the ``arity``-th pose of the row.
"""

from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from typing import ClassVar, Literal

import torch
from torch import Tensor

from ._checks import (
    as_mask,
    as_sigma,
    check_finite,
    check_float,
    check_shape,
    check_tensor,
    clean,
)
from .geometry import TWO_PI
from .losses import RobustLoss

__all__ = ["Factor", "PosePrior", "PointFactor", "RangeFactor", "BearingFactor",
           "RelativePositionFactor", "BearingResidual"]

BearingResidual = Literal["chordal", "cross"]


# ----------------------------------------------------------------------------------------------
# Small shared pieces
# ----------------------------------------------------------------------------------------------


def _offset_terms(offset: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    r"""Split a body offset :math:`a` so that :math:`R a = c\,A_1 + s\,A_2 + A_3` and
    :math:`\partial(Ra)/\partial\psi = c\,A_2 - s\,A_1` (three (..., 3) tensors)."""
    zero = torch.zeros_like(offset[..., 0])
    a1 = torch.stack((offset[..., 0], offset[..., 1], zero), dim=-1)
    a2 = torch.stack((-offset[..., 1], offset[..., 0], zero), dim=-1)
    a3 = torch.stack((zero, zero, offset[..., 2]), dim=-1)
    return a1, a2, a3


def _body_points(poses: Tensor, a1: Tensor, a2: Tensor, a3: Tensor
                 ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """World points ``p + R a`` of poses (..., 4) and their yaw derivative; also ``(cos, sin)``
    of yaw as (..., 1)."""
    yaw = poses[..., 3:]
    c, s = torch.cos(yaw), torch.sin(yaw)
    w = torch.addcmul(torch.addcmul(poses[..., :3] + a3, c, a1), s, a2)
    dw = torch.addcmul(c * a2, s, a1, value=-1.0)
    return w, dw, c, s


def _rot_t(c: Tensor, s: Tensor) -> Tensor:
    """:math:`R(psi)^T` as (..., 3, 3) from ``c, s`` (...)."""
    z, o = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack((c, s, z, -s, c, z, z, z, o), dim=-1).reshape(c.shape + (3, 3))


def _as_index(name: str, idx: object, batch: int, rows: int, active: Tensor,
              allow_world: bool) -> Tensor:
    t = check_tensor(name, idx)
    if t.dtype.is_floating_point or t.dtype == torch.bool or t.is_complex():
        raise ValueError(f"{name} has dtype {t.dtype}; expected an integer tensor of pose indices")
    check_shape(name, t, (batch, rows))
    lo = -1 if allow_world else 0
    bad = active & (t < lo)
    if bool(bad.any()):
        allowed = ">= 0 or -1 (the world frame)" if allow_world else ">= 0"
        raise ValueError(f"{name} has index {int(t[bad][0])} in an active row; allowed: {allowed}")
    return torch.where(active, t, torch.zeros_like(t)).long()


def _as_points(name: str, value: Tensor | None, batch: int, rows: int, dtype: torch.dtype,
               active: Tensor, device: torch.device) -> Tensor:
    if value is None:
        return torch.zeros(batch, rows, 3, dtype=dtype, device=device)
    t = check_tensor(name, value)
    check_float(name, t, dtype)
    check_shape(name, t, (batch, rows, 3))
    check_finite(name, t, active)
    return clean(t, active, 0.0)


def take_rows(t: Tensor, index: Tensor) -> Tensor:
    """``t[b, index[b, k], ...]`` for per-row tensors ``t`` (B, K, ...) and ``index`` (B, K')."""
    b, k2 = index.shape
    idx = index.reshape((b, k2) + (1,) * (t.dim() - 2)).expand((b, k2) + tuple(t.shape[2:]))
    return t.gather(1, idx)


class _Whitening:
    """Sqrt-information :math:`L` of every row: diagonal (B, K, d) or full (B, K, d, d)."""

    def __init__(self, diag: Tensor | None, full: Tensor | None) -> None:
        self.diag, self.full = diag, full

    @staticmethod
    def parse(sigma: Tensor | float | None, sqrt_info: Tensor | None, batch: int, rows: int,
              dim: int, dtype: torch.dtype, device: torch.device, active: Tensor) -> _Whitening:
        if (sigma is None) == (sqrt_info is None):
            raise ValueError("give exactly one of sigma (standard deviations) and sqrt_info "
                             f"(({batch}, {rows}, {dim}, {dim}) sqrt-information); got "
                             f"{'both' if sigma is not None else 'neither'}")
        if sigma is not None:
            return _Whitening(1.0 / as_sigma("sigma", sigma, batch, rows, dim, dtype, device,
                                             active), None)
        t = check_tensor("sqrt_info", sqrt_info)
        check_float("sqrt_info", t, dtype)
        check_shape("sqrt_info", t, (batch, rows, dim, dim))
        check_finite("sqrt_info", t, active)
        eye = torch.eye(dim, dtype=dtype, device=device)
        return _Whitening(None, clean(t, active, eye))

    def take(self, index: Tensor) -> _Whitening:
        """Rows ``index`` (B, K') of every problem."""
        return _Whitening(None if self.diag is None else take_rows(self.diag, index),
                          None if self.full is None else take_rows(self.full, index))

    def residual(self, e: Tensor) -> Tensor:
        if self.diag is not None:
            return e * self.diag
        assert self.full is not None
        return (self.full @ e.unsqueeze(-1)).squeeze(-1)

    def jacobian(self, j: Tensor) -> Tensor:
        """Whiten a Jacobian (B, K, d, n)."""
        if self.diag is not None:
            return j * self.diag.unsqueeze(-1)
        assert self.full is not None
        return self.full @ j

    def matrix(self) -> Tensor:
        """:math:`L` as (B, K, d, d)."""
        if self.diag is not None:
            return torch.diag_embed(self.diag)
        assert self.full is not None
        return self.full


def _parse_rows(i: object, mask: Tensor | None, dtype_from: Tensor
                ) -> tuple[int, int, Tensor, Tensor, torch.dtype, torch.device]:
    t = check_tensor("i", i)
    if t.dim() != 2:
        raise ValueError(f"i has shape {tuple(t.shape)}; expected (B, K) pose indices")
    check_float("measured", check_tensor("measured", dtype_from))
    batch, rows = int(t.shape[0]), int(t.shape[1])
    active, weight = as_mask(mask, batch, rows, dtype_from.dtype, dtype_from.device)
    return batch, rows, active, weight, dtype_from.dtype, dtype_from.device


# ----------------------------------------------------------------------------------------------
# Base class
# ----------------------------------------------------------------------------------------------


class Factor(ABC):
    """A batch of K residual rows of one type, each touching ``arity`` poses.

    Attributes: ``indices`` (B, K, arity) long (inactive rows: 0; world frame: -1 in the second
    slot), ``active`` (B, K) bool, ``weight`` (B, K) float (0 where inactive), ``loss``. Each
    subclass lists its per-row data in ``_row_fields`` and derives its constants in
    :meth:`_prepare`, so :meth:`select_rows` can reorder rows generically.
    """

    dim: ClassVar[int]
    arity: ClassVar[int]
    _row_fields: ClassVar[tuple[str, ...]] = ()

    def __init__(self, indices: Tensor, active: Tensor, weight: Tensor,
                 loss: RobustLoss | None) -> None:
        if loss is not None and not isinstance(loss, RobustLoss):
            raise ValueError(f"loss must be a RobustLoss or None; got {type(loss).__name__}")
        self.indices = indices
        self.active = active
        self.weight = weight
        self.loss = loss if loss is not None else RobustLoss()
        if self.arity == 2:
            same = active & (indices[..., 0] == indices[..., 1])
            if bool(same.any()):
                raise ValueError(f"i and j must differ in active rows; both are "
                                 f"{int(indices[..., 0][same][0])}")

    def _prepare(self) -> None:  # noqa: B027 - an optional hook, a no-op by default
        """Derive per-row constants from the row fields (called after construction and after
        :meth:`select_rows`)."""

    @property
    def batch_size(self) -> int:
        return int(self.indices.shape[0])

    @property
    def num_rows(self) -> int:
        return int(self.indices.shape[1])

    @property
    def dtype(self) -> torch.dtype:
        return self.weight.dtype

    def max_index(self) -> int:
        """Largest pose index used by an active row (-1 if none)."""
        used = self.indices[self.active]
        return int(used.max()) if used.numel() else -1

    def select_rows(self, index: Tensor, valid: Tensor) -> Factor:
        """A copy with rows ``index`` (B, K') of each problem; rows where ``valid`` (B, K') is
        False become inactive (weight 0)."""
        new = copy.copy(self)
        for name in ("indices", "active", "weight") + self._row_fields:
            value = getattr(self, name)
            if isinstance(value, _Whitening):
                setattr(new, name, value.take(index))
            else:
                setattr(new, name, take_rows(value, index))
        new.active = new.active & valid
        new.weight = torch.where(new.active, new.weight, 0.0)
        new._prepare()
        return new

    def gather(self, x: Tensor) -> Tensor:
        """The poses each row touches, (B, K, arity, 4), from ``x`` (B, M, 4); index -1 reads the
        world frame (zeros)."""
        b, m = x.shape[0], x.shape[1]
        x_ext = torch.cat((x, x.new_zeros(b, 1, 4)), dim=1)
        idx = torch.where(self.indices < 0, m, self.indices).reshape(b, -1, 1).expand(-1, -1, 4)
        return x_ext.gather(1, idx).reshape(b, self.num_rows, self.arity, 4)

    @abstractmethod
    def linearize(self, poses: Tensor) -> tuple[Tensor, Tensor]:
        """Whitened residual (B, K, dim) and Jacobian (B, K, dim, arity, 4) at gathered poses
        (B, K, arity, 4). Rows are computed regardless of the mask (inactive rows hold benign
        values); weights are applied by :meth:`cost` and the solver."""

    def residual(self, poses: Tensor) -> Tensor:
        """Whitened residual (B, K, dim) at gathered poses (B, K, arity, 4)."""
        return self.linearize(poses)[0]

    def packed(self, poses_cm: Tensor) -> Tensor:
        """The solver's packed form of :meth:`linearize`, component-major.

        ``poses_cm`` (B, 4, arity * K) are the gathered poses with slot ``a`` of row ``k`` in
        column ``a * K + k``. Returns ``[J | r]`` as (B, 4 * arity + 1, dim * K): column ``e * K +
        k`` is residual component ``e`` of row ``k``; entry ``4 * a + c`` its derivative w.r.t.
        component ``c`` of slot ``a``; the last entry the residual. Subclasses may override it
        with a faster equivalent (contiguous, broadcast-free arithmetic).
        """
        b, k = self.batch_size, self.num_rows
        poses = poses_cm.reshape(b, 4, self.arity, k).permute(0, 3, 2, 1)
        r, jac = self.linearize(poses)
        src = torch.cat((jac.reshape(b, k, self.dim, self.arity * 4), r.unsqueeze(-1)), dim=-1)
        return src.permute(0, 3, 2, 1).reshape(b, 4 * self.arity + 1, self.dim * k)

    def packed_poses(self, poses_cm: Tensor, index: Tensor) -> Tensor:
        """:meth:`packed` at the rows' poses, from all poses ``poses_cm`` (B, 4, M + 1)
        (component-major, the world frame last) and ``index`` (B, 4, arity * K), the pose of
        packed column ``a * K + k``. Subclasses may gather less (same values)."""
        return self.packed(poses_cm.gather(2, index))

    def evaluate(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """:meth:`linearize` at the poses of ``x`` (B, M, 4)."""
        return self.linearize(self.gather(x))

    def cost(self, x: Tensor) -> Tensor:
        """:math:`\\tfrac12 \\sum_k w_k \\rho(\\|r_k\\|^2)` per problem, (B,)."""
        r = self.residual(self.gather(x))
        rho, _ = self.loss.evaluate(r.square().sum(-1))
        return 0.5 * (self.weight * rho).sum(-1)

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(batch={self.batch_size}, rows={self.num_rows}, "
                f"active={int(self.active.sum())}, loss={self.loss!r})")


# ----------------------------------------------------------------------------------------------
# Factor types
# ----------------------------------------------------------------------------------------------


class PosePrior(Factor):
    r"""Prior on a pose: :math:`r = L\,(p_i - \bar p,\ \mathrm{wrap}(\psi_i - \bar\psi))`, the
    yaw difference wrapped to :math:`[-\pi, \pi)` (:math:`e - 2\pi\lfloor e/2\pi +
    \tfrac12\rfloor`); :math:`\partial r/\partial x_i = L`.

    Shapes: ``i`` (B, K) int; ``mean`` (B, K, 4); ``sigma`` (B, K, 4), (B, K) or a float, *or*
    ``sqrt_info`` (B, K, 4, 4); ``mask`` (B, K) bool or float weight.
    """

    dim = 4
    arity = 1
    _row_fields = ("mean", "whitening")

    def __init__(self, i: Tensor, mean: Tensor, sigma: Tensor | float | None = None,
                 sqrt_info: Tensor | None = None, mask: Tensor | None = None,
                 loss: RobustLoss | None = None) -> None:
        b, k, active, weight, dtype, dev = _parse_rows(i, mask, mean)
        check_shape("mean", mean, (b, k, 4))
        check_finite("mean", mean, active)
        idx = _as_index("i", i, b, k, active, allow_world=False)
        super().__init__(idx.unsqueeze(-1), active, weight, loss)
        self.mean = clean(mean, active, 0.0)
        self.whitening = _Whitening.parse(sigma, sqrt_info, b, k, 4, dtype, dev, active)
        self._prepare()

    def _prepare(self) -> None:
        dt, dev = self.mean.dtype, self.mean.device
        self._jac = self.whitening.matrix().unsqueeze(-2)  # (B, K, 4, 1, 4), constant
        self._yaw = torch.tensor([0.0, 0.0, 0.0, 1.0 / TWO_PI], dtype=dt, device=dev)
        self._period = torch.tensor([0.0, 0.0, 0.0, TWO_PI], dtype=dt, device=dev)
        self._half = torch.tensor(0.5, dtype=dt, device=dev)
        # component-major constants of the packed form: column d * K + k, entry c = L_k[d, c]
        b, k = self.batch_size, self.num_rows
        self._mean_cm = self.mean.transpose(1, 2)
        self._yaw_cm = self._yaw.reshape(1, 4, 1)
        self._period_cm = self._period.reshape(1, 4, 1)
        if self.whitening.diag is not None:
            self._isig_cm = self.whitening.diag.transpose(1, 2)  # (B, 4, K)
        self._packed_jac = self.whitening.matrix().permute(0, 3, 2, 1).reshape(b, 4, 4 * k)

    def error(self, poses: Tensor) -> Tensor:
        """Unwhitened error (B, K, 4) with wrapped yaw."""
        e = poses[:, :, 0] - self.mean
        turns = torch.floor(torch.addcmul(self._half, e, self._yaw))  # 0 for x, y, z
        return torch.addcmul(e, self._period, turns, value=-1.0)

    def linearize(self, poses: Tensor) -> tuple[Tensor, Tensor]:
        return self.whitening.residual(self.error(poses)), self._jac

    def packed(self, poses_cm: Tensor) -> Tensor:
        e = poses_cm - self._mean_cm
        turns = torch.floor(torch.addcmul(self._half, e, self._yaw_cm))
        e = torch.addcmul(e, self._period_cm, turns, value=-1.0)
        if self.whitening.diag is not None:
            r = e * self._isig_cm
        else:
            assert self.whitening.full is not None
            r = (self.whitening.full @ e.transpose(1, 2).unsqueeze(-1)).squeeze(-1)
            r = r.transpose(1, 2)
        return torch.cat((self._packed_jac, r.reshape(self.batch_size, 1, 4 * self.num_rows)),
                         dim=1)


class PointFactor(Factor):
    r"""World point of a body offset (tag extrinsic): :math:`r = L\,(p_i + R_i a - m)`.

    Jacobian: :math:`\partial r/\partial p_i = L`, :math:`\partial r/\partial\psi_i = L\,R_i\hat
    J a`.

    Shapes: ``i`` (B, K) int; ``offset`` ``a`` (B, K, 3) body frame (None: zero); ``measured``
    ``m`` (B, K, 3) world frame; ``sigma`` (B, K, 3), (B, K) or float, *or* ``sqrt_info``
    (B, K, 3, 3); ``mask`` (B, K).
    """

    dim = 3
    arity = 1
    _row_fields = ("measured", "offset", "whitening")

    def __init__(self, i: Tensor, measured: Tensor, offset: Tensor | None = None,
                 sigma: Tensor | float | None = None, sqrt_info: Tensor | None = None,
                 mask: Tensor | None = None, loss: RobustLoss | None = None) -> None:
        b, k, active, weight, dtype, dev = _parse_rows(i, mask, measured)
        check_shape("measured", measured, (b, k, 3))
        check_finite("measured", measured, active)
        idx = _as_index("i", i, b, k, active, allow_world=False)
        super().__init__(idx.unsqueeze(-1), active, weight, loss)
        self.measured = clean(measured, active, 0.0)
        self.offset = _as_points("offset", offset, b, k, dtype, active, dev)
        self.whitening = _Whitening.parse(sigma, sqrt_info, b, k, 3, dtype, dev, active)
        self._prepare()

    def _prepare(self) -> None:
        self._terms = _offset_terms(self.offset)
        self._eye = torch.eye(3, dtype=self.offset.dtype, device=self.offset.device).expand(
            self.batch_size, self.num_rows, 3, 3)

    def linearize(self, poses: Tensor) -> tuple[Tensor, Tensor]:
        w, dw, _, _ = _body_points(poses[:, :, 0], *self._terms)
        jac = torch.cat((self._eye, dw.unsqueeze(-1)), dim=-1)
        r = self.whitening.residual(w - self.measured)
        return r, self.whitening.jacobian(jac).unsqueeze(-2)


class RangeFactor(Factor):
    r"""Range between body point ``a`` on pose ``i`` and body point ``b`` on pose ``j``:

    .. math:: r = (\|d\| - \hat d)/\sigma,\qquad d = p_i + R_i a - p_j - R_j b.

    With ``j = -1`` the second end is the world point ``b`` (tag-anchor range). Jacobian with
    :math:`u = d/\|d\|`: :math:`\partial r/\partial p_i = u^T/\sigma`, :math:`\partial
    r/\partial\psi_i = u^T R_i\hat J a/\sigma`, and the negatives for ``j``. At zero distance
    :math:`u := 0` (a subgradient): no NaN in values or gradients.

    Shapes: ``i``, ``j`` (B, K) int; ``measured`` (B, K); ``sigma`` (B, K) or float; ``a``, ``b``
    (B, K, 3) (None: zero); ``mask`` (B, K).
    """

    dim = 1
    arity = 2
    _row_fields = ("measured", "a", "b", "inv_sigma")

    def __init__(self, i: Tensor, j: Tensor, measured: Tensor, sigma: Tensor | float,
                 a: Tensor | None = None, b: Tensor | None = None, mask: Tensor | None = None,
                 loss: RobustLoss | None = None) -> None:
        bs, k, active, weight, dtype, dev = _parse_rows(i, mask, measured)
        check_shape("measured", measured, (bs, k))
        check_finite("measured", measured, active)
        idx = torch.stack((_as_index("i", i, bs, k, active, allow_world=False),
                           _as_index("j", j, bs, k, active, allow_world=True)), dim=-1)
        super().__init__(idx, active, weight, loss)
        self.measured = clean(measured, active, 0.0)
        self.a = _as_points("a", a, bs, k, dtype, active, dev)
        self.b = _as_points("b", b, bs, k, dtype, active, dev)
        self.inv_sigma = 1.0 / as_sigma("sigma", sigma, bs, k, 1, dtype, dev, active)  # (B,K,1)
        self._prepare()

    def _prepare(self) -> None:
        dt, dev = self.a.dtype, self.a.device
        self._neg_scaled = -(self.measured.unsqueeze(-1) * self.inv_sigma)  # (B, K, 1)
        self._signed_isig = self.inv_sigma.unsqueeze(-1) * torch.tensor(
            [[1.0], [-1.0]], dtype=dt, device=dev)  # (B, K, 2, 1)
        self._tiny = torch.finfo(dt).tiny
        # the torch path's offset terms: at first use (the NumPy backend never reads them),
        # now where the offsets carry gradients (so that the grad mode of construction holds)
        self._terms_val: tuple[Tensor, Tensor, Tensor] | None = None
        self._terms_cm_val: tuple[Tensor, Tensor, Tensor] | None = None
        if self.a.requires_grad or self.b.requires_grad:
            _ = self._terms, self._terms_cm
        self._isig_cm = self.inv_sigma.transpose(1, 2)  # (B, 1, K)
        self._neg_scaled_cm = self._neg_scaled.transpose(1, 2)
        self._endpoints: tuple[Tensor, tuple[Tensor, Tensor, Tensor], Tensor] | None = None
        self._endpoints_done = False

    @property
    def _terms(self) -> tuple[Tensor, Tensor, Tensor]:
        """Offset terms of both ends, each (B, K, 2, 3)."""
        if self._terms_val is None:
            self._terms_val = _offset_terms(torch.stack((self.a, self.b), dim=2))
        return self._terms_val

    @property
    def _terms_cm(self) -> tuple[Tensor, Tensor, Tensor]:
        """Component-major offset terms, each (B, 3, 2K): end ``a`` of row k in column
        ``a * K + k``."""
        if self._terms_cm_val is None:
            a1, a2, a3 = _offset_terms(torch.cat((self.a, self.b), dim=1))  # (B, 2K, 3) each
            self._terms_cm_val = (a1.transpose(1, 2).contiguous(),
                                  a2.transpose(1, 2).contiguous(),
                                  a3.transpose(1, 2).contiguous())
        return self._terms_cm_val

    def _endpoint_table(self) -> tuple[Tensor, tuple[Tensor, Tensor, Tensor], Tensor] | None:
        """Distinct row ends (pose, body point) when every problem has the same ones, they are
        fewer than half the rows (many ranges share a tag) and the batch is large enough to gain
        from computing them once: their poses (E,) (-1: world), offset
        terms (each (1, 3, E)) and, per packed column ``a * K + k``, its end (1, 1, 2K). None
        otherwise. Computed once (factors are immutable)."""
        if self._endpoints_done:
            return self._endpoints
        self._endpoints_done = True
        b, k = self.batch_size, self.num_rows
        if b * k < 8192:  # small: the extra ops cost more than the arithmetic they save
            return None
        ends = torch.cat((self.indices[..., 0], self.indices[..., 1]), dim=1)  # (B, 2K)
        offs = torch.cat((self.a, self.b), dim=1)  # (B, 2K, 3)
        if offs.requires_grad or (b > 1 and not (bool((ends == ends[:1]).all()) and
                                                bool((offs == offs[:1]).all()))):
            return None  # (torch.unique has no gradient w.r.t. the offsets)
        table = torch.cat((ends[0, :, None].to(offs.dtype), offs[0]), dim=1)  # (2K, 4)
        uniq, inverse = torch.unique(table, dim=0, return_inverse=True)
        if int(uniq.shape[0]) * 2 > k:
            return None
        a1, a2, a3 = _offset_terms(uniq[:, 1:])
        terms = (a1.t()[None], a2.t()[None], a3.t()[None])
        self._endpoints = (uniq[:, 0].long(), terms, inverse.reshape(1, 1, 2 * k))
        return self._endpoints

    def packed_poses(self, poses_cm: Tensor, index: Tensor) -> Tensor:
        table = self._endpoint_table()
        if table is None:
            return self.packed(poses_cm.gather(2, index))
        pose, (a1, a2, a3), column = table
        p = poses_cm[:, :, torch.where(pose < 0, poses_cm.shape[2] - 1, pose)]  # (B, 4, E)
        yaw = p[:, 3:]
        c, s = torch.cos(yaw), torch.sin(yaw)
        w = torch.addcmul(torch.addcmul(p[:, :3] + a3, c, a1), s, a2)
        dw = torch.addcmul(c * a2, s, a1, value=-1.0)
        b, k = self.batch_size, self.num_rows
        both = torch.cat((w, dw), dim=1).gather(2, column.expand(b, 6, 2 * k))  # (B, 6, 2K)
        return self._packed_ends(both[:, :3], both[:, 3:])

    def _parts(self, poses: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Residual (B, K, 1), position Jacobians (B, K, 2, 3), yaw Jacobians (B, K, 2, 1)."""
        w, dw, _, _ = _body_points(poses, *self._terms)  # (B, K, 2, 3)
        d = w[:, :, 0] - w[:, :, 1]
        dist = torch.linalg.vector_norm(d, dim=-1, keepdim=True)
        r = torch.addcmul(self._neg_scaled, dist, self.inv_sigma)
        ju = (d / dist.clamp_min(self._tiny)).unsqueeze(2) * self._signed_isig
        return r, ju, (ju * dw).sum(-1, keepdim=True)

    def linearize(self, poses: Tensor) -> tuple[Tensor, Tensor]:
        r, ju, jy = self._parts(poses)
        return r, torch.cat((ju, jy), dim=-1).unsqueeze(2)

    def packed(self, poses_cm: Tensor) -> Tensor:
        yaw = poses_cm[:, 3:]
        c, s = torch.cos(yaw), torch.sin(yaw)  # (B, 1, 2K)
        a1, a2, a3 = self._terms_cm
        w = torch.addcmul(torch.addcmul(poses_cm[:, :3] + a3, c, a1), s, a2)  # (B, 3, 2K)
        dw = torch.addcmul(c * a2, s, a1, value=-1.0)
        return self._packed_ends(w, dw)

    def _packed_ends(self, w: Tensor, dw: Tensor) -> Tensor:
        """:meth:`packed` from the ends' world points and yaw derivatives (B, 3, 2K)."""
        k = self.num_rows
        d = w[..., :k] - w[..., k:]
        # sqrt of a clamped sum (not vector_norm: slow over a non-inner dim; the clamp keeps the
        # gradient finite at zero distance, where u = d / dist = 0)
        dist = d.square().sum(1, keepdim=True).clamp_min(self._tiny).sqrt()  # (B, 1, K)
        r = torch.addcmul(self._neg_scaled_cm, dist, self._isig_cm)
        ui = d * (self._isig_cm / dist)
        jy_i = (ui * dw[..., :k]).sum(1, keepdim=True)
        jy_j = (ui * dw[..., k:]).sum(1, keepdim=True)
        return torch.cat((ui, jy_i, -ui, -jy_j, r), dim=1)


class BearingFactor(Factor):
    r"""Bearing from a camera on pose ``i`` to a point on pose ``j``.

    Predicted body-frame vector and unit vector:

    .. math:: v_b = R_i^T (p_j + R_j t - p_i - R_i c),\qquad v = v_b/\|v_b\|.

    Residual (``residual=``): ``"chordal"`` (default) :math:`r = (v - u)/\sigma`, whose norm is
    :math:`2\sin(\theta/2)` for an angle error :math:`\theta`, monotone on :math:`[0, \pi]` with a
    single minimum; or ``"cross"`` :math:`r = (u \times v)/\sigma` (norm :math:`\sin\theta`, which
    also vanishes at :math:`\theta = \pi`). Both have 3 rows and rank 2 and equal the angle error
    (in the tangent plane at :math:`u`) to first order. Jacobian: :math:`\partial v/\partial v_b
    = (I - v v^T)/\|v_b\|`, with :math:`\partial v_b/\partial p_i = -R_i^T`, :math:`\partial
    v_b/\partial p_j = R_i^T`, :math:`\partial v_b/\partial\psi_i = -\hat J (v_b + c)`,
    :math:`\partial v_b/\partial\psi_j = R_i^T R_j\hat J t`. With ``j = -1`` the target is the
    world point ``t``. When :math:`v_b = 0` the Jacobian is set to 0.

    Shapes: ``i``, ``j`` (B, K) int; ``measured`` ``u`` (B, K, 3), normalized here (must be
    nonzero); ``sigma`` (B, K) or float (radians); ``camera`` ``c`` and ``target`` ``t``
    (B, K, 3) (None: zero); ``mask`` (B, K).
    """

    dim = 3
    arity = 2
    _row_fields = ("measured", "camera", "target", "inv_sigma")

    def __init__(self, i: Tensor, j: Tensor, measured: Tensor, sigma: Tensor | float,
                 camera: Tensor | None = None, target: Tensor | None = None,
                 mask: Tensor | None = None, loss: RobustLoss | None = None,
                 residual: BearingResidual = "chordal") -> None:
        if residual not in ("chordal", "cross"):
            raise ValueError(f"residual is {residual!r}; expected 'chordal' or 'cross'")
        bs, k, active, weight, dtype, dev = _parse_rows(i, mask, measured)
        check_shape("measured", measured, (bs, k, 3))
        check_finite("measured", measured, active)
        norm = torch.linalg.vector_norm(measured.detach(), dim=-1)
        if bool((active & (norm <= 1e-12)).any()):
            raise ValueError("measured bearing vectors must be nonzero in active rows")
        idx = torch.stack((_as_index("i", i, bs, k, active, allow_world=False),
                           _as_index("j", j, bs, k, active, allow_world=True)), dim=-1)
        super().__init__(idx, active, weight, loss)
        m = clean(measured, active, torch.tensor([1.0, 0.0, 0.0], dtype=dtype))
        self.measured = m / torch.linalg.vector_norm(m, dim=-1, keepdim=True)
        self.camera = _as_points("camera", camera, bs, k, dtype, active, dev)
        self.target = _as_points("target", target, bs, k, dtype, active, dev)
        self.inv_sigma = 1.0 / as_sigma("sigma", sigma, bs, k, 1, dtype, dev, active)  # (B,K,1)
        self.residual_kind: BearingResidual = residual
        self._prepare()

    def _prepare(self) -> None:
        self._terms = _offset_terms(torch.stack((self.camera, self.target), dim=2))
        u = self.measured
        z = torch.zeros_like(u[..., 0])
        self._cross = torch.stack((z, -u[..., 2], u[..., 1], u[..., 2], z, -u[..., 0],
                                   -u[..., 1], u[..., 0], z), dim=-1).reshape(u.shape + (3,))
        self._eye = torch.eye(3, dtype=u.dtype, device=u.device)

    def linearize(self, poses: Tensor) -> tuple[Tensor, Tensor]:
        w, dw, c, s = _body_points(poses, *self._terms)  # slot 0: camera, slot 1: target
        rt = _rot_t(c[:, :, 0, 0], s[:, :, 0, 0])  # (B, K, 3, 3)
        vb = (rt @ (w[:, :, 1] - w[:, :, 0]).unsqueeze(-1)).squeeze(-1)
        n = torch.linalg.vector_norm(vb, dim=-1, keepdim=True)
        ok = n > 1e-12
        n_safe = torch.where(ok, n, torch.ones_like(n))
        v = vb / n_safe
        proj = torch.where(ok.unsqueeze(-1), (self._eye - v.unsqueeze(-1) * v.unsqueeze(-2))
                           / n_safe.unsqueeze(-1), torch.zeros_like(rt))
        if self.residual_kind == "cross":
            r = torch.linalg.cross(self.measured, v)
            proj = self._cross @ proj
        else:
            r = v - self.measured
        q = vb + self.camera
        dyaw_i = torch.stack((q[..., 1], -q[..., 0], torch.zeros_like(q[..., 0])), dim=-1)
        cols = proj @ torch.cat((rt, dyaw_i.unsqueeze(-1), (rt @ dw[:, :, 1].unsqueeze(-1))),
                                dim=-1)  # (B, K, 3, 5): [P R^T | P dvb/dyaw_i | P dvb/dyaw_j]
        jp = cols[..., :3]
        jac = torch.cat((-jp, cols[..., 3:4], jp, cols[..., 4:5]), dim=-1)
        k = self.inv_sigma.unsqueeze(-1)
        return r * self.inv_sigma, (jac * k).reshape(jac.shape[:-1] + (2, 4))


class RelativePositionFactor(Factor):
    r"""Mutual state term: measured position of pose ``j`` in pose ``i``'s body frame,

    .. math:: r = L\,(R_i^T (p_j - p_i) - z).

    Jacobian with :math:`v = R_i^T (p_j - p_i)`: :math:`\partial/\partial p_i = -L R_i^T`,
    :math:`\partial/\partial\psi_i = L (v_y, -v_x, 0)^T`, :math:`\partial/\partial p_j = L
    R_i^T`, :math:`\partial/\partial\psi_j = 0`. With ``j = -1`` the target is the world origin.

    Shapes: ``i``, ``j`` (B, K) int; ``measured`` ``z`` (B, K, 3); ``sigma`` (B, K, 3), (B, K) or
    float, *or* ``sqrt_info`` (B, K, 3, 3); ``mask`` (B, K).
    """

    dim = 3
    arity = 2
    _row_fields = ("measured", "whitening")

    def __init__(self, i: Tensor, j: Tensor, measured: Tensor,
                 sigma: Tensor | float | None = None, sqrt_info: Tensor | None = None,
                 mask: Tensor | None = None, loss: RobustLoss | None = None) -> None:
        bs, k, active, weight, dtype, dev = _parse_rows(i, mask, measured)
        check_shape("measured", measured, (bs, k, 3))
        check_finite("measured", measured, active)
        idx = torch.stack((_as_index("i", i, bs, k, active, allow_world=False),
                           _as_index("j", j, bs, k, active, allow_world=True)), dim=-1)
        super().__init__(idx, active, weight, loss)
        self.measured = clean(measured, active, 0.0)
        self.whitening = _Whitening.parse(sigma, sqrt_info, bs, k, 3, dtype, dev, active)

    def linearize(self, poses: Tensor) -> tuple[Tensor, Tensor]:
        yaw = poses[:, :, 0, 3]
        rt = _rot_t(torch.cos(yaw), torch.sin(yaw))
        v = (rt @ (poses[:, :, 1, :3] - poses[:, :, 0, :3]).unsqueeze(-1)).squeeze(-1)
        zero = torch.zeros_like(v[..., :1])
        dyaw_i = torch.cat((v[..., 1:2], -v[..., 0:1], zero), dim=-1).unsqueeze(-1)
        jac = torch.cat((-rt, dyaw_i, rt, torch.zeros_like(dyaw_i)), dim=-1)  # (B, K, 3, 8)
        r = self.whitening.residual(v - self.measured)
        jac = self.whitening.jacobian(jac)
        return r, jac.reshape(jac.shape[:-1] + (2, 4))
