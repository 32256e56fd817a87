"""A recorded run: ``T`` frames of one episode or recording, with ground truth, stored as arrays.

The arrays are the primary representation (cheap to slice, save and batch); :meth:`Sequence.frame`
and :meth:`Sequence.truth` rebuild the env's :class:`~amber_env.MeasurementFrame` and
:class:`~amber_env.GroundTruth` for step ``t``, so a tracker reads a recording exactly as it
reads the simulator. Files are ``.npz`` written atomically (temporary file, then rename).

Array keys (shapes; N robots, T_ tags per robot, A anchors, M range slots, K detection slots):

* layout: ``anchor_positions`` (A, 3), ``tag_offsets`` (T_, 3); optional ``camera`` (2,): the
  camera's field of view (deg) and range (m), NaN where unknown (older files: taken from
  ``meta["env_config"]`` when recorded there)
* frames: ``step`` (T,), ``time`` (T,), ``range_tx`` / ``range_rx`` (M,), ``range_value`` /
  ``range_valid`` (T, M), ``bearing_vectors`` (T, N, K, 3), ``bearing_valid`` (T, N, K),
  ``bearing_measured`` (T, N), ``odom_velocity`` (T, N, 3), ``odom_yaw_rate`` (T, N),
  ``odom_valid`` (T, N)
* truth: ``gt_position`` (T, N, 3), ``gt_yaw``, ``gt_velocity``, ``gt_yaw_rate``,
  ``gt_tag_positions`` (T, N, T_, 3), ``gt_range_true`` / ``gt_range_nlos`` /
  ``gt_range_outlier`` / ``gt_range_error`` (T, M), ``gt_bearing_robot`` (T, N, K),
  ``gt_bearing_true`` (T, N, K, 3), ``gt_visible`` (T, N, N), ``gt_collisions`` (T, N)
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from amber_env.atomic import atomic_write
from amber_env.measurements import (
    BearingMeasurements,
    GroundTruth,
    MeasurementFrame,
    OdometryMeasurements,
    RangeMeasurements,
    SensorLayout,
)

__all__ = ["Sequence", "FRAME_KEYS", "TRUTH_KEYS"]

FRAME_KEYS = {  # array key -> (frame part, attribute)
    "range_value": ("ranges", "value"), "range_valid": ("ranges", "valid"),
    "bearing_vectors": ("bearings", "vectors"), "bearing_valid": ("bearings", "valid"),
    "bearing_measured": ("bearings", "measured"), "odom_velocity": ("odometry", "velocity"),
    "odom_yaw_rate": ("odometry", "yaw_rate"), "odom_valid": ("odometry", "valid"),
}
TRUTH_KEYS = ("position", "yaw", "velocity", "yaw_rate", "tag_positions", "range_true",
              "range_nlos", "range_outlier", "range_error", "bearing_robot", "bearing_true",
              "visible", "collisions")


@dataclass
class Sequence:
    """Arrays of one run plus a name and JSON-able metadata (scene, seed, source, ...)."""

    name: str
    arrays: dict[str, np.ndarray]
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._check()
        a = self.arrays
        self.layout = SensorLayout(int(a["gt_position"].shape[1]), int(a["tag_offsets"].shape[0]),
                                   a["anchor_positions"], a["tag_offsets"], *self._camera())

    def _camera(self) -> tuple[float | None, float | None]:
        """(field of view in deg, range in m) of the robots' camera, from the ``camera``
        array or else ``meta["env_config"]``; None where not recorded (real recordings)."""
        if "camera" in self.arrays:
            fov, rng = (float(x) for x in self.arrays["camera"])
            return (fov if np.isfinite(fov) else None), (rng if np.isfinite(rng) else None)
        env = self.meta.get("env_config")
        cam = env.get("camera") if isinstance(env, dict) else None
        if not isinstance(cam, dict) or not cam.get("enabled", False):
            return None, None
        return float(cam["fov_h_deg"]), float(cam["max_range"])

    # ---- construction ------------------------------------------------------------------
    @staticmethod
    def from_frames(name: str, frames: Iterable[MeasurementFrame], truths: Iterable[GroundTruth],
                    meta: dict[str, Any] | None = None) -> Sequence:
        """Stack frames and their ground truth (same length, same layout) into a sequence."""
        frames, truths = list(frames), list(truths)
        if not frames or len(frames) != len(truths):
            raise ValueError(f"need the same non-zero number of frames and truths, got "
                             f"{len(frames)} and {len(truths)}")
        lay = frames[0].layout
        arrays: dict[str, np.ndarray] = {
            "anchor_positions": np.asarray(lay.anchor_positions, float).reshape(-1, 3),
            "tag_offsets": np.asarray(lay.tag_offsets, float).reshape(-1, 3),
            "step": np.array([f.step for f in frames], np.int64),
            "time": np.array([f.time for f in frames], float),
            "range_tx": np.asarray(frames[0].ranges.tx, np.int64),
            "range_rx": np.asarray(frames[0].ranges.rx, np.int64),
            "camera": np.array([np.nan if x is None else x
                                for x in (lay.camera_fov_deg, lay.camera_range)], float),
        }
        for key, (part, attr) in FRAME_KEYS.items():
            arrays[key] = np.stack([getattr(getattr(f, part), attr) for f in frames])
        for attr in TRUTH_KEYS:
            arrays[f"gt_{attr}"] = np.stack([getattr(g, attr) for g in truths])
        return Sequence(name, arrays, dict(meta or {}))

    # ---- access -------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.arrays["time"].shape[0])

    @property
    def num_robots(self) -> int:
        return self.layout.num_robots

    def frame(self, t: int) -> MeasurementFrame:
        a = self.arrays
        return MeasurementFrame(
            int(a["step"][t]), float(a["time"][t]), self.layout,
            RangeMeasurements(a["range_tx"], a["range_rx"], a["range_value"][t],
                              a["range_valid"][t]),
            BearingMeasurements(a["bearing_vectors"][t], a["bearing_valid"][t],
                                a["bearing_measured"][t]),
            OdometryMeasurements(a["odom_velocity"][t], a["odom_yaw_rate"][t],
                                 a["odom_valid"][t]))

    def truth(self, t: int) -> GroundTruth:
        a = self.arrays
        return GroundTruth(int(a["step"][t]), float(a["time"][t]),
                           *(a[f"gt_{k}"][t] for k in TRUTH_KEYS))

    def frames(self) -> list[MeasurementFrame]:
        return [self.frame(t) for t in range(len(self))]

    def truths(self) -> list[GroundTruth]:
        return [self.truth(t) for t in range(len(self))]

    def slice(self, start: int, stop: int | None = None, name: str | None = None) -> Sequence:
        """Frames ``start:stop`` (e.g. a fine-tuning part and a test part of one recording)."""
        per_frame = self._per_frame_keys()
        arrays = {k: (v[start:stop] if k in per_frame else v) for k, v in self.arrays.items()}
        meta = {**self.meta, "slice": [start, stop if stop is not None else len(self)]}
        return Sequence(name or f"{self.name}[{start}:{stop}]", arrays, meta)

    # ---- files -----------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> Path:
        """Write ``path`` (``.npz``) atomically; no half-written file survives a crash."""
        payload: dict[str, Any] = {"__name__": np.array(self.name),
                                   "__meta__": np.array(json.dumps(self.meta)), **self.arrays}

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as fh:  # a handle: np.savez would append ".npz" to a name
                np.savez_compressed(fh, **payload)
        return atomic_write(path, write)

    @staticmethod
    def load(path: str | os.PathLike) -> Sequence:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files if not k.startswith("__")}
            name, meta = str(z["__name__"]), json.loads(str(z["__meta__"]))
        return Sequence(name, arrays, meta)

    # ---- validation ------------------------------------------------------------------------
    def _per_frame_keys(self) -> set[str]:
        return {"step", "time", *FRAME_KEYS, *(f"gt_{k}" for k in TRUTH_KEYS)}

    def _check(self) -> None:
        a = self.arrays
        needed = {"anchor_positions", "tag_offsets", "range_tx", "range_rx"}
        missing = sorted((needed | self._per_frame_keys()) - set(a))
        if missing:
            raise ValueError(f"Sequence '{self.name}' lacks arrays {missing}")
        t, n = a["time"].shape[0], a["gt_position"].shape[1]
        m, k = a["range_tx"].shape[0], a["bearing_valid"].shape[-1]
        tags = a["tag_offsets"].shape[0]
        expect = {"range_value": (t, m), "range_valid": (t, m), "range_rx": (m,),
                  "bearing_vectors": (t, n, k, 3), "bearing_measured": (t, n),
                  "odom_velocity": (t, n, 3), "odom_yaw_rate": (t, n), "odom_valid": (t, n),
                  "gt_position": (t, n, 3), "gt_yaw": (t, n), "gt_tag_positions": (t, n, tags, 3),
                  "gt_range_true": (t, m), "gt_bearing_robot": (t, n, k), "gt_visible": (t, n, n)}
        if "camera" in a:
            expect["camera"] = (2,)
        for key, shape in expect.items():
            if a[key].shape != shape:
                raise ValueError(f"Sequence '{self.name}': array {key} has shape {a[key].shape}, "
                                 f"expected {shape}")
        for key in ("range_value", "bearing_vectors", "odom_velocity", "gt_position"):
            if not np.isfinite(a[key]).all():
                raise ValueError(f"Sequence '{self.name}': array {key} holds NaN or inf; "
                                 f"store 0 and mark the entry invalid")
