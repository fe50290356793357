"""The issue's hostile inputs, one test each: oversized messages, bad stamps, warnings per cause, shutdown."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
from nav_msgs.msg import Odometry
from rclpy.node import Node
from test_backend_node import (
    TICK_NS,
    Probe,
    ReferenceCore,
    assert_step_published,
    connected,
    node_parameters,
    send_and_wait,
    simulated_sweeps,
)

from dynoslam_common.forecasts import PedestrianForecast
from dynoslam_common.qos import SENSOR_QOS
from dynoslam_common.ros_time import from_stamp, to_stamp
from dynoslam_common.throttle import CauseThrottle, cause_of, one_line
from dynoslam_msgs.msg import RangeBearing, RangeBearingArray
from dynoslam_planner.mpc import MpcPlanner, PlannerConfig
from dynoslam_predictor.cvm import CvmPredictor
from dynoslam_predictor.interface import History
from dynoslam_predictor.service import ForecastService, ServiceConfig

S = 1_000_000_000


def crowd_sweep(stamp_ns: int, count: int, first_id: int = 0) -> RangeBearingArray:
    """``count`` detections at ranges 1, 1.1, ... m, farthest first."""
    detections = [
        RangeBearing(id=first_id + k, range=1.0 + 0.1 * (count - 1 - k), bearing=0.01 * k, range_std=0.05,
                     bearing_std=0.02)
        for k in range(count)
    ]
    message = RangeBearingArray(detections=detections)
    message.header.stamp = to_stamp(stamp_ns)
    return message


def test_empty_messages_with_stamp_zero_are_dropped_never_a_reset(ros_context, spin_until) -> None:
    sweeps = simulated_sweeps(seed=3, num_pedestrians=2, ticks=3, start_ns=5 * S)
    probe = connected(ros_context, spin_until, min_track_detections=1, odom_timeout=60.0)
    reference = ReferenceCore(node_parameters(min_track_detections=1))
    expected = []
    for sweep in sweeps[:2]:
        send_and_wait(probe, spin_until, sweep)
        expected.append(reference.step(sweep.detections, sweep.odometry))
    probe.odom_pub.publish(Odometry())  # stamp 0, all zeros
    probe.detections_pub.publish(RangeBearingArray())
    for sweep in sweeps[2:]:
        send_and_wait(probe, spin_until, sweep)
        expected.append(reference.step(sweep.detections, sweep.odometry))
    assert [from_stamp(p.header.stamp) for p in probe.poses] == [5 * S + k * TICK_NS for k in range(4)]
    for pose, pedestrians, (estimate, confirmed) in zip(probe.poses, probe.pedestrians, expected, strict=True):
        assert_step_published(pose, pedestrians, estimate, confirmed, atol=1e-9)  # no reset, no 5 s step


def test_an_oversized_sweep_is_capped_to_its_nearest_detections(ros_context, spin_until) -> None:
    probe = connected(ros_context, spin_until, min_track_detections=1, max_detections=30)
    started = time.perf_counter()
    count = len(probe.poses)
    probe.detections_pub.publish(crowd_sweep(1 * S, 10_000))  # 10,000 fresh ids: hung the backend before
    assert spin_until([], lambda: probe.all_outputs(count + 1), 60.0)
    ids = sorted(a.id for a in probe.pedestrians[-1].agents)
    assert ids == list(range(10_000 - 30, 10_000))  # the 30 nearest
    assert time.perf_counter() - started < 30.0  # generous (shared machine): it was > 8 minutes


def test_warnings_are_throttled_per_cause_and_count_what_they_hid() -> None:
    throttle = CauseThrottle(period_s=2.0)
    assert throttle.text('late', 'late odometry at 1.0 s', 0.0) == 'late odometry at 1.0 s'
    assert throttle.text('late', 'late odometry at 1.1 s', 0.1) is None
    assert throttle.text('stamp', 'a zero stamp', 0.2) == 'a zero stamp'  # not hidden by the other cause
    assert throttle.text('late', 'late odometry at 1.2 s', 0.3) is None
    assert throttle.text('late', 'late odometry at 2.5 s', 2.5) == (
        'late odometry at 2.5 s (and 2 more like it since the last warning)'
    )
    for k in range(1000):  # new causes forever: the memory stays bounded
        throttle.text(f'cause {k:x}', 'text', 10.0 + k)
    assert len(throttle.last_s) <= 256 and len(throttle.hidden) <= 256
    one, other = 'step 12 at 3.400 s: 2 duplicate id(s) [4, 7]', 'step 3 at 0.1 s: 1 duplicate id(s) [9]'
    assert cause_of(one) == cause_of(other) != cause_of('step 3 at 0.1 s: no odometry for this step')


def test_a_gtsam_failure_is_one_line() -> None:
    error = RuntimeError('\nIndeterminate linear system detected while working near variable\n8070 (Symbol: p0).\n\n'
                         'Thrown when a linear system is ill-posed. ...\nSee the GTSAM Doxygen documentation')
    assert one_line(error) == (
        'RuntimeError: Indeterminate linear system detected while working near variable 8070 (Symbol: p0).'
    )
    assert one_line(ValueError()) == 'ValueError' and len(one_line(ValueError('x' * 1000))) < 220


def test_the_predictor_forecasts_at_most_max_pedestrians_nearest_to_the_robot() -> None:
    count = 500
    positions = np.stack([np.stack([np.full(2, 1.0 + k), np.zeros(2)], axis=-1) for k in range(count)])  # (P, 2, 2)
    history = History(positions[::-1].copy(), 0.1, np.zeros((2, 2)))  # farthest first; the robot at the origin
    ids = list(range(count))
    _, forecasts, warnings = ForecastService(CvmPredictor(), ServiceConfig(horizon=3, max_pedestrians=10)).forecast(
        ids, history
    )
    assert sorted(f.pedestrian for f in forecasts) == list(range(count - 10, count))
    assert any('10 nearest of 500' in w and '490 left out' in w for w in warnings)


def test_the_planner_solves_for_its_nearest_obstacles_and_says_so() -> None:
    config = PlannerConfig(max_pedestrians=3)
    obstacles = [
        PedestrianForecast(k, config.dt, np.tile([5.0 + k, 3.0], (config.horizon, 1)),
                           np.tile(0.01 * np.eye(2), (config.horizon, 1, 1)))
        for k in range(200)
    ]
    plan = MpcPlanner(config).plan((0.0, 0.0, 0.0), (10.0, 0.0), obstacles)
    assert '197 farther of 200 obstacles left out' in plan.message


def test_the_backend_stops_within_2_s_of_sigterm_while_steps_are_queued(ros_context, ros_env, spin_until) -> None:
    backend = subprocess.Popen(
        [sys.executable, '-m', 'dynoslam_backend.dynamic_slam_node', '--ros-args', '-p', 'odom_timeout:=1.0'],
        env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    try:
        node = Node('flood', context=ros_context)
        publisher = node.create_publisher(RangeBearingArray, 'detections', SENSOR_QOS)
        listener = Probe(ros_context, name='listener')
        assert spin_until([node, listener], lambda: publisher.get_subscription_count() > 0, 60.0)
        for step in range(60):  # capped sweeps of the same pedestrians, without odometry: they queue for 1 s ...
            publisher.publish(crowd_sweep((step + 1) * TICK_NS, 200))
        assert spin_until([listener], lambda: len(listener.poses) >= 2, 60.0)  # ... then run in one callback
        backend.send_signal(signal.SIGTERM)
        stopped = time.perf_counter()
        assert backend.wait(timeout=10.0) == 0
        assert time.perf_counter() - stopped < 2.0, backend.stdout.read()
        assert len(listener.poses) < 60
    finally:
        backend.kill()
        backend.wait()
