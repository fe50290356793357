"""ROS 2 node ``mpc_planner``: the MPC core (:mod:`dynoslam_planner.mpc`) on ``slam/robot_pose`` and ``predictions``.

Every ``1 / rate`` s of the node clock (sim time under the launcher) it publishes one ``cmd_vel`` and one
``planner/status`` (``dynoslam_msgs/PlannerStatus``: what the tick planned from and how):

* the MPC command from the last pose towards ``goal`` around the last predictions, if the pose is fresh
  and the predictions at most ``max_forecast_age`` old: a forecast stamped t0 used at tick time t plans with
  its steps from t on (shifted by its age t - t0, interpolated, extrapolated past its last step:
  :mod:`dynoslam_planner.forecast_age`), so a late forecast keeps the robot moving; the pose, stamped
  s < t, is carried forward to t over the commands this node sent since s (:mod:`dynoslam_planner.latency`),
  so the robot and the pedestrians are planned from the same instant, the one the new command starts at;
* with ``cvm_fallback``, when the predictions are older than ``max_forecast_age`` or missing (the predictor
  died or is restarting) but the backend's ``slam/pedestrians`` are that fresh: constant-velocity forecasts of
  them (:func:`dynoslam_common.forecasts.constant_velocity`, their position covariance, the shared
  acceleration density), shifted by their age like a late forecast; ``planner/status`` says "CVM fallback";
* zero (stop, with a throttled warning) if the pose is older than ``pose_timeout`` or missing, if neither
  predictions nor (with the fallback) pedestrians are that fresh (unknown pedestrians: no trust, no motion),
  or once the estimated pose is within ``goal_radius`` of the goal (the core's ``stop_radius``);
* zero if the core's command is not finite (it never should be): nothing non-finite is ever published.

Predictions: each ``PedestrianPrediction`` becomes an :class:`PedestrianForecast` (``mean`` points, ``covariance``
4·T row-major). One with non-finite values, a covariance of the wrong size or a ``dt`` other than the
planner's is dropped with a warning; at each tick every obstacle is brought to the horizon from the tick's
time (one with fewer steps goes on with its last velocity).

``goal`` can be set while the node runs (``ros2 param set``, the soak's next episode): the pose and forecasts
of the old goal's episode are forgotten with it.

Static landmarks (posts) on ``slam/landmarks``, when the backend publishes them, are kept clear of as standing
obstacles with their estimated covariance (the last message; optional: the planner never waits for them).
"""

from __future__ import annotations

import math
import time
from collections import deque
from typing import Any

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped, Twist
from rclpy.node import Node
from rclpy.parameter import Parameter

from dynoslam_common.forecasts import CVM_ACCELERATION_DENSITY, PedestrianForecast, constant_velocity, static_obstacle
from dynoslam_common.node_runner import run_node
from dynoslam_common.parameters import declare_defaults
from dynoslam_common.publisher_watch_hook import watch_publishers
from dynoslam_common.qos import SENSOR_QOS, STEP_QOS, AnyPublisherSubscription, publisher_events, reliable
from dynoslam_common.readiness_hook import announce_when_matched
from dynoslam_common.ros_geometry import quaternion_yaw
from dynoslam_common.ros_time import from_stamp, to_stamp
from dynoslam_common.throttle import CauseThrottle, cause_of
from dynoslam_msgs.msg import AgentStateArray, PedestrianPrediction, PlannerStatus, PredictionArray
from dynoslam_planner.forecast_age import forecast_at
from dynoslam_planner.latency import SentCommand, pose_at
from dynoslam_planner.mpc import MpcPlanner, PlannerConfig, PlanStatus
from dynoslam_planner.warm_up import warm_up

WARN_PERIOD_S = 2.0
SENT_COMMANDS = 50  # commands kept to carry a pose forward: 5 s at 10 Hz, beyond any pose_timeout in use
STATUS_QOS = reliable(10)  # planner/status: one per tick, for monitors and recorders


def planner_config(p: dict[str, Any]) -> PlannerConfig:
    """The core's configuration from the node's parameters."""
    return PlannerConfig(
        max_speed=float(p['max_speed']),
        confidence=float(p['confidence']),
        max_pedestrians=int(p['max_pedestrians']),
        stop_radius=float(p['goal_radius']),
    )


def obstacle_of(prediction: PedestrianPrediction, config: PlannerConfig) -> PedestrianForecast | str:
    """The prediction as an obstacle (all its steps), or why it is unusable."""
    steps = len(prediction.mean)
    covariance = np.asarray(prediction.covariance, dtype=float)
    if steps == 0 or covariance.size != 4 * steps:
        return f'{steps} means and {covariance.size} covariance values (need 4 per mean)'
    if not math.isclose(prediction.dt, config.dt, rel_tol=1e-6):
        return f'dt {prediction.dt} s, the planner needs {config.dt} s'
    means = np.array([(p.x, p.y) for p in prediction.mean], dtype=float)
    covariances = covariance.reshape(steps, 2, 2)
    if not (np.isfinite(means).all() and np.isfinite(covariances).all()):
        return 'non-finite values'
    return PedestrianForecast(int(prediction.id), float(prediction.dt), means, covariances)


def obstacles_of(message: PredictionArray, config: PlannerConfig) -> tuple[list[PedestrianForecast], list[str]]:
    """The usable obstacles of a prediction array and a note per dropped prediction."""
    obstacles, dropped = [], []
    for prediction in message.predictions:
        result = obstacle_of(prediction, config)
        if isinstance(result, PedestrianForecast):
            obstacles.append(result)
        else:
            dropped.append(f'pedestrian {prediction.id}: {result}')
    return obstacles, dropped


def static_obstacles_of(message: AgentStateArray, config: PlannerConfig) -> list[PedestrianForecast]:
    """The finite static landmarks of the message as standing obstacles over the horizon."""
    obstacles = []
    for agent in message.agents:
        position = np.array([agent.position.x, agent.position.y])
        covariance = np.asarray(agent.covariance, dtype=float).reshape(2, 2)
        if np.isfinite(position).all() and np.isfinite(covariance).all():
            obstacles.append(static_obstacle(int(agent.id), position, config.horizon, config.dt, covariance))
    return obstacles


def cvm_obstacles_of(message: AgentStateArray, config: PlannerConfig) -> list[PedestrianForecast]:
    """Constant-velocity forecasts (the planner's horizon and dt) of the message's finite pedestrians.

    The message carries each position covariance, not the velocity's: the velocity counts as exact and the
    shared white-noise acceleration (``CVM_ACCELERATION_DENSITY``) is what grows the uncertainty.
    """
    agents = [
        a for a in message.agents
        if all(math.isfinite(v) for v in (a.position.x, a.position.y, a.velocity.x, a.velocity.y, *a.covariance))
    ]
    if not agents:
        return []
    positions = np.array([(a.position.x, a.position.y) for a in agents])
    velocities = np.array([(a.velocity.x, a.velocity.y) for a in agents])
    covariances = np.array([np.reshape(a.covariance, (2, 2)) for a in agents])
    means, forecast_covariances = constant_velocity(
        positions, velocities, config.horizon, config.dt, CVM_ACCELERATION_DENSITY, covariances
    )
    pairs = zip(agents, means, forecast_covariances, strict=True)
    return [PedestrianForecast(int(a.id), config.dt, m, c) for a, m, c in pairs]


class MpcPlannerNode(Node):
    """Subscribes ``slam/robot_pose`` and ``predictions``; publishes ``cmd_vel`` at ``rate``."""

    def __init__(self, **node_options: Any) -> None:
        super().__init__('mpc_planner', **node_options)
        self.params = p = declare_defaults(self, 'dynoslam_planner')
        if p['rate'] <= 0 or len(p['goal']) != 2:
            raise ValueError(f'rate must be > 0 and goal [x, y], got {p["rate"]}, {p["goal"]}')
        self.goal = (float(p['goal'][0]), float(p['goal'][1]))
        self.core = MpcPlanner(planner_config(p))
        self.pose: tuple[float, float, float] | None = None
        self.pose_stamp_ns = 0
        self.obstacles: list[PedestrianForecast] | None = None
        self.predictions_stamp_ns = 0
        self.static_obstacles: list[PedestrianForecast] = []  # the last slam/landmarks
        self.cvm_obstacles: list[PedestrianForecast] | None = None  # CVM of the last slam/pedestrians (fallback)
        self.pedestrians_stamp_ns = 0
        self.command = (0.0, 0.0)  # last published (v, omega), the core's current command
        self.sent: deque[SentCommand] = deque(maxlen=SENT_COMMANDS)  # what the pose is carried forward over
        self.last_plan = None
        log = self.get_logger().error
        self.cmd_pub = self.create_publisher(
            Twist, 'cmd_vel', SENSOR_QOS, event_callbacks=publisher_events(self, 'cmd_vel', SENSOR_QOS, log)
        )
        self.status_pub = self.create_publisher(
            PlannerStatus, 'planner/status', STATUS_QOS,
            event_callbacks=publisher_events(self, 'planner/status', STATUS_QOS, log),
        )
        self.inputs = [  # inputs from anyone: reliable, or best-effort once a best-effort publisher appears
            AnyPublisherSubscription(self, kind, topic, callback, STEP_QOS.depth, log, self.get_logger().warning)
            for kind, topic, callback in (
                (PoseWithCovarianceStamped, 'slam/robot_pose', self.on_pose),
                (PredictionArray, 'predictions', self.on_predictions),
            )
        ]
        inputs = self.inputs
        watch_publishers(self, [subscription.topic_name for subscription in inputs])  # a second backend/predictor?
        self.create_subscription(AgentStateArray, 'slam/landmarks', self.on_landmarks, STEP_QOS)  # optional
        if p['cvm_fallback']:  # optional too: only used when the predictions are late or missing
            self.create_subscription(AgentStateArray, 'slam/pedestrians', self.on_pedestrians, STEP_QOS)
        self.add_post_set_parameters_callback(self.on_parameters)
        self.create_timer(1.0 / p['rate'], self.on_timer)
        self.get_logger().info(f'goal {self.goal}, rate {p["rate"]} Hz')
        warm = warm_up(self.core, self.goal)  # before the first tick
        announce_when_matched(self, inputs, f'NLP built and solved once ({warm.status} in {warm.solve_time_s:.2f} s)')

    def warn(self, text: str) -> None:
        """A warning throttled per cause (the text with its numbers masked), counting the ones it hid."""
        if not hasattr(self, 'throttle'):
            self.throttle = CauseThrottle(WARN_PERIOD_S)
        if (admitted := self.throttle.text(cause_of(text), text, time.monotonic())) is not None:
            self.get_logger().warning(admitted)

    def on_pose(self, message: PoseWithCovarianceStamped) -> None:
        position = message.pose.pose.position
        pose = (position.x, position.y, quaternion_yaw(message.pose.pose.orientation))
        if not all(math.isfinite(v) for v in pose):
            self.warn('ignoring a non-finite slam/robot_pose')
            return
        self.pose, self.pose_stamp_ns = pose, from_stamp(message.header.stamp)

    def on_predictions(self, message: PredictionArray) -> None:
        obstacles, dropped = obstacles_of(message, self.core.config)
        if dropped:
            self.warn(f'dropping {len(dropped)} prediction(s): {"; ".join(dropped)}')
        self.obstacles, self.predictions_stamp_ns = obstacles, from_stamp(message.header.stamp)

    def on_landmarks(self, message: AgentStateArray) -> None:
        self.static_obstacles = static_obstacles_of(message, self.core.config)

    def on_pedestrians(self, message: AgentStateArray) -> None:
        self.cvm_obstacles = cvm_obstacles_of(message, self.core.config)
        self.pedestrians_stamp_ns = from_stamp(message.header.stamp)

    def on_parameters(self, parameters: list[Parameter]) -> None:
        """A new ``goal`` (a new episode): taken, the old episode's pose and forecasts forgotten; a bad one ignored."""
        for parameter in parameters:
            if parameter.name == 'goal':
                goal = [float(v) for v in parameter.value]
                if len(goal) != 2 or not all(math.isfinite(v) for v in goal):
                    self.get_logger().warning(f'ignoring the new goal {goal}: it must be [x, y], finite')
                    continue
                self.goal = (goal[0], goal[1])
                self.pose = self.obstacles = self.cvm_obstacles = None
                self.static_obstacles = []
                self.sent.clear()
                self.get_logger().info(f'new goal {self.goal}')

    def decide(self, now_ns: int, status: PlannerStatus) -> tuple[float, float]:
        """The command of this tick (zero with a warning on every fallback); fills in ``status``."""
        max_age = self.params['max_forecast_age']
        status.pose_age = (now_ns - self.pose_stamp_ns) * 1e-9 if self.pose is not None else math.nan
        status.forecast_age = (now_ns - self.predictions_stamp_ns) * 1e-9 if self.obstacles is not None else math.nan
        status.forecast_fresh = bool(status.forecast_age <= max_age)  # False for NaN
        status.forecast_shift = math.nan
        status.status = PlannerStatus.STOPPED
        if self.pose is None or status.pose_age > self.params['pose_timeout']:
            status.message = 'no fresh slam/robot_pose: stopping'
            self.warn(status.message)
            return 0.0, 0.0
        start = pose_at(self.pose, self.pose_stamp_ns * 1e-9, list(self.sent), now_ns * 1e-9)
        if self.core.at_goal(start, self.goal):
            status.status, status.message = PlannerStatus.GOAL_REACHED, 'goal reached: stopping'
            self.get_logger().info(status.message, throttle_duration_sec=WARN_PERIOD_S)
            return 0.0, 0.0
        config, aged = self.core.config, None
        if self.obstacles is not None:
            aged = forecast_at(self.obstacles, status.forecast_age, config.dt, config.horizon, max_age)
        late = ('no predictions' if self.obstacles is None
                else f'predictions {status.forecast_age:.2f} s old, more than {max_age:.2f} s')
        fallback = ''
        if aged is None and self.cvm_obstacles is not None:  # the backend's pedestrians, constant velocity
            age = (now_ns - self.pedestrians_stamp_ns) * 1e-9
            aged = forecast_at(self.cvm_obstacles, age, config.dt, config.horizon, max_age)
            fallback = f'CVM fallback ({late}): '
            if aged is not None:
                self.warn(f'{late}: CVM fallback on slam/pedestrians')
        if aged is None:
            status.message = f'{late}{" (pedestrians unknown)" if self.obstacles is None else ""}: stopping'
            self.warn(status.message)
            return 0.0, 0.0
        status.forecast_shift, status.obstacles = aged.shift, len(aged.obstacles) + len(self.static_obstacles)
        plan = self.core.plan(start, self.goal, aged.obstacles + self.static_obstacles, self.command)
        self.last_plan = plan
        status.solve_time, status.message = plan.solve_time_s, fallback + plan.message
        status.status = {
            PlanStatus.OPTIMAL: PlannerStatus.OPTIMAL,
            PlanStatus.FALLBACK: PlannerStatus.FALLBACK,
            PlanStatus.GOAL_REACHED: PlannerStatus.GOAL_REACHED,
        }[plan.status]
        if plan.status is PlanStatus.FALLBACK:
            self.warn(f'planner fallback: {plan.message}')
        if not (math.isfinite(plan.speed) and math.isfinite(plan.angular_speed)):
            status.status = PlannerStatus.STOPPED
            status.message = f'non-finite command ({plan.speed}, {plan.angular_speed}): stopping'
            self.warn(status.message)
            return 0.0, 0.0
        return float(plan.speed), float(plan.angular_speed)

    def on_timer(self) -> None:
        now_ns = self.get_clock().now().nanoseconds
        status = PlannerStatus(solve_time=0.0, obstacles=0)
        status.header.stamp, status.header.frame_id = to_stamp(now_ns), 'map'
        if self.sent and now_ns * 1e-9 < self.sent[-1].time:  # the clock jumped back (a bag loop)
            self.sent.clear()
        self.command = self.decide(now_ns, status)
        self.sent.append(SentCommand(now_ns * 1e-9, *self.command))
        message = Twist()
        message.linear.x, message.angular.z = self.command
        self.cmd_pub.publish(message)
        self.status_pub.publish(status)


def main(args: list[str] | None = None) -> int:
    return run_node(MpcPlannerNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
