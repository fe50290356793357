"""The dynamic_slam node in-process: it publishes exactly the core's estimates and survives bad input."""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass, replace

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.node import Node
from rclpy.parameter import Parameter
from visualization_msgs.msg import MarkerArray

from dynoslam_backend import messages
from dynoslam_backend.dynamic_slam_node import OUTPUT_QOS, DynamicSlamNode, backend_config
from dynoslam_backend.forecast import cvm_forecast
from dynoslam_backend.graph import BackendConfig
from dynoslam_backend.inputs import StepInput
from dynoslam_backend.slam import DynamicSlam, PedestrianEstimate, StepEstimate
from dynoslam_backend.tracking import SweepTracker
from dynoslam_common.parameters import load_defaults
from dynoslam_common.qos import SENSOR_QOS
from dynoslam_common.ros_time import from_stamp
from dynoslam_msgs.msg import AgentStateArray, PredictionArray, RangeBearing, RangeBearingArray
from dynoslam_sim import messages as sim_messages
from dynoslam_sim.controller import GoToGoalController
from dynoslam_sim.scenario import generate_scenario
from dynoslam_sim.simulation import Simulation, SimulationConfig

TICK_NS = 100_000_000
INITIAL_POSE = (-3.0, 1.5, 0.25)


@dataclass(frozen=True)
class Sweep:
    """One tick of sensor messages (no odometry at the episode's first tick)."""

    odometry: Odometry | None
    detections: RangeBearingArray


def simulated_sweeps(seed: int, num_pedestrians: int, ticks: int, start_ns: int = 0) -> list[Sweep]:
    """The simulator's odometry and detections messages of ``ticks + 1`` ticks, stamps shifted by ``start_ns``."""
    scenario = generate_scenario(seed, num_pedestrians=num_pedestrians)
    sim, controller = Simulation(scenario, SimulationConfig(max_duration=0.0)), GoToGoalController()
    sweeps = [Sweep(None, sim_messages.detections_message(start_ns, sim.observe().detections))]
    for _ in range(ticks):
        robot = sim.robot
        odometry = sim.advance(*controller.command(robot.x, robot.y, robot.heading, scenario.robot_goal))
        stamp = start_ns + sim.time_ns
        sweeps.append(
            Sweep(
                sim_messages.odometry_message(stamp, odometry, (0.0, 0.0, 0.0)),
                sim_messages.detections_message(stamp, sim.observe().detections),
            )
        )
    return sweeps


def node_parameters(**overrides: object) -> dict[str, object]:
    """The node's defaults with ``overrides``."""
    return {**load_defaults('dynoslam_backend', 'dynamic_slam'), 'initial_pose': list(INITIAL_POSE), **overrides}


class ReferenceCore:
    """The core run in-process on the same messages, with what the node would publish of each step."""

    def __init__(self, parameters: dict[str, object]) -> None:
        self.parameters = parameters
        self.core = DynamicSlam(backend_config(parameters), tuple(parameters['initial_pose']))
        self.tracker = SweepTracker() if parameters['association'] == 'none' else None  # the node's own association

    def step(
        self, detections: RangeBearingArray, odometry: Odometry | None, priors: dict | None = None
    ) -> tuple[StepEstimate, list[PedestrianEstimate]]:
        """One step (with learned ``priors``, if any); the estimate and its confirmed pedestrians."""
        p = self.parameters
        odometry_input = (
            None
            if odometry is None
            else messages.odometry_input(odometry, p['fallback_odom_speed_std'], p['fallback_odom_angular_speed_std'])
        )
        step_input = StepInput(
            from_stamp(detections.header.stamp), odometry_input, messages.detections_input(detections)
        )
        if self.tracker is None:
            estimate = self.core.update(step_input, priors)
        else:
            estimate = self.tracker.update(self.core, step_input, priors)
        return estimate, self.core.confirmed(estimate)


class Probe(Node):
    """Publishes sensor messages to the backend and collects everything it publishes."""

    def __init__(self, context: object, listen: bool = True, name: str = 'probe') -> None:
        super().__init__(name, context=context)
        self.odom_pub = self.create_publisher(Odometry, 'odom', SENSOR_QOS)
        self.detections_pub = self.create_publisher(RangeBearingArray, 'detections', SENSOR_QOS)
        self.poses: list[PoseWithCovarianceStamped] = []
        self.pedestrians: list[AgentStateArray] = []
        self.predictions: list[PredictionArray] = []
        self.markers: list[MarkerArray] = []
        self.landmarks: list[AgentStateArray] = []
        self.landmark_markers: list[MarkerArray] = []
        if listen:
            self.subscribe()

    def subscribe(self) -> None:
        """Subscribe to the backend's outputs."""
        for kind, topic, received in (
            (PoseWithCovarianceStamped, 'slam/robot_pose', self.poses),
            (AgentStateArray, 'slam/pedestrians', self.pedestrians),
            (PredictionArray, 'predictions', self.predictions),
            (MarkerArray, 'predictions/markers', self.markers),
            (AgentStateArray, 'slam/landmarks', self.landmarks),
            (MarkerArray, 'slam/landmarks/markers', self.landmark_markers),
        ):
            self.create_subscription(kind, topic, received.append, OUTPUT_QOS)

    def send(self, sweep: Sweep) -> None:
        """Odometry first, as the simulator does."""
        if sweep.odometry is not None:
            self.odom_pub.publish(sweep.odometry)
        self.detections_pub.publish(sweep.detections)

    def all_outputs(self, count: int) -> bool:
        """True once ``count`` steps of every output have arrived."""
        return min(len(self.poses), len(self.pedestrians), len(self.predictions), len(self.markers)) >= count


def make_backend(context: object, **parameters: object) -> DynamicSlamNode:
    overrides = [Parameter(name, value=value) for name, value in node_parameters(**parameters).items()]
    return DynamicSlamNode(context=context, parameter_overrides=overrides)


def connected(context: object, spin_until, **parameters: object) -> Probe:
    """A backend (spun by ``spin_until`` from now on) and a probe, matched both ways."""
    backend, probe = make_backend(context, **parameters), Probe(context)
    publishers = (probe.odom_pub, probe.detections_pub, *backend.output_publishers())
    assert spin_until([backend, probe], lambda: all(pub.get_subscription_count() > 0 for pub in publishers))
    return probe


def send_and_wait(probe: Probe, spin_until, sweep: Sweep) -> None:
    """Send one tick and wait for the backend's step of it."""
    count = len(probe.poses)
    probe.send(sweep)
    assert spin_until([], lambda: probe.all_outputs(count + 1)), f'no estimate for {sweep.detections.header.stamp}'


def yaw(pose: PoseWithCovarianceStamped) -> float:
    q = pose.pose.pose.orientation
    return math.atan2(2.0 * q.w * q.z, 1.0 - 2.0 * q.z * q.z)


def assert_step_published(
    pose: PoseWithCovarianceStamped,
    pedestrians: AgentStateArray,
    estimate: StepEstimate,
    confirmed: list[PedestrianEstimate],
    atol: float,
) -> None:
    """The published pose and pedestrians are the core's estimate (map-frame covariance) of the same stamp."""
    assert from_stamp(pose.header.stamp) == from_stamp(pedestrians.header.stamp) == estimate.time_ns
    assert pose.header.frame_id == pedestrians.header.frame_id == 'map'
    position = pose.pose.pose.position
    np.testing.assert_allclose([position.x, position.y], estimate.robot_pose[:2], rtol=0, atol=atol)
    assert abs(math.remainder(yaw(pose) - estimate.robot_pose[2], 2 * math.pi)) <= atol
    covariance = np.reshape(pose.pose.covariance, (6, 6))[np.ix_((0, 1, 5), (0, 1, 5))]
    expected = messages.map_frame_covariance(estimate.robot_pose, estimate.robot_covariance)
    np.testing.assert_allclose(covariance, expected, rtol=0, atol=atol)
    assert [a.id for a in pedestrians.agents] == [p.pedestrian for p in confirmed]
    for agent, pedestrian in zip(pedestrians.agents, confirmed, strict=True):
        np.testing.assert_allclose([agent.position.x, agent.position.y], pedestrian.position, rtol=0, atol=atol)
        np.testing.assert_allclose(agent.covariance, pedestrian.position_covariance.ravel(), rtol=0, atol=atol)
        if pedestrian.velocity is not None:
            np.testing.assert_allclose([agent.velocity.x, agent.velocity.y], pedestrian.velocity, rtol=0, atol=atol)


def assert_forecasts_published(predictions: PredictionArray, confirmed: list[PedestrianEstimate]) -> None:
    """20 SPD steps of 0.1 s per confirmed pedestrian with a velocity: the core's CVM forecast."""
    density = BackendConfig().forecast_acceleration_density
    expected = [cvm_forecast(p, 20, 0.1, density, 0.1) for p in confirmed if p.velocity is not None]
    assert [p.id for p in predictions.predictions] == [f.pedestrian for f in expected]
    for prediction, forecast in zip(predictions.predictions, expected, strict=True):
        assert len(prediction.mean) == 20 and math.isclose(prediction.dt, 0.1)
        means = [[point.x, point.y] for point in prediction.mean]
        np.testing.assert_allclose(means, forecast.means, rtol=0, atol=1e-9)
        covariances = np.reshape(prediction.covariance, (20, 2, 2))
        np.testing.assert_allclose(covariances, forecast.covariances, rtol=0, atol=1e-9)
        np.testing.assert_allclose(covariances, covariances.transpose(0, 2, 1), atol=1e-15)
        assert (np.linalg.eigvalsh(covariances) > 0).all()


def test_publishes_the_core_estimates_and_forecasts(ros_context, spin_until) -> None:
    probe = connected(ros_context, spin_until)
    reference = ReferenceCore(node_parameters())
    for sweep in simulated_sweeps(seed=4, num_pedestrians=6, ticks=12):
        send_and_wait(probe, spin_until, sweep)
        estimate, confirmed = reference.step(sweep.detections, sweep.odometry)
        assert_step_published(probe.poses[-1], probe.pedestrians[-1], estimate, confirmed, atol=1e-9)
        assert from_stamp(probe.predictions[-1].header.stamp) == estimate.time_ns
        assert probe.predictions[-1].model == 'cvm'
        assert_forecasts_published(probe.predictions[-1], confirmed)
    assert len(probe.pedestrians[0].agents) == 0  # detected once: not confirmed yet
    assert len(probe.pedestrians[-1].agents) == len(probe.predictions[-1].predictions) == 6
    assert probe.markers[-1].markers[0].action == 3  # DELETEALL, then 6 paths + 3 ellipses each
    assert len(probe.markers[-1].markers) == 1 + 6 * 4
    # the posts: static landmarks with the core's estimates and marginals, a post and an ellipse marker each
    assert spin_until([], lambda: len(probe.landmarks) == len(probe.landmark_markers) == len(probe.poses))
    expected = reference.core.landmark_estimates()
    published = probe.landmarks[-1]
    assert len(expected) >= 5 and [a.id for a in published.agents] == [e.landmark for e in expected]
    assert published.header.frame_id == 'map' and from_stamp(published.header.stamp) == estimate.time_ns
    for agent, landmark in zip(published.agents, expected, strict=True):
        np.testing.assert_allclose([agent.position.x, agent.position.y], landmark.position, rtol=0, atol=1e-9)
        np.testing.assert_allclose(agent.covariance, landmark.covariance.ravel(), rtol=0, atol=1e-9)
        assert agent.velocity.x == agent.velocity.y == 0.0
    assert len(probe.landmark_markers[-1].markers) == 1 + 2 * len(expected)


def with_detection(sweep: Sweep, pedestrian: int, range_: float) -> Sweep:
    extra = RangeBearing(id=pedestrian, range=range_, bearing=0.1, range_std=0.05, bearing_std=0.02)
    detections = RangeBearingArray(header=sweep.detections.header, detections=[*sweep.detections.detections, extra])
    return replace(sweep, detections=detections)


def with_nan_speed(sweep: Sweep) -> Sweep:
    odometry = copy.deepcopy(sweep.odometry)
    odometry.twist.twist.linear.x = math.nan
    return replace(sweep, odometry=odometry)


def test_bad_input_is_dropped_and_a_jump_back_resets(ros_context, spin_until) -> None:
    start_ns = 3_000_000_000  # so that the episode can jump back to 0 by more than time_jump_reset
    sweeps = simulated_sweeps(seed=2, num_pedestrians=3, ticks=3, start_ns=start_ns)
    probe = connected(ros_context, spin_until, min_track_detections=1, odom_timeout=60.0)  # no step by timeout
    reference = ReferenceCore(node_parameters(min_track_detections=1))
    expected = []

    send_and_wait(probe, spin_until, sweeps[0])
    expected.append(reference.step(sweeps[0].detections, None))
    bad_detections = with_detection(with_detection(sweeps[1], 900, math.nan), 901, -1.0)
    send_and_wait(probe, spin_until, bad_detections)
    expected.append(reference.step(bad_detections.detections, sweeps[1].odometry))
    assert {900, 901}.isdisjoint(a.id for a in probe.pedestrians[-1].agents)
    assert len(probe.pedestrians[-1].agents) == 3

    probe.send(sweeps[1])  # the same stamp again: ignored
    send_and_wait(probe, spin_until, with_nan_speed(sweeps[2]))  # odometry dropped: step without it
    expected.append(reference.step(sweeps[2].detections, None))
    send_and_wait(probe, spin_until, sweeps[3])
    expected.append(reference.step(sweeps[3].detections, sweeps[3].odometry))

    looped = simulated_sweeps(seed=2, num_pedestrians=3, ticks=1)  # back to t = 0: a bag loop
    probe.odom_pub.publish(looped[1].odometry)  # overtakes the jump: kept for the new timeline
    reference.core.reset(INITIAL_POSE)
    probe.send(looped[0])  # held until the next sweep confirms the new timeline
    count = len(probe.poses)
    probe.send(replace(looped[1], odometry=None))  # pairs with the odometry sent first
    assert spin_until([], lambda: probe.all_outputs(count + 2))
    expected.append(reference.step(looped[0].detections, None))
    expected.append(reference.step(looped[1].detections, looped[1].odometry))

    stamps = [from_stamp(p.header.stamp) for p in probe.poses]
    assert stamps == [start_ns + k * TICK_NS for k in range(4)] + [0, TICK_NS]
    for pose, pedestrians, (estimate, confirmed) in zip(probe.poses, probe.pedestrians, expected, strict=True):
        assert_step_published(pose, pedestrians, estimate, confirmed, atol=1e-9)
    restarted = probe.poses[4].pose.pose.position
    np.testing.assert_allclose([restarted.x, restarted.y, yaw(probe.poses[4])], INITIAL_POSE, atol=1e-9)
    assert expected[2][0].problems == ['no odometry for this step: using the last one with inflated noise']


def test_detections_without_odometry_step_after_the_timeout(ros_context, spin_until) -> None:
    timeout_s = 0.2
    sweeps = simulated_sweeps(seed=5, num_pedestrians=2, ticks=2)
    probe = connected(ros_context, spin_until, odom_timeout=timeout_s)
    reference = ReferenceCore(node_parameters())
    send_and_wait(probe, spin_until, sweeps[0])
    reference.step(sweeps[0].detections, None)

    sent = time.monotonic()
    send_and_wait(probe, spin_until, replace(sweeps[1], odometry=None))  # its odometry never comes
    assert time.monotonic() - sent >= timeout_s
    assert_step_published(probe.poses[-1], probe.pedestrians[-1], *reference.step(sweeps[1].detections, None), 1e-9)
    send_and_wait(probe, spin_until, sweeps[2])  # and the next one pairs normally
    estimate, confirmed = reference.step(sweeps[2].detections, sweeps[2].odometry)
    assert_step_published(probe.poses[-1], probe.pedestrians[-1], estimate, confirmed, 1e-9)
    assert estimate.problems == []


def test_outputs_wait_for_their_subscribers_and_lose_no_step(ros_context, spin_until) -> None:
    backend = make_backend(ros_context, publish_after_subscribers=1)
    sender = Probe(ros_context, listen=False)
    assert spin_until([backend, sender], lambda: sender.detections_pub.get_subscription_count() > 0)
    sweeps = simulated_sweeps(seed=1, num_pedestrians=2, ticks=2)
    for sweep in sweeps:
        sender.send(sweep)
    assert spin_until([], lambda: not backend.pairing.pending and len(backend.outbox.held) == 3)  # stepped, held back

    listener = Probe(ros_context, name='listener')  # subscribes to every output only now
    assert spin_until([listener], lambda: listener.all_outputs(3))
    assert [from_stamp(p.header.stamp) for p in listener.poses] == [0, TICK_NS, 2 * TICK_NS]
    assert [from_stamp(p.header.stamp) for p in listener.predictions] == [0, TICK_NS, 2 * TICK_NS]


def test_pose_covariance_is_rotated_into_the_map_frame_and_zero_sigmas_fall_back() -> None:
    along_robot_x = np.diag([4.0, 1.0, 0.5])
    rotated = messages.map_frame_covariance(np.array([0.0, 0.0, math.pi / 2]), along_robot_x)
    np.testing.assert_allclose(rotated, np.diag([1.0, 4.0, 0.5]), atol=1e-12)  # robot x is map y
    odometry = Odometry()
    odometry.twist.covariance[35] = 0.04
    converted = messages.odometry_input(odometry, 0.3, 0.7)
    assert converted.speed_std == 0.3 and math.isclose(converted.angular_speed_std, 0.2)


def test_node_defaults_are_the_core_defaults() -> None:
    """The YAML of the node and BackendConfig must not drift apart (evaluation and node run the same graph)."""
    assert backend_config(load_defaults('dynoslam_backend', 'dynamic_slam')) == BackendConfig()
