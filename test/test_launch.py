"""``dynoslam launch``: processes started, logs collected, a recorded episode, clean stops, crash detection."""

from __future__ import annotations

import os
import re
import signal
from pathlib import Path

from cli_process import CliProcess
from rosbags.highlevel import AnyReader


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
    assert os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
