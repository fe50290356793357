"""ROS 2 node ``hsfm_sim``: runs one simulated episode and publishes clock, sensing and ground truth."""

from __future__ import annotations

import math
import signal
from typing import Any

from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry as OdometryMsg
from rclpy.publisher import Publisher
from rosgraph_msgs.msg import Clock
from visualization_msgs.msg import MarkerArray

from dynoslam_common.agent_ids import Association
from dynoslam_common.node_runner import EpisodeNode, run_node, unacknowledged
from dynoslam_common.parameters import check_choice, declare_defaults
from dynoslam_common.publisher_watch_hook import watch_publishers
from dynoslam_common.qos import SENSOR_QOS, STEP_QOS
from dynoslam_common.readiness import START_SIGNAL, announce_ready
from dynoslam_common.subscribers import SubscriberWait
from dynoslam_msgs.msg import AgentStateArray, RangeBearingArray
from dynoslam_sim import messages
from dynoslam_sim.controller import GoToGoalController
from dynoslam_sim.hsfm import HSFMParams
from dynoslam_sim.robot import unicycle_step
from dynoslam_sim.scenario import LandmarkLayout, ScenarioConfig, generate_scenario
from dynoslam_sim.sensors import Odometry, SensorConfig
from dynoslam_sim.simulation import Simulation, SimulationConfig, Status

COMMAND_QOS = SENSOR_QOS
ACK_TIMEOUT_S = 5.0  # [s wall] at episode end, for all topics together


def simulation_config(p: dict[str, Any]) -> SimulationConfig:
    """The core's configuration from the node's parameters."""
    return SimulationConfig(
        physics_dt=p['physics_dt'],
        steps_per_tick=p['steps_per_tick'],
        max_duration=p['max_duration'],
        goal_radius=p['goal_radius'],
        robot_visible=p['robot_visible'],
        hsfm=HSFMParams(speed_clip_factor=p['speed_clip_factor'] or None),
        sensors=SensorConfig(
            speed_std=p['odom_speed_std'],
            angular_speed_std=p['odom_angular_speed_std'],
            max_range=p['max_range'],
            field_of_view=p['field_of_view'],
            range_std=p['range_std'],
            bearing_std=p['bearing_std'],
            miss_probability=p['miss_probability'],
            clutter_rate=p['clutter_rate'],
            association=Association(check_choice('hsfm_sim', 'association', p['association'])),
        ),
    )


class HsfmSimNode(EpisodeNode):
    """Steps the simulator on a wall-clock timer (``real_time_factor``) and publishes every tick."""

    def __init__(self, **node_options: Any) -> None:
        super().__init__('hsfm_sim', **node_options)
        self.params = declare_defaults(self, 'dynoslam_sim')
        p = self.params
        num_pedestrians = p['num_pedestrians'] if p['num_pedestrians'] >= 0 else None
        scenario_config = ScenarioConfig(landmarks=p['landmarks'], landmark_layout=LandmarkLayout(p['landmark_layout']))
        self.scenario = generate_scenario(p['seed'], scenario_config, num_pedestrians=num_pedestrians)
        self.sim = Simulation(self.scenario, simulation_config(p))
        self.autopilot = GoToGoalController() if p['autopilot'] else None
        self.command: tuple[float, float] = (0.0, 0.0)
        self.command_time_ns: int | None = None  # sim time of the last external cmd_vel
        self.dead_reckoned = self.scenario.robot_start
        self.started = False
        self.start_wait: SubscriberWait | None = None  # made at the first check, after the publishers
        self.announced = False  # wait_for_start: readiness announced, now waiting for the start signal
        self.start_requested = not p['wait_for_start']
        if p['wait_for_start']:
            signal.signal(START_SIGNAL, self.on_start_signal)

        self.clock_pub = self.create_publisher(Clock, 'clock', SENSOR_QOS)
        self.odom_pub = self.create_publisher(OdometryMsg, 'odom', STEP_QOS)
        self.detections_pub = self.create_publisher(RangeBearingArray, 'detections', STEP_QOS)
        self.truth_pub = self.create_publisher(AgentStateArray, 'ground_truth', STEP_QOS)
        self.markers_pub = self.create_publisher(MarkerArray, 'sim/markers', SENSOR_QOS)
        self.create_subscription(Twist, 'cmd_vel', self.on_cmd_vel, COMMAND_QOS)
        watch_publishers(self, ['cmd_vel'])  # a second planner driving this robot?
        period = self.sim.tick_period_ns * 1e-9 / p['real_time_factor']
        self.timer = self.create_timer(period, self.on_tick)
        self.get_logger().info(
            f'seed {p["seed"]}: {self.scenario.num_pedestrians} pedestrians, robot {self.scenario.robot_start} '
            f'-> goal {self.scenario.robot_goal}, tick {self.sim.tick_period_ns * 1e-9:.3f} s, '
            f'real-time factor {p["real_time_factor"]}, detections with ids: {p["association"] == Association.IDS}'
        )

    def on_cmd_vel(self, message: Twist) -> None:
        """Take an external command; from the first one on, the autopilot is off."""
        speed, angular_speed = message.linear.x, message.angular.z
        if not (math.isfinite(speed) and math.isfinite(angular_speed)):
            self.get_logger().warning(f'ignoring non-finite cmd_vel ({speed}, {angular_speed})')
            return
        if self.autopilot is not None:
            self.get_logger().info('cmd_vel received: autopilot off')
            self.autopilot = None
        self.command = (speed, angular_speed)
        self.command_time_ns = self.sim.time_ns

    def wanted_subscribers(self) -> dict[str, tuple[Publisher, int]]:
        """Topic -> (publisher, subscribers to wait for): every topic, and odom and detections possibly more."""
        every, sensors = self.params['start_after_subscribers'], self.params['start_after_sensor_subscribers']
        return {
            'clock': (self.clock_pub, every),
            'odom': (self.odom_pub, max(every, sensors)),
            'detections': (self.detections_pub, max(every, sensors)),
            'ground_truth': (self.truth_pub, every),
            'sim/markers': (self.markers_pub, every),
        }

    def on_start_signal(self, *_: object) -> None:
        """The launcher's start (every node is ready): the next tick publishes t = 0."""
        self.start_requested = True

    def ready_to_start(self) -> bool:
        """True once the awaited subscribers are there (or the wait timed out) and, paused, the start came.

        Paused (``wait_for_start``), the readiness is announced once the subscribers are matched, and there is
        no ``start_timeout``: the launcher's readiness timeout decides.
        """
        if self.start_wait is None:
            wanted = {pub: count for pub, count in self.wanted_subscribers().values()}
            self.start_wait = SubscriberWait(wanted, self.params['start_timeout'])
        if self.params['wait_for_start']:
            missing = self.start_wait.missing()
            if not missing and not self.announced:
                counts = ', '.join(f'{topic} {wanted}' for topic, (_, wanted) in self.wanted_subscribers().items())
                announce_ready(f'paused, subscribers matched ({counts}); waiting for {START_SIGNAL.name}')
                self.announced = True
            if self.start_requested and not self.announced:
                self.get_logger().warning(f'started before the awaited subscribers were there: {missing}')
            return self.start_requested
        if not self.start_wait.done():
            return False
        if self.start_wait.timed_out:
            missing = self.start_wait.missing()
            self.get_logger().warning(f'starting without the awaited subscribers (topic: missing) {missing}')
        return True

    def current_command(self) -> tuple[float, float]:
        """Autopilot, the last fresh external command, or a stop when that is stale."""
        robot = self.sim.robot
        if self.autopilot is not None:
            return self.autopilot.command(robot.x, robot.y, robot.heading, self.scenario.robot_goal)
        age_s = (self.sim.time_ns - (self.command_time_ns or 0)) * 1e-9
        if age_s > self.params['cmd_vel_timeout']:
            self.get_logger().warning(f'cmd_vel is {age_s:.2f} s old: stopping', throttle_duration_sec=2.0)
            return 0.0, 0.0
        return self.command

    def on_tick(self) -> None:
        """Advance one control tick and publish everything measured at its end."""
        if not self.started:
            if not self.ready_to_start():
                return
            self.started = True
            self.publish_observation(None)
            return
        if self.sim.status is not Status.RUNNING:
            return
        odometry = self.sim.advance(*self.current_command())
        self.publish_observation(odometry)
        if self.sim.status is not Status.RUNNING:
            self.end_episode()

    def publish_observation(self, odometry: Odometry | None) -> None:
        """Clock first, then odometry (not at t = 0), detections, ground truth and markers."""
        now = self.sim.time_ns
        observation = self.sim.observe()
        self.clock_pub.publish(messages.clock_message(now))
        if odometry is not None:
            self.dead_reckon(odometry)
            self.odom_pub.publish(messages.odometry_message(now, odometry, self.dead_reckoned))
        self.detections_pub.publish(messages.detections_message(now, observation.detections))
        self.truth_pub.publish(messages.ground_truth_message(now, observation.ground_truth))
        self.markers_pub.publish(
            messages.agent_markers(
                now,
                observation.ground_truth,
                list(self.scenario.radii),
                self.scenario.robot_radius,
                self.scenario.robot_goal,
            )
        )

    def dead_reckon(self, odometry: Odometry) -> None:
        """Integrate the measured twist over one tick (unicycle, old heading)."""
        dt = self.sim.tick_period_ns * 1e-9
        self.dead_reckoned = unicycle_step(*self.dead_reckoned, odometry.speed, odometry.angular_speed, dt)

    def end_episode(self) -> None:
        """Log the outcome; end the process if configured to (exit code 1 if the physics diverged)."""
        status = self.sim.status
        sim_time = self.sim.time_ns * 1e-9
        log = self.get_logger().error if status is Status.DIVERGED else self.get_logger().info
        log(f'episode ended at t = {sim_time:.1f} s: {status.value}')
        if self.params['exit_at_episode_end']:
            publishers = [publisher for publisher, _ in self.wanted_subscribers().values()]
            for topic in unacknowledged(publishers, ACK_TIMEOUT_S):
                self.get_logger().warning(f'{topic}: not every subscriber acknowledged the last tick')
            self.finished.set_result(1 if status is Status.DIVERGED else 0)


def main(args: list[str] | None = None) -> int:
    """Entry point of ``hsfm_sim``."""
    return run_node(HsfmSimNode, args)


if __name__ == '__main__':
    raise SystemExit(main())
