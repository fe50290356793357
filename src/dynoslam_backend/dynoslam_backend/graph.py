"""Building the dynamic factor graph step by step: robot poses, pedestrian tracks and their motion priors.

The same builder feeds the online smoother (:mod:`dynoslam_backend.slam`) and the windowed batch solve
(:mod:`dynoslam_backend.windowed`), so both protocols optimise exactly the same graph.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import gtsam
import numpy as np

from dynoslam_backend import factors, landmarks
from dynoslam_backend.inputs import DetectionsInput, OdometryInput
from dynoslam_backend.keys import position_key, robot_key, velocity_key
from dynoslam_common.agent_ids import CLUTTER_ID_BASE, LANDMARK_ID_BASE
from dynoslam_common.forecasts import CVM_ACCELERATION_DENSITY

PRIOR_GATE = factors.CHI2_2DOF_999  # the recommended ``BackendConfig.prior_gate``


class MotionPrior(enum.Enum):
    """Kinematic prior on pedestrian motion."""

    NONE = 'none'  # L_kin = 0: positions only from detections
    CVM = 'cvm'  # constant velocity: velocity nodes with a white-noise acceleration
    LEARNED = 'learned'  # predicted velocity mean and covariance per pedestrian and step


class LearnedPriorSteps(enum.Enum):
    """The steps of a track a learned prior is applied at (``BackendConfig.learned_prior_steps``)."""

    ALL = 'all'  # every step the predictor forecast
    UNDETECTED = 'undetected'  # only where the pedestrian is not detected; detected steps get constant velocity


@dataclass(frozen=True)
class VelocityPrior:
    """A predicted velocity for the interval ending at the current step (world frame).

    ``baseline`` is the constant-velocity prediction from the same estimates the forecast started from:
    the graph applies the difference mean - baseline as a correction to constant velocity (a second
    difference of the positions), so the estimates are never fed back as measurements.
    """

    mean: np.ndarray  # (2,) [m/s]
    covariance: np.ndarray  # (2, 2) [(m/s)^2]
    baseline: np.ndarray | None = None  # (2,) [m/s]; None: the mean is a plain displacement prior


@dataclass(frozen=True)
class BackendConfig:
    """Graph and solver settings (defaults tuned on the reference scenario, see README)."""

    window_steps: int = 20  # sliding window (2 s at 10 Hz); the online smoother keeps W to W + rebuild_period
    rebuild_period: int = 20  # online: steps between two rebuilds of the smoother over the newest W steps
    motion_prior: MotionPrior = MotionPrior.CVM
    acceleration_std: float = 1.5
    """CVM prior's white-noise acceleration [m/s^2]: v_i - v_{i-1} ~ N(0, (acceleration_std dt)^2 I).

    Checked against HSFM's own motion (true trajectories of training seeds 0-199, 115k steps): the
    interval-mean velocities change by 0.123 m/s rms per axis and 0.1 s step, i.e. 1.23 m/s^2, with heavy
    tails (kurtosis 29: starts from rest, waypoints, avoidance). Measured online on held-out seeds 6000-6099
    without posts, 1.5 gives a consistent pedestrian NEES 2.04 [bounds 1.80, 2.20] and LM RMSE 0.1276 m, the
    second-moment fit 1.23 gives 2.15 [1.80, 2.20] and 0.1281 m: 1.5 stays. In density terms (q = a^2 dt)
    this is 0.225 m^2/s^3 at 10 Hz, below the forecasts' ``CVM_ACCELERATION_DENSITY`` 0.3, which is fitted
    at 1-2 s (HSFM accelerations are correlated over about a relaxation time, so a constant-velocity
    model's best q grows with the horizon: 0.17-0.23 at 0.1 s, 0.32 at 1 s, 0.27 at 2 s from the truth).
    """
    kinematic_std: float = 1e-3  # CVM p_i = p_{i-1} + v_i dt [m]
    odometry_lateral_std: float = 5e-4
    """Lateral sigma [m] per odometry interval added to the twist noise (``factors.odometry_covariance``): at
    least the simulator's Euler-step offset from the arc (4.4e-4 m at 1 m/s and the full turn rate). Measured
    online with the posts (held-out seeds 6000-6099, CVM): 1e-3 m made the robot conservative, NEES 2.76
    below its bounds [2.77, 3.23], 5e-4 m gives 2.90, robot RMSE 0.0231 m either way."""
    huber_k: float = 0.0  # > 0: Huber-robust detections with this threshold (in sigmas)
    max_missed_steps: int = 5  # with a motion prior, track through this many missed detections
    min_track_detections: int = 2
    """Publish (and plan around) only the pedestrians detected at least this often: one stray detection (clutter,
    a wrong association) is not announced. The node's output and the in-process closed loop both take
    :meth:`~dynoslam_backend.slam.DynamicSlam.confirmed`, so the planner sees the same pedestrians either way (the
    closed loop took every detected one before, a tick earlier than the graph and without the ones tracked
    through a miss: on seed 6001 without ids the graph's robot then met a crowd the in-process one waited for)."""
    initial_pose_std: tuple[float, float, float] = (1e-3, 1e-3, 1e-3)  # x, y [m], theta [rad]
    fallback_velocity_std: float = 0.5  # learned prior missing for a pedestrian: CVM guess, this sigma [m/s]
    missing_odometry_inflation: float = 3.0  # sigma factor when the last odometry stands in for a missing one
    relinearize_threshold: float = 0.01
    forecast_acceleration_density: float = CVM_ACCELERATION_DENSITY  # CVM forecast white-noise q [m^2/s^3]
    relinearize_steps: int = 1
    """Only the newest steps' linearisation points may still move (online).

    A trade-off, measured on 100 dataset episodes no figure is reported from (train split 4950-5049, CVM prior,
    full sensing; ``dynoslam evaluate --data DIR --split train --seed 4950 --relinearize-steps N``,
    docs/results/backend_cvm_train_4950_relinearize_{1,3,5}.md): N = 1 / 3 / 5 give robot RMSE 0.0803 / 0.0776 /
    0.0771 m and pooled robot NEES 3.56 / 3.43 / 3.38 (the 1-step one just above its bound 3.55: slightly
    overconfident, as in RESULTS §3a), pedestrian LM RMSE 0.124 / 0.124 / 0.123 m, for an update median of 4.8 /
    7.3 / 7.6 ms and p95 12 / 26 / 25 ms. 1 stays: the backend's per-tick margin on slow machines is worth more
    than 3 %.
    """
    landmark_ids: tuple[int, int] = (LANDMARK_ID_BASE, CLUTTER_ID_BASE)  # [low, high): static landmarks; (0, 0): none
    prior_gate: float = 0.0
    """Innovation gate of a learned prior on a detected step (squared Mahalanobis distance; 0: off; recommended:
    ``PRIOR_GATE``): a prior whose predicted position lies farther than this from the step's detection, under the
    prior's and the detection's covariances, is replaced by the CVM fallback (``fallback_velocity_std``) for that
    step (``GraphBuilder.gated_priors`` counts them).

    Why: a learned prior that asserts a wrong motion with a small covariance fights the detections, and through
    them the robot pose. Measured (``dynoslam evaluate --prior gat_flow --prior-covariance fixed``, test episodes
    5500-5549, docs/results/backend_gat_flow_fixed_prior*.md): robot RMSE 44 m without the gate, 0.108 m with it
    (gat_flow's first step is far too loose for a velocity prior: docs/predictor.md). Off by default because it
    does not help the default prior: for the stochastic GAT with its own covariance the test figures stay within
    their intervals and on validation episodes under degraded sensing it is slightly worse (docs/predictor.md,
    "Innovation gate"). The test leaves out the last estimate's own uncertainty, so a consistent prior is gated
    more often than the nominal 1 in 1000.
    """
    learned_prior_steps: LearnedPriorSteps = LearnedPriorSteps.UNDETECTED
    """Where a learned prior applies: every step, or only the steps a pedestrian is not detected (on detected ones
    its velocity change gets the CVM prior's sigma ``acceleration_std * dt`` about constant velocity instead).

    Why: on a detected step the detection fixes the position and the prior mostly bends the velocity estimate
    toward the forecast, which the next forecast then starts from (the learned prior's estimates forecast worse
    than the CVM prior's: docs/RESULTS.md section 1b); where the pedestrian is missed the prior is what carries
    the track. Measured on validation episodes (simulated seeds 7000-7099, no model trained or selected on them),
    degraded sensing, stochastic GAT (docs/results/backend_gat_stochastic_degraded_7000_{gate_0,undetected}.md):
    LM RMSE of the tracked, undetected pedestrians 0.1609 -> 0.1536 m, of the detected ones 0.0868 -> 0.0862 m,
    Pred RMSE at 2 s 1.221 -> 1.114 m, robot RMSE 0.0327 -> 0.0326 m. The innovation gate (``prior_gate``) acts
    on detected steps only, so it matters only with ``ALL``.
    """


@dataclass
class Track:
    """A pedestrian's consecutive steps with a position variable."""

    pedestrian: int
    last_step: int
    length: int = 1
    detections: int = 1
    missed: int = 0  # consecutive missed steps at the end
    has_velocity: bool = False  # the last step has a velocity variable


@dataclass
class NewVariables:
    """What one step adds to the graph."""

    factors: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    values: gtsam.Values = field(default_factory=gtsam.Values)
    pedestrians: list[int] = field(default_factory=list)  # ids with a position variable at this step
    landmarks: list[int] = field(default_factory=list)  # static landmarks first seen at this step
    earliest_step: int | None = None
    """The oldest step a factor of this step touches beyond the two before it (a new landmark's history), or None."""
    detected: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    """Pedestrian -> its detection's world position (2,) [m] and covariance (2, 2) [m^2] at the predicted pose: the
    innovation gate's input, kept only while the gate is on (``BackendConfig.prior_gate``)."""


_UNKNOWN_ODOMETRY = OdometryInput(0.0, 0.0, 1.0, 1.0)  # no odometry seen yet: standing, give or take 1 m/s, 1 rad/s


class GraphBuilder:
    """Turns one step of odometry and detections into factors and initial values; keeps the tracks."""

    def __init__(self, config: BackendConfig) -> None:
        self.config = config
        self.tracks: dict[int, Track] = {}
        self.last_odometry: OdometryInput | None = None
        self.landmarks: set[int] = set()  # static landmarks with a variable
        self.landmark_history: dict[int, list[tuple[int, float, float, float, float]]] = {}  # see DynamicSlam
        self.gated_priors = 0  # learned priors replaced by the CVM fallback at the innovation gate, ever

    def first_step(
        self, step: int, pose: gtsam.Pose2, covariance: np.ndarray, detections: DetectionsInput
    ) -> NewVariables:
        """The anchor pose and the first detections; every track starts over."""
        new = NewVariables()
        key = robot_key(step)
        new.factors.add(factors.pose_prior(key, pose, covariance))
        new.values.insert(key, pose)
        self.landmarks = set()
        self.tracks = {p: Track(p, step) for p in self._add_detections(new, step, pose, detections)}
        return new

    def next_step(
        self,
        step: int,
        dt: float,
        odometry: OdometryInput | None,
        detections: DetectionsInput,
        previous: gtsam.Values,
        velocity_priors: Mapping[int, VelocityPrior] | None = None,
    ) -> NewVariables:
        """Odometry from ``step - 1``, detections at ``step`` and the motion priors of the tracks.

        ``previous`` holds the current estimates of the variables of ``step - 1`` (and of ``step - 2``
        where they still exist). A missing odometry is replaced by the last one with inflated noise.
        """
        new = NewVariables()
        used, inflation = self._odometry(odometry)
        previous_pose = previous.atPose2(robot_key(step - 1))
        pose = previous_pose.compose(factors.odometry_increment(used, dt))
        new.factors.add(
            factors.odometry_factor(
                robot_key(step - 1), robot_key(step), used, dt, self.config.odometry_lateral_std, inflation
            )
        )
        new.values.insert(robot_key(step), pose)
        continuing = {k: t for k, t in self.tracks.items() if t.last_step == step - 1}
        self.tracks = continuing
        detected = self._add_detections(new, step, pose, detections)
        for pedestrian, track in list(continuing.items()):
            self._add_motion_prior(new, step, dt, track, pedestrian in detected, previous, velocity_priors or {})
        self.tracks.update({p: Track(p, step) for p in detected - continuing.keys()})
        return new

    def _odometry(self, odometry: OdometryInput | None) -> tuple[OdometryInput, float]:
        if odometry is not None:
            self.last_odometry = odometry
            return odometry, 1.0
        if self.last_odometry is None:
            return _UNKNOWN_ODOMETRY, 1.0
        return self.last_odometry, self.config.missing_odometry_inflation

    def _add_detections(self, new: NewVariables, step: int, pose: gtsam.Pose2, detections: DetectionsInput) -> set[int]:
        detections, static = landmarks.split_detections(detections, self.config.landmark_ids)
        if self.landmark_history:  # only at a promotion (add_landmark_detections takes it out)
            history = [row[0] for landmark in set(static.ids.tolist()) - self.landmarks
                       for row in self.landmark_history.get(landmark, [])]
            new.earliest_step = min(history, default=None)
        new.landmarks += landmarks.add_landmark_detections(
            new.factors, new.values, self.landmarks, step, pose, static, self.config.huber_k, self.landmark_history
        )
        for pedestrian, range_, bearing, range_std, bearing_std in detections.rows():
            key = position_key(pedestrian, step)
            new.factors.add(
                factors.detection_factor(
                    robot_key(step), key, range_, bearing, range_std, bearing_std, self.config.huber_k
                )
            )
            position = pose.transformFrom(np.array([range_ * math.cos(bearing), range_ * math.sin(bearing)]))
            new.values.insert(key, position)
            new.pedestrians.append(pedestrian)
            if self.config.prior_gate > 0.0:  # not per detection and step when nothing reads it
                covariance = detection_covariance(pose.theta() + bearing, range_, range_std, bearing_std)
                new.detected[pedestrian] = (position, covariance)
        return set(new.pedestrians)

    def _add_motion_prior(
        self,
        new: NewVariables,
        step: int,
        dt: float,
        track: Track,
        detected: bool,
        previous: gtsam.Values,
        velocity_priors: Mapping[int, VelocityPrior],
    ) -> None:
        """Link the track's previous step to this one, or end the track."""
        prior = self.config.motion_prior
        can_predict = (
            prior is not MotionPrior.NONE and track.length >= 2 and track.missed < self.config.max_missed_steps
        )
        if prior is MotionPrior.CVM:
            can_predict &= track.has_velocity
        if not (detected or can_predict):
            del self.tracks[track.pedestrian]
            return
        pedestrian = track.pedestrian
        last_position = previous.atPoint2(position_key(pedestrian, step - 1))
        current = position_key(pedestrian, step)
        if prior is MotionPrior.CVM:
            self._add_cvm(new, step, dt, track, last_position, previous)
        elif prior is MotionPrior.LEARNED and track.length >= 2:
            velocity = velocity_priors.get(pedestrian)
            detection = new.detected.get(pedestrian)  # only with the gate on
            if velocity is not None and detection is not None and not self._passes_gate(velocity, last_position, dt,
                                                                                         detection):
                self.gated_priors += 1
                velocity = None
            elif velocity is not None and detected and self._constant_velocity_when_detected(pedestrian, step,
                                                                                             previous):
                velocity = self._fallback_velocity(pedestrian, step, dt, previous, self.config.acceleration_std * dt)
            if velocity is None:
                velocity = self._fallback_velocity(pedestrian, step, dt, previous, self.config.fallback_velocity_std)
            new.factors.add(self._learned_factor(pedestrian, step, dt, velocity, previous))
            _set_prediction(new.values, current, last_position + velocity.mean * dt)
        if not detected:
            new.pedestrians.append(pedestrian)
        track.last_step = step
        track.length += 1
        track.detections += int(detected)
        track.missed = 0 if detected else track.missed + 1

    def _add_cvm(
        self, new: NewVariables, step: int, dt: float, track: Track, last_position: np.ndarray, previous: gtsam.Values
    ) -> None:
        pedestrian = track.pedestrian
        current, velocity = position_key(pedestrian, step), velocity_key(pedestrian, step)
        if track.has_velocity:
            last_velocity = previous.atPoint2(velocity_key(pedestrian, step - 1))
            new.factors.add(
                factors.velocity_random_walk(
                    velocity_key(pedestrian, step - 1), velocity, self.config.acceleration_std * dt
                )
            )
            _set_prediction(new.values, current, last_position + last_velocity * dt)
        else:
            last_velocity = (new.values.atPoint2(current) - last_position) / dt
        new.values.insert(velocity, last_velocity)
        new.factors.add(
            factors.kinematic_factor(
                position_key(pedestrian, step - 1), current, velocity, dt, self.config.kinematic_std
            )
        )
        track.has_velocity = True

    @staticmethod
    def _learned_factor(
        pedestrian: int, step: int, dt: float, velocity: VelocityPrior, previous: gtsam.Values
    ) -> gtsam.NonlinearFactor:
        """The learned prior as a correction to constant velocity, or a displacement for a track's second step."""
        before, last = position_key(pedestrian, step - 2), position_key(pedestrian, step - 1)
        current = position_key(pedestrian, step)
        if velocity.baseline is None or not previous.exists(before):
            return factors.displacement_factor(last, current, velocity.mean, velocity.covariance, dt)
        return factors.second_difference_factor(
            before, last, current, (velocity.mean - velocity.baseline) * dt, velocity.covariance * dt * dt
        )

    def _passes_gate(
        self, velocity: VelocityPrior, last_position: np.ndarray, dt: float, detection: tuple[np.ndarray, np.ndarray]
    ) -> bool:
        """The prior's predicted position is within ``prior_gate`` of the detection (the innovation test)."""
        position, covariance = detection
        innovation = position - (last_position + velocity.mean * dt)
        spread = velocity.covariance * dt * dt + covariance
        return float(innovation @ np.linalg.solve(spread, innovation)) <= self.config.prior_gate

    def _constant_velocity_when_detected(self, pedestrian: int, step: int, previous: gtsam.Values) -> bool:
        """A detected step gets constant velocity instead of the learned prior (``learned_prior_steps``), where the
        two steps before it give that velocity."""
        return self.config.learned_prior_steps is LearnedPriorSteps.UNDETECTED and previous.exists(
            position_key(pedestrian, step - 2)
        )

    @staticmethod
    def _fallback_velocity(
        pedestrian: int, step: int, dt: float, previous: gtsam.Values, std: float
    ) -> VelocityPrior:
        """Constant velocity from the estimates, velocity change sigma ``std`` [m/s]: where the learned prior has
        nothing for this pedestrian, is gated, or is not applied (``learned_prior_steps``)."""
        before = position_key(pedestrian, step - 2)
        last = previous.atPoint2(position_key(pedestrian, step - 1))
        mean = (last - previous.atPoint2(before)) / dt if previous.exists(before) else np.zeros(2)
        return VelocityPrior(mean, np.eye(2) * std**2, mean)


def detection_covariance(direction: float, range_: float, range_std: float, bearing_std: float) -> np.ndarray:
    """Covariance (2, 2) [m^2] of a range-bearing detection's world position, linearised: ``range_std`` along the
    world ``direction`` [rad] of the ray, ``range_ * bearing_std`` across it (the pose's own uncertainty aside)."""
    c, s = math.cos(direction), math.sin(direction)
    along, across = range_std**2, (range_ * bearing_std) ** 2
    return np.array([[along * c * c + across * s * s, (along - across) * c * s],
                     [(along - across) * c * s, along * s * s + across * c * c]])


def _set_prediction(values: gtsam.Values, key: int, predicted: np.ndarray) -> None:
    """Initialise a position at the motion prior's prediction, also when it is detected.

    iSAM2 takes one Gauss-Newton step per update: initialised at its own detection, an outlier has no
    residual at linearisation, and a robust (Huber) noise model could not down-weight it.
    """
    if values.exists(key):
        values.update(key, predicted)
    else:
        values.insert(key, predicted)
