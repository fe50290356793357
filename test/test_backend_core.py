"""The backend core without ROS: factors, tracks, priors, bad input, bounded window, recovery, forecasts."""

from __future__ import annotations

import itertools
import math
import re
from dataclasses import dataclass

import gtsam
import numpy as np
import pytest

from dynoslam_backend.factors import odometry_increment
from dynoslam_backend.forecast import cvm_forecast
from dynoslam_backend.graph import PRIOR_GATE, BackendConfig, LearnedPriorSteps, MotionPrior, VelocityPrior
from dynoslam_backend.inputs import DetectionsInput, OdometryInput, StepInput
from dynoslam_backend.keys import MAX_STEP, is_robot, pedestrian_of
from dynoslam_backend.slam import DynamicSlam, PedestrianEstimate
from dynoslam_backend.windowed import solve_window
from dynoslam_experiments.slam_evaluation import EvaluationConfig, evaluate_episode

DT = 0.1
TICK_NS = 100_000_000
SPEED_STD, TURN_STD, RANGE_STD, BEARING_STD = 0.05, 0.05, 0.05, 0.02


@dataclass
class Synthetic:
    """A robot on a constant twist and pedestrians on straight lines, measured with the reference noise."""

    inputs: list[StepInput]
    robot: np.ndarray  # (T, 3)
    pedestrians: np.ndarray  # (T, N, 2)


def synthetic(
    steps: int, velocities: np.ndarray, seed: int = 0, noise: float = 1.0, visible: np.ndarray | None = None
) -> Synthetic:
    """``velocities`` (N, 2) of pedestrians starting on a circle of 4 m around the origin; robot from (0, 0, 0)."""
    rng = np.random.default_rng(seed)
    count = len(velocities)
    angles = np.linspace(0, 2 * np.pi, count, endpoint=False)
    start = 4.0 * np.stack((np.cos(angles), np.sin(angles)), axis=1)
    pose, speed, turn = gtsam.Pose2(0.0, 0.0, 0.0), 0.8, 0.2
    robot, pedestrians, inputs = [], [], []
    for step in range(steps):
        if step > 0:
            pose = pose.compose(gtsam.Pose2.Expmap(np.array([speed * DT, 0.0, turn * DT])))
        positions = start + velocities * step * DT
        robot.append([pose.x(), pose.y(), pose.theta()])
        pedestrians.append(positions)
        local = np.array([pose.transformTo(p) for p in positions]).reshape(-1, 2)
        ranges = np.hypot(local[:, 0], local[:, 1]) + noise * rng.normal(0, RANGE_STD, count)
        bearings = np.arctan2(local[:, 1], local[:, 0]) + noise * rng.normal(0, BEARING_STD, count)
        seen = np.ones(count, dtype=bool) if visible is None else visible[step]
        detections = DetectionsInput(
            np.arange(1, count + 1)[seen],
            ranges[seen],
            bearings[seen],
            np.full(seen.sum(), RANGE_STD),
            np.full(seen.sum(), BEARING_STD),
        )
        odometry = (
            None
            if step == 0
            else OdometryInput(
                speed + noise * rng.normal(0, SPEED_STD), turn + noise * rng.normal(0, TURN_STD), SPEED_STD, TURN_STD
            )
        )
        inputs.append(StepInput(step * TICK_NS, odometry, detections))
    return Synthetic(inputs, np.array(robot), np.array(pedestrians))


def run(data: Synthetic, config: BackendConfig, priors=None) -> list:
    slam = DynamicSlam(config, tuple(data.robot[0]))
    return [slam.update(step, priors(step_index) if priors else None) for step_index, step in enumerate(data.inputs)]


def relative(pose: np.ndarray, position: np.ndarray) -> np.ndarray:
    return gtsam.Pose2(*pose).transformTo(position)


def lm_rmse(estimates: list, data: Synthetic, skip: int = 5) -> float:
    """Pedestrian error relative to the robot (what the sensor observes; the robot itself drifts freely)."""
    errors = [
        relative(e.robot_pose, p.position) - relative(data.robot[e.step], data.pedestrians[e.step][p.pedestrian - 1])
        for e in estimates[skip:]
        for p in e.pedestrians
        if p.detected
    ]
    return float(np.sqrt(np.mean(np.sum(np.square(errors), axis=1))))


def test_odometry_increment_is_the_unicycle_arc() -> None:
    odometry = OdometryInput(1.2, 0.6, SPEED_STD, TURN_STD)
    fine = gtsam.Pose2()
    for _ in range(10_000):  # the same twist integrated in tiny unicycle steps
        fine = fine.compose(gtsam.Pose2(1.2 * DT / 10_000, 0.0, 0.6 * DT / 10_000))
    arc = odometry_increment(odometry, DT)
    np.testing.assert_allclose([arc.x(), arc.y(), arc.theta()], [fine.x(), fine.y(), fine.theta()], atol=1e-6)


def test_without_pedestrians_the_robot_follows_its_odometry_and_grows_uncertain() -> None:
    data = synthetic(30, np.zeros((0, 2)), noise=0.0)
    estimates = run(data, BackendConfig())
    np.testing.assert_allclose([e.robot_pose for e in estimates], data.robot, atol=1e-6)
    traces = [np.trace(e.robot_covariance) for e in estimates]
    assert all(b > a for a, b in itertools.pairwise(traces))


@pytest.mark.parametrize('prior', [MotionPrior.NONE, MotionPrior.CVM])
def test_noiseless_measurements_are_recovered_exactly(prior: MotionPrior) -> None:
    data = synthetic(60, np.array([[1.0, 0.0], [0.0, -0.8], [0.5, 0.5]]), noise=0.0)
    estimates = run(data, BackendConfig(motion_prior=prior))
    assert lm_rmse(estimates, data, skip=0) < 1e-6
    np.testing.assert_allclose(estimates[-1].robot_pose, data.robot[-1], atol=1e-6)


def test_cvm_prior_beats_no_prior_and_estimates_velocity() -> None:
    velocities = np.array([[1.0, 0.0], [0.0, -0.8], [0.5, 0.5], [-1.2, 0.3]])
    data = synthetic(80, velocities, seed=3)
    none = run(data, BackendConfig(motion_prior=MotionPrior.NONE))
    cvm = run(data, BackendConfig(motion_prior=MotionPrior.CVM))
    assert lm_rmse(cvm, data) < 0.8 * lm_rmse(none, data)
    final = {p.pedestrian: p.velocity for p in cvm[-1].pedestrians}
    for pedestrian, velocity in enumerate(velocities, start=1):
        assert np.linalg.norm(final[pedestrian] - velocity) < 0.25


def test_learned_displacement_interface_uses_the_predicted_mean_and_covariance() -> None:
    velocities = np.array([[1.0, 0.0], [0.0, -0.8], [0.5, 0.5]])
    data = synthetic(60, velocities, seed=5)
    oracle = {p: VelocityPrior(v, np.eye(2) * 0.01**2) for p, v in enumerate(velocities, start=1)}
    every_step = BackendConfig(motion_prior=MotionPrior.LEARNED, learned_prior_steps=LearnedPriorSteps.ALL)
    learned = run(data, every_step, priors=lambda step: oracle)
    wrong = {p: VelocityPrior(-v.mean, v.covariance) for p, v in oracle.items()}
    misled = run(data, every_step, priors=lambda step: wrong)
    none = run(data, BackendConfig(motion_prior=MotionPrior.NONE))
    assert lm_rmse(learned, data) < 0.6 * lm_rmse(none, data)  # a good prior helps
    assert lm_rmse(misled, data) > lm_rmse(none, data)  # and a confident wrong one hurts: it is really used
    fallback = run(data, BackendConfig(motion_prior=MotionPrior.LEARNED))  # no predictor: CVM from estimates
    assert lm_rmse(fallback, data) < 1.5 * lm_rmse(none, data)


def test_the_innovation_gate_drops_a_confident_wrong_prior_and_keeps_a_right_one() -> None:
    velocities = np.array([[1.0, 0.0], [0.0, -0.8], [0.5, 0.5]])
    data = synthetic(60, velocities, seed=5)
    oracle = {p: VelocityPrior(v, np.eye(2) * 0.05**2, v) for p, v in enumerate(velocities, start=1)}
    wrong = {p: VelocityPrior(-v.mean, v.covariance, v.mean) for p, v in oracle.items()}
    # the gate acts on detected steps: the prior must apply there (the default applies it where undetected only)
    config = BackendConfig(
        motion_prior=MotionPrior.LEARNED, prior_gate=PRIOR_GATE, learned_prior_steps=LearnedPriorSteps.ALL
    )
    right_slam, wrong_slam = DynamicSlam(config, tuple(data.robot[0])), DynamicSlam(config, tuple(data.robot[0]))
    right = [right_slam.update(step, oracle) for step in data.inputs]
    misled = [wrong_slam.update(step, wrong) for step in data.inputs]
    none = run(data, BackendConfig(motion_prior=MotionPrior.NONE))
    priors_used = 3 * (len(data.inputs) - 2)  # every track from its third step on
    assert right_slam.builder.gated_priors <= 0.03 * priors_used  # a consistent prior passes (99.9 % gate)
    assert wrong_slam.builder.gated_priors >= 0.5 * priors_used  # 1.4-2 m/s off (0.14-0.2 m a step): mostly dropped
    assert lm_rmse(right, data) < 0.6 * lm_rmse(none, data)
    assert lm_rmse(misled, data) < 1.5 * lm_rmse(none, data)  # the CVM guess instead: no worse than a weak prior


def test_a_learned_prior_on_undetected_steps_only_leaves_the_detected_ones_to_constant_velocity() -> None:
    """``learned_prior_steps`` UNDETECTED: a confidently wrong prior no longer bends the detected steps (their error
    as with the CVM guess's sigma), and a right one still carries a pedestrian through its missed steps."""
    velocities = np.array([[1.0, 0.0], [0.0, -0.8], [0.5, 0.5]])
    visible = np.ones((60, 3), dtype=bool)
    visible[30:34, 0] = False  # pedestrian 1 missed for 4 steps
    data = synthetic(60, velocities, seed=5, visible=visible)
    oracle = {p: VelocityPrior(v, np.eye(2) * 0.05**2, v) for p, v in enumerate(velocities, start=1)}
    wrong = {p: VelocityPrior(-v.mean, v.covariance, v.mean) for p, v in oracle.items()}
    every, undetected = (
        BackendConfig(motion_prior=MotionPrior.LEARNED, learned_prior_steps=steps)
        for steps in (LearnedPriorSteps.ALL, LearnedPriorSteps.UNDETECTED)
    )
    misled_everywhere = run(data, every, lambda _: wrong)
    misled_where_missed = run(data, undetected, lambda _: wrong)
    cvm = run(data, BackendConfig(motion_prior=MotionPrior.CVM))
    assert lm_rmse(misled_where_missed, data) < 0.5 * lm_rmse(misled_everywhere, data)
    assert lm_rmse(misled_where_missed, data) < 1.5 * lm_rmse(cvm, data)  # constant velocity where detected
    carried = run(data, undetected, lambda _: oracle)
    through = [p for e in carried[30:34] for p in e.pedestrians if p.pedestrian == 1]
    assert len(through) == 4 and not any(p.detected for p in through)
    errors = [
        np.linalg.norm(relative(e.robot_pose, p.position) - relative(data.robot[e.step], data.pedestrians[e.step][0]))
        for e, p in zip(carried[30:34], through, strict=True)
    ]
    assert max(errors) < 0.2  # the oracle's velocity through the gap


def test_detection_covariance_is_the_range_along_the_ray_and_the_arc_across() -> None:
    from dynoslam_backend.graph import detection_covariance

    covariance = detection_covariance(np.pi / 2, 4.0, 0.05, 0.02)  # a ray along +y
    np.testing.assert_allclose(covariance, np.diag([(4.0 * 0.02) ** 2, 0.05**2]), atol=1e-15)
    turned = detection_covariance(0.3, 4.0, 0.05, 0.02)
    np.testing.assert_allclose(np.linalg.eigvalsh(turned), sorted([0.05**2, (4.0 * 0.02) ** 2]), rtol=1e-12)
    np.testing.assert_allclose(turned @ [np.cos(0.3), np.sin(0.3)], 0.05**2 * np.array([np.cos(0.3), np.sin(0.3)]),
                               atol=1e-15)


def test_tracks_survive_short_misses_with_a_prior_and_end_after_long_ones() -> None:
    visible = np.ones((60, 2), dtype=bool)
    visible[20:23, 0] = False  # 3 missed steps: predicted through
    visible[35:50, 1] = False  # 15 missed steps: the track ends, then starts again
    data = synthetic(60, np.array([[1.0, 0.0], [0.0, 1.0]]), seed=1, visible=visible)
    config = BackendConfig(motion_prior=MotionPrior.CVM, max_missed_steps=5)
    estimates = run(data, config)
    first = [e for e in estimates[20:23]]
    assert all(any(p.pedestrian == 1 and not p.detected for p in e.pedestrians) for e in first)
    predicted = [p for e in first for p in e.pedestrians if p.pedestrian == 1]
    assert all(
        np.linalg.norm(p.position - data.pedestrians[e.step][0]) < 0.3 for e, p in zip(first, predicted, strict=True)
    )
    ids_at = [{p.pedestrian for p in e.pedestrians} for e in estimates]
    assert all(2 in ids_at[s] for s in range(35, 40)) and all(2 not in ids_at[s] for s in range(41, 50))
    assert 2 in ids_at[50] and 2 in ids_at[59]
    none = run(data, BackendConfig(motion_prior=MotionPrior.NONE))
    assert 1 not in {p.pedestrian for p in none[21].pedestrians}  # without a prior nothing to predict with


def test_confirmed_pedestrians_have_enough_detections_and_include_the_ones_tracked_through_a_miss() -> None:
    """What the node publishes and the closed loop plans around: a new track once it has min_track_detections
    detections, a confirmed one also while it is predicted through a miss."""
    visible = np.ones((12, 2), dtype=bool)
    visible[:6, 1] = False  # pedestrian 2 appears at step 6
    visible[8, 0] = False  # pedestrian 1 missed once
    data = synthetic(12, np.array([[1.0, 0.0], [0.0, 1.0]]), seed=2, visible=visible)
    for needed in (1, 2, 3):
        slam = DynamicSlam(BackendConfig(min_track_detections=needed), tuple(data.robot[0]))
        estimates, confirmed = [], []
        for step in data.inputs:
            estimates.append(slam.update(step))
            confirmed.append({p.pedestrian for p in slam.confirmed(estimates[-1])})
        assert not next(p for p in estimates[8].pedestrians if p.pedestrian == 1).detected
        assert [s for s in range(12) if 1 in confirmed[s]] == list(range(needed - 1, 12))  # step 8 too (a miss)
        assert [s for s in range(12) if 2 in confirmed[s]] == list(range(5 + needed, 12))


def test_bad_inputs_are_dropped_with_a_reason() -> None:
    slam = DynamicSlam(BackendConfig(), (0.0, 0.0, 0.0))
    slam.update(
        StepInput(
            0,
            None,
            DetectionsInput(
                np.array([1]), np.array([3.0]), np.array([0.1]), np.array([RANGE_STD]), np.array([BEARING_STD])
            ),
        )
    )
    bad = DetectionsInput(
        np.array([1, 2, 3, 1]),
        np.array([3.0, np.nan, -1.0, 3.1]),
        np.array([0.1, 0.0, 0.0, 0.1]),
        np.full(4, RANGE_STD),
        np.full(4, BEARING_STD),
    )
    estimate = slam.update(StepInput(TICK_NS, OdometryInput(math.nan, 0.0, SPEED_STD, TURN_STD), bad))
    assert [p.pedestrian for p in estimate.pedestrians] == [1]
    problems = ' '.join(estimate.problems)
    assert 'non-finite' in problems and 'duplicate' in problems and 'negative' in problems
    with pytest.raises(ValueError, match='does not follow'):
        slam.update(StepInput(TICK_NS, None))
    with pytest.raises(ValueError, match='does not follow'):
        slam.update(StepInput(0, None))
    assert slam.update(StepInput(2 * TICK_NS, None)).problems == [
        'no odometry for this step: using the last one with inflated noise'
    ]


def test_the_window_stays_bounded_and_retires_smoothed_steps() -> None:
    config = BackendConfig(window_steps=10, rebuild_period=10)
    data = synthetic(200, np.array([[1.0, 0.0], [0.0, -0.8]]), seed=2)
    slam = DynamicSlam(config, tuple(data.robot[0]), keep_retired=True)
    retired, sizes = [], []
    for step in data.inputs:
        slam.update(step)
        retired += [s for s, _, _ in slam.pop_retired()]
        sizes.append(slam.smoother.getLinearizationPoint().size())
    assert max(sizes) <= (config.window_steps + config.rebuild_period) * (1 + 2 * 2)
    assert max(sizes[100:]) == max(sizes[:100])  # not growing
    assert retired == list(range(len(retired))) and len(retired) >= 180
    assert [s for s, _, _ in slam.window()] == list(range(len(retired), 200))


def test_a_failed_update_restarts_from_the_last_estimate(monkeypatch: pytest.MonkeyPatch) -> None:
    data = synthetic(40, np.array([[1.0, 0.0]]), seed=4)
    slam = DynamicSlam(BackendConfig(), tuple(data.robot[0]))
    for step in data.inputs[:20]:
        slam.update(step)
    smoother = slam.smoother
    monkeypatch.setattr(type(smoother), 'update', _fail_once(type(smoother).update))
    estimate = slam.update(data.inputs[20])
    assert any('restarted' in problem for problem in estimate.problems)
    for step in data.inputs[21:]:
        estimate = slam.update(step)
    assert np.linalg.norm(estimate.robot_pose[:2] - data.robot[-1][:2]) < 0.1


def _fail_once(update):
    calls = []

    def failing(self, *args):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError('Indeterminant linear system detected (injected)')
        return update(self, *args)

    return failing


def test_windowed_solve_recovers_noiseless_data_exactly() -> None:
    data = synthetic(20, np.array([[1.0, 0.0], [0.3, -0.6]]), noise=0.0)
    solved = solve_window(data.inputs, tuple(data.robot[0]), BackendConfig())
    np.testing.assert_allclose([s.robot_pose for s in solved], data.robot, atol=1e-6)
    for step, result in enumerate(solved):
        for pedestrian, position in result.pedestrians.items():
            np.testing.assert_allclose(position, data.pedestrians[step][pedestrian - 1], atol=1e-6)


def test_cvm_forecast_propagates_mean_and_covariance() -> None:
    estimate = PedestrianEstimate(
        7,
        np.array([1.0, 2.0]),
        np.diag([0.01, 0.02]),
        np.array([1.0, -0.5]),
        np.diag([0.04, 0.09]),
        np.diag([0.001, 0.002]),
        True,
    )
    forecast = cvm_forecast(estimate, horizon=20, dt=0.1, acceleration_density=0.3, step_dt=0.1)
    np.testing.assert_allclose(forecast.means[9], [2.0, 1.5])  # 1 s ahead
    t = 2.0
    expected = (
        np.diag([0.01, 0.02])
        + 2 * t * np.diag([0.001, 0.002])
        + t**2 * np.diag([0.04, 0.09])
        + 0.3 * t**3 / 3 * np.eye(2)
    )
    np.testing.assert_allclose(forecast.covariances[-1], expected)
    assert np.all(np.linalg.eigvalsh(forecast.covariances) > 0)
    no_velocity = PedestrianEstimate(7, np.zeros(2), np.eye(2), None, None, None, True)
    assert cvm_forecast(no_velocity, 20, 0.1, 0.3, 0.1) is None


def test_evaluation_of_one_short_episode() -> None:
    result = evaluate_episode(3, EvaluationConfig(max_duration=4.0, num_pedestrians=5))
    assert result.steps == 41 or result.steps < 41  # ends at 4 s or at the goal
    assert result.windowed.accuracy.robot_rmse < 0.05 and result.windowed.accuracy.lm_rmse < 0.15
    assert result.online.filtered.robot_rmse < 0.2
    assert 0.5 < result.online.pedestrian_nees < 5.0
    assert len(result.online.update_latencies_s) == result.steps


def test_huber_detections_resist_an_outlier() -> None:
    data = synthetic(40, np.array([[1.0, 0.0], [0.0, -0.8]]), seed=6)
    corrupted = data.inputs[30].detections
    ranges = corrupted.ranges.copy()
    ranges[0] += 3.0  # one gross outlier on pedestrian 1
    data.inputs[30] = StepInput(
        data.inputs[30].time_ns,
        data.inputs[30].odometry,
        DetectionsInput(corrupted.ids, ranges, corrupted.bearings, corrupted.range_stds, corrupted.bearing_stds),
    )

    def error_at_outlier(config: BackendConfig) -> float:
        estimate = run(data, config)[30]
        position = next(p.position for p in estimate.pedestrians if p.pedestrian == 1)
        return float(
            np.linalg.norm(relative(estimate.robot_pose, position) - relative(data.robot[30], data.pedestrians[30][0]))
        )

    assert error_at_outlier(BackendConfig(huber_k=1.345)) < 0.5 * error_at_outlier(BackendConfig())


def _cliques(slam: DynamicSlam, path) -> list[list[int]]:
    """The variables (frontals and separator) of every clique of the smoother's Bayes tree, via graphviz."""
    slam.smoother.saveGraph(str(path), str)  # plain integer keys: the default formatter cuts long ones short
    labels = re.findall(r'label="([^"]*)"', path.read_text())
    return [[int(key) for key in re.split(r'[,:]', label)] for label in labels]


def _crowd(count: int, steps: int, seed: int) -> Synthetic:
    angles = np.linspace(0.0, 2.0 * np.pi, count, endpoint=False)
    return synthetic(steps, 0.8 * np.stack((np.cos(angles + 1.0), np.sin(angles + 1.0)), axis=1), seed=seed)


@pytest.mark.parametrize(('prior', 'counts'), [(MotionPrior.CVM, (12, 24)), (MotionPrior.LEARNED, (20, 40))])
def test_big_crowds_keep_pedestrians_in_separate_cliques(prior: MotionPrior, counts: tuple[int, int], tmp_path) -> None:
    """The Bayes tree's shape, not timing: the cost of an update follows the cliques it re-eliminates.

    A crowd wider than the window's robot poses is ordered robot poses last: then every clique that holds a
    pedestrian's older variables holds no other pedestrian's (only robot poses), so its size does not depend
    on the crowd; only the newest step's variables meet, with the robot poses, at the top of the tree. Also
    after a rebuild (the marginal of the dropped steps is a star around the robot pose, not a dense factor on
    every pedestrian).
    """
    config = BackendConfig(window_steps=8, rebuild_period=8, motion_prior=prior)
    largest = {}
    for count in counts:
        slam = DynamicSlam(config, (0.0, 0.0, 0.0))
        for step in _crowd(count, 30, seed=count).inputs:
            slam.update(step)
        assert slam.robot_last and len(slam.keys_at) < 30  # rebuilt at least once
        branches = []
        for clique in _cliques(slam, tmp_path / f'tree_{count}.dot'):
            pedestrian_variables = [key for key in clique if not is_robot(key)]
            if any(gtsam.Symbol(key).index() & MAX_STEP < slam.step for key in pedestrian_variables):
                assert len({pedestrian_of(key) for key in pedestrian_variables}) == 1, clique
                branches.append(len(clique))
        assert len(branches) >= count * (config.window_steps - 1)  # every pedestrian's older steps
        largest[count] = max(branches)
    assert largest[counts[1]] == largest[counts[0]]


@pytest.mark.parametrize('prior', [MotionPrior.CVM, MotionPrior.LEARNED])
def test_both_elimination_orders_give_the_same_estimates(prior: MotionPrior) -> None:
    """A small crowd keeps the step order (cheaper there), a big one puts the robot poses last; same answer."""
    config = BackendConfig(window_steps=8, rebuild_period=8, motion_prior=prior)
    data = _crowd(4, 40, seed=7)
    runs = {}
    for robot_last in (False, True):
        slam = DynamicSlam(config, tuple(data.robot[0]))
        slam._prefers_robot_last = lambda pedestrians, robot_last=robot_last: robot_last
        runs[robot_last] = [slam.update(step) for step in data.inputs]
        assert slam.robot_last is robot_last
    def close(matrix: np.ndarray, other: np.ndarray) -> bool:
        return np.abs(matrix - other).max() <= 1e-4 * np.abs(matrix).max()

    for step, other in zip(*runs.values(), strict=True):
        assert np.allclose(step.robot_pose, other.robot_pose, atol=1e-5)
        assert close(step.robot_covariance, other.robot_covariance)
        for pedestrian, same in zip(step.pedestrians, other.pedestrians, strict=True):
            assert np.allclose(pedestrian.position, same.position, atol=1e-5)
            assert close(pedestrian.position_covariance, same.position_covariance)
    small, big = DynamicSlam(config, (0.0, 0.0, 0.0)), DynamicSlam(config, (0.0, 0.0, 0.0))
    small.update(_crowd(4, 1, seed=1).inputs[0])
    big.update(_crowd(17, 1, seed=1).inputs[0])  # 2 x 17 + 3 > 3 x (8 + 8 / 2), with or without velocities
    assert not small.robot_last and big.robot_last


def test_a_stochastic_forecasts_prior_takes_its_covariance_or_the_fixed_one() -> None:
    from dynoslam_backend.priors import PriorConfig, PriorCovariance, velocity_priors

    last_two = np.array([[[0.0, 0.0], [0.1, 0.0]]])
    means, covariances = np.array([[0.22, 0.0]]), np.array([[[0.04**2, 0.0], [0.0, 0.01**2]]])
    forecast = velocity_priors([3], last_two, means, covariances, 0.1)[3]
    fixed = velocity_priors([3], last_two, means, covariances, 0.1, PriorConfig(covariance=PriorCovariance.FIXED))[3]
    np.testing.assert_allclose(forecast.mean, [1.2, 0.0])
    np.testing.assert_allclose(fixed.mean, [1.2, 0.0])
    np.testing.assert_allclose(np.diag(forecast.covariance), [0.4**2 + 0.05**2, 0.1**2 + 0.05**2])
    np.testing.assert_allclose(fixed.covariance, 0.15**2 * np.eye(2))
