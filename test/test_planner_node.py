"""The mpc_planner node in-process: it publishes the core's command on fresh inputs and stops on stale or bad ones;
the custom-planner template stops for a pedestrian ahead."""

from __future__ import annotations

import math

import numpy as np
import pytest
from geometry_msgs.msg import Point, PoseWithCovarianceStamped, Twist
from rclpy.node import Node
from rclpy.parameter import Parameter

from dynoslam_common.forecasts import PedestrianForecast
from dynoslam_common.qos import SENSOR_QOS, STEP_QOS
from dynoslam_common.ros_time import to_stamp
from dynoslam_msgs.msg import AgentState, AgentStateArray, PedestrianPrediction, PlannerStatus, PredictionArray
from dynoslam_planner.custom_planner_example import SPEED, CustomPlannerExample
from dynoslam_planner.mpc import MpcPlanner, PlannerConfig
from dynoslam_planner.mpc_planner_node import MpcPlannerNode, planner_config, static_obstacles_of

GOAL = (5.0, 0.0)
HORIZON, DT = 20, 0.1


def pose_message(stamp, x: float = 0.0, y: float = 0.0) -> PoseWithCovarianceStamped:
    message = PoseWithCovarianceStamped()
    message.header.stamp, message.header.frame_id = stamp, 'map'
    message.pose.pose.position.x, message.pose.pose.position.y = x, y
    message.pose.pose.orientation.w = 1.0
    return message


def standing(id_: int, x: float, y: float, variance: float = 0.05, steps: int = HORIZON) -> PedestrianPrediction:
    """A pedestrian predicted to stand at (x, y)."""
    return PedestrianPrediction(
        id=id_, dt=DT, mean=[Point(x=x, y=y) for _ in range(steps)], covariance=[variance, 0.0, 0.0, variance] * steps
    )


def predictions_message(stamp, *predictions: PedestrianPrediction) -> PredictionArray:
    message = PredictionArray(model='cvm', predictions=list(predictions))
    message.header.stamp, message.header.frame_id = stamp, 'map'
    return message


class Probe(Node):
    """Publishes the planner's inputs, records its cmd_vel."""

    def __init__(self, context) -> None:
        super().__init__('probe', context=context)
        self.pose_pub = self.create_publisher(PoseWithCovarianceStamped, 'slam/robot_pose', STEP_QOS)
        self.predictions_pub = self.create_publisher(PredictionArray, 'predictions', STEP_QOS)
        self.commands: list[tuple[float, float]] = []
        self.create_subscription(
            Twist, 'cmd_vel', lambda m: self.commands.append((m.linear.x, m.angular.z)), SENSOR_QOS
        )

    def send(self, node: Node, *predictions: PedestrianPrediction, age_s: float = 0.0, x: float = 0.0) -> None:
        """Pose and predictions stamped ``age_s`` before the node's clock."""
        stamp = to_stamp(node.get_clock().now().nanoseconds - int(age_s * 1e9))
        self.pose_pub.publish(pose_message(stamp, x))
        self.predictions_pub.publish(predictions_message(stamp, *predictions))


@pytest.fixture
def graph(ros_context, spin_until):
    """``make(**overrides)``: a planner node (goal GOAL, lenient timeouts unless overridden) and a probe."""
    made: list[Node] = []

    def make(**overrides: object) -> tuple[MpcPlannerNode, Probe]:
        values = {'goal': list(GOAL), 'pose_timeout': 5.0, 'max_forecast_age': 5.0, **overrides}
        planner = MpcPlannerNode(
            context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in values.items()]
        )
        probe = Probe(ros_context)
        made.extend([planner, probe])
        assert spin_until(
            [planner, probe],
            lambda: planner.count_subscribers('cmd_vel') > 0 and probe.count_subscribers('predictions') > 0,
            10.0,
        )
        return planner, probe

    yield make
    for node in made:
        node.destroy_node()


def first_planned(probe: Probe) -> tuple[float, float] | None:
    """The first non-zero command (the zeros before it are the no-input fallbacks)."""
    return next((c for c in probe.commands if c != (0.0, 0.0)), None)


def test_free_space_drives_towards_the_goal(graph, spin_until) -> None:
    planner, probe = graph()
    probe.send(planner)
    assert spin_until([], lambda: first_planned(probe) is not None, 20.0)
    speed, angular_speed = first_planned(probe)
    assert all(math.isfinite(v) for c in probe.commands for v in c)
    assert speed > 0.0 and abs(angular_speed) < 0.1


def test_pedestrian_ahead_gives_the_cores_first_plan(graph, spin_until) -> None:
    planner, probe = graph()
    pedestrian = standing(7, 1.5, 0.0)
    probe.send(planner, pedestrian)
    assert spin_until([], lambda: first_planned(probe) is not None, 20.0)
    command = first_planned(probe)

    obstacle = PedestrianForecast(0, 0.1, np.tile([1.5, 0.0], (HORIZON, 1)), np.tile(np.eye(2) * 0.05, (HORIZON, 1, 1)))
    reference = MpcPlanner(planner_config(planner.params)).plan((0.0, 0.0, 0.0), GOAL, [obstacle], (0.0, 0.0))
    assert command == pytest.approx((reference.speed, reference.angular_speed), abs=1e-6)
    free = MpcPlanner(planner_config(planner.params)).plan((0.0, 0.0, 0.0), GOAL, [], (0.0, 0.0))
    assert abs(command[1] - free.angular_speed) > 1e-3 or command[0] < free.speed - 1e-3  # turns or slows


def test_stale_predictions_stop_the_robot(graph, spin_until) -> None:
    planner, probe = graph(max_forecast_age=0.5)
    probe.send(planner, age_s=2.0)
    assert spin_until([], lambda: planner.obstacles is not None and len(probe.commands) >= 3, 20.0)
    assert planner.last_plan is None  # never planned
    assert set(probe.commands) == {(0.0, 0.0)}


def test_a_late_forecast_is_shifted_and_reported_on_planner_status(graph, spin_until) -> None:
    planner, probe = graph(max_forecast_age=0.5)
    statuses: list[PlannerStatus] = []
    probe.create_subscription(PlannerStatus, 'planner/status', statuses.append, SENSOR_QOS)
    walking = PedestrianPrediction(
        id=3, dt=DT, mean=[Point(x=2.0, y=-1.0 + 0.1 * k) for k in range(1, HORIZON + 1)],
        covariance=[0.05, 0.0, 0.0, 0.05] * HORIZON,
    )
    probe.send(planner, walking, age_s=0.3)
    planned = lambda: [s for s in statuses if s.status in (PlannerStatus.OPTIMAL, PlannerStatus.FALLBACK)]  # noqa: E731
    assert spin_until([], lambda: len(planned()) > 0, 20.0)
    status = planned()[0]
    assert status.forecast_fresh and status.obstacles == 1 and status.forecast_age >= 0.3
    assert status.forecast_shift == pytest.approx(status.forecast_age)
    assert status.pose_age >= 0.3 and status.solve_time > 0.0
    assert first_planned(probe) is not None  # it drives instead of stopping

    probe.send(planner, walking, age_s=0.8)  # beyond the bound: stop, as for no forecast
    stopped = lambda: [s for s in statuses if s.status == PlannerStatus.STOPPED and s.forecast_age >= 0.8]  # noqa: E731
    assert spin_until([], lambda: len(stopped()) > 0, 20.0)
    assert not stopped()[0].forecast_fresh and 'more than 0.50 s' in stopped()[0].message
    assert math.isnan(stopped()[0].forecast_shift)


def test_short_and_nan_predictions_publish_no_nan(graph, spin_until) -> None:
    planner, probe = graph()
    bad = standing(1, 1.5, 0.0)
    bad.mean[3].x = math.nan
    short = standing(2, 3.0, 2.0, steps=5)  # extended to the horizon at each tick
    probe.send(planner, bad, short)
    assert spin_until([], lambda: planner.last_plan is not None and first_planned(probe) is not None, 20.0)
    assert len(planner.obstacles) == 1 and planner.obstacles[0].means.shape == (5, 2)
    assert all(math.isfinite(v) for c in probe.commands for v in c)


def test_custom_planner_example_stops_for_a_pedestrian_ahead(ros_context, spin_until) -> None:
    example, probe = CustomPlannerExample(context=ros_context), Probe(ros_context)
    try:
        assert spin_until(
            [example, probe],
            lambda: example.count_subscribers('cmd_vel') > 0 and probe.count_subscribers('predictions') > 0,
            10.0,
        )
        probe.pose_pub.publish(pose_message(example.get_clock().now().to_msg()))
        assert spin_until([], lambda: example.robot_xy is not None)
        probe.predictions_pub.publish(predictions_message(example.get_clock().now().to_msg(), standing(1, 5.0, 0.0)))
        assert spin_until([], lambda: len(probe.commands) == 1)
        probe.predictions_pub.publish(predictions_message(example.get_clock().now().to_msg(), standing(1, 1.2, 0.0)))
        assert spin_until([], lambda: len(probe.commands) == 2)
        assert probe.commands == [(SPEED, 0.0), (0.0, 0.0)]
    finally:
        example.destroy_node()
        probe.destroy_node()


def test_static_landmarks_become_standing_obstacles() -> None:
    config = PlannerConfig(max_speed=1.0)
    message = AgentStateArray(
        agents=[
            AgentState(id=500001, position=Point(x=1.0, y=-2.0), covariance=[0.01, 0.0, 0.0, 0.02]),
            AgentState(id=500002, position=Point(x=math.nan, y=0.0), covariance=[0.01, 0.0, 0.0, 0.01]),
        ]
    )
    (post,) = static_obstacles_of(message, config)  # the non-finite one is dropped
    assert post.pedestrian == 500001 and post.dt == config.dt and post.means.shape == (config.horizon, 2)
    np.testing.assert_array_equal(post.means, np.tile([1.0, -2.0], (config.horizon, 1)))
    np.testing.assert_array_equal(post.covariances[-1], [[0.01, 0.0], [0.0, 0.02]])


def test_the_cvm_fallback_forecasts_the_backends_pedestrians_at_constant_velocity() -> None:
    from dynoslam_common.forecasts import CVM_ACCELERATION_DENSITY
    from dynoslam_msgs.msg import AgentState, AgentStateArray
    from dynoslam_planner.mpc import PlannerConfig
    from dynoslam_planner.mpc_planner_node import cvm_obstacles_of

    config = PlannerConfig()
    message = AgentStateArray()
    walker = AgentState(id=4, covariance=[0.01, 0.0, 0.0, 0.01])
    walker.position.x, walker.velocity.x = 1.0, 0.5
    broken = AgentState(id=5)
    broken.position.x = float('nan')
    message.agents = [walker, broken]
    [forecast] = cvm_obstacles_of(message, config)  # the non-finite one is left out
    t = config.dt * config.horizon
    assert forecast.pedestrian == 4 and forecast.horizon == config.horizon
    assert forecast.means[-1] == pytest.approx([1.0 + 0.5 * t, 0.0])
    assert forecast.covariances[-1][0, 0] == pytest.approx(0.01 + CVM_ACCELERATION_DENSITY * t**3 / 3)


def test_the_plan_starts_from_the_pose_carried_over_the_command_being_executed(graph) -> None:
    """The pose of the last tick, carried over the command sent then, is where the new command starts from."""
    from dynoslam_planner.latency import SentCommand

    planner, _ = graph()
    now_ns = 10_000_000_000
    planner.pose, planner.pose_stamp_ns = (0.0, 0.0, 0.0), now_ns - 100_000_000  # 0.1 s old
    planner.obstacles, planner.predictions_stamp_ns = [], now_ns
    planner.sent.extend([SentCommand(9.8, 0.0, 0.0), SentCommand(9.9, 1.5, 0.5)])  # executing since 9.9 s
    planner.command = (1.5, 0.5)
    command = planner.decide(now_ns, PlannerStatus())

    carried = (1.5 / 0.5 * math.sin(0.05), 1.5 / 0.5 * (1 - math.cos(0.05)), 0.05)  # 0.1 s on the arc
    core = MpcPlanner(planner_config(planner.params))
    reference = core.plan(carried, GOAL, [], (1.5, 0.5))
    stale = MpcPlanner(planner_config(planner.params)).plan((0.0, 0.0, 0.0), GOAL, [], (1.5, 0.5))
    assert command == pytest.approx((reference.speed, reference.angular_speed), abs=1e-6)
    assert command != pytest.approx((stale.speed, stale.angular_speed), abs=1e-6)
