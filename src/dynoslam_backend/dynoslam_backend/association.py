"""Data association for detections without ids: gated Mahalanobis nearest neighbour, globally optimal per sweep.

Each sweep's detections are put in the map frame at the robot's predicted pose and matched to the tracks
(static landmarks and pedestrians) by the assignment that minimises the sum of squared Mahalanobis distances
of the innovations (``scipy.optimize.linear_sum_assignment``); pairs beyond the chi-square gate stay
unmatched. Each track runs its own Kalman filter in the map frame (constant velocity with white-noise
acceleration for a pedestrian, a fixed point for a landmark), so the association needs no graph internals;
the graph then sees ids as it would from the sensor:

- birth: an unmatched detection starts a tentative track (velocity unknown, ``initial_speed_std``);
- confirmation: ``confirm_hits`` detections before ``tentative_misses`` misses, else it dies (clutter);
- death: a confirmed pedestrian missed ``max_missed`` sweeps in a row is dropped;
- static: beside its moving filter every track runs a static one (a fixed point); a confirmed track whose
  static filter explains its last ``static_steps`` detections (mean normalised innovation squared below
  ``static_nis``, 2 expected for a point that does not move) and whose filtered speed is below ``static_speed``
  is a static landmark from then on. The test on the velocity alone is too noisy: a post 8 m away is seen
  with 0.16 m of lateral noise, and the moving filter's speed sigma stays near 0.3 m/s; a pedestrian at
    0.8 m/s or more drifts tens of sigmas from a fixed point in 1 s. A static track's detections carry a landmark
  id from then on (``landmark_id_base`` + k: a static Point2 in the graph), and its earlier detections (within
  the graph's window) are handed over with it, so the landmark is anchored
  where it was first seen, up to ``history_steps`` back (a map started 1 s late inherits the heading drift of
  that second, 0.1 m at 8 m: robot RMSE 0.027 m instead of 0.020 m over seeds 1-5).
  Those detections were also used by the track's pedestrian variables: counted twice, mildly (the pedestrian
  chain constrains the robot little). A landmark is never dropped (it is the map);
- moving: a track whose detections show a velocity (the weighted least-squares line through its last
  ``static_steps`` map-frame detections has a velocity whose chi-square exceeds ``moving_velocity_chi2``,
  p = 1e-5) is a pedestrian (``moving``), never a landmark; until then it is undecided and not reported as
  one. This replaced a test on the static filter's mean NIS (above 6 over 2 or more detections), which
  declared 5 of the about 240 posts of seeds 6000-6029 moving, for good (a post at 8 m is seen with 0.16 m
  of lateral noise; a mean of two chi-square(2) draws exceeds 6 with 1.7 % probability, and it was drawn
  every sweep): each such post was a false pedestrian for the rest of its episode (MOTA -0.11 on seed 6015).
  With the line test no post moved on those seeds (MOTA 0.870 -> 0.882; p = 1e-3 moved 11, the detections'
  errors are correlated through the robot's pose). Pedestrians start from rest in the simulator: the
  remaining misses are the sweeps before one has visibly moved (median 7 sweeps, 0.3 m at 2 m range).

Pedestrian tracks get ids from ``track_id_base`` (``dynoslam_common.agent_ids.TRACK_ID_BASE``), never reused,
so they cannot be mistaken for the simulator's true ids.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.optimize import linear_sum_assignment

from dynoslam_backend.factors import CHI2_2DOF_999, odometry_covariance, odometry_increment
from dynoslam_backend.inputs import DetectionsInput, OdometryInput
from dynoslam_backend.slam import map_frame_covariance
from dynoslam_common.agent_ids import LANDMARK_ID_BASE, TRACK_ID_BASE

_INFEASIBLE = 1e9


@dataclass(frozen=True)
class AssociationConfig:
    """Gating, track management and the static test (defaults tuned on the reference scenario)."""

    gate: float = CHI2_2DOF_999  # squared Mahalanobis distance of an acceptable innovation
    acceleration_density: float = 1.0  # [m^2/s^3] white-noise acceleration of a pedestrian track
    initial_speed_std: float = 1.5  # [m/s] velocity sigma of a new track
    confirm_hits: int = 2  # detections that confirm a tentative track
    tentative_misses: int = 1  # misses that end a tentative track
    max_missed: int = 5  # consecutive misses that end a confirmed pedestrian track
    static_steps: int = 10  # detections (1 s at 10 Hz) the static hypothesis is tested over (<= the graph window)
    static_nis: float = 3.0  # mean normalised innovation squared of the static filter below which it is static
    static_speed: float = 0.3  # [m/s] and the moving filter's speed below this
    history_steps: int = 19  # detections a track keeps for its landmark (< the graph's 20-step window)
    moving_nis: float = math.inf  # mean static NIS (over confirm_hits or more) above which a track moves (off)
    moving_velocity_chi2: float = 23.03  # chi-square (2 dof, p = 1e-5) of the fitted velocity above which it moves
    moving_fit_points: int = 3  # detections the velocity fit needs
    track_id_base: int = TRACK_ID_BASE
    landmark_id_base: int = LANDMARK_ID_BASE
    sensor_range: float | None = None
    """[m] The sensor's range, with ``sensor_field_of_view``: a landmark inside it (by ``view_margin``) and not
    detected for ``landmark_misses`` sweeps in a row is removed (the ``deaths`` of that sweep). None: unknown,
    every landmark is kept. Why: a pedestrian standing still for the static test's second is promoted like a
    post and, once it walks off, stays on the map as a phantom post a planner keeps clear of (measured, closed
    loop without ids, seeds 6059 and 6063: a phantom 3.8 m from every post each, the robot timed out). The
    simulated sensor has no occlusion; behind a crowd for 10 sweeps a real post would go too, and come back as a
    new landmark after its next 10 detections."""
    sensor_field_of_view: float = 2.0 * math.pi  # [rad] full width, centred on the robot's heading
    landmark_misses: int = 10  # in view, undetected: a real post at the degraded sensor's 30 % misses: 0.3^10
    view_margin: float = 0.5  # [m] inside the range to count as in view
    view_margin_angle: float = 0.1  # [rad] inside the field of view's edges to count as in view


class TrackKind(enum.Enum):
    """Where a track is in its life."""

    TENTATIVE = 'tentative'
    CONFIRMED = 'confirmed'
    STATIC = 'static'


@dataclass
class AssociatedTrack:
    """One track's filter, map frame."""

    id: int
    kind: TrackKind
    mean: np.ndarray  # (4,) x, y [m], vx, vy [m/s] (a static track keeps v = 0)
    covariance: np.ndarray  # (4, 4)
    hits: int = 1
    misses: int = 0  # consecutive
    static_mean: np.ndarray = field(default_factory=lambda: np.zeros(2))  # the static hypothesis's filter
    static_covariance: np.ndarray = field(default_factory=lambda: np.eye(2))
    static_nis: list[float] = field(default_factory=list)  # its last normalised innovations squared
    moved: bool = False  # the static hypothesis was rejected once
    history: list[tuple[int, float, float, float, float]] = field(default_factory=list)
    """The last ``history_steps`` detections: (sweep, range, bearing, range sigma, bearing sigma)."""
    points: list[tuple[float, np.ndarray, np.ndarray]] = field(default_factory=list)
    """The last ``static_steps`` detections in the map frame: (time [s], point (2,), its covariance (2, 2))."""

    @property
    def position(self) -> np.ndarray:
        return self.mean[:2]


@dataclass(frozen=True)
class SweepAssociation:
    """The ids of one sweep and what changed."""

    detections: DetectionsInput  # the finite detections with the ids given
    births: list[int] = field(default_factory=list)
    deaths: list[int] = field(default_factory=list)
    promoted: dict[int, int] = field(default_factory=dict)  # pedestrian track id -> its landmark id
    landmark_history: dict[int, list[tuple[int, float, float, float, float]]] = field(default_factory=dict)
    """New landmark id -> its earlier detections (sweep, range, bearing, range sigma, bearing sigma)."""
    kept: np.ndarray | None = None  # (K,) indices of the input detections that ``detections`` holds (finite ones)


def detection_points(
    detections: DetectionsInput, pose: np.ndarray, pose_covariance: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(K, 2) map-frame points and (K, 2, 2) covariances: the range-bearing noise rotated into the map, plus the
    robot's position uncertainty and its heading's lever arm (first order)."""
    x, y, theta = pose
    angles = theta + detections.bearings
    cos, sin = np.cos(angles), np.sin(angles)
    points = np.stack((x + detections.ranges * cos, y + detections.ranges * sin), axis=1)
    radial, tangent = np.stack((cos, sin), axis=1), np.stack((-sin, cos), axis=1)
    lateral_var = (detections.ranges * detections.bearing_stds) ** 2 + detections.ranges**2 * pose_covariance[2, 2]
    covariances = (detections.range_stds**2)[:, None, None] * radial[:, :, None] * radial[:, None, :] + lateral_var[
        :, None, None
    ] * tangent[:, :, None] * tangent[:, None, :]
    rotation = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    covariances += rotation @ pose_covariance[:2, :2] @ rotation.T
    return points, covariances


class Associator:
    """Gives every detection of a sweep the id of its track (see the module's docstring)."""

    def __init__(self, config: AssociationConfig = AssociationConfig()) -> None:
        self.config = config
        self.tracks: dict[int, AssociatedTrack] = {}
        self._next_track = config.track_id_base
        self._next_landmark = config.landmark_id_base
        self.sweep = -1  # index of the last sweep associated (the graph's step when every sweep is a step)
        self.time = 0.0  # [s] since the first sweep (the sum of the dt given)
        self.last: SweepAssociation | None = None  # what the last sweep's association gave (for its scoring)

    @property
    def confirmed(self) -> set[int]:
        """Ids of the confirmed pedestrian tracks."""
        return {i for i, t in self.tracks.items() if t.kind is TrackKind.CONFIRMED}

    @property
    def moving(self) -> set[int]:
        """Ids of the confirmed tracks known to move: the pedestrians to report."""
        return {i for i, t in self.tracks.items() if t.kind is TrackKind.CONFIRMED and t.moved}

    @property
    def landmarks(self) -> set[int]:
        """Ids of the static landmarks."""
        return {i for i, t in self.tracks.items() if t.kind is TrackKind.STATIC}

    def associate(
        self, detections: DetectionsInput, pose: np.ndarray, pose_covariance: np.ndarray, dt: float
    ) -> SweepAssociation:
        """Predict the tracks by ``dt``, match the sweep at the robot's (predicted) ``pose`` with its tangent
        covariance (x, y robot frame, theta), update, manage births, deaths and static tracks."""
        finite = np.isfinite(detections.ranges) & np.isfinite(detections.bearings) & (detections.ranges >= 0)
        finite &= np.isfinite(detections.range_stds) & np.isfinite(detections.bearing_stds)
        detections = detections.subset(finite)
        self.sweep += 1
        self.time += max(dt, 0.0)
        for track in self.tracks.values():
            self._predict(track, dt)
        points, noises = detection_points(detections, np.asarray(pose, dtype=float), np.asarray(pose_covariance))
        tracks = list(self.tracks.values())
        pairs = self._assign(tracks, points, noises)
        ids = np.zeros(len(points), dtype=np.int64)
        matched = set()
        for row, column in pairs:
            track = tracks[row]
            self._update(track, points[column], noises[column])
            track.history = [*track.history[-(self.config.history_steps - 1) :], self._row(detections, column)]
            matched.add(track.id)
            ids[column] = track.id
        deaths = self._miss([t for t in tracks if t.id not in matched], np.asarray(pose, dtype=float))
        births = []
        for column in np.flatnonzero(ids == 0):
            track = self._birth(points[column], noises[column])
            track.history = [self._row(detections, column)]
            ids[column] = track.id
            births.append(track.id)
        promoted, history = self._promote()
        for old, new in promoted.items():
            ids[ids == old] = new
        labelled = DetectionsInput(
            ids, detections.ranges, detections.bearings, detections.range_stds, detections.bearing_stds
        )
        self.last = SweepAssociation(labelled, births, deaths, promoted, history, np.flatnonzero(finite))
        return self.last

    def _row(self, detections: DetectionsInput, column: int) -> tuple[int, float, float, float, float]:
        return (
            self.sweep,
            float(detections.ranges[column]),
            float(detections.bearings[column]),
            float(detections.range_stds[column]),
            float(detections.bearing_stds[column]),
        )

    def _assign(self, tracks: list[AssociatedTrack], points: np.ndarray, noises: np.ndarray) -> list[tuple[int, int]]:
        """The gated assignment minimising the summed squared Mahalanobis distances."""
        if not tracks or not len(points):
            return []
        means = np.array([t.position for t in tracks])
        covariances = np.array([t.covariance[:2, :2] for t in tracks])
        innovation = points[None, :, :] - means[:, None, :]  # (T, K, 2)
        total = covariances[:, None] + noises[None, :]  # (T, K, 2, 2)
        distances = np.einsum('tki,tkij,tkj->tk', innovation, np.linalg.inv(total), innovation)
        cost = np.where(distances < self.config.gate, distances, _INFEASIBLE)
        rows, columns = linear_sum_assignment(cost)
        return [(r, c) for r, c in zip(rows, columns, strict=True) if cost[r, c] < self.config.gate]

    def _predict(self, track: AssociatedTrack, dt: float) -> None:
        if track.kind is TrackKind.STATIC or dt <= 0:
            return
        transition = np.eye(4)
        transition[0, 2] = transition[1, 3] = dt
        q = self.config.acceleration_density
        block = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        noise = np.kron(block, np.eye(2))
        track.mean = transition @ track.mean
        track.covariance = transition @ track.covariance @ transition.T + noise

    def _update(self, track: AssociatedTrack, point: np.ndarray, noise: np.ndarray) -> None:
        """Kalman update on the position (a static track: position only, its velocity stays 0)."""
        size = 2 if track.kind is TrackKind.STATIC else 4
        covariance = track.covariance[:size, :size]
        gain = covariance[:, :2] @ np.linalg.inv(covariance[:2, :2] + noise)
        track.mean[:size] = track.mean[:size] + gain @ (point - track.mean[:2])
        joseph = np.eye(size) - gain @ np.eye(2, size)
        track.covariance[:size, :size] = joseph @ covariance @ joseph.T + gain @ noise @ gain.T
        track.hits += 1
        track.misses = 0
        if track.kind is TrackKind.TENTATIVE and track.hits >= self.config.confirm_hits:
            track.kind = TrackKind.CONFIRMED
        if track.kind is not TrackKind.STATIC and not track.moved:
            # The static hypothesis and the moving test decide whether a track is a post; once it has moved it
            # never is (``moved`` is never reset), so a moved track skips both. Measured (in-process closed loop
            # without ids, seeds 6000, 6001, 6004, cProfile): the association took 18 ms per sweep, 62 % of it
            # the velocity fit of pedestrians long known to move.
            track.points = [*track.points[-(self.config.static_steps - 1) :], (self.time, point.copy(), noise.copy())]
            self._update_static_hypothesis(track, point, noise)
            c = self.config
            if len(track.points) >= c.moving_fit_points:
                track.moved |= velocity_statistic(track.points) > c.moving_velocity_chi2

    def _update_static_hypothesis(self, track: AssociatedTrack, point: np.ndarray, noise: np.ndarray) -> None:
        innovation = point - track.static_mean
        total = track.static_covariance + noise
        track.static_nis = [
            *track.static_nis[-(self.config.static_steps - 1) :],
            float(innovation @ np.linalg.solve(total, innovation)),
        ]
        recent = track.static_nis
        track.moved |= len(recent) >= self.config.confirm_hits and float(np.mean(recent)) > self.config.moving_nis
        gain = track.static_covariance @ np.linalg.inv(total)
        track.static_mean = track.static_mean + gain @ innovation
        track.static_covariance = (np.eye(2) - gain) @ track.static_covariance

    def _is_static(self, track: AssociatedTrack) -> bool:
        c = self.config
        return (
            track.kind is TrackKind.CONFIRMED
            and not track.moved
            and len(track.static_nis) >= c.static_steps
            and float(np.mean(track.static_nis)) < c.static_nis
            and float(np.hypot(*track.mean[2:])) < c.static_speed
        )

    def _miss(self, missed: list[AssociatedTrack], pose: np.ndarray) -> list[int]:
        """Count the misses; end the tracks (and the landmarks seen missing: ``sensor_range``) at their limit."""
        c = self.config
        deaths = []
        for track in missed:
            if track.kind is TrackKind.STATIC and not self._in_view(track.position, pose):
                continue  # out of view: a landmark's miss says nothing (its count goes on when it is back)
            track.misses += 1
            limit = {TrackKind.TENTATIVE: c.tentative_misses, TrackKind.CONFIRMED: c.max_missed,
                     TrackKind.STATIC: c.landmark_misses}
            if track.misses >= limit[track.kind]:
                del self.tracks[track.id]
                deaths.append(track.id)
        return deaths

    def _in_view(self, point: np.ndarray, pose: np.ndarray) -> bool:
        """Whether the sensor at ``pose`` (x, y, theta) would see ``point`` (map frame), well inside its range and
        field of view; never when the range is unknown."""
        c = self.config
        if c.sensor_range is None:
            return False
        offset = point - pose[:2]
        bearing = math.remainder(math.atan2(offset[1], offset[0]) - pose[2], 2.0 * math.pi)
        inside = abs(bearing) <= 0.5 * c.sensor_field_of_view - c.view_margin_angle
        inside |= c.sensor_field_of_view >= 2.0 * math.pi
        return bool(np.hypot(*offset) <= c.sensor_range - c.view_margin and inside)

    def _birth(self, point: np.ndarray, noise: np.ndarray) -> AssociatedTrack:
        covariance = np.zeros((4, 4))
        covariance[:2, :2] = noise
        covariance[2:, 2:] = np.eye(2) * self.config.initial_speed_std**2
        track = AssociatedTrack(
            self._next_track,
            TrackKind.TENTATIVE,
            np.r_[point, 0.0, 0.0],
            covariance,
            static_mean=point.copy(),
            static_covariance=noise.copy(),
            points=[(self.time, point.copy(), noise.copy())],
        )
        self._next_track += 1
        self.tracks[track.id] = track
        return track

    def _promote(self) -> tuple[dict[int, int], dict[int, list[tuple[int, float, float, float, float]]]]:
        """Tracks the static hypothesis explains become static landmarks with a landmark id (and their history
        before this sweep)."""
        promoted, history = {}, {}
        for track in [t for t in self.tracks.values() if self._is_static(t)]:
            del self.tracks[track.id]
            covariance = np.zeros((4, 4))
            covariance[:2, :2] = track.static_covariance
            landmark = AssociatedTrack(
                self._next_landmark, TrackKind.STATIC, np.r_[track.static_mean, 0.0, 0.0], covariance, track.hits
            )
            self._next_landmark += 1
            self.tracks[landmark.id] = landmark
            promoted[track.id] = landmark.id
            history[landmark.id] = [row for row in track.history if row[0] < self.sweep]
        return promoted, history




def velocity_statistic(points: list[tuple[float, np.ndarray, np.ndarray]]) -> float:
    """Squared Mahalanobis norm of the velocity of the weighted least-squares line p0 + v t through map-frame
    ``points`` (time [s], point, covariance): chi-square with 2 dof for a point that does not move.

    The moving decision's test. The mean static NIS reacts late to a pedestrian starting from rest (the
    static filter's mean follows it, and the early, small innovations dilute the mean): measured on seeds
    6000-6009 it decided after 8 detections (median; 0.3 m walked), and the undecided, unreported pedestrians
    were 86 % of the misses. A line through the same detections tests the one thing that tells a pedestrian
    from a post, with 2 dof instead of 2 per detection.
    """
    times = np.array([t for t, _, _ in points])
    times -= times.mean()
    normal, right = np.zeros((4, 4)), np.zeros(4)
    for tau, (_, point, covariance) in zip(times, points, strict=True):
        weight = np.linalg.inv(covariance)
        design = np.hstack((np.eye(2), tau * np.eye(2)))  # (2, 4): p0, v
        normal += design.T @ weight @ design
        right += design.T @ weight @ point
    try:
        covariance = np.linalg.inv(normal)
    except np.linalg.LinAlgError:  # every detection at one time: no velocity
        return 0.0
    velocity = (covariance @ right)[2:]
    return float(velocity @ np.linalg.solve(covariance[2:, 2:], velocity))


def predict_pose(
    pose: np.ndarray, covariance: np.ndarray, odometry: OdometryInput | None, dt: float, lateral_std: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """The robot pose at the next sweep from the last estimate and the odometry, where the sweep's detections are
    put for the association, and its map-frame covariance (x, y, yaw) propagated to first order:
    F covariance F^T + G Q G^T, with F the composition's Jacobian in the previous pose (the heading's error swings
    the increment), Q the increment's noise in its own frame (``factors.odometry_covariance``, ``lateral_std`` as
    the graph's odometry factor has it) taken to the map frame at the new heading (``slam.map_frame_covariance``).

    Before, the twist's variances were added to the map-frame diagonal as they are: right only while the robot
    heads along the map's x axis (heading north, its speed noise landed across its path), and without the
    heading's share."""
    if odometry is None:
        return np.asarray(pose, dtype=float), np.asarray(covariance, dtype=float)
    increment = odometry_increment(odometry, dt)
    moved = gtsam.Pose2(*pose).compose(increment)
    cos, sin = math.cos(pose[2]), math.sin(pose[2])
    previous = np.eye(3)
    previous[0, 2] = -sin * increment.x() - cos * increment.y()
    previous[1, 2] = cos * increment.x() - sin * increment.y()
    predicted = np.array([moved.x(), moved.y(), moved.theta()])
    noise = map_frame_covariance(predicted, odometry_covariance(odometry, dt, lateral_std))
    grown = previous @ np.asarray(covariance, dtype=float) @ previous.T + noise
    return predicted, 0.5 * (grown + grown.T)
