"""In-process evaluation of the backend on seeded simulated episodes (the paper's metrics).

An episode is simulated once (robot driven by the simulator's go-to-goal controller until the planner
exists), then estimated under both protocols:

- windowed: consecutive windows of W steps, each anchored at the true pose of its first step and solved
  exactly; metrics averaged over windows (the reference's Table I protocol);
- online: one pass of the sliding-window smoother; the estimate of step t taken when t is the newest
  (filtered) and when t leaves the window (smoothed), forecasts from the filtered estimates by a
  ``SlamForecaster`` (CVM here; the predictor package supplies learned ones, which also give the next step's
  velocity priors of ``MotionPrior.LEARNED``).

A recording is simulated here (the simulator's go-to-goal controller drives) unless a ``load_recording``
function supplies it (the predictor package reads the dataset's MPC-driven episodes).
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Protocol

import gtsam
import numpy as np
from scipy.optimize import linear_sum_assignment

from dynoslam_backend.association import AssociationConfig
from dynoslam_backend.forecast import cvm_forecast
from dynoslam_backend.graph import BackendConfig, VelocityPrior
from dynoslam_backend.inputs import DetectionsInput, OdometryInput, StepInput
from dynoslam_backend.slam import DynamicSlam, StepEstimate
from dynoslam_backend.tracking import SweepTracker
from dynoslam_backend.windowed import solve_window
from dynoslam_common import metrics
from dynoslam_common.agent_ids import Association
from dynoslam_common.metrics import Calibration, MeanInterval, Percentiles, PredictionErrors, mean_interval
from dynoslam_common.records import NOT_STORED
from dynoslam_experiments.tracking_metrics import AssociationLinks, AssociationScore, ClearMot, MotMetrics
from dynoslam_sim.controller import GoToGoalController
from dynoslam_sim.scenario import ScenarioConfig, generate_scenario
from dynoslam_sim.sensors import Detections, SensorConfig
from dynoslam_sim.simulation import GroundTruth, Simulation, SimulationConfig, Status


class Horizon(enum.IntEnum):
    """A forecast horizon the evaluation scores, in 0.1 s steps (the simulator's 10 Hz)."""

    ONE_S = 10
    TWO_S = 20

    @property
    def label(self) -> str:
        """'1 s', '2 s'."""
        return f'{self.value / 10:g} s'


HORIZONS = tuple(Horizon)


@dataclass(frozen=True)
class EvaluationConfig:
    """What to simulate and how to estimate it."""

    backend: BackendConfig = field(default_factory=BackendConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    max_duration: float = 25.0
    num_pedestrians: int | None = None  # None: uniform 1..15
    forecast_horizon: int = 20
    protocols: tuple[str, ...] = ('windowed', 'online')
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)  # ScenarioConfig(landmarks=0): no posts


@dataclass(frozen=True)
class StepForecasts:
    """A forecaster's output after one step: forecasts, and the velocity priors of the next step."""

    forecasts: dict[int, tuple[np.ndarray, np.ndarray]]  # pedestrian -> means (T, 2), covariances (T, 2, 2)
    velocity_priors: dict[int, VelocityPrior] = field(default_factory=dict)


class SlamForecaster(Protocol):
    """Forecasts of the tracked pedestrians from the backend's own estimates (never from ground truth)."""

    def __call__(self, slam: DynamicSlam, estimate: StepEstimate, step_dt: float) -> StepForecasts: ...


@dataclass(frozen=True)
class CvmForecaster:
    """The backend's CVM forecast with propagated covariance; no learned priors."""

    horizon: int
    acceleration_density: float

    def __call__(self, slam: DynamicSlam, estimate: StepEstimate, step_dt: float) -> StepForecasts:
        forecasts = {}
        for pedestrian in estimate.pedestrians:
            forecast = cvm_forecast(pedestrian, self.horizon, step_dt, self.acceleration_density, step_dt)
            if forecast is not None:
                forecasts[pedestrian.pedestrian] = (forecast.means, forecast.covariances)
        return StepForecasts(forecasts)


@dataclass(frozen=True)
class Recording:
    """One simulated episode: the backend's inputs and the truth at every step."""

    seed: int
    inputs: list[StepInput]
    truth: list[GroundTruth]
    detection_agents: list[np.ndarray] | None = None
    """Per step, the true agent id of each detection (the inputs' order) when the inputs carry none (sensor
    without ids); None: the inputs' ids are the true ones."""


@dataclass(frozen=True)
class Accuracy:
    """Estimation accuracy of one protocol over an episode (or one window) [m] (the paper's protocol)."""

    robot_rmse: float
    lm_rmse: float  # pedestrians ("landmarks") detected at the step; NaN if none was
    ate: float
    rpe: float
    sde: float  # safety distance error
    lm_rmse_undetected: float = float('nan')
    """Pedestrians tracked (in the estimate) but not detected at the step: the steps ``lm_rmse`` leaves out,
    where the estimate rests on the motion prior alone (misses, outside the field of view); NaN if none."""


@dataclass(frozen=True)
class OnlineForecasts:
    """The online forecasts of an episode against the true futures."""

    errors: PredictionErrors
    calibration: dict[Horizon, Calibration]  # only horizons where every covariance is positive definite
    squared_mahalanobis: dict[Horizon, np.ndarray] = field(default_factory=dict, metadata=NOT_STORED, compare=False)
    """Per forecast (M,) at each calibrated horizon, for calibration curves (tens of MB over a test split)."""


@dataclass(frozen=True)
class OnlineMetrics:
    """One pass of the sliding-window smoother: filtered and smoothed accuracy, consistency, forecasts, cost."""

    filtered: Accuracy  # the estimate of step t when t is the newest
    smoothed: Accuracy  # the estimate of step t when t leaves the window
    forecasts: OnlineForecasts | None  # None: nothing was forecast
    robot_nees: float  # mean over steps (3 dof)
    robot_nees_count: int
    pedestrian_nees: float  # mean over detected pedestrian-steps (2 dof); NaN if none
    pedestrian_nees_count: int
    update_latencies_s: list[float] = field(metadata=NOT_STORED)
    forecast_latencies_s: list[float] = field(metadata=NOT_STORED)
    landmark_rmse: float = float('nan')  # static landmarks at the episode's end [m]; NaN without any
    landmark_nees: float = float('nan')  # mean over them (2 dof)
    landmark_count: int = 0
    tracking: MotMetrics | None = None  # CLEAR-MOT of the backend's own association (sensor without ids), filtered
    smoothed_tracking: MotMetrics | None = None  # the same with each step's tracks taken when it leaves the window
    association: AssociationScore | None = None  # precision / recall of the ids given to the detections
    robot_rmse_with_ids: float = float('nan')  # filtered robot RMSE of the same recording with the sensor's ids [m]


@dataclass(frozen=True)
class WindowedMetrics:
    """The paper's protocol: mean over windows of the per-window accuracy, CV forecasts from each window's end."""

    accuracy: Accuracy
    forecasts: PredictionErrors | None
    solve_times_s: list[float] = field(metadata=NOT_STORED)


@dataclass(frozen=True)
class EpisodeMetrics:
    """One episode under the configured protocols (None: not run)."""

    seed: int
    steps: int
    pedestrians: int
    windowed: WindowedMetrics | None = None
    online: OnlineMetrics | None = None


@dataclass(frozen=True)
class AccuracySummary:
    """``Accuracy`` over episodes, each a mean with its 95 % interval."""

    robot_rmse: MeanInterval
    lm_rmse: MeanInterval
    ate: MeanInterval
    rpe: MeanInterval
    sde: MeanInterval
    lm_rmse_undetected: MeanInterval | None = None  # over the episodes with a tracked-but-undetected step

    @classmethod
    def of(cls, episodes: Sequence[Accuracy]) -> AccuracySummary:
        """Means over the episodes; ``lm_rmse_undetected`` None when no episode had an undetected track."""
        means = {f.name: mean_interval([getattr(e, f.name) for e in episodes]) for f in fields(Accuracy)}
        if not means['lm_rmse_undetected'].n:
            means['lm_rmse_undetected'] = None
        return cls(**means)


@dataclass(frozen=True)
class ForecastSummary:
    """``PredictionErrors`` over episodes [m]."""

    rmse: dict[Horizon, MeanInterval]
    ade: MeanInterval
    fde: MeanInterval

    @classmethod
    def of(cls, episodes: Sequence[PredictionErrors]) -> ForecastSummary | None:
        if not episodes:
            return None
        rmse = {h: mean_interval([e.rmse[h] for e in episodes]) for h in HORIZONS}
        return cls(rmse, mean_interval([e.ade for e in episodes]), mean_interval([e.fde for e in episodes]))


@dataclass(frozen=True)
class CalibrationSummary:
    """``Calibration`` at one horizon over the episodes that have it."""

    coverage: dict[int, MeanInterval]  # k -> share inside the k-sigma ellipse
    nll: MeanInterval


class Consistency(enum.StrEnum):
    """A pooled NEES against the bounds of a consistent estimator's."""

    CONSISTENT = 'consistent'
    OVERCONFIDENT = 'overconfident'  # above the upper bound: errors larger than the covariance says
    UNDERCONFIDENT = 'underconfident'  # below the lower bound: the covariance is larger than the errors
    INCONCLUSIVE = 'inconclusive'
    """The bounds reach 0: the episodes scatter so much (a few diverging) that no pooled mean could be told from a
    consistent one's, however far off (gat_flow's degraded row once read 41.8 against 3, "consistent", bounds
    [-58, 64])."""


@dataclass(frozen=True)
class NeesSummary:
    """A NEES over episodes: the mean of the per-episode means, and the pooled mean with the 95 % bounds a
    consistent estimator's pooled mean lies in.

    The bounds take the episodes as the independent samples (``metrics.clustered_nees_bounds``): the values
    of one episode are correlated (a pose error drifts between corrections, the pedestrians of a step share
    the robot's error), so the chi-square bounds of all values as if independent (``independent_bounds95``,
    kept for comparison) are far too tight: with 300 held-out episodes the robot's (CVM, no posts) are
    [2.967, 3.033] and the clustered ones [2.80, 3.20]. With fewer than two episodes the independent ones are
    all there is.
    """

    per_episode: MeanInterval
    pooled: float
    bounds95: tuple[float, float]  # of the pooled mean if the estimator is consistent (episodes independent)
    count: int  # NEES values pooled
    independent_bounds95: tuple[float, float] | None = None  # chi-square, as if every value were independent
    episodes: int = 0  # with a value
    verdict: Consistency = field(init=False)  # the pooled mean against ``bounds95``

    def __post_init__(self) -> None:
        low, high = self.bounds95
        verdict = (
            Consistency.INCONCLUSIVE if low <= 0.0
            else Consistency.OVERCONFIDENT if self.pooled > high
            else Consistency.UNDERCONFIDENT if self.pooled < low else Consistency.CONSISTENT
        )
        object.__setattr__(self, 'verdict', verdict)

    @classmethod
    def of(cls, means: Sequence[float], counts: Sequence[int], dof: int) -> NeesSummary:
        total = sum(counts)
        sums = [m * c if c else 0.0 for m, c in zip(means, counts, strict=True)]
        pooled = float(np.sum(sums) / total)
        independent = metrics.average_nees_bounds(dof, total)
        episodes = sum(1 for c in counts if c)
        bounds = metrics.clustered_nees_bounds(dof, sums, counts) if episodes >= 2 else independent
        return cls(mean_interval(means), pooled, bounds, total, independent, episodes)


@dataclass(frozen=True)
class TrackingSummary:
    """CLEAR-MOT and the association's precision / recall over episodes (sensor without ids), per episode means
    with 95 % intervals; ``mota_pooled`` sums the errors and objects of every episode."""

    mota: MeanInterval
    motp: MeanInterval  # [m]
    id_switches: MeanInterval  # per episode
    false_tracks: MeanInterval  # per episode
    misses: MeanInterval  # per episode (object-steps)
    false_positives: MeanInterval  # per episode (track-steps)
    mota_after_startup: MeanInterval  # the steps after the first second
    startup_error_share: float  # of all errors (misses + false positives + ID switches), those of the first second
    mota_pooled: float
    association_precision: MeanInterval | None = None  # None: not scored (the smoothed tracks reuse the ids)
    association_recall: MeanInterval | None = None
    robot_rmse: MeanInterval | None = None  # filtered robot RMSE without ids [m] (the same as ``online``'s)
    robot_rmse_with_ids: MeanInterval | None = None  # the same recordings with the sensor's ids [m]
    robot_rmse_difference: MeanInterval | None = None  # without minus with ids, per episode (paired) [m]

    @classmethod
    def of(cls, episodes: Sequence[MotMetrics], online: Sequence[OnlineMetrics] = ()) -> TrackingSummary:
        """Over ``episodes``; ``online`` (the same episodes' online metrics) adds association and RMSE."""

        def over(name: str) -> MeanInterval:
            return mean_interval([float(getattr(e, name)) for e in episodes])

        errors = sum(e.misses + e.false_positives + e.id_switches for e in episodes)
        objects = sum(e.objects for e in episodes)
        scored = [o.association for o in online if o.association is not None]
        with_ids = [o for o in online if not math.isnan(o.robot_rmse_with_ids)]
        return cls(
            mota=over('mota'), motp=over('motp'), id_switches=over('id_switches'),
            false_tracks=over('false_tracks'), misses=over('misses'), false_positives=over('false_positives'),
            mota_after_startup=over('mota_after_startup'),
            startup_error_share=sum(e.startup_errors for e in episodes) / errors if errors else math.nan,
            mota_pooled=1.0 - errors / objects if objects else math.nan,
            association_precision=mean_interval([a.precision for a in scored]) if scored else None,
            association_recall=mean_interval([a.recall for a in scored]) if scored else None,
            robot_rmse=mean_interval([o.filtered.robot_rmse for o in with_ids]) if with_ids else None,
            robot_rmse_with_ids=mean_interval([o.robot_rmse_with_ids for o in with_ids]) if with_ids else None,
            robot_rmse_difference=mean_interval([o.filtered.robot_rmse - o.robot_rmse_with_ids for o in with_ids])
            if with_ids
            else None,
        )

    @property
    def robot_rmse_ratio(self) -> float | None:
        """Mean robot RMSE without ids over the mean with ids (None: no reference run)."""
        if self.robot_rmse is None or self.robot_rmse_with_ids is None:
            return None
        return self.robot_rmse.mean / self.robot_rmse_with_ids.mean


@dataclass(frozen=True)
class BackendSummary:
    """Episodes of one backend configuration summarised (None: the protocol or the part was not run)."""

    episodes: int
    backend: BackendConfig
    windowed: AccuracySummary | None = None
    windowed_forecasts: ForecastSummary | None = None
    online: AccuracySummary | None = None
    smoothed: AccuracySummary | None = None
    online_forecasts: ForecastSummary | None = None
    calibration: dict[Horizon, CalibrationSummary] = field(default_factory=dict)
    robot_nees: NeesSummary | None = None
    pedestrian_nees: NeesSummary | None = None
    landmark_rmse: MeanInterval | None = None  # online, static landmarks at each episode's end [m]
    landmark_nees: NeesSummary | None = None
    tracking: TrackingSummary | None = None  # sensor without ids: the backend's association, filtered
    smoothed_tracking: TrackingSummary | None = None  # its tracks of each step taken when the step leaves the window
    update_latency_ms: Percentiles | None = None  # pooled over every update
    forecast_latency_ms: Percentiles | None = None
    window_solve_ms: Percentiles | None = None


def association_view(sensors: SensorConfig) -> AssociationConfig:
    """The backend's association (sensor without ids) knowing the sensor's range and field of view."""
    return AssociationConfig(sensor_range=sensors.max_range, sensor_field_of_view=sensors.field_of_view)


def detections_input(detections: Detections) -> DetectionsInput:
    """Simulator detections as backend input."""
    count = len(detections.ids)
    return DetectionsInput(
        detections.ids.astype(np.int64),
        detections.ranges,
        detections.bearings,
        np.full(count, detections.range_std),
        np.full(count, detections.bearing_std),
    )


def simulate(seed: int, config: EvaluationConfig) -> Recording:
    """Run one episode with the go-to-goal controller and record inputs and truth per tick.

    The sensor runs with ids (its draws do not depend on them); without ids (``Association.NONE``) the inputs get
    id 0 and the true ids are kept aside in ``Recording.detection_agents``, for scoring the association.
    """
    scenario = generate_scenario(seed, config.scenario, num_pedestrians=config.num_pedestrians)
    sensors = replace(config.sensors, association=Association.IDS)
    sim = Simulation(scenario, SimulationConfig(max_duration=config.max_duration, sensors=sensors))
    controller = GoToGoalController()
    observation = sim.observe()
    inputs = [StepInput(observation.time_ns, None, detections_input(observation.detections))]
    truth = [observation.ground_truth]
    while sim.status is Status.RUNNING:
        robot = sim.robot
        odometry = sim.advance(*controller.command(robot.x, robot.y, robot.heading, scenario.robot_goal))
        observation = sim.observe()
        measured = OdometryInput(odometry.speed, odometry.angular_speed, odometry.speed_std, odometry.angular_speed_std)
        inputs.append(StepInput(observation.time_ns, measured, detections_input(observation.detections)))
        truth.append(observation.ground_truth)
    recording = Recording(seed, inputs, truth)
    return without_ids(recording) if config.sensors.association is Association.NONE else recording


def without_ids(recording: Recording) -> Recording:
    """The recording with id 0 on every detection, the true ids kept in ``detection_agents``."""
    agents = [step.detections.ids.copy() for step in recording.inputs]
    inputs = [
        replace(step, detections=replace(step.detections, ids=np.zeros_like(step.detections.ids)))
        for step in recording.inputs
    ]
    return Recording(recording.seed, inputs, recording.truth, agents)


def with_ids(recording: Recording) -> Recording:
    """The recording with the true ids on its detections (the reference run of an association without ids)."""
    if recording.detection_agents is None:
        return recording
    inputs = [
        replace(step, detections=replace(step.detections, ids=agents))
        for step, agents in zip(recording.inputs, recording.detection_agents, strict=True)
    ]
    return Recording(recording.seed, inputs, recording.truth)


def _true_position(truth: GroundTruth, pedestrian: int) -> np.ndarray | None:
    index = pedestrian - 1
    return truth.positions[index] if 0 <= index < len(truth.positions) else None  # clutter has no truth


def _pose_error(estimate: np.ndarray, truth: tuple[float, float, float]) -> np.ndarray:
    """Tangent-space error at the estimate: truth = estimate (+) xi."""
    return gtsam.Pose2.Logmap(gtsam.Pose2(*estimate).between(gtsam.Pose2(*truth)))


@dataclass
class _Pairs:
    """Estimated/true pairs collected over an episode or a window."""

    robot_estimated: list[np.ndarray] = field(default_factory=list)  # poses (3,)
    robot_true: list[np.ndarray] = field(default_factory=list)
    pedestrians_estimated: list[np.ndarray] = field(default_factory=list)  # per step (K, 2), detected only
    pedestrians_true: list[np.ndarray] = field(default_factory=list)
    undetected_estimated: list[np.ndarray] = field(default_factory=list)  # per step (U, 2), tracked, not detected
    undetected_true: list[np.ndarray] = field(default_factory=list)

    def add(self, pose: np.ndarray, truth: GroundTruth, positions: dict[int, np.ndarray], detected: Iterable[int]):
        self.robot_estimated.append(np.asarray(pose))
        self.robot_true.append(np.asarray(truth.robot_pose))
        detected = set(detected)
        pairs = [(positions[p], t) for p in detected if p in positions and (t := _true_position(truth, p)) is not None]
        self.pedestrians_estimated.append(np.array([e for e, _ in pairs]).reshape(-1, 2))
        self.pedestrians_true.append(np.array([t for _, t in pairs]).reshape(-1, 2))
        unseen = [
            (e, t) for p, e in positions.items() if p not in detected and (t := _true_position(truth, p)) is not None
        ]
        self.undetected_estimated.append(np.array([e for e, _ in unseen]).reshape(-1, 2))
        self.undetected_true.append(np.array([t for _, t in unseen]).reshape(-1, 2))

    def accuracy(self) -> Accuracy:
        estimated, true = np.array(self.robot_estimated), np.array(self.robot_true)
        lm_estimated, lm_true = np.vstack(self.pedestrians_estimated), np.vstack(self.pedestrians_true)
        unseen_estimated, unseen_true = np.vstack(self.undetected_estimated), np.vstack(self.undetected_true)
        return Accuracy(
            robot_rmse=metrics.position_rmse(estimated[:, :2], true[:, :2]),
            lm_rmse=metrics.position_rmse(lm_estimated, lm_true) if len(lm_true) else float('nan'),
            ate=metrics.ate(estimated[:, :2], true[:, :2]),
            rpe=metrics.rpe(estimated, true) if len(true) > 1 else float('nan'),
            sde=metrics.safety_distance_error(
                estimated[:, :2], true[:, :2], self.pedestrians_estimated, self.pedestrians_true
            ),
            lm_rmse_undetected=metrics.position_rmse(unseen_estimated, unseen_true) if len(unseen_true) else math.nan,
        )


def _forecast_metrics(
    predicted: list[np.ndarray], covariances: list[np.ndarray], true: list[np.ndarray]
) -> OnlineForecasts | None:
    """RMSE/ADE/FDE at HORIZONS and, for positive-definite covariances, calibration and the squared Mahalanobis
    distances of the truths (for calibration curves)."""
    if not predicted:
        return None
    predicted_arr, true_arr, cov_arr = np.array(predicted), np.array(true), np.array(covariances)
    calibration, squared_mahalanobis = {}, {}
    for horizon in HORIZONS:
        known = np.isfinite(true_arr[:, horizon - 1]).all(axis=1)
        definite = len(cov_arr) and (np.linalg.eigvalsh(cov_arr[:, horizon - 1]) > 0.0).all()
        if known.any() and definite:  # a deterministic forecast (zero covariance) has no calibration
            means, covs, truths = (a[known, horizon - 1] for a in (predicted_arr, cov_arr, true_arr))
            calibration[horizon] = metrics.coverage_and_nll(means, covs, truths)
            squared_mahalanobis[horizon] = metrics.nees(truths - means, covs)
    errors = metrics.prediction_errors(predicted_arr, true_arr, HORIZONS)
    return OnlineForecasts(errors, calibration, squared_mahalanobis)


def true_future(recording: Recording, step: int, pedestrian: int, horizon: int) -> np.ndarray:
    """True positions at steps step+1..step+horizon (NaN past the end of the episode, and for clutter)."""
    future = np.full((horizon, 2), np.nan)
    for h in range(1, min(horizon, len(recording.truth) - 1 - step) + 1):
        if (position := _true_position(recording.truth[step + h], pedestrian)) is not None:
            future[h - 1] = position
    return future


def evaluate_online(
    recording: Recording, config: EvaluationConfig, forecaster: SlamForecaster | None = None
) -> OnlineMetrics:
    """Filtered and smoothed accuracy, consistency (NEES), forecasts (CVM by default) and update latency."""
    backend = config.backend
    forecaster = forecaster or CvmForecaster(config.forecast_horizon, backend.forecast_acceleration_density)
    slam = DynamicSlam(backend, recording.truth[0].robot_pose, keep_retired=True)
    filtered, smoothed = _Pairs(), _Pairs()
    detected_at: list[set[int]] = []
    robot_nees, pedestrian_nees, latencies, forecast_latencies = [], [], [], []
    predicted, covariances, truths = [], [], []
    priors: dict[int, VelocityPrior] = {}
    tracker = SweepTracker(association_view(config.sensors)) if config.sensors.association is Association.NONE else None
    mot, smoothed_mot, links = ClearMot(), ClearMot(), AssociationLinks()
    walkers: set[int] = set()  # tracks known to move, also after their death (a moving track is never a landmark)
    for step, (step_input, truth) in enumerate(zip(recording.inputs, recording.truth, strict=True)):
        start = time.perf_counter()
        estimate = slam.update(step_input, priors) if tracker is None else tracker.update(slam, step_input, priors)
        latencies.append(time.perf_counter() - start)
        detected_at.append({p.pedestrian for p in estimate.pedestrians if p.detected})
        if tracker is not None and (sweep := tracker.last_association) is not None:
            links.add(_detection_agents(recording, step)[tracker.last_kept], sweep.detections.ids, sweep.promoted)
            positions = {p.pedestrian: p.position for p in estimate.pedestrians}
            tracks = _reported(estimate.robot_pose, positions, detected_at[-1], tracker.moving, config.sensors)
            mot.add(_visible(truth, config.sensors), tracks)
            walkers |= tracker.moving
        filtered.add(
            estimate.robot_pose, truth, {p.pedestrian: p.position for p in estimate.pedestrians}, detected_at[-1]
        )
        robot_nees.append(
            metrics.nees(_pose_error(estimate.robot_pose, truth.robot_pose)[None], estimate.robot_covariance[None])[0]
        )
        pedestrian_nees.extend(_pedestrian_nees(estimate, truth))
        step_dt = 0.1 if step == 0 else (step_input.time_ns - recording.inputs[step - 1].time_ns) * 1e-9
        start = time.perf_counter()
        step_forecasts = forecaster(slam, estimate, step_dt)
        forecast_latencies.append(time.perf_counter() - start)
        priors = step_forecasts.velocity_priors
        _collect_forecasts(recording, step, estimate, step_forecasts, predicted, covariances, truths)
        for retired, pose, positions in slam.pop_retired():
            smoothed.add(pose, recording.truth[retired], positions, detected_at[retired])
            if tracker is not None:
                tracks = _reported(pose, positions, detected_at[retired], walkers, config.sensors)
                smoothed_mot.add(_visible(recording.truth[retired], config.sensors), tracks)
    for retired, pose, positions in slam.window():
        smoothed.add(pose, recording.truth[retired], positions, detected_at[retired])
        if tracker is not None:
            tracks = _reported(pose, positions, detected_at[retired], walkers, config.sensors)
            smoothed_mot.add(_visible(recording.truth[retired], config.sensors), tracks)
    landmark_rmse, landmark_nees, landmark_count = _landmark_accuracy(slam, recording.truth[-1], tracker is None)
    return OnlineMetrics(
        filtered=filtered.accuracy(),
        smoothed=smoothed.accuracy(),
        forecasts=_forecast_metrics(predicted, covariances, truths),
        robot_nees=float(np.mean(robot_nees)),
        robot_nees_count=len(robot_nees),
        pedestrian_nees=float(np.mean(pedestrian_nees)) if pedestrian_nees else float('nan'),
        pedestrian_nees_count=len(pedestrian_nees),
        update_latencies_s=latencies,
        forecast_latencies_s=forecast_latencies,
        landmark_rmse=landmark_rmse,
        landmark_nees=landmark_nees,
        landmark_count=landmark_count,
        tracking=mot.result() if tracker is not None else None,
        smoothed_tracking=smoothed_mot.result() if tracker is not None else None,
        association=links.result() if tracker is not None else None,
    )


def _detection_agents(recording: Recording, step: int) -> np.ndarray:
    """The true agent of each detection of ``step`` (a dataset's recording carries them as its ids)."""
    if recording.detection_agents is not None:
        return recording.detection_agents[step]
    return recording.inputs[step].detections.ids


def _reported(
    pose: np.ndarray,
    positions: dict[int, np.ndarray],
    detected: set[int],
    moving: set[int],
    sensors: SensorConfig,
) -> dict[int, np.ndarray]:
    """The pedestrian tracks a tracker reports at a step, by track id: the tracks known to move that were
    detected, or that the sensor missed inside its field of view (bridged, as a tracker bridges its detector's
    misses; outside the field of view it cannot tell a track that walked away from one that is still there).

    Bridging the misses: degraded sensing (120°, 30 % misses), seeds 6000-6009, MOTA 0.47 -> 0.64 (the
    misses of detected-only tracks were 59 % sensor misses); full sensing has none to bridge.
    """
    ids = [p for p in positions if p in moving]
    if not ids:
        return {}
    seen = _in_view(np.asarray(pose), np.array([positions[p] for p in ids]), sensors)
    return {p: positions[p] for p, inside in zip(ids, seen, strict=True) if p in detected or inside}


def _in_view(pose: np.ndarray, positions: np.ndarray, sensors: SensorConfig) -> np.ndarray:
    """(N,) whether each of ``positions`` (N, 2) is within the sensor's range and field of view from ``pose``."""
    x, y, heading = pose
    offset = np.asarray(positions).reshape(-1, 2) - np.array([x, y])
    bearings = (np.arctan2(offset[:, 1], offset[:, 0]) - heading + np.pi) % (2 * np.pi) - np.pi
    return (np.hypot(offset[:, 0], offset[:, 1]) <= sensors.max_range) & (
        np.abs(bearings) <= 0.5 * sensors.field_of_view
    )


def _visible(truth: GroundTruth, sensors: SensorConfig) -> dict[int, np.ndarray]:
    """True positions of the pedestrians the sensor could see (range and field of view), by true id: CLEAR-MOT's
    objects (a pedestrian the sensor randomly missed is one; the simulator models no occlusion)."""
    seen = _in_view(np.asarray(truth.robot_pose), truth.positions, sensors)
    return {int(i): p for i, p, s in zip(truth.ids, truth.positions, seen, strict=True) if s}


def _landmark_accuracy(slam: DynamicSlam, truth: GroundTruth, by_id: bool = True) -> tuple[float, float, int]:
    """RMSE [m] and mean NEES of the static landmarks' final estimates, and how many there are; without ids,
    each estimate is paired with a true post by the assignment minimising the summed distances."""
    true = {int(i): p for i, p in zip(truth.landmark_ids, truth.landmarks, strict=True)}
    estimates = slam.landmark_estimates()
    if not by_id and estimates and true:
        posts = list(true.values())
        cost = np.array([[np.linalg.norm(e.position - p) for p in posts] for e in estimates])
        rows_, columns = linear_sum_assignment(cost)
        true = {estimates[r].landmark: posts[c] for r, c in zip(rows_, columns, strict=True)}
    rows = [(true[e.landmark] - e.position, e.covariance) for e in estimates if e.landmark in true]
    if not rows:
        return float('nan'), float('nan'), 0
    errors, covariances = np.array([e for e, _ in rows]), np.array([c for _, c in rows])
    rmse = float(np.sqrt(np.mean(np.sum(errors**2, axis=1))))
    return rmse, float(np.mean(metrics.nees(errors, covariances))), len(rows)


def _pedestrian_nees(estimate: StepEstimate, truth: GroundTruth) -> list[float]:
    rows = [
        (t - p.position, p.position_covariance)
        for p in estimate.pedestrians
        if p.detected and (t := _true_position(truth, p.pedestrian)) is not None
    ]
    if not rows:
        return []
    return metrics.nees(np.array([e for e, _ in rows]), np.array([c for _, c in rows])).tolist()


def _collect_forecasts(
    recording: Recording,
    step: int,
    estimate: StepEstimate,
    step_forecasts: StepForecasts,
    predicted: list,
    covariances: list,
    truths: list,
) -> None:
    """The forecasts of every detected pedestrian, against the true future."""
    if step + 1 >= len(recording.truth):
        return
    truth = recording.truth[step]
    for pedestrian in estimate.pedestrians:
        forecast = step_forecasts.forecasts.get(pedestrian.pedestrian)
        if forecast is None or not pedestrian.detected or _true_position(truth, pedestrian.pedestrian) is None:
            continue
        predicted.append(forecast[0])
        covariances.append(forecast[1])
        truths.append(true_future(recording, step, pedestrian.pedestrian, len(forecast[0])))


def _mean_of_numbers(values: Sequence[float]) -> float:
    """Mean of the values that are not NaN; NaN if none is (a window without an undetected track)."""
    kept = [v for v in values if not math.isnan(v)]
    return float(np.mean(kept)) if kept else math.nan


def evaluate_windowed(recording: Recording, config: EvaluationConfig) -> WindowedMetrics:
    """Mean over windows of the per-window metrics, plus CV forecasts from each window's end."""
    window = config.backend.window_steps
    per_window, solve_times = [], []
    predicted, truths = [], []
    for start in range(0, len(recording.inputs) - 1, window):
        steps = recording.inputs[start : start + window]
        if len(steps) < 2:
            continue
        began = time.perf_counter()
        solved = solve_window(steps, recording.truth[start].robot_pose, config.backend)
        solve_times.append(time.perf_counter() - began)
        pairs = _Pairs()
        for offset, result in enumerate(solved):
            pairs.add(result.robot_pose, recording.truth[start + offset], result.pedestrians, result.detected)
        per_window.append(pairs.accuracy())
        last = start + len(solved) - 1
        dt = (recording.inputs[last].time_ns - recording.inputs[last - 1].time_ns) * 1e-9
        for pedestrian in solved[-1].detected & solved[-2].pedestrians.keys():
            if _true_position(recording.truth[last], pedestrian) is None or last + 1 >= len(recording.truth):
                continue
            velocity = (solved[-1].pedestrians[pedestrian] - solved[-2].pedestrians[pedestrian]) / dt
            steps_ahead = np.arange(1, config.forecast_horizon + 1)[:, None] * dt
            predicted.append(solved[-1].pedestrians[pedestrian] + steps_ahead * velocity)
            truths.append(true_future(recording, last, pedestrian, config.forecast_horizon))
    accuracy = Accuracy(
        **{f.name: _mean_of_numbers([getattr(w, f.name) for w in per_window]) for f in fields(Accuracy)}
    )
    errors = metrics.prediction_errors(np.array(predicted), np.array(truths), HORIZONS) if predicted else None
    return WindowedMetrics(accuracy, errors, solve_times)


def evaluate_episode(
    seed: int,
    config: EvaluationConfig,
    make_forecaster: Callable[[], SlamForecaster] | None = None,
    load_recording: Callable[[int], Recording] | None = None,
) -> EpisodeMetrics:
    """Simulate (or load) one seeded episode and evaluate it under the configured protocols.

    ``make_forecaster`` builds the online protocol's forecaster in the worker process (default CVM).
    """
    recording = simulate(seed, config) if load_recording is None else load_recording(seed)
    windowed = evaluate_windowed(recording, config) if 'windowed' in config.protocols else None
    online = None
    if 'online' in config.protocols:
        online = evaluate_online(recording, config, make_forecaster() if make_forecaster else None)
        if config.sensors.association is Association.NONE:  # the same recording with ids: the reference RMSE
            reference_config = replace(config, sensors=replace(config.sensors, association=Association.IDS))
            forecaster = make_forecaster() if make_forecaster else None
            reference = evaluate_online(with_ids(recording), reference_config, forecaster)
            online = replace(online, robot_rmse_with_ids=reference.filtered.robot_rmse)
    return EpisodeMetrics(seed, len(recording.inputs), len(recording.truth[0].ids), windowed, online)


def summarize(results: Sequence[EpisodeMetrics], backend: BackendConfig) -> BackendSummary:
    """Mean and 95 % interval over episodes of every metric; latency percentiles pooled over all updates.

    A metric an episode lacks (no forecast, no covariance at a horizon) leaves that episode out of its mean.
    """
    windowed = [r.windowed for r in results if r.windowed is not None]
    online = [r.online for r in results if r.online is not None]
    forecasts = [o.forecasts for o in online if o.forecasts is not None]
    mapped = [o for o in online if o.landmark_count]  # episodes with static landmarks
    tracked = [o for o in online if o.tracking is not None]  # episodes without ids
    calibration = {}
    for horizon in HORIZONS:
        calibrated = [f.calibration[horizon] for f in forecasts if horizon in f.calibration]
        if calibrated:
            coverage = {k: mean_interval([c.coverage[k] for c in calibrated]) for k in metrics.SIGMA_LEVELS}
            calibration[horizon] = CalibrationSummary(coverage, mean_interval([c.nll for c in calibrated]))
    return BackendSummary(
        episodes=len(results),
        backend=backend,
        windowed=AccuracySummary.of([w.accuracy for w in windowed]) if windowed else None,
        windowed_forecasts=ForecastSummary.of([w.forecasts for w in windowed if w.forecasts is not None]),
        online=AccuracySummary.of([o.filtered for o in online]) if online else None,
        smoothed=AccuracySummary.of([o.smoothed for o in online]) if online else None,
        online_forecasts=ForecastSummary.of([f.errors for f in forecasts]),
        calibration=calibration,
        robot_nees=NeesSummary.of([o.robot_nees for o in online], [o.robot_nees_count for o in online], 3)
        if online
        else None,
        pedestrian_nees=NeesSummary.of(
            [o.pedestrian_nees for o in online], [o.pedestrian_nees_count for o in online], 2
        )
        if any(o.pedestrian_nees_count for o in online)  # none without ids: the tracks are not the true ids
        else None,
        landmark_rmse=mean_interval([o.landmark_rmse for o in mapped]) if mapped else None,
        landmark_nees=NeesSummary.of([o.landmark_nees for o in mapped], [o.landmark_count for o in mapped], 2)
        if mapped
        else None,
        tracking=TrackingSummary.of([o.tracking for o in tracked], tracked) if tracked else None,
        smoothed_tracking=TrackingSummary.of([o.smoothed_tracking for o in tracked if o.smoothed_tracking])
        if tracked
        else None,
        update_latency_ms=Percentiles.of([t for o in online for t in o.update_latencies_s], 1e3),
        forecast_latency_ms=Percentiles.of([t for o in online for t in o.forecast_latencies_s], 1e3),
        window_solve_ms=Percentiles.of([t for w in windowed for t in w.solve_times_s], 1e3),
    )
