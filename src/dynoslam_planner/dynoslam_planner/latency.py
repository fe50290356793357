"""The robot pose a command starts from: the estimate carried forward over the commands still being executed.

A plan's first command is executed from the tick it is sent at, t, over [t, t + dt]. The pose it is planned
from is older: the estimate of stamp s < t (in the node graph s = t - dt, because the backend has not yet
processed the state of the tick that woke the planner; in the in-process loop with a command delay of d
ticks, the last d planned commands are still queued). The predictions are shifted to t
(:mod:`dynoslam_planner.forecast_age`); the robot must be too, or the planner sees every pedestrian one tick
(0.1-0.15 m at walking speed) closer along its path than the robot and plans a first step that starts where
the robot no longer is. :func:`pose_at` carries the estimate forward over the commands sent in [s, t), each
held from its send time until the next one (the simulator's zero-order hold), on the exact unicycle arc.

Before this the node shifted the forecasts by their age (0.1 s) but not the pose, and the in-process loop
shifted neither while delaying the command by a tick: the two planned from different instants (the graph's
planner fell back 1.42 times per episode against the in-process 0.64 on seeds 6000-6049). Both now plan from
the instant the new command starts at.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SentCommand:
    """A command as sent: held from ``time`` until the next one."""

    time: float  # [s] when it was sent (the tick it was planned at)
    speed: float  # [m/s]
    angular_speed: float  # [rad/s]


def arc(pose: np.ndarray, speed: float, angular_speed: float, duration: float) -> np.ndarray:
    """The unicycle pose (x, y, theta) after holding (speed, angular_speed) for ``duration`` s (exact arc)."""
    x, y, heading = (float(v) for v in pose)
    turn = angular_speed * duration
    if abs(turn) < 1e-9:
        return np.array([x + speed * duration * math.cos(heading), y + speed * duration * math.sin(heading), heading])
    radius = speed / angular_speed
    return np.array(
        [
            x + radius * (math.sin(heading + turn) - math.sin(heading)),
            y - radius * (math.cos(heading + turn) - math.cos(heading)),
            heading + turn,
        ]
    )


def pose_at(
    pose: Sequence[float] | np.ndarray, pose_time: float, sent: Sequence[SentCommand], time: float
) -> np.ndarray:
    """``pose`` (x, y, theta) of ``pose_time`` carried forward to ``time`` under the commands ``sent``.

    ``sent`` is in send order; a command is held until the next one is sent, the last until ``time``. Before
    the first known command the robot is taken as standing. A ``time`` not after ``pose_time`` returns the
    pose unchanged (an estimate stamped after the tick is not moved back). The heading is wrapped to [-pi, pi).
    """
    current = np.asarray(pose, dtype=float).reshape(3).copy()
    for index, command in enumerate(sent):
        start = max(command.time, pose_time)
        end = min(sent[index + 1].time if index + 1 < len(sent) else time, time)
        if end > start:
            current = arc(current, command.speed, command.angular_speed, end - start)
    current[2] = (current[2] + math.pi) % (2.0 * math.pi) - math.pi
    return current
