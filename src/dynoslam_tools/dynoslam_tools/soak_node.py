"""``soak_monitor`` node of ``dynoslam soak``: injects bad messages on the real topics and listens to the graph.

On each ``/clock`` tick (one per simulator sweep) the :class:`dynoslam_tools.soak.InjectionSchedule` may ask
for one bad message, published on ``detections`` or ``odom`` like the simulator's (so the backend sees a
second publisher there and says so). It records what the soak measures from the outside: clock ticks per
episode (the real-time factor), ground truth (collisions, and what a killed recorder must have kept), the
arrival of forecasts and every ``planner/status``. It sets the backend's ``initial_pose`` and the planner's
``goal`` for each new episode through their parameter services. Everything it records is read by the soak's
main thread under :attr:`lock`.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rosgraph_msgs.msg import Clock

from dynoslam_common.qos import SENSOR_QOS, STEP_QOS, reliable
from dynoslam_common.ros_time import from_stamp, to_stamp
from dynoslam_msgs.msg import AgentStateArray, PlannerStatus, PredictionArray, RangeBearing, RangeBearingArray
from dynoslam_tools.soak import (
    BACKWARD_S,
    FORWARD_S,
    OVERSIZED_DETECTIONS,
    BadMessage,
    InjectionSchedule,
)

PARAMETER_TIMEOUT_S = 10.0
UNKNOWN_ID = 4_000_000_000  # no pedestrian (ids from 1) and no landmark (ids from 500000) has it


@dataclass
class EpisodeTrace:
    """What the monitor saw of one episode."""

    first_clock: tuple[float, int] | None = None  # (wall s when the simulator published it, sim ns)
    last_clock: tuple[float, int] | None = None
    min_distance_m: float = math.inf


@dataclass(frozen=True)
class StatusTick:
    wall_s: float  # time.monotonic()
    status: int
    fresh: bool
    age_s: float
    message: str


@dataclass
class Observations:
    episodes: dict[int, EpisodeTrace] = field(default_factory=dict)
    truth: list[tuple[int, int]] = field(default_factory=list)  # (receive time.time_ns, stamp ns) of ground_truth
    predictions: list[float] = field(default_factory=list)  # time.monotonic() of each /predictions
    status: list[StatusTick] = field(default_factory=list)


def bad_message(kind: BadMessage, now_ns: int, rng: np.random.Generator) -> RangeBearingArray | Odometry:
    """One hostile message of ``kind`` at sim time ``now_ns``."""
    if kind in (BadMessage.EMPTY_ODOMETRY, BadMessage.NAN_ODOMETRY):
        message = Odometry()
        if kind is BadMessage.NAN_ODOMETRY:
            message.header.stamp = to_stamp(now_ns)
            message.twist.twist.linear.x = math.nan
            message.twist.twist.angular.z = math.inf
        return message
    message = RangeBearingArray()
    if kind is BadMessage.EMPTY_DETECTIONS:
        return message
    stamp = {BadMessage.ZERO_STAMP: 0, BadMessage.BACKWARD_STAMP: max(now_ns - int(BACKWARD_S * 1e9), 1),
             BadMessage.FORWARD_STAMP: now_ns + int(FORWARD_S * 1e9)}.get(kind, now_ns)
    message.header.stamp, message.header.frame_id = to_stamp(stamp), 'base_link'
    count = OVERSIZED_DETECTIONS if kind is BadMessage.OVERSIZED else 5
    ranges = rng.uniform(0.5, 8.0, count)
    bearings = rng.uniform(-math.pi, math.pi, count)
    if kind is BadMessage.NAN_RANGES:
        ranges[:] = math.nan
        bearings[:] = math.inf
    elif kind is BadMessage.NEGATIVE_RANGES:
        ranges = -ranges
    ids = [UNKNOWN_ID + k for k in range(count)] if kind is BadMessage.UNKNOWN_IDS else list(range(1, count + 1))
    message.detections = [
        RangeBearing(id=int(i), range=float(r), bearing=float(b), range_std=0.05, bearing_std=0.02)
        for i, r, b in zip(ids, ranges, bearings, strict=True)
    ]
    return message


class SoakMonitor(Node):
    """The soak's eyes and its injector."""

    def __init__(self, seed: int, probability: float) -> None:
        super().__init__('soak_monitor')
        self.lock = threading.Lock()
        self.seen = Observations()
        self.episode = -1  # set by the soak before each simulator start
        self.schedule = InjectionSchedule(seed, probability)
        self.rng = np.random.default_rng([seed, 1 + self.schedule.rng.integers(1 << 30)])
        self.detections_pub = self.create_publisher(RangeBearingArray, 'detections', STEP_QOS)
        self.odom_pub = self.create_publisher(Odometry, 'odom', STEP_QOS)
        self.create_subscription(Clock, 'clock', self.on_clock, SENSOR_QOS)
        self.create_subscription(AgentStateArray, 'ground_truth', self.on_truth, STEP_QOS)
        self.create_subscription(PredictionArray, 'predictions', self.on_predictions, reliable(100))
        self.create_subscription(PlannerStatus, 'planner/status', self.on_status, reliable(10))
        self.parameter_clients = {
            name: AsyncParameterClient(self, name) for name in ('dynamic_slam', 'mpc_planner')
        }

    def on_clock(self, message: Clock, info: Any) -> None:
        # the publisher's own wall time: the simulator's pace, not how late this process got the message
        now_ns, wall = from_stamp(message.clock), info['source_timestamp'] * 1e-9
        with self.lock:
            trace = self.seen.episodes.setdefault(self.episode, EpisodeTrace())
            trace.first_clock = trace.first_clock or (wall, now_ns)
            trace.last_clock = (wall, now_ns)
            kind = self.schedule.on_sweep()
        if kind is not None:
            bad = bad_message(kind, now_ns, self.rng)
            (self.odom_pub if isinstance(bad, Odometry) else self.detections_pub).publish(bad)

    def on_truth(self, message: AgentStateArray) -> None:
        robot = next((a for a in message.agents if a.id == 0), None)
        people = np.array([(a.position.x, a.position.y) for a in message.agents if a.id != 0]).reshape(-1, 2)
        with self.lock:
            self.seen.truth.append((time.time_ns(), from_stamp(message.header.stamp)))
            if robot is not None and len(people):
                distance = float(np.min(np.hypot(*(people - (robot.position.x, robot.position.y)).T)))
                trace = self.seen.episodes.setdefault(self.episode, EpisodeTrace())
                trace.min_distance_m = min(trace.min_distance_m, distance)

    def on_predictions(self, _: PredictionArray) -> None:
        with self.lock:
            self.seen.predictions.append(time.monotonic())

    def on_status(self, message: PlannerStatus) -> None:
        tick = StatusTick(time.monotonic(), int(message.status), bool(message.forecast_fresh),
                          float(message.forecast_age), str(message.message))
        with self.lock:
            self.seen.status.append(tick)

    def set_episode(self, episode: int, initial_pose: tuple[float, float, float], goal: tuple[float, float]) -> str:
        """The next episode's start (backend) and goal (planner); '' if both took them, else what failed."""
        with self.lock:
            self.episode = episode
        done = []
        for name, parameter in (
            ('dynamic_slam', Parameter('initial_pose', Parameter.Type.DOUBLE_ARRAY, [float(v) for v in initial_pose])),
            ('mpc_planner', Parameter('goal', Parameter.Type.DOUBLE_ARRAY, [float(v) for v in goal])),
        ):
            client = self.parameter_clients[name]
            if not client.wait_for_services(PARAMETER_TIMEOUT_S):
                done.append(f'{name}: no parameter service')
                continue
            event = threading.Event()
            future = client.set_parameters([parameter], callback=lambda _, done=event: done.set())
            if not event.wait(PARAMETER_TIMEOUT_S) or not future.done():
                done.append(f'{name}: no answer to set {parameter.name}')
            elif not all(r.successful for r in future.result().results):
                done.append(f'{name}: {parameter.name} refused')
        return '; '.join(done)
