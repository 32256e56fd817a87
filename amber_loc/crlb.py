"""Per-frame (snapshot) Cramer-Rao lower bound on position error, from the simulator's noise.

For one frame and one reference (the problem of :mod:`amber_loc.problem` at the true poses) the
Fisher information of the base poses ``theta = (x, y, z, yaw)_b`` is

    J = sum_ranges  g g^T / sigma_r^2  +  sum_bearings  (G_az G_az^T + G_el G_el^T) / sigma_b^2

with ``g`` the gradient of a range and ``G_az``, ``G_el`` those of the azimuth and elevation of
a bearing in the observer's body frame (numerically differentiated, central differences).
``sigma_r^2 = noise_std^2 + drift_std^2`` (the per-pair bias is taken as calibrated, which is
exactly what the tracker's sensor embeddings learn) and ``sigma_b = noise_deg``. Every valid,
non-outlier range enters as if Gaussian; NLOS ranges carry less information than that (Stam's
inequality), so the result stays a lower bound. The bound on robot ``b``'s position is the trace
of its position block of ``J^+`` (pseudo-inverse: unobservable directions and a free rotation
about the reference drop out), z only where observable. The snapshot bound limits an estimator
that uses one frame; filters with strong motion priors can go below it.
"""

from __future__ import annotations

from collections.abc import Sequence as Seq
from dataclasses import replace

import numpy as np

from .data.sequence import Sequence
from .problem import REF_MAP, Problem, build_problem

__all__ = ["fisher_information", "frame_crlb", "sequence_crlb"]


def _world_point(x: np.ndarray, idx: np.ndarray, off: np.ndarray) -> np.ndarray:
    c, s = np.cos(x[idx, 3]), np.sin(x[idx, 3])
    return x[idx, :3] + np.stack([c * off[:, 0] - s * off[:, 1], s * off[:, 0] + c * off[:, 1],
                                  off[:, 2]], 1)


def _predict(p: Problem, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ranges (E,) and bearing angles (G, 2) predicted for flattened poses (4B,)."""
    x = np.vstack([flat.reshape(-1, 4), np.zeros((1, 4))])  # row B: the reference (identity)
    ref_row = x.shape[0] - 1
    pa = _world_point(x, p.range_i, p.range_a)
    j = np.where(p.range_j < 0, ref_row, p.range_j)
    pb = np.where((p.range_j < 0)[:, None], p.range_b, _world_point(x, j, p.range_b))
    ranges = np.linalg.norm(pa - pb, axis=1)
    ob = np.where(p.bearing_obs < 0, ref_row, p.bearing_obs)
    tg = np.where(p.bearing_tgt < 0, ref_row, p.bearing_tgt)
    d = x[tg, :3] - x[ob, :3]
    c, s = np.cos(x[ob, 3]), np.sin(x[ob, 3])
    bx, by = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    ang = np.column_stack([np.arctan2(by, bx), np.arctan2(d[:, 2], np.hypot(bx, by))])
    return ranges, ang


def fisher_information(p: Problem, range_var: float, bearing_var: float,
                       step: float = 1e-6) -> np.ndarray:
    """(4B, 4B) Fisher information of the base poses at ``p.truth``."""
    assert p.truth is not None, "the problem needs its truth"
    x0 = p.truth.reshape(-1).astype(float)
    dim = x0.size
    r0, a0 = _predict(p, x0)
    jr, ja = np.zeros((r0.size, dim)), np.zeros((a0.shape[0], 2, dim))
    for k in range(dim):
        e = np.zeros(dim)
        e[k] = step
        rp, ap = _predict(p, x0 + e)
        rm, am = _predict(p, x0 - e)
        jr[:, k] = (rp - rm) / (2 * step)
        ja[:, :, k] = np.angle(np.exp(1j * (ap - am))) / (2 * step)
    info = jr.T @ jr / range_var
    if ja.size:
        flat = ja.reshape(-1, dim)
        info += flat.T @ flat / bearing_var
    return info


def frame_crlb(p: Problem, range_var: float, bearing_var: float) -> np.ndarray:
    """(B,) bound on each base robot's squared position error (m^2), observable axes only;
    NaN for a robot without any measurement (its bound is infinite)."""
    b = p.num_base
    if b == 0:
        return np.zeros(0)
    info = fisher_information(p, range_var, bearing_var)
    cov = np.linalg.pinv(info, rcond=1e-9, hermitian=True).reshape(b, 4, b, 4)
    diag = np.stack([cov[k, :3, k, :3].diagonal() for k in range(b)])
    measured = np.einsum("kiki->k", info.reshape(b, 4, b, 4)[:, :3, :, :3]) > 0
    bound = diag[:, 0] + diag[:, 1] + np.where(p.observable[:, 2], diag[:, 2], 0.0)
    return np.where(measured, bound, np.nan)


def sequence_crlb(seq: Sequence, every: int = 5, refs: Seq[int] | None = None) -> float | None:
    """sqrt(mean per-frame bound) over every ``every``-th frame and the given references
    (default: the map with anchors, else every robot). None without a simulator noise model
    in ``seq.meta["env_config"]`` (real recordings)."""
    env = seq.meta.get("env_config")
    if not isinstance(env, dict) or "uwb" not in env:
        return None
    uwb, cam = env["uwb"], env.get("camera", {})
    range_var = float(uwb["noise_std"]) ** 2 + float(uwb.get("drift_std", 0.0)) ** 2
    bearing_var = np.radians(float(cam.get("noise_deg", 1.0))) ** 2
    if refs is None:
        refs = [REF_MAP] if seq.layout.num_anchors else list(range(seq.num_robots))
    total, count = 0.0, 0
    for t in range(0, len(seq), max(every, 1)):
        frame, truth = seq.frame(t), seq.truth(t)
        world = np.column_stack([truth.position, truth.yaw])
        clean = frame.ranges.valid & ~truth.range_outlier
        frame = replace(frame, ranges=replace(frame.ranges, valid=clean))
        for r in refs:
            p = build_problem(frame, ref=r, association=truth.bearing_robot, truth=world)
            bound = frame_crlb(p, range_var, bearing_var)
            finite = np.isfinite(bound)
            total, count = total + float(bound[finite].sum()), count + int(finite.sum())
    return float(np.sqrt(total / max(count, 1)))
