"""The shared association step (dynoslam_backend.tracking) without ROS: ids, landmarks, resets, bad sweeps."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from dynoslam_backend.graph import BackendConfig
from dynoslam_backend.inputs import DetectionsInput, StepInput
from dynoslam_backend.keys import is_landmark_key, is_robot, landmark_key, pedestrian_of
from dynoslam_backend.slam import DynamicSlam
from dynoslam_backend.tracking import SweepTracker
from dynoslam_common.agent_ids import LANDMARK_ID_BASE, TRACK_ID_BASE, Association
from dynoslam_experiments.slam_evaluation import EvaluationConfig, Recording, simulate
from dynoslam_sim.sensors import SensorConfig

SEED = 6003  # 3 pedestrians, every post in range within the episode


@pytest.fixture(scope='module')
def recordings() -> tuple[Recording, Recording]:
    """The same episode (4 s) sensed with ids and without."""
    config = EvaluationConfig(max_duration=4.0)
    without = replace(config, sensors=SensorConfig(association=Association.NONE))
    return simulate(SEED, config), simulate(SEED, without)


def run(recording: Recording, tracker: SweepTracker | None) -> tuple[DynamicSlam, list]:
    slam = DynamicSlam(BackendConfig(), recording.truth[0].robot_pose)
    estimates = [
        slam.update(step) if tracker is None else tracker.update(slam, step) for step in recording.inputs
    ]
    return slam, estimates


def test_without_ids_the_tracks_and_posts_get_the_backends_ids_and_the_map_is_right(recordings) -> None:
    with_ids, without = recordings
    assert all(not s.detections.ids.any() for s in without.inputs)  # the sensor gives no ids
    np.testing.assert_array_equal(without.inputs[5].detections.ranges, with_ids.inputs[5].detections.ranges)
    tracker = SweepTracker()
    slam, estimates = run(without, tracker)
    reference_slam, reference = run(with_ids, None)
    assert tracker.associator.sweep == slam.step == len(without.inputs) - 1
    ids = {p.pedestrian for e in estimates for p in e.pedestrians}
    assert ids and all(TRACK_ID_BASE <= i < LANDMARK_ID_BASE for i in ids)
    truth = without.truth[-1]
    final = {p.pedestrian: p.position for p in estimates[-1].pedestrians if p.detected}
    assert len(tracker.moving & set(final)) == len(truth.ids)  # every pedestrian tracked, known to move
    landmarks = slam.landmark_estimates()
    # a post is promoted after 10 detections (1 s): with ids all 8 are mapped in 4 s, without as many (seed 6003)
    assert 6 <= len(landmarks) <= len(reference_slam.landmark_estimates())
    assert all(e.landmark >= LANDMARK_ID_BASE for e in landmarks)
    cost = np.linalg.norm(np.array([e.position for e in landmarks])[:, None] - truth.landmarks[None], axis=2)
    rows, columns = linear_sum_assignment(cost)
    assert cost[rows, columns].max() < 0.3  # [m] each found post near a true one
    for found, truths in ((estimates, without.truth), (reference, with_ids.truth)):
        errors = [np.hypot(*(e.robot_pose[:2] - t.robot_pose[:2])) for e, t in zip(found, truths, strict=True)]
        assert max(errors) < 0.1  # [m] localised without ids as with them


def test_a_promoted_posts_detections_count_once_and_a_rebuild_after_a_promotion_keeps_the_map(recordings) -> None:
    """Without ids a post is a pedestrian track for its first 10 detections, then a landmark with those detections
    as its history: the track's variables leave the graph, so once the posts are mapped the robot is as sure of
    itself as with ids (kept, the same detections counted twice made it up to 5.6 % surer on this episode). The
    rebuild at step 39 comes after promotions whose history reaches 19 steps back, further than the two steps
    other factors do: it used to name a robot pose the new smoother did not have, fail and restart without the
    map."""
    with_ids, without = recordings
    tracker, promoted, last_promotion = SweepTracker(), [], 0
    slam = DynamicSlam(BackendConfig(), without.truth[0].robot_pose)
    estimates = []
    for index, step in enumerate(without.inputs):
        estimates.append(tracker.update(slam, step))
        promoted += list(tracker.last_association.promoted)
        last_promotion = index if tracker.last_association.promoted else last_promotion
    _, reference = run(with_ids, None)
    assert len(promoted) == len(slam.landmark_estimates()) == 8
    assert all(e.problems == [] for e in estimates)  # no failed update, no restart
    installed = slam.smoother.getFactorsUnsafe()
    keys = [key for i in range(installed.size()) if installed.at(i) is not None for key in installed.at(i).keys()]  # noqa: SIM118
    pedestrian_keys = [key for key in keys if not (is_robot(key) or is_landmark_key(key))]
    assert pedestrian_keys and not {pedestrian_of(key) for key in pedestrian_keys} & set(promoted)
    ratio = [np.trace(e.robot_covariance[:2, :2]) / np.trace(r.robot_covariance[:2, :2])
             for e, r in zip(estimates, reference, strict=True)]
    assert min(ratio) > 0.99  # never surer than with ids (before a promotion, less sure: no landmark yet)
    assert last_promotion < 30 and max(ratio[last_promotion:]) < 1.01  # once every post is mapped, as sure


def test_a_forgotten_landmark_leaves_the_map_at_once_and_the_graph_at_the_next_rebuild() -> None:
    """Forgotten after the first rebuild (step 39), a post is in the window's factors and in the marginal of the
    steps before: the window's factors go at the next update, the marginal's at the rebuild of step 59, which
    marginalises it out. The association's track is dropped as well, as when it ended the landmark itself."""
    recording = simulate(SEED, EvaluationConfig(max_duration=7.0, sensors=SensorConfig(association=Association.NONE)))
    tracker = SweepTracker()
    slam = DynamicSlam(BackendConfig(), recording.truth[0].robot_pose)
    estimates, target, key = [], None, None
    for index, step in enumerate(recording.inputs):
        estimates.append(tracker.update(slam, step))
        if index == 45:
            target = min(slam.builder.landmarks)
            key = landmark_key(target)
            del tracker.associator.tracks[target]
            slam.forget_landmarks([target, 999])  # an unknown id is ignored
        elif index == 46:
            assert target not in {e.landmark for e in slam.landmark_estimates()}
            assert slam.retired_landmarks == {target} and slam.smoother.calculateEstimate().exists(key)
    assert len(recording.inputs) > 60 and all(e.problems == [] for e in estimates)
    assert not slam.retired_landmarks and not slam.smoother.calculateEstimate().exists(key)
    errors = [np.hypot(*(e.robot_pose[:2] - t.robot_pose[:2])) for e, t in zip(estimates, recording.truth,
                                                                                strict=True)]
    assert max(errors) < 0.1


def test_a_reset_starts_the_association_over_and_never_reuses_an_id(recordings) -> None:
    _, without = recordings
    tracker = SweepTracker()
    slam, first = run(replace(without, inputs=without.inputs[:15], truth=without.truth[:15]), tracker)
    given = {p.pedestrian for e in first for p in e.pedestrians}
    slam.reset(without.truth[15].robot_pose)
    later = [tracker.update(slam, step) for step in without.inputs[15:25]]
    assert tracker.associator.sweep == slam.step == 9  # aligned with the new timeline
    again = {p.pedestrian for e in later for p in e.pedestrians}
    assert again and min(again) > max(given)  # tracks of the new timeline: new ids


def test_a_bad_stamp_is_refused_before_the_association_and_bad_detections_are_dropped(recordings) -> None:
    _, without = recordings
    tracker = SweepTracker()
    slam, _ = run(replace(without, inputs=without.inputs[:3], truth=without.truth[:3]), tracker)
    with pytest.raises(ValueError, match='does not follow'):
        tracker.update(slam, without.inputs[2])
    assert tracker.associator.sweep == slam.step == 2  # nothing associated
    sweep = without.inputs[3]
    good = sweep.detections
    broken = DetectionsInput(
        np.zeros(len(good) + 2, dtype=np.int64),
        np.r_[good.ranges, 0.0, 3.0],
        np.r_[good.bearings, 0.1, 0.2],
        np.r_[good.range_stds, 0.05, 1e-300],
        np.r_[good.bearing_stds, 0.02, 0.02],
    )
    estimate = tracker.update(slam, StepInput(sweep.time_ns, sweep.odometry, broken))
    assert any('2 detection(s)' in problem for problem in estimate.problems), estimate.problems
    assert len(tracker.last_association.detections) == len(good)
    assert np.isfinite(estimate.robot_pose).all()
    slam.update(without.inputs[4])  # a step the tracker did not label: refused after that
    with pytest.raises(ValueError, match='the association at'):
        tracker.update(slam, without.inputs[5])
