"""QoS profiles of the node graph's topics (one definition for every node)."""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy


def reliable(depth: int) -> QoSProfile:
    """Reliable, volatile, keep the last ``depth`` messages."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.VOLATILE,
    )


SENSOR_QOS = reliable(10)
"""Sensor streams and commands at 10 Hz: clock, odom, detections, ground_truth, markers, cmd_vel."""
