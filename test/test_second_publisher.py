"""A second publisher of a node's input is named in one warning: the decision ROS-free, then a node in a graph."""

from __future__ import annotations

from cli_process import CliProcess
from nav_msgs.msg import Odometry
from rclpy.node import Node

from dynoslam_common.qos import STEP_QOS
from dynoslam_common.readiness import READY_MARK
from dynoslam_common.second_publisher import REPEAT_S, STALE_GRACE_S, PublisherWatch, extra_publisher_warning
from dynoslam_msgs.msg import RangeBearingArray

SIM, PLAYER = '/hsfm_sim', '/bag_player'


def test_one_publisher_is_fine_whoever_it_is_and_two_are_named_with_the_domain() -> None:
    assert extra_publisher_warning('/detections', [], 7) is None
    assert extra_publisher_warning('/detections', [SIM], 7) is None
    assert extra_publisher_warning('/detections', [PLAYER], 7) is None  # a replayed bag: legitimate alone
    text = extra_publisher_warning('/detections', [SIM, PLAYER], 7)
    assert text is not None and text.startswith('2 publishers on /detections: another graph on this ROS domain?')
    assert 'ROS_DOMAIN_ID=7' in text and '/bag_player, /hsfm_sim' in text
    assert extra_publisher_warning('/clock', [SIM, PLAYER], 7, expected=2) is None


def test_the_watch_warns_once_per_topic_and_period_and_counts_what_it_hid() -> None:
    watch = PublisherWatch(domain_id=3)
    assert watch.check({'/odom': [SIM], '/detections': [SIM]}, 0.0) == []
    first = watch.check({'/odom': [SIM], '/detections': [SIM, PLAYER]}, 1.0)
    assert len(first) == 1 and first[0].startswith('2 publishers on /detections')
    both = watch.check({'/odom': [SIM, PLAYER], '/detections': [SIM, PLAYER, '/mine']}, 2.0)
    assert len(both) == 1 and both[0].startswith('2 publishers on /odom')  # its own cause; /detections throttled
    for now in range(3, 20):
        assert watch.check({'/odom': [SIM], '/detections': [SIM, PLAYER]}, float(now)) == []  # still there
    again = watch.check({'/detections': [SIM, PLAYER]}, 1.0 + REPEAT_S)
    assert len(again) == 1 and again[0].endswith('(and 18 more like it since the last warning)')


def test_a_restarted_node_listed_twice_is_named_only_if_that_outlasts_a_dds_lease() -> None:
    watch = PublisherWatch(domain_id=3)
    assert watch.check({'/predictions': ['/motion_predictor', '/motion_predictor']}, 0.0) == []
    assert watch.check({'/predictions': ['/motion_predictor', '/motion_predictor']}, STALE_GRACE_S - 1.0) == []
    assert watch.check({'/predictions': ['/motion_predictor']}, STALE_GRACE_S) == []  # the old entry expired
    for now in (100.0, 100.0 + STALE_GRACE_S / 2):
        assert watch.check({'/clock': [SIM, SIM]}, now) == []  # two graphs' simulators: the same name ...
    [late] = watch.check({'/clock': [SIM, SIM]}, 100.0 + STALE_GRACE_S)  # ... named once it lasts
    assert late.startswith('2 publishers on /clock')


def test_the_backend_names_a_second_publisher_that_joins_on_its_input(ros_env, ros_context, spin_until) -> None:
    backend = CliProcess([], ros_env, module='dynoslam_backend.dynamic_slam_node')
    node = Node('simulator_stand_in', context=ros_context)
    odometry = node.create_publisher(Odometry, 'odom', STEP_QOS)
    detections = node.create_publisher(RangeBearingArray, 'detections', STEP_QOS)
    assert spin_until([node], lambda: odometry.get_subscription_count() and detections.get_subscription_count(), 60.0)
    assert backend.wait_for(READY_MARK, 60.0), backend.output()  # matched to the stand-in's two streams
    intruder = Node('other_graph_simulator', context=ros_context)
    intruder.create_publisher(RangeBearingArray, 'detections', STEP_QOS)
    assert backend.wait_for('2 publishers on /detections: another graph on this ROS domain?', 30.0), backend.output()
    warning = next(line for line in backend.lines if 'publishers on /detections' in line)
    assert f'ROS_DOMAIN_ID={ros_env["ROS_DOMAIN_ID"]}' in warning
    # /odom (one publisher) was checked in the same pass, before: never named
    assert not any('publishers on /odom' in line for line in backend.lines), backend.output()
    backend.process.terminate()
    assert backend.finish() == 0
