"""Noisy odometry and range-bearing detection with ids of pedestrians (as in the paper) and static landmarks."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dynoslam_common.agent_ids import CLUTTER_ID_BASE, Association
from dynoslam_sim.hsfm import wrap_angle

__all__ = ['CLUTTER_ID_BASE', 'Association', 'Detections', 'Odometry', 'SensorConfig', 'Sensors']


@dataclass(frozen=True)
class SensorConfig:
    """Sensor model; defaults are the reference values (360 deg, 10 m, no misses, no clutter)."""

    speed_std: float = 0.05  # odometry sigma on v [m/s]
    angular_speed_std: float = 0.05  # odometry sigma on omega [rad/s]
    max_range: float = 10.0  # [m]
    field_of_view: float = 2.0 * math.pi  # full width [rad], centred on the robot's heading
    range_std: float = 0.05  # [m]
    bearing_std: float = 0.02  # [rad]
    miss_probability: float = 0.0
    clutter_rate: float = 0.0  # mean number of false detections per sweep (Poisson)
    association: Association = Association.IDS


@dataclass(frozen=True)
class Odometry:
    """Measured robot speed and turn rate over the last control interval."""

    speed: float
    angular_speed: float
    speed_std: float
    angular_speed_std: float


@dataclass(frozen=True)
class Detections:
    """One sweep of range-bearing detections in the robot frame."""

    ids: np.ndarray  # (K,) uint32
    ranges: np.ndarray  # (K,)
    bearings: np.ndarray  # (K,) wrapped to [-pi, pi)
    range_std: float
    bearing_std: float


class Sensors:
    """Draws odometry and detections from one seeded generator."""

    def __init__(
        self, config: SensorConfig, rng: np.random.Generator, landmark_rng: np.random.Generator | None = None
    ) -> None:
        self.config = config
        self._rng = rng
        self._landmark_rng = landmark_rng or np.random.default_rng()  # static landmarks: a stream of their own
        self._next_clutter_id = CLUTTER_ID_BASE

    def odometry(self, speed: float, angular_speed: float) -> Odometry:
        """The executed command plus Gaussian noise."""
        c = self.config
        return Odometry(
            speed + self._rng.normal(0.0, c.speed_std),
            angular_speed + self._rng.normal(0.0, c.angular_speed_std),
            c.speed_std,
            c.angular_speed_std,
        )

    def detect(
        self,
        robot_pose: tuple[float, float, float],
        positions: np.ndarray,
        ids: np.ndarray,
        landmarks: np.ndarray | None = None,
        landmark_ids: np.ndarray | None = None,
    ) -> Detections:
        """Detect pedestrians (then static landmarks, same model) within range and field of view (gated on the
        true values), add noise, then clutter. Landmarks draw from their own stream: pedestrian draws unchanged."""
        c = self.config
        ranges, bearings = self._measure(robot_pose, positions)
        seen = self._seen(ranges, bearings, self._rng)
        ids = ids[seen]
        ranges = ranges[seen] + self._rng.normal(0.0, c.range_std, seen.sum())
        bearings = bearings[seen] + self._rng.normal(0.0, c.bearing_std, seen.sum())
        if landmarks is not None and len(landmarks):
            static_ranges, static_bearings = self._measure(robot_pose, landmarks)
            static = self._seen(static_ranges, static_bearings, self._landmark_rng)
            ids = np.concatenate((ids, landmark_ids[static]))
            ranges = np.concatenate(
                (ranges, static_ranges[static] + self._landmark_rng.normal(0.0, c.range_std, static.sum()))
            )
            bearings = np.concatenate(
                (bearings, static_bearings[static] + self._landmark_rng.normal(0.0, c.bearing_std, static.sum()))
            )
        clutter = self._rng.poisson(c.clutter_rate) if c.clutter_rate > 0.0 else 0
        clutter_ids = np.arange(self._next_clutter_id, self._next_clutter_id + clutter)
        self._next_clutter_id += clutter
        ids = np.concatenate((ids, clutter_ids)).astype(np.uint32)
        return Detections(
            ids=ids if c.association is Association.IDS else np.zeros_like(ids),
            ranges=np.concatenate((ranges, self._rng.uniform(0.0, c.max_range, clutter))),
            bearings=wrap_angle(
                np.concatenate((bearings, self._rng.uniform(-0.5, 0.5, clutter) * min(c.field_of_view, 2 * math.pi)))
            ),
            range_std=c.range_std,
            bearing_std=c.bearing_std,
        )

    @staticmethod
    def _measure(robot_pose: tuple[float, float, float], positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True ranges and bearings (wrapped) of ``positions`` (K, 2) from the robot."""
        x, y, heading = robot_pose
        offset = positions - np.array([x, y])
        return np.hypot(offset[:, 0], offset[:, 1]), wrap_angle(np.arctan2(offset[:, 1], offset[:, 0]) - heading)

    def _seen(self, ranges: np.ndarray, bearings: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Within range and field of view, and not missed."""
        c = self.config
        seen = (ranges <= c.max_range) & (np.abs(bearings) <= 0.5 * c.field_of_view)
        return seen & (rng.random(len(ranges)) >= c.miss_probability)
