"""The pose a command starts from: the estimate carried forward over the commands sent since its stamp."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dynoslam_planner.latency import SentCommand, arc, pose_at
from dynoslam_sim.robot import unicycle_step


def test_the_arc_matches_the_simulators_fine_euler_steps() -> None:
    """The simulator integrates a tick in 10 Euler steps; the exact arc is within 1 mm of them."""
    x, y, heading = 1.0, -2.0, 0.3
    for _ in range(10):
        x, y, heading = unicycle_step(x, y, heading, 1.5, 0.8, 0.01)
    np.testing.assert_allclose(arc(np.array([1.0, -2.0, 0.3]), 1.5, 0.8, 0.1), [x, y, heading], atol=1e-3)


def test_a_straight_arc_and_a_turn_in_place() -> None:
    straight = arc(np.array([0.0, 0.0, math.pi / 2]), 2.0, 0.0, 0.5)
    np.testing.assert_allclose(straight, [0.0, 1.0, math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(arc(np.array([1.0, 1.0, 0.0]), 0.0, 0.5, 1.0), [1.0, 1.0, 0.5], atol=1e-12)


def test_the_pose_of_the_last_tick_is_carried_over_the_command_being_executed() -> None:
    """The graph's case: pose stamped 1.0, the command sent at 1.0 runs until the tick at 1.1."""
    sent = [SentCommand(0.9, 0.0, 0.0), SentCommand(1.0, 1.0, 0.0)]
    np.testing.assert_allclose(pose_at((0.0, 0.0, 0.0), 1.0, sent, 1.1), [0.1, 0.0, 0.0], atol=1e-12)


def test_each_command_is_held_until_the_next_one() -> None:
    sent = [SentCommand(0.0, 1.0, 0.0), SentCommand(0.2, 0.0, 1.0), SentCommand(0.3, 2.0, 0.0)]
    pose = pose_at((0.0, 0.0, 0.0), 0.05, sent, 0.4)  # 0.15 s straight, 0.1 s turning in place, 0.1 s at 2 m/s
    np.testing.assert_allclose(pose, [0.15 + 0.2 * math.cos(0.1), 0.2 * math.sin(0.1), 0.1], atol=1e-12)


def test_no_known_command_or_a_pose_from_after_the_tick_leaves_the_pose() -> None:
    assert pose_at((1.0, 2.0, 0.5), 1.0, [], 1.3) == pytest.approx([1.0, 2.0, 0.5])
    assert pose_at((1.0, 2.0, 0.5), 1.3, [SentCommand(1.0, 1.0, 0.5)], 1.2) == pytest.approx([1.0, 2.0, 0.5])


def test_the_heading_is_wrapped() -> None:
    pose = pose_at((0.0, 0.0, 3.1), 0.0, [SentCommand(0.0, 0.0, 1.0)], 0.1)
    assert pose[2] == pytest.approx(3.2 - 2 * math.pi)
