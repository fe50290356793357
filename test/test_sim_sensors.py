"""Sensor model tests: odometry and range-bearing noise statistics, gating, misses, clutter, ids.

Statistical checks use tolerances of 5 standard errors of the estimate for the sample size drawn, so a correct
model fails them with probability well below 1e-5 (and the generators are seeded anyway).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from sim_helpers import make_scenario

from dynoslam_sim.hsfm import wrap_angle
from dynoslam_sim.sensors import CLUTTER_ID_BASE, Detections, SensorConfig, Sensors
from dynoslam_sim.simulation import Simulation, SimulationConfig

ROBOT_POSE = (1.0, -2.0, 0.7)  # deliberately not at the origin nor aligned with the world axes


REFERENCE = SensorConfig()


def _sensors(config: SensorConfig = REFERENCE, seed: int = 3) -> Sensors:
    return Sensors(config, np.random.default_rng(seed))


def _at_polar(ranges: np.ndarray, bearings: np.ndarray, pose: tuple[float, float, float] = ROBOT_POSE) -> np.ndarray:
    """World positions of points at the given range and robot-frame bearing from ``pose``."""
    x, y, heading = pose
    return np.stack((x + ranges * np.cos(heading + bearings), y + ranges * np.sin(heading + bearings)), axis=1)


def _ids(count: int) -> np.ndarray:
    return np.arange(1, count + 1, dtype=np.uint32)


def _assert_mean_and_std(samples: np.ndarray, sigma: float) -> None:
    """Sample mean ~ 0 and sample std ~ sigma, each within 5 standard errors."""
    n = len(samples)
    assert abs(samples.mean()) < 5.0 * sigma / math.sqrt(n)
    assert abs(samples.std(ddof=1) - sigma) < 5.0 * sigma / math.sqrt(2.0 * (n - 1))


def _sweeps(sensors: Sensors, positions: np.ndarray, count: int) -> list[Detections]:
    return [sensors.detect(ROBOT_POSE, positions, _ids(len(positions))) for _ in range(count)]


# --- odometry --------------------------------------------------------------------------------------------------------


def test_odometry_noise_is_zero_mean_with_reference_std() -> None:
    """Odometry v and omega each carry N(0, 0.05^2), independently; the reported stds are the configured ones."""
    sensors = _sensors()
    draws = [sensors.odometry(0.7, -0.2) for _ in range(20_000)]
    speed_error = np.array([d.speed for d in draws]) - 0.7
    turn_error = np.array([d.angular_speed for d in draws]) + 0.2
    _assert_mean_and_std(speed_error, 0.05)
    _assert_mean_and_std(turn_error, 0.05)
    assert abs(np.corrcoef(speed_error, turn_error)[0, 1]) < 5.0 / math.sqrt(len(draws))
    assert {(d.speed_std, d.angular_speed_std) for d in draws} == {(0.05, 0.05)}


def test_odometry_of_a_tick_measures_the_executed_clipped_command() -> None:
    """Simulation.advance returns odometry around the command after the robot's limits (1.8 m/s, 50 deg/s)."""
    sim = Simulation(make_scenario(np.empty((0, 2)), [], robot_start=(0.0, 0.0, 0.0)))
    draws = [sim.advance(5.0, 3.0) for _ in range(400)]
    speed = np.array([d.speed for d in draws])
    turn = np.array([d.angular_speed for d in draws])
    tolerance = 5.0 * 0.05 / math.sqrt(len(draws))
    assert abs(speed.mean() - 1.8) < tolerance
    assert abs(turn.mean() - math.radians(50.0)) < tolerance
    assert (sim.robot.speed, sim.robot.angular_speed) == (1.8, math.radians(50.0))


# --- range-bearing noise ---------------------------------------------------------------------------------------------


def test_range_and_bearing_noise_have_reference_std() -> None:
    """Detections of every pedestrian (10 m, 360 deg): range sigma 0.05 m, bearing sigma 0.02 rad, zero mean."""
    true_ranges = np.linspace(0.5, 9.5, 12)
    true_bearings = np.linspace(-3.0, 3.0, 12)
    positions = _at_polar(true_ranges, true_bearings)
    range_errors, bearing_errors = [], []
    for sweep in _sweeps(_sensors(), positions, 2_000):
        np.testing.assert_array_equal(sweep.ids, _ids(12))
        assert (sweep.range_std, sweep.bearing_std) == (0.05, 0.02)
        range_errors.append(sweep.ranges - true_ranges)
        bearing_errors.append(wrap_angle(sweep.bearings - true_bearings))
    _assert_mean_and_std(np.concatenate(range_errors), 0.05)
    _assert_mean_and_std(np.concatenate(bearing_errors), 0.02)


def test_bearings_are_wrapped_to_half_open_interval() -> None:
    """A pedestrian right behind the robot (bearing pi) is reported on both sides of the cut, always in [-pi, pi)."""
    positions = _at_polar(np.array([3.0, 4.0]), np.array([math.pi, -math.pi + 1e-3]))
    config = SensorConfig(clutter_rate=2.0)
    bearings = np.concatenate([sweep.bearings for sweep in _sweeps(_sensors(config), positions, 2_000)])
    assert np.all((bearings >= -math.pi) & (bearings < math.pi))
    assert (bearings > 3.0).any()
    assert (bearings < -3.0).any()
    assert wrap_angle(math.pi) == -math.pi  # the reference point of the half-open interval


# --- gating ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize('max_range', [10.0, 3.0])
def test_range_gating_at_max_range(max_range: float) -> None:
    """Pedestrians just inside max_range are always seen, those just outside never (gated on the true range)."""
    true_ranges = np.array([max_range - 0.1, max_range + 0.1, 0.5 * max_range, 2.0 * max_range, max_range - 0.01])
    positions = _at_polar(true_ranges, np.array([0.0, 0.5, -2.0, 3.0, 1.5]))
    sensors = _sensors(SensorConfig(max_range=max_range))
    for sweep in _sweeps(sensors, positions, 200):
        np.testing.assert_array_equal(sweep.ids, np.array([1, 3, 5], dtype=np.uint32))


def test_field_of_view_gating_is_centred_on_heading() -> None:
    """A 120 deg field of view sees only pedestrians within +-60 deg of the robot's heading."""
    true_bearings = np.radians(np.arange(-175.0, 180.0, 10.0))  # +-5, +-15, ... never exactly on the edge
    positions = _at_polar(np.full(len(true_bearings), 4.0), true_bearings)
    expected = _ids(len(true_bearings))[np.abs(true_bearings) < math.radians(60.0)]
    assert len(expected) == 12
    sensors = _sensors(SensorConfig(field_of_view=math.radians(120.0)))
    for sweep in _sweeps(sensors, positions, 200):
        np.testing.assert_array_equal(sweep.ids, expected)
        assert np.all(np.abs(sweep.bearings) < math.radians(60.0) + 5 * 0.02)


def test_default_sensor_sees_all_around() -> None:
    """The reference sensor is 360 deg: nothing within 10 m is ever missed."""
    true_bearings = np.radians(np.arange(-180.0, 180.0, 7.5))
    positions = _at_polar(np.full(len(true_bearings), 9.0), true_bearings)
    for sweep in _sweeps(_sensors(), positions, 100):
        np.testing.assert_array_equal(sweep.ids, _ids(len(true_bearings)))


# --- misses and clutter ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize('miss_probability', [0.1, 0.5])
def test_miss_probability_is_the_missed_fraction(miss_probability: float) -> None:
    """Each in-range pedestrian is dropped independently with miss_probability."""
    positions = _at_polar(np.linspace(1.0, 9.0, 50), np.linspace(-3.0, 3.0, 50))
    sweeps = _sweeps(_sensors(SensorConfig(miss_probability=miss_probability)), positions, 400)
    trials = 50 * len(sweeps)
    missed = trials - sum(len(sweep.ids) for sweep in sweeps)
    standard_error = math.sqrt(miss_probability * (1.0 - miss_probability) / trials)
    assert abs(missed / trials - miss_probability) < 5.0 * standard_error
    seen_per_id = np.bincount(np.concatenate([sweep.ids for sweep in sweeps]), minlength=51)[1:]
    assert seen_per_id.min() > 0  # misses are spread over everybody, not one id
    assert all(np.all(sweep.ids < CLUTTER_ID_BASE) for sweep in sweeps)  # no clutter by default


def test_miss_probability_one_sees_nothing() -> None:
    """The two extremes: 1.0 drops every detection."""
    positions = _at_polar(np.array([1.0, 2.0]), np.array([0.0, 1.0]))
    for sweep in _sweeps(_sensors(SensorConfig(miss_probability=1.0)), positions, 50):
        assert len(sweep.ids) == len(sweep.ranges) == len(sweep.bearings) == 0


def test_clutter_ids_start_at_base_and_are_fresh() -> None:
    """Poisson clutter: mean count = rate, ids CLUTTER_ID_BASE, +1, ... never reused, inside range and FOV."""
    rate, fov = 1.5, math.radians(90.0)
    sensors = _sensors(SensorConfig(clutter_rate=rate, field_of_view=fov))
    positions = _at_polar(np.array([2.0, 3.0]), np.array([0.1, -0.2]))
    sweeps = _sweeps(sensors, positions, 2_000)
    clutter_ids = []
    for sweep in sweeps:
        np.testing.assert_array_equal(sweep.ids[:2], _ids(2))
        false = sweep.ids >= CLUTTER_ID_BASE
        assert not false[:2].any()
        assert np.all((sweep.ranges[false] >= 0.0) & (sweep.ranges[false] <= 10.0))
        assert np.all(np.abs(sweep.bearings[false]) <= 0.5 * fov)
        clutter_ids.extend(sweep.ids[false].tolist())
    assert abs(len(clutter_ids) / len(sweeps) - rate) < 5.0 * math.sqrt(rate / len(sweeps))
    assert clutter_ids == list(range(CLUTTER_ID_BASE, CLUTTER_ID_BASE + len(clutter_ids)))


# --- ids -------------------------------------------------------------------------------------------------------------


def test_ids_are_index_plus_one() -> None:
    """Ground truth and detections use id = pedestrian index + 1 (robot 0): detection k is pedestrian k - 1."""
    true_ranges = np.array([5.0, 1.0, 4.0, 2.0, 3.0])  # 1 m apart, so ranges identify pedestrians
    start = (0.5, 0.5, -1.0)
    scenario = make_scenario(
        _at_polar(true_ranges, np.array([0.3, 2.0, -1.0, 3.0, -2.5]), start), [0.0] * 5, robot_start=start
    )
    sim = Simulation(scenario, SimulationConfig(robot_visible=False))
    observation = sim.observe()
    np.testing.assert_array_equal(observation.ground_truth.ids, _ids(5))
    np.testing.assert_array_equal(np.sort(observation.detections.ids), _ids(5))
    for identity, measured in zip(observation.detections.ids, observation.detections.ranges, strict=True):
        assert abs(measured - true_ranges[identity - 1]) < 6 * 0.05
