"""The EGAT's input graphs from :class:`~amber_loc.problem.Problem` s (feature definitions in
:mod:`amber_loc.nn.egat`'s docstring).

* :func:`graph_from_problem`: one problem -> ``(x_dict, edge_dict)``; :func:`batch_graphs`
  stacks several with index offsets.
* :func:`graphs_from_problems`: the same batched graph for many problems in one vectorized pass
  (what the tracker calls every frame; tested equal to batching :func:`graph_from_problem`).
* :func:`gauss_newton_hint`: the per-robot Huber-weighted Gauss-Newton step feature.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from amber_loc.pgo import np_gram
from amber_loc.problem import Problem

__all__ = ["graph_from_problem", "graphs_from_problems", "batch_graphs", "gauss_newton_hint",
           "NODE_DIMS", "EDGE_DIMS", "PRIOR_KEYS", "GN_BEARING_SIGMA", "GN_HUBER"]

EdgeType = tuple[str, str, str]
EdgeDict = dict[EdgeType, tuple[Tensor, Tensor]]

NODE_DIMS: dict[str, int] = {"Ref": 5, "Fixed": 3, "Base": 18, "Moving": 3}
EDGE_DIMS: dict[str, int] = {"ext": 6, "range": 13, "bearing": 10}
GN_BEARING_SIGMA = 0.02
"""Bearing standard deviation (rad) assumed by the Gauss-Newton hint feature."""
GN_HUBER = 0.2
"""Huber threshold (m) on range residuals in the Gauss-Newton hint feature."""
PRIOR_KEYS = {"Base": "Base_prior", "Moving": "Moving_prior"}
"""x_dict keys of the priors the corrections apply to (Base (B, 4), Moving (M, 3))."""


def _unit(vec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.linalg.norm(vec, axis=-1)
    return vec / np.maximum(d, 1e-6)[..., None], d


def _node_features(problem: Problem) -> dict[str, np.ndarray]:
    """Features and priors of every node type (module docstring), float64."""
    prior = np.asarray(problem.prior, float).reshape(-1, 4)
    b = prior.shape[0]
    c, s = np.cos(prior[:, 3]), np.sin(prior[:, 3])
    offs = np.asarray(problem.tag_offsets, float).reshape(-1, 3)
    rot = np.stack([c[:, None] * offs[None, :, 0] - s[:, None] * offs[None, :, 1],
                    s[:, None] * offs[None, :, 0] + c[:, None] * offs[None, :, 1],
                    np.broadcast_to(offs[None, :, 2], (b, offs.shape[0]))], -1).reshape(-1, 3)
    cov = np.asarray(problem.prior_cov, float).reshape(-1, 4, 4)
    std = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 1e-8, 1e8))
    obs = np.asarray(problem.observable, float).reshape(-1, 4)
    n_fixed = np.asarray(problem.fixed_points).reshape(-1, 3).shape[0]
    fixed = np.zeros((n_fixed, 3))
    fixed[:, 0], fixed[:, 1] = 1.0, float(problem.ref < 0)
    step, gn_std = gauss_newton_hint(problem)
    return {"Ref": np.array([[0.0, 0.0, 0.0, 1.0, 0.0]]), "Fixed": fixed,
            "Base": np.column_stack([c, s, np.log10(std), obs, step,
                                     np.log10(gn_std)]).reshape(-1, 18),
            "Moving": rot, "Base_prior": prior,
            "Moving_prior": (prior[:, None, :3] + rot.reshape(b, -1, 3)).reshape(-1, 3)}


def _rotated(yaw: np.ndarray, pts: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.column_stack([c * pts[:, 0] - s * pts[:, 1], s * pts[:, 0] + c * pts[:, 1],
                            pts[:, 2]])


def _add_range_terms(problem: Problem, prior: np.ndarray, h: np.ndarray, g: np.ndarray) -> None:
    """Accumulate the block-diagonal Gauss-Newton terms of every range (Huber weighted)."""
    i = np.asarray(problem.range_i, np.int64).reshape(-1)
    if i.size == 0:
        return
    j = np.asarray(problem.range_j, np.int64).reshape(-1)
    to_fixed = j < 0
    jj, w, res, jac_i, jac_j = _range_jacobians(
        prior, i, j, np.asarray(problem.range_a, float).reshape(-1, 3),
        np.asarray(problem.range_b, float).reshape(-1, 3), to_fixed,
        np.asarray(problem.range_value, float).reshape(-1),
        np.asarray(problem.range_sigma, float).reshape(-1))
    for idx, jac, sel in ((i, jac_i, np.ones_like(to_fixed)), (jj, jac_j, ~to_fixed)):
        np.add.at(h, idx[sel], (w[sel, None, None] * jac[sel, :, None] * jac[sel, None, :]))
        np.add.at(g, idx[sel], (w[sel] * res[sel])[:, None] * jac[sel])


def _range_jacobians(prior: np.ndarray, i: np.ndarray, j: np.ndarray, a: np.ndarray,
                     b: np.ndarray, to_fixed: np.ndarray, value: np.ndarray, sigma: np.ndarray):
    """Per range (E,): the other end's row ``jj`` (0 for a fixed point), the Huber-weighted
    information ``w``, the residual and the (E, 4) Jacobians of both ends at the prior."""
    ra = _rotated(prior[i, 3], a)
    jj = np.where(to_fixed, 0, j)
    rb = _rotated(prior[jj, 3], b)
    p_b = np.where(to_fixed[:, None], b, prior[jj, :3] + rb)
    u, d = _unit(prior[i, :3] + ra - p_b)
    res = value - d
    sig = np.maximum(sigma, 1e-3)
    w = np.minimum(1.0, GN_HUBER / np.maximum(np.abs(res), 1e-9)) / sig ** 2
    jac_i = np.column_stack([u, u[:, 0] * -ra[:, 1] + u[:, 1] * ra[:, 0]])
    jac_j = -np.column_stack([u, u[:, 0] * -rb[:, 1] + u[:, 1] * rb[:, 0]])
    return jj, w, res, jac_i, jac_j


def _add_bearing_terms(problem: Problem, prior: np.ndarray, h: np.ndarray,
                       g: np.ndarray) -> None:
    """Each bearing as a position measurement of its target (observer at its prior)."""
    obs = np.asarray(problem.bearing_obs, np.int64).reshape(-1)
    tgt = np.asarray(problem.bearing_tgt, np.int64).reshape(-1)
    sel = tgt >= 0
    if not sel.any():
        return
    obs, tgt = obs[sel], tgt[sel]
    vec = np.asarray(problem.bearing_vec, float).reshape(-1, 3)[sel]
    info, rhs = _bearing_info(prior, obs, tgt, vec)
    np.add.at(h, (tgt, slice(0, 3), slice(0, 3)), info)  # type: ignore[arg-type]
    np.add.at(g, (tgt, slice(0, 3)), rhs)  # type: ignore[arg-type]


def _bearing_info(prior: np.ndarray, obs: np.ndarray, tgt: np.ndarray, vec: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Information (E, 3, 3) and right-hand side (E, 3) of each bearing as a position
    measurement of its target: the observer (``obs`` < 0: the reference, at the origin) at its
    prior, the lateral offset of the measured ray from the prior target weighted by
    ``1 / (max(d, 0.3) GN_BEARING_SIGMA)^2`` across the ray."""
    o_pose = np.where((obs >= 0)[:, None], prior[np.maximum(obs, 0)], 0.0)
    w = _rotated(o_pose[:, 3], vec)
    u, d = _unit(prior[tgt, :3] - o_pose[:, :3])
    proj = np.eye(3)[None] - u[:, :, None] * u[:, None, :]
    info = proj / (np.maximum(d, 0.3) * GN_BEARING_SIGMA)[:, None, None] ** 2
    return info, np.einsum("eij,ej->ei", info, d[:, None] * (w - u))


def gauss_newton_hint(problem: Problem) -> tuple[np.ndarray, np.ndarray]:
    """Block-diagonal (per robot, others at their priors) Gauss-Newton step from the prior.

    Returns the step (B, 4) (x, y, z clipped to +-5 m, yaw to +-1 rad; zero on unobservable
    DoF) and its standard deviations (B, 4) ``sqrt(diag((H + P^-1)^-1))``.
    """
    prior = np.asarray(problem.prior, float).reshape(-1, 4)
    b = prior.shape[0]
    h, g = np.zeros((b, 4, 4)), np.zeros((b, 4))
    _add_range_terms(problem, prior, h, g)
    _add_bearing_terms(problem, prior, h, g)
    cov = np.asarray(problem.prior_cov, float).reshape(-1, 4, 4) + 1e-9 * np.eye(4)
    obs = np.asarray(problem.observable, bool).reshape(-1, 4)
    info = h + np.linalg.inv(cov) + np.where(obs, 0.0, 1e6)[:, :, None] * np.eye(4)[None]
    step = np.linalg.solve(info, g[..., None])[..., 0] * obs
    std = np.sqrt(np.clip(np.diagonal(np.linalg.inv(info), axis1=1, axis2=2), 1e-10, 1e8))
    step = np.clip(step, [-5.0, -5.0, -5.0, -1.0], [5.0, 5.0, 5.0, 1.0])
    return step, std


def _range_sigmas(problem: Problem) -> dict[str, np.ndarray]:
    """Range sigma per edge in the order of :meth:`Problem.edges` (per destination type)."""
    sig = np.asarray(problem.range_sigma, float).reshape(-1)
    fixed = np.asarray(problem.range_j).reshape(-1) < 0
    return {"Fixed": sig[fixed],
            "Moving": np.concatenate([sig[~fixed], sig[~fixed]])}


def _range_features(value: np.ndarray, p_src: np.ndarray, p_dst: np.ndarray,
                    sigma: np.ndarray) -> np.ndarray:
    """(E, 13): clipped residual, tanh(residual / 0.3), unit vector src -> dst (3), the two
    residuals times the unit vector (6: the direction the destination should move), log
    distance, log10 sigma."""
    u, d = _unit(p_dst - p_src)
    res = value.reshape(-1) - d
    rc, rt = np.clip(res, -5.0, 5.0), np.tanh(res / 0.3)
    return np.column_stack([rc, rt, u, rc[:, None] * u, rt[:, None] * u, np.log1p(d) / 3.0,
                            np.log10(np.maximum(sigma, 1e-4))])


def _bearing_features(vec: np.ndarray, obs_pose: np.ndarray, tgt_pos: np.ndarray
                      ) -> np.ndarray:
    """(G, 10): measured bearing in the reference frame, predicted unit vector, lateral
    residual (m, clipped) and log distance."""
    c, s = np.cos(obs_pose[:, 3]), np.sin(obs_pose[:, 3])
    v = np.asarray(vec, float).reshape(-1, 3)
    w = np.column_stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1], v[:, 2]])
    u, d = _unit(tgt_pos - obs_pose[:, :3])
    lateral = np.clip(d[:, None] * (w - u), -5.0, 5.0)
    return np.column_stack([w, u, lateral, np.log1p(d) / 3.0])


def _edge_features(problem: Problem, nodes: dict[str, np.ndarray], et: EdgeType,
                   src: np.ndarray, dst: np.ndarray, feat: np.ndarray,
                   sig: dict[str, np.ndarray]) -> np.ndarray:
    mov, base = nodes["Moving_prior"], nodes["Base_prior"]
    fixed = np.asarray(problem.fixed_points, float).reshape(-1, 3)
    rel = et[1]
    if rel == "ext":
        rt = nodes["Moving"][src]
        return np.column_stack([rt, -rt[:, 1], rt[:, 0], np.zeros(len(src))])
    if rel == "range":
        pos = {"Moving": mov, "Fixed": fixed}
        key = "Moving" if et == ("Moving", "range", "Moving") else "Fixed"
        return _range_features(feat, pos[et[0]][src], pos[et[2]][dst], sig[key])
    ref_pose = np.zeros((len(src), 4))
    obs_pose = ref_pose if et[0] == "Ref" else base[src]
    tgt = np.zeros((len(src), 3)) if et[2] == "Fixed" else base[dst][:, :3]
    return _bearing_features(feat, obs_pose, tgt)


def graph_from_problem(problem: Problem, dtype: torch.dtype = torch.float32
                       ) -> tuple[dict[str, Tensor], EdgeDict]:
    """Tensors of one :class:`~amber_loc.problem.Problem` (features: module docstring).

    Returns:
        ``x_dict`` {type: (N_type, NODE_DIMS[type])} plus ``"Base_prior"`` (B, 4) and
        ``"Moving_prior"`` (B T, 3), and ``edge_dict`` {(src, rel, dst): (edge_index (2, E)
        long, edge_attr (E, EDGE_DIMS[rel]))} for every relation of :data:`EDGE_TYPES`
        (possibly with E = 0).
    """
    nodes = _node_features(problem)
    sig = _range_sigmas(problem)
    x_dict = {k: torch.as_tensor(v, dtype=dtype) for k, v in nodes.items()}
    edge_dict: EdgeDict = {}
    for et, (src, dst, feat) in problem.edges().items():
        src = np.asarray(src, np.int64).reshape(-1)
        dst = np.asarray(dst, np.int64).reshape(-1)
        attr = _edge_features(problem, nodes, et, src, dst, np.asarray(feat, float), sig)
        index = torch.as_tensor(np.stack([src, dst]))
        edge_dict[et] = (index, torch.as_tensor(attr.reshape(-1, EDGE_DIMS[et[1]]), dtype=dtype))
    return x_dict, edge_dict


def batch_graphs(graphs: Sequence[tuple[Mapping[str, Tensor],
                                        Mapping[EdgeType, tuple[Tensor, Tensor]]]]
                 ) -> tuple[dict[str, Tensor], EdgeDict, dict[str, Tensor]]:
    """Concatenate graphs into one disjoint graph (PyG-style batching).

    Node rows are stacked per type and every edge index is shifted by the node counts of the
    preceding graphs (source and destination types separately).

    Returns:
        ``x_dict``, ``edge_dict`` and ``batch_index_dict`` {type: (N_type,) graph of each node}.
    Raises:
        ValueError: on an empty list.
    """
    if not graphs:
        raise ValueError("batch_graphs needs at least one graph")
    types = list(dict.fromkeys(t for x, _ in graphs for t in x))
    rels = list(dict.fromkeys(et for _, e in graphs for et in e))
    offsets = {t: 0 for t in types}
    xs: dict[str, list[Tensor]] = {t: [] for t in types}
    batch: dict[str, list[Tensor]] = {t: [] for t in types}
    idx: dict[EdgeType, list[Tensor]] = {et: [] for et in rels}
    attr: dict[EdgeType, list[Tensor]] = {et: [] for et in rels}
    for g, (x_dict, edge_dict) in enumerate(graphs):
        for et, (ei, ea) in edge_dict.items():
            shift = torch.tensor([[offsets.get(et[0], 0)], [offsets.get(et[2], 0)]],
                                 dtype=ei.dtype, device=ei.device)
            idx[et].append(ei + shift)
            attr[et].append(ea)
        for t, x in x_dict.items():
            xs[t].append(x)
            batch[t].append(torch.full((x.shape[0],), g, dtype=torch.long, device=x.device))
            offsets[t] += x.shape[0]
    return ({t: torch.cat(v) for t, v in xs.items()},
            {et: (torch.cat(idx[et], 1), torch.cat(attr[et])) for et in rels},
            {t: torch.cat(v) for t, v in batch.items()})


def _offsets(counts: np.ndarray) -> np.ndarray:
    return np.concatenate(([0], np.cumsum(counts)[:-1])).astype(np.int64)


def _hint_terms(prior: np.ndarray, rng: dict[str, np.ndarray], brg: dict[str, np.ndarray]
                ) -> tuple[list[tuple[np.ndarray, ...]], tuple[np.ndarray, ...] | None]:
    """The hint's terms in the order :func:`gauss_newton_hint` adds them: per range side
    (i sides, then j sides to other robots) its rows' Base index, Jacobian (R, 4), weight and
    weighted residual; then the bearings' target, 3x3 information and right-hand side (or
    None)."""
    sides: list[tuple[np.ndarray, ...]] = []
    i, j = rng["i"], rng["j"]
    if i.size:
        to_fixed = rng["to_fixed"]
        jj, w, res, jac_i, jac_j = _range_jacobians(prior, i, j, rng["a"], rng["b"], to_fixed,
                                                    rng["value"], rng["sigma"])
        wr = w * res
        sel = ~to_fixed
        sides = [(i, jac_i, w, wr), (jj[sel], jac_j[sel], w[sel], wr[sel])]
    sel = brg["tgt"] >= 0
    if not sel.any():
        return sides, None
    ob, tg = brg["obs"][sel], brg["tgt"][sel]
    info, rhs = _bearing_info(prior, ob, tg, brg["vec"][sel])
    return sides, (tg, info, rhs)


def _batched_gn_hint(prior: np.ndarray, cov: np.ndarray, obs_flags: np.ndarray,
                     rng: dict[str, np.ndarray], brg: dict[str, np.ndarray]
                     ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`gauss_newton_hint` of concatenated problems (indices already shifted to the
    concatenated Base rows); the same operations in the same order per row. The sums run in
    compiled loops where numba is installed (:func:`~amber_loc.pgo.np_gram.row_blocks`),
    else in one ``np.bincount``: the same values bit for bit (both add in term order)."""
    b = prior.shape[0]
    sides, bearings = _hint_terms(prior, rng, brg)
    h: np.ndarray
    g: np.ndarray
    if np_gram.COMPILED:
        h, g = np.zeros((b, 4, 4)), np.zeros((b, 4))
        for idx, jac, ww, wwr in sides:
            np_gram.row_blocks(idx, jac, ww, wwr, h, g)
        if bearings is not None:
            tg, info, rhs = bearings
            np.add.at(h[:, :3, :3], tg, info.reshape(-1, 3, 3))
            np.add.at(g[:, :3], tg, rhs)
        return _hint_step(h, g, cov, obs_flags)
    # every term's (row, entry) positions and values, summed by one bincount in the order
    # np.add.at of gauss_newton_hint adds them (ranges' i sides, j sides, then bearings)
    h_idx: list[np.ndarray] = []
    h_val: list[np.ndarray] = []
    g_idx: list[np.ndarray] = []
    g_val: list[np.ndarray] = []
    for idx, jac, ww, wwr in sides:
        h_idx.append(idx[:, None] * 16 + np.arange(16))
        h_val.append((ww[:, None, None] * jac[:, :, None] * jac[:, None, :]).reshape(-1, 16))
        g_idx.append(idx[:, None] * 4 + np.arange(4))
        g_val.append(wwr[:, None] * jac)
    if bearings is not None:
        tg, info, rhs = bearings
        h_idx.append(tg[:, None] * 16 + np.array([0, 1, 2, 4, 5, 6, 8, 9, 10]))
        h_val.append(info.reshape(-1, 9))
        g_idx.append(tg[:, None] * 4 + np.arange(3))
        g_val.append(rhs)
    if h_idx:
        h = np.bincount(np.concatenate([x.ravel() for x in h_idx]),
                        np.concatenate([x.ravel() for x in h_val]), b * 16).reshape(b, 4, 4)
        g = np.bincount(np.concatenate([x.ravel() for x in g_idx]),
                        np.concatenate([x.ravel() for x in g_val]), b * 4).reshape(b, 4)
    else:
        h, g = np.zeros((b, 4, 4)), np.zeros((b, 4))
    return _hint_step(h, g, cov, obs_flags)


def _hint_step(h: np.ndarray, g: np.ndarray, cov: np.ndarray, obs_flags: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """The clipped Gauss-Newton step and its standard deviations from the sums ``h``, ``g``."""
    cov = cov + 1e-9 * np.eye(4)
    info_m = h + np.linalg.inv(cov) + np.where(obs_flags, 0.0, 1e6)[:, :, None] * np.eye(4)[None]
    step = np.linalg.solve(info_m, g[..., None])[..., 0] * obs_flags
    std = np.sqrt(np.clip(np.diagonal(np.linalg.inv(info_m), axis1=1, axis2=2), 1e-10, 1e8))
    step = np.clip(step, [-5.0, -5.0, -5.0, -1.0], [5.0, 5.0, 5.0, 1.0])
    return step, std


def graphs_from_problems(problems: Sequence[Problem], dtype: torch.dtype = torch.float32
                         ) -> tuple[dict[str, Tensor], EdgeDict]:
    """``batch_graphs([graph_from_problem(p, dtype) for p in problems])[:2]`` built at once:
    every problem's arrays are concatenated (node indices shifted by the preceding problems'
    node counts) and the features computed by one vectorized pass, in the same node and edge
    order (per relation, problem by problem). Problems whose tag counts differ fall back to
    the per-problem build.

    Raises:
        ValueError: on an empty list.
    """
    if not problems:
        raise ValueError("graphs_from_problems needs at least one problem")
    offs_list = [np.asarray(p.tag_offsets, float).reshape(-1, 3) for p in problems]
    t = offs_list[0].shape[0]
    if any(o.shape[0] != t for o in offs_list) or t == 0:
        x, e, _ = batch_graphs([graph_from_problem(p, dtype) for p in problems])
        return x, e
    nb = np.array([p.num_base for p in problems], np.int64)
    nf = np.array([np.asarray(p.fixed_points).reshape(-1, 3).shape[0] for p in problems],
                  np.int64)
    base0, fix0 = _offsets(nb), _offsets(nf)
    prior = np.concatenate([np.asarray(p.prior, float).reshape(-1, 4) for p in problems])
    cov = np.concatenate([np.asarray(p.prior_cov, float).reshape(-1, 4, 4) for p in problems])
    obs_b = np.concatenate([np.asarray(p.observable, bool).reshape(-1, 4) for p in problems])
    fixed_pts = np.concatenate([np.asarray(p.fixed_points, float).reshape(-1, 3)
                                for p in problems])
    btot = prior.shape[0]
    offs = np.repeat(np.stack(offs_list), nb, axis=0)  # (Btot, T, 3)
    c, s = np.cos(prior[:, 3]), np.sin(prior[:, 3])
    rot = np.stack([c[:, None] * offs[:, :, 0] - s[:, None] * offs[:, :, 1],
                    s[:, None] * offs[:, :, 0] + c[:, None] * offs[:, :, 1],
                    offs[:, :, 2]], -1).reshape(-1, 3)
    mov_prior = (prior[:, None, :3] + rot.reshape(btot, -1, 3)).reshape(-1, 3)
    std = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 1e-8, 1e8))
    fixed = np.zeros((fixed_pts.shape[0], 3))
    fixed[:, 0] = 1.0
    fixed[:, 1] = np.repeat(np.array([float(p.ref < 0) for p in problems]), nf)

    # ranges, concatenated; Base indices shifted
    ne = np.array([np.asarray(p.range_i).size for p in problems], np.int64)
    pid_r = np.repeat(np.arange(len(problems)), ne)
    cat = lambda name, shape: np.concatenate(  # noqa: E731 - local shorthand
        [np.asarray(getattr(p, name)).reshape(shape) for p in problems])
    ri, rj = cat("range_i", -1).astype(np.int64), cat("range_j", -1).astype(np.int64)
    tag_a, tag_b = cat("range_tag_a", -1).astype(np.int64), cat("range_tag_b", -1).astype(
        np.int64)
    rval = cat("range_value", -1).astype(float)
    rsig = np.concatenate([np.broadcast_to(np.asarray(p.range_sigma, float),
                                           np.asarray(p.range_i).shape).reshape(-1)
                           for p in problems])
    to_fixed = rj < 0
    rng = {"i": ri + base0[pid_r], "j": np.where(to_fixed, rj, rj + base0[pid_r]),
           "to_fixed": to_fixed, "a": cat("range_a", (-1, 3)).astype(float),
           "b": cat("range_b", (-1, 3)).astype(float), "value": rval, "sigma": rsig}
    ng = np.array([np.asarray(p.bearing_obs).size for p in problems], np.int64)
    pid_g = np.repeat(np.arange(len(problems)), ng)
    bob, btg = cat("bearing_obs", -1).astype(np.int64), cat("bearing_tgt", -1).astype(np.int64)
    bvec = cat("bearing_vec", (-1, 3)).astype(float)
    brg = {"obs": np.where(bob < 0, bob, bob + base0[pid_g]),
           "tgt": np.where(btg < 0, btg, btg + base0[pid_g]), "vec": bvec}
    step, gn_std = _batched_gn_hint(prior, cov, obs_b, rng, brg)
    nodes = {"Ref": np.tile(np.array([[0.0, 0.0, 0.0, 1.0, 0.0]]), (len(problems), 1)),
             "Fixed": fixed,
             "Base": np.column_stack([c, s, np.log10(std), obs_b.astype(float), step,
                                      np.log10(gn_std)]).reshape(-1, 18),
             "Moving": rot, "Base_prior": prior, "Moving_prior": mov_prior}
    x_dict = {k: torch.as_tensor(v, dtype=dtype) for k, v in nodes.items()}

    # edges (the order of Problem.edges, concatenated problem by problem)
    moving = np.arange(btot * t)
    mi = rng["i"] * t + tag_a
    mj = np.where(to_fixed, tag_b + fix0[pid_r], rng["j"] * t + tag_b)
    mm = ~to_fixed
    # Moving-Moving: per problem its edges i -> j, then j -> i
    both_pid = np.concatenate([pid_r[mm], pid_r[mm]])
    order = np.argsort(both_pid, kind="stable")
    mm_src = np.concatenate([mi[mm], mj[mm]])[order]
    mm_dst = np.concatenate([mj[mm], mi[mm]])[order]
    mm_val = np.concatenate([rval[mm], rval[mm]])[order]
    mm_sig = np.concatenate([rsig[mm], rsig[mm]])[order]
    from_ref, to_ref = bob < 0, btg < 0
    bb = ~from_ref & ~to_ref
    ref_pose = np.zeros((int(from_ref.sum()), 4))
    zero3 = np.zeros((int(to_ref.sum()), 3))
    g_src, g_dst = brg["obs"], brg["tgt"]
    ext_rt = rot[moving]
    feats: dict[EdgeType, tuple[np.ndarray, np.ndarray, np.ndarray]] = {
        ("Moving", "ext", "Base"): (moving, moving // t, np.column_stack(
            [ext_rt, -ext_rt[:, 1], ext_rt[:, 0], np.zeros(len(moving))])),
        ("Moving", "range", "Fixed"): (mi[to_fixed], mj[to_fixed], _range_features(
            rval[to_fixed], mov_prior[mi[to_fixed]], fixed_pts[mj[to_fixed]], rsig[to_fixed])),
        ("Fixed", "range", "Moving"): (mj[to_fixed], mi[to_fixed], _range_features(
            rval[to_fixed], fixed_pts[mj[to_fixed]], mov_prior[mi[to_fixed]], rsig[to_fixed])),
        ("Moving", "range", "Moving"): (mm_src, mm_dst, _range_features(
            mm_val, mov_prior[mm_src], mov_prior[mm_dst], mm_sig)),
        ("Ref", "bearing", "Base"): (pid_g[from_ref], g_dst[from_ref], _bearing_features(
            bvec[from_ref], ref_pose, prior[g_dst[from_ref]][:, :3])),
        ("Base", "bearing", "Base"): (g_src[bb], g_dst[bb], _bearing_features(
            bvec[bb], prior[g_src[bb]], prior[g_dst[bb]][:, :3])),
        ("Base", "bearing", "Fixed"): (g_src[to_ref], fix0[pid_g[to_ref]], _bearing_features(
            bvec[to_ref], prior[g_src[to_ref]], zero3)),
    }
    edge_dict: EdgeDict = {}
    for et, (src, dst, attr) in feats.items():  # the relation order of Problem.edges
        index = torch.as_tensor(np.stack([src.astype(np.int64), dst.astype(np.int64)]))
        edge_dict[et] = (index, torch.as_tensor(attr.reshape(-1, EDGE_DIMS[et[1]]),
                                                dtype=dtype))
    return x_dict, edge_dict
