"""Recording and replay: rosbag2/MCAP bags that lose nothing on signals and replay with their content."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from cli_process import CliProcess
from conftest import REPO
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Int64
from test_backend_node import Probe, make_backend

from dynoslam_common.agent_ids import LANDMARK_ID_BASE
from dynoslam_common.ros_time import from_stamp
from dynoslam_msgs.msg import AgentStateArray
from dynoslam_sim.scenario import generate_scenario
from dynoslam_tools.bag import BagError, CrashSafeWriter, check_bag, incomplete, message_class, repair_bag

SAMPLE_BAG = REPO / 'bags' / 'sample'
RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)


def bag_messages(path: Path) -> dict[str, list]:
    """Topic -> decoded messages, in log-time order (decoded with rclpy, not compared as raw bytes)."""
    with AnyReader([path]) as reader:
        result: dict[str, list] = {c.topic: [] for c in reader.connections}
        for connection, _, data in reader.messages():
            result[connection.topic].append(deserialize_message(bytes(data), message_class(connection.msgtype)))
    return result


@pytest.mark.parametrize('stop_signal', [signal.SIGINT, signal.SIGTERM])
def test_recorder_keeps_every_message_it_received_when_stopped(
    ros_context, ros_env, tmp_path, spin_until, stop_signal
) -> None:
    node = Node('sequence_publisher', context=ros_context)
    publisher = node.create_publisher(Int64, 'sequence', RELIABLE)
    bag = tmp_path / 'bag'
    recorder = CliProcess(['record', '-o', str(bag), '--topics', 'sequence', '--json'], ros_env)
    assert spin_until([node], lambda: publisher.get_subscription_count() > 0, 30.0), recorder.output()

    publisher.publish(Int64(data=0))
    assert recorder.wait_for('first message on /sequence'), recorder.output()
    for value in range(1, 2000):
        publisher.publish(Int64(data=value))
        if value == 1000:
            recorder.process.send_signal(stop_signal)  # mid-stream
    assert recorder.finish() == 0, recorder.output()

    reported = recorder.json_result()
    values = [m.data for m in bag_messages(bag)['/sequence']]
    assert reported['messages'] == {'/sequence': len(values)}
    assert values == list(range(len(values)))  # in order, from the first, no gap
    assert (bag / 'metadata.yaml').is_file()


class Listener(Node):
    """Subscribes to every topic of the sample bag."""

    def __init__(self, context: object, topics: dict[str, type]) -> None:
        super().__init__('listener', context=context)
        self.received: dict[str, list] = {topic: [] for topic in topics}
        for topic, kind in topics.items():
            self.create_subscription(kind, topic, self.received[topic].append, RELIABLE)


def sample_topics() -> dict[str, type]:
    with AnyReader([SAMPLE_BAG]) as reader:
        return {c.topic: message_class(c.msgtype) for c in reader.connections}


def test_sample_bag_is_small_and_complete() -> None:
    size = sum(f.stat().st_size for f in SAMPLE_BAG.iterdir())
    assert size < 1024 * 1024
    recorded = bag_messages(SAMPLE_BAG)
    stamps = [from_stamp(m.header.stamp) for m in recorded['/ground_truth']]
    assert stamps == [k * 100_000_000 for k in range(len(stamps))]  # exact 0.1 s grid from t = 0
    assert len(recorded['/odom']) == len(stamps) - 1 >= 20


SAMPLE_SEED = 1  # bags/README.md: the command that recorded the sample
SAMPLE_TOPICS = {  # the default graph's: simulator, backend, predictor, planner
    '/clock', '/odom', '/detections', '/ground_truth', '/sim/markers', '/slam/robot_pose', '/slam/pedestrians',
    '/slam/landmarks', '/slam/landmarks/markers', '/predictions', '/predictions/markers', '/cmd_vel',
    '/planner/status',
}
POST_GATE = 13.8155  # squared Mahalanobis distance: the 99.9 % quantile of chi-square with 2 dof


def assert_near_the_true_posts(landmarks: AgentStateArray) -> None:
    """Each post in the message under its detection id (500000 + index), its true position inside the 99.9 %
    ellipse of its published covariance; at least the 7 posts within 10 m of the robot's start (the eighth is
    10.2 m away). A fixed distance does not fit every recording: after the sample's 2 s a post 8 m away is
    known to about 0.05 m (1 sigma), and 0.116 m has been seen."""
    posts = generate_scenario(SAMPLE_SEED).landmarks
    indices = [a.id - LANDMARK_ID_BASE for a in landmarks.agents]
    assert len(indices) >= 7 and set(indices) <= set(range(len(posts)))
    for agent, index in zip(landmarks.agents, indices, strict=True):
        error = np.array([agent.position.x, agent.position.y]) - posts[index]
        covariance = np.reshape(agent.covariance, (2, 2))
        assert np.linalg.eigvalsh(covariance).min() > 0, agent.id
        assert error @ np.linalg.solve(covariance, error) < POST_GATE, (agent.id, error, covariance)
        assert np.hypot(*error) < 0.3  # and a sane distance whatever the covariance says


def test_sample_bag_holds_the_default_graph_with_the_posts_on_slam_landmarks() -> None:
    recorded = bag_messages(SAMPLE_BAG)
    assert set(recorded) == SAMPLE_TOPICS
    stamps = [from_stamp(m.header.stamp) for m in recorded['/detections']]
    assert [from_stamp(m.header.stamp) for m in recorded['/slam/landmarks']] == stamps  # a map per step
    assert sum(d.id >= LANDMARK_ID_BASE for d in recorded['/detections'][0].detections) == 7  # posts on
    assert_near_the_true_posts(recorded['/slam/landmarks'][-1])


def test_the_replayed_sample_bag_gives_the_backend_the_true_posts(ros_context, ros_env, spin_until) -> None:
    """The sample's sensing replayed into a fresh dynamic_slam: its slam/landmarks are the true posts."""
    recorded = bag_messages(SAMPLE_BAG)
    start = generate_scenario(SAMPLE_SEED).robot_start
    backend = make_backend(ros_context, initial_pose=list(start))
    probe, clock = Probe(ros_context), Listener(ros_context, {'/clock': Clock})
    outputs = (*backend.output_publishers(), *backend.landmarks_pubs)
    assert spin_until([backend, probe, clock], lambda: all(p.get_subscription_count() for p in outputs))
    player = CliProcess(
        ['replay', str(SAMPLE_BAG), '--rate', '5', '--topics', 'clock', 'odom', 'detections',
         '--wait-for-subscribers', '1'],
        ros_env,
    )
    sweeps = len(recorded['/detections'])
    assert spin_until([], lambda: len(probe.landmarks) == sweeps, 60.0), (len(probe.landmarks), player.output())
    assert player.finish() == 0, player.output()
    assert_near_the_true_posts(probe.landmarks[-1])
    replayed = [[a.position.x, a.position.y] for a in probe.landmarks[-1].agents]
    original = [[a.position.x, a.position.y] for a in recorded['/slam/landmarks'][-1].agents]
    np.testing.assert_allclose(replayed, original, rtol=0, atol=1e-6)  # the recorded graph's backend, step for step


def test_replay_republishes_the_sample_bag(ros_context, ros_env, spin_until) -> None:
    recorded = bag_messages(SAMPLE_BAG)
    listener = Listener(ros_context, sample_topics())
    player = CliProcess(['replay', str(SAMPLE_BAG), '--rate', '5', '--wait-for-subscribers', '1', '--json'], ros_env)
    complete = lambda: all(len(listener.received[t]) == len(recorded[t]) for t in recorded)  # noqa: E731
    assert spin_until([listener], lambda: complete() and player.process.poll() is not None, 60.0), player.output()
    assert player.finish() == 0
    assert player.json_result()['published'] == sum(len(m) for m in recorded.values())

    for topic in ('/ground_truth', '/odom', '/detections'):
        assert listener.received[topic] == recorded[topic], topic  # decoded messages compare by value
    assert [from_stamp(m.clock) for m in listener.received['/clock']] == [
        from_stamp(m.clock) for m in recorded['/clock']
    ]


def test_replay_loop_jumps_back_in_time_and_stops_on_sigint(ros_context, ros_env, spin_until) -> None:
    listener = Listener(ros_context, {'/clock': Clock})
    player = CliProcess(
        ['replay', str(SAMPLE_BAG), '--rate', '20', '--loop', '--topics', 'clock', '--wait-for-subscribers', '1'],
        ros_env,
    )
    times = lambda: [from_stamp(m.clock) for m in listener.received['/clock']]  # noqa: E731
    jumped_back = lambda: any(b < a for a, b in zip(times(), times()[1:], strict=False))  # noqa: E731
    assert spin_until([listener], jumped_back, 60.0), player.output()
    player.process.send_signal(signal.SIGINT)
    assert player.finish() == 0, player.output()
    assert 'loops: ' in player.output() and 'loops: 0' not in player.output()


def recorded_count(bag: Path) -> int:
    """Messages metadata.yaml says the bag holds (0 while it has none or is being replaced)."""
    try:
        return yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']['message_count']
    except (OSError, TypeError, KeyError):
        return 0


def test_a_killed_recorder_leaves_a_bag_that_repair_makes_complete(
    ros_context, ros_env, tmp_path, spin_until
) -> None:
    node = Node('sequence_publisher', context=ros_context)
    publisher = node.create_publisher(Int64, 'sequence', RELIABLE)
    bag = tmp_path / 'bag'
    recorder = CliProcess(['record', '-o', str(bag), '--topics', 'sequence'], ros_env)
    assert spin_until([node], lambda: publisher.get_subscription_count() > 0, 30.0), recorder.output()
    assert (bag / 'metadata.yaml').is_file()  # written at the start
    for value in range(300):
        publisher.publish(Int64(data=value))
    assert spin_until([node], lambda: recorded_count(bag) == 300, 10.0), recorder.output()  # a checkpoint
    recorder.process.send_signal(signal.SIGKILL)
    recorder.finish()

    assert incomplete(bag) is not None
    with pytest.raises(BagError, match='dynoslam bag repair'):
        check_bag(bag)
    repair = CliProcess(['bag', 'repair', str(bag), '--json'], ros_env)
    assert repair.finish() == 0, repair.output()
    assert repair.json_result()['messages'] == {'/sequence': 300}
    assert incomplete(bag) is None
    assert [m.data for m in bag_messages(bag)['/sequence']] == list(range(300))


def copy_of_sample(tmp_path: Path) -> Path:
    bag = tmp_path / 'sample'
    shutil.copytree(SAMPLE_BAG, bag)
    return bag


def test_bad_bags_are_refused_in_one_line_before_replay(tmp_path) -> None:
    truncated = copy_of_sample(tmp_path / 'truncated')
    mcap = next(truncated.glob('*.mcap'))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    garbage = copy_of_sample(tmp_path / 'garbage')
    (garbage / 'metadata.yaml').write_text('rosbag2_bagfile_information: [\n')
    unknown = tmp_path / 'unknown'
    writer = CrashSafeWriter(unknown)
    writer.open()
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg('int64 data', 'nowhere_msgs/msg/Thing'))
    writer.add_connection('/x', 'nowhere_msgs/msg/Thing', typestore=store)
    writer.close()
    cases = {
        tmp_path / 'missing': 'no such bag directory',
        truncated: 'was not closed',
        garbage: 'unreadable',
        unknown: 'nowhere_msgs/msg/Thing is not installed',
    }
    for bag, reason in cases.items():
        with pytest.raises(BagError, match=reason):
            check_bag(bag)
    command = [sys.executable, '-m', 'dynoslam_tools.cli', 'replay', str(garbage)]
    result = subprocess.run(command, capture_output=True, text=True, check=False)
    assert result.returncode == 2 and result.stderr.count('\n') == 1 and 'Traceback' not in result.stderr

    assert repair_bag(garbage).messages == sum(len(m) for m in bag_messages(SAMPLE_BAG).values())
    check_bag(garbage)  # its metadata.yaml rebuilt from the MCAP file
