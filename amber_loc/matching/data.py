"""Matching problems from recorded sequences: priors from noisy poses, anonymous detections.

One *item* is (frame t, observer i) of a sequence:

* priors: the N-1 other robots' predicted unit bearings in i's body frame, computed from prior
  poses = true poses + noise (an AR(1) error per robot, position sigma ``pos_sigma`` m per
  axis, yaw sigma ``yaw_sigma`` rad, correlation ``corr`` per frame: a tracker's propagated
  estimate errs smoothly), plus aux = [log range, log angular sigma] (:func:`prior_bearings`,
  the same function the inference matcher uses);
* candidates: i's detections (the frame's ``bearings``), labels = the prior slot of the true
  robot (``GroundTruth.bearing_robot``), -1 clutter.

:class:`MatchDataset` stores items flat, padded to R_max priors and K_max slots, with a pointer
to the same observer's previous item so that windows of W frames are gathered at batch time
(:meth:`MatchDataset.batch`). No global random state: pass generators.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch

from amber_loc.data.scenes import SceneConfig, rollout, scene_from_dict
from amber_loc.data.sequence import Sequence
from amber_loc.nn.matching import MatchInput

__all__ = ["PriorNoise", "prior_bearings", "noisy_poses", "slot_labels", "MatchDataset",
           "cluttered_scene", "simulate_corpus", "BENCH_NOISE"]


@dataclass(frozen=True)
class PriorNoise:
    """Prior pose error: per-axis position sigma (m), yaw sigma (rad), AR(1) frame correlation."""

    pos_sigma: float = 0.1
    yaw_sigma: float = float(np.radians(1.0))
    corr: float = 0.9

    def __post_init__(self) -> None:
        for f, hi in (("pos_sigma", 5.0), ("yaw_sigma", 1.0), ("corr", 1.0)):
            v = getattr(self, f)
            if not isinstance(v, (int, float)) or not 0.0 <= v <= hi:
                raise ValueError(f"PriorNoise.{f}={v!r} is not allowed; allowed: [0, {hi}]")


BENCH_NOISE = PriorNoise()  # 0.1 m, 1 deg, 0.9 (Mr. Virgil's training prior): the benchmark's


def prior_bearings(poses: np.ndarray, pos_sigma: np.ndarray, yaw_sigma: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted bearings of every other robot, per observer (as ``associate_nearest``).

    Args:
        poses: (N, 4) prior (x, y, z, yaw) in any common frame.
        pos_sigma: (N,) per-axis position sigma of each prior (m).
        yaw_sigma: (N,) yaw sigma (rad).

    Returns:
        vec (N, N-1, 3) unit bearings in each observer's body frame, aux (N, N-1, 2)
        [log range, log angular sigma], slot_robot (N, N-1) the robot of each prior slot.
    """
    n = poses.shape[0]
    d = poses[None, :, :3] - poses[:, None, :3]  # (obs, tgt, 3)
    c, s = np.cos(poses[:, 3])[:, None], np.sin(poses[:, 3])[:, None]
    body = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]],
                    -1)
    rng = np.maximum(np.linalg.norm(body, axis=-1), 1e-3)
    unit = body / rng[..., None]
    ang = np.sqrt(pos_sigma[:, None] ** 2 + pos_sigma[None, :] ** 2) / rng + yaw_sigma[:, None]
    aux = np.stack([np.log(rng), np.log(np.clip(ang, 1e-3, 3.0))], -1)
    slot = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.int64)
    slot = slot.reshape(n, max(n - 1, 0))
    rows = np.arange(n)[:, None]
    return unit[rows, slot], aux[rows, slot], slot


def slot_labels(bearing_robot: np.ndarray) -> np.ndarray:
    """(N, K) true robot per detection -> prior slot of observer i (j -> j - (j > i)); -1
    clutter, -2 padding kept."""
    n = bearing_robot.shape[0]
    obs = np.arange(n)[:, None]
    return np.where(bearing_robot >= 0, bearing_robot - (bearing_robot > obs), bearing_robot)


def noisy_poses(seq: Sequence, noise: PriorNoise, rng: np.random.Generator) -> np.ndarray:
    """(T, N, 4) true poses + AR(1) noise (see module docstring)."""
    t, n = len(seq), seq.num_robots
    true = np.concatenate([seq.arrays["gt_position"], seq.arrays["gt_yaw"][..., None]], -1)
    sig = np.array([noise.pos_sigma] * 3 + [noise.yaw_sigma])
    e = np.zeros((t, n, 4))
    e[0] = rng.standard_normal((n, 4)) * sig
    a = noise.corr
    for k in range(1, t):
        e[k] = a * e[k - 1] + np.sqrt(1 - a * a) * rng.standard_normal((n, 4)) * sig
    e[..., 2] *= 0.25  # altitude is well known (ground robots, barometer)
    return true + e


class MatchDataset:
    """Flat padded items (see module docstring).

    Attributes (I items):
        prior_vec (I, R, 3), prior_aux (I, R, 2), prior_mask (I, R), cand_vec (I, K, 3),
        cand_mask (I, K), labels (I, K) (-1 none), prev (I,) previous item of the observer, -1.
    """

    def __init__(self, r_max: int, k_max: int) -> None:
        self.r_max, self.k_max = r_max, k_max
        self._parts: list[dict[str, np.ndarray]] = []
        self._count = 0
        self.arrays: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return self._count

    def add_sequence(self, seq: Sequence, noise: PriorNoise, rng: np.random.Generator) -> None:
        """Append every (frame, observer) item of ``seq`` with priors drawn from ``noise``."""
        t, n = len(seq), seq.num_robots
        k = seq.arrays["bearing_valid"].shape[2]
        if n - 1 > self.r_max or k > self.k_max:
            raise ValueError(f"sequence {seq.name}: N-1={n - 1}, K={k} exceed the dataset's "
                             f"r_max={self.r_max}, k_max={self.k_max}")
        poses = noisy_poses(seq, noise, rng)
        ps, ys = np.full(n, noise.pos_sigma), np.full(n, noise.yaw_sigma)
        r, km = self.r_max, self.k_max
        part = {"prior_vec": np.zeros((t, n, r, 3), np.float32),
                "prior_aux": np.zeros((t, n, r, 2), np.float32),
                "prior_mask": np.zeros((t, n, r), bool),
                "cand_vec": np.zeros((t, n, km, 3), np.float32),
                "cand_mask": np.zeros((t, n, km), bool),
                "labels": np.full((t, n, km), -1, np.int64)}
        for f in range(t):
            vec, aux, _ = prior_bearings(poses[f], ps, ys)
            part["prior_vec"][f, :, : n - 1] = vec
            part["prior_aux"][f, :, : n - 1] = aux
            part["prior_mask"][f, :, : n - 1] = True
        part["cand_vec"][:, :, :k] = seq.arrays["bearing_vectors"]
        part["cand_mask"][:, :, :k] = seq.arrays["bearing_valid"]
        lab = np.stack([slot_labels(b) for b in seq.arrays["gt_bearing_robot"]])
        part["labels"][:, :, :k] = np.where(lab >= 0, lab, -1)
        idx = self._count + np.arange(t * n).reshape(t, n)
        prev = np.full((t, n), -1, np.int64)
        prev[1:] = idx[:-1]
        part = {key: v.reshape(t * n, *v.shape[2:]) for key, v in part.items()}
        part["prev"] = prev.reshape(-1)
        self._parts.append(part)
        self._count += t * n
        self.arrays = {}

    def finalize(self) -> MatchDataset:
        """Concatenate the parts (call after the last :meth:`add_sequence`)."""
        if self._parts:
            self.arrays = {key: np.concatenate([p[key] for p in self._parts])
                           for key in self._parts[0]}
        return self

    def batch(self, idx: np.ndarray, window: int) -> MatchInput:
        """Items ``idx`` (B,) as a :class:`MatchInput` of W = ``window`` frames (older frames
        before a sequence start are empty), cropped to the batch's largest R and K."""
        a = self.arrays if self.arrays else self.finalize().arrays
        chain = [np.asarray(idx, np.int64)]
        for _ in range(window - 1):
            p = chain[-1]
            chain.append(np.where(p >= 0, a["prev"][np.maximum(p, 0)], -1))
        ids = np.stack(chain, 1)  # (B, W)
        ok = ids >= 0
        safe = np.maximum(ids, 0)
        r = max(int(a["prior_mask"][idx].sum(1).max(initial=0)), 1)
        k = int(np.max(np.nonzero(a["cand_mask"][safe].any((0, 1)))[0], initial=0)) + 1
        out = {}
        for key in ("prior_vec", "prior_aux", "prior_mask", "cand_vec", "cand_mask", "labels"):
            v = a[key][safe][:, :, : (r if key.startswith("prior") else k)]
            if key.endswith("mask"):
                v = v & ok.reshape(ok.shape + (1,) * (v.ndim - 2))
            out[key] = torch.from_numpy(np.ascontiguousarray(v))
        return MatchInput(**out)


def cluttered_scene(num_robots: int, clutter_rate: float = 1.0, max_detections: int = 16,
                    name: str | None = None, obstacles: int = 4,
                    camera: tuple[float, float] | None = None) -> SceneConfig:
    """The cluttered lab (``configs/scenarios/cluttered_lab.yaml``: 10 x 10 m, random boxes,
    120 deg camera to 6 m, or ``camera`` = (field of view deg, range m)) with ``num_robots``
    robots on tiled waypoint paths and Poisson(``clutter_rate``) false detections per frame
    and camera."""
    cam: dict = {"max_detections": max_detections, "clutter_rate": clutter_rate}
    if camera is not None:
        cam.update(fov_h_deg=float(camera[0]), max_range=float(camera[1]))
    return scene_from_dict({
        "name": name or f"cluttered-{num_robots}",
        "scenario": "cluttered_lab",
        "env": {"num_robots": num_robots, "world": {"random_obstacles": obstacles},
                "camera": cam},
        "trajectory": {"kind": "waypoints", "layout": "tiled"}})


def simulate_corpus(specs: Iterable[tuple], frames: int) -> list[Sequence]:
    """Roll out ``(num_robots, clutter_rate, seed)`` cluttered scenes of ``frames`` frames
    (a fourth item, (fov deg, range m), sets the camera; see :func:`cluttered_scene`)."""
    return [rollout(cluttered_scene(sp[0], sp[1], camera=sp[3] if len(sp) > 3 else None),
                    int(sp[2]), frames).sequence for sp in specs]
