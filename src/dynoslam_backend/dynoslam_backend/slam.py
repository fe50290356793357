"""Online dynamic SLAM: iSAM2 as a fixed-lag smoother over a sliding window of steps.

Each step's variables are eliminated after the previous step's (constrained ordering by step), so the
newest variables sit in the root clique: their joint marginal is cheap, and the oldest step is a set of
leaves that ``marginalizeLeaves`` removes once it leaves the window (bounded memory and time over any run
length). Only the newest ``relinearize_steps`` steps may be relinearised; older linearisation points are
already accurate, and freezing them keeps every update local to the top of the tree. A failed update
(indeterminant system, numerical trouble) is logged and the smoother restarts from the last good estimate.

(GTSAM's IncrementalFixedLagSmoother does the same marginalisation but leaves the ordering to CCOLAMD:
measured here 8-12 ms per update and 35 ms for the marginals with 15 pedestrians under the CVM prior, against
about 3 ms and 0.4 ms this way; see README.)
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass

import gtsam
import numpy as np

from dynoslam_backend.factors import odometry_increment
from dynoslam_backend.graph import BackendConfig, GraphBuilder, NewVariables, VelocityPrior
from dynoslam_backend.inputs import DetectionsInput, OdometryInput, StepInput
from dynoslam_backend.keys import position_key, robot_key, velocity_key

LOG = logging.getLogger(__name__)
_RESTART_POSE_STD = (0.05, 0.05, 0.02)  # added to the last covariance when restarting after a failure


@dataclass(frozen=True)
class PedestrianEstimate:
    """One tracked pedestrian at the newest step."""

    pedestrian: int
    position: np.ndarray  # (2,)
    position_covariance: np.ndarray  # (2, 2)
    velocity: np.ndarray | None  # (2,), from the velocity node (CVM) or a finite difference
    velocity_covariance: np.ndarray | None  # (2, 2) with velocity nodes, else None
    position_velocity_covariance: np.ndarray | None  # (2, 2) cross block with velocity nodes, else None
    detected: bool  # detected at this step (else predicted through a miss)


@dataclass(frozen=True)
class StepEstimate:
    """The filtered estimate right after a step."""

    time_ns: int
    step: int
    robot_pose: np.ndarray  # (3,) x, y, theta
    robot_covariance: np.ndarray  # (3, 3) in Pose2 tangent coordinates
    pedestrians: list[PedestrianEstimate]
    problems: list[str]  # what was dropped or recovered from in this step


def _pose_array(pose: gtsam.Pose2) -> np.ndarray:
    return np.array([pose.x(), pose.y(), pose.theta()])


class DynamicSlam:
    """Robot and pedestrians in one sliding-window factor graph, updated once per sensor step."""

    def __init__(self, config: BackendConfig, initial_pose: tuple[float, float, float]) -> None:
        self.config = config
        self.initial_pose = gtsam.Pose2(*initial_pose)
        self.initial_covariance = np.diag(np.square(config.initial_pose_std))
        self.builder = GraphBuilder(config)
        self.step = -1
        self.time_ns: int | None = None
        self.latest = gtsam.Values()  # filtered estimates of the newest step's variables
        self.previous = gtsam.Values()  # and of the step before
        self.pedestrians_at: dict[int, list[int]] = {}  # step -> ids with a position variable (window only)
        self._new_smoother()

    def _new_smoother(self) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        params.relinearizeSkip = 1
        params.findUnusedFactorSlots = True  # reuse the slots of marginalised factors: bounded memory
        self.smoother = gtsam.ISAM2(params)
        self.keys_at: dict[int, list[int]] = {}  # step -> its variables still in the window

    def reset(self, initial_pose: tuple[float, float, float] | None = None) -> None:
        """Forget everything (for example when time jumps backwards); start again at ``initial_pose``."""
        self.__init__(self.config, initial_pose or _pose_array(self.initial_pose))

    def update(self, step_input: StepInput, velocity_priors: Mapping[int, VelocityPrior] | None = None) -> StepEstimate:
        """Add one step of measurements and return the new filtered estimate.

        Raises ValueError if the stamp does not increase (the caller decides: drop it or reset).
        """
        if self.time_ns is not None and step_input.time_ns <= self.time_ns:
            raise ValueError(f'stamp {step_input.time_ns} ns does not follow the last step ({self.time_ns} ns)')
        detections, problems = step_input.detections.valid()
        odometry = step_input.odometry
        if odometry is not None and (problem := odometry.problem()):
            problems.append(f'{problem}: using the last odometry instead')
            odometry = None
        elif odometry is None and self.step >= 0:
            problems.append('no odometry for this step: using the last one with inflated noise')
        step = self.step + 1
        dt = 0.0 if self.time_ns is None else (step_input.time_ns - self.time_ns) * 1e-9
        if self.step < 0:
            new = self.builder.first_step(step, self.initial_pose, self.initial_covariance, detections)
        else:
            known = gtsam.Values(self.latest)
            known.insert(self.previous)
            new = self.builder.next_step(step, dt, odometry, detections, known, velocity_priors)
        try:
            self._apply(step, new)
        except RuntimeError as error:
            problems.append(f'smoother update failed ({error}); restarted from the last estimate')
            LOG.warning(problems[-1])
            self._apply(step, self._restart(step, odometry, dt, detections))
        self.step, self.time_ns = step, step_input.time_ns
        return self._estimate(step, step_input.time_ns, dt, set(detections.ids.tolist()), problems)

    def _apply(self, step: int, new: NewVariables) -> None:
        """iSAM2 update in step order with old linearisation points frozen, then drop the oldest step."""
        self.keys_at[step] = list(new.values.keys())
        fresh_from = step - self.config.relinearize_steps
        params = gtsam.ISAM2UpdateParams()
        groups, frozen = gtsam.KeyGroupMap(), gtsam.KeyList()
        for key_step, keys in self.keys_at.items():
            for key in keys:
                if key_step >= fresh_from - 1:
                    groups.insert2(key, key_step - fresh_from + 2)
                if key_step < fresh_from:
                    frozen.push_back(key)
        params.constrainedKeys, params.noRelinKeys = groups, frozen
        self.smoother.update(new.factors, new.values, params)
        self.pedestrians_at[step] = new.pedestrians
        oldest = step - self.config.window_steps
        self.pedestrians_at.pop(oldest, None)
        if oldest in self.keys_at:
            leaves = gtsam.KeyList()
            for key in self.keys_at.pop(oldest):
                leaves.push_back(key)
            self.smoother.marginalizeLeaves(leaves)

    def _restart(
        self, step: int, odometry: OdometryInput | None, dt: float, detections: DetectionsInput
    ) -> NewVariables:
        """A fresh smoother anchored at the predicted pose with the last covariance, inflated."""
        pose = self.latest.atPose2(robot_key(step - 1))
        if odometry is not None:
            pose = pose.compose(odometry_increment(odometry, dt))
        covariance = self._robot_covariance(step - 1) + np.diag(np.square(_RESTART_POSE_STD))
        self._new_smoother()
        self.pedestrians_at.clear()
        return self.builder.first_step(step, pose, covariance, detections)

    def _robot_covariance(self, step: int) -> np.ndarray:
        try:
            return self.smoother.marginalCovariance(robot_key(step))
        except RuntimeError:  # the failed update may have left no usable marginal
            return np.diag(np.square(_RESTART_POSE_STD))

    def _estimate(self, step: int, time_ns: int, dt: float, detected: set[int], problems: list[str]) -> StepEstimate:
        """Newest estimates; one joint marginal of the newest step's variables gives every covariance."""
        estimates = gtsam.Values()
        for key in self.keys_at[step]:
            if gtsam.Symbol(key).chr() == ord('x'):
                estimates.insert(key, self.smoother.calculateEstimatePose2(key))
            else:
                estimates.insert(key, self.smoother.calculateEstimatePoint2(key))
        marginals = self.smoother.jointMarginalCovariance(gtsam.KeyVector(self.keys_at[step]))
        pedestrians = [
            self._pedestrian(p, step, dt, p in detected, estimates, marginals) for p in self.pedestrians_at[step]
        ]
        self.previous, self.latest = self.latest, estimates
        pose = estimates.atPose2(robot_key(step))
        return StepEstimate(
            time_ns, step, _pose_array(pose), marginals.at(robot_key(step), robot_key(step)), pedestrians, problems
        )

    def _pedestrian(
        self,
        pedestrian: int,
        step: int,
        dt: float,
        detected: bool,
        estimates: gtsam.Values,
        marginals: gtsam.JointMarginal,
    ) -> PedestrianEstimate:
        """Position with its marginal; velocity from the velocity node (CVM) or a finite difference."""
        key = position_key(pedestrian, step)
        position = estimates.atPoint2(key)
        velocity, velocity_covariance, cross = None, None, None
        if estimates.exists(velocity_node := velocity_key(pedestrian, step)):
            velocity = estimates.atPoint2(velocity_node)
            velocity_covariance = marginals.at(velocity_node, velocity_node)
            cross = marginals.at(key, velocity_node)
        elif step > 0 and self.latest.exists(previous := position_key(pedestrian, step - 1)):
            velocity = (position - self.latest.atPoint2(previous)) / dt
        return PedestrianEstimate(
            pedestrian, position, marginals.at(key, key), velocity, velocity_covariance, cross, detected
        )

    def histories(self, length: int) -> dict[int, np.ndarray]:
        """Smoothed positions of the newest ``length`` steps of every pedestrian tracked that long, oldest first."""
        if self.step + 1 < length:
            return {}
        steps = range(self.step - length + 1, self.step + 1)
        tracked = set(self.pedestrians_at.get(self.step, []))
        for step in steps:
            tracked &= set(self.pedestrians_at.get(step, []))
        return {
            p: np.array([self.smoother.calculateEstimatePoint2(position_key(p, s)) for s in steps])
            for p in sorted(tracked)
        }

    def estimate_at(self, step: int) -> tuple[np.ndarray, dict[int, np.ndarray]]:
        """Current (smoothed) robot pose and pedestrian positions of a step still in the window."""
        pose = _pose_array(self.smoother.calculateEstimatePose2(robot_key(step)))
        return pose, {
            p: self.smoother.calculateEstimatePoint2(position_key(p, step)) for p in self.pedestrians_at.get(step, [])
        }
