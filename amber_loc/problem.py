"""The unified multi-robot multi-tag localization problem (paper Table I, Tables V-VI).

One :class:`Problem` is one graph for one frame and one reference:

* **Ref** — the reference robot (its body frame is the problem frame) or, in anchor tasks, the
  map frame as a *virtual reference robot* whose tags are the anchors (``ref = -1``).
* **Fixed** — points known in the reference frame: the anchors (``ref = -1``) or the reference
  robot's own tags.
* **Base** — the robots to estimate, pose (x, y, z, yaw) in the reference frame.
* **Moving** — the tags of the Base robots (Moving node ``b * T + k`` is tag ``k`` of base ``b``).

Edge types, keyed ``(src, rel, dst)`` as in heterogeneous graph libraries (:data:`EDGE_TYPES`):
``(Moving, ext, Base)`` the rigid tag extrinsic; ``(Moving, range, Fixed)``, ``(Fixed, range,
Moving)``, ``(Moving, range, Moving)`` UWB ranges; ``(Ref, bearing, Base)``, ``(Base, bearing,
Base)``, ``(Base, bearing, Fixed)`` associated camera bearings (a Base robot that sees the
reference robot points at the reference's first tag). Mixed cases (several robots and anchors)
fall out naturally: the map is the reference, every robot is Base, ranges are Moving-Fixed and
Moving-Moving, bearings Base-Base.

Each range edge is also stored in the factor form the pose-graph optimizer uses: body point
``a`` on base ``i`` against body point ``b`` on base ``j`` (``j >= 0``) or the fixed point ``b``
(``j = -1``).

Observability (``observable``, (B, 4) over x, y, z, yaw) is decided from the sensor geometry:

* yaw: the robot has two or more tags with distinct planar offsets, or observes another robot
  with its camera (is the observer of a bearing edge);
* z: the fixed points span at least ``Z_SPAN`` metres in height (coplanar anchors or reference
  tags leave z mirrored), or the robot's own tags do and it ranges to at least 3 fixed points;
* x, y: always, except that without anchors a reference whose fixed points are collinear and
  which sees no one leaves a rotation about itself free: turning every other robot about the
  reference, yaw included, changes no range and no bearing taken by another robot
  (``rotation_gauge = True``: metrics align that rotation first).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from amber_env.geometry import wrap_angle
from amber_env.measurements import MeasurementFrame

__all__ = ["Problem", "EDGE_TYPES", "NODE_TYPES", "REF_MAP", "build_problem",
           "build_all_references", "to_reference", "from_reference", "ProblemBatch",
           "batch_problems", "Z_SPAN"]

REF_MAP = -1
Z_SPAN = 0.2
NODE_TYPES = ("Ref", "Fixed", "Base", "Moving")
EDGE_TYPES = (("Moving", "ext", "Base"), ("Moving", "range", "Fixed"),
              ("Fixed", "range", "Moving"), ("Moving", "range", "Moving"),
              ("Ref", "bearing", "Base"), ("Base", "bearing", "Base"),
              ("Base", "bearing", "Fixed"))


def to_reference(poses: np.ndarray, ref_pose: np.ndarray | None) -> np.ndarray:
    """World poses (..., 4) into the frame of ``ref_pose`` (4,) (identity when None)."""
    poses = np.asarray(poses, float)
    if ref_pose is None:
        return poses.copy()
    c, s = np.cos(ref_pose[3]), np.sin(ref_pose[3])
    d = poses[..., :3] - ref_pose[:3]
    out = np.empty_like(poses)
    out[..., 0] = c * d[..., 0] + s * d[..., 1]
    out[..., 1] = -s * d[..., 0] + c * d[..., 1]
    out[..., 2] = d[..., 2]
    out[..., 3] = wrap_angle(poses[..., 3] - ref_pose[3])
    return out


def from_reference(poses: np.ndarray, ref_pose: np.ndarray | None) -> np.ndarray:
    """Inverse of :func:`to_reference`."""
    poses = np.asarray(poses, float)
    if ref_pose is None:
        return poses.copy()
    c, s = np.cos(ref_pose[3]), np.sin(ref_pose[3])
    out = np.empty_like(poses)
    out[..., 0] = ref_pose[0] + c * poses[..., 0] - s * poses[..., 1]
    out[..., 1] = ref_pose[1] + s * poses[..., 0] + c * poses[..., 1]
    out[..., 2] = ref_pose[2] + poses[..., 2]
    out[..., 3] = wrap_angle(poses[..., 3] + ref_pose[3])
    return out


@dataclass(frozen=True)
class Problem:
    """One frame, one reference. Shapes: B base robots, T tags, F fixed points, E ranges,
    G bearings.

    Attributes:
        ref: reference robot index, or ``REF_MAP`` (-1) for the map frame.
        time: frame time (s).
        base_robots: (B,) robot index of each Base node.
        tag_offsets: (T, 3) body-frame tag offsets.
        fixed_points: (F, 3) in the reference frame; fixed_ids (F,) their sensor ids.
        range_i, range_j: (E,) base index of each end (``range_j = -1``: a fixed point).
        range_a, range_b: (E, 3) body offset on ``i``; body offset on ``j`` or the fixed point.
        range_tag_a, range_tag_b: (E,) tag index on ``i``; tag index on ``j`` or fixed index.
        range_value: (E,) metres; range_sigma (E,); range_tx, range_rx (E,) sensor ids.
        bearing_obs, bearing_tgt: (G,) base index, or -1 for the reference robot.
        bearing_vec: (G, 3) unit vectors in the observer's body frame; bearing_weight (G,).
        prior: (B, 4) pose prior in the reference frame; prior_cov (B, 4, 4).
        observable: (B, 4) bool over (x, y, z, yaw); rotation_gauge: bool.
        truth: (B, 4) true poses in the reference frame, or None.
    """

    ref: int
    time: float
    base_robots: np.ndarray
    tag_offsets: np.ndarray
    fixed_points: np.ndarray
    fixed_ids: np.ndarray
    range_i: np.ndarray
    range_j: np.ndarray
    range_a: np.ndarray
    range_b: np.ndarray
    range_tag_a: np.ndarray
    range_tag_b: np.ndarray
    range_value: np.ndarray
    range_sigma: np.ndarray
    range_tx: np.ndarray
    range_rx: np.ndarray
    bearing_obs: np.ndarray
    bearing_tgt: np.ndarray
    bearing_vec: np.ndarray
    bearing_weight: np.ndarray
    prior: np.ndarray
    prior_cov: np.ndarray
    observable: np.ndarray
    rotation_gauge: bool
    truth: np.ndarray | None = None

    @property
    def num_base(self) -> int:
        return int(self.base_robots.size)

    def edges(self) -> dict[tuple[str, str, str], tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Typed edges ``{(src, rel, dst): (src_index, dst_index, features)}``.

        Features: ext (3,) tag offset; range (1,) metres; bearing (3,) unit vector. Node
        indices are within each type (Moving ``b * T + k``; Ref always 0).
        """
        t = self.tag_offsets.shape[0]
        moving = np.arange(self.num_base * t)
        out = {("Moving", "ext", "Base"): (moving, moving // t, np.tile(self.tag_offsets,
                                                                       (self.num_base, 1)))}
        mi = self.range_i * t + self.range_tag_a
        fixed = self.range_j < 0
        mj = np.where(fixed, self.range_tag_b, self.range_j * t + self.range_tag_b)
        val = self.range_value[:, None]
        out[("Moving", "range", "Fixed")] = (mi[fixed], mj[fixed], val[fixed])
        out[("Fixed", "range", "Moving")] = (mj[fixed], mi[fixed], val[fixed])
        mm = ~fixed
        out[("Moving", "range", "Moving")] = (np.concatenate([mi[mm], mj[mm]]),
                                              np.concatenate([mj[mm], mi[mm]]),
                                              np.concatenate([val[mm], val[mm]]))
        ob, tg, vec = self.bearing_obs, self.bearing_tgt, self.bearing_vec
        from_ref, to_ref = ob < 0, tg < 0
        bb = ~from_ref & ~to_ref
        out[("Ref", "bearing", "Base")] = (np.zeros(from_ref.sum(), np.int64), tg[from_ref],
                                           vec[from_ref])
        out[("Base", "bearing", "Base")] = (ob[bb], tg[bb], vec[bb])
        out[("Base", "bearing", "Fixed")] = (ob[to_ref], np.zeros(to_ref.sum(), np.int64),
                                             vec[to_ref])
        return out


def build_problem(frame: MeasurementFrame, ref: int = REF_MAP,
                  association: np.ndarray | None = None,
                  prior: np.ndarray | None = None, prior_cov: np.ndarray | None = None,
                  truth: np.ndarray | None = None, range_value: np.ndarray | None = None,
                  range_sigma: np.ndarray | float = 0.1,
                  ref_pose: np.ndarray | None = None,
                  bearing_weight: np.ndarray | None = None) -> Problem:
    """Build the graph of ``frame`` for reference ``ref``.

    Args:
        frame: the measurements.
        ref: a robot index, or ``REF_MAP`` (needs anchors).
        association: (N, K) robot index of each detection slot (-1: clutter/unmatched,
            -2: padding), from a matcher or, for training/upper bounds, the ground truth.
            ``None``: no bearing edges.
        prior: (N, 4) world poses (x, y, z, yaw) used as the prior; default zeros with a wide
            covariance. prior_cov: (N, 4, 4), default diag(25, 25, 25, pi^2).
        truth: (N, 4) true world poses, stored in the reference frame for losses and metrics.
        range_value: (M,) replacement range values (e.g. filtered), default the measured ones.
        range_sigma: scalar or (M,) standard deviations.
        ref_pose: (4,) world pose of the reference robot used to express ``prior``/``truth``
            (default: its row of ``prior``; for ``truth``, its row of ``truth``).
        bearing_weight: (N, K) weight of each detection's bearing edge in [0, 1] (e.g. a
            matcher's match probability), default 1.
    Raises:
        ValueError: on an unknown reference, a map reference without anchors or shape errors.
    """
    lay = frame.layout
    n, t, a = lay.num_robots, lay.tags_per_robot, lay.num_anchors
    if ref == REF_MAP and a == 0:
        raise ValueError("ref=REF_MAP (map frame) needs anchors; this frame has none: "
                         "choose a robot index 0..N-1 as the reference")
    if ref != REF_MAP and not 0 <= ref < n:
        raise ValueError(f"ref={ref} is not a robot index in 0..{n - 1} nor REF_MAP (-1)")
    base = np.array([i for i in range(n) if i != ref], np.int64)
    slot_of_robot = np.full(n, -1, np.int64)
    slot_of_robot[base] = np.arange(base.size)
    offsets = np.asarray(lay.tag_offsets, float)
    if ref == REF_MAP:
        fixed_points, fixed_ids = np.asarray(lay.anchor_positions, float), np.arange(a)
    else:
        fixed_points, fixed_ids = offsets.copy(), lay.tag_id(ref, np.arange(t))
    rng_part = _range_edges(frame, ref, slot_of_robot, offsets, fixed_points, range_value,
                            range_sigma)
    brg = _bearing_edges(frame, ref, slot_of_robot, association, bearing_weight)
    prior_w = np.zeros((n, 4)) if prior is None else _check_poses(prior, n, "prior")
    cov_w = (np.tile(np.diag([25.0, 25.0, 25.0, np.pi ** 2]), (n, 1, 1)) if prior_cov is None
             else np.asarray(prior_cov, float))
    if cov_w.shape != (n, 4, 4):
        raise ValueError(f"prior_cov has shape {cov_w.shape}; expected ({n}, 4, 4)")
    rp = ref_pose if ref_pose is not None else (None if ref == REF_MAP else prior_w[ref])
    prior_r = to_reference(prior_w[base], rp)
    cov_r = _rotate_cov(cov_w[base], 0.0 if rp is None else float(rp[3]))
    truth_r = None
    if truth is not None:
        tw = _check_poses(truth, n, "truth")
        truth_r = to_reference(tw[base], None if ref == REF_MAP else tw[ref])
    observable, gauge = _observability(offsets, fixed_points, rng_part, brg, base.size, ref)
    return Problem(ref, float(frame.time), base, offsets, fixed_points,  # type: ignore[call-arg]
                   np.asarray(fixed_ids), *rng_part, *brg, prior_r, cov_r, observable, gauge,
                   truth_r)


def build_all_references(frame: MeasurementFrame, **kw) -> list[Problem]:
    """Every robot's view of the others: one problem per robot as reference (decentralized)."""
    return [build_problem(frame, ref=r, **kw) for r in range(frame.layout.num_robots)]


def _check_poses(poses: np.ndarray, n: int, name: str) -> np.ndarray:
    arr = np.asarray(poses, float)
    if arr.shape != (n, 4):
        raise ValueError(f"{name} has shape {arr.shape}; expected ({n}, 4) poses (x, y, z, yaw)")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _rotate_cov(cov: np.ndarray, yaw: float) -> np.ndarray:
    """Covariances (B, 4, 4) of world poses into a frame rotated by ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    r = np.eye(4)
    r[:2, :2] = [[c, s], [-s, c]]
    return r @ cov @ r.T


def _range_edges(frame, ref, slot_of_robot, offsets, fixed_points, range_value, range_sigma):
    """Valid ranges as factors, side ``i`` always a Base tag, side ``j`` a Base tag or fixed."""
    lay, r = frame.layout, frame.ranges
    value = r.value if range_value is None else np.asarray(range_value, float)
    if value.shape != r.value.shape:
        raise ValueError(f"range_value has shape {value.shape}; expected {r.value.shape}")
    sigma = np.broadcast_to(np.asarray(range_sigma, float), r.value.shape)
    ok = r.valid & np.isfinite(value) & np.isfinite(sigma) & (sigma > 0)
    owner, slot = lay.sensor_owner, lay.sensor_slot
    known = (r.tx < lay.num_sensors) & (r.rx < lay.num_sensors) & (r.tx >= 0) & (r.rx >= 0)
    ok &= known  # sensor ids the layout does not know are ignored
    tx, rx = r.tx[ok], r.rx[ok]
    swap = owner[tx] == ref if ref != REF_MAP else owner[tx] < 0
    side_i, side_j = np.where(swap, rx, tx), np.where(swap, tx, rx)
    keep = (owner[side_i] >= 0) & (owner[side_i] != ref)
    if ref != REF_MAP:
        keep &= owner[side_j] >= 0  # anchors have no position in a robot's frame
    side_i, side_j = side_i[keep], side_j[keep]
    to_fixed = (owner[side_j] < 0) | (owner[side_j] == ref)
    i = slot_of_robot[owner[side_i]]
    j = np.where(to_fixed, -1, slot_of_robot[np.maximum(owner[side_j], 0)])
    tag_a, tag_b = slot[side_i], slot[side_j]
    fixed_b = fixed_points[np.where(to_fixed, tag_b, 0)] if len(fixed_points) else 0.0
    b_pt = np.where(to_fixed[:, None], fixed_b, offsets[np.where(to_fixed, 0, tag_b)])
    return (i, j, offsets[tag_a], b_pt, tag_a, tag_b, value[ok][keep], sigma[ok][keep],
            side_i, side_j)


def _bearing_edges(frame, ref, slot_of_robot, association, weight=None):
    n, k = frame.bearings.valid.shape
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0))
    if association is None or k == 0:
        return empty
    assoc = np.asarray(association)
    if assoc.shape != (n, k):
        raise ValueError(f"association has shape {assoc.shape}; expected ({n}, {k})")
    obs, slot = np.nonzero(frame.bearings.valid & (assoc >= 0) & (assoc < n))
    tgt = assoc[obs, slot]
    keep = obs != tgt
    obs, slot, tgt = obs[keep], slot[keep], tgt[keep]
    def node(robot):  # noqa: E306 - tiny local mapping
        return np.where(robot == ref, -1, slot_of_robot[robot])
    w = np.ones(obs.size) if weight is None else np.clip(
        np.nan_to_num(np.asarray(weight, float)[obs, slot]), 0.0, 1.0)
    return (node(obs), node(tgt), frame.bearings.vectors[obs, slot], w)


def _observability(offsets, fixed_points, rng_part, brg, n_base, ref):
    i, j = rng_part[0], rng_part[1]
    bo = brg[0]
    planar = offsets[:, :2]
    multi_tag = len(planar) >= 2 and np.ptp(planar, axis=0).max() > 1e-3
    observer = np.zeros(n_base, bool)
    observer[bo[bo >= 0]] = True
    yaw = np.full(n_base, multi_tag) | observer
    fixed_span = np.ptp(fixed_points[:, 2]) if len(fixed_points) else 0.0
    tag_span = np.ptp(offsets[:, 2]) if len(offsets) else 0.0
    n_fixed = np.bincount(i[j < 0], minlength=n_base) if i.size else np.zeros(n_base, int)
    z = np.full(n_base, fixed_span >= Z_SPAN) | ((tag_span >= Z_SPAN) & (n_fixed >= 3))
    fixed_planar = fixed_points[:, :2] if len(fixed_points) else np.zeros((0, 2))
    collinear = len(fixed_planar) < 2 or _collinear(fixed_planar)
    ref_observes = bool((bo < 0).any())  # only the reference's own camera fixes the rotation
    gauge = ref != REF_MAP and collinear and not ref_observes
    obs = np.column_stack([np.ones(n_base, bool), np.ones(n_base, bool), z, yaw & ~gauge])
    return obs, bool(gauge)


def _collinear(pts: np.ndarray) -> bool:
    centred = pts - pts.mean(0)
    sv = np.linalg.svd(centred, compute_uv=False)
    return bool(len(sv) < 2 or sv[1] < 1e-3)


@dataclass(frozen=True)
class ProblemBatch:
    """Problems of different sizes padded to common shapes (numpy; ``torch.as_tensor`` each).

    Shapes: P problems, B max base robots, F max fixed points, E max ranges, G max bearings.
    ``base_mask`` (P, B), ``prior``/``truth`` (P, B, 4), ``prior_cov`` (P, B, 4, 4),
    ``observable`` (P, B, 4), ``fixed`` (P, F, 3) + ``fixed_mask``, ranges ``range_i``,
    ``range_j`` (P, E) (-1 fixed end), ``range_a``, ``range_b`` (P, E, 3), ``range_value``,
    ``range_sigma``, ``range_mask`` (P, E); bearings ``bearing_obs``, ``bearing_tgt`` (P, G),
    ``bearing_vec`` (P, G, 3), ``bearing_mask`` (P, G), ``bearing_weight`` (P, G) (0 padded).
    Padded ranges/bearings point at base 0 with mask False; padded base robots have mask False
    and identity priors.
    """

    base_mask: np.ndarray
    prior: np.ndarray
    prior_cov: np.ndarray
    truth: np.ndarray
    observable: np.ndarray
    fixed: np.ndarray
    fixed_mask: np.ndarray
    range_i: np.ndarray
    range_j: np.ndarray
    range_a: np.ndarray
    range_b: np.ndarray
    range_value: np.ndarray
    range_sigma: np.ndarray
    range_mask: np.ndarray
    bearing_obs: np.ndarray
    bearing_tgt: np.ndarray
    bearing_vec: np.ndarray
    bearing_mask: np.ndarray
    bearing_weight: np.ndarray

    @property
    def size(self) -> int:
        return int(self.base_mask.shape[0])


def _pad(arrays: list[np.ndarray], length: int, fill: float = 0.0) -> np.ndarray:
    shape = (len(arrays), length) + arrays[0].shape[1:]
    out = np.full(shape, fill, dtype=np.result_type(arrays[0].dtype, type(fill)))
    for k, arr in enumerate(arrays):
        out[k, : arr.shape[0]] = arr
    return out


def batch_problems(problems: list[Problem]) -> ProblemBatch:
    """Pad a list of problems (any sizes) into one :class:`ProblemBatch`."""
    if not problems:
        raise ValueError("batch_problems needs at least one problem")
    b = max(1, max(p.num_base for p in problems))
    f = max(1, max(len(p.fixed_points) for p in problems))
    e = max(1, max(p.range_value.size for p in problems))
    g = max(1, max(p.bearing_vec.shape[0] for p in problems))

    def mask(counts: list[int], length: int) -> np.ndarray:
        return np.arange(length)[None] < np.array(counts)[:, None]

    truths = [p.truth if p.truth is not None else np.zeros((p.num_base, 4)) for p in problems]
    eye = np.eye(4)
    return ProblemBatch(
        base_mask=mask([p.num_base for p in problems], b),
        prior=_pad([p.prior for p in problems], b), truth=_pad(truths, b),
        prior_cov=_pad([p.prior_cov for p in problems], b) + (~mask(
            [p.num_base for p in problems], b))[..., None, None] * eye,
        observable=_pad([p.observable for p in problems], b, False),
        fixed=_pad([p.fixed_points.reshape(-1, 3) for p in problems], f),
        fixed_mask=mask([len(p.fixed_points) for p in problems], f),
        range_i=_pad([p.range_i for p in problems], e, 0).astype(np.int64),
        range_j=_pad([p.range_j for p in problems], e, -1).astype(np.int64),
        range_a=_pad([p.range_a.reshape(-1, 3) for p in problems], e),
        range_b=_pad([p.range_b.reshape(-1, 3) for p in problems], e),
        range_value=_pad([p.range_value for p in problems], e),
        range_sigma=_pad([p.range_sigma for p in problems], e, 1.0),
        range_mask=mask([p.range_value.size for p in problems], e),
        bearing_obs=_pad([p.bearing_obs for p in problems], g, 0).astype(np.int64),
        bearing_tgt=_pad([p.bearing_tgt for p in problems], g, 0).astype(np.int64),
        bearing_vec=_pad([p.bearing_vec.reshape(-1, 3) for p in problems], g),
        bearing_mask=mask([p.bearing_vec.shape[0] for p in problems], g),
        bearing_weight=_pad([np.asarray(p.bearing_weight, float) for p in problems], g))
