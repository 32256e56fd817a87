"""The sensing contract: what a tracker may read (:class:`MeasurementFrame`) and what only
training and scoring may read (:class:`GroundTruth`).

Conventions
-----------
* World/map frame W: x, y on the floor, z up, metres. Robot body frame B_i: origin at the robot
  centre at its altitude, x forward, z up. A pose is (x, y, z, yaw); roll and pitch are zero.
* Sensor ids are stable within an episode: anchors are ``0 .. A-1``, then robot ``i``'s tag ``k``
  is ``A + i * T + k`` (:class:`SensorLayout` maps ids to owners and offsets). Real radios report
  exactly such ids; cameras report no identity at all.
* Fixed-size arrays with validity masks: a frame always has the same shapes within an episode,
  whatever was measured. Invalid entries hold 0 (never NaN).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SensorLayout", "RangeMeasurements", "BearingMeasurements",
           "OdometryMeasurements", "MeasurementFrame", "GroundTruth"]


@dataclass(frozen=True)
class SensorLayout:
    """Static calibration of one episode, known to every robot.

    Attributes:
        num_robots: N.
        tags_per_robot: T.
        anchor_positions: (A, 3) anchor antenna positions in W.
        tag_offsets: (T, 3) tag antenna offsets in the body frame (the same for every robot).
        sensor_owner: (A + N*T,) int, robot index owning the sensor, -1 for anchors.
        sensor_slot: (A + N*T,) int, anchor index or tag index on its robot.
        camera_fov_deg: horizontal field of view of every robot's camera (degrees, centred on
            the body x-axis), or None where unknown (recordings; no camera).
        camera_range: the camera's detection range in m, or None where unknown.

    The camera fields are calibration a tracker may use: a robot inside the field of view
    and range that is not detected is evidence too (occlusion and misses aside).
    """

    num_robots: int
    tags_per_robot: int
    anchor_positions: np.ndarray
    tag_offsets: np.ndarray
    camera_fov_deg: float | None = None
    camera_range: float | None = None

    @property
    def num_anchors(self) -> int:
        return int(self.anchor_positions.shape[0])

    @property
    def num_sensors(self) -> int:
        return self.num_anchors + self.num_robots * self.tags_per_robot

    def tag_id(self, robot: int | np.ndarray, tag: int | np.ndarray) -> np.ndarray:
        return self.num_anchors + np.asarray(robot) * self.tags_per_robot + np.asarray(tag)

    @property
    def sensor_owner(self) -> np.ndarray:
        tags = np.repeat(np.arange(self.num_robots), self.tags_per_robot)
        return np.concatenate([np.full(self.num_anchors, -1), tags]).astype(np.int64)

    @property
    def sensor_slot(self) -> np.ndarray:
        tags = np.tile(np.arange(self.tags_per_robot), self.num_robots)
        return np.concatenate([np.arange(self.num_anchors), tags]).astype(np.int64)


@dataclass(frozen=True)
class RangeMeasurements:
    """UWB two-way ranges, one slot per candidate sensor pair (fixed order in an episode).

    Attributes:
        tx: (M,) int sensor id of the initiator (a tag).
        rx: (M,) int sensor id of the responder (a tag of another robot, or an anchor).
        value: (M,) float measured range in m (0 where not valid).
        valid: (M,) bool, a range was received this step.
    """

    tx: np.ndarray
    rx: np.ndarray
    value: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True)
class BearingMeasurements:
    """Anonymous camera detections, shuffled, padded to ``K = max_detections``.

    Attributes:
        vectors: (N, K, 3) unit bearing vectors in the observer's body frame (0 where invalid).
        valid: (N, K) bool.
        measured: (N,) bool, the observer's camera produced a frame this step.
    """

    vectors: np.ndarray
    valid: np.ndarray
    measured: np.ndarray


@dataclass(frozen=True)
class OdometryMeasurements:
    """Body-frame velocity (N, 3) in m/s and yaw rate (N,) in rad/s, both noisy; ``valid`` (N,)
    bool says which robots report odometry (recordings without odometry have none; 0 there)."""

    velocity: np.ndarray
    yaw_rate: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True)
class MeasurementFrame:
    """Everything the robots sensed in one control step; the only input of a tracker."""

    step: int
    time: float
    layout: SensorLayout
    ranges: RangeMeasurements
    bearings: BearingMeasurements
    odometry: OdometryMeasurements

    @property
    def range_is_anchor(self) -> np.ndarray:
        """(M,) bool, the range is tag-to-anchor (else tag-to-tag between two robots)."""
        return self.ranges.rx < self.layout.num_anchors


@dataclass(frozen=True)
class GroundTruth:
    """The simulator's truth matching a :class:`MeasurementFrame` (same step and time).

    Attributes:
        position: (N, 3) robot centres in W.
        yaw: (N,) radians, wrapped to [-pi, pi).
        velocity: (N, 3) world-frame velocity.
        yaw_rate: (N,).
        tag_positions: (N, T, 3) tag antennas in W.
        range_true: (M,) true antenna distance of each range slot.
        range_nlos: (M,) bool, the straight line crosses an obstacle.
        range_outlier: (M,) bool, the valid value is a wild outlier.
        range_error: (M,) measured minus true (0 where invalid).
        bearing_robot: (N, K) int, the robot each detection shows; -1 clutter, -2 padding.
        bearing_true: (N, K, 3) noise-free bearing of a true detection (0 otherwise).
        visible: (N, N) bool, robot j is in i's field of view, range, and unoccluded.
        collisions: (N,) int, contacts this step (robots, walls, obstacles).
    """

    step: int
    time: float
    position: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    yaw_rate: np.ndarray
    tag_positions: np.ndarray
    range_true: np.ndarray
    range_nlos: np.ndarray
    range_outlier: np.ndarray
    range_error: np.ndarray
    bearing_robot: np.ndarray
    bearing_true: np.ndarray
    visible: np.ndarray
    collisions: np.ndarray
