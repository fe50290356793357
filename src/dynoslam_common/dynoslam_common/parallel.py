"""Seeded episodes on a pool that stops on the first Ctrl-C: this machine's processes or a Ray cluster (ROS-free).

Every seeded-episode loop (``evaluate``, ``closed-loop``, ``generate``, ``train --histories estimated``,
``report``) goes through ``imap_episodes``; ``EngineConfig`` says where the episodes run, and
``add_engine_arguments`` / ``engine_config`` give every command that takes ``--workers`` the same
``--engine local|ray`` and ``--ray-address`` options.

Why two engines: the local 'spawn' pool is all one machine needs (no dependency, nothing to start: it stays the
default, unchanged). A sweep of thousands of episodes (a dataset, the report's closed-loop grid) wants more cores
than one machine has; Ray is the usual cluster engine of robot learning, and since episodes are independent,
seeded and ROS-free, one task per seed is all it needs: results come back in seed order and identical to the
local pool's (the test compares them number for number). ray is imported only when ``Engine.RAY`` runs
(0.4-0.9 s to import, 255 MB installed), and the Ray instance is started (or the cluster joined) once per
process and kept for every later pool of that process, whose workers then stay warm: on the 2-core machine
under a load average of 21, four 1 s closed-loop episodes took 17 s on a fresh 2-worker local pool (spawning
and importing dominate), 31 s on the first Ray pool (starting the instance) and 2.5 s on the second (the
report runs about fifty pools in one process); 20 closed-loop episodes of the default crowd on 2 workers took
139 s on the local pool and 114 s on Ray under a load of 23-26, with the same numbers (all but solve times).
"""

from __future__ import annotations

import argparse
import importlib.util
import multiprocessing
import os
import signal
import socket
import sys
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

THREAD_VARIABLES = ('OMP_NUM_THREADS', 'MKL_NUM_THREADS', 'OPENBLAS_NUM_THREADS')
"""Thread settings a local pool's workers inherit from the parent: Ray workers get the parent's too."""
RAY_THREAD_DEFAULTS = 'RAY_NUM_THREADS_ENV_VARS'
"""Ray sets each variable named here to a task's CPUs (1) when it is unset; empty: Ray sets none, so a Ray
worker's torch picks its threads as a local pool worker's does (checked by the test)."""
RAY_LOCAL_ONLY = 'RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER'
"""Ray's switch of multi-node mode, read when ray is imported; '0': every server of the instance on 127.0.0.1
(measured with ``ss -ltn``; else they listen on every interface and Ray addresses itself by the network IP)."""
RAY_USAGE_STATS = 'RAY_USAGE_STATS_ENABLED'  # '0': a Ray instance started here reports no usage statistics
CONNECT_TIMEOUT_S = 5.0  # to open a TCP connection to a cluster's address: ray.init alone retries for minutes


class Engine(StrEnum):
    """Where seeded episodes run."""

    LOCAL = 'local'  # this machine: in-process for 1 worker, else a 'spawn' process pool
    RAY = 'ray'  # Ray: a local instance started with ``workers`` CPUs, or the cluster at ``ray_address``


@dataclass(frozen=True)
class EngineConfig:
    """The engine of a pool; with Ray, ``workers`` is the number of episodes in flight at once."""

    engine: Engine = Engine.LOCAL
    ray_address: str | None = None  # Ray only: a running cluster's HOST:PORT (or 'auto'); None: start one here

    def __post_init__(self) -> None:
        if self.ray_address is not None and self.engine is not Engine.RAY:
            raise ValueError('a Ray address goes with the ray engine only')

    @property
    def label(self) -> str:
        """'local', 'ray (local instance)' or 'ray at HOST:PORT': where a run's episodes ran."""
        if self.engine is Engine.LOCAL:
            return self.engine.value
        return f'ray at {self.ray_address}' if self.ray_address else 'ray (local instance)'

    @property
    def options(self) -> str:
        """The command-line options that select this engine ('' for the default local pool)."""
        if self.engine is Engine.LOCAL:
            return ''
        return f'--engine {self.engine}' + (f' --ray-address {self.ray_address}' if self.ray_address else '')


LOCAL = EngineConfig()


class EngineUnavailable(RuntimeError):
    """The ray engine cannot run here: ray is not installed, or the cluster's address does not answer."""


def imap_episodes[Result](
    function: Callable[[int], Result], seeds: Iterable[int], workers: int, engine: EngineConfig = LOCAL
) -> Iterator[Result]:
    """``function`` over ``seeds`` in order, ``workers`` at a time, on ``engine``.

    Local: in-process for ``workers`` <= 1, else on a 'spawn' pool. Ray: one task per seed (see ``_ray_episodes``).
    On KeyboardInterrupt (or any exception, or the consumer stopping early) the running episodes are stopped at once.
    """
    if engine.engine is Engine.RAY:
        yield from _ray_episodes(function, list(seeds), workers, engine)
        return
    if workers <= 1:
        yield from map(function, seeds)
        return
    pool = multiprocessing.get_context('spawn').Pool(workers, initializer=_ignore_interrupts)
    try:
        yield from pool.imap(function, seeds)
        pool.close()
    finally:
        pool.terminate()
        pool.join()


def _ignore_interrupts() -> None:
    """Pool workers leave Ctrl-C to the parent, which terminates them (no half-finished task hangs the pool)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


# -- the command line ---------------------------------------------------------------------------------------


def add_engine_arguments(parser: argparse.ArgumentParser) -> None:
    """``--engine`` and ``--ray-address``, for a command whose ``--workers`` run seeded episodes."""
    parser.add_argument('--engine', choices=[e.value for e in Engine], default=Engine.LOCAL.value,
                        help="where the episodes run: this machine's processes (default) or Ray")
    parser.add_argument('--ray-address', metavar='HOST:PORT',
                        help='--engine ray: the head of a running cluster (`ray start --head`); default: start a '
                        'local Ray instance with --workers CPUs. --workers is the number of episodes in flight')


def engine_config(args: argparse.Namespace) -> EngineConfig:
    """The engine the options ask for, checked: ``EngineUnavailable`` (exit code 2) before anything runs."""
    if args.ray_address is not None and args.engine != Engine.RAY:
        raise EngineUnavailable('--ray-address goes with --engine ray')
    config = EngineConfig(Engine(args.engine), args.ray_address)
    if config.engine is Engine.RAY:
        check_ray(config)
    return config


def check_ray(config: EngineConfig) -> None:
    """``EngineUnavailable`` unless ray can be imported and the cluster's address (if any) takes a connection."""
    if config.ray_address is not None:
        _check_reachable(config.ray_address)
    if importlib.util.find_spec('ray') is None:
        raise _missing_ray()


def _missing_ray() -> EngineUnavailable:
    return EngineUnavailable('--engine ray needs the ray package, which is not installed (requirements.lock pins '
                             'it: scripts/setup.sh installs it)')


def _check_reachable(address: str) -> None:
    """A TCP connection to ``address`` (HOST:PORT) within ``CONNECT_TIMEOUT_S``."""
    host, _, port = address.rpartition(':')
    if address == 'auto':
        return  # Ray finds the cluster started on this machine (or RAY_ADDRESS) itself
    if not host or not port.isdigit():
        raise EngineUnavailable(f'Ray address {address!r} is not HOST:PORT (e.g. 192.0.2.1:6379)')
    try:
        socket.create_connection((host.strip('[]'), int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as error:
        raise EngineUnavailable(f'no Ray cluster answers at {address} ({error.strerror or error}): start one with '
                                '`ray start --head` there, or leave --ray-address out for a local one') from None


# -- Ray ------------------------------------------------------------------------------------------------------


def _ray(local: bool) -> Any:
    """The ray module, imported here only: nothing else pays its import time; ``local``: loopback only."""
    if local and 'ray' not in sys.modules:
        os.environ[RAY_LOCAL_ONLY] = '0'  # the project's rule for DDS too: nothing local listens on the network
    os.environ.setdefault(RAY_USAGE_STATS, '0')
    try:
        import ray
    except ImportError:
        raise _missing_ray() from None
    return ray


def _worker_environment() -> dict[str, str]:
    """What Ray workers run with: the parent's thread settings, and no thread defaults of Ray's own."""
    return {name: os.environ[name] for name in THREAD_VARIABLES if name in os.environ} | {RAY_THREAD_DEFAULTS: ''}


def _connect(ray: Any, workers: int, config: EngineConfig) -> None:
    """Start a Ray instance of ``workers`` CPUs, or join the cluster at ``config.ray_address``: once per process,
    the next pools reuse the connection (and a local instance's CPUs: the commands keep one ``--workers``)."""
    if ray.is_initialized():
        return
    runtime_env = {'env_vars': _worker_environment()}
    common = {'runtime_env': runtime_env, 'logging_level': 'warning', 'log_to_driver': True}
    if config.ray_address is None:
        # 'local': a new instance even where `ray start` left one (ray.init() alone would join it); stopped at exit
        ray.init(address='local', num_cpus=workers, include_dashboard=False, **common)
        return
    _check_reachable(config.ray_address)
    try:
        ray.init(address=config.ray_address, **common)
    except (ConnectionError, RuntimeError, TimeoutError) as error:
        raise EngineUnavailable(f'could not join the Ray cluster at {config.ray_address}: {error}') from None


def _call[Result](function: Callable[[int], Result], seed: int) -> Result:
    """One episode on a Ray worker."""
    return function(seed)


def _ray_episodes[Result](
    function: Callable[[int], Result], seeds: list[int], workers: int, config: EngineConfig
) -> Iterator[Result]:
    """``function`` over ``seeds`` as Ray tasks, at most ``workers`` in flight, yielded in seed order.

    The function is put in the object store once (not pickled per seed). A finished task frees its slot for the
    next seed at once, even while an earlier seed still runs (its result waits for its turn). On Ctrl-C the
    tasks in flight are cancelled (their worker processes killed) and the Ray connection is shut down: the
    instance with it, if this process started it; on any other exception or an early stop the tasks are
    cancelled and the connection kept for the next pool.
    """
    ray = _ray(local=config.ray_address is None)
    _connect(ray, max(workers, 1), config)
    task = ray.remote(num_cpus=1)(_call)
    shipped = ray.put(function)
    waiting = iter(enumerate(seeds))
    in_flight: dict[Any, int] = {}  # ObjectRef -> index of its seed
    finished: dict[int, Any] = {}  # index -> ObjectRef, finished before its turn
    turn = 0
    try:
        while turn < len(seeds):
            for index, seed in waiting:
                in_flight[task.remote(shipped, seed)] = index
                if len(in_flight) >= max(workers, 1):
                    break
            done, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in done:
                finished[in_flight.pop(ref)] = ref
            while turn in finished:
                yield ray.get(finished.pop(turn))
                turn += 1
    except KeyboardInterrupt:
        _cancel(ray, in_flight)
        ray.shutdown()
        raise
    finally:
        _cancel(ray, in_flight)


def _cancel(ray: Any, in_flight: dict[Any, int]) -> None:
    for ref in in_flight:
        ray.cancel(ref, force=True)
    in_flight.clear()
