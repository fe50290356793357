"""The project's launcher: each node its own process, logs prefixed and collected, clean shutdown.

``ros2 launch`` is not on PyPI, so this is what ``dynoslam launch`` runs. Children get their own
process group (a terminal's Ctrl-C reaches only the launcher, which then stops them in order), the
project's DDS discovery range (loopback unless ``DYNOSLAM_DISCOVERY=subnet``) and unbuffered output.

Readiness, not races (:mod:`dynoslam_common.readiness`): a process with a ``ready`` condition prints one
readiness line when it is prepared and connected; once every such process has, the ones marked
``start_on_ready`` (the paused simulator) get the start signal. A process not ready within the readiness
timeout stops the launch with an error naming it and what it was awaited for. The launch ends when a node
marked ``ends_launch`` exits (the simulator at episode end), when any node dies, or on SIGINT/SIGTERM (also
during the readiness wait). Exit code 0 only if every process ended cleanly and nothing timed out.
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Sequence

from dynoslam_common.readiness import DEFAULT_READY_TIMEOUT_S, START_SIGNAL, Readiness, ready_detail
from dynoslam_common.ros_env import Discovery, apply_discovery

STOP_TIMEOUT_S = 10.0
DRAIN_S = 2.0  # after the episode ends, time for the other nodes to process and deliver what is in flight


@dataclass(frozen=True)
class ProcessSpec:
    """One process of the launch."""

    name: str
    command: list[str]
    ends_launch: bool = False  # its normal exit ends the whole launch (episode over)
    stop_order: int = 0  # lower stops first: producers before the recorder
    ready: str = ''  # what its readiness line means (awaited before the start); '' = not awaited
    start_on_ready: bool = False  # gets START_SIGNAL once every awaited process is ready (the paused simulator)


def node_command(module: str, parameters: dict[str, object], use_sim_time: bool) -> list[str]:
    """``python -m module --ros-args -p k:=v ...`` with this interpreter."""
    overrides = {**parameters, **({'use_sim_time': True} if use_sim_time else {})}
    args = [arg for name, value in overrides.items() for arg in ('-p', f'{name}:={_ros_value(value)}')]
    return [sys.executable, '-m', module, '--ros-args', *args]


def backend_readers(recorders: int, predictor: bool, planner: bool, planner_parameters: dict[str, object]) -> int:
    """Subscribers the backend waits for on each of its outputs before its first estimate
    (``publish_after_subscribers``): the recorders, the predictor (both outputs) and the planner when its CVM
    fallback reads slam/pedestrians too (it always reads slam/robot_pose; ``planner_parameters``: its overrides).
    Not counting the planner let the backend start on the recorder and the planner alone, before it had matched
    the predictor, whose readiness only says the predictor sees the backend (discovery is not symmetric): a CVM
    predictor, ready in 0.2 s once it stopped importing torch, then missed the first three estimates
    (test_end_to_end, fresh clone, Dec 24). Without the predictor the backend publishes the forecasts, whose
    markers only a recorder reads: the recorders alone then."""
    from dynoslam_common.parameters import load_defaults

    if not predictor:
        return recorders
    fallback = (load_defaults('dynoslam_planner', 'mpc_planner') | planner_parameters)['cvm_fallback']
    return recorders + 1 + int(planner and bool(fallback))


def _ros_value(value: object) -> str:
    return str(value).lower() if isinstance(value, bool) else str(value)


@dataclass
class _Child:
    spec: ProcessSpec
    process: subprocess.Popen
    log_file: IO[str]
    reader: threading.Thread = field(init=False)


class Launcher:
    """Starts the processes, forwards their output with a ``[name]`` prefix, stops them all."""

    def __init__(
        self, specs: Sequence[ProcessSpec], log_dir: Path, ready_timeout_s: float = DEFAULT_READY_TIMEOUT_S
    ) -> None:
        self.specs = list(specs)
        self.log_dir = log_dir
        self.ready_timeout_s = ready_timeout_s
        self.children: list[_Child] = []
        self.stop_requested = threading.Event()
        self.print_lock = threading.Lock()
        self.announcements: queue.Queue[tuple[str, str]] = queue.Queue()  # (process, detail), from the readers
        self.error: str | None = None  # why the launch failed before the start (readiness timeout)

    def environment(self) -> tuple[dict[str, str], Discovery]:
        """The children's environment (discovery range applied, logs under the launch's log dir) and its range."""
        env = dict(os.environ)
        discovery = apply_discovery(env)
        env.setdefault('ROS_LOG_DIR', str(self.log_dir / 'ros'))
        env['PYTHONUNBUFFERED'] = '1'
        return env, discovery

    def _forward(self, child: _Child) -> None:
        for line in child.process.stdout:
            child.log_file.write(line)
            child.log_file.flush()
            with self.print_lock:
                print(f'[{child.spec.name}] {line}', end='', flush=True)
            detail = ready_detail(line)
            if detail is not None:  # after printing it: the log shows the announcement before the start
                self.announcements.put((child.spec.name, detail))

    def start(self) -> None:
        """Start every process (in the order given)."""
        self.log_dir.mkdir(parents=True, exist_ok=True)
        env, discovery = self.environment()
        hint = ' (opt in to other hosts with DYNOSLAM_DISCOVERY=subnet)' if discovery is Discovery.LOCALHOST else ''
        self._say(f'DDS discovery range: {discovery.ros_range}{hint}')
        for spec in self.specs:
            process = subprocess.Popen(
                spec.command,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                text=True,
                env=env,
                start_new_session=True,
            )
            child = _Child(spec, process, (self.log_dir / f'{spec.name}.log').open('w'))
            child.reader = threading.Thread(target=self._forward, args=(child,), daemon=True)
            child.reader.start()
            self.children.append(child)
            self._say(f'started {spec.name} (pid {process.pid}): {" ".join(spec.command)}')

    def _say(self, text: str) -> None:
        with self.print_lock:
            print(f'[launch] {text}', flush=True)

    def wait_until_ready(self) -> bool:
        """Wait for every awaited readiness line, then send the start signals; True once sent.

        Ends early (False) on a stop request, on a process that exits before the start (a failure, whatever
        its code; :meth:`wait` reports it) and on the readiness timeout (:attr:`error` set).
        """
        readiness = Readiness({s.name: s.ready for s in self.specs if s.ready}, self.ready_timeout_s, time.monotonic())
        if readiness.awaited:
            self._say(f'waiting (at most {self.ready_timeout_s:g} s) until ready: ' + '; '.join(
                f'{name} ({what})' for name, what in readiness.awaited.items()))
        while not readiness.complete:
            if self.stop_requested.is_set() or any(c.process.poll() is not None for c in self.children):
                return False
            if readiness.expired(time.monotonic()):
                self.error = readiness.timeout_error()
                self._say(f'error: {self.error}')
                return False
            try:
                name, detail = self.announcements.get(timeout=0.1)
            except queue.Empty:
                continue
            if readiness.mark_ready(name, detail):
                self._say(f'{name} ready after {readiness.elapsed_s(time.monotonic()):.1f} s')
        for child in self.children:
            if child.spec.start_on_ready:
                os.kill(child.process.pid, START_SIGNAL)
                self._say(f'every process ready: sent {START_SIGNAL.name} to {child.spec.name}')
        return True

    def wait(self) -> int:
        """Run until the episode ends, a process dies or a stop is requested; stop all; return the exit code."""
        started = self.wait_until_ready()
        failed = self.error is not None
        if not started and self.stop_requested.is_set():
            self._say('stop requested before the simulation started')
        while not (failed or self.stop_requested.is_set()):
            exited = [c for c in self.children if c.process.poll() is not None]
            if exited:
                for child in exited:
                    code = child.process.returncode
                    failed |= code != 0 or not child.spec.ends_launch or not started
                    self._say(f'{child.spec.name} exited with code {code}')
                if not failed:  # the episode is over: let the rest of the graph finish its last steps
                    self.stop_requested.wait(DRAIN_S)
                break
            self.stop_requested.wait(0.1)
        failed |= not self.stop()
        return 1 if failed else 0

    def stop(self) -> bool:
        """SIGINT each running child in stop order, escalating to SIGTERM then SIGKILL; True if all ended 0."""
        clean = True
        for child in sorted(self.children, key=lambda c: c.spec.stop_order):
            clean &= self._stop_child(child)
        for child in self.children:
            child.reader.join(timeout=2.0)
            child.log_file.close()
        return clean

    def _stop_child(self, child: _Child) -> bool:
        """Stop one child; clean if it exits 0, or dies of our SIGINT before it handles it (still importing)."""
        process = child.process
        sent = []
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if process.poll() is not None:
                break
            os.killpg(process.pid, sig)
            sent.append(sig)
            try:
                process.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self._say(f'{child.spec.name} did not stop on {sig.name}')
        code = process.wait()
        if code == -signal.SIGINT and sent == [signal.SIGINT]:
            self._say(f'{child.spec.name} stopped by SIGINT while starting')
            return True
        if code != 0:
            self._say(f'{child.spec.name} ended with code {code}')
        return code == 0

    def run(self) -> int:
        """Start, wait, stop; SIGINT/SIGTERM to the launcher request the stop."""
        previous = {
            sig: signal.signal(sig, lambda *_: self.stop_requested.set()) for sig in (signal.SIGINT, signal.SIGTERM)
        }
        try:
            self.start()
            return self.wait()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)


def timestamp() -> str:
    """Local time for bag and log directory names."""
    return time.strftime('%Y%m%d_%H%M%S')
