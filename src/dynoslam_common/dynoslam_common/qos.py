"""QoS profiles of the node graph's topics (one definition for every node), and incompatible-QoS reports."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from rclpy.clock import Clock, ClockType
from rclpy.event_handler import (
    PublisherEventCallbacks,
    QoSOfferedIncompatibleQoSInfo,
    QoSRequestedIncompatibleQoSInfo,
    SubscriptionEventCallbacks,
)
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSPolicyKind, QoSProfile, ReliabilityPolicy
from rclpy.subscription import Subscription
from rclpy.timer import Timer


def reliable(depth: int) -> QoSProfile:
    """Reliable, volatile, keep the last ``depth`` messages."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


def latched() -> QoSProfile:
    """Reliable, transient local, the last message kept: what a late subscriber must still receive once (a
    model's metadata, published when it is loaded)."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
    )


def best_effort(depth: int) -> QoSProfile:
    """Best-effort, volatile, keep the last ``depth`` messages."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE,
    )


SENSOR_QOS = reliable(10)
"""Sensor streams and commands at 10 Hz: clock, odom, detections, ground_truth, markers, cmd_vel."""

STEP_QOS = reliable(100)
"""Streams whose every step counts (odom, detections, ground_truth; on both ends): 100 messages (10 s at 10 Hz)
of slack before a slow reader loses the oldest, where a depth of 10 lost steps of a 5x faster-than-real-time
run on a busy machine."""

_POLICY_FIELDS = {
    QoSPolicyKind.RELIABILITY: 'reliability',
    QoSPolicyKind.DURABILITY: 'durability',
    QoSPolicyKind.DEADLINE: 'deadline',
    QoSPolicyKind.LIVELINESS: 'liveliness',
    QoSPolicyKind.LIFESPAN: 'lifespan',
    QoSPolicyKind.HISTORY: 'history',
}


def _policy(profile: QoSProfile, field: str) -> str:
    value = getattr(profile, field)
    return getattr(value, 'name', str(value)).lower()


def mismatch_message(
    topic: str, kind: QoSPolicyKind, own_role: str, own: QoSProfile, others: Sequence[QoSProfile]
) -> str:
    """What an incompatible-QoS event means: the topic, the policy, this end's value and the other ends'."""
    field = _POLICY_FIELDS.get(kind)
    other_role = 'publishers' if own_role == 'subscription' else 'subscriptions'
    if field is None:
        return f'{topic}: incompatible QoS ({kind.name.lower()}) between this {own_role} and other {other_role}'
    theirs = sorted({_policy(p, field) for p in others}) or ['unknown']
    return (
        f'{topic}: incompatible QoS {field}: this {own_role} has {_policy(own, field)}, '
        f'the {other_role} {", ".join(theirs)}: no messages flow between them'
    )


def subscription_events(
    node: Node, topic: str, profile: QoSProfile, log: Callable[[str], None]
) -> SubscriptionEventCallbacks:
    """Event callbacks that ``log`` an incompatible publisher of ``topic`` by policy, naming both values."""

    def on_incompatible(info: QoSRequestedIncompatibleQoSInfo) -> None:
        others = [i.qos_profile for i in node.get_publishers_info_by_topic(node.resolve_topic_name(topic))]
        log(mismatch_message(topic, QoSPolicyKind(info.last_policy_kind), 'subscription', profile, others))

    return SubscriptionEventCallbacks(incompatible_qos=on_incompatible)


def publisher_events(
    node: Node, topic: str, profile: QoSProfile, log: Callable[[str], None]
) -> PublisherEventCallbacks:
    """Event callbacks that ``log`` an incompatible subscription of ``topic`` by policy, naming both values."""

    def on_incompatible(info: QoSOfferedIncompatibleQoSInfo) -> None:
        others = [i.qos_profile for i in node.get_subscriptions_info_by_topic(node.resolve_topic_name(topic))]
        log(mismatch_message(topic, QoSPolicyKind(info.last_policy_kind), 'publisher', profile, others))

    return PublisherEventCallbacks(incompatible_qos=on_incompatible)


class AnyPublisherSubscription:
    """A subscription to a stream that anyone may publish (a bag player, a driver, another team's node) that
    takes reliable and best-effort publishers alike.

    It starts reliable, as STEP_QOS: the writer then resends what transport drops, and the burst a node's
    outbox sends as soon as it sees the reader arrives whole (a best-effort reader lost all but the first 9
    of 31 such steps in ``test_end_to_end``). A reliable reader refuses a best-effort writer (a sensor
    driver's usual ``SensorDataQoS``): once a best-effort publisher shows up in the graph (checked every
    ``POLL_PERIOD_S`` of steady time, and on the incompatible-QoS event: Fast DDS raised that event only when
    the best-effort writer first published, 10 s late against a bag player waiting for its subscribers), it
    subscribes again best-effort, which matches both kinds, and says so. Any other incompatibility
    (durability, deadline) is logged as an error naming the topic, the policy and both ends' values.
    """

    POLL_PERIOD_S = 0.2

    def __init__(
        self, node: Node, msg_type: type, topic: str, callback: Callable[..., None], depth: int,
        log_error: Callable[[str], None], log_warning: Callable[[str], None],
    ) -> None:
        self.node, self.msg_type, self.topic, self.callback, self.depth = node, msg_type, topic, callback, depth
        self.log_error, self.log_warning = log_error, log_warning
        self.profile = reliable(depth)
        self.subscription = self._subscribe()
        self._switch_timer: Timer | None = None
        self._poll: Timer | None = node.create_timer(
            self.POLL_PERIOD_S, self._check_publishers, clock=Clock(clock_type=ClockType.STEADY_TIME)
        )

    @property
    def topic_name(self) -> str:
        """The resolved topic name (as ``Subscription.topic_name``)."""
        return self.subscription.topic_name

    def get_publisher_count(self) -> int:
        """Publishers matched to the current subscription (as ``Subscription.get_publisher_count``)."""
        return self.subscription.get_publisher_count()

    def _check_publishers(self) -> None:
        publishers = self.node.get_publishers_info_by_topic(self.node.resolve_topic_name(self.topic))
        if any(i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT for i in publishers):
            self._switch_to_best_effort()

    def _subscribe(self) -> Subscription:
        events = SubscriptionEventCallbacks(incompatible_qos=self._on_incompatible)
        return self.node.create_subscription(
            self.msg_type, self.topic, self.callback, self.profile, event_callbacks=events
        )

    def _on_incompatible(self, info: QoSRequestedIncompatibleQoSInfo) -> None:
        kind = QoSPolicyKind(info.last_policy_kind)
        if kind == QoSPolicyKind.RELIABILITY and self.profile.reliability == ReliabilityPolicy.RELIABLE:
            if self._switch_timer is None:  # not from inside the subscription's own event: on the next spin
                self._switch_timer = self.node.create_timer(0.001, self._switch_to_best_effort)
            return
        publishers = self.node.get_publishers_info_by_topic(self.node.resolve_topic_name(self.topic))
        others = [i.qos_profile for i in publishers]
        self.log_error(mismatch_message(self.topic, kind, 'subscription', self.profile, others))

    def _switch_to_best_effort(self) -> None:
        for timer in (self._switch_timer, self._poll):
            if timer is not None:
                self.node.destroy_timer(timer)
        self._switch_timer = self._poll = None
        if self.profile.reliability == ReliabilityPolicy.BEST_EFFORT:
            return
        self.node.destroy_subscription(self.subscription)
        self.profile = best_effort(self.depth)
        self.subscription = self._subscribe()
        self.log_warning(f'{self.topic}: a best-effort publisher: subscribed best-effort to take every publisher')
