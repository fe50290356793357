"""A go-to-goal controller that drives the robot until a planner publishes ``cmd_vel``."""

from __future__ import annotations

import math
from dataclasses import dataclass

from dynoslam_sim.hsfm import wrap_angle


@dataclass(frozen=True)
class GoToGoalController:
    """Turn towards the goal proportionally to the heading error; drive slower when misaligned or close.

    v = cruise_speed * min(1, d / slowdown_radius) * max(0, cos(e)),  omega = heading_gain * e,
    where d is the distance to the goal and e the heading error. It ignores pedestrians: they avoid it.
    """

    cruise_speed: float = 1.0
    heading_gain: float = 1.5
    slowdown_radius: float = 1.0

    def command(self, x: float, y: float, heading: float, goal: tuple[float, float]) -> tuple[float, float]:
        """(v, omega) for a robot at (x, y, heading)."""
        dx, dy = goal[0] - x, goal[1] - y
        error = float(wrap_angle(math.atan2(dy, dx) - heading))
        speed = self.cruise_speed * min(1.0, math.hypot(dx, dy) / self.slowdown_radius) * max(0.0, math.cos(error))
        return speed, self.heading_gain * error
