"""``dynoslam soak``: the real node graph at real time for ``--minutes``, with bad input and two kills.

Processes: the backend, the predictor, the planner and a recorder run for the whole soak (their memory is
measured over all of it); the simulator runs one process per episode, each on the next held-out seed, and
before each the backend gets the episode's start (``initial_pose``, taken at the reset its backward clock
causes) and the planner its goal, through their parameter services. So nothing but the simulator restarts
between episodes, as in a deployment where a new scenario starts under running nodes.

Faults, at fractions of the run: the predictor is killed with SIGKILL and started again at once (what
``respawn`` does; the planner meanwhile plans on its CVM fallback), and the recorder is killed with SIGKILL; a
new recorder records the rest, and at the end the killed one's bag is repaired (``dynoslam bag repair``) and
read: every ``ground_truth`` the soak itself received more than ``READABLE_BEFORE_KILL_S`` before the kill
(while that recorder was up) must be in it. The soak's own node (:mod:`dynoslam_tools.soak_node`) injects a
bad message after 1 % of the sweeps.

Crashes: any process that ends without the soak ending it, or with a code other than 0 when it does (the
simulator at its episode's end is expected). A crashed node is started again so the soak goes on.
Memory: ``VmRSS`` of every process from ``/proc`` every ``--sample-period`` s.
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np

from dynoslam_common.readiness import DEFAULT_READY_TIMEOUT_S, ready_detail
from dynoslam_common.ros_env import apply_discovery
from dynoslam_common.seeds import HELD_OUT_FIRST_SEED
from dynoslam_experiments.closed_loop import ClosedLoopConfig, proximity
from dynoslam_experiments.runs import machine
from dynoslam_msgs.msg import PlannerStatus
from dynoslam_sim.scenario import generate_scenario
from dynoslam_tools.launcher import STOP_TIMEOUT_S, backend_readers, node_command
from dynoslam_tools.soak import (
    INJECTION_PROBABILITY,
    READABLE_BEFORE_KILL_S,
    WARM_UP_S,
    Episode,
    MemoryFigure,
    PlannerView,
    PredictorOutage,
    ProcessExit,
    RecorderKill,
    SoakResult,
    memory_figure,
)
from dynoslam_tools.soak_node import SoakMonitor, StatusTick

SAMPLE_PERIOD_S = 10.0
EPISODE_END = re.compile(r'episode ended at t = ([\d.]+) s: (\w+)')
WARNING = re.compile(r'\[(WARN|WARNING|ERROR)\]')
MATCH_TOLERANCE_S = 2.0  # [s wall] between the soak's and the recorder's receive time of one ground_truth
SIM_START_TIMEOUT_S = 15.0
LONG_LIVED = ('dynamic_slam', 'motion_predictor', 'mpc_planner')
MAX_STARTS = 5  # of one long-lived node: a node that keeps crashing is not restarted for ever


@dataclass(frozen=True)
class SoakConfig:
    minutes: float = 30.0
    seed: int = HELD_OUT_FIRST_SEED  # first episode seed (held out from every shipped model)
    model: str = 'gat_stochastic'
    predictor_kill_at: float = 0.4  # fraction of the run; negative: no kill
    recorder_kill_at: float = 0.6
    injection_probability: float = INJECTION_PROBABILITY
    sample_period_s: float = SAMPLE_PERIOD_S
    warm_up_s: float = WARM_UP_S
    ready_timeout_s: float = DEFAULT_READY_TIMEOUT_S
    directory: Path = Path('soak')


def rss_bytes(pid: int) -> int | None:
    """Resident set of a running process (VmRSS), None once it is gone."""
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def load_average() -> str:
    try:
        return ' '.join(Path('/proc/loadavg').read_text().split()[:3])
    except OSError:
        return '?'


@dataclass
class Child:
    """One process of the soak, its log, what its output said."""

    name: str  # unique: 'motion_predictor#2' for a restart
    command: list[str]
    log: Path
    process: subprocess.Popen = field(init=False)
    started: float = field(init=False)  # time.monotonic()
    ready: threading.Event = field(default_factory=threading.Event)
    killed_by_soak: bool = False
    episode_end: tuple[float, str] | None = None  # the simulator's (sim time, outcome)
    warnings: int = 0
    rss: list[tuple[float, int]] = field(default_factory=list)  # (s since start, bytes)
    reader: threading.Thread = field(init=False)

    def start(self, env: dict[str, str]) -> None:
        self.process = subprocess.Popen(
            self.command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True,
            env=env, start_new_session=True,
        )
        self.started = time.monotonic()
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        with self.log.open('w') as log:
            self._copy(log)

    def _copy(self, log: IO[str]) -> None:
        for line in self.process.stdout:
            log.write(line)
            log.flush()
            if ready_detail(line) is not None:
                self.ready.set()
            if WARNING.search(line):
                self.warnings += 1
            if match := EPISODE_END.search(line):
                self.episode_end = (float(match.group(1)), match.group(2))

    @property
    def base(self) -> str:
        return self.name.split('#')[0]

    def sample(self) -> None:
        if self.process.poll() is None and (rss := rss_bytes(self.process.pid)) is not None:
            self.rss.append((time.monotonic() - self.started, rss))

    def stop(self) -> int:
        """SIGINT, then SIGTERM, then SIGKILL; the exit code."""
        self.killed_by_soak = True
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if self.process.poll() is not None:
                break
            try:
                os.killpg(self.process.pid, sig)
                self.process.wait(timeout=STOP_TIMEOUT_S)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                pass
        code = self.process.wait()
        self.reader.join(timeout=5.0)
        return code

    def kill(self) -> None:
        """SIGKILL, as a crash would end it."""
        self.killed_by_soak = True
        os.killpg(self.process.pid, signal.SIGKILL)
        self.process.wait()
        self.reader.join(timeout=5.0)


class Soak:
    """Starts and watches the processes, runs the episodes and the faults, collects the result."""

    def __init__(self, config: SoakConfig) -> None:
        self.config = config
        self.directory = config.directory
        (self.directory / 'logs').mkdir(parents=True, exist_ok=True)
        (self.directory / 'bags').mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ)
        apply_discovery(self.env)
        self.env['PYTHONUNBUFFERED'] = '1'
        self.env.setdefault('ROS_LOG_DIR', str(self.directory / 'logs' / 'ros'))
        self.children: list[Child] = []
        self.exits: list[ProcessExit] = []
        self.counts: Counter[str] = Counter()
        self.lock = threading.Lock()
        self.done = threading.Event()
        self.episodes: list[Episode] = []
        self.start_s = math.nan  # time.monotonic() when every node was ready and the first episode started
        self.predictor_times: tuple[float, float] | None = None  # (kill, restart) monotonic
        self.recorder_kill: tuple[float, int, Path] | None = None  # (monotonic, time_ns, bag)

    def say(self, text: str) -> None:
        print(f'[soak] {text}', file=sys.stderr, flush=True)

    def spawn(self, base: str, command: list[str]) -> Child:
        self.counts[base] += 1
        name = base if self.counts[base] == 1 else f'{base}#{self.counts[base]}'
        child = Child(name, command, self.directory / 'logs' / f'{name.replace("#", "_")}.log')
        child.start(self.env)
        with self.lock:
            self.children.append(child)
        self.say(f'started {name} (pid {child.process.pid})')
        return child

    def sampler(self) -> None:
        while not self.done.wait(self.config.sample_period_s):
            with self.lock:
                children = list(self.children)
            for child in children:
                child.sample()

    def node_commands(self, first_seed: int) -> dict[str, list[str]]:
        scenario = generate_scenario(first_seed)
        timeout = self.config.ready_timeout_s
        return {
            'dynamic_slam': node_command('dynoslam_backend.dynamic_slam_node', {
                'initial_pose': [float(v) for v in scenario.robot_start],
                'publish_after_subscribers': backend_readers(1, predictor=True, planner=True, planner_parameters={}),
                'publish_timeout': timeout, 'publish_predictions': False}, True),
            'motion_predictor': node_command('dynoslam_predictor.motion_predictor_node', {
                'model': self.config.model, 'publish_after_subscribers': 1, 'publish_timeout': timeout}, True),
            'mpc_planner': node_command('dynoslam_planner.mpc_planner_node', {
                'goal': [float(v) for v in scenario.robot_goal]}, True),
        }

    def recorder_command(self, index: int) -> list[str]:
        bag = self.directory / 'bags' / f'soak_{index}'
        return [sys.executable, '-m', 'dynoslam_tools.cli', 'record', '-o', str(bag), '--ready-after', *LONG_LIVED]

    def sim_command(self, seed: int) -> list[str]:
        return node_command('dynoslam_sim.hsfm_sim_node', {
            'seed': seed, 'real_time_factor': 1.0, 'start_after_subscribers': 1,
            'start_after_sensor_subscribers': 2, 'start_timeout': SIM_START_TIMEOUT_S, 'wait_for_start': False,
        }, False)

    def check_crashes(self, now: float) -> None:
        """Long-lived processes that ended on their own: a crash, recorded, and started again."""
        with self.lock:
            running = [c for c in self.children if c.base != 'hsfm_sim' and not c.killed_by_soak]
        for child in running:
            code = child.process.poll()
            if code is None:
                continue
            child.killed_by_soak = True  # handled: not counted twice
            child.reader.join(timeout=5.0)
            self.exits.append(ProcessExit(child.name, code, killed_by_soak=False, expected_end=False))
            if self.counts[child.base] > MAX_STARTS:
                self.say(f'CRASH: {child.name} exited with code {code}; started {MAX_STARTS} times: not again')
                continue
            self.say(f'CRASH: {child.name} exited with code {code} at {now - self.start_s:.1f} s; starting it again')
            recorder = child.base == 'recorder'  # a new bag: the crashed one's directory exists
            self.spawn(child.base, self.recorder_command(self.counts['recorder']) if recorder else child.command)

    def faults(self, now: float, monitor_time_ns: int) -> None:
        elapsed, total = now - self.start_s, self.config.minutes * 60.0
        if self.predictor_times is None and self.config.predictor_kill_at >= 0 and elapsed >= (
                self.config.predictor_kill_at * total):
            victim = self.live('motion_predictor')
            if victim is not None:
                killed = time.monotonic()
                victim.kill()
                self.exits.append(ProcessExit(victim.name, victim.process.returncode, True, False))
                self.say(f'SIGKILL motion_predictor at {elapsed:.1f} s; starting it again')
                self.spawn('motion_predictor', victim.command)
                self.predictor_times = (killed, time.monotonic())
        if self.recorder_kill is None and self.config.recorder_kill_at >= 0 and elapsed >= (
                self.config.recorder_kill_at * total):
            victim = self.live('recorder')
            if victim is not None:
                killed, killed_ns = time.monotonic(), time.time_ns()
                victim.kill()
                self.exits.append(ProcessExit(victim.name, victim.process.returncode, True, False))
                self.say(f'SIGKILL recorder at {elapsed:.1f} s; a new recorder for the rest')
                bag = Path(victim.command[victim.command.index('-o') + 1])
                self.spawn('recorder', self.recorder_command(self.counts['recorder']))
                self.recorder_kill = (killed, killed_ns, bag)

    def live(self, base: str) -> Child | None:
        with self.lock:
            return next((c for c in reversed(self.children) if c.base == base and c.process.poll() is None), None)

    def run(self) -> SoakResult:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        config = self.config
        load_before = load_average()
        apply_discovery()
        rclpy.init()
        monitor = SoakMonitor(config.seed, config.injection_probability)
        executor = SingleThreadedExecutor()
        executor.add_node(monitor)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        sampler = threading.Thread(target=self.sampler, daemon=True)
        sampler.start()
        soak_started = time.monotonic()
        seed = config.seed
        try:
            for base, command in self.node_commands(seed).items():
                self.spawn(base, command)
            self.spawn('recorder', self.recorder_command(0))
            self.await_ready()
            self.start_s = time.monotonic()
            end = self.start_s + config.minutes * 60.0
            self.say(f'every node ready after {self.start_s - soak_started:.1f} s; soaking {config.minutes:g} min')
            episode = 0
            while time.monotonic() < end:
                scenario = generate_scenario(seed)
                if problem := monitor.set_episode(episode, tuple(scenario.robot_start), tuple(scenario.robot_goal)):
                    self.say(f'episode {episode}: {problem}')
                sim = self.spawn('hsfm_sim', self.sim_command(seed))
                while sim.process.poll() is None and time.monotonic() < end:
                    now = time.monotonic()
                    self.check_crashes(now)
                    self.faults(now, time.time_ns())
                    self.done.wait(0.2)
                if sim.process.poll() is None:
                    sim.stop()
                sim.reader.join(timeout=5.0)
                self.finish_episode(sim, seed, episode, monitor)
                seed, episode = seed + 1, episode + 1
            self.check_crashes(time.monotonic())
        finally:
            wall_s = time.monotonic() - (self.start_s if math.isfinite(self.start_s) else soak_started)
            self.stop_all()
            self.done.set()
            sampler.join(timeout=5.0)
            executor.shutdown(timeout_sec=2.0)
            monitor.destroy_node()
            rclpy.try_shutdown()
        return self.result(monitor, wall_s, load_before)

    def await_ready(self) -> None:
        deadline = time.monotonic() + self.config.ready_timeout_s
        with self.lock:
            waiting = list(self.children)
        for child in waiting:
            while not child.ready.wait(0.2):
                if child.process.poll() is not None:
                    raise RuntimeError(f'{child.name} exited with code {child.process.returncode} before it was '
                                       f'ready; see {child.log}')
                if time.monotonic() > deadline:
                    raise RuntimeError(f'{child.name} not ready within {self.config.ready_timeout_s:g} s; '
                                       f'see {child.log}')

    def finish_episode(self, sim: Child, seed: int, episode: int, monitor: SoakMonitor) -> None:
        code = sim.process.returncode
        with monitor.lock:
            trace = monitor.seen.episodes.get(episode)
        sim_time, outcome = sim.episode_end or (float('nan'), 'stopped' if sim.killed_by_soak else 'unknown')
        first, last = (trace.first_clock, trace.last_clock) if trace else (None, None)
        wall = (last[0] - first[0]) if first and last else float('nan')
        simulated = (last[1] - first[1]) * 1e-9 if first and last else float('nan')
        minimum = trace.min_distance_m if trace else float('inf')
        collision, _ = proximity(minimum, ClosedLoopConfig())
        self.episodes.append(Episode(seed, outcome, simulated, wall, minimum, collision))
        self.exits.append(ProcessExit(sim.name, code, sim.killed_by_soak, sim.episode_end is not None))
        self.say(f'episode {episode} (seed {seed}): {outcome} at {sim_time:.1f} s sim, min distance '
                 f'{minimum:.2f} m, exit {code}')

    def stop_all(self) -> None:
        """Producers first, the recorders last; codes other than 0 are crashes."""
        with self.lock:
            running = [c for c in self.children if c.process.poll() is None]
        order = {'hsfm_sim': 0, 'mpc_planner': 1, 'motion_predictor': 2, 'dynamic_slam': 3, 'recorder': 4}
        for child in sorted(running, key=lambda c: order.get(c.base, 5)):
            code = child.stop()
            self.exits.append(ProcessExit(child.name, code, killed_by_soak=code == 0, expected_end=False))
            if code != 0:
                self.say(f'{child.name} ended with code {code} when stopped')

    def result(self, monitor: SoakMonitor, wall_s: float, load_before: str) -> SoakResult:
        with monitor.lock:
            seen = monitor.seen
            status, predictions, truth = list(seen.status), list(seen.predictions), list(seen.truth)
            injected = {kind.name: count for kind, count in monitor.schedule.injected.items()}
            sweeps = monitor.schedule.sweeps
        outage, window = self.outage(status, predictions)
        outside = [t for t in status if not (window[0] <= t.wall_s < window[1])]
        recorder = None
        if self.recorder_kill is not None:
            killed, killed_ns, bag = self.recorder_kill
            recorder = recorder_check(bag, killed - self.start_s, killed_ns, truth)
        warnings: Counter[str] = Counter()
        for child in self.children:
            warnings[child.base] += child.warnings
        simulated = sum(e.sim_time_s for e in self.episodes if math.isfinite(e.sim_time_s) and math.isfinite(e.wall_s))
        wall = sum(e.wall_s for e in self.episodes if math.isfinite(e.sim_time_s) and math.isfinite(e.wall_s))
        seeds = (self.config.seed, self.config.seed + max(len(self.episodes) - 1, 0))
        return SoakResult(
            minutes=self.config.minutes, wall_s=wall_s, seeds=seeds, episodes=self.episodes, exits=self.exits,
            memory=self.memory(), real_time_factor=simulated / wall if wall > 0 else math.nan,
            planner=planner_view(outside), predictor=outage, recorder=recorder, injected=injected, sweeps=sweeps,
            warnings=dict(warnings), machine=machine(), load={'before': load_before, 'after': load_average()},
            warm_up_s=self.config.warm_up_s,
        )

    def outage(self, status: list[StatusTick], predictions: list[float]) -> tuple[PredictorOutage | None,
                                                                                     tuple[float, float]]:
        """The predictor's outage as the planner saw it, and its window (monotonic s; empty without a kill)."""
        if self.predictor_times is None:
            return None, (math.inf, math.inf)
        killed, restarted = self.predictor_times
        resumed = next((t for t in predictions if t > restarted), math.nan)
        until = resumed if math.isfinite(resumed) else math.inf
        ticks = [t for t in status if killed <= t.wall_s < until]
        view = planner_view(ticks)
        return PredictorOutage(killed - self.start_s, restarted - self.start_s, resumed - restarted, view.ticks,
                               view.cvm_fallback_ticks, view.stopped_ticks), (killed, until)

    def memory(self) -> list[MemoryFigure]:
        figures = [memory_figure(c.name, c.rss, self.config.warm_up_s) for c in self.children if c.base != 'hsfm_sim']
        sims = [c for c in self.children if c.base == 'hsfm_sim' and c.rss]
        if sims:
            values = [rss for c in sims for _, rss in c.rss]
            mib = 1024.0**2
            figures.append(MemoryFigure(
                f'hsfm_sim ({len(sims)} episode processes)', float(np.mean([c.rss[-1][0] for c in sims])),
                len(values), math.nan, sims[-1].rss[-1][1] / mib, max(values) / mib))
        return figures


def stopped_for_forecasts(tick: StatusTick) -> bool:
    return tick.status == PlannerStatus.STOPPED and 'predictions' in tick.message


def planner_view(ticks: list[StatusTick]) -> PlannerView:
    """Freshness, CVM fallback and stops of these planner ticks."""
    ages = np.array([t.age_s for t in ticks if math.isfinite(t.age_s)])
    return PlannerView(
        ticks=len(ticks),
        fresh_share=sum(t.fresh for t in ticks) / len(ticks) if ticks else math.nan,
        age_p95_s=float(np.percentile(ages, 95)) if len(ages) else math.nan,
        cvm_fallback_ticks=sum(t.message.startswith('CVM fallback') for t in ticks),
        stopped_ticks=sum(stopped_for_forecasts(t) for t in ticks),
    )


def recorder_check(bag: Path, killed_at_s: float, killed_ns: int, truth: list[tuple[int, int]]) -> RecorderKill:
    """Repair the killed recorder's bag and look for every ground_truth received well before the kill."""
    from rosbags.highlevel import AnyReader

    from dynoslam_common.ros_time import from_stamp
    from dynoslam_tools.bag import BagError, check_bag, repair_bag

    try:
        repaired = repair_bag(bag)
        check_bag(bag)
        logged: dict[int, list[int]] = {}
        last_log = 0
        with AnyReader([bag]) as reader:
            for connection, log_ns, raw in reader.messages():
                last_log = max(last_log, log_ns)
                if connection.topic == '/ground_truth':
                    stamp = from_stamp(reader.deserialize(raw, connection.msgtype).header.stamp)
                    logged.setdefault(stamp, []).append(log_ns)
    except (BagError, OSError, ValueError, KeyError) as error:
        return RecorderKill(killed_at_s, 0, False, 0, 0, math.nan, f'{type(error).__name__}: {error}')
    first = min((t for times in logged.values() for t in times), default=None)
    if first is None:
        return RecorderKill(killed_at_s, repaired.messages, repaired.unclosed, 0, 0, math.nan, 'no ground_truth')
    tolerance = int(MATCH_TOLERANCE_S * 1e9)
    expected = [(received, stamp) for received, stamp in truth
                if first + tolerance <= received <= killed_ns - int(READABLE_BEFORE_KILL_S * 1e9)]
    missing = sum(
        not any(abs(log - received) <= tolerance for log in logged.get(stamp, ())) for received, stamp in expected
    )
    return RecorderKill(killed_at_s, repaired.messages, repaired.unclosed, len(expected), missing,
                        (killed_ns - last_log) * 1e-9)
