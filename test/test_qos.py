"""Sensor streams from anyone: best-effort and QoS-less bags replay into the backend; mismatches are named."""

from __future__ import annotations

from pathlib import Path

import pytest
from cli_process import CliProcess
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSPolicyKind, ReliabilityPolicy
from rosbags.highlevel import AnyReader
from rosbags.interfaces import QosReliability
from rosbags.rosbag2 import StoragePlugin, Writer
from std_msgs.msg import Int64

from dynoslam_backend.dynamic_slam_node import DynamicSlamNode
from dynoslam_common.qos import (
    STEP_QOS,
    AnyPublisherSubscription,
    best_effort,
    mismatch_message,
    publisher_events,
    reliable,
    subscription_events,
)
from dynoslam_msgs.msg import AgentStateArray
from dynoslam_tools.bag import replay_qos, to_rosbags_qos, typestore_with

SAMPLE_BAG = Path(__file__).resolve().parents[1] / 'bags' / 'sample'
SENSOR_TOPICS = ('/clock', '/odom', '/detections')


def rewritten(path: Path, reliability: ReliabilityPolicy | None) -> Path:
    """The sample bag's sensor topics, recorded as offered with ``reliability``, or with no profile at all."""
    with AnyReader([SAMPLE_BAG]) as reader:
        connections = [c for c in reader.connections if c.topic in SENSOR_TOPICS]
        messages = [(c.topic, t, bytes(d)) for c, t, d in reader.messages(connections=connections)]
        types = {c.topic: c.msgtype for c in connections}
    offered = best_effort(10) if reliability == ReliabilityPolicy.BEST_EFFORT else reliable(10)
    profiles = [] if reliability is None else [to_rosbags_qos(offered)]
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    writer.open()
    added = {
        topic: writer.add_connection(topic, msgtype, typestore=typestore_with([msgtype]), offered_qos_profiles=profiles)
        for topic, msgtype in types.items()
    }
    for topic, time_ns, data in messages:
        writer.write(added[topic], time_ns, data)
    writer.close()
    return path


def test_a_bag_without_profiles_replays_reliable_and_volatile() -> None:
    profile = replay_qos([])
    assert profile.reliability == ReliabilityPolicy.RELIABLE and profile.durability == DurabilityPolicy.VOLATILE
    assert replay_qos([to_rosbags_qos(best_effort(5))]).reliability == ReliabilityPolicy.BEST_EFFORT


@pytest.mark.parametrize('reliability', [None, ReliabilityPolicy.BEST_EFFORT])
def test_replayed_bag_gives_estimates(reliability, ros_context, ros_env, tmp_path, spin_until) -> None:
    bag = rewritten(tmp_path / 'bag', reliability)
    with AnyReader([bag]) as reader:
        offered = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
        sweeps = sum(c.msgcount for c in reader.connections if c.topic == '/detections')
    if reliability is None:
        assert all(profiles == [] for profiles in offered.values())
    else:
        assert all(p[0].reliability == QosReliability.BEST_EFFORT for p in offered.values())
    backend = DynamicSlamNode(context=ros_context, parameter_overrides=[Parameter('use_sim_time', value=True)])
    probe = Node('probe', context=ros_context)
    estimates: list[AgentStateArray] = []
    probe.create_subscription(AgentStateArray, 'slam/pedestrians', estimates.append, STEP_QOS)
    player = CliProcess(['replay', str(bag), '--rate', '5', '--wait-for-subscribers', '1'], ros_env)
    try:
        assert spin_until([backend, probe], lambda: player.process.poll() is not None, 60.0), player.output()
        assert player.finish() == 0, player.output()
        assert 'starting without' not in player.output()  # the backend matched every topic
        enough = sweeps * 4 // 5  # best-effort may drop a few under load (19 of 21 seen at load 18 on 2 cores)
        assert sweeps >= 20 and spin_until([], lambda: len(estimates) >= enough, 10.0), (len(estimates), sweeps)
        assert any(len(e.agents) > 0 for e in estimates)  # pedestrians estimated, not just empty steps
    finally:
        for node in (probe, backend):
            node.destroy_node()


def test_an_incompatible_pair_names_the_topic_and_both_policies(ros_context, spin_until) -> None:
    node = Node('qos_probe', context=ros_context)
    errors: list[str] = []
    strict = reliable(10)
    events = subscription_events(node, 'strict', strict, errors.append)
    node.create_subscription(Int64, 'strict', lambda _: None, strict, event_callbacks=events)
    loose = best_effort(10)
    offered = publisher_events(node, 'strict', loose, errors.append)
    node.create_publisher(Int64, 'strict', loose, event_callbacks=offered)
    try:
        assert spin_until([node], lambda: len(errors) >= 2, 10.0), errors
        subscription = next(e for e in errors if 'this subscription' in e)
        publisher = next(e for e in errors if 'this publisher' in e)
        assert 'strict' in subscription and 'reliability' in subscription
        assert 'has reliable' in subscription and 'publishers best_effort' in subscription
        assert 'has best_effort' in publisher and 'subscriptions reliable' in publisher
    finally:
        node.destroy_node()
    message = mismatch_message('/odom', QoSPolicyKind.DURABILITY, 'subscription', reliable(1), [])
    assert message.startswith('/odom: incompatible QoS durability: this subscription has volatile')


def test_any_publisher_subscription_stays_reliable_until_a_best_effort_publisher_comes(ros_context, spin_until) -> None:
    node = Node('any_publisher', context=ros_context)
    received: list[int] = []
    errors: list[str] = []
    warnings: list[str] = []
    subscription = AnyPublisherSubscription(
        node, Int64, 'numbers', lambda m: received.append(m.data), 100, errors.append, warnings.append
    )
    strict = node.create_publisher(Int64, 'numbers', reliable(10))
    try:
        assert spin_until([node], lambda: strict.get_subscription_count() == 1)
        assert subscription.profile.reliability == ReliabilityPolicy.RELIABLE  # reliable publishers: reliable
        strict.publish(Int64(data=1))
        assert spin_until([], lambda: received == [1])
        loose = node.create_publisher(Int64, 'numbers', best_effort(10))
        assert spin_until([], lambda: loose.get_subscription_count() == 1 and strict.get_subscription_count() == 1)
        assert subscription.profile.reliability == ReliabilityPolicy.BEST_EFFORT and errors == []
        assert 'numbers' in warnings[0] and 'best-effort' in warnings[0]
        loose.publish(Int64(data=2))
        strict.publish(Int64(data=3))
        assert spin_until([], lambda: sorted(received) == [1, 2, 3])
    finally:
        node.destroy_node()
