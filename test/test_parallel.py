"""The episode pool, local and on Ray: results in seed order; one Ctrl-C stops the parent and its busy workers."""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dynoslam_common.parallel import Engine, EngineConfig, EngineUnavailable, check_ray, engine_config, imap_episodes

BUSY_POOL = '''
import signal, sys, time
from pathlib import Path
from dynoslam_common.parallel import imap_episodes
signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal, whatever this test's process ignores

def work(seed):
    Path(sys.argv[1], f'started_{seed}').touch()
    time.sleep(60)
    return seed

if __name__ == '__main__':
    try:
        list(imap_episodes(work, range(4), 2))
    except KeyboardInterrupt:
        print('interrupted', flush=True)
        sys.exit(130)
'''


def _square(seed: int) -> int:
    return seed * seed


def test_results_come_in_seed_order() -> None:
    assert list(imap_episodes(_square, [3, 1, 2], 1)) == [9, 1, 4]
    assert list(imap_episodes(abs, [-3, 1, -2], 2)) == [3, 1, 2]


def test_one_interrupt_stops_the_pool(tmp_path: Path) -> None:
    script = tmp_path / 'busy.py'
    script.write_text(BUSY_POOL)
    process = subprocess.Popen([sys.executable, str(script), str(tmp_path)], stdout=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60.0
    while len(list(tmp_path.glob('started_*'))) < 2:  # both workers busy in a task
        assert process.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    os.kill(process.pid, signal.SIGINT)
    assert process.wait(timeout=10.0) == 130
    assert process.stdout.read().strip() == 'interrupted'


# -- the Ray engine ---------------------------------------------------------------------------------------------
# Outside CI a venv without ray (requirements.lock pins it) skips these; in CI (CI=true) a missing ray is a failure.
needs_ray = pytest.mark.skipif(
    importlib.util.find_spec('ray') is None and os.environ.get('CI') != 'true', reason='ray not installed'
)

SAME_EPISODES = '''
import json, os, sys
from dynoslam_common.parallel import THREAD_VARIABLES, Engine, EngineConfig, imap_episodes
from dynoslam_common.records import to_json
from dynoslam_experiments.closed_loop import ClosedLoopConfig, run_episode

SEEDS = [6003, 6000, 6002, 6001]  # held out; not sorted: results come in the order of the seeds
CONFIG = ClosedLoopConfig(perception='slam', predictor='cvm', pedestrians=3, max_duration=1.0)

def episode(seed):
    threads = {n: os.environ.get(n) for n in THREAD_VARIABLES}  # what torch and OpenBLAS size their pools by
    return to_json(run_episode(seed, CONFIG)), threads, os.getpid()

if __name__ == '__main__':
    runs = {}
    for engine, workers in ((EngineConfig(), 1), (EngineConfig(Engine.RAY), 2)):
        results = list(imap_episodes(episode, SEEDS, workers, engine))
        runs[engine.engine.value] = {
            'episodes': json.dumps([r[0] for r in results]),  # text: NaN fields compare equal
            'threads': [r[1] for r in results],
            'pids': [r[2] for r in results],
        }
    import ray  # imported by the pool

    gcs = ray.get_runtime_context().gcs_address
    print(json.dumps({'runs': runs, 'cpus': ray.cluster_resources().get('CPU'), 'driver': os.getpid(), 'gcs': gcs}))
'''


@needs_ray
def test_ray_gives_the_local_engines_episodes_in_seed_order(tmp_path: Path) -> None:
    """Four short closed-loop episodes on the local engine (in-process: what its pool's workers run, without 15 s
    of spawning them on the loaded machine; the pool's order is tested above) and on a local Ray instance of two
    CPUs (``ray.init(num_cpus=2)``, as ``--engine ray --workers 2`` starts it: two worker processes): the same
    numbers in the same order, with the same thread settings."""
    script = tmp_path / 'same.py'
    script.write_text(SAME_EPISODES)
    result = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=180, check=False)
    assert result.returncode == 0, result.stderr[-3000:]
    out = json.loads(result.stdout.strip().splitlines()[-1])
    local, ray = out['runs']['local'], out['runs']['ray']
    episodes = json.loads(ray['episodes'])
    assert [e['seed'] for e in episodes] == [6003, 6000, 6002, 6001]
    assert ray['episodes'] == local['episodes']
    assert all(e['path_length'] > 0.5 for e in episodes)  # a simulated second of driving, not empty results
    assert ray['threads'] == local['threads']  # Ray sets no OMP_NUM_THREADS of its own
    assert out['cpus'] == 2.0 and out['driver'] not in ray['pids']
    assert out['gcs'].startswith('127.0.0.1:')  # a local instance stays on loopback


BUSY_RAY = '''
import os, signal, sys, time
from functools import partial
from pathlib import Path
from dynoslam_common.parallel import Engine, EngineConfig, imap_episodes

def work(seed, directory):
    Path(directory, f'started_{seed}').write_text(str(os.getpid()))
    time.sleep(600)  # far beyond the wait below: only a cancelled task lets the script end in time
    return seed

if __name__ == '__main__':
    # Ctrl-C as at a terminal, even when started from a background job (whose shell hands SIGINT down ignored)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        list(imap_episodes(partial(work, directory=sys.argv[1]), range(4), 2, EngineConfig(Engine.RAY)))
    except KeyboardInterrupt:
        import ray

        print('interrupted', ray.is_initialized(), flush=True)
        sys.exit(130)
'''


def _marked_processes(marker: str) -> list[int]:
    """Processes whose environment carries ``marker`` (the Ray instance a script started inherits it)."""
    found = []
    for environ in Path('/proc').glob('[0-9]*/environ'):
        try:
            if marker.encode() in environ.read_bytes():
                found.append(int(environ.parent.name))
        except OSError:
            continue
    return found


@needs_ray
def test_one_interrupt_cancels_the_ray_tasks_and_stops_the_instance(tmp_path: Path) -> None:
    script = tmp_path / 'busy_ray.py'
    script.write_text(BUSY_RAY)
    marker = f'DYNOSLAM_RAY_TEST={tmp_path}'
    env = {**os.environ, 'DYNOSLAM_RAY_TEST': str(tmp_path)}
    process = subprocess.Popen([sys.executable, str(script), str(tmp_path)], stdout=subprocess.PIPE, text=True,
                               env=env)
    try:
        deadline = time.monotonic() + 90.0
        while len(list(tmp_path.glob('started_*'))) < 2:  # both Ray workers busy in a task
            assert process.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        workers = [int(p.read_text()) for p in tmp_path.glob('started_*')]
        os.kill(process.pid, signal.SIGINT)
        assert process.wait(timeout=60.0) == 130  # an uncancelled task would hold the script for its 600 s sleep
        assert process.stdout.read().strip() == 'interrupted False'  # the connection shut down
        deadline = time.monotonic() + 60.0
        while _marked_processes(marker):  # the instance's processes (GCS, raylet, workers) end with it
            assert time.monotonic() < deadline, f'left running: {_marked_processes(marker)}'
            time.sleep(0.1)
        assert not any(Path(f'/proc/{pid}').exists() for pid in workers)
    finally:  # a failed run leaves no Ray instance behind
        process.kill()
        for pid in _marked_processes(marker):
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)


# -- the Ray engine's errors (no ray needed) -------------------------------------------------------------------


@pytest.fixture
def no_ray(monkeypatch: pytest.MonkeyPatch) -> None:
    """This process as if ray were not installed."""
    monkeypatch.setitem(sys.modules, 'ray', None)


def _closed_port() -> int:
    with socket.socket() as probe:
        probe.bind(('127.0.0.1', 0))
        return probe.getsockname()[1]  # nothing listens once it closes


def test_without_ray_the_ray_engine_is_one_line_and_exit_code_2(no_ray: None, capsys: pytest.CaptureFixture) -> None:
    from dynoslam_tools.cli import main

    assert main(['closed-loop', '--engine', 'ray', '--episodes', '1']) == 2
    error = capsys.readouterr().err.strip()
    assert error.count('\n') == 0 and 'needs the ray package, which is not installed' in error
    with pytest.raises(EngineUnavailable, match='ray package'):
        next(imap_episodes(abs, [1], 2, EngineConfig(Engine.RAY)))


def test_an_unreachable_ray_address_is_one_line_and_exit_code_2(capsys: pytest.CaptureFixture) -> None:
    from dynoslam_tools.cli import main

    port = _closed_port()
    start = time.monotonic()
    assert main(['evaluate', '--engine', 'ray', '--ray-address', f'127.0.0.1:{port}', '--episodes', '1']) == 2
    assert time.monotonic() - start < 10.0  # not ray.init's minutes of retries
    error = capsys.readouterr().err.strip()
    assert error.count('\n') == 0 and f'no Ray cluster answers at 127.0.0.1:{port}' in error
    assert main(['evaluate', '--ray-address', f'127.0.0.1:{port}']) == 2  # an address without --engine ray
    assert '--ray-address goes with --engine ray' in capsys.readouterr().err
    with pytest.raises(EngineUnavailable, match='not HOST:PORT'):
        check_ray(EngineConfig(Engine.RAY, 'head-without-port'))


def test_the_local_engine_never_imports_ray() -> None:
    from dynoslam_tools.cli import build_parser

    args = build_parser().parse_args(['closed-loop', '--workers', '2'])
    assert engine_config(args) == EngineConfig() and EngineConfig().options == ''
    assert list(imap_episodes(abs, [-3, 1, -2], 2, engine_config(args))) == [3, 1, 2]
    assert 'ray' not in sys.modules
    assert EngineConfig(Engine.RAY, 'head:6379').options == '--engine ray --ray-address head:6379'
