"""The SLAM step for a sensor without ids: associate the sweep, then update the graph (one code path for all).

The evaluation (``dynoslam evaluate --association none``), the closed loop (``dynoslam closed-loop
--association none``) and the ``dynamic_slam`` node (``association: none``) run every sweep through
:meth:`SweepTracker.update`:

1. the robot pose of the sweep is predicted from the last estimate and the sweep's odometry
   (:func:`~dynoslam_backend.association.predict_pose`; at a fresh start, the SLAM's initial pose and its
   prior covariance), the robot covariance rotated into the map frame, where the association puts the
   detections;
2. the :class:`~dynoslam_backend.association.Associator` labels the detections: pedestrian tracks from
   ``TRACK_ID_BASE``, static landmarks from ``LANDMARK_ID_BASE`` (inside ``BackendConfig.landmark_ids``, so the
   graph makes them static Point2s);
3. the earlier detections of a newly static track go to the SLAM (``add_landmark_history``) before the update,
   so the landmark is anchored where it was first seen, and the track's pedestrian variables leave the graph
   (``forget_pedestrians``), so those detections are not counted twice; a landmark the association ends (in
   view, not seen: ``AssociationConfig.sensor_range``) leaves the map (``forget_landmarks``).

The associator's sweep index is the SLAM's step: both start at the first update and advance once per update.
When the SLAM starts over (``reset`` after a time jump or a failure: no step yet), the association starts over
with it, at the SLAM's new initial pose (tracks of the old timeline would be matched at a pose of another one),
numbering on from the last ids it gave: a track id is never reused in the life of a tracker, so a subscriber
keeping histories by id (the predictor) cannot join two pedestrians.
A sweep's implausible detections (the ranges and sigmas ``DetectionsInput.valid`` refuses) are dropped before
the association, with the reason in the estimate's ``problems``: the association's filters must never see them
(a sigma of 1e-300 overflows their information). Ids are not checked: without ids every detection has id 0.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace

import numpy as np

from dynoslam_backend.association import AssociationConfig, Associator, SweepAssociation, predict_pose
from dynoslam_backend.graph import VelocityPrior
from dynoslam_backend.inputs import StepInput
from dynoslam_backend.slam import DynamicSlam, StepEstimate, map_frame_covariance


class SweepTracker:
    """Gives a sweep without ids the backend's own ids and runs the SLAM step on it (see the module's docstring)."""

    def __init__(self, config: AssociationConfig | None = None) -> None:
        self.config = config or AssociationConfig()
        self.associator = Associator(self.config)
        self.last: StepEstimate | None = None  # the SLAM's estimate of the last sweep this tracker labelled
        self.last_association: SweepAssociation | None = None
        self.last_kept = np.zeros(0, dtype=np.int64)  # indices in the last sweep of its labelled detections
        self._next_ids = (self.config.track_id_base, self.config.landmark_id_base)  # after every id given so far

    def update(
        self,
        slam: DynamicSlam,
        step_input: StepInput,
        velocity_priors: Mapping[int, VelocityPrior] | None = None,
    ) -> StepEstimate:
        """Associate the sweep at the predicted pose, hand the new landmarks' history over, update the SLAM.

        Raises ValueError, before associating anything, if the stamp does not follow the SLAM's last step (as
        ``DynamicSlam.update`` would), or if the SLAM took a step this tracker did not label.
        """
        if slam.time_ns is None:  # the first sweep, or the SLAM was reset: a fresh association, ids going on
            if self.last_association is not None:
                self.associator = Associator(self._numbering_on())
            self.last = None
        elif step_input.time_ns <= slam.time_ns:
            raise ValueError(f'stamp {step_input.time_ns} ns does not follow the last step ({slam.time_ns} ns)')
        elif self.last is None or not self.last.step == self.associator.sweep == slam.step:
            raise ValueError(f'the SLAM is at step {slam.step}, the association at {self.associator.sweep}')
        plausible, problems = _plausible(step_input)
        detections = step_input.detections.subset(plausible)
        if self.last is None:
            start = slam.initial_pose
            pose, covariance, dt = np.array([start.x(), start.y(), start.theta()]), slam.initial_covariance, 0.0
        else:
            dt = (step_input.time_ns - slam.time_ns) * 1e-9
            pose, covariance = predict_pose(
                self.last.robot_pose,
                map_frame_covariance(self.last.robot_pose, self.last.robot_covariance),
                step_input.odometry,
                dt,
                slam.config.odometry_lateral_std,
            )
        association = self.associator.associate(detections, pose, covariance, dt)
        self._count_ids(association)
        slam.forget_pedestrians(association.promoted)
        slam.forget_landmarks(i for i in association.deaths if i >= self.config.landmark_id_base)
        slam.add_landmark_history(association.landmark_history)
        estimate = slam.update(replace(step_input, detections=association.detections), velocity_priors)
        estimate.problems[:0] = problems
        self.last, self.last_association = estimate, association
        self.last_kept = plausible[association.kept]
        return estimate

    def _count_ids(self, association: SweepAssociation) -> None:
        given = [*association.births, *association.promoted.values(), *association.detections.ids.tolist()]
        landmark_base = self.config.landmark_id_base
        tracks = [i for i in given if i < landmark_base]
        landmarks = [i for i in given if i >= landmark_base]
        self._next_ids = (
            max([self._next_ids[0], *(i + 1 for i in tracks)]),
            max([self._next_ids[1], *(i + 1 for i in landmarks)]),
        )

    def _numbering_on(self) -> AssociationConfig:
        """The configuration with its id bases after every track and landmark id given so far."""
        track_base, landmark_base = self._next_ids
        return replace(self.config, track_id_base=track_base, landmark_id_base=landmark_base)

    @property
    def moving(self) -> set[int]:
        """The pedestrian tracks known to move (the association's ``moving``)."""
        return self.associator.moving


def _plausible(step_input: StepInput) -> tuple[np.ndarray, list[str]]:
    """Indices of the sweep's detections with plausible values (``DetectionsInput.valid`` without its id check)."""
    detections = step_input.detections
    numbered = replace(detections, ids=np.arange(len(detections), dtype=np.int64))
    kept, problems = numbered.valid()
    return kept.ids, problems
