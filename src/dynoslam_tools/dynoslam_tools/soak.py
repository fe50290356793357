"""``dynoslam soak``, the ROS-free part: what is injected when, what is measured, the goals and the page.

A soak runs the real node graph at real time for a long while (:mod:`dynoslam_tools.soak_run` starts and
watches the processes, :mod:`dynoslam_tools.soak_node` injects and listens) and asks three questions with
numbers: does anything crash, does any node's memory keep growing, and does a recorder killed with SIGKILL
leave a bag that holds everything it received up to its last checkpoint. The answers are computed here, from
the measured figures, so that the verdict logic is tested on numbers without a graph.

Memory growth of a process: the mean of its first ``GROWTH_SAMPLES`` resident-set samples after the warm-up
(the first minute: imports, the model, the NLP, DDS buffers filling) against the mean of its last ones, so one
sample taken during a garbage collection or a burst does not decide the verdict.
"""

from __future__ import annotations

import enum
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from dynoslam_experiments.graph_scoring import GoalCheck, Verdict

INJECTION_PROBABILITY = 0.01  # of a sweep (a /clock tick) to be followed by one bad message
STREAM_INJECTION = 7301  # the named RNG stream of the injector: [seed, STREAM_INJECTION]
MAX_MEMORY_GROWTH = 0.10  # after the first minute, per node
WARM_UP_S = 60.0  # [s wall] after a process start before its memory baseline
GROWTH_SAMPLES = 3  # samples averaged at each end of the growth
MAX_CRASHES = 0
MAX_UNREADABLE = 0  # messages received before (kill - READABLE_BEFORE_KILL_S) missing from the repaired bag
READABLE_BEFORE_KILL_S = 1.0  # [s] the recorder checkpoints every 0.5 s: everything older must be in the bag
MAX_FORECAST_RESUME_S = 60.0  # [s wall] from the predictor's restart to its first forecast (cold start ~10 s)
MAX_STOPPED_TICKS_IN_OUTAGE = 0  # planner ticks stopped for want of forecasts while the predictor is down


class BadMessage(enum.Enum):
    """The kinds of hostile message the soak publishes on the real topics, in turn."""

    NAN_RANGES = 'detections with NaN ranges and infinite bearings'
    NEGATIVE_RANGES = 'detections with negative ranges'
    OVERSIZED = 'a sweep of 5000 detections'
    ZERO_STAMP = 'detections stamped 0'
    BACKWARD_STAMP = 'detections stamped 5 s in the past'
    FORWARD_STAMP = 'detections stamped 1000 s in the future'
    UNKNOWN_IDS = 'detections of ids no pedestrian has'
    EMPTY_DETECTIONS = 'an empty detections message (no stamp, no detections)'
    EMPTY_ODOMETRY = 'an empty odometry message (no stamp, zero covariance)'
    NAN_ODOMETRY = 'odometry with a NaN twist'


OVERSIZED_DETECTIONS = 5000
BACKWARD_S = 5.0
FORWARD_S = 1000.0


@dataclass
class InjectionSchedule:
    """On each sweep, with ``probability``, the next kind of bad message (the kinds in turn, so all appear)."""

    seed: int
    probability: float = INJECTION_PROBABILITY
    injected: Counter = field(default_factory=Counter)  # BadMessage -> count
    sweeps: int = 0

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng([self.seed, STREAM_INJECTION])
        self.kinds = list(BadMessage)

    def on_sweep(self) -> BadMessage | None:
        """The bad message to publish after this sweep, if any."""
        self.sweeps += 1
        if self.rng.random() >= self.probability:
            return None
        kind = self.kinds[sum(self.injected.values()) % len(self.kinds)]
        self.injected[kind] += 1
        return kind


@dataclass(frozen=True)
class MemoryFigure:
    """The resident set of one process over its life (sampled from /proc)."""

    process: str  # its name; a restarted one is 'name#2'
    lifetime_s: float  # [s wall] from its start to its last sample
    samples: int
    baseline_mb: float  # mean of the first GROWTH_SAMPLES after the warm-up [MiB]; NaN if it did not live that long
    final_mb: float  # mean of its last GROWTH_SAMPLES [MiB]
    max_mb: float

    @property
    def growth(self) -> float:
        """Relative growth after the warm-up; NaN if unavailable."""
        if not (math.isfinite(self.baseline_mb) and self.baseline_mb > 0):
            return math.nan
        return self.final_mb / self.baseline_mb - 1.0


def memory_figure(process: str, samples: Sequence[tuple[float, int]], warm_up_s: float = WARM_UP_S) -> MemoryFigure:
    """From ``(seconds since the process start, RSS bytes)`` samples in time order.

    The baseline needs ``GROWTH_SAMPLES`` samples after the warm-up and as many more after them for the final
    mean, else growth is unavailable (a process that lived too short to say).
    """
    mib = 1024.0**2
    if not samples:
        return MemoryFigure(process, 0.0, 0, math.nan, math.nan, math.nan)
    values = np.array([rss for _, rss in samples], dtype=float) / mib
    after = np.array([rss for t, rss in samples if t >= warm_up_s], dtype=float) / mib
    enough = len(after) >= 2 * GROWTH_SAMPLES
    baseline = float(after[:GROWTH_SAMPLES].mean()) if enough else math.nan
    final = float(values[-GROWTH_SAMPLES:].mean())
    return MemoryFigure(process, float(samples[-1][0]), len(samples), baseline, final, float(values.max()))


@dataclass(frozen=True)
class ProcessExit:
    """A process that ended; ``crash`` unless the soak killed or stopped it and it ended cleanly."""

    process: str
    code: int | None  # exit code (negative: the signal), None if still running at the end
    killed_by_soak: bool  # the soak's SIGKILL (predictor, recorder kill) or its stop at the end
    expected_end: bool  # the simulator at its episode's end

    @property
    def crash(self) -> bool:
        if self.killed_by_soak:
            return False
        return not (self.expected_end and self.code == 0)


@dataclass(frozen=True)
class Episode:
    """One simulator run."""

    seed: int
    outcome: str  # goal_reached | timeout | diverged | stopped (the soak's end) | unknown
    sim_time_s: float  # [s] simulated, from its first to its last clock tick
    wall_s: float  # [s wall] between the simulator's publications of those two ticks
    min_distance_m: float  # [m] smallest robot-pedestrian centre distance (ground truth); inf without pedestrians
    collision: bool


@dataclass(frozen=True)
class PredictorOutage:
    """The predictor's kill and restart, seen from the planner."""

    killed_at_s: float  # [s wall] since the soak's start
    restarted_at_s: float
    resumed_after_s: float  # [s wall] from the restart to its first forecast on /predictions; NaN: never
    planner_ticks: int  # planner/status ticks from the kill to the first new forecast
    cvm_fallback_ticks: int  # of them, planned on the CVM fallback
    stopped_ticks: int  # of them, stopped for want of forecasts


@dataclass(frozen=True)
class RecorderKill:
    """The recorder's SIGKILL and what its bag held after ``dynoslam bag repair``."""

    killed_at_s: float  # [s wall] since the soak's start
    bag_messages: int  # readable after the repair
    was_unclosed: bool  # the MCAP had no footer (killed, as expected)
    expected: int  # ground_truth messages the soak received before kill - READABLE_BEFORE_KILL_S (recorder up)
    missing: int  # of them not in the repaired bag
    last_message_before_kill_s: float  # [s wall] kill time minus the bag's last log time (long between episodes)
    error: str = ''  # why the bag could not be read or repaired, if so


@dataclass(frozen=True)
class PlannerView:
    """Forecast freshness at the planner (planner/status) outside the predictor outage."""

    ticks: int
    fresh_share: float  # ticks with a forecast younger than the planner's bound
    age_p95_s: float  # [s] of the forecasts used
    cvm_fallback_ticks: int
    stopped_ticks: int


@dataclass(frozen=True)
class SoakResult:
    """Everything a soak measured."""

    minutes: float  # asked for
    wall_s: float  # [s] the soak's run time
    seeds: tuple[int, int]  # first and last episode seed
    episodes: list[Episode]
    exits: list[ProcessExit]
    memory: list[MemoryFigure]
    real_time_factor: float  # simulated / wall seconds inside episodes
    planner: PlannerView
    predictor: PredictorOutage | None
    recorder: RecorderKill | None
    injected: dict[str, int]  # BadMessage name -> count
    sweeps: int  # /clock ticks the injector saw
    warnings: dict[str, int]  # process -> warning lines in its log
    machine: dict[str, Any]
    load: dict[str, str]  # 'before', 'after': /proc/loadavg
    warm_up_s: float = WARM_UP_S

    @property
    def crashes(self) -> list[ProcessExit]:
        return [e for e in self.exits if e.crash]

    def episode_counts(self) -> dict[str, int]:
        outcomes = Counter(e.outcome for e in self.episodes)
        return {
            'run': len(self.episodes), 'goal_reached': outcomes['goal_reached'], 'timeout': outcomes['timeout'],
            'diverged': outcomes['diverged'], 'collisions': sum(e.collision for e in self.episodes),
        }

    def to_json(self) -> dict[str, Any]:
        stored = asdict(self)
        stored['memory'] = [{**asdict(m), 'growth': m.growth} for m in self.memory]
        stored['crashes'] = [e.process for e in self.crashes]
        stored['episode_counts'] = self.episode_counts()
        return stored


def check(name: str, value: float, bound: float, at_least: bool = False) -> GoalCheck:
    """A goal with its verdict (unavailable when either number is not finite)."""
    if not (math.isfinite(value) and math.isfinite(bound)):
        return GoalCheck(name, value, bound, at_least, Verdict.UNAVAILABLE)
    met = value >= bound - 1e-12 if at_least else value <= bound + 1e-12
    return GoalCheck(name, value, bound, at_least, Verdict.MET if met else Verdict.NOT_MET)


def goals(result: SoakResult) -> list[GoalCheck]:
    """Zero crashes; memory growth after the warm-up per long-lived node; the killed recorder's bag readable;
    forecasts back after the predictor's restart, the planner not stopped for want of them meanwhile."""
    checks = [check('crashes (processes that ended without the soak ending them)', len(result.crashes), MAX_CRASHES)]
    for figure in result.memory:
        if figure.process.startswith('hsfm_sim'):
            continue  # one process per episode: nothing lives long enough to grow
        checks.append(check(f'memory growth of {figure.process} after {result.warm_up_s:g} s [fraction]',
                            figure.growth, MAX_MEMORY_GROWTH))
    recorder = result.recorder
    if recorder is not None:
        checks.append(check(
            f'ground_truth messages received >= {READABLE_BEFORE_KILL_S:g} s before the recorder kill, missing '
            'from its repaired bag', recorder.missing if not recorder.error and recorder.expected else math.nan,
            MAX_UNREADABLE))
    outage = result.predictor
    if outage is not None:
        checks.append(check('forecasts back after the predictor restart [s]', outage.resumed_after_s,
                            MAX_FORECAST_RESUME_S))
        checks.append(check('planner ticks stopped for want of forecasts while the predictor was down',
                            outage.stopped_ticks, MAX_STOPPED_TICKS_IN_OUTAGE))
    return checks


def _cell(value: object) -> str:
    if isinstance(value, float):
        return f'{value:.4g}' if math.isfinite(value) else '-'
    return str(value)


def render_page(result: SoakResult, checks: Sequence[GoalCheck], command: str, written: str) -> str:
    """The Markdown page of a soak."""
    counts = result.episode_counts()
    rows = {
        'minutes asked / wall time': f'{result.minutes:g} min / {result.wall_s / 60:.1f} min',
        'load average before / after (1, 5, 15 min)': f'{result.load.get("before")} / {result.load.get("after")}',
        **{k: v for k, v in result.machine.items()},
        'episodes (seeds)': f'{counts["run"]} ({result.seeds[0]}..{result.seeds[1]})',
        'reached goal / timeout / diverged / collisions': (
            f'{counts["goal_reached"]} / {counts["timeout"]} / {counts["diverged"]} / {counts["collisions"]}'),
        'real-time factor (simulated / wall s in episodes)': _cell(result.real_time_factor),
        'sweeps / bad messages injected': f'{result.sweeps} / {sum(result.injected.values())}',
        'planner ticks (outside the outage)': result.planner.ticks,
        'forecast fresh at the planner': f'{result.planner.fresh_share:.2%}' if math.isfinite(
            result.planner.fresh_share) else '-',
        'forecast age p95 at the planner [s]': _cell(result.planner.age_p95_s),
        'planner ticks on CVM fallback / stopped (outside the outage)': (
            f'{result.planner.cvm_fallback_ticks} / {result.planner.stopped_ticks}'),
        'crashes': ', '.join(e.process for e in result.crashes) or 'none',
    }
    settings = '\n'.join(f'| {k} | {v} |' for k, v in rows.items())
    verdicts = '\n'.join(f'- {c.describe()}' for c in checks)
    memory = '\n'.join(
        f'| {m.process} | {m.lifetime_s:.0f} | {m.samples} | {_cell(m.baseline_mb)} | {_cell(m.final_mb)} | '
        f'{_cell(m.max_mb)} | {_cell(100 * m.growth)} |' for m in result.memory
    )
    injected = '\n'.join(f'| {BadMessage[k].value} | {v} |' for k, v in sorted(result.injected.items()))
    warnings = '\n'.join(f'| {k} | {v} |' for k, v in sorted(result.warnings.items()))
    exits = '\n'.join(
        f'| {e.process} | {e.code} | {"yes" if e.killed_by_soak else "no"} | {"yes" if e.crash else "no"} |'
        for e in result.exits if not (e.expected_end and e.code == 0)
    )
    sections = [
        f'# Soak: the node graph at real time for {result.minutes:g} minutes\n\n'
        f'Written by `{command}` on {written}; do not edit by hand. Timing figures depend on the machine and '
        'its load (stated below).\n\n| figure | value |\n|---|---|\n' + settings,
        '## Goals\n\n' + verdicts,
        '## Memory (resident set, sampled from /proc)\n\n| process | lived [s] | samples | after warm-up [MiB] | '
        'final [MiB] | max [MiB] | growth [%] |\n|---|---|---|---|---|---|---|\n' + memory,
    ]
    if result.predictor is not None:
        o = result.predictor
        sections.append(
            '## Predictor kill (SIGKILL, restarted at once)\n\n| figure | value |\n|---|---|\n'
            f'| killed at [s] | {o.killed_at_s:.1f} |\n| restarted at [s] | {o.restarted_at_s:.1f} |\n'
            f'| first forecast after the restart [s] | {_cell(o.resumed_after_s)} |\n'
            f'| planner ticks until then | {o.planner_ticks} |\n| of them on CVM fallback | {o.cvm_fallback_ticks} |\n'
            f'| of them stopped for want of forecasts | {o.stopped_ticks} |')
    if result.recorder is not None:
        r = result.recorder
        sections.append(
            '## Recorder kill (SIGKILL, then `dynoslam bag repair`; a new recorder for the rest)\n\n'
            '| figure | value |\n|---|---|\n'
            f'| killed at [s] | {r.killed_at_s:.1f} |\n| bag unclosed (no footer) | {r.was_unclosed} |\n'
            f'| messages readable after the repair | {r.bag_messages} |\n'
            f'| ground_truth received >= {READABLE_BEFORE_KILL_S:g} s before the kill | {r.expected} |\n'
            f'| of them missing from the bag | {r.missing} |\n'
            f'| last message in the bag before the kill [s] | {_cell(r.last_message_before_kill_s)} |'
            + (f'\n| error | {r.error} |' if r.error else ''))
    sections.append('## Bad messages injected\n\n| kind | count |\n|---|---|\n' + (injected or '| none | 0 |'))
    sections.append('## Warnings logged\n\n| process | warning lines |\n|---|---|\n' + (warnings or '| none | 0 |'))
    sections.append('## Process ends other than episode ends\n\n| process | code | ended by the soak | crash |\n'
                    '|---|---|---|---|\n' + (exits or '| none | | | |'))
    return '\n\n'.join(sections) + '\n'
