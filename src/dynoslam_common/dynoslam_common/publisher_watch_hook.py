"""A node's watch for second publishers of its inputs (:mod:`dynoslam_common.second_publisher`), on a steady timer."""

from __future__ import annotations

import time
from collections.abc import Sequence

from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.timer import Timer
from rclpy.topic_endpoint_info import TopicEndpointInfo

from dynoslam_common.second_publisher import CHECK_PERIOD_S, PublisherWatch


def _name(info: TopicEndpointInfo) -> str:
    """The publisher's node, or 'a node not yet named' (discovery can list a writer before its node's name)."""
    if 'UNKNOWN' in info.node_name:
        return 'a node not yet named'
    return f'{info.node_namespace.rstrip("/")}/{info.node_name}'


def watch_publishers(node: Node, topics: Sequence[str], period_s: float = CHECK_PERIOD_S) -> Timer:
    """Every ``period_s`` (wall), warn about each of ``topics`` (and ``/clock`` under sim time) with two or more
    publishers. Topics are resolved like the node's own subscriptions (relative to its namespace)."""
    watched = [node.resolve_topic_name(topic) for topic in topics]
    if node.get_parameter('use_sim_time').value:
        watched.append('/clock')
    watch = PublisherWatch(node.context.get_domain_id())

    def check() -> None:
        publishers = {topic: [_name(i) for i in node.get_publishers_info_by_topic(topic)] for topic in watched}
        for text in watch.check(publishers, time.monotonic()):
            node.get_logger().warning(text)

    return node.create_timer(period_s, check, clock=Clock(clock_type=ClockType.STEADY_TIME))
