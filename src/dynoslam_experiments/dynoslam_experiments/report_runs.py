"""The experiments behind ``dynoslam report``, their typed results and how they are stored (results.json).

Every section runs the same code as its command (``runs.run_backend``, ``runs.run_closed_loop``, ``ethucy``,
the benches); ``ReportResults`` holds what the page needs. ``save_results`` / ``load_results`` write and rebuild
it (``dynoslam_common.records``); the per-forecast squared Mahalanobis distances of the calibration figure are
kept in memory only (they run to tens of MB over the test split).
"""

from __future__ import annotations

import enum
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from dynoslam_common.metrics import Percentiles
from dynoslam_common.parallel import LOCAL, EngineConfig
from dynoslam_common.records import NOT_STORED, from_json, to_json
from dynoslam_common.seeds import HELD_OUT_FIRST_SEED
from dynoslam_experiments.calibration_report import CalibrationRun
from dynoslam_experiments.report_references import Method
from dynoslam_experiments.run_results import BackendRun, ClosedLoopRun
from dynoslam_experiments.runs import (
    DEGRADED_SENSING,
    BackendExperiment,
    ClosedLoopExperiment,
    Machine,
    run_backend,
    run_closed_loop,
)
from dynoslam_experiments.slam_evaluation import HORIZONS, BackendSummary, EpisodeMetrics, Horizon
from dynoslam_experiments.speed_probe import MachineSpeed
from dynoslam_experiments.speed_probe import measure as measure_speed
from dynoslam_predictor.ethucy import EthUcyResult
from dynoslam_sim.scenario import Reaction, ScenarioFamily


class Section(enum.StrEnum):
    """A part of the report (``--sections``)."""

    TABLE1 = 'table1'
    DEGRADED = 'degraded'
    CLOSED_LOOP = 'closed_loop'
    ETHUCY = 'ethucy'
    COST = 'cost'
    FIGURES = 'figures'


SECTIONS = tuple(Section)
TABLE_METHODS = tuple(Method)
ETHUCY_MODELS = (Method.CVM, Method.MLP, Method.GAT, Method.GAT_STOCHASTIC, Method.GAT_FLOW)
COST_CROWDS = (5, 15, 30)


class ClosedLoopVariant(enum.StrEnum):
    """A forecaster of the closed-loop table."""

    NONE = 'none'
    CVM = 'cvm'
    GAT = 'gat'
    GAT_STOCHASTIC_MEAN_ONLY = 'gat_stochastic_mean_only'
    GAT_STOCHASTIC = 'gat_stochastic'
    GAT_FLOW = 'gat_flow'

    @property
    def predictor(self) -> Method:
        return Method.GAT_STOCHASTIC if self is ClosedLoopVariant.GAT_STOCHASTIC_MEAN_ONLY else Method(self.value)

    @property
    def mean_only(self) -> bool:
        """Learned forecasts without their covariance."""
        return self is ClosedLoopVariant.GAT_STOCHASTIC_MEAN_ONLY

    @property
    def label(self) -> str:
        if self is ClosedLoopVariant.NONE:
            return 'none (pedestrians assumed static)'
        return self.predictor.label + (', means only' if self.mean_only else '')


@dataclass(frozen=True)
class ClosedLoopCrowd:
    """A crowd of the closed-loop section: scenario family, how it treats the robot, and its size."""

    family: ScenarioFamily
    reaction: Reaction
    pedestrians: int | None  # None: the scenario's uniform 1-15

    @property
    def label(self) -> str:
        """'circle crossing, 20 invisible pedestrians'."""
        family = {ScenarioFamily.RANDOM: 'random waypoints', ScenarioFamily.CIRCLE: 'circle crossing (radius 4 m)',
                  ScenarioFamily.FLOWS: 'two crossing flows'}[self.family]
        reaction = {Reaction.REACTIVE: 'reacting to the robot', Reaction.INVISIBLE: 'ignoring the robot (invisible)',
                    Reaction.MIXED: 'half of them reacting to the robot'}[self.reaction]
        return f'{family}, {self.pedestrians or "1-15"} pedestrians {reaction}'

    @property
    def option(self) -> str:
        """As ``--closed-loop-crowds`` takes it: 'circle:invisible:20' ('random:reactive:any' for 1-15)."""
        return f'{self.family}:{self.reaction}:{self.pedestrians or "any"}'

    @classmethod
    def parse(cls, option: str) -> ClosedLoopCrowd:
        """'family:reaction:count' (count 'any': uniform 1-15)."""
        family, reaction, count = option.split(':')
        return cls(ScenarioFamily(family), Reaction(reaction), None if count == 'any' else int(count))


GOAL_CROWD = ClosedLoopCrowd(ScenarioFamily.CIRCLE, Reaction.INVISIBLE, 20)
"""The crowd the closed-loop goals are checked on (with SLAM perception): CrowdNav's hardest convention."""
CLOSED_LOOP_CROWDS = (
    GOAL_CROWD,
    ClosedLoopCrowd(ScenarioFamily.CIRCLE, Reaction.MIXED, 10),
    ClosedLoopCrowd(ScenarioFamily.CIRCLE, Reaction.REACTIVE, 5),
    ClosedLoopCrowd(ScenarioFamily.FLOWS, Reaction.INVISIBLE, 10),
    ClosedLoopCrowd(ScenarioFamily.RANDOM, Reaction.REACTIVE, None),
)
"""The report's default crowds: every family, reaction and size (5, 10, 20) appears once, in 5 cells rather than
the 27 of the full grid (each cell costs 5 forecasters x episodes x perceptions; any cell via the option)."""
CLOSED_LOOP_PERCEPTIONS = ('slam', 'ground_truth')  # the first is the main table


@dataclass(frozen=True)
class ReportSettings:
    """What the report runs."""

    data: Path
    out: Path = Path('docs')
    readme: Path | None = Path('README.md')
    episodes: int = 500  # the whole test split
    closed_loop_episodes: int = 20  # per forecaster, crowd and perception
    closed_loop_crowds: tuple[ClosedLoopCrowd, ...] = CLOSED_LOOP_CROWDS
    closed_loop_perceptions: tuple[str, ...] = CLOSED_LOOP_PERCEPTIONS
    closed_loop_seed: int = HELD_OUT_FIRST_SEED  # first seed; held out of every shipped model's data
    workers: int = 2
    engine: EngineConfig = LOCAL  # where the workers run (the results do not depend on it)
    sections: tuple[Section, ...] = SECTIONS
    graph_eval: Path | None = None  # the JSON of ``dynoslam graph-eval --write FILE.md`` (FILE.json): section 4b
    tracking_eval: tuple[Path, ...] = ()  # JSONs of ``dynoslam evaluate --association none --write FILE.md``: 2b
    forecast_eval: tuple[Path, ...] = ()  # JSONs of ``dynoslam evaluate --prior cvm --forecaster M --write F.md``: 1b
    calibration_eval: tuple[Path, ...] = ()  # JSONs of ``dynoslam calibrate --write FILE.md``: section 3c
    methods: tuple[Method, ...] = TABLE_METHODS
    """The motion priors and forecasters the backend and closed-loop sections run (``--methods``); with ``--reuse``
    the others' rows come from the earlier run, so a model is added without re-running the rest."""

    def runs_variant(self, variant: ClosedLoopVariant) -> bool:
        """Whether the closed-loop section runs ``variant`` (its predictor is one of ``methods``)."""
        return variant.predictor in self.methods


@dataclass(frozen=True)
class MethodRun:
    """One motion prior over the test episodes: the run, and the pooled distances of the calibration figure."""

    run: BackendRun
    squared_mahalanobis: dict[Horizon, np.ndarray] = field(default_factory=dict, metadata=NOT_STORED, compare=False)

    @property
    def summary(self) -> BackendSummary:
        return self.run.summary


@dataclass(frozen=True)
class CrowdCost:
    """Latencies with one crowd size [ms], one core per process."""

    backend: Percentiles  # one backend update, CVM prior
    forecast: Percentiles  # stochastic GAT, 32 samples x 20 steps
    forecast_20x20: Percentiles  # stochastic GAT, 20 samples x 20 steps (the reference's figure)
    mpc: Percentiles  # one MPC solve with covariance constraints
    backend_factors: int  # in the graph at the end of the bench
    backend_rss_mb: float
    mpc_fallbacks: float  # solves that were not optimal


@dataclass(frozen=True)
class CostResults:
    """The cost section."""

    load_average_1min_before: float  # other processes skew the tails
    crowds: dict[int, CrowdCost]  # pedestrians -> latencies
    generation_ms_per_frame: float  # data generation (1-15 pedestrians)
    speed: MachineSpeed | None = None  # the machine's speed at the start (None: a run before the probe)


@dataclass(frozen=True)
class EthUcyRun:
    """A model's leave-one-scene-out result, or why it could not run (no shipped per-fold weights)."""

    result: EthUcyResult | None = None
    error: str | None = None


@dataclass(frozen=True)
class ClosedLoopTable:
    """Every forecaster on one crowd with one perception."""

    perception: str  # 'slam' or 'ground_truth'
    crowd: ClosedLoopCrowd
    runs: dict[ClosedLoopVariant, ClosedLoopRun]


def merge_backend_runs(old: dict[Method, MethodRun] | None, new: dict[Method, MethodRun]) -> dict[Method, MethodRun]:
    """``new``'s rows, and ``old``'s for the methods ``new`` did not run, in the tables' order."""
    both = {**(old or {}), **new}
    return {method: both[method] for method in TABLE_METHODS if method in both}


def merge_closed_loop(old: list[ClosedLoopTable] | None, new: list[ClosedLoopTable]) -> list[ClosedLoopTable]:
    """Per perception and crowd, ``new``'s forecasters and ``old``'s others (variant order); ``old``'s tables of
    other crowds are dropped (the run's crowds decide the section)."""
    earlier = {(t.perception, t.crowd): t.runs for t in old or []}
    tables = []
    for table in new:
        both = {**earlier.get((table.perception, table.crowd), {}), **table.runs}
        tables.append(replace(table, runs={v: both[v] for v in ClosedLoopVariant if v in both}))
    return tables


@dataclass(frozen=True)
class FigureFile:
    """A written figure: its file name in OUT/figures and its caption."""

    name: str
    caption: str


@dataclass(frozen=True)
class ReportResults:
    """Everything the page shows (None: the section was not run)."""

    settings: ReportSettings
    machine: Machine
    table1: dict[Method, MethodRun] | None = None
    degraded: dict[Method, MethodRun] | None = None
    closed_loop: list[ClosedLoopTable] | None = None
    cost: CostResults | None = None
    ethucy: dict[Method, EthUcyRun] | None = None
    graph_eval: dict[str, Any] | None = None  # ``dynoslam graph-eval``'s result (graph_scoring's row format)
    tracking: list[BackendRun] | None = None  # ``dynoslam evaluate --association none`` runs (section 2b)
    forecasts: list[BackendRun] | None = None  # ``dynoslam evaluate --prior cvm --forecaster M`` runs (section 1b)
    calibration: list[CalibrationRun] | None = None  # ``dynoslam calibrate`` runs: coverage regions (section 3c)
    wall_time_s: dict[str, float] = field(default_factory=dict)  # per part, and 'total'
    figures: list[FigureFile] = field(default_factory=list)  # written by the figures section (kept for --reuse)
    written: dict[Section, str] = field(default_factory=dict)  # when each section that ran was run (UTC)


def save_results(path: Path, results: ReportResults) -> None:
    """results.json: ``results`` without the figure-only distances."""
    path.write_text(json.dumps(to_json(results), indent=1) + '\n')


def load_results(path: Path) -> ReportResults:
    """The ``ReportResults`` that ``save_results`` wrote (without the figure-only distances)."""
    return from_json(ReportResults, json.loads(path.read_text()))


# -- running the experiments --------------------------------------------------------------------------------


def timed[T](label: str, times: dict[str, float], function: Callable[[], T]) -> T:
    """``function()``, its wall time recorded under ``label``."""
    start = time.monotonic()
    print(f'[report] {label} ...', file=sys.stderr, flush=True)
    result = function()
    times[label] = time.monotonic() - start
    return result


def _pooled(results: list[EpisodeMetrics], horizon: Horizon) -> np.ndarray:
    """The squared Mahalanobis distances at ``horizon`` pooled over episodes."""
    arrays = [
        r.online.forecasts.squared_mahalanobis[horizon]
        for r in results
        if r.online is not None and r.online.forecasts is not None
        and horizon in r.online.forecasts.squared_mahalanobis
    ]
    return np.concatenate(arrays or [np.zeros(0)])


def backend_runs(settings: ReportSettings, degraded: bool, times: dict[str, float]) -> dict[Method, MethodRun]:
    """Every method on the test episodes; summaries plus the pooled calibration distances."""
    runs = {}
    sensing = DEGRADED_SENSING if degraded else {}
    for method in settings.methods:
        experiment = BackendExperiment(
            prior=method.value,
            episodes=settings.episodes,
            data=settings.data,
            protocol='online' if degraded else 'both',
            workers=settings.workers,
            engine=settings.engine,
            **sensing,
        )
        label = f'backend {method}' + (' degraded' if degraded else '')
        results, run = timed(label, times, lambda e=experiment: run_backend(e))
        runs[method] = MethodRun(run, {h: _pooled(results, h) for h in HORIZONS})
    return runs


def closed_loop_runs(settings: ReportSettings, times: dict[str, float]) -> list[ClosedLoopTable]:
    """Every forecaster on every crowd, with each perception, on the same held-out seeds."""
    tables = []
    for perception in settings.closed_loop_perceptions:
        for crowd in settings.closed_loop_crowds:
            runs = {}
            for variant in filter(settings.runs_variant, ClosedLoopVariant):
                experiment = ClosedLoopExperiment(
                    perception=perception,
                    predictor=variant.predictor.value,
                    episodes=settings.closed_loop_episodes,
                    seed=settings.closed_loop_seed,
                    mean_only=variant.mean_only,
                    workers=settings.workers,
                    engine=settings.engine,
                    scenario=crowd.family,
                    reaction=crowd.reaction,
                    pedestrians=crowd.pedestrians,
                )
                label = f'closed loop {perception} {crowd.option} {variant}'
                runs[variant] = timed(label, times, lambda e=experiment: run_closed_loop(e))[1]
            tables.append(ClosedLoopTable(perception, crowd, runs))
    return tables


def ethucy_runs(times: dict[str, float]) -> dict[Method, EthUcyRun]:
    from dynoslam_predictor import ethucy

    runs = {}
    for model in ETHUCY_MODELS:
        samples = 20 if model in (Method.GAT_STOCHASTIC, Method.GAT_FLOW) else 0
        try:
            factory = ethucy.predictor_factory(model.value, train=False)
            evaluate = partial(ethucy.evaluate, factory, num_samples=samples)
            runs[model] = EthUcyRun(result=timed(f'ETH/UCY {model}', times, evaluate))
        except ethucy.MissingWeightsError as missing:  # no shipped per-fold weights
            runs[model] = EthUcyRun(error=str(missing))
    return runs


def _percentiles(bench: dict[str, float]) -> Percentiles:
    """A bench's latency figures."""
    return Percentiles(bench['median_ms'], bench['p95_ms'], bench['max_ms'])


def cost_runs() -> CostResults:
    """Backend update, stochastic forecast and MPC solve latency per crowd size; generation time per frame."""
    import torch

    from dynoslam_backend.graph import BackendConfig, MotionPrior
    from dynoslam_experiments.bench_backend import run as backend_bench
    from dynoslam_experiments.bench_planner import run as planner_bench
    from dynoslam_experiments.bench_predictor import latency, synthetic_history
    from dynoslam_experiments.dataset import generate_episode
    from dynoslam_planner.mpc import PlannerConfig
    from dynoslam_predictor.models import load_predictor

    torch.set_num_threads(1)
    stochastic = load_predictor('gat_stochastic')
    load, speed = os.getloadavg()[0], measure_speed()
    crowds = {}
    for count in COST_CROWDS:
        backend = backend_bench(count, 200, 0, BackendConfig(motion_prior=MotionPrior.CVM))
        forecast = latency(stochastic, synthetic_history(count, 5), 20, 32, 50)
        forecast_20x20 = latency(stochastic, synthetic_history(count, 5), 20, 20, 50)
        mpc = planner_bench(count, 200, 0, PlannerConfig())
        crowds[count] = CrowdCost(
            backend=_percentiles(backend),
            forecast=_percentiles(forecast),
            forecast_20x20=_percentiles(forecast_20x20),
            mpc=_percentiles(mpc),
            backend_factors=int(backend['factors_in_graph']),
            backend_rss_mb=float(backend['rss_mb']),
            mpc_fallbacks=float(mpc['fallbacks']),
        )
    start, frames = time.perf_counter(), 0
    for seed in range(3):
        agents, _ = generate_episode(seed)
        frames += int(agents['step'].to_numpy().max()) + 1
    return CostResults(load, crowds, 1e3 * (time.perf_counter() - start) / frames, speed)


# -- figures ------------------------------------------------------------------------------------------------


def make_figures(
    settings: ReportSettings, table1: dict[Method, MethodRun] | None, degraded: dict[Method, MethodRun] | None
) -> list[FigureFile]:
    """The four figures."""
    from dynoslam_experiments import figures

    directory = settings.out / 'figures'
    written = []
    scene = _forecast_scene(settings.data)
    if scene is not None:
        seed, t = scene.seed, scene.step / 10
        figures.forecast_comparison(
            directory / 'forecast_cvm_vs_gat.png', scene.history, scene.future, scene.forecasts, robot=scene.robot,
            title=f'Test episode {seed}, t = {t:.1f} s',
        )
        caption = (
            f'CVM against stochastic-GAT forecasts (2σ ellipses at 0.5, 1, 1.5, 2 s) from the online estimates, '
            f'test episode {seed}, t = {t:.1f} s, pedestrians within 4 m of the robot.'
        )
        written.append(FigureFile('forecast_cvm_vs_gat.png', caption))
        figures.slam_episode(
            directory / 'slam_episode.png', scene.robot_true, scene.robot_estimated, scene.pedestrians_true,
            scene.pedestrians_estimated, title=f'SLAM estimates vs ground truth, test episode {seed}',
        )
        written.append(FigureFile('slam_episode.png', f'Online SLAM estimates against the truth, test episode {seed}.'))
    crowd = settings.closed_loop_crowds[0] if settings.closed_loop_crowds else GOAL_CROWD
    written.append(_closed_loop_figure(directory / 'closed_loop.png', settings.closed_loop_seed, crowd))
    curves = {}
    for runs, suffix in ((table1, ''), (degraded, ', degraded')):
        for method in (Method.CVM, Method.GAT_STOCHASTIC):
            distances = (runs or {}).get(method)
            if distances is not None and len(distances.squared_mahalanobis.get(Horizon.TWO_S, [])):
                curves[f'{method.label} 2 s{suffix}'] = distances.squared_mahalanobis[Horizon.TWO_S]
    if curves:
        figures.calibration_curves(directory / 'calibration.png', curves, title='Forecast calibration at 2 s (online)')
        caption = 'Observed against expected coverage of the forecast ellipses at 2 s.'
        written.append(FigureFile('calibration.png', caption))
    return written


@dataclass(frozen=True)
class ForecastScene:
    """What the forecast and SLAM figures draw of one test episode [m]."""

    seed: int
    step: int  # the forecasts' step (0.1 s each)
    history: np.ndarray  # (P, 8, 2) estimated histories of the pedestrians within 4 m, at ``step``
    future: np.ndarray  # (P, 20, 2) their true futures
    forecasts: dict[str, tuple[np.ndarray, np.ndarray]]  # label -> means (P, 20, 2), covariances (P, 20, 2, 2)
    robot: np.ndarray  # (R, 2) the robot's last 3 s
    robot_true: np.ndarray  # (S, 2) the whole episode
    robot_estimated: np.ndarray  # (S, 2)
    pedestrians_true: np.ndarray  # (S, A, 2)
    pedestrians_estimated: np.ndarray  # (S, A, 2), NaN where not detected


def _forecast_scene(data: Path) -> ForecastScene | None:
    """The first test episode with 6+ pedestrians where one passes within 1.2 m of the robot: at that step, the
    CVM and stochastic-GAT forecasts from the online estimates, and the whole episode's estimates."""
    from dynoslam_backend.graph import BackendConfig
    from dynoslam_backend.priors import track_histories
    from dynoslam_backend.slam import DynamicSlam
    from dynoslam_experiments.dataset import load_recording, split_seeds
    from dynoslam_experiments.slam_evaluation import CvmForecaster
    from dynoslam_experiments.slam_priors import make_learned_forecaster

    backend = BackendConfig()
    for seed in split_seeds(data, 'test')[:50]:
        recording = load_recording(data, seed)
        truth = recording.truth
        if len(truth[0].ids) < 6 or len(truth) < 60:
            continue
        robot = np.array([t.robot_pose[:2] for t in truth])
        closest = np.array([np.min(np.linalg.norm(t.positions - r, axis=1)) for t, r in zip(truth, robot, strict=True)])
        steps = np.arange(20, len(truth) - 21)
        step = int(steps[np.argmin(closest[steps])])
        if closest[step] < 1.2:
            break
    else:
        return None
    slam = DynamicSlam(backend, truth[0].robot_pose)
    cvm = CvmForecaster(20, backend.forecast_acceleration_density)
    learned = make_learned_forecaster('gat_stochastic')
    estimated_robot, estimated_crowd = [], []
    for index, step_input in enumerate(recording.inputs):
        estimate = slam.update(step_input)
        estimated_robot.append(estimate.robot_pose[:2])
        crowd = np.full((len(truth[0].ids), 2), np.nan)
        for pedestrian in estimate.pedestrians:
            if pedestrian.detected and 1 <= pedestrian.pedestrian <= len(crowd):
                crowd[pedestrian.pedestrian - 1] = pedestrian.position
        estimated_crowd.append(crowd)
        if index == step:
            tracks = track_histories(slam, estimate, 8)
            forecasts = {
                'CVM': cvm(slam, estimate, 0.1).forecasts,
                'stochastic GAT': learned(slam, estimate, 0.1).forecasts,
            }
    near = [
        row
        for row, pedestrian in enumerate(tracks.ids)
        if all(pedestrian in f for f in forecasts.values())
        and 1 <= pedestrian <= len(truth[0].ids)
        and np.linalg.norm(truth[step].positions[pedestrian - 1] - robot[step]) < 4.0
    ]
    ids = [tracks.ids[row] for row in near]
    future = np.array([[truth[step + h].positions[p - 1] for h in range(1, 21)] for p in ids])
    panels = {
        label: (np.array([f[p][0] for p in ids]), np.array([f[p][1] for p in ids])) for label, f in forecasts.items()
    }
    return ForecastScene(
        seed=seed,
        step=step,
        history=tracks.positions[near],
        future=future,
        forecasts=panels,
        robot=robot[max(0, step - 30) : step + 1],
        robot_true=robot,
        robot_estimated=np.array(estimated_robot),
        pedestrians_true=np.array([t.positions for t in truth]),
        pedestrians_estimated=np.array(estimated_crowd),
    )


def _closed_loop_figure(path: Path, seed: int, crowd: ClosedLoopCrowd) -> FigureFile:
    """The first held-out episode of ``crowd`` (the report's first) driven with stochastic-GAT forecasts, SLAM."""
    from dynoslam_experiments import figures
    from dynoslam_experiments.closed_loop import ClosedLoopConfig, run_episode
    from dynoslam_experiments.slam_priors import make_planner_forecaster
    from dynoslam_sim.scenario import ScenarioConfig

    scenario = ScenarioConfig(family=crowd.family, reaction=crowd.reaction)
    config = ClosedLoopConfig(perception='slam', predictor='learned', scenario=scenario, pedestrians=crowd.pedestrians)
    result = run_episode(seed, config, lambda: make_planner_forecaster('gat_stochastic'), keep_trajectory=True)
    outcome = 'goal reached' if result.success else result.status.value
    title = f'Held-out seed {seed}, SLAM + stochastic GAT: {outcome}'
    caption = (
        f'Closed loop on {crowd.label} (held-out seed {seed}, SLAM perception, stochastic-GAT forecasts): '
        f'{outcome} at {len(result.trajectory.robot) / 10:.1f} s, minimum centre distance '
        f'{result.min_distance:.2f} m, {result.intimate_time:.1f} s in a pedestrian\'s intimate space.'
    )
    trajectory = result.trajectory
    figures.closed_loop_run(path, trajectory.robot, trajectory.pedestrians, trajectory.goal, title=title)
    return FigureFile(path.name, caption)
