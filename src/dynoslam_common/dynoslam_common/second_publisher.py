"""Is someone else publishing a node's input? The decision, ROS-free (each node's check passes the counts).

Two graphs on one ``ROS_DOMAIN_ID`` cross-talk silently: a backend fed two simulators' sweeps sees time jump
back and forth and resets, a planner driven by two backends' poses zigzags. The launcher refuses such a domain
before it starts (:mod:`dynoslam_tools.domain_probe`), but a graph started later (a second launch with
``--allow-shared-domain``, a ``ros2 bag play`` of an old bag, a user's own simulator) joins unannounced. So
every node watches the publisher count of the streams it subscribes to and, when more than the one expected
publisher is there, says so in one warning naming the topic, the count and the domain.

One publisher is legitimate whoever it is: the simulator, or the replayer of a bag (``dynoslam replay`` is
then the single publisher of ``clock``, ``odom`` and ``detections``). A recorder only subscribes, it never
counts. The warning is throttled per topic (:class:`dynoslam_common.throttle.CauseThrottle`), so a second
publisher that stays is reported again at most every ``REPEAT_S``, with the count of checks it hid.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from dynoslam_common.throttle import CauseThrottle

CHECK_PERIOD_S = 1.0  # [s wall] between two looks at the graph (a local cache query: microseconds)
REPEAT_S = 60.0  # [s wall] a second publisher that stays is named again at most this often
EXPECTED_PUBLISHERS = 1


def extra_publisher_warning(topic: str, publishers: int, domain_id: int | str,
                            expected: int = EXPECTED_PUBLISHERS) -> str | None:
    """The warning for ``publishers`` on ``topic`` (None when there are at most ``expected``)."""
    if publishers <= expected:
        return None
    return (f'{publishers} publishers on {topic}: another graph on this ROS domain? (ROS_DOMAIN_ID={domain_id}; '
            'choose another with --domain-id, or stop the other publisher)')


@dataclass
class PublisherWatch:
    """Per topic, the warnings due for the latest publisher counts, throttled per topic."""

    domain_id: int | str
    expected: Mapping[str, int] = field(default_factory=dict)  # topic -> publishers that are fine (default 1)
    throttle: CauseThrottle = field(default_factory=lambda: CauseThrottle(REPEAT_S))

    def check(self, counts: Mapping[str, int], now_s: float) -> list[str]:
        """Warnings for the topics with too many publishers now (each at most once per ``REPEAT_S``)."""
        warnings = []
        for topic, count in counts.items():
            text = extra_publisher_warning(topic, count, self.domain_id, self.expected.get(topic, EXPECTED_PUBLISHERS))
            if text is not None and (admitted := self.throttle.text(('publishers', topic), text, now_s)) is not None:
                warnings.append(admitted)
        return warnings
