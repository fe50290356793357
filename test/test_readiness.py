"""The launch's readiness bookkeeping and line protocol, the nodes' warm-ups, and the DDS discovery setting."""

from __future__ import annotations

import io
import os

import numpy as np
import pytest

from dynoslam_common.readiness import READY_MARK, Readiness, announce_ready, ready_detail
from dynoslam_common.ros_env import (
    DISCOVERY_RANGE,
    DISCOVERY_SETTING,
    Discovery,
    apply_discovery,
    confine_to_localhost,
    requested_discovery,
)

AWAITED = {'motion_predictor': 'model loaded', 'mpc_planner': 'NLP solved once'}


def test_the_wait_completes_when_every_awaited_node_announced() -> None:
    readiness = Readiness(dict(AWAITED), timeout_s=60.0, started_s=100.0)
    assert not readiness.complete and readiness.pending() == AWAITED
    assert readiness.mark_ready('mpc_planner', 'solved in 0.01 s')
    assert not readiness.mark_ready('mpc_planner', 'again')  # once
    assert not readiness.mark_ready('recorder', 'not awaited')
    assert readiness.pending() == {'motion_predictor': 'model loaded'}
    assert readiness.mark_ready('motion_predictor', 'warmed')
    assert readiness.complete and readiness.pending() == {}
    assert readiness.announced == {'mpc_planner': 'solved in 0.01 s', 'motion_predictor': 'warmed'}
    assert not readiness.expired(1e9)  # complete: never expires


def test_the_timeout_names_the_nodes_still_pending_and_what_they_are_waited_for() -> None:
    readiness = Readiness(dict(AWAITED), timeout_s=60.0, started_s=100.0)
    readiness.mark_ready('mpc_planner', 'solved')
    assert not readiness.expired(160.0) and readiness.expired(160.5)
    assert readiness.elapsed_s(160.5) == 60.5
    assert readiness.timeout_error() == 'not ready within 60 s: motion_predictor (waiting for: model loaded)'


def test_nothing_awaited_is_complete_and_a_bad_timeout_is_refused() -> None:
    assert Readiness({}, timeout_s=1.0, started_s=0.0).complete
    with pytest.raises(ValueError, match='> 0 s'):
        Readiness(dict(AWAITED), timeout_s=0.0, started_s=0.0)


def test_the_readiness_line_is_one_line_and_found_behind_a_prefix() -> None:
    stream = io.StringIO()
    announce_ready('model cvm warmed', stream)
    assert stream.getvalue() == f'{READY_MARK} model cvm warmed\n'
    assert ready_detail(stream.getvalue()) == 'model cvm warmed'
    assert ready_detail(f'[motion_predictor] {READY_MARK}  warmed \n') == 'warmed'
    assert ready_detail('[INFO] [motion_predictor]: model cvm, horizon 20') is None


def test_discovery_is_loopback_by_default_and_a_stray_ros_range_is_overridden(capsys) -> None:
    assert requested_discovery({}) is Discovery.LOCALHOST
    env = {DISCOVERY_RANGE: 'SUBNET'}
    assert apply_discovery(env) is Discovery.LOCALHOST
    assert env[DISCOVERY_RANGE] == 'LOCALHOST'
    assert f'overriding {DISCOVERY_RANGE}=SUBNET with LOCALHOST' in capsys.readouterr().err


def test_the_subnet_opt_in_is_respected_and_spelled_one_way() -> None:
    env = {DISCOVERY_SETTING: 'Subnet', DISCOVERY_RANGE: 'LOCALHOST'}
    assert apply_discovery(env) is Discovery.SUBNET and env[DISCOVERY_RANGE] == 'SUBNET'
    env = {DISCOVERY_SETTING: 'localhost'}
    assert apply_discovery(env) is Discovery.LOCALHOST and env[DISCOVERY_RANGE] == 'LOCALHOST'
    with pytest.raises(ValueError, match="DYNOSLAM_DISCOVERY='everywhere': expected one of localhost, subnet"):
        apply_discovery({DISCOVERY_SETTING: 'everywhere'})


def test_tests_never_opt_in() -> None:
    env = {DISCOVERY_SETTING: 'subnet'}
    assert confine_to_localhost(env) == {DISCOVERY_RANGE: 'LOCALHOST'}  # the opt-in dropped
    assert os.environ[DISCOVERY_RANGE] == 'LOCALHOST' and DISCOVERY_SETTING not in os.environ  # conftest did it


def test_the_launcher_passes_the_opt_in_to_its_children(monkeypatch, tmp_path) -> None:
    from dynoslam_tools.launcher import Launcher

    monkeypatch.setenv(DISCOVERY_SETTING, 'subnet')
    env, discovery = Launcher([], tmp_path).environment()
    assert discovery is Discovery.SUBNET and env[DISCOVERY_RANGE] == 'SUBNET' and env[DISCOVERY_SETTING] == 'subnet'
    monkeypatch.delenv(DISCOVERY_SETTING)
    env, discovery = Launcher([], tmp_path).environment()
    assert discovery is Discovery.LOCALHOST and env[DISCOVERY_RANGE] == 'LOCALHOST'


@pytest.mark.parametrize('model', ['cvm', 'gat_stochastic', 'gat_flow'])
def test_the_predictor_warm_up_leaves_the_episode_forecasts_unchanged(model) -> None:
    from dynoslam_predictor.histories import history_length
    from dynoslam_predictor.interface import History
    from dynoslam_predictor.service import ForecastService, ServiceConfig, make_predictor

    config = ServiceConfig(num_samples=8)
    length = history_length(make_predictor(model))
    positions = np.stack([np.linspace([0.0, 0.0], [0.9, 0.3], length), np.linspace([4.0, 1.0], [3.2, 1.1], length)])
    history = History(positions, 0.1)
    cold = ForecastService(make_predictor(model), config, seed=5)
    warmed = ForecastService(make_predictor(model), config, seed=5)
    timings = warmed.warm_up(4, length, 0.1, (8, 4))
    assert [samples for samples, _ in timings] == [8, 4, 0] and all(seconds > 0.0 for _, seconds in timings)
    (_, expected, _), (_, got, _) = cold.forecast([1, 2], history), warmed.forecast([1, 2], history)
    for a, b in zip(expected, got, strict=True):
        np.testing.assert_array_equal(a.means, b.means)
        np.testing.assert_array_equal(a.covariances, b.covariances)


def test_a_failing_model_warms_up_on_its_cvm_fallback_without_raising() -> None:
    from dynoslam_predictor.service import ForecastService, ServiceConfig

    class Failing:
        name = 'gat'

        def predict(self, *_: object) -> None:
            raise RuntimeError('no weights')

    timings = ForecastService(Failing(), ServiceConfig()).warm_up(3, 8, 0.1)
    assert [samples for samples, _ in timings] == [32, 0]


def test_the_planner_warm_up_solves_once_and_leaves_no_warm_start() -> None:
    from dynoslam_planner.mpc import MpcPlanner
    from dynoslam_planner.warm_up import warm_up

    goal = (4.0, -1.0)
    cold, warmed = MpcPlanner(), MpcPlanner()
    plan = warm_up(warmed, goal)
    assert plan.status == 'optimal' and plan.speed > 0.0
    expected, got = cold.plan((0.0, 0.0, 0.3), goal, []), warmed.plan((0.0, 0.0, 0.3), goal, [])
    assert (got.speed, got.angular_speed) == (expected.speed, expected.angular_speed)
    np.testing.assert_array_equal(got.trajectory, expected.trajectory)


FAKE_SIM = '''
import signal, sys, threading
start = threading.Event()
signal.signal(signal.SIGUSR1, lambda *_: start.set())
print('[dynoslam:ready] paused', flush=True)
print('started' if start.wait(30.0) else 'never started', flush=True)
'''
FAKE_NODE = '''
import sys, time
time.sleep(float(sys.argv[1]))
print('[dynoslam:ready] warmed', flush=True)
time.sleep(60.0)
'''


def fake_specs(node_ready_s: float) -> list:
    """A paused fake simulator that ends the launch once started, and a node ready after ``node_ready_s``."""
    import sys

    from dynoslam_tools.launcher import ProcessSpec

    return [
        ProcessSpec('sim', [sys.executable, '-c', FAKE_SIM], ends_launch=True, ready='paused', start_on_ready=True),
        ProcessSpec('node', [sys.executable, '-c', FAKE_NODE, str(node_ready_s)], ready='warm model'),
    ]


def test_the_launcher_starts_the_simulator_after_the_last_announcement(tmp_path, capsys) -> None:
    from dynoslam_tools.launcher import Launcher

    assert Launcher(fake_specs(1.0), tmp_path, ready_timeout_s=30.0).run() == 0
    lines = capsys.readouterr().out.splitlines()
    order = ['[node] [dynoslam:ready] warmed', '[launch] every process ready: sent SIGUSR1 to sim', '[sim] started']
    assert [next(i for i, line in enumerate(lines) if line == text) for text in order] == sorted(
        lines.index(text) for text in order)
    assert '[launch] sim exited with code 0' in lines


def test_the_launcher_gives_up_after_the_readiness_timeout(tmp_path, capsys) -> None:
    import time

    from dynoslam_tools.launcher import Launcher

    launcher = Launcher(fake_specs(600.0), tmp_path, ready_timeout_s=1.0)
    started = time.monotonic()
    assert launcher.run() == 1
    assert time.monotonic() - started < 10.0
    assert launcher.error == 'not ready within 1 s: node (waiting for: warm model)'
    output = capsys.readouterr().out
    assert f'[launch] error: {launcher.error}' in output and 'sent SIGUSR1' not in output
    assert '[launch] sim stopped by SIGINT while starting' in output  # paused, never started
    assert 'started' not in (tmp_path / 'sim.log').read_text().splitlines()


def test_a_cvm_predictor_node_starts_without_importing_torch() -> None:
    """The CVM restart (the soak's, a user's without weights) skips torch's import, most of a learned
    predictor's start (1.26 s against 0.16 s for the node's import here): in a fresh interpreter, the node's
    module, its CVM predictor, the thread limits and a warmed-up forecast leave torch unimported; a learned
    model still gets torch limited to the threads asked for."""
    import subprocess
    import sys

    script = (
        'import sys\n'
        'import dynoslam_predictor.motion_predictor_node\n'
        'from dynoslam_predictor.service import ForecastService, ServiceConfig, make_predictor, use_torch_threads\n'
        "service = ForecastService(make_predictor('cvm'), ServiceConfig(num_samples=4))\n"
        'use_torch_threads(1)\n'
        'service.warm_up(3, 8, 0.1, (4,))\n'
        "print('cvm', 'torch' in sys.modules)\n"
        "make_predictor('gat')\n"
        'use_torch_threads(1)\n'
        'import torch\n'
        "print('gat', torch.get_num_threads(), torch.get_num_interop_threads())\n"
    )
    done = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split('\n')[:2] == ['cvm False', 'gat 1 1'], done.stdout
