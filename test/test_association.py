"""Association without ids: gated global nearest neighbour, track life, the static test; CLEAR-MOT."""

from __future__ import annotations

import numpy as np

from dynoslam_backend.association import (
    AssociationConfig,
    Associator,
    TrackKind,
    detection_points,
    velocity_statistic,
)
from dynoslam_backend.inputs import DetectionsInput
from dynoslam_common.agent_ids import LANDMARK_ID_BASE, TRACK_ID_BASE
from dynoslam_experiments.tracking_metrics import AssociationLinks, ClearMot

RANGE_STD, BEARING_STD, DT = 0.05, 0.02, 0.1
POSE_COVARIANCE = np.diag([1e-6, 1e-6, 1e-6])


def sweep(points: np.ndarray, pose=(0.0, 0.0, 0.0), rng: np.random.Generator | None = None) -> DetectionsInput:
    """Range-bearing detections (ids 0) of map-frame ``points`` from ``pose``, noisy with ``rng``."""
    offset = np.asarray(points, dtype=float).reshape(-1, 2) - np.array(pose[:2])
    ranges, bearings = np.hypot(offset[:, 0], offset[:, 1]), np.arctan2(offset[:, 1], offset[:, 0]) - pose[2]
    if rng is not None:
        ranges, bearings = (
            ranges + rng.normal(0, RANGE_STD, len(ranges)),
            bearings + rng.normal(0, BEARING_STD, len(ranges)),
        )
    count = len(ranges)
    return DetectionsInput(
        np.zeros(count, dtype=np.int64), ranges, bearings, np.full(count, RANGE_STD), np.full(count, BEARING_STD)
    )


def test_detection_points_are_the_map_frame_points_with_rotated_noise() -> None:
    detections = sweep(np.array([[3.0, 4.0]]), pose=(1.0, 1.0, 0.5))
    points, covariances = detection_points(detections, np.array([1.0, 1.0, 0.5]), np.zeros((3, 3)))
    np.testing.assert_allclose(points, [[3.0, 4.0]], atol=1e-12)
    radial = np.array([2.0, 3.0]) / np.hypot(2.0, 3.0)
    assert np.isclose(radial @ covariances[0] @ radial, RANGE_STD**2)
    tangent = np.array([-radial[1], radial[0]])
    assert np.isclose(tangent @ covariances[0] @ tangent, (np.hypot(2.0, 3.0) * BEARING_STD) ** 2)


def test_crossing_pedestrians_keep_their_ids_and_a_post_becomes_a_landmark() -> None:
    rng = np.random.default_rng(3)
    associator = Associator()
    post = np.array([4.0, -3.0])
    seen: dict[int, set[int]] = {0: set(), 1: set(), 2: set()}  # true object -> ids given
    history = {}
    for step in range(40):
        t = step * DT
        # pass 0.6 m apart at t = 2 s
        walkers = np.array([[-2.0 + 1.0 * t, 1.0 + 0.5 * t], [2.0 - 1.0 * t, 1.6 + 0.5 * t]])
        truth = np.vstack((walkers, post))
        result = associator.associate(sweep(truth, rng=rng), np.zeros(3), POSE_COVARIANCE, DT if step else 0.0)
        for index, identity in enumerate(result.detections.ids.tolist()):
            seen[index].add(identity)
        history |= result.landmark_history
        if result.promoted:
            promoted_at = step
    assert all(len(ids) == 1 for ids in (seen[0], seen[1]))  # no ID switch through the crossing
    assert min(seen[0] | seen[1]) >= TRACK_ID_BASE
    assert associator.moving == seen[0] | seen[1] and associator.landmarks <= {LANDMARK_ID_BASE}
    landmark = LANDMARK_ID_BASE
    assert seen[2] == {TRACK_ID_BASE + 2, landmark}  # a pedestrian track first, static after 1 s
    steps = AssociationConfig().static_steps
    assert steps <= promoted_at <= steps + 3  # 1 s of detections explained by a fixed point
    kept = AssociationConfig().history_steps
    assert [row[0] for row in history[landmark]] == list(range(max(promoted_at - kept + 1, 0), promoted_at))
    assert np.linalg.norm(associator.tracks[landmark].position - post) < 0.1


def test_a_landmark_missed_in_view_is_removed_and_one_out_of_view_or_with_an_unknown_sensor_is_kept() -> None:
    """A pedestrian standing still for 1 s is promoted like a post; when it walks off, its landmark is in view and
    not detected: the association ends it after ``landmark_misses`` sweeps, only with the sensor's range and field
    of view known. A real post out of view (the robot turned around) is kept however long it is not seen."""
    rng = np.random.default_rng(5)
    phantom, post = np.array([3.0, 0.5]), np.array([5.0, -1.0])
    facing, turned = np.zeros(3), np.array([0.0, 0.0, np.pi])  # +x, then -x: both points behind (120 degrees)
    phases = [(15, facing, [phantom, post]), (15, facing, [post]), (30, turned, [])]  # sweeps, pose, seen
    for config, removed in ((AssociationConfig(sensor_range=10.0, sensor_field_of_view=2.0 * np.pi / 3.0), True),
                            (AssociationConfig(), False)):
        associator, deaths, step = Associator(config), [], 0
        for sweeps, pose, seen in phases:
            for _ in range(sweeps):
                detections = sweep(np.array(seen).reshape(-1, 2), pose, rng)
                result = associator.associate(detections, pose, POSE_COVARIANCE, DT if step else 0.0)
                deaths += [(step, i) for i in result.deaths if i >= LANDMARK_ID_BASE]
                step += 1
        positions = [associator.tracks[i].position for i in sorted(associator.landmarks)]
        if removed:  # the phantom, after 10 sweeps in view without a detection; the post kept behind the robot
            assert [s for s, _ in deaths] == [15 + config.landmark_misses - 1]
            assert len(positions) == 1 and np.linalg.norm(positions[0] - post) < 0.1
        else:
            assert deaths == [] and len(positions) == 2


def test_the_assignment_is_globally_optimal_not_greedy() -> None:
    associator = Associator()
    associator.associate(sweep(np.array([[5.0, 0.0], [5.0, 1.0]])), np.zeros(3), POSE_COVARIANCE, 0.0)
    for track in associator.tracks.values():
        track.covariance[:2, :2] = np.eye(2) * 0.1  # both tracks equally uncertain, no velocity
        track.covariance[2:, 2:] = 0.0
    first, second = sorted(associator.tracks)
    # greedy nearest neighbour takes (second, y = 0.55) first and leaves y = 1.6 to the far track
    result = associator.associate(sweep(np.array([[5.0, 0.55], [5.0, 1.6]])), np.zeros(3), POSE_COVARIANCE, 0.0)
    assert result.detections.ids.tolist() == [first, second] and not result.births


def test_clutter_dies_tentative_and_a_lost_pedestrian_after_its_misses() -> None:
    associator = Associator()
    walker = np.array([[3.0, 0.0]])
    for _ in range(3):
        associator.associate(sweep(walker), np.zeros(3), POSE_COVARIANCE, DT)
    (pedestrian,) = associator.confirmed
    result = associator.associate(sweep(np.vstack((walker, [[-4.0, 4.0]]))), np.zeros(3), POSE_COVARIANCE, DT)
    (clutter,) = result.births
    result = associator.associate(sweep(walker), np.zeros(3), POSE_COVARIANCE, DT)
    assert result.deaths == [clutter]  # one miss ends a tentative track
    for miss in range(AssociationConfig().max_missed):
        result = associator.associate(sweep(np.zeros((0, 2))), np.zeros(3), POSE_COVARIANCE, DT)
        assert (pedestrian in result.deaths) == (miss == AssociationConfig().max_missed - 1)
    assert associator.tracks == {}
    assert TrackKind.CONFIRMED.value == 'confirmed'


def test_clear_mot_counts_misses_false_positives_and_id_switches() -> None:
    mot = ClearMot(threshold=0.5)
    a, b = np.array([0.0, 0.0]), np.array([3.0, 0.0])
    mot.add({1: a, 2: b}, {10: a + 0.1, 20: b})  # two matches
    mot.add({1: a, 2: b}, {10: a + 0.1, 30: b + 0.2})  # 2 switches to track 30: one ID switch
    mot.add({1: a, 2: b}, {10: a + 3.0, 30: b})  # 1 missed; track 10 (far) a false positive
    result = mot.result()
    assert (result.objects, result.matches, result.misses, result.false_positives) == (6, 5, 1, 1)
    assert result.id_switches == 1 and np.isclose(result.mota, 1 - 3 / 6)
    assert np.isclose(result.motp, (2 * np.hypot(0.1, 0.1) + np.hypot(0.2, 0.2)) / 5)
    assert result.false_tracks == 0  # track 10 matched 2 of 3 steps, 20 and 30 every step


def test_an_episode_without_ids_is_tracked_and_mapped() -> None:
    from dataclasses import replace

    from dynoslam_experiments.slam_evaluation import EvaluationConfig, evaluate_online, simulate
    from dynoslam_sim.sensors import Association, SensorConfig

    with_ids = EvaluationConfig(max_duration=6.0, num_pedestrians=5, protocols=('online',))
    without = replace(with_ids, sensors=SensorConfig(association=Association.NONE))
    recording = simulate(4, without)
    assert all((step.detections.ids == 0).all() for step in recording.inputs)
    mapped, reference = evaluate_online(recording, without), evaluate_online(simulate(4, with_ids), with_ids)
    tracking = mapped.tracking
    assert reference.tracking is None and tracking is not None
    assert tracking.id_switches <= 1 and tracking.false_tracks <= 1 and tracking.motp < 0.15
    assert tracking.mota > 0.7  # the misses are the first second's: standing pedestrians look like posts
    assert tracking.startup_errors >= 0.8 * (tracking.misses + tracking.false_positives + tracking.id_switches)
    assert mapped.smoothed_tracking.mota > max(tracking.mota, 0.95)  # 2 s later the walkers are known to move
    assert mapped.association.precision > 0.99 and mapped.association.recall > 0.99
    assert mapped.landmark_count >= 5 and mapped.landmark_rmse < 0.15
    assert mapped.filtered.robot_rmse < 2.0 * reference.filtered.robot_rmse + 0.01


POSTS_AT_8M = 8.0 * np.stack((np.cos(np.arange(8) * np.pi / 4), np.sin(np.arange(8) * np.pi / 4)), axis=1)


def _posts_moved(config: AssociationConfig, seed: int, sweeps: int = 12) -> tuple[bool, Associator]:
    """Whether any of eight posts 8 m away (0.16 m lateral noise) was declared moving within ``sweeps``."""
    rng, associator = np.random.default_rng(seed), Associator(config)
    for step in range(sweeps):
        associator.associate(sweep(POSTS_AT_8M, rng=rng), np.zeros(3), POSE_COVARIANCE, DT if step else 0.0)
        if any(track.moved for track in associator.tracks.values()):
            return True, associator
    return False, associator


def test_far_posts_are_not_declared_moving_and_become_landmarks() -> None:
    # the old rule (mean static NIS > 6 over 2 or more detections) declared one of them moving, for good
    old = AssociationConfig(moving_nis=6.0, moving_velocity_chi2=np.inf)
    assert _posts_moved(old, 3)[0]
    assert not any(_posts_moved(AssociationConfig(), seed)[0] for seed in range(50))
    moved, associator = _posts_moved(AssociationConfig(), 3, sweeps=20)
    assert not moved and len(associator.landmarks) == 8 and not associator.moving


def test_a_pedestrian_starting_from_rest_is_moving_once_it_has_visibly_moved() -> None:
    rng, associator = np.random.default_rng(0), Associator()
    decided = None
    for step in range(20):
        t = step * DT
        walker = np.array([[2.0 + 0.75 * t**2, 0.0]])  # 1.5 m/s^2 from rest, 2 m away
        associator.associate(sweep(walker, rng=rng), np.zeros(3), POSE_COVARIANCE, DT if step else 0.0)
        if associator.moving and decided is None:
            decided = step
    assert decided is not None and 4 <= decided <= 9  # 0.5 s: 0.19 m walked, 4 sigmas of the range noise
    assert not associator.landmarks


def test_velocity_statistic_is_the_squared_velocity_over_its_variance() -> None:
    sigma, times = 0.1, np.arange(5) * 0.1
    covariance = np.eye(2) * sigma**2
    velocity = np.array([0.5, 0.0])
    points = [(t, np.array([1.0, 2.0]) + velocity * t, covariance) for t in times]
    variance = sigma**2 / np.sum((times - times.mean()) ** 2)  # of a least-squares slope
    assert np.isclose(velocity_statistic(points), 0.25 / variance)
    assert velocity_statistic([(t, np.array([1.0, 2.0]), covariance) for t in times]) < 1e-20
    assert velocity_statistic([(0.0, np.zeros(2), covariance)] * 3) == 0.0  # one instant: no velocity


def test_clear_mot_keeps_a_valid_correspondence_and_counts_a_switch_after_a_gap() -> None:
    mot = ClearMot(threshold=0.5, startup_steps=1)
    a = np.array([0.0, 0.0])
    mot.add({1: a}, {})  # start-up: one miss
    mot.add({1: a}, {10: a + 0.3})
    mot.add({1: a}, {10: a + 0.3, 20: a + 0.05})  # 10 is kept though 20 is nearer: 20 a false positive
    mot.add({1: a}, {})  # a gap: a miss
    mot.add({1: a}, {20: a + 0.1})  # back with another track: an ID switch across the gap
    result = mot.result()
    assert (result.objects, result.matches, result.misses, result.false_positives) == (5, 3, 2, 1)
    assert result.id_switches == 1 and np.isclose(result.mota, 1 - 4 / 5)
    assert np.isclose(result.motp, (0.3 * np.sqrt(2) * 2 + 0.1 * np.sqrt(2)) / 3)
    assert (result.startup_objects, result.startup_errors) == (1, 1)
    assert np.isclose(result.mota_after_startup, 1 - 3 / 4)
    assert result.false_tracks == 0  # 20 matched 1 of 2 steps reported: half is not fewer than half


def test_association_links_score_swaps_and_keep_a_promoted_track() -> None:
    links = AssociationLinks()
    post = LANDMARK_ID_BASE + 7  # a post's true id
    links.add(np.array([1, 2, 3, post]), np.array([100, 101, 102, 103]))
    # 1 and 2 swapped; pedestrian 3 standing still promoted to a landmark: its track continues
    links.add(np.array([1, 2, 3, post]), np.array([101, 100, LANDMARK_ID_BASE, 103]), {102: LANDMARK_ID_BASE})
    links.add(np.array([1, 2]), np.array([101, 100]))
    score = links.result()
    # true links: 1, 2, 3 at the second sweep, 1, 2 at the third; kept: 3's, then 1's and 2's
    assert (score.true_links, score.recall) == (5, 0.6)
    # links made: 101, 100, the landmark, then 101, 100; right: the landmark's and the third sweep's (the post's
    # link joins no pedestrian and is not counted)
    assert (score.links_made, score.precision) == (5, 0.6)


def test_clear_mot_objects_are_the_pedestrians_in_view_and_misses_in_view_are_bridged() -> None:
    from dynoslam_experiments.slam_evaluation import _reported, _visible
    from dynoslam_sim.sensors import SensorConfig
    from dynoslam_sim.simulation import GroundTruth

    front = SensorConfig(field_of_view=np.pi / 2, max_range=5.0)
    positions = np.array([[2.0, 0.0], [-2.0, 0.0], [6.0, 0.0]])  # ahead, behind, beyond range
    truth = GroundTruth((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), np.array([1, 2, 3]), positions, np.zeros((3, 2)),
                        np.zeros(3))
    assert list(_visible(truth, front)) == [1]
    tracks = {10: positions[0], 20: positions[1], 30: positions[0] + 0.1}
    # 10 and 20 missed by the sensor: 10 bridged (in view), 20 not (behind); 30 detected but not known to move
    assert list(_reported(np.zeros(3), tracks, set(), {10, 20}, front)) == [10]
    assert list(_reported(np.zeros(3), tracks, {20}, {10, 20}, front)) == [10, 20]


def test_the_predicted_pose_covariance_is_the_monte_carlo_one_at_any_heading() -> None:
    """First-order propagation of the last pose's map-frame covariance and the twist noise through the
    composition, checked against sampled poses (the speed's noise lies along the heading, not along map x)."""
    import gtsam

    from dynoslam_backend.association import predict_pose
    from dynoslam_backend.factors import odometry_increment
    from dynoslam_backend.inputs import OdometryInput

    rng = np.random.default_rng(3)
    pose = np.array([1.0, -2.0, np.pi / 2])  # heading north
    covariance = np.diag([0.02, 0.01, 0.003]) ** 2
    covariance[0, 2] = covariance[2, 0] = 0.5 * 0.02 * 0.003
    odometry, dt, count = OdometryInput(1.2, 0.4, 0.3, 0.2), 0.5, 40_000
    mean, predicted = predict_pose(pose, covariance, odometry, dt)
    starts = rng.multivariate_normal(pose, covariance, count)
    speeds = rng.normal(odometry.speed, odometry.speed_std, count)
    turns = rng.normal(odometry.angular_speed, odometry.angular_speed_std, count)
    moved = np.array([
        (lambda q: [q.x(), q.y(), q.theta()])(gtsam.Pose2(*start).compose(
            odometry_increment(OdometryInput(v, w, 0.0, 0.0), dt)))
        for start, v, w in zip(starts, speeds, turns, strict=True)
    ])
    np.testing.assert_allclose(moved.mean(axis=0), mean, atol=3e-3)
    sampled = np.cov(moved.T)
    np.testing.assert_allclose(np.diag(predicted), np.diag(sampled), rtol=0.05)
    scale = np.sqrt(np.outer(np.diag(sampled), np.diag(sampled)))
    assert np.all(np.abs(predicted - sampled) / scale < 0.05)  # every entry, as a correlation, within 0.05
    assert predicted[0, 0] < 0.1 * predicted[1, 1]  # the speed's noise lies along the heading: map y, not x
