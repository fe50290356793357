"""Is another DynoSLAM graph running on this ROS domain? Looked up before a launch starts its nodes.

Two graphs on one ``ROS_DOMAIN_ID`` cross-talk silently: each backend gets both simulators' sweeps and resets
on every "time jump", each bag records both. A launch therefore looks, before it starts anything, for
publishers of the simulator's streams (``clock``, ``odom``, ``detections``) and refuses to start into a domain
where it finds one, naming the domain and how to choose another.

Discovery takes time: the probe watches the graph for up to ``timeout_s`` and returns as soon as it sees a
publisher. The default, 1 s (``DYNOSLAM_DOMAIN_PROBE_S`` overrides it), is what every launch into a free domain
waits: a participant on the same host is announced within a few hundred milliseconds on a quiet machine, but at
a load average of 15-20 on 2 cores the probe missed a simulator started before it, so a loaded or slow machine
can give it longer.
"""

from __future__ import annotations

import os
import time

SIMULATOR_STREAMS = ('/clock', '/odom', '/detections')
PROBE_SETTING = 'DYNOSLAM_DOMAIN_PROBE_S'
DEFAULT_PROBE_S = 1.0


def probe_timeout_s(environ: dict[str, str] | os._Environ[str] = os.environ) -> float:
    """The probe's time [s] from ``DYNOSLAM_DOMAIN_PROBE_S`` (a positive number), else 1 s."""
    text = environ.get(PROBE_SETTING, '')
    if not text:
        return DEFAULT_PROBE_S
    try:
        value = float(text)
    except ValueError:
        value = float('nan')
    if not value > 0 or value == float('inf'):
        raise ValueError(f'{PROBE_SETTING}={text!r}: expected a positive number of seconds')
    return value


def _name(namespace: str, name: str) -> str:
    """The publisher's node, or 'a node not yet named' (discovery can list a writer before its node's name)."""
    if 'UNKNOWN' in name:
        return 'a node not yet named'
    return f'{namespace.rstrip("/")}/{name}'


def other_graph(timeout_s: float | None = None, poll_s: float = 0.05) -> list[str]:
    """Descriptions ('/clock from hsfm_sim') of the simulator streams already published on this domain."""
    import rclpy
    from rclpy.context import Context

    from dynoslam_common.ros_env import apply_discovery

    timeout_s = probe_timeout_s() if timeout_s is None else timeout_s
    apply_discovery(os.environ)
    context = Context()
    rclpy.init(context=context, domain_id=int(os.environ.get('ROS_DOMAIN_ID', '0') or 0))
    node = rclpy.create_node('dynoslam_launch_probe', context=context, enable_rosout=False)
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            found = [
                f'{topic} from {_name(info.node_namespace, info.node_name)}'
                for topic in SIMULATOR_STREAMS
                for info in node.get_publishers_info_by_topic(topic)
            ]
            if found or time.monotonic() >= deadline:
                return found
            time.sleep(poll_s)  # polling the discovery database (there is no "discovery done" event)
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=context)
