"""Scores of the real node graph from its bags, their summary, and the comparison with the in-process loop (ROS-free).

``dynoslam graph-eval`` records one bag per seeded episode of ``dynoslam launch`` and scores each here, from the
bag alone: outcome and distances from ``ground_truth`` (the same definitions as the in-process loop:
``closed_loop.proximity``), what the planner planned from from ``planner/status`` when the planner publishes it,
else from the bag's ``predictions`` stamps at the ``cmd_vel`` times (see :mod:`bag_episode` for what that
approximation misses). The goals of the graph against the in-process loop are ``GOALS``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from dynoslam_common import metrics
from dynoslam_experiments.bag_episode import FALLBACK, STOPPED, BagEpisode
from dynoslam_experiments.closed_loop import ClosedLoopConfig, ClosedLoopEpisode, ClosedLoopSummary, proximity

SUCCESS_GAP = 0.03
"""The graph's success rate may be at most 3 points below the in-process loop's (same seeds, model, perception)."""
MAX_FORECAST_AGE_P95_S = 0.150
"""[s] 95th percentile of the forecast age at the planner's ticks: 1.5 ticks of 0.1 s (one tick of pipeline delay
plus half a tick of jitter)."""
MIN_FRESH_SHARE = 0.99
"""Share of planner ticks that must have a fresh forecast (the others stop the robot or plan from stale data)."""
SAME_TIME_S = 0.05
"""[s] Times to goal closer than this are the same (half of the 0.1 s tick they are multiples of)."""
SIGN_TEST_LEVEL = 0.05
"""Two-sided level of the paired sign test below which the graph is later (or earlier) than in-process by system."""


class AgeSource(Enum):
    """Where an episode's forecast ages come from."""

    PLANNER_STATUS = 'planner/status'  # the planner's own account of each tick
    BAG_STAMPS = 'predictions stamps at cmd_vel'  # reconstructed from receive times at the recorder
    NONE = 'unavailable'  # no planner ticks in the bag


class Verdict(Enum):
    MET = 'met'
    NOT_MET = 'not met'
    UNAVAILABLE = 'unavailable'


@dataclass(frozen=True)
class EpisodeSpec:
    """What the bag does not say about its episode: the scenario's goal and the thresholds in effect."""

    seed: int
    goal: tuple[float, float]  # [m] the scenario's robot goal (frame map)
    goal_radius: float  # [m] the simulator's (the episode ends successfully inside it)
    fresh_bound: float  # [s] forecast age above which the planner treats forecasts as stale (without planner/status)
    closed_loop: ClosedLoopConfig = field(default_factory=ClosedLoopConfig)  # collision and near-miss distances


@dataclass(frozen=True)
class GraphEpisode:
    """One episode of the node graph, scored from its bag."""

    seed: int
    pedestrians: int  # in ground truth
    success: bool  # the true robot came within the goal radius
    collision: bool
    near_miss: bool
    min_distance: float  # [m] smallest true robot-pedestrian centre distance (inf without pedestrians)
    time_to_goal: float  # [s] first ground-truth time within the goal radius; NaN if never
    duration: float  # [s] simulated time of the last ground truth
    path_length: float  # [m] of the true robot
    perceived_goal_reached: bool | None  # slam/robot_pose came within the goal radius; None without it
    planner_ticks: int  # planner/status messages, else cmd_vel messages with a simulated time
    forecast_age_source: AgeSource
    forecast_ages: np.ndarray = field(repr=False)  # (planner_ticks,) [s] per tick, NaN without a forecast
    fresh: np.ndarray = field(repr=False)  # (planner_ticks,) bool: a fresh forecast at that tick
    first_fresh: float  # [s] time of the first tick with a fresh forecast (NaN if none): the graph's start-up
    fallbacks: int | None  # FALLBACK ticks; None without planner/status
    stops: int | None  # STOPPED ticks (no pose or no fresh forecast); None without planner/status
    solve_times: np.ndarray = field(repr=False)  # (K,) [s wall] MPC solves (planner/status only, else empty)
    cpu_s: dict[str, float] = field(default_factory=dict)  # node -> CPU time (user + system) [s]
    wall_s: float = math.nan  # [s] wall time of the launch
    exit_code: int = 0  # of the launch

    @property
    def stale_share(self) -> float:
        """Share of planner ticks without a fresh forecast (NaN without ticks)."""
        return float(1.0 - np.mean(self.fresh)) if len(self.fresh) else math.nan

    def as_row(self) -> dict[str, object]:
        """Flat JSON-ready numbers of the episode."""
        ages = self.forecast_ages[np.isfinite(self.forecast_ages)]
        return {
            'seed': self.seed, 'pedestrians': self.pedestrians, 'success': self.success, 'collision': self.collision,
            'near_miss': self.near_miss, 'min_distance': self.min_distance, 'time_to_goal': self.time_to_goal,
            'duration': self.duration, 'path_length': self.path_length,
            'perceived_goal_reached': self.perceived_goal_reached, 'planner_ticks': self.planner_ticks,
            'forecast_age_source': self.forecast_age_source.value,
            'forecast_age_median_ms': 1e3 * float(np.median(ages)) if len(ages) else math.nan,
            'forecast_age_p95_ms': 1e3 * float(np.percentile(ages, 95)) if len(ages) else math.nan,
            'stale_share': self.stale_share, 'first_fresh_s': self.first_fresh, 'fallbacks': self.fallbacks,
            'stops': self.stops,
            'cpu_s': dict(self.cpu_s), 'wall_s': self.wall_s, 'exit_code': self.exit_code,
        }


def _planner_view(bag: BagEpisode, fresh_bound: float) -> tuple[AgeSource, np.ndarray, np.ndarray, np.ndarray]:
    """(source, tick times [s], forecast age per tick [s], fresh per tick).

    Without planner/status a tick is a cmd_vel at the simulated time the recorder received it, and its forecast
    the newest one the recorder had received before that tick's clock (see bag_episode on receive times).
    """
    if bag.planner is not None and len(bag.planner.stamps):
        return AgeSource.PLANNER_STATUS, bag.planner.stamps, bag.planner.forecast_age, bag.planner.forecast_fresh
    ticks = bag.command_times[np.isfinite(bag.command_times)]
    if not len(ticks):
        return AgeSource.NONE, np.zeros(0), np.zeros(0), np.zeros(0, dtype=bool)
    received = np.array([f.received for f in bag.forecasts], dtype=float)
    stamps = np.array([f.stamp for f in bag.forecasts], dtype=float)
    ages = np.full(len(ticks), np.nan)
    for k, now in enumerate(ticks):
        # The planner ticks as the clock of `now` arrives; a forecast received after that clock (received == now)
        # came too late for this tick, even if it reached the recorder before the tick's cmd_vel did.
        known = stamps[received < now - 1e-9]
        if len(known):
            ages[k] = now - known.max()
    return AgeSource.BAG_STAMPS, ticks, ages, np.isfinite(ages) & (ages <= fresh_bound + 1e-9)


def score_episode(bag: BagEpisode, spec: EpisodeSpec) -> GraphEpisode:
    """The episode's outcome, distances and planner view, from the bag."""
    if not len(bag.truth_times):
        raise ValueError(f'{bag.path}: no ground_truth: not an episode of the simulator')
    robot = bag.robot_true[:, :2]
    goal_distance = np.hypot(*(robot - np.asarray(spec.goal)).T)
    inside = np.flatnonzero(goal_distance <= spec.goal_radius)
    distances = np.linalg.norm(bag.pedestrians_true - robot[:, None, :], axis=2)
    minimum = float(np.nanmin(distances)) if np.isfinite(distances).any() else math.inf
    collision, near_miss = proximity(minimum, spec.closed_loop)
    perceived = None
    if '/slam/robot_pose' in bag.topics:
        estimated = bag.robot_estimated[:, :2]
        perceived = bool(len(inside)) or bool(
            len(estimated) and (np.hypot(*(estimated - np.asarray(spec.goal)).T) < spec.goal_radius).any()
        )
    source, tick_times, ages, fresh = _planner_view(bag, spec.fresh_bound)
    planner = bag.planner if source is AgeSource.PLANNER_STATUS else None
    return GraphEpisode(
        seed=spec.seed,
        pedestrians=int(np.isfinite(bag.pedestrians_true[..., 0]).any(axis=0).sum()),
        success=bool(len(inside)),
        collision=collision,
        near_miss=near_miss,
        min_distance=minimum,
        time_to_goal=float(bag.truth_times[inside[0]]) if len(inside) else math.nan,
        duration=float(bag.truth_times[-1]),
        path_length=float(np.sum(np.linalg.norm(np.diff(robot, axis=0), axis=1))),
        perceived_goal_reached=perceived,
        planner_ticks=len(ages),
        forecast_age_source=source,
        forecast_ages=np.asarray(ages, dtype=float),
        fresh=np.asarray(fresh, dtype=bool),
        first_fresh=float(tick_times[np.argmax(fresh)]) if np.any(fresh) else math.nan,
        fallbacks=None if planner is None else int(np.sum(planner.status == FALLBACK)),
        stops=None if planner is None else int(np.sum(planner.status == STOPPED)),
        solve_times=np.zeros(0) if planner is None else planner.solve_time[np.isfinite(planner.solve_time)],
    )


def _interval(values: list[float]) -> dict[str, object]:
    mean, low, high = metrics.mean_confidence_interval(values)
    return {'mean': mean, 'ci95': [low, high]}


def _rate(values: list[float]) -> dict[str, object]:
    """A rate with the Wilson interval, as the in-process summary's rates (``metrics.rate_interval``)."""
    rate = metrics.rate_interval(values)
    return {'mean': rate.mean, 'ci95': [rate.low, rate.high]}


def in_process_row(summary: ClosedLoopSummary) -> dict[str, object]:
    """The in-process closed loop's summary in this module's row format (the keys of ``COMPARED``)."""
    row: dict[str, object] = {'episodes': summary.episodes}
    for key in ('success', 'collision', 'near_miss', 'perceived_goal_reached', 'time_to_goal', 'path_length',
                'fallbacks'):
        value = getattr(summary, key)
        row[key] = {'mean': value.mean, 'ci95': [value.low, value.high]}
    row['min_distance_median'], row['min_distance_worst'] = summary.min_distance_median, summary.min_distance_worst
    solve = summary.planner_solve_ms
    row['planner_solve_ms'] = (
        Verdict.UNAVAILABLE.value if solve is None else {'median': solve.median, 'p95': solve.p95, 'max': solve.max}
    )
    return row


def in_process_episode_row(episode: ClosedLoopEpisode) -> dict[str, object]:
    """One in-process episode for graph-eval's JSON: the keys ``paired_gap`` reads (seed, success, collision, time to
    goal, as ``GraphEpisode.as_row``) and the minimum distance and fallbacks beside them."""
    return {'seed': episode.seed, 'success': episode.success, 'collision': episode.collision,
            'min_distance': episode.min_distance, 'time_to_goal': episode.time_to_goal, 'fallbacks': episode.fallbacks}


def sign_test(later: int, earlier: int) -> float:
    """Two-sided exact sign test: the probability of a split at least this uneven if either way were as likely."""
    n, k = later + earlier, min(later, earlier)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


@dataclass(frozen=True)
class PairedGap:
    """The graph against the in-process loop seed by seed (the means compare different sets of successes).

    ``later`` / ``earlier`` / ``same``: seeds both loops reached, the graph later / earlier / within
    ``SAME_TIME_S``; ``sign_p``: the sign test of later against earlier; ``systematic``: below ``SIGN_TEST_LEVEL``.
    """

    seeds: int  # in both runs
    success_only_graph: list[int]
    success_only_in_process: list[int]
    collision_only_graph: list[int]
    collision_only_in_process: list[int]
    later: int
    earlier: int
    same: int
    time_to_goal_median: float  # [s] graph minus in-process over the seeds both reached (NaN if none)
    time_to_goal_mean: float  # [s]
    sign_p: float

    @property
    def systematic(self) -> bool:
        return self.sign_p < SIGN_TEST_LEVEL

    def describe(self) -> list[str]:
        """Markdown lines: the seeds whose outcome differs, then the times to goal."""
        def listed(seeds: list[int]) -> str:
            return ', '.join(str(s) for s in seeds) or 'none'

        both = self.later + self.earlier + self.same
        verdict = 'a systematic gap' if self.systematic else 'no systematic gap'
        return [
            f'- seeds in both runs: {self.seeds}',
            f'- success only in the graph: {listed(self.success_only_graph)}; only in-process: '
            f'{listed(self.success_only_in_process)}',
            f'- collision only in the graph: {listed(self.collision_only_graph)}; only in-process: '
            f'{listed(self.collision_only_in_process)}',
            f'- time to goal over the {both} seeds both reached, graph minus in-process: median '
            f'{_signed(self.time_to_goal_median)} s, mean {_signed(self.time_to_goal_mean)} s; the graph later on '
            f'{self.later}, earlier on {self.earlier}, the same (within {SAME_TIME_S} s) on {self.same}',
            f'- sign test of later against earlier: p = {self.sign_p:.3g}: {verdict} '
            f'(at {SIGN_TEST_LEVEL:g}, two-sided)',
        ]


def _signed(value: float) -> str:
    """+0.00 for a difference that rounds to zero (not -0.00 for -2e-16)."""
    return f'{round(value, 2) + 0.0:+.2f}'


def paired_gap(graph: list[dict[str, object]], in_process: list[dict[str, object]]) -> PairedGap:
    """Pair the episode rows (``GraphEpisode.as_row``, ``in_process_episode_row``) by seed."""
    theirs = {int(row['seed']): row for row in in_process}
    pairs = [(row, theirs[int(row['seed'])]) for row in graph if int(row['seed']) in theirs]

    def only(key: str, side: int) -> list[int]:  # side 0: the graph, 1: in-process
        return [int(pair[0]['seed']) for pair in pairs if bool(pair[side][key]) and not bool(pair[1 - side][key])]

    differences = np.array([float(a['time_to_goal']) - float(b['time_to_goal']) for a, b in pairs
                            if a['success'] and b['success']])
    later, earlier = int(np.sum(differences > SAME_TIME_S)), int(np.sum(differences < -SAME_TIME_S))
    return PairedGap(
        seeds=len(pairs),
        success_only_graph=only('success', 0), success_only_in_process=only('success', 1),
        collision_only_graph=only('collision', 0), collision_only_in_process=only('collision', 1),
        later=later, earlier=earlier, same=len(differences) - later - earlier,
        time_to_goal_median=float(np.median(differences)) if len(differences) else math.nan,
        time_to_goal_mean=float(np.mean(differences)) if len(differences) else math.nan,
        sign_p=sign_test(later, earlier),
    )


def _spread(values: np.ndarray, scale: float = 1.0) -> dict[str, float] | str:
    finite = np.asarray(values, dtype=float)[np.isfinite(values)] * scale
    if not len(finite):
        return Verdict.UNAVAILABLE.value
    return {'median': float(np.median(finite)), 'p95': float(np.percentile(finite, 95)), 'max': float(finite.max())}


def summarize(episodes: list[GraphEpisode]) -> dict[str, object]:
    """Rates and times with 95 % intervals (as closed_loop.summarize), pooled planner-tick statistics, CPU per node.

    Unavailable quantities (no planner/status, no slam/robot_pose in the bags) are the string 'unavailable'.
    """
    if not episodes:
        raise ValueError('no episodes to summarize')
    summary: dict[str, object] = {'episodes': len(episodes), 'seeds': [episodes[0].seed, episodes[-1].seed]}
    for key in ('success', 'collision', 'near_miss'):
        summary[key] = _rate([float(getattr(e, key)) for e in episodes])
    for key in ('time_to_goal', 'path_length', 'stale_share'):
        summary[key] = _interval([float(getattr(e, key)) for e in episodes])
    perceived = [e.perceived_goal_reached for e in episodes]
    summary['perceived_goal_reached'] = (
        Verdict.UNAVAILABLE.value if None in perceived else _rate([float(p) for p in perceived])
    )
    fallbacks = [e.fallbacks for e in episodes]
    summary['fallbacks'] = Verdict.UNAVAILABLE.value if None in fallbacks else _interval([float(f) for f in fallbacks])
    stops = [e.stops for e in episodes]
    summary['stops'] = Verdict.UNAVAILABLE.value if None in stops else _interval([float(s) for s in stops])
    minimum = np.array([e.min_distance for e in episodes])
    finite = minimum[np.isfinite(minimum)]
    summary['min_distance_median'] = float(np.median(finite)) if len(finite) else math.nan
    summary['min_distance_worst'] = float(finite.min()) if len(finite) else math.nan
    summary['failed_seeds'] = [e.seed for e in episodes if not e.success]
    summary['collision_seeds'] = [e.seed for e in episodes if e.collision]
    sources = sorted({e.forecast_age_source.value for e in episodes})
    summary['forecast_age_source'] = ', '.join(sources)
    summary['forecast_age_ms'] = _spread(np.concatenate([e.forecast_ages for e in episodes]), 1e3)
    fresh = np.concatenate([e.fresh for e in episodes])
    summary['planner_ticks'] = len(fresh)
    summary['fresh_share'] = float(np.mean(fresh)) if len(fresh) else math.nan
    steady = np.concatenate([e.fresh[np.argmax(e.fresh):] for e in episodes if e.fresh.any()] or [np.zeros(0)])
    summary['fresh_share_after_start'] = float(np.mean(steady)) if len(steady) else math.nan
    summary['first_fresh_s'] = _interval([e.first_fresh for e in episodes])
    summary['planner_solve_ms'] = _spread(np.concatenate([e.solve_times for e in episodes]), 1e3)
    nodes = sorted({node for e in episodes for node in e.cpu_s})
    summary['cpu_s'] = {node: _interval([e.cpu_s.get(node, math.nan) for e in episodes]) for node in nodes}
    summary['wall_s'] = _interval([e.wall_s for e in episodes])
    return summary


@dataclass(frozen=True)
class GoalCheck:
    """One goal of the graph: its value, the bound it is held to, and the verdict."""

    name: str
    value: float  # the graph's figure
    bound: float  # what it must reach (>=) or stay within (<=)
    at_least: bool  # True: value >= bound; False: value <= bound
    verdict: Verdict

    def describe(self) -> str:
        relation = '>=' if self.at_least else '<='
        return f'{self.name}: {self.value:.4g} {relation} {self.bound:.4g}: {self.verdict.value}'


def _check(name: str, value: float, bound: float, at_least: bool) -> GoalCheck:
    if not (math.isfinite(value) and math.isfinite(bound)):
        return GoalCheck(name, value, bound, at_least, Verdict.UNAVAILABLE)
    met = value >= bound - 1e-12 if at_least else value <= bound + 1e-12
    return GoalCheck(name, value, bound, at_least, Verdict.MET if met else Verdict.NOT_MET)


def _mean(summary: dict[str, object] | None, key: str) -> float:
    entry = (summary or {}).get(key)
    return float(entry['mean']) if isinstance(entry, dict) and 'mean' in entry else math.nan


def goals(graph: dict[str, object], in_process: dict[str, object] | None) -> list[GoalCheck]:
    """The graph's goals; the comparisons with the in-process loop are unavailable without its summary."""
    ages = graph.get('forecast_age_ms')
    age_p95_s = ages['p95'] * 1e-3 if isinstance(ages, dict) else math.nan
    episodes = int(graph['episodes'])
    return [
        _check('success rate (graph >= in-process - 3 points)', _mean(graph, 'success'),
               _mean(in_process, 'success') - SUCCESS_GAP, True),
        _check('collisions (graph <= in-process, episodes)', round(_mean(graph, 'collision') * episodes),
               round(_mean(in_process, 'collision') * episodes) if in_process else math.nan, False),
        _check('forecast age p95 at the planner [s]', age_p95_s, MAX_FORECAST_AGE_P95_S, False),
        _check('share of planner ticks with a fresh forecast', float(graph['fresh_share']), MIN_FRESH_SHARE, True),
    ]


def _cell(value: object, scale: float = 1.0, digits: int = 3) -> str:
    """A table cell: mean [interval], median / p95, a number, or the text."""
    if isinstance(value, dict) and 'mean' in value:
        low, high = value['ci95']
        return f'{value["mean"] * scale:.{digits}f} [{low * scale:.{digits}f}, {high * scale:.{digits}f}]'
    if isinstance(value, dict) and 'median' in value:
        return f'median {value["median"]:.1f}, p95 {value["p95"]:.1f}, max {value["max"]:.1f}'
    if isinstance(value, float | int) and not isinstance(value, bool):
        return f'{value * scale:.{digits}f}'
    return '-' if value is None else str(value)


COMPARED = (
    ('success', 'success rate'), ('collision', 'collision rate'), ('near_miss', 'near-miss rate'),
    ('perceived_goal_reached', 'perceived goal reached'), ('time_to_goal', 'time to goal [s]'),
    ('path_length', 'path length [m]'), ('min_distance_median', 'min distance, median [m]'),
    ('min_distance_worst', 'min distance, worst [m]'), ('fallbacks', 'planner fallbacks per episode'),
    ('planner_solve_ms', 'MPC solve [ms]'),
)
GRAPH_ONLY = (
    ('forecast_age_ms', 'forecast age at the planner [ms]'), ('fresh_share', 'ticks with a fresh forecast'),
    ('first_fresh_s', 'first tick with a fresh forecast [s]'),
    ('fresh_share_after_start', 'ticks with a fresh forecast from that tick on'),
    ('stale_share', 'stale-tick share per episode'), ('stops', 'planner stops per episode'),
    ('wall_s', 'wall time per episode [s]'),
)


def comparison_table(graph: dict[str, object], in_process: dict[str, object] | None) -> str:
    """Markdown: graph | in-process | gap (graph - in-process) per shared metric, then the graph's own figures."""
    rows = ['| metric | graph (mean [95 % interval]) | in-process | gap |', '|---|---|---|---|']
    for key, label in COMPARED:
        ours, theirs = graph.get(key), (in_process or {}).get(key)
        gap = _gap(ours, theirs)
        rows.append(f'| {label} | {_cell(ours)} | {_cell(theirs) if in_process else "not run"} | {gap} |')
    for key, label in GRAPH_ONLY:
        rows.append(f'| {label} | {_cell(graph.get(key))} | - | |')
    for node, value in dict(graph.get('cpu_s', {})).items():
        rows.append(f'| CPU time of {node} [s] | {_cell(value, digits=2)} | - | |')
    rows.append(f'| forecast age from | {graph.get("forecast_age_source")} | | |')
    return '\n'.join(rows)


def _gap(ours: object, theirs: object) -> str:
    def number(value: object) -> float:
        if isinstance(value, dict):
            return float(value.get('mean', value.get('median', math.nan)))
        return float(value) if isinstance(value, float | int) and not isinstance(value, bool) else math.nan

    gap = number(ours) - number(theirs)
    return f'{gap:+.3f}' if math.isfinite(gap) else ''
