"""``dynoslam launch``: processes started, logs collected, a recorded episode, clean stops, crash detection,
readiness before the clock (slow nodes waited for, a node never ready fails the launch)."""

from __future__ import annotations

import os
import re
import signal
import time
from pathlib import Path

import pytest
from cli_process import CliProcess
from cold_start import slow_imports
from rosbags.highlevel import AnyReader
from test_bag import bag_messages

from dynoslam_common.ros_time import from_stamp


def child_pids(launch: CliProcess) -> list[int]:
    return [int(m.group(1)) for line in launch.lines if (m := re.search(r'\[launch\] started \S+ \(pid (\d+)\)', line))]


def assert_all_gone(pids: list[int]) -> None:
    for pid in pids:
        assert not Path(f'/proc/{pid}').exists(), f'process {pid} outlived the launch'


def message_counts(bag: Path) -> dict[str, int]:
    with AnyReader([bag]) as reader:
        return {c.topic: c.msgcount for c in reader.connections}


def in_tmp(tmp_path: Path, *args: str) -> list[str]:
    """``launch`` arguments with bags and logs of a run named ``run`` under ``tmp_path``."""
    logs = ('--bag-dir', str(tmp_path / 'bags'), '--log-dir', str(tmp_path / 'logs'), '--name', 'run')
    return ['launch', *logs, '--model', 'cvm', *args]  # the light model: these tests are about the processes


def test_episode_is_recorded_and_the_launch_ends_with_it(ros_env, tmp_path) -> None:
    launch = CliProcess(
        in_tmp(tmp_path, '--seed', '2', '--rate', '10', '--record', '-p', 'hsfm_sim.max_duration:=3.0', '--json'),
        ros_env,
    )
    assert launch.finish(timeout_s=120) == 0, launch.output()
    result = launch.json_result()
    assert result['exit_code'] == 0 and result['bag'] == str(tmp_path / 'bags' / 'run')
    counts = message_counts(tmp_path / 'bags' / 'run')
    assert counts['/ground_truth'] == counts['/detections'] == counts['/clock'] == 31  # t = 0.0 ... 3.0
    assert counts['/odom'] == 30
    assert any(line.startswith('[hsfm_sim] ') for line in launch.lines)  # prefixed output
    assert 'timeout' in (tmp_path / 'logs' / 'run' / 'hsfm_sim.log').read_text()  # collected logs
    assert_all_gone(child_pids(launch))


def test_sigint_stops_every_process_and_keeps_the_bag(ros_env, tmp_path) -> None:
    launch = CliProcess(
        in_tmp(tmp_path, '--record', '-p', 'hsfm_sim.max_duration:=0.0'),
        ros_env,
    )
    assert launch.wait_for('first message on /ground_truth', 60.0), launch.output()
    launch.process.send_signal(signal.SIGINT)
    assert launch.finish(timeout_s=60) == 0, launch.output()
    assert message_counts(tmp_path / 'bags' / 'run')['/ground_truth'] >= 1
    assert_all_gone(child_pids(launch))


def test_a_crashing_node_fails_the_launch(ros_env, tmp_path) -> None:
    launch = CliProcess(
        in_tmp(tmp_path, '--record', '-p', 'hsfm_sim.real_time_factor:=-1.0'),
        ros_env,
    )
    assert launch.finish(timeout_s=60) == 1, launch.output()
    assert 'hsfm_sim exited with code 1' in launch.output()
    assert_all_gone(child_pids(launch))


def test_every_process_gets_loopback_discovery(ros_env, tmp_path) -> None:
    env = {**ros_env, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET'}
    launch = CliProcess(
        in_tmp(tmp_path, '--rate', '10', '-p', 'hsfm_sim.max_duration:=0.5'),
        env,
    )
    assert launch.finish(timeout_s=60) == 0, launch.output()
    assert 'overriding ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET with LOCALHOST' in launch.output()
    assert '[launch] DDS discovery range: LOCALHOST (opt in to other hosts with DYNOSLAM_DISCOVERY=subnet)' in (
        launch.lines)
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'


def first_log_time_s(bag: Path, topic: str) -> float:
    """Wall time [s] the recorder received the first message on ``topic``."""
    with AnyReader([bag]) as reader:
        connections = [c for c in reader.connections if c.topic == topic]
        return next(timestamp for _, timestamp, _ in reader.messages(connections=connections)) * 1e-9


def line_index(launch: CliProcess, text: str) -> int:
    return next(i for i, line in enumerate(launch.lines) if text in line)


def test_the_clock_starts_only_after_a_slow_predictor_is_ready(ros_env, tmp_path) -> None:
    delay_s = 6.0  # far beyond the ~2 s the simulator, backend and recorder need to be subscribed
    started_s = time.time()
    # max_forecast_lag 0: every estimate is forecast however late its callback runs, so a missing prediction
    # can only mean an estimate published before the predictor subscribed. With the default 0.15 s, a first
    # callback slowed by the other test worker on a fresh install skipped t = 0.0 and 0.1 as stale (by design).
    launch = CliProcess(
        in_tmp(
            tmp_path, '--rate', '1', '--record', '-p', 'hsfm_sim.max_duration:=1.5',
            '-p', 'motion_predictor.max_forecast_lag:=0.0',
        ),
        slow_imports(ros_env, motion_predictor=delay_s),
    )
    assert launch.finish(timeout_s=120) == 0, launch.output()
    assert line_index(launch, '[motion_predictor] [dynoslam:ready] model cvm warmed') < line_index(
        launch, '[launch] every process ready: sent SIGUSR1 to hsfm_sim')
    bag = tmp_path / 'bags' / 'run'
    assert first_log_time_s(bag, '/clock') > started_s + delay_s  # the simulation waited for the predictor
    recorded = bag_messages(bag)
    stamps = lambda topic: [from_stamp(m.header.stamp) for m in recorded[topic]]  # noqa: E731
    assert stamps('/detections') == [round(k * 1e8) for k in range(16)]  # t = 0.0 ... 1.5
    assert stamps('/predictions') == stamps('/detections')  # forecasts from the first step, none lost
    assert 'skipping the forecast' not in launch.output()


def test_a_node_that_never_gets_ready_fails_the_launch_within_the_timeout(ros_env, tmp_path) -> None:
    timeout_s = 10.0  # the backend and the simulator are ready in ~2 s (loaded machine)
    started_s = time.monotonic()
    launch = CliProcess(  # no recorder, no predictor: no other node waits for the planner or what it waits for
        in_tmp(tmp_path, '--no-predictor', '--ready-timeout', str(timeout_s), '--json'),
        slow_imports(ros_env, mpc_planner=600.0),
    )
    assert launch.finish(timeout_s=90) == 1, launch.output()
    elapsed_s = time.monotonic() - started_s
    assert timeout_s < elapsed_s < timeout_s + 30.0  # the launch's own start-up and the stops on top
    error = launch.json_result()['error']
    assert error == (
        'not ready within 10 s: mpc_planner (waiting for: NLP built and solved once; '
        'subscribed to slam/robot_pose and predictions)'
    )  # the others were ready
    assert f'[launch] error: {error}' in launch.lines
    assert 'sent SIGUSR1' not in launch.output()  # the simulation never started
    assert 'mpc_planner stopped by SIGINT while starting' in launch.output(), launch.output()
    assert_all_gone(child_pids(launch))


@pytest.mark.parametrize('stop', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_a_stop_during_the_readiness_wait_stops_every_process(ros_env, tmp_path, stop) -> None:
    launch = CliProcess(in_tmp(tmp_path, '--record'), slow_imports(ros_env, motion_predictor=600.0))
    assert launch.wait_for('[launch] hsfm_sim ready', 60.0), launch.output()
    launch.process.send_signal(stop)
    assert launch.finish(timeout_s=60) == 0, launch.output()
    assert 'sent SIGUSR1' not in launch.output() and 'first message on /clock' not in launch.output()
    assert '[launch] stop requested before the simulation started' in launch.lines
    assert sum(message_counts(tmp_path / 'bags' / 'run').values()) == 0  # nothing published, the bag closed
    assert_all_gone(child_pids(launch))


def test_the_simulator_cannot_be_unpaused_behind_the_launchers_back(ros_env, tmp_path) -> None:
    launch = CliProcess(in_tmp(tmp_path, '-p', 'hsfm_sim.wait_for_start:=false'), ros_env)
    assert launch.finish(timeout_s=30) == 1
    assert "error: hsfm_sim.wait_for_start is the launcher's" in launch.output()
    assert child_pids(launch) == []


def test_a_launch_refuses_a_domain_where_another_graph_runs(ros_context, ros_env, tmp_path, spin_until) -> None:
    """Two graphs on one domain cross-talk: a second simulator's clock there stops the launch before it starts."""
    from rclpy.node import Node
    from rosgraph_msgs.msg import Clock

    from dynoslam_common.qos import SENSOR_QOS

    other = Node('hsfm_sim', context=ros_context)  # another graph's simulator, as its publisher shows
    other.create_publisher(Clock, 'clock', SENSOR_QOS)
    # The probe returns as soon as it sees the publisher: a long bound costs nothing here and survives a loaded
    # machine (at the default 1 s it missed the publisher at a load average of 15-20).
    launch = CliProcess(in_tmp(tmp_path, '--no-backend'), {**ros_env, 'DYNOSLAM_DOMAIN_PROBE_S': '30'})
    code = launch.finish(timeout_s=60)
    assert code == 2, launch.output()
    domain = ros_env['ROS_DOMAIN_ID']
    assert any(f'another graph is running on ROS_DOMAIN_ID={domain} (/clock from' in line
               for line in launch.lines), launch.output()
    assert not any('[launch] started' in line for line in launch.lines)  # nothing was started
    other.destroy_node()
