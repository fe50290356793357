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

A node killed and started again (``respawn``) is listed twice for a while: DDS keeps the dead participant's
writer until its lease expires (Fast DDS: 20 s). So when the extra publishers only repeat node names already
there, the warning waits until that has lasted ``STALE_GRACE_S``; a publisher under another name (a replayer
beside the simulator, anyone's own node) is named at once. (The soak saw this: the planner named "2 publishers on
/predictions" right after the predictor's restart.)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from dynoslam_common.throttle import CauseThrottle

CHECK_PERIOD_S = 1.0  # [s wall] between two looks at the graph (a local cache query: microseconds)
REPEAT_S = 60.0  # [s wall] a second publisher that stays is named again at most this often
EXPECTED_PUBLISHERS = 1
STALE_GRACE_S = 30.0  # [s wall] longer than a dead participant's DDS lease (Fast DDS default 20 s)


def extra_publisher_warning(topic: str, publishers: Sequence[str], domain_id: int | str,
                            expected: int = EXPECTED_PUBLISHERS) -> str | None:
    """The warning for the ``publishers`` (their node names) on ``topic``; None when there are at most ``expected``."""
    if len(publishers) <= expected:
        return None
    return (f'{len(publishers)} publishers on {topic}: another graph on this ROS domain? (ROS_DOMAIN_ID={domain_id}; '
            f'publishers {", ".join(sorted(publishers))}; choose another domain with --domain-id, or stop the other '
            'publisher)')


def only_repeated_names(publishers: Sequence[str], expected: int = EXPECTED_PUBLISHERS) -> bool:
    """True if the publishers beyond ``expected`` repeat names already listed (a restarted node's stale entry?)."""
    return len(set(publishers)) <= expected


@dataclass
class PublisherWatch:
    """Per topic, the warnings due for the latest publisher counts, throttled per topic."""

    domain_id: int | str
    expected: Mapping[str, int] = field(default_factory=dict)  # topic -> publishers that are fine (default 1)
    throttle: CauseThrottle = field(default_factory=lambda: CauseThrottle(REPEAT_S))
    repeated_since: dict[str, float] = field(default_factory=dict)  # topic -> when only repeated names began

    def check(self, publishers: Mapping[str, Sequence[str]], now_s: float) -> list[str]:
        """Warnings for the topics with too many publishers (node names) now, each at most once per ``REPEAT_S``."""
        warnings = []
        for topic, names in publishers.items():
            expected = self.expected.get(topic, EXPECTED_PUBLISHERS)
            text = extra_publisher_warning(topic, names, self.domain_id, expected)
            if text is None or not only_repeated_names(names, expected):
                self.repeated_since.pop(topic, None)
            elif now_s - self.repeated_since.setdefault(topic, now_s) < STALE_GRACE_S:
                continue  # perhaps a restarted node, listed twice until its old entry expires
            if text is not None and (admitted := self.throttle.text(('publishers', topic), text, now_s)) is not None:
                warnings.append(admitted)
        return warnings
