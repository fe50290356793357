"""ROS 2 node ``dynamic_slam``: pairs odometry with detections by stamp and runs one core step per sweep.

Pairing: a sweep (``detections``) runs as a step as soon as the odometry with exactly its stamp is there
(the simulator publishes odometry first), or once it has waited ``odom_timeout`` seconds of wall time
(steady clock, so it also fires when ``/clock`` stalls at the end of a bag) -- then with no odometry, and
the core stands in the last one with inflated noise. A non-finite odometry is dropped, and its sweep runs at
once without odometry. The very first step needs no odometry. Sweeps run in stamp order.

Bad stamps: input stamped at or before the last step is dropped (repeated or late); detections stamped more
than ``time_jump_reset`` before it start a new timeline (bag loop): the graph restarts at ``initial_pose``.
An unexpected failure of the core restarts the graph at the last good pose; nothing non-finite is published.

Start-up: the outputs are held back (in order) until every output topic has ``publish_after_subscribers``
subscribers or ``publish_timeout`` s have passed, so that a recorder that discovers the node late still gets
the first estimate; the output QoS keeps that many steps (``OUTPUT_DEPTH``) so that the flush loses nothing.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.publisher import Publisher
from visualization_msgs.msg import MarkerArray

from dynoslam_backend import messages
from dynoslam_backend.forecast import Forecast, cvm_forecast
from dynoslam_backend.graph import BackendConfig, MotionPrior
from dynoslam_backend.inputs import DetectionsInput, OdometryInput, StepInput
from dynoslam_backend.slam import DynamicSlam, PedestrianEstimate, StepEstimate
from dynoslam_msgs.msg import AgentStateArray, PredictionArray, RangeBearingArray
from dynoslam_tools.node_runner import run_node
from dynoslam_tools.parameters import declare_defaults
from dynoslam_tools.prediction_messages import prediction_markers, predictions_message
from dynoslam_tools.qos import STEP_QOS, reliable
from dynoslam_tools.ros_time import from_stamp

OUTPUT_DEPTH = 100  # steps held back at start-up at most, and the outputs' history depth
OUTPUT_QOS = reliable(OUTPUT_DEPTH)
MAX_BUFFERED = 100  # odometry and sweeps waiting to be paired
CHECK_PERIOD_S = 0.05  # wall-clock period of the odometry-timeout and start-up checks
WARN_PERIOD_S = 2.0

PREDICTION_MODEL = 'cvm'


def backend_config(p: dict[str, Any]) -> BackendConfig:
    """The core's configuration from the node's parameters."""
    return BackendConfig(
        window_steps=p['window_steps'],
        motion_prior=MotionPrior(p['motion_prior']),
        acceleration_std=p['acceleration_std'],
        huber_k=p['huber_k'],
        max_missed_steps=p['max_missed_steps'],
        initial_pose_std=tuple(p['initial_pose_std']),
        forecast_acceleration_density=p['forecast_acceleration_density'],
    )


@dataclass
class PendingSweep:
    """Detections waiting for their odometry."""

    detections: DetectionsInput
    received_s: float  # time.monotonic() at arrival


def is_finite(estimate: StepEstimate) -> bool:
    """True if every published number of the estimate is finite."""
    arrays = [estimate.robot_pose, estimate.robot_covariance]
    for p in estimate.pedestrians:
        optional = (p.velocity, p.velocity_covariance, p.position_velocity_covariance)
        arrays += [p.position, p.position_covariance, *(a for a in optional if a is not None)]
    return all(np.isfinite(a).all() for a in arrays)


class DynamicSlamNode(Node):
    """Subscribes ``odom`` and ``detections``; publishes the robot pose, the pedestrians and CVM forecasts."""

    def __init__(self, **node_options: Any) -> None:
        super().__init__('dynamic_slam', **node_options)
        self.params = declare_defaults(self, 'dynoslam_backend')
        p = self.params
        if p['forecast_horizon'] < 1 or p['forecast_dt'] <= 0:
            raise ValueError(
                f'forecast_horizon must be >= 1 and forecast_dt > 0, got {p["forecast_horizon"]}, {p["forecast_dt"]}'
            )
        self.initial_pose = tuple(float(v) for v in p['initial_pose'])
        self.core = DynamicSlam(backend_config(p), self.initial_pose)
        self.last_good_pose = self.initial_pose  # of the last published estimate
        self.odometry: dict[int, OdometryInput | None] = {}  # stamp -> odometry (None: arrived, unusable)
        self.pending: dict[int, PendingSweep] = {}
        self.outbox: deque[tuple[Any, ...]] = deque(maxlen=OUTPUT_DEPTH)
        self.publishing = p['publish_after_subscribers'] <= 0
        self.wait_started = time.monotonic()

        self.pose_pub = self.create_publisher(PoseWithCovarianceStamped, 'slam/robot_pose', OUTPUT_QOS)
        self.pedestrians_pub = self.create_publisher(AgentStateArray, 'slam/pedestrians', OUTPUT_QOS)
        self.predictions_pub = self.create_publisher(PredictionArray, 'predictions', OUTPUT_QOS)
        self.markers_pub = self.create_publisher(MarkerArray, 'predictions/markers', OUTPUT_QOS)
        self.create_subscription(Odometry, 'odom', self.on_odometry, STEP_QOS)
        self.create_subscription(RangeBearingArray, 'detections', self.on_detections, STEP_QOS)
        self.create_timer(CHECK_PERIOD_S, self.on_check, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(
            f'initial pose {self.initial_pose}, motion prior {p["motion_prior"]}, window {p["window_steps"]} steps'
        )

    def warn(self, text: str) -> None:
        """A throttled warning (bad input must not flood the log)."""
        self.get_logger().warning(text, throttle_duration_sec=WARN_PERIOD_S)

    def jumped_back(self, stamp_ns: int) -> bool:
        """The stamp is more than ``time_jump_reset`` before the last step: a new timeline (bag loop)."""
        last = self.core.time_ns
        return last is not None and (last - stamp_ns) * 1e-9 > self.params['time_jump_reset']

    def is_late(self, stamp_ns: int, what: str) -> bool:
        """True (with a warning) for a stamp at or before the last step."""
        last = self.core.time_ns
        if last is None or stamp_ns > last:
            return False
        self.warn(f'dropping {what} stamped {stamp_ns * 1e-9:.3f} s: not after the last step ({last * 1e-9:.3f} s)')
        return True

    def start_new_timeline(self, stamp_ns: int) -> None:
        """Time jumped back: reset at the initial pose, keeping only the odometry of the new timeline."""
        self.get_logger().warning(
            f'detections stamped {stamp_ns * 1e-9:.3f} s, {(self.core.time_ns - stamp_ns) * 1e-9:.3f} s before the '
            f'last step: time jumped back (bag loop?), resetting at {self.initial_pose}'
        )
        self.odometry = {s: o for s, o in self.odometry.items() if self.jumped_back(s)}
        self.pending.clear()
        self.core.reset(self.initial_pose)
        self.last_good_pose = self.initial_pose

    def on_odometry(self, message: Odometry) -> None:
        """Buffer the odometry of a stamp; a non-finite one is kept as None (its sweep need not wait).

        Odometry from before a jump back in time is kept for the new timeline: only detections reset the graph,
        so that odometry overtaking the last detections of a bag loop cannot reset it early.
        """
        stamp = from_stamp(message.header.stamp)
        if not self.jumped_back(stamp) and self.is_late(stamp, 'odometry'):
            return
        odometry = messages.odometry_input(
            message, self.params['fallback_odom_speed_std'], self.params['fallback_odom_angular_speed_std']
        )
        if problem := odometry.problem():
            self.warn(f'dropping odometry at {stamp * 1e-9:.3f} s: {problem}')
            odometry = None
        self.odometry[stamp] = odometry
        self._bound(self.odometry)
        self.run_ready_steps()

    def on_detections(self, message: RangeBearingArray) -> None:
        """Queue a sweep (after a reset if time jumped back) and run every step that is ready."""
        stamp = from_stamp(message.header.stamp)
        if self.jumped_back(stamp):
            self.start_new_timeline(stamp)
        elif self.is_late(stamp, 'detections'):
            return
        if stamp in self.pending:
            self.warn(f'dropping a repeated sweep stamped {stamp * 1e-9:.3f} s')
            return
        self.pending[stamp] = PendingSweep(messages.detections_input(message), time.monotonic())
        self._bound(self.pending)
        self.run_ready_steps()

    def _bound(self, buffer: dict[int, Any]) -> None:
        while len(buffer) > MAX_BUFFERED:
            oldest = min(buffer)
            del buffer[oldest]
            self.warn(f'buffer full: dropping unpaired input stamped {oldest * 1e-9:.3f} s')

    def on_check(self) -> None:
        """Wall-clock tick: run sweeps whose odometry timed out; start publishing once subscribed."""
        self.run_ready_steps()
        if not self.publishing:
            self.flush_when_subscribed()

    def ready(self, stamp: int, sweep: PendingSweep) -> bool:
        """The sweep has its odometry (or needs none), or has waited long enough."""
        return (
            stamp in self.odometry
            or self.core.time_ns is None
            or time.monotonic() - sweep.received_s >= self.params['odom_timeout']
        )

    def run_ready_steps(self) -> None:
        """Run the pending sweeps in stamp order while the oldest is ready."""
        while self.pending:
            stamp = min(self.pending)
            if not self.ready(stamp, self.pending[stamp]):
                return
            sweep = self.pending.pop(stamp)
            self.run_step(StepInput(stamp, self.odometry.get(stamp), sweep.detections))
            for used in [s for s in self.odometry if s <= stamp and not self.jumped_back(s)]:
                del self.odometry[used]

    def run_step(self, step_input: StepInput) -> None:
        """One core update and its outputs; a failure or a non-finite estimate restarts the graph, the node goes on."""
        previous_ns = self.core.time_ns
        try:
            estimate = self.core.update(step_input)
        except Exception as error:  # the node must survive any failure of the core
            self.restart_core(f'step at {step_input.time_ns * 1e-9:.3f} s failed ({error!r})')
            return
        for problem in estimate.problems:
            self.warn(f'step at {estimate.time_ns * 1e-9:.3f} s: {problem}')
        if not is_finite(estimate):
            self.restart_core(f'non-finite estimate at {estimate.time_ns * 1e-9:.3f} s, not published')
            return
        self.last_good_pose = tuple(float(v) for v in estimate.robot_pose)
        step_dt = 0.0 if previous_ns is None else (estimate.time_ns - previous_ns) * 1e-9
        self.publish(self.output_messages(estimate, step_dt))

    def restart_core(self, reason: str) -> None:
        """After a failure: a fresh graph at the last good pose (the initial pose if there is none)."""
        self.get_logger().error(f'{reason}: restarting the graph at {self.last_good_pose}')
        self.core.reset(self.last_good_pose)

    def output_messages(self, estimate: StepEstimate, step_dt: float) -> tuple[Any, ...]:
        """Pose, confirmed pedestrians, their forecasts and the forecast markers of one step."""
        tracks = self.core.builder.tracks
        confirmed = messages.confirmed_pedestrians(estimate, tracks, self.params['min_track_detections'])
        forecasts = self.forecasts(confirmed, step_dt)
        return (
            messages.robot_pose_message(estimate),
            messages.pedestrians_message(estimate.time_ns, confirmed),
            predictions_message(estimate.time_ns, PREDICTION_MODEL, forecasts),
            prediction_markers(estimate.time_ns, forecasts),
        )

    def forecasts(self, pedestrians: list[PedestrianEstimate], step_dt: float) -> list[Forecast]:
        """Finite CVM forecasts of the pedestrians with a velocity estimate."""
        p = self.params
        horizon, dt, density = p['forecast_horizon'], p['forecast_dt'], p['forecast_acceleration_density']
        candidates = (cvm_forecast(pedestrian, horizon, dt, density, step_dt) for pedestrian in pedestrians)
        return [
            f for f in candidates if f is not None and np.isfinite(f.means).all() and np.isfinite(f.covariances).all()
        ]

    def publish(self, outputs: tuple[Any, ...]) -> None:
        """Publish one step's messages, or hold them back until the subscribers are there."""
        self.outbox.append(outputs)
        if not self.publishing:
            self.flush_when_subscribed()
        else:
            self.flush()

    def output_publishers(self) -> tuple[Publisher, ...]:
        """In the order of :meth:`output_messages`."""
        return self.pose_pub, self.pedestrians_pub, self.predictions_pub, self.markers_pub

    def flush_when_subscribed(self) -> None:
        """Start publishing once every output has the wanted subscribers, or after the timeout."""
        wanted = self.params['publish_after_subscribers']
        if all(pub.get_subscription_count() >= wanted for pub in self.output_publishers()):
            self.publishing = True
        elif time.monotonic() - self.wait_started > self.params['publish_timeout']:
            self.get_logger().warning(f'publishing without {wanted} subscriber(s) on every output')
            self.publishing = True
        if self.publishing:
            self.flush()

    def flush(self) -> None:
        """Publish everything held back, oldest first."""
        while self.outbox:
            for publisher, message in zip(self.output_publishers(), self.outbox.popleft(), strict=True):
                publisher.publish(message)


def main(args: list[str] | None = None) -> int:
    """Entry point of ``dynamic_slam``."""
    return run_node(DynamicSlamNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
