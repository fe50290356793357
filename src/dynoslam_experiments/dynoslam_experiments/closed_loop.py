"""Closed-loop evaluation: simulator, perception (ground truth or the SLAM backend), forecasts and the MPC.

Everything runs in-process on seeded episodes of a scenario family (``ScenarioConfig``: random waypoints,
circle crossing, crossing flows; pedestrians reacting to the robot, ignoring it, or half and half), on
held-out seeds by default (``dynoslam_common.seeds.HELD_OUT_FIRST_SEED``: no shipped model trained on them).
Perception ``ground_truth`` feeds
the planner the true robot pose and the true states of the pedestrians within sensor range; ``slam`` feeds
it the backend's filtered estimates (``perceived_goal_reached`` counts the episodes where the perceived pose
reached the goal: with SLAM, the gap to ``success`` is localisation drift). With ``association`` ``none`` the
sensor gives no ids and the backend associates every sweep itself (:class:`~dynoslam_backend.tracking.SweepTracker`,
the node's code path): the planner then sees the backend's tracks and the posts it found. Forecasts: ``none``
holds every pedestrian where it is now (with its position covariance); ``cvm`` is the backend's constant-velocity
forecast with propagated covariance.

Metrics (``ClosedLoopEpisode``) are the ones social-navigation benchmarks compare (CrowdNav: success,
collision, timeout, time to goal; SocNavBench / Arena-Bench: path length, jerk, time in a person's personal
space, minimum distance, stalled time), with Hall's proxemic zones (intimate < 0.45 m, personal 0.45-1.2 m,
the radii of navmet's ``personal_disturbance``, srl-freiburg/navmet). navmet measures them between point agents
(centre to centre) and counts intrusions per person and frame; here agents have bodies, and a centre distance
under 0.45 m is already a collision (radii 0.35 + 0.3 m), so the zones are measured between the bodies
(centre distance minus both radii), and reported as time [s] with the nearest pedestrian in the zone.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np

from dynoslam_backend.forecast import cvm_forecast
from dynoslam_backend.graph import BackendConfig
from dynoslam_backend.inputs import OdometryInput, StepInput
from dynoslam_backend.slam import DynamicSlam, PedestrianEstimate
from dynoslam_backend.tracking import SweepTracker
from dynoslam_common.agent_ids import Association
from dynoslam_common.forecasts import PedestrianForecast, static_obstacle
from dynoslam_common.metrics import MeanInterval, Percentiles, mean_interval, rate_interval
from dynoslam_common.records import NOT_STORED
from dynoslam_experiments.slam_evaluation import association_view, detections_input
from dynoslam_planner.forecast_age import shifted
from dynoslam_planner.latency import SentCommand, pose_at
from dynoslam_planner.mpc import MpcPlanner, PlannerConfig, PlanStatus
from dynoslam_predictor.histories import HistoryBuffer
from dynoslam_sim.scenario import Scenario, ScenarioConfig, generate_scenario
from dynoslam_sim.sensors import SensorConfig
from dynoslam_sim.simulation import GroundTruth, Simulation, SimulationConfig, Status

PERCEPTIONS = ('ground_truth', 'slam')
PREDICTORS = ('none', 'cvm', 'learned')  # learned: a forecaster passed to run_episode
HISTORY_LENGTH = 8  # perceived positions kept per pedestrian for a learned forecaster (the shipped models read 6)

PlannerForecaster = Callable[[list[int], np.ndarray, np.ndarray | None, int], list[PedestrianForecast]]
"""(ids, histories (P, L, 2) NaN-padded, robot history (L, 2) or None, horizon) -> one obstacle per id."""


@dataclass(frozen=True)
class ClosedLoopConfig:
    """What perceives, what forecasts, and the thresholds of the outcome."""

    perception: str = 'slam'
    predictor: str = 'cvm'
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)  # family, reaction of the crowd
    pedestrians: int | None = None  # crowd size; None: the scenario's uniform draw (1-15)
    max_duration: float = 25.0  # [s]
    command_delay_ticks: int = 1  # a command takes effect this many ticks after the state it was planned from
    collision_distance: float = 0.65  # centre distance, robot + pedestrian radii [m]
    near_miss_distance: float = 0.8  # [m]
    sensor_range: float = 10.0  # ground-truth perception sees what the sensor would [m]
    intimate_space: float = 0.45  # Hall's intimate zone, between the bodies [m]
    personal_space: float = 1.2  # Hall's personal zone (0.45-1.2 m), between the bodies [m]
    stall_speed: float = 0.1  # slower than this (true speed over a tick) counts as stalled [m/s]
    association: Association = Association.IDS  # none: the sensor gives no ids, the backend associates (slam only)

    def __post_init__(self) -> None:
        if self.perception not in PERCEPTIONS or self.predictor not in PREDICTORS:
            raise ValueError(f'perception must be one of {PERCEPTIONS}, predictor one of {PREDICTORS}')
        if self.association is not Association.IDS and self.perception != 'slam':
            raise ValueError('a sensor without ids needs the slam perception (ground truth knows every id)')


@dataclass(frozen=True)
class Trajectory:
    """What happened in an episode, for figures: true positions per tick [m]."""

    robot: np.ndarray  # (S, 2)
    pedestrians: np.ndarray  # (S, A, 2)
    goal: np.ndarray  # (2,)


@dataclass(frozen=True)
class ClosedLoopEpisode:
    """The outcome of one closed-loop episode.

    All from the true states at every 0.1 s tick, with the thresholds of ``ClosedLoopConfig``:

    - ``success``: the true pose reached the goal radius before ``max_duration`` (collisions do not end an
      episode, as in CrowdNav's success rate they are counted apart: an episode can succeed and collide);
      ``perceived_goal_reached`` also counts a perceived pose inside the goal radius; ``timeout``: neither;
    - ``collision`` / ``near_miss``: the smallest true centre distance to any pedestrian (``min_distance``)
      below ``collision_distance`` (the radii touch) / ``near_miss_distance``;
    - ``time_to_goal``: simulated time at the goal (NaN unless reached); ``path_length``: the true path's length;
    - ``jerk``: mean norm of the third time derivative of the true position (finite differences over ticks,
      m/s³; SocNavBench's and Arena-Bench's smoothness measure);
    - ``intimate_time`` / ``personal_time``: time the gap between the robot's and the nearest pedestrian's
      bodies (centre distance minus both radii) spent under ``intimate_space`` (0.45 m) / in
      [``intimate_space``, ``personal_space``) (0.45-1.2 m), Hall's proxemic zones as social-navigation
      benchmarks use them (each tick's sample stands for the tick period after it);
    - ``stalled_time``: time the robot's true speed over a tick was below ``stall_speed`` (frozen robot);
    - ``fallbacks``: planner ticks whose solve was not optimal (the planner then executes a fallback command).
    """

    seed: int
    pedestrians: int
    status: Status  # GOAL_REACHED, TIMEOUT or DIVERGED
    success: bool
    perceived_goal_reached: bool
    collision: bool
    near_miss: bool
    min_distance: float  # [m], inf without pedestrians
    time_to_goal: float  # [s], NaN unless the goal was reached
    path_length: float  # [m]
    fallbacks: int  # planner ticks whose solve was not optimal
    jerk: float  # [m/s³] mean norm, NaN under 4 ticks
    intimate_time: float  # [s]
    personal_time: float  # [s]
    stalled_time: float  # [s]
    solve_times_s: list[float] = field(metadata=NOT_STORED)
    trajectory: Trajectory | None = field(default=None, metadata=NOT_STORED, compare=False)

    @property
    def timeout(self) -> bool:
        return self.status is Status.TIMEOUT


@dataclass(frozen=True)
class ClosedLoopSummary:
    """Episodes of one configuration: rates and means with 95 % intervals, distances, planner latency.

    Rates (success, collision, near miss, timeout) carry Wilson score intervals (``rate_interval``: honest at
    0 or 100 % over few episodes), the other means Student-t intervals over episodes (``mean_interval``);
    ``ClosedLoopEpisode`` defines each metric. The seeds of the failing episodes are listed per failure.
    """

    episodes: int
    success: MeanInterval
    perceived_goal_reached: MeanInterval
    collision: MeanInterval
    near_miss: MeanInterval
    timeout: MeanInterval
    time_to_goal: MeanInterval  # [s] over the successful episodes
    path_length: MeanInterval  # [m]
    fallbacks: MeanInterval  # per episode
    min_distance_median: float  # [m] over episodes with pedestrians
    min_distance_worst: float
    failed_seeds: list[int]
    collision_seeds: list[int]
    planner_solve_ms: Percentiles | None  # pooled over every tick
    min_distance: MeanInterval | None = None  # [m] mean over episodes with pedestrians
    jerk: MeanInterval | None = None  # [m/s³]
    intimate_time: MeanInterval | None = None  # [s] per episode
    personal_time: MeanInterval | None = None  # [s] per episode
    stalled_time: MeanInterval | None = None  # [s] per episode
    timeout_seeds: list[int] = field(default_factory=list)


def true_pedestrians(truth: GroundTruth, sensor_range: float) -> list[PedestrianEstimate]:
    """Pedestrians within range as exact estimates (zero covariance)."""
    robot = np.array(truth.robot_pose[:2])
    zero = np.zeros((2, 2))
    return [
        PedestrianEstimate(int(i), p.copy(), zero, v.copy(), zero, zero, True)
        for i, p, v in zip(truth.ids, truth.positions, truth.velocities, strict=True)
        if np.hypot(*(p - robot)) <= sensor_range
    ]


def planner_obstacles(
    pedestrians: list[PedestrianEstimate], config: ClosedLoopConfig, dt: float
) -> list[PedestrianForecast]:
    """Forecast of every pedestrian over the planner's horizon."""
    horizon = config.planner.horizon
    obstacles = []
    for pedestrian in pedestrians:
        forecast = None
        if config.predictor == 'cvm':
            forecast = cvm_forecast(pedestrian, horizon, dt, config.backend.forecast_acceleration_density, dt)
        if forecast is not None:
            obstacles.append(forecast)
        else:  # no forecast (or no velocity yet): where it is now
            obstacles.append(
                PedestrianForecast(
                    pedestrian.pedestrian,
                    dt,
                    np.tile(pedestrian.position, (horizon, 1)),
                    np.tile(pedestrian.position_covariance, (horizon, 1, 1)),
                )
            )
    return obstacles


def path_length(path: np.ndarray) -> float:
    """Length of a (S, 2) polyline [m]."""
    return float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))) if len(path) > 1 else 0.0


def mean_jerk(path: np.ndarray, dt: float) -> float:
    """Mean norm of the third finite difference of (S, 2) positions over dt³ [m/s³]; NaN with fewer than 4."""
    if len(path) < 4:
        return float('nan')
    return float(np.mean(np.linalg.norm(np.diff(path, n=3, axis=0), axis=1)) / dt**3)


def time_within(gaps: np.ndarray, low: float, high: float, dt: float) -> float:
    """Time [s] of the (S,) per-tick samples in [low, high), each standing for ``dt``."""
    gaps = np.asarray(gaps, dtype=float)
    return float(dt * np.count_nonzero((gaps >= low) & (gaps < high)))


def stalled_time(path: np.ndarray, dt: float, speed: float) -> float:
    """Time [s] of the ticks of a (S, 2) path whose displacement over ``dt`` is slower than ``speed``."""
    if len(path) < 2:
        return 0.0
    return float(dt * np.count_nonzero(np.linalg.norm(np.diff(path, axis=0), axis=1) < speed * dt))


def body_gap(truth: GroundTruth, scenario: Scenario) -> float:
    """Smallest distance between the robot's body and a pedestrian's [m] (centres minus radii); inf if none."""
    if len(truth.positions) == 0:
        return float('inf')
    centres = np.hypot(*(truth.positions - np.array(truth.robot_pose[:2])).T)
    return float(np.min(centres - scenario.radii) - scenario.robot_radius)


def post_obstacles(
    slam: DynamicSlam | None, truth: GroundTruth, config: ClosedLoopConfig, dt: float
) -> list[PedestrianForecast]:
    """The static landmarks within sensor range as standing obstacles: the backend's estimates with their
    covariance (SLAM perception) or the true posts, exactly (ground truth)."""
    horizon, robot = config.planner.horizon, np.array(truth.robot_pose[:2])
    if slam is not None:
        return [
            static_obstacle(e.landmark, e.position, horizon, dt, e.covariance)
            for e in slam.landmark_estimates()
            if np.hypot(*(e.position - robot)) <= config.sensor_range
        ]
    return [
        static_obstacle(int(i), p, horizon, dt)
        for i, p in zip(truth.landmark_ids, truth.landmarks, strict=True)
        if np.hypot(*(p - robot)) <= config.sensor_range
    ]


def run_episode(
    seed: int,
    config: ClosedLoopConfig,
    make_forecaster: Callable[[], PlannerForecaster] | None = None,
    keep_trajectory: bool = False,
) -> ClosedLoopEpisode:
    """One seeded episode in closed loop; outcome, distances and planner timing.

    With ``predictor == 'learned'``, ``make_forecaster()`` gives the forecaster of the perceived histories.
    ``keep_trajectory`` adds the true robot path (S, 2), pedestrian positions (S, A, 2) and goal (for figures).
    """
    if (config.predictor == 'learned') != (make_forecaster is not None):
        raise ValueError("a forecaster goes with predictor 'learned' and only with it")
    forecaster = make_forecaster() if make_forecaster else None
    scenario = generate_scenario(seed, config.scenario, config.pedestrians)
    sensors = SensorConfig(association=config.association)
    sim = Simulation(scenario, SimulationConfig(max_duration=config.max_duration, sensors=sensors))
    planner = MpcPlanner(config.planner)
    slam = DynamicSlam(config.backend, scenario.robot_start) if config.perception == 'slam' else None
    tracker = SweepTracker(association_view(sensors)) if config.association is Association.NONE else None
    dt = sim.tick_period_ns * 1e-9
    histories = HistoryBuffer(HISTORY_LENGTH, dt)  # a learned forecaster's: the motion_predictor node's buffer
    observation, odometry = sim.observe(), None
    command = (0.0, 0.0)
    # The node graph plans from the estimate of the last tick and its command reaches the simulator a tick later
    # (measured: forecasts 100 ms old at the planner, `dynoslam graph-eval`); ``command_delay_ticks`` = 1 (the
    # default) models it, and the plan starts from the pose carried over the queued commands with the forecasts
    # shifted as long, as the node does (dynoslam_planner.latency). The first command is a stop, as the graph's
    # simulator with a planner stands until the planner's first command. On seeds 6000-6049 with SLAM and the
    # stochastic GAT (Dec 24): in-process 96 % success (collisions 2), the graph 98 % (1) in two runs, fallbacks
    # 1.00 against 0.78 and 1.38 per episode (docs/results/graph_eval.md); without ids 96 % (0) against 98 and
    # 100 % (0).
    planned: list[tuple[float, float]] = [(0.0, 0.0)] * config.command_delay_ticks
    distances, solve_times, fallbacks, path = [], [], 0, [np.array(scenario.robot_start[:2])]
    crowd, gaps = [], []
    believed_at_goal = False  # the perceived pose was within the goal radius (SLAM drift shows here)
    while True:
        truth = observation.ground_truth
        distances.append(_closest(truth))
        gaps.append(body_gap(truth, scenario))
        crowd.append(np.array(truth.positions))
        if sim.status is not Status.RUNNING:
            break
        if slam is None:
            pose, pedestrians = np.array(truth.robot_pose), true_pedestrians(truth, config.sensor_range)
        else:
            measured = (
                None
                if odometry is None
                else OdometryInput(
                    odometry.speed, odometry.angular_speed, odometry.speed_std, odometry.angular_speed_std
                )
            )
            step_input = StepInput(observation.time_ns, measured, detections_input(observation.detections))
            estimate = slam.update(step_input) if tracker is None else tracker.update(slam, step_input)
            pose, pedestrians = estimate.robot_pose, slam.confirmed(estimate)  # what the node publishes
        believed_at_goal |= bool(np.hypot(*(pose[:2] - scenario.robot_goal)) < sim.config.goal_radius)
        if forecaster is None:
            obstacles = planner_obstacles(pedestrians, config, dt)
        else:
            histories.add(observation.time_ns, {p.pedestrian: p.position for p in pedestrians}, np.array(pose[:2]))
            ids, history = histories.history(dt)
            obstacles = [] if history is None else forecaster(ids, history.positions, history.robot,
                                                                config.planner.horizon)
        if scenario.landmarks_are_obstacles:
            obstacles = obstacles + post_obstacles(slam, truth, config, dt)
        # Plan from the instant the new command starts at, as the node does: the pose carried forward over the
        # queued commands, the forecasts shifted by as long (dynoslam_planner.latency).
        queued = [SentCommand(i * dt, *c) for i, c in enumerate(planned)]
        start = pose_at(pose, 0.0, queued, len(planned) * dt)
        aged = [shifted(o, len(planned) * dt, dt, config.planner.horizon) for o in obstacles]
        plan = planner.plan(start, scenario.robot_goal, aged, planned[-1] if planned else command)
        solve_times.append(plan.solve_time_s)
        fallbacks += plan.status is not PlanStatus.OPTIMAL
        planned.append((plan.speed, plan.angular_speed))
        command = planned.pop(0)  # with a delay, the command planned ``command_delay_ticks`` ticks ago
        odometry = sim.advance(*command)
        observation = sim.observe()
        path.append(np.array(observation.ground_truth.robot_pose[:2]))
    minimum = float(np.min(distances)) if distances else float('inf')
    success = sim.status is Status.GOAL_REACHED
    collision, near_miss = proximity(minimum, config)
    path_array = np.array(path)
    trajectory = Trajectory(path_array, np.array(crowd), np.array(scenario.robot_goal))
    ticks = np.array(gaps[:-1])  # the last sample ends the episode: it stands for no time
    return ClosedLoopEpisode(
        seed=seed,
        pedestrians=scenario.num_pedestrians,
        status=sim.status,
        success=success,
        perceived_goal_reached=believed_at_goal or success,
        collision=collision,
        near_miss=near_miss,
        min_distance=minimum,
        time_to_goal=sim.time_ns * 1e-9 if success else float('nan'),
        path_length=path_length(path_array),
        fallbacks=fallbacks,
        jerk=mean_jerk(path_array, dt),
        intimate_time=time_within(ticks, -np.inf, config.intimate_space, dt),
        personal_time=time_within(ticks, config.intimate_space, config.personal_space, dt),
        stalled_time=stalled_time(path_array, dt, config.stall_speed),
        solve_times_s=solve_times,
        trajectory=trajectory if keep_trajectory else None,
    )


def proximity(min_distance: float, config: ClosedLoopConfig) -> tuple[bool, bool]:
    """(collision, near miss) of an episode from its smallest robot-pedestrian centre distance [m].

    The one definition of both outcomes: the in-process loop and the node graph's evaluation (graph_scoring) use it.
    """
    return min_distance < config.collision_distance, min_distance < config.near_miss_distance


def _closest(truth: GroundTruth) -> float:
    if len(truth.positions) == 0:
        return float('inf')
    return float(np.min(np.hypot(*(truth.positions - np.array(truth.robot_pose[:2])).T)))


def summarize(results: list[ClosedLoopEpisode]) -> ClosedLoopSummary:
    """Rates over episodes, distance statistics and pooled planner latency."""

    def over(value: Callable[[ClosedLoopEpisode], float]) -> MeanInterval:
        return mean_interval([float(value(r)) for r in results])

    def rate(outcome: Callable[[ClosedLoopEpisode], bool]) -> MeanInterval:
        return rate_interval([bool(outcome(r)) for r in results])

    minimum = np.array([r.min_distance for r in results])
    finite = minimum[np.isfinite(minimum)]
    return ClosedLoopSummary(
        episodes=len(results),
        success=rate(lambda r: r.success),
        perceived_goal_reached=rate(lambda r: r.perceived_goal_reached),
        collision=rate(lambda r: r.collision),
        near_miss=rate(lambda r: r.near_miss),
        timeout=rate(lambda r: r.timeout),
        time_to_goal=over(lambda r: r.time_to_goal),
        path_length=over(lambda r: r.path_length),
        fallbacks=over(lambda r: r.fallbacks),
        min_distance_median=float(np.median(finite)) if len(finite) else float('nan'),
        min_distance_worst=float(finite.min()) if len(finite) else float('nan'),
        failed_seeds=[r.seed for r in results if not r.success],
        collision_seeds=[r.seed for r in results if r.collision],
        planner_solve_ms=Percentiles.of([t for r in results for t in r.solve_times_s], 1e3),
        min_distance=mean_interval(list(finite)),
        jerk=over(lambda r: r.jerk),
        intimate_time=over(lambda r: r.intimate_time),
        personal_time=over(lambda r: r.personal_time),
        stalled_time=over(lambda r: r.stalled_time),
        timeout_seeds=[r.seed for r in results if r.timeout],
    )


SUCCESS_WITHIN = 0.01
"""The goal of SLAM perception: a success rate at most 1 point below ground-truth perception's, same seeds."""


class GapVerdict(enum.Enum):
    """How a success-rate gap compares with the goal."""

    ESTABLISHED = 'met, established'  # the whole 95 % interval of the difference within the goal
    MET = 'met'  # the measured difference within the goal, its interval not
    NOT_MET = 'not met'


@dataclass(frozen=True)
class SuccessGap:
    """Success of a perception minus that of a reference on the same seeds, paired per seed."""

    difference: MeanInterval  # mean of (success - reference success) per seed, Student-t 95 % interval
    seeds: int
    only_reference: list[int]  # seeds only the reference succeeded on
    only_perception: list[int]  # seeds only the perception succeeded on
    within: float = SUCCESS_WITHIN

    @property
    def verdict(self) -> GapVerdict:
        if self.difference.low >= -self.within - 1e-12:
            return GapVerdict.ESTABLISHED
        return GapVerdict.MET if self.difference.mean >= -self.within - 1e-12 else GapVerdict.NOT_MET


def success_by_seed(summary: ClosedLoopSummary, seeds: range) -> dict[int, bool]:
    """Each seed's success from a summary of those seeds (its ``failed_seeds``)."""
    failed = set(summary.failed_seeds)
    return {seed: seed not in failed for seed in seeds}


def success_gap(
    perception: Mapping[int, bool], reference: Mapping[int, bool], within: float = SUCCESS_WITHIN
) -> SuccessGap:
    """The paired success difference over the seeds both ran (pairing removes the seeds' shared difficulty:
    both fail the hard seeds, so the interval is much narrower than the two rates' intervals side by side)."""
    seeds = sorted(perception.keys() & reference.keys())
    if not seeds:
        raise ValueError('no seed in common')
    differences = [float(perception[s]) - float(reference[s]) for s in seeds]
    return SuccessGap(
        mean_interval(differences),
        len(seeds),
        [s for s in seeds if reference[s] and not perception[s]],
        [s for s in seeds if perception[s] and not reference[s]],
        within,
    )
