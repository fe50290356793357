"""Simulator and backend nodes with ``association: none``: detections without ids, the backend's own tracks.

The simulator publishes every detection with id 0; dynamic_slam associates each sweep itself and publishes
exactly what the core's ``SweepTracker`` gives on the same messages: pedestrians with track ids (from
``TRACK_ID_BASE``), the posts it found on ``slam/landmarks`` (from ``LANDMARK_ID_BASE``), close to the true posts.
"""

from __future__ import annotations

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from rclpy.node import Node
from scipy.optimize import linear_sum_assignment
from test_backend_node import Probe, ReferenceCore, assert_step_published, make_backend, node_parameters
from test_sim_node import make_sim

from dynoslam_common.agent_ids import LANDMARK_ID_BASE, TRACK_ID_BASE
from dynoslam_common.parameters import ParameterError, check_override
from dynoslam_common.qos import SENSOR_QOS
from dynoslam_common.ros_time import from_stamp
from dynoslam_msgs.msg import RangeBearingArray
from dynoslam_sim.scenario import generate_scenario

SEED = 1  # 8 pedestrians; every post within 10 m of the robot's path
DURATION_S = 3.0


class SensorTap(Node):
    """What the simulator sends the backend."""

    def __init__(self, context: object) -> None:
        super().__init__('sensor_tap', context=context)
        self.odometry: list[Odometry] = []
        self.detections: list[RangeBearingArray] = []
        self.create_subscription(Odometry, 'odom', self.odometry.append, SENSOR_QOS)
        self.create_subscription(RangeBearingArray, 'detections', self.detections.append, SENSOR_QOS)


def test_without_ids_the_backend_publishes_its_own_tracks_and_the_posts_it_found(ros_context, spin_until) -> None:
    start = generate_scenario(SEED).robot_start
    parameters = {'initial_pose': list(start), 'association': 'none', 'publish_after_subscribers': 1}
    backend = make_backend(ros_context, **parameters)
    probe, tap = Probe(ros_context), SensorTap(ros_context)
    sim = make_sim(
        ros_context, seed=SEED, association='none', max_duration=DURATION_S, start_after_subscribers=0,
        start_after_sensor_subscribers=2,  # the backend and the tap
    )
    ticks = round(DURATION_S * 10) + 1
    done = lambda: sim.finished.done() and len(probe.poses) == len(probe.landmarks) == ticks  # noqa: E731
    assert spin_until([sim, backend, probe, tap], done, timeout_s=90.0), (len(probe.poses), len(tap.detections))
    assert len(tap.detections) == ticks and all(d.id == 0 for m in tap.detections for d in m.detections)

    reference = ReferenceCore(node_parameters(**parameters))
    odometry = {from_stamp(m.header.stamp): m for m in tap.odometry}
    for sweep, pose, agents in zip(tap.detections, probe.poses, probe.pedestrians, strict=True):
        estimate, confirmed = reference.step(sweep, odometry.get(from_stamp(sweep.header.stamp)))
        assert estimate.problems == []
        assert_step_published(pose, agents, estimate, confirmed, atol=1e-6)
    ids = {a.id for m in probe.pedestrians for a in m.agents}
    assert len(ids) >= 8 and all(TRACK_ID_BASE <= i < LANDMARK_ID_BASE for i in ids)  # the backend's track ids
    landmarks = probe.landmarks[-1].agents
    assert [a.id for a in landmarks] == [e.landmark for e in reference.core.landmark_estimates()]
    assert len(landmarks) >= 6 and all(a.id >= LANDMARK_ID_BASE for a in landmarks)
    found = np.array([[a.position.x, a.position.y] for a in landmarks])
    cost = np.linalg.norm(found[:, None] - generate_scenario(SEED).landmarks[None], axis=2)
    rows, columns = linear_sum_assignment(cost)
    assert cost[rows, columns].max() < 0.3  # [m] each near a true post
    assert not probe.landmarks[0].agents  # none known at the first sweep


def test_the_association_parameter_takes_ids_or_none() -> None:
    assert check_override('hsfm_sim', 'association', 'none') == 'none'
    assert check_override('dynamic_slam', 'association', 'ids') == 'ids'
    for node in ('hsfm_sim', 'dynamic_slam'):
        with pytest.raises(ParameterError, match=f"{node}.association: 'nope' is not one of ids, none"):
            check_override(node, 'association', 'nope')


def test_launch_association_none_sets_both_nodes_and_an_override_wins(monkeypatch, tmp_path) -> None:
    from dynoslam_tools import launcher
    from dynoslam_tools.cli import main

    launched: list[list] = []

    class Recorded:
        def __init__(self, specs, log_dir, ready_timeout_s) -> None:
            launched.append(specs)
            self.error = None

        def run(self) -> int:
            return 0

    monkeypatch.setattr(launcher, 'Launcher', Recorded)
    common = ['launch', '--allow-shared-domain', '--log-dir', str(tmp_path)]
    assert main([*common, '--association', 'none']) == 0
    assert main([*common, '--association', 'none', '-p', 'hsfm_sim.association:=ids']) == 0
    assert main(common) == 0
    commands = [{spec.name: ' '.join(spec.command) for spec in specs} for specs in launched]
    assert [c['hsfm_sim'].count('association:=none') for c in commands] == [1, 0, 0]
    assert [c['dynamic_slam'].count('association:=none') for c in commands] == [1, 1, 0]
    assert all(c['dynamic_slam'].count('association:=') == c['hsfm_sim'].count('association:=') == 1 for c in commands)
    # the backend gets the simulator's view (for a landmark seen missing), also when the simulator's is overridden
    assert all('sensor_range:=10.0' in c['dynamic_slam'] for c in commands)
    assert main([*common, '--association', 'none', '-p', 'hsfm_sim.field_of_view:=2.0']) == 0
    assert 'sensor_field_of_view:=2.0' in ' '.join(next(s for s in launched[-1] if s.name == 'dynamic_slam').command)


def test_the_backends_view_of_the_sensor_is_checked_and_0_means_unknown() -> None:
    from dynoslam_backend.dynamic_slam_node import association_config

    assert association_config(0.0, 6.283185307179586).sensor_range is None  # the yaml's default: landmarks kept
    view = association_config(10.0, 2.0)
    assert view.sensor_range == 10.0 and view.sensor_field_of_view == 2.0
    for bad in ((-1.0, 2.0), (10.0, 0.0), (10.0, 7.0)):
        with pytest.raises(ValueError, match='sensor_range must be >= 0'):
            association_config(*bad)


def test_a_backend_left_at_ids_warns_about_a_sweep_without_ids(ros_context) -> None:
    from dynoslam_backend.inputs import DetectionsInput, StepInput

    backend = make_backend(ros_context)
    warnings: list[str] = []
    backend.warn = lambda text, cause=None: warnings.append(text)
    zeros = DetectionsInput(np.zeros(3, dtype=np.int64), np.array([2.0, 3.0, 4.0]), np.zeros(3),
                            np.full(3, 0.05), np.full(3, 0.02))
    backend.run_step(StepInput(0, None, zeros), {})
    assert any('dynamic_slam.association:=none' in w for w in warnings), warnings
    assert backend.core.step == 0  # the step still ran (on the one detection left)
    backend.destroy_node()
