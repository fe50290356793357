"""Online dynamic SLAM: iSAM2 over a sliding window of steps, rebuilt from the window's own factors.

Elimination order (:meth:`DynamicSlam._groups`): ordering every step's variables after the previous step's
puts the newest step in the root clique, but gives each variable its own clique with about a whole step as
separator: N cliques of O(N^2) per step, so O(N^3) work per update and O(W N^3) memory. Pedestrians are
linked to each other only through robot poses, so for a crowd wider than the window's robot poses each
pedestrian's older variables are eliminated first, step by step, and the window's robot poses last, in the
root with the newest step's pedestrian variables: each pedestrian then has its own branch of the Bayes tree
below the root, its newest step on top, as wide as the window whatever the crowd; an update re-eliminates the
top of each branch and the root (3 per robot pose of the window plus 4 per pedestrian), and the newest step's
joint marginal is read from the root. The choice is made at every rebuild. Measured on the benchmark's scenes
(``dynoslam bench backend``, CPU time per update, 100 steps, median / p95, then memory, busy machine): step
order 6.4 / 7.8 ms, 190 MB with 15 pedestrians; 24 / 27 ms, 460 MB with 30; 107 / 137 ms, 3 GB with 60;
robot poses last 9.3 / 14 ms, 162 MB; 20 / 31 ms, 181 MB; 53 / 78 ms, 228 MB. Only the
newest ``relinearize_steps`` steps may be relinearised; older linearisation points are already accurate
and freezing them keeps every update local to the top of the Bayes tree.

The window holds between W and W + R steps (R = ``rebuild_period``): when it is full, a fresh iSAM2 is
built from the factors of the newest W steps and the linearised marginal of everything older (on the oldest
kept step, as linear factors). That bounds memory and time over any run length. The exact marginal is
dense over every pedestrian of that step and would tie them all into one clique of the new tree; it is kept
as a star around the robot pose instead (:func:`~dynoslam_backend.factors.star_marginal`: the robot pose's
marginal and each pedestrian's joint with it exact, the pedestrians independent given it), which changed
the evaluation's RMSEs and NEES by at most 0.1 % (``dynoslam evaluate --episodes 20 --prior cvm``).
ISAM2.marginalizeLeaves would give a strict W-step window, but in gtsam 4.3 it loses variables whose
clique also holds newer frontals (later "Requested variable ... is not in this VectorValues"; and with the
robot poses in the root, the oldest ones are no leaves), and
IncrementalFixedLagSmoother, which avoids that, leaves the ordering to CCOLAMD: measured here 8-12 ms per
update and 35 ms for the marginals with 15 pedestrians under the CVM prior. A failed update (indeterminant
system, numerical trouble) is logged and the smoother restarts from the last good estimate.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

import gtsam
import numpy as np

from dynoslam_backend.factors import odometry_increment, star_marginal
from dynoslam_backend.graph import BackendConfig, GraphBuilder, MotionPrior, NewVariables, VelocityPrior
from dynoslam_backend.inputs import DetectionsInput, OdometryInput, StepInput
from dynoslam_backend.keys import (
    is_landmark_key,
    is_robot,
    landmark_key,
    pedestrian_of,
    position_key,
    robot_key,
    velocity_key,
)
from dynoslam_backend.landmarks import LandmarkEstimate, landmark_estimates
from dynoslam_common.throttle import one_line

SOLVER_ERRORS = (RuntimeError, IndexError, ValueError)  # what gtsam raises on an ill-posed or broken update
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


def map_frame_covariance(pose: np.ndarray, tangent_covariance: np.ndarray) -> np.ndarray:
    """Pose2 covariance from tangent (robot-frame x, y; theta) to map-frame coordinates (x, y, yaw).

    GTSAM perturbs a Pose2 on the right, p * Exp(xi), so xi's x, y are in the robot frame: to first order
    the map-frame error is J xi with J = blockdiag(R(theta), 1), hence R Sxy R^T for the position block,
    R Sxy,theta for the position-yaw cross terms and Stheta unchanged.
    """
    jacobian = np.eye(3)
    cos, sin = np.cos(pose[2]), np.sin(pose[2])
    jacobian[:2, :2] = [[cos, -sin], [sin, cos]]
    return jacobian @ tangent_covariance @ jacobian.T


def _pose_array(pose: gtsam.Pose2) -> np.ndarray:
    return np.array([pose.x(), pose.y(), pose.theta()])


class DynamicSlam:
    """Robot and pedestrians in one sliding-window factor graph, updated once per sensor step."""

    def __init__(
        self, config: BackendConfig, initial_pose: tuple[float, float, float], keep_retired: bool = False
    ) -> None:
        self.config = config
        self.keep_retired = keep_retired  # collect the smoothed estimates of steps leaving the window
        self.initial_pose = gtsam.Pose2(*initial_pose)
        self.initial_covariance = np.diag(np.square(config.initial_pose_std))
        self.builder = GraphBuilder(config)
        self.step = -1
        self.time_ns: int | None = None
        self.latest = gtsam.Values()  # filtered estimates of the newest step's variables
        self.previous = gtsam.Values()  # and of the step before
        self.pedestrians_at: dict[int, list[int]] = {}  # step -> ids with a position variable (window only)
        self.retired: list[tuple[int, np.ndarray, dict[int, np.ndarray]]] = []  # left the window, smoothed
        self._new_smoother()

    def _new_smoother(self) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        params.relinearizeSkip = 1
        params.findUnusedFactorSlots = True  # reuse the slots of marginalised factors: bounded memory
        self.smoother = gtsam.ISAM2(params)
        self.keys_at: dict[int, list[int]] = {}  # step -> its variables still in the window
        self.factors_at: dict[int, gtsam.NonlinearFactorGraph] = {}  # step -> the factors it added
        self.reach_at: dict[int, int] = {}  # step -> the oldest step its factors touch
        self.anchor = gtsam.NonlinearFactorGraph()  # marginal of the steps before the window
        self.frozen = gtsam.KeyList()  # keys whose linearisation point is fixed: every step up to frozen_through
        self.frozen_through = -1
        self.robot_last = False  # the elimination order until the next rebuild (see _groups)
        self.forgotten: set[int] = set()  # pedestrians to take out of the graph at the next update
        self.forgotten_landmarks: set[int] = set()  # landmarks to take out of the window at the next update
        self.retired_landmarks: set[int] = set()  # taken out, still in the marginal: eliminated at the next rebuild
        self.anchor_slots: set[int] = set()  # the smoother's slots of the marginal's factors

    def reset(self, initial_pose: tuple[float, float, float] | None = None) -> None:
        """Forget everything (for example when time jumps backwards); start again at ``initial_pose``."""
        pose = _pose_array(self.initial_pose) if initial_pose is None else tuple(initial_pose)
        self.__init__(self.config, pose, self.keep_retired)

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
        except SOLVER_ERRORS as error:
            problems.append(f'smoother update failed ({one_line(error)}); restarted from the last estimate')
            try:
                self._apply(step, self._restart(step, odometry, dt, detections))
            except SOLVER_ERRORS as again:  # the detections themselves are ill-posed: the robot goes on without
                problems.append(f'the restart failed too ({one_line(again)}); this step without its detections')
                detections = DetectionsInput.empty()
                self._apply(step, self._restart(step, odometry, dt, detections))
        self.step, self.time_ns = step, step_input.time_ns
        return self._estimate(step, step_input.time_ns, dt, set(detections.ids.tolist()), problems)

    def _apply(self, step: int, new: NewVariables) -> None:
        """iSAM2 update with old linearisation points frozen, in the order of :meth:`_groups`; then maybe rebuild.

        The steps whose variables may still move (the newest ``relinearize_steps``, and with the step order
        also the one below them) are always re-eliminated, so the constraint groups stay below the number of
        re-eliminated variables, as CCOLAMD needs. The frozen keys are kept in one list that grows by a step
        per update.
        """
        if not self.keys_at:
            self.robot_last = self._prefers_robot_last(len(new.pedestrians))
        self.keys_at[step] = [key for key in new.values.keys() if not is_landmark_key(key)]  # noqa: SIM118 (not a dict)
        top = max(min(self.keys_at), step - self.config.relinearize_steps - 1)
        for frozen_step in range(max(self.frozen_through + 1, min(self.keys_at)), top + 1):
            for key in self.keys_at.get(frozen_step, []):
                self.frozen.push_back(key)
        self.frozen_through = max(self.frozen_through, top)
        first_moving = min(top + 1, step) if self.robot_last else top
        reeliminate = gtsam.KeyList()
        for key_step in range(first_moving, step):
            for key in self.keys_at.get(key_step, []):
                reeliminate.push_back(key)
        params = gtsam.ISAM2UpdateParams()
        params.removeFactorIndices = self._take_out_forgotten()
        groups, last_group = self._groups(range(first_moving, step + 1))
        self._order_landmarks_last(groups, reeliminate, last_group, new.landmarks)
        params.constrainedKeys, params.noRelinKeys, params.extraReelimKeys = groups, self.frozen, reeliminate
        self.smoother.update(new.factors, new.values, params)
        self.factors_at[step] = new.factors
        self.reach_at[step] = min(step - 2, step if new.earliest_step is None else new.earliest_step)
        self.pedestrians_at[step] = new.pedestrians
        if len(self.keys_at) >= self.config.window_steps + self.config.rebuild_period:
            self._rebuild(step - self.config.window_steps + 1)

    def _prefers_robot_last(self, pedestrians: int) -> bool:
        """Robot poses last when a step is wider than the window's robot poses (see :meth:`_groups`).

        The step order's cliques are as wide as a step (3 for the pose, 2 per pedestrian and 2 more for its
        velocity with the CVM prior), the robot-last order's as the window's robot poses (3 each, W + R / 2
        of them on average), so the switch comes at 22 pedestrians with the default window. Measured on the
        benchmark's scenes (CPU time per update, median / p95, busy machine), step order against robot last:
        6.4 / 7.8 against 9.3 / 14 ms with 15 pedestrians, 24 / 28 against 22 / 33 ms with 30, 43 / 51
        against 33 / 47 ms with 40 (and 466 against 181 MB with 30, 870 against 198 MB with 40).
        """
        per_pedestrian = 4 if self.config.motion_prior is MotionPrior.CVM else 2
        return 3 + per_pedestrian * pedestrians > 3 * (self.config.window_steps + self.config.rebuild_period / 2)

    def _groups(self, steps: Iterable[int]) -> tuple[gtsam.KeyGroupMap, int]:
        """Elimination order of the variables of ``steps``, as CCOLAMD constraint groups, and the next free group
        (the static landmarks' group, eliminated after everything else: :meth:`_order_landmarks_last`).

        Step order (``robot_last`` false): each step's variables after the previous step's, the newest in the
        root clique. Every variable then gets its own clique with about a whole step as separator: N cliques
        of O(N^2) per step, cheap for a small crowd, O(N^3) work per update and O(W N^3) memory for a big one.

        Robot last: the older pedestrian variables step by step, then the root group, every robot pose of the
        window and the newest step's pedestrian variables. Pedestrians are linked only through robot poses,
        so each pedestrian's older variables form their own branch of the Bayes tree, hanging off the root,
        with its newest step at the top (an update touches only that top): the branches are as wide as the
        window whatever the crowd, and the root grows by 4 per pedestrian only.

        Groups are numbered densely from 0: each is non-empty, so every index stays below the number of
        re-eliminated variables. Variables outside ``steps`` that iSAM2 re-eliminates (older ones in the
        touched cliques) fall into group 0, before the newer ones, as they should.
        """
        steps = list(steps)
        groups, group = gtsam.KeyGroupMap(), 0
        if not self.robot_last:
            for step in steps:
                for key in self.keys_at[step]:
                    groups.insert2(key, group)
                group += 1
            return groups, group
        for step in steps[:-1]:
            pedestrian_keys = [key for key in self.keys_at.get(step, []) if not is_robot(key)]
            for key in pedestrian_keys:
                groups.insert2(key, group)
            group += bool(pedestrian_keys)
        for key in self.keys_at[steps[-1]]:
            groups.insert2(key, group)
        for step in self.keys_at:
            groups.insert2(robot_key(step), group)
        return groups, group + 1

    def _rebuild(self, first: int) -> None:
        """A fresh iSAM2 over steps ``first``..newest: their factors plus the marginal of everything older.

        The factors of the steps up to ``first`` (and the previous marginal) are linearised at the current
        estimate and the older variables eliminated (pedestrians first, then robot poses): what remains is the
        Gaussian marginal on the variables of ``first``, kept as linear factors (their linearisation point is
        fixed from then on). That marginal is dense over every pedestrian of ``first``, and would tie all of
        them into one clique of the new tree; it is kept as a star instead (:func:`star_marginal`): the
        robot pose's marginal and each pedestrian's joint with it exact, pedestrians independent given it.
        """
        everything = self.smoother.calculateEstimate()
        if self.keep_retired:
            self.retired += [(step, *self._step_from(everything, step)) for step in self.keys_at if step < first]
        removed = gtsam.NonlinearFactorGraph()
        removed.push_back(self.anchor)
        factors = self._split_factors(first, removed)
        old = [key for step in sorted(s for s in self.keys_at if s < first) for key in self.keys_at[step]]
        old += [landmark_key(landmark) for landmark in sorted(self.retired_landmarks)]  # off the map: out with them
        ordering = gtsam.Ordering()
        for key in sorted(old, key=is_robot):  # stable: pedestrians step by step, then the robot poses
            ordering.push_back(key)
        _, marginal = removed.linearize(everything).eliminatePartialMultifrontal(ordering)
        remaining = list(marginal.keys())
        leaves: dict[int, list[int]] = {}
        hub = [key for key in remaining if is_robot(key) or is_landmark_key(key)]  # kept jointly exact
        for key in remaining:  # a leaf per pedestrian
            if not (is_robot(key) or is_landmark_key(key)):
                leaves.setdefault(pedestrian_of(key), []).append(key)
        anchor = star_marginal(marginal, hub, list(leaves.values()), everything)
        kept = {s: k for s, k in self.keys_at.items() if s >= first}
        pedestrians = {s: p for s, p in self.pedestrians_at.items() if s >= first}
        reach = {s: max(self.reach_at.get(s, s - 2), first) for s in factors}  # what reached further is removed
        self._new_smoother()
        self.keys_at, self.factors_at, self.pedestrians_at, self.anchor = kept, factors, pedestrians, anchor
        self.reach_at = reach
        self.robot_last = self._prefers_robot_last(len(pedestrians[max(pedestrians)]))
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        graph.push_back(anchor)
        for step_factors in factors.values():
            graph.push_back(step_factors)
        for keys in kept.values():
            for key in keys:
                values.insert(key, everything.atPose2(key) if is_robot(key) else everything.atPoint2(key))
        for landmark in self.builder.landmarks:
            values.insert(landmark_key(landmark), everything.atPoint2(landmark_key(landmark)))
        params = gtsam.ISAM2UpdateParams()
        groups, last_group = self._groups(sorted(kept))
        self._order_landmarks_last(groups, gtsam.KeyList(), last_group, self.builder.landmarks)
        params.constrainedKeys = groups
        result = self.smoother.update(graph, values, params)
        self.anchor_slots = set(list(result.getNewFactorsIndices())[: anchor.size()])  # pushed first

    def _order_landmarks_last(
        self, groups: gtsam.KeyGroupMap, reeliminate: gtsam.KeyList, group: int, new: list[int] | set[int]
    ) -> None:
        """Every static landmark in the last elimination group, re-eliminated with the newest step.

        Eliminated last, the landmarks stay in the root clique next to the newest step: a landmark seen again
        after a long time touches only the top of the Bayes tree, and their joint marginal stays cheap.
        """
        for landmark in self.builder.landmarks:
            groups.insert2(landmark_key(landmark), group)
            if landmark not in new:
                reeliminate.push_back(landmark_key(landmark))

    def forget_pedestrians(self, pedestrians: Iterable[int]) -> None:
        """Take ``pedestrians`` out of the graph at the next update: their variables and every factor on them.

        For a track the association has just promoted to a static landmark (``SweepAssociation.promoted``): its
        detections in the window come back as the landmark's history (:meth:`add_landmark_history`), so kept as a
        pedestrian's too, the same detections would inform the robot poses twice, and the robot's covariance would
        be too small. Every static post is such a track, for its first ``AssociationConfig.static_steps``
        detections. Its steps before the window stay in the marginal's centre (the robot pose), counted once,
        and only its leaf, which tells the centre nothing, goes. The track does not coast on either
        (``GraphBuilder.tracks``); ids without a variable are ignored.
        """
        forgotten = set(pedestrians)
        if not forgotten:  # the sweeps without a promotion: most of them
            return
        forgotten &= {p for ids in self.pedestrians_at.values() for p in ids}
        self.builder.tracks = {p: t for p, t in self.builder.tracks.items() if p not in forgotten}
        self.forgotten |= forgotten

    def forget_landmarks(self, landmarks: Iterable[int]) -> None:
        """Take ``landmarks`` off the map at the next update: every factor of the window on them goes.

        For the landmarks the association ended (``AssociationConfig.sensor_range``: in view, not seen): a phantom
        post, a pedestrian that stood still long enough to be promoted, then walked off. Its detections told the
        robot poses something false, so they go too. What the marginal of the steps before the window holds on
        it stays (it cannot be split off a joint factor): the landmark leaves the published map now and the graph
        at the next rebuild, which marginalises it out with the old steps. Unknown ids are ignored.
        """
        forgotten = set(landmarks) & self.builder.landmarks
        self.builder.landmarks -= forgotten
        self.forgotten_landmarks |= forgotten

    def _take_out_forgotten(self) -> list[int]:
        """Slots of the smoother's factors on the forgotten pedestrians' variables and, but for the marginal's, on
        the forgotten landmarks (the update removes them, and iSAM2 drops the variables left without a factor);
        the variables leave the window's books here."""
        if not (self.forgotten or self.forgotten_landmarks):
            return []
        landmark_keys = {landmark_key(landmark) for landmark in self.forgotten_landmarks}

        def pedestrian(key: int) -> bool:
            return not (is_robot(key) or is_landmark_key(key)) and pedestrian_of(key) in self.forgotten

        def forgotten(key: int) -> bool:
            return key in landmark_keys or pedestrian(key)

        def touches(factor: gtsam.NonlinearFactor, on: Callable[[int], bool] = forgotten) -> bool:
            return any(on(key) for key in factor.keys())  # noqa: SIM118 (not a dict)

        installed = self.smoother.getFactorsUnsafe()
        slots, anchor_keys = [], set()
        for slot in range(installed.size()):
            factor = installed.at(slot)
            if factor is None:
                continue
            if slot in self.anchor_slots:  # only a forgotten pedestrian's leaf goes; a landmark stays in it
                anchor_keys.update(factor.keys())
                if touches(factor, pedestrian):
                    slots.append(slot)
            elif touches(factor):
                slots.append(slot)
        self.retired_landmarks |= {
            landmark for landmark in self.forgotten_landmarks if landmark_key(landmark) in anchor_keys
        }
        self.forgotten_landmarks = set()
        self.anchor = _without(self.anchor, lambda factor: touches(factor, pedestrian))
        self.anchor_slots -= set(slots)  # a freed slot may hold a new factor
        self.keys_at = {step: [key for key in keys if not forgotten(key)] for step, keys in self.keys_at.items()}
        self.pedestrians_at = {
            step: [p for p in ids if p not in self.forgotten] for step, ids in self.pedestrians_at.items()
        }
        self.factors_at = {step: _without(graph, touches) for step, graph in self.factors_at.items()}
        frozen = gtsam.KeyList()
        for key in self.frozen:
            if not forgotten(key):
                frozen.push_back(key)
        self.frozen = frozen
        self.forgotten = set()
        return slots

    def add_landmark_history(self, history: Mapping[int, list[tuple[int, float, float, float, float]]]) -> None:
        """Earlier detections (step, range, bearing, range sigma, bearing sigma) of landmarks first seen at the
        next step (the association's newly static tracks); the steps that left the window are left out."""
        for landmark, rows in history.items():
            self.builder.landmark_history[landmark] = [row for row in rows if row[0] in self.keys_at]

    def confirmed(self, estimate: StepEstimate) -> list[PedestrianEstimate]:
        """The pedestrians of ``estimate`` whose track has ``config.min_track_detections`` detections or more,
        detected at this step or tracked through a miss: what the node publishes and the closed loop plans around.

        The tracks are the current ones: call it with the estimate of the last update.
        """
        tracks, needed = self.builder.tracks, self.config.min_track_detections
        return [p for p in estimate.pedestrians if (track := tracks.get(p.pedestrian)) and track.detections >= needed]

    def landmark_estimates(self) -> list[LandmarkEstimate]:
        """Every static landmark's current estimate with its marginal covariance (map frame)."""
        return landmark_estimates(self.smoother, self.builder.landmarks)

    def _split_factors(self, first: int, removed: gtsam.NonlinearFactorGraph) -> dict[int, gtsam.NonlinearFactorGraph]:
        """Add to ``removed`` every factor touching a step before ``first``; return the others by step.

        A factor of step s reaches back two steps (the learned prior's second difference), or, for a landmark
        first seen at s, to its oldest earlier detection (``reach_at``): only those steps are searched. Kept
        whole, such a factor would name a robot pose the new smoother does not have (a landmark promoted in the
        19 steps before a rebuild made it fail and restart without its map).
        """
        old = {key for s, keys in self.keys_at.items() if s < first for key in keys}
        kept: dict[int, gtsam.NonlinearFactorGraph] = {}
        for step, graph in self.factors_at.items():
            if step <= first:
                removed.push_back(graph)
                continue
            if self.reach_at.get(step, step - 2) >= first:
                kept[step] = graph
                continue
            kept[step] = gtsam.NonlinearFactorGraph()
            for index in range(graph.size()):
                factor = graph.at(index)
                if factor is not None:
                    reaches_back = any(key in old for key in factor.keys())  # noqa: SIM118 (not a dict)
                    (removed if reaches_back else kept[step]).add(factor)
        return kept

    def _step_from(self, values: gtsam.Values, step: int) -> tuple[np.ndarray, dict[int, np.ndarray]]:
        """Robot pose and pedestrian positions of ``step`` in ``values``."""
        pose = _pose_array(values.atPose2(robot_key(step)))
        return pose, {p: values.atPoint2(position_key(p, step)) for p in self.pedestrians_at.get(step, [])}

    def _restart(
        self, step: int, odometry: OdometryInput | None, dt: float, detections: DetectionsInput
    ) -> NewVariables:
        """A fresh smoother anchored at the predicted pose with the last covariance, inflated."""
        if step == 0:
            self._new_smoother()
            self.pedestrians_at.clear()
            return self.builder.first_step(step, self.initial_pose, self.initial_covariance, detections)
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
        except SOLVER_ERRORS:  # the failed update may have left no usable marginal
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

    def window(self) -> list[tuple[int, np.ndarray, dict[int, np.ndarray]]]:
        """(step, robot pose, pedestrian positions) of every step still in the window, smoothed, oldest first."""
        everything = self.smoother.calculateEstimate()
        return [(step, *self._step_from(everything, step)) for step in sorted(self.keys_at)]

    def pop_retired(self) -> list[tuple[int, np.ndarray, dict[int, np.ndarray]]]:
        """Smoothed estimates of the steps that left the window since the last call (as in :meth:`window`).

        Only collected with ``keep_retired`` (the evaluation); a node running for hours keeps none.
        """
        retired, self.retired = self.retired, []
        return retired


def _without(
    graph: gtsam.NonlinearFactorGraph, drop: Callable[[gtsam.NonlinearFactor], bool]
) -> gtsam.NonlinearFactorGraph:
    """The factors of ``graph`` that ``drop`` does not take (and no empty slots)."""
    kept = gtsam.NonlinearFactorGraph()
    for index in range(graph.size()):
        factor = graph.at(index)
        if factor is not None and not drop(factor):
            kept.add(factor)
    return kept
