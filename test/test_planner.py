"""The MPC planner core without ROS: goal reaching, avoidance, covariance, fallbacks, bad input, silence."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from dynoslam_common.forecasts import PedestrianForecast
from dynoslam_experiments import bench_planner as bench
from dynoslam_planner import mpc
from dynoslam_planner.mpc import MpcPlanner, Plan, PlannerConfig, PlanStatus, chi2_quantile_2dof

CONFIG = PlannerConfig()
CLEARANCE = CONFIG.robot_radius + CONFIG.pedestrian_radius  # 0.65 m
GOAL = (6.0, 0.0)


@pytest.fixture(scope='module')
def planner() -> MpcPlanner:
    """One planner for the module (the NLP is built once); each test starts with a reset."""
    return MpcPlanner(CONFIG)


def assert_valid(plan: Plan, config: PlannerConfig = CONFIG) -> None:
    """Finite command within limits, a finite trajectory of the right shape."""
    assert math.isfinite(plan.speed) and math.isfinite(plan.angular_speed)
    assert 0.0 <= plan.speed <= config.max_speed
    assert abs(plan.angular_speed) <= config.max_angular_speed + 1e-12
    assert plan.status in tuple(PlanStatus)
    assert plan.trajectory.shape == (config.horizon + 1, 3)
    assert np.isfinite(plan.trajectory).all()
    assert plan.solve_time_s >= 0.0


def static(position: tuple[float, float], variance: float = 0.0, steps: int = CONFIG.horizon) -> PedestrianForecast:
    """A standing pedestrian with a constant isotropic position variance."""
    return PedestrianForecast(0, 0.1, np.tile(position, (steps, 1)), np.tile(variance * np.eye(2), (steps, 1, 1)))


def drive(planner: MpcPlanner, obstacles: list[PedestrianForecast], ticks: int = 80) -> tuple[list[Plan], np.ndarray]:
    """Closed loop with a perfect unicycle; stops within 0.3 m of the goal. Returns the plans and the poses."""
    planner.reset()
    pose, command = np.zeros(3), (0.0, 0.0)
    plans, poses = [], [pose.copy()]
    for _ in range(ticks):
        plan = planner.plan(pose, GOAL, obstacles, command)
        assert_valid(plan)
        plans.append(plan)
        command = (plan.speed, plan.angular_speed)
        pose = pose + CONFIG.dt * np.array([plan.speed * math.cos(pose[2]), plan.speed * math.sin(pose[2]), 0.0])
        pose[2] += CONFIG.dt * plan.angular_speed
        poses.append(pose.copy())
        if math.dist(pose[:2], GOAL) < 0.3:
            break
    return plans, np.array(poses)


def min_distance(poses: np.ndarray, position: tuple[float, float]) -> float:
    return float(np.linalg.norm(poses[:, :2] - np.array(position), axis=1).min())


def test_chi2_quantile() -> None:
    assert chi2_quantile_2dof(0.95) == pytest.approx(5.991, abs=1e-3)
    assert chi2_quantile_2dof(0.39346934) == pytest.approx(1.0, abs=1e-6)  # 1 sigma in 2-D


def test_inflated_ellipse_is_exact_for_zero_and_circular_covariance(planner: MpcPlanner) -> None:
    radius = CLEARANCE + CONFIG.safety_margin
    sigma2 = 0.04
    ellipses = planner._ellipses(np.zeros((2, 1, 2)), np.array([np.zeros((1, 2, 2)), [sigma2 * np.eye(2)]]))
    np.testing.assert_allclose(ellipses.inverse[0, 0], [1 / radius**2, 0.0, 1 / radius**2])
    semi_axis = math.sqrt(chi2_quantile_2dof(CONFIG.confidence) * sigma2) + radius
    np.testing.assert_allclose(ellipses.inverse[1, 0], [1 / semi_axis**2, 0.0, 1 / semi_axis**2])
    np.testing.assert_allclose(ellipses.max_radius[:, 0], [radius, semi_axis])


def test_inflated_ellipse_contains_the_minkowski_sum(planner: MpcPlanner) -> None:
    """Boundary points of (chi^2 ellipse + radius disk) of an elongated, rotated covariance are inside."""
    radius = CLEARANCE + CONFIG.safety_margin
    rotation = np.array([[math.cos(0.7), -math.sin(0.7)], [math.sin(0.7), math.cos(0.7)]])
    covariance = rotation @ np.diag([0.5, 0.01]) @ rotation.T
    inverse = planner._ellipses(np.zeros((1, 1, 2)), covariance[None, None]).inverse[0, 0]
    matrix = np.array([[inverse[0], inverse[1]], [inverse[1], inverse[2]]])
    chi2 = chi2_quantile_2dof(CONFIG.confidence)
    angles = np.linspace(0, 2 * math.pi, 720, endpoint=False)
    directions = np.column_stack([np.cos(angles), np.sin(angles)])
    # support point of the chi^2 ellipse in each direction, pushed out by the radius along it
    support = (chi2 * covariance @ directions.T).T / np.sqrt(
        np.einsum('ij,jk,ik->i', directions, chi2 * covariance, directions)
    )[:, None]
    points = support + radius * directions
    assert (np.einsum('ij,jk,ik->i', points, matrix, points) <= 1.0 + 1e-9).all()


def test_half_plane_of_a_guess_inside_lies_outside_the_ellipse() -> None:
    """The tangent half-plane used where the guess is inside an ellipse is a subset of its outside."""
    rng = np.random.default_rng(1)
    means = rng.uniform(-2.0, 2.0, (20, 1, 2))
    factors = rng.normal(size=(20, 1, 2, 2))
    shapes = factors @ factors.swapaxes(-1, -2) + 0.2 * np.eye(2)
    inverse = np.linalg.inv(shapes)
    params = np.concatenate([means, inverse[..., 0, :1], inverse[..., 0, 1:], inverse[..., 1, 1:]], axis=-1)
    directions = rng.normal(size=(20, 2))
    depth = np.sqrt(np.einsum('ij,ijk,ik->i', directions, inverse[:, 0], directions))
    guesses = means[:, 0] + rng.uniform(0.0, 0.99, (20, 1)) * directions / depth[:, None]  # inside
    guesses[0] = means[0, 0]  # on the mean: projected towards the origin
    linear = mpc._linearization(guesses, params)
    assert (linear[..., 0] == 0.0).all()  # all inside: half-planes
    points = rng.uniform(-6.0, 6.0, (2000, 2))
    for i in range(20):
        normal, mean = linear[i, 0, 1:], means[i, 0]
        on_free_side = points[(points - mean) @ normal >= 1.0]
        offsets = on_free_side - mean
        assert (np.einsum('ij,jk,ik->i', offsets, inverse[i, 0], offsets) >= 1.0 - 1e-9).all()


def test_free_space_goal_reached(planner: MpcPlanner) -> None:
    plans, poses = drive(planner, [])
    assert math.dist(poses[-1, :2], GOAL) < 0.3
    assert len(plans) <= 60  # 6 m at up to 1.8 m/s, with acceleration smoothing
    assert all(plan.status is PlanStatus.OPTIMAL for plan in plans)


def test_obstacle_ahead_is_avoided_and_goal_reached(planner: MpcPlanner) -> None:
    pedestrian = (3.0, 0.0)  # on the straight line to the goal
    plans, poses = drive(planner, [static(pedestrian)])
    assert min_distance(poses, pedestrian) >= CLEARANCE
    assert math.dist(poses[-1, :2], GOAL) < 0.3
    assert all(plan.status is PlanStatus.OPTIMAL for plan in plans)


def test_larger_covariance_keeps_a_larger_distance(planner: MpcPlanner) -> None:
    pedestrian = (3.0, 0.3)
    _, certain = drive(planner, [static(pedestrian)])
    _, uncertain = drive(planner, [static(pedestrian, variance=0.1)])
    assert math.dist(uncertain[-1, :2], GOAL) < 0.3
    growth = math.sqrt(chi2_quantile_2dof(CONFIG.confidence) * 0.1)  # 0.32 m for the 1-sigma ellipse
    assert min_distance(uncertain, pedestrian) > min_distance(certain, pedestrian) + 0.6 * growth


def test_pedestrian_already_inside_its_ellipse_still_gives_a_plan(planner: MpcPlanner) -> None:
    """Slack: the robot starts inside the inflated ellipse (not in collision) and plans its way out."""
    planner.reset()
    plan = planner.plan((0.0, 0.0, 0.0), GOAL, [static((0.0, 1.0), variance=0.3)])
    assert_valid(plan)
    assert plan.status is PlanStatus.OPTIMAL, plan.message


def test_surrounded_robot_falls_back_then_recovers(planner: MpcPlanner) -> None:
    planner.reset()
    angles = np.linspace(0.0, 2 * math.pi, 6, endpoint=False)
    crowd = [static((0.5 * math.cos(a), 0.5 * math.sin(a))) for a in angles]  # all closer than 0.65 m
    plan = planner.plan((0.0, 0.0, 0.0), GOAL, crowd, (1.0, 0.2))
    assert_valid(plan)
    assert plan.status is PlanStatus.FALLBACK
    assert plan.speed == 0.0
    assert abs(plan.angular_speed) == pytest.approx(CONFIG.max_angular_speed)
    assert 'collision' in plan.message
    np.testing.assert_allclose(plan.trajectory[:, :2], 0.0)  # the braking rollout turns on the spot
    again = planner.plan((0.0, 0.0, 0.0), GOAL, [], (0.0, plan.angular_speed))
    assert_valid(again)
    assert again.status is PlanStatus.OPTIMAL


def test_fallback_turns_away_from_the_nearest_pedestrian(planner: MpcPlanner) -> None:
    planner.reset()
    left = planner.plan((0.0, 0.0, 0.0), GOAL, [static((0.3, 0.3))])  # in collision, ahead on the left
    right = planner.plan((0.0, 0.0, 0.0), GOAL, [static((0.3, -0.3))])
    assert (left.status, right.status) == (PlanStatus.FALLBACK, PlanStatus.FALLBACK)
    assert left.angular_speed < 0.0 < right.angular_speed


class _FailingSolver:
    """Stands in for the CasADi solver: raises, or returns NaN while claiming success."""

    def __init__(self, mode: str) -> None:
        self.mode = mode

    def __call__(self, **kwargs: np.ndarray) -> dict[str, np.ndarray]:
        if self.mode == 'raise':
            raise RuntimeError('Error in Function::call for mpc: nlp_hess_l failed')
        return {'x': np.full(len(kwargs['x0']), np.nan)}

    def stats(self) -> dict[str, object]:
        return {'success': True, 'iter_count': 3, 'return_status': 0}


@pytest.mark.parametrize('mode', ['raise', 'nan'])
def test_solver_failure_falls_back_then_recovers(
    planner: MpcPlanner, monkeypatch: pytest.MonkeyPatch, mode: str
) -> None:
    planner.reset()
    working = planner._nlp
    monkeypatch.setattr(planner, '_nlp', dataclasses.replace(working, solver=_FailingSolver(mode)))
    plan = planner.plan((0.0, 0.0, 0.0), GOAL, [static((2.0, 0.5))], (1.0, 0.0))
    assert_valid(plan)
    assert plan.status is PlanStatus.FALLBACK
    assert plan.speed == 0.0
    assert plan.angular_speed == -CONFIG.max_angular_speed  # the pedestrian is ahead on the left: turn right
    assert 'solver' in plan.message
    monkeypatch.setattr(planner, '_nlp', working)
    again = planner.plan((0.0, 0.0, plan.angular_speed * CONFIG.dt), GOAL, [static((2.0, 0.5))], (0.0, 0.0))
    assert again.status is PlanStatus.OPTIMAL


def test_iteration_limit_gives_a_fallback() -> None:
    limited = MpcPlanner(dataclasses.replace(CONFIG, max_iterations=1))
    plan = limited.plan((0.0, 0.0, 0.0), GOAL, [static((1.5, 0.0))])
    assert_valid(plan)
    assert plan.status is PlanStatus.FALLBACK
    assert 'solver failed' in plan.message


@pytest.mark.parametrize(
    ('pose', 'obstacle', 'reason'),
    [
        (
            (0.0, 0.0, 0.0),
            PedestrianForecast(0, 0.1, np.full((20, 2), np.nan), np.zeros((20, 2, 2))),
            'non-finite forecast',
        ),
        (
            (0.0, 0.0, 0.0),
            PedestrianForecast(0, 0.1, np.ones((20, 2)), np.full((20, 2, 2), np.inf)),
            'non-finite forecast',
        ),
        ((np.nan, 0.0, 0.0), static((2.0, 0.0)), 'non-finite pose'),
    ],
)
def test_non_finite_input_gives_a_fallback(
    planner: MpcPlanner, pose: tuple[float, float, float], obstacle: PedestrianForecast, reason: str
) -> None:
    plan = planner.plan(pose, GOAL, [static((3.0, 2.0)), obstacle])
    assert_valid(plan)
    assert plan.status is PlanStatus.FALLBACK
    assert reason in plan.message
    assert plan.speed == 0.0


def test_non_finite_current_command_counts_as_zero(planner: MpcPlanner) -> None:
    planner.reset()
    plan = planner.plan((0.0, 0.0, 0.0), GOAL, [], (math.nan, math.inf))
    assert_valid(plan)
    assert plan.status is PlanStatus.OPTIMAL


def test_wrong_shapes_raise(planner: MpcPlanner) -> None:
    with pytest.raises(ValueError, match='obstacle 0'):
        planner.plan(
            (0.0, 0.0, 0.0), GOAL, [PedestrianForecast(0, 0.1, np.zeros((5, 2)), np.zeros((5, 2, 2)))]
        )  # T < horizon
    with pytest.raises(ValueError, match='obstacle 0'):
        planner.plan((0.0, 0.0, 0.0), GOAL, [PedestrianForecast(0, 0.1, np.zeros((20, 2)), np.zeros((20, 2)))])


def test_long_forecasts_and_many_pedestrians() -> None:
    """T > horizon is cut; beyond max_pedestrians the nearest are kept and still avoided."""
    config = dataclasses.replace(CONFIG, max_pedestrians=3)
    few = MpcPlanner(config)
    far = [static((x, 4.0), steps=40) for x in np.linspace(-3.0, 9.0, 12)]
    plan = few.plan((0.0, 0.0, 0.0), GOAL, [*far, static((1.2, 0.0), steps=40)])
    assert_valid(plan, config)
    assert plan.status is PlanStatus.OPTIMAL
    clearance = np.linalg.norm(plan.trajectory[:, :2] - np.array([1.2, 0.0]), axis=1).min()
    assert clearance >= CLEARANCE


def test_commands_within_limits_in_random_crowds(planner: MpcPlanner) -> None:
    rng = np.random.default_rng(3)
    positions, velocities = bench.scene(rng, 15)
    planner.reset()
    pose, command = np.zeros(3), (0.0, 0.0)
    for _ in range(30):
        plan = planner.plan(pose, GOAL, bench.forecasts(positions, velocities, CONFIG.horizon, CONFIG.dt), command)
        assert_valid(plan)
        command = (plan.speed, plan.angular_speed)
        pose = pose + CONFIG.dt * np.array([plan.speed * math.cos(pose[2]), plan.speed * math.sin(pose[2]), 0.0])
        pose[2] += CONFIG.dt * plan.angular_speed
        positions = positions + CONFIG.dt * velocities


def test_solver_is_silent(capfd: pytest.CaptureFixture[str]) -> None:
    quiet = MpcPlanner(CONFIG)
    quiet.plan((0.0, 0.0, 0.0), GOAL, [static((3.0, 0.2), variance=0.05)])
    quiet.plan((0.0, 0.0, 0.0), GOAL, [static((3.0, 0.2), variance=0.05)], (1.0, 0.0))
    captured = capfd.readouterr()
    assert captured.out == '' and captured.err == ''


def test_bench_reports_latency() -> None:
    result = bench.run(5, 12, 0, CONFIG)
    assert set(result) == {'median_ms', 'p95_ms', 'max_ms', 'fallbacks'}
    assert all(math.isfinite(value) for value in result.values())
    assert 0.0 < result['median_ms'] <= result['p95_ms'] <= result['max_ms']


def test_within_the_stop_radius_the_plan_is_a_stop(planner: MpcPlanner) -> None:
    """The node and the in-process closed loop stop on the same rule: the estimated pose within stop_radius."""
    radius = planner.config.stop_radius
    at_goal = planner.plan((GOAL[0] - 0.9 * radius, GOAL[1], 0.0), GOAL, [])
    assert at_goal.status is PlanStatus.GOAL_REACHED and (at_goal.speed, at_goal.angular_speed) == (0.0, 0.0)
    assert planner.at_goal((GOAL[0] - 0.9 * radius, GOAL[1], 0.0), GOAL)
    short = planner.plan((GOAL[0] - 1.5 * radius, GOAL[1], 0.0), GOAL, [])
    assert short.status is PlanStatus.OPTIMAL and short.speed > 0.0


def walking_down(x: float, start_y: float, speed: float) -> PedestrianForecast:
    """A certain forecast of a pedestrian walking in -y along x, from start_y at 0.1 s per step."""
    k = np.arange(1, CONFIG.horizon + 1)
    means = np.column_stack([np.full(len(k), x), start_y - speed * CONFIG.dt * k])
    return PedestrianForecast(0, CONFIG.dt, means, np.zeros((len(k), 2, 2)))


def test_a_pedestrian_forecast_to_cross_the_goal_after_the_arrival_does_not_hold_the_robot_off() -> None:
    """The constraints fade out at the goal: the robot stops there, so the steps after its arrival do not count.

    The pedestrian reaches the goal 2 s from now; the robot, 0.6 m short and facing it, needs about 0.5 s. With
    the relaxation the plan ends at the goal; with whole constraints it ends out of the pedestrian's way.
    """
    pose, goal, crossing = (5.4, 0.0, 0.0), GOAL, [walking_down(GOAL[0], 2.0, 1.0)]
    relaxed = MpcPlanner(CONFIG).plan(pose, goal, crossing, (1.0, 0.0))
    whole = MpcPlanner(dataclasses.replace(CONFIG, relax_at_goal=False)).plan(pose, goal, crossing, (1.0, 0.0))
    assert relaxed.status is PlanStatus.OPTIMAL and whole.status is PlanStatus.OPTIMAL
    assert math.dist(relaxed.trajectory[-1, :2], goal) < CONFIG.stop_radius
    assert math.dist(whole.trajectory[-1, :2], goal) > 0.5
    for plan in (relaxed, whole):  # before the arrival, both keep clear of the pedestrian
        distances = np.linalg.norm(plan.trajectory[1:, :2] - crossing[0].means, axis=1)
        arriving = np.linalg.norm(plan.trajectory[1:, :2] - np.array(goal), axis=1) > 2 * CONFIG.stop_radius
        assert (distances[arriving] >= CLEARANCE).all()
