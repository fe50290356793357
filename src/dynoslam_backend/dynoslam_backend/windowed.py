"""The windowed protocol (comparable with the paper's Table I): each window solved exactly, from scratch.

A window of W steps is built with the same :class:`GraphBuilder` as the online smoother, its first pose
anchored at a given pose (ground truth in the evaluation), and optimised to convergence with
Levenberg-Marquardt, where the reference runs 100 Adam steps that do not converge.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from dynoslam_backend.graph import BackendConfig, GraphBuilder
from dynoslam_backend.inputs import StepInput
from dynoslam_backend.keys import position_key, robot_key


@dataclass(frozen=True)
class WindowStep:
    """Optimised estimates of one step of a window."""

    robot_pose: np.ndarray  # (3,)
    pedestrians: dict[int, np.ndarray]  # id -> (2,) position, every pedestrian with a variable at this step
    detected: set[int]  # ids detected at this step


def solve_window(
    steps: Sequence[StepInput], anchor: tuple[float, float, float], config: BackendConfig
) -> list[WindowStep]:
    """Build the window's graph step by step (initial values from odometry and detections) and solve it."""
    builder = GraphBuilder(config)
    graph, initial = gtsam.NonlinearFactorGraph(), gtsam.Values()
    pedestrians_at, detected_at = [], []
    for index, step in enumerate(steps):
        detections, _ = step.detections.valid()
        if index == 0:
            anchor_covariance = np.diag(np.square(config.initial_pose_std))
            new = builder.first_step(0, gtsam.Pose2(*anchor), anchor_covariance, detections)
        else:
            dt = (step.time_ns - steps[index - 1].time_ns) * 1e-9
            odometry = step.odometry if step.odometry is not None and step.odometry.problem() is None else None
            new = builder.next_step(index, dt, odometry, detections, initial)
        graph.push_back(new.factors)
        initial.insert(new.values)
        pedestrians_at.append(new.pedestrians)
        detected_at.append(set(detections.ids.tolist()))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(50)
    result = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    return [
        WindowStep(
            np.array([(pose := result.atPose2(robot_key(i))).x(), pose.y(), pose.theta()]),
            {p: result.atPoint2(position_key(p, i)) for p in pedestrians},
            detected,
        )
        for i, (pedestrians, detected) in enumerate(zip(pedestrians_at, detected_at, strict=True))
    ]
