"""Consistency of the backend's covariances: dead reckoning against the simulator's odometry noise, and the
frame of the robot error the evaluation's NEES uses (the covariance is in the pose's tangent frame)."""

from __future__ import annotations

import math

import gtsam
import numpy as np

from dynoslam_backend.factors import odometry_covariance, odometry_increment
from dynoslam_backend.graph import BackendConfig
from dynoslam_backend.inputs import DetectionsInput, OdometryInput, StepInput
from dynoslam_backend.slam import DynamicSlam
from dynoslam_common import metrics
from dynoslam_experiments.slam_evaluation import Consistency, NeesSummary, _pose_error
from dynoslam_sim.robot import UnicycleRobot
from dynoslam_sim.sensors import SensorConfig, Sensors

TICK_NS = 100_000_000  # the simulator's 10 Hz
PHYSICS_STEPS = 10  # of 0.01 s per tick, as the simulation integrates


def _dead_reckoning_nees(realisation: int, steps: int, config: BackendConfig, std_scale: float = 1.0) -> float:
    """The robot NEES at the last of ``steps`` ticks of odometry only (no detection), the robot driving a
    curve as the simulator does (Euler steps of 0.01 s) and the odometry drawn by the simulator's sensor,
    its sigmas told to the backend times ``std_scale``."""
    sensors = Sensors(SensorConfig(), np.random.default_rng([realisation, 7]))
    robot = UnicycleRobot(1.0, -2.0, 0.3)
    slam = DynamicSlam(config, (robot.x, robot.y, robot.heading))
    estimate = slam.update(StepInput(0, None, DetectionsInput.empty()))
    for tick in range(1, steps + 1):
        robot.speed, robot.angular_speed = 1.0, 0.6 * math.sin(0.1 * tick)
        for _ in range(PHYSICS_STEPS):
            robot.step(0.01)
        odometry = sensors.odometry(robot.speed, robot.angular_speed)
        stds = odometry.speed_std * std_scale, odometry.angular_speed_std * std_scale
        measured = OdometryInput(odometry.speed, odometry.angular_speed, *stds)
        estimate = slam.update(StepInput(tick * TICK_NS, measured, DetectionsInput.empty()))
    error = _pose_error(estimate.robot_pose, (robot.x, robot.y, robot.heading))
    return float(metrics.nees(error[None], estimate.robot_covariance[None])[0])


def test_dead_reckoning_is_consistent_with_the_simulated_odometry_across_a_rebuild() -> None:
    # Independent noise realisations of one drive: the mean of their last-step NEES is a mean of independent
    # chi-square(3) values if the backend's odometry model is the simulator's. 45 ticks pass a rebuild of the
    # window (W + R = 40), so the marginal kept of the older steps is checked too.
    config = BackendConfig()
    values = [_dead_reckoning_nees(realisation, 45, config) for realisation in range(120)]
    low, high = metrics.average_nees_bounds(3, len(values))
    assert low <= np.mean(values) <= high, (np.mean(values), (low, high))
    # an odometry noise understated by a third is caught (about 2.25 times the NEES)
    understated = [_dead_reckoning_nees(realisation, 45, config, 2.0 / 3.0) for realisation in range(60)]
    assert np.mean(understated) > metrics.average_nees_bounds(3, len(understated))[1]


def test_robot_error_is_in_the_pose_tangent_frame() -> None:
    # estimate facing +y (heading 90 deg); the truth 0.1 m further along world +y = 0.1 m ahead in the body frame
    error = _pose_error(np.array([2.0, 1.0, math.pi / 2]), (2.0, 1.1, math.pi / 2))
    np.testing.assert_allclose(error, [0.1, 0.0, 0.0], atol=1e-12)
    # a covariance long in the body x (along the heading): the error along it is 1 sigma, across it 10 sigma
    covariance = np.diag([0.1**2, 0.01**2, 0.01**2])
    assert math.isclose(metrics.nees(error[None], covariance[None])[0], 1.0)
    across = _pose_error(np.array([2.0, 1.0, math.pi / 2]), (2.1, 1.0, math.pi / 2))  # world +x = body -y
    np.testing.assert_allclose(across, [0.0, -0.1, 0.0], atol=1e-12)
    assert math.isclose(metrics.nees(across[None], covariance[None])[0], 100.0)
    # the marginal GTSAM gives is in that frame: a prior with a body-x sigma on a pose facing +y
    graph = gtsam.NonlinearFactorGraph()
    pose = gtsam.Pose2(2.0, 1.0, math.pi / 2)
    graph.add(gtsam.PriorFactorPose2(1, pose, gtsam.noiseModel.Diagonal.Sigmas(np.array([0.1, 0.01, 0.01]))))
    values = gtsam.Values()
    values.insert(1, pose)
    np.testing.assert_allclose(gtsam.Marginals(graph, values).marginalCovariance(1), covariance, atol=1e-12)


def test_odometry_covariance_is_the_twist_noise_mapped_to_the_increment() -> None:
    # the sensor's noise on (v, w) drawn many times: the spread of the true increment seen from the measured one
    rng = np.random.default_rng(5)
    true = OdometryInput(1.2, 0.8, 0.05, 0.05)
    dt, count = 0.1, 20_000
    noise = rng.standard_normal((count, 2)) * 0.05
    truth = odometry_increment(true, dt)
    errors = np.array([
        gtsam.Pose2.Logmap(odometry_increment(OdometryInput(1.2 + dv, 0.8 + dw, 0.05, 0.05), dt).between(truth))
        for dv, dw in noise
    ])
    sampled = np.cov(errors.T)
    modelled = odometry_covariance(true, dt, 0.0)
    np.testing.assert_allclose(np.sqrt(np.diag(sampled)), np.sqrt(np.diag(modelled)), rtol=0.03)
    # the lateral error comes from both noises acting during the step, so it is correlated with the others
    correlation = sampled / np.sqrt(np.outer(np.diag(sampled), np.diag(sampled)))
    np.testing.assert_allclose(modelled / np.sqrt(np.outer(np.diag(modelled), np.diag(modelled))), correlation,
                               atol=0.02)
    assert abs(correlation[1, 2]) > 0.5
    # the floor adds to the lateral variance only; the inflation scales every sigma
    floored = odometry_covariance(true, dt, 1e-3, inflation=2.0)
    np.testing.assert_allclose(floored, 4.0 * (modelled + np.diag([0.0, 1e-6, 0.0])), rtol=1e-12, atol=1e-15)


def test_nees_summary_bounds_take_the_episodes_as_the_samples_and_give_the_verdict() -> None:
    # per-episode means and counts: pooled (2 * 100 + 4 * 100 + 3 * 50 + 3 * 50) / 300 = 3
    summary = NeesSummary.of([2.0, 4.0, 3.0, 3.0], [100, 100, 50, 50], 3)
    assert summary.pooled == 3.0 and summary.count == 300 and summary.episodes == 4
    assert summary.bounds95 == metrics.clustered_nees_bounds(3, [200.0, 400.0, 150.0, 150.0], [100, 100, 50, 50])
    assert summary.independent_bounds95 == metrics.average_nees_bounds(3, 300)
    assert summary.bounds95[1] - summary.bounds95[0] > summary.independent_bounds95[1] - summary.independent_bounds95[0]
    assert summary.verdict is Consistency.CONSISTENT
    # an episode without values (no pedestrian detected) counts in neither; two episodes: t with 1 dof is wide
    wide = NeesSummary.of([4.0, 4.2, float('nan')], [100, 100, 0], 3)
    assert wide.episodes == 2 and math.isclose(wide.pooled, 4.1) and wide.verdict is Consistency.CONSISTENT
    # four episodes that agree: SE 0.065, bounds 3 -/+ 0.21
    assert NeesSummary.of([4.0, 4.2, 4.1, 3.9], [100] * 4, 3).verdict is Consistency.OVERCONFIDENT
    assert NeesSummary.of([2.0, 2.2, 2.1, 1.9], [100] * 4, 3).verdict is Consistency.UNDERCONFIDENT
    # one diverging episode of four: pooled 17.25, its own scatter makes the bounds 3 -/+ 45: nothing can be told
    diverging = NeesSummary.of([3.0, 3.1, 2.9, 60.0], [100] * 4, 3)
    assert diverging.bounds95[0] < 0 < diverging.pooled - 3 < diverging.bounds95[1] - 3
    assert diverging.verdict is Consistency.INCONCLUSIVE
