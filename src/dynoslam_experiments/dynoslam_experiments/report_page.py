"""The pages of ``dynoslam report``: docs/RESULTS.md and README's headline, from typed ``ReportResults``.

Pure: numbers in, Markdown out (the model cards are read by ``model_cards`` and passed in). Every verdict the
page prints (goal met or not, beat or matched the paper, calibrated or not) is computed here from the numbers
and the constants of ``report_references``; none is written into a sentence by hand.
"""

from __future__ import annotations

import enum
import json
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

from dynoslam_common.metrics import IDEAL_COVERAGE, SIGMA_LEVELS, MeanInterval, Percentiles
from dynoslam_common.seeds import HELD_OUT_FIRST_SEED, TEST_SEEDS, TRAIN_SEEDS
from dynoslam_experiments.closed_loop import ClosedLoopConfig, ClosedLoopSummary
from dynoslam_experiments.report_references import (
    AGREEMENT_BAND,
    ETHUCY_REFERENCES,
    GOALS,
    PAPER_TABLE_I,
    REFERENCE_BACKEND_CV,
    REFERENCE_BACKEND_STOCHASTIC_GAT,
    REFERENCE_FORECAST_20X20,
    REFERENCE_GENERATION,
    REFERENCE_MPC_COVARIANCES,
    Method,
    ReferenceCost,
)
from dynoslam_experiments.report_runs import (
    COST_CROWDS,
    ETHUCY_MODELS,
    GOAL_CROWD,
    TABLE_METHODS,
    ClosedLoopCrowd,
    ClosedLoopTable,
    ClosedLoopVariant,
    CostResults,
    CrowdCost,
    EthUcyRun,
    FigureFile,
    MethodRun,
    ReportResults,
    ReportSettings,
)
from dynoslam_experiments.run_results import ClosedLoopRun
from dynoslam_experiments.slam_evaluation import (
    HORIZONS,
    AccuracySummary,
    BackendSummary,
    Consistency,
    Horizon,
    NeesSummary,
)

Metric = Callable[[BackendSummary], MeanInterval | None]
"""Picks one mean with its interval out of a backend summary (None: not measured)."""

# -- metrics of a backend summary ---------------------------------------------------------------------------


def online_pred_rmse(horizon: Horizon) -> Metric:
    return lambda s: None if s.online_forecasts is None else s.online_forecasts.rmse[horizon]


def online_lm_rmse(summary: BackendSummary) -> MeanInterval | None:
    return None if summary.online is None else summary.online.lm_rmse


def online_lm_rmse_undetected(summary: BackendSummary) -> MeanInterval | None:
    """LM RMSE of the tracked pedestrians at the steps they were not detected (the estimate rests on the prior)."""
    return None if summary.online is None else summary.online.lm_rmse_undetected


def coverage(level: int, horizon: Horizon) -> Metric:
    """Share of truths inside the ``level``-sigma ellipse at ``horizon`` (online)."""
    return lambda s: None if horizon not in s.calibration else s.calibration[horizon].coverage[level]


def _mean(runs: dict[Method, MethodRun] | None, method: Method, metric: Metric) -> float | None:
    value = None if runs is None or method not in runs else metric(runs[method].summary)
    return None if value is None else value.mean


def ratio_to_cvm(runs: dict[Method, MethodRun] | None, method: Method, metric: Metric) -> float | None:
    """``method``'s mean over CVM's, both from ``runs``; None if either is missing."""
    value, reference = _mean(runs, method, metric), _mean(runs, Method.CVM, metric)
    return None if value is None or reference is None else value / reference


# -- cells and tables ---------------------------------------------------------------------------------------


def _cell(value: MeanInterval | None, digits: int = 3, interval: bool = True) -> str:
    """'mean [low, high]', '–' if absent or NaN."""
    if value is None or not value.finite:
        return '–'
    if not interval:
        return f'{value.mean:.{digits}f}'
    return f'{value.mean:.{digits}f} [{value.low:.{digits}f}, {value.high:.{digits}f}]'


def _percent(value: MeanInterval | None) -> str:
    return '–' if value is None or not value.finite else f'{100 * value.mean:.1f} %'


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    return '\n'.join(lines + ['| ' + ' | '.join(row) + ' |' for row in rows])


def _accuracy_cells(accuracy: AccuracySummary | None) -> list[str]:
    if accuracy is None:
        return ['–'] * 6
    values = (accuracy.robot_rmse, accuracy.lm_rmse, accuracy.lm_rmse_undetected, accuracy.ate, accuracy.rpe,
              accuracy.sde)
    return [_cell(v) for v in values]


def _backend_table(runs: dict[Method, MethodRun], windowed: bool) -> str:
    """Table I's columns under one protocol (windowed: beside the paper's rows)."""
    header = ['method', 'Robot RMSE', 'LM RMSE (detected)', 'LM RMSE (tracked, undetected)', 'ATE', 'RPE', 'SDE',
              *(f'Pred RMSE {h.label}' for h in HORIZONS)]
    rows = []
    for method in (m for m in TABLE_METHODS if m in runs):
        summary = runs[method].summary
        accuracy, forecasts = (
            (summary.windowed, summary.windowed_forecasts) if windowed else (summary.online, summary.online_forecasts)
        )
        prediction = [_cell(None if forecasts is None else forecasts.rmse[h]) for h in HORIZONS]
        rows.append([method.label, *_accuracy_cells(accuracy), *prediction])
        if windowed and method in PAPER_TABLE_I:
            paper = PAPER_TABLE_I[method]
            robot, lm, *rest = (f'{v:.3f}' for v in (paper.robot_rmse, paper.lm_rmse, paper.ate, paper.rpe, paper.sde))
            rows.append([f'{method.label} — paper', robot, lm, '–', *rest, '–', f'{paper.pred_rmse_2s:.3f}'])
    return _table(header, rows)


def _method_summaries(results: ReportResults) -> Iterator[tuple[Method, str, BackendSummary]]:
    """(method, sensing, summary) of every table method run, full sensing first, then degraded."""
    for runs, sensing in ((results.table1, 'full'), (results.degraded, 'degraded')):
        for method in TABLE_METHODS:
            if runs is not None and method in runs:
                yield method, sensing, runs[method].summary


def _calibration_table(results: ReportResults) -> str:
    levels = [f'{k}σ ({100 * IDEAL_COVERAGE[k]:.1f} %)' for k in SIGMA_LEVELS]
    header = ['method', 'sensing', 'horizon', *levels, 'NLL']
    rows = []
    for method, sensing, summary in _method_summaries(results):
        for horizon in HORIZONS:
            calibration = summary.calibration.get(horizon)
            if calibration is None:
                continue
            cells = [_percent(calibration.coverage[k]) for k in SIGMA_LEVELS]
            rows.append([method.label, sensing, horizon.label, *cells, _cell(calibration.nll, 2, interval=False)])
    return _table(header, rows)


def _nees_cells(nees: NeesSummary | None, dof: int) -> list[str]:
    if nees is None or not math.isfinite(nees.pooled):
        return ['–', '–', '–']
    low, high = nees.bounds95
    verdict = nees.verdict
    ratio = f', {nees.pooled / dof:.1f} × dof' if verdict is not Consistency.CONSISTENT else ''
    return [f'{nees.pooled:.2f} ({nees.count} values)', f'[{low:.3f}, {high:.3f}]', f'{verdict}{ratio}']


def _nees_table(results: ReportResults) -> str:
    """Robot (3 dof) and pedestrian (2 dof) NEES of the online filter per method and sensing, beside the bounds."""
    header = ['method', 'sensing', 'robot NEES, pooled (ideal 3)', 'robot 95 % bounds', 'robot verdict',
              'pedestrian NEES, pooled (ideal 2)', 'pedestrian 95 % bounds', 'pedestrian verdict']
    rows = []
    for method, sensing, summary in _method_summaries(results):
        rows.append([method.label, sensing, *_nees_cells(summary.robot_nees, 3),
                     *_nees_cells(summary.pedestrian_nees, 2)])
    return _table(header, rows)


NEES_EXPLANATION = (
    'NEES = eᵀ Σ⁻¹ e of the filtered estimate\'s error e against its own covariance Σ, at every step (robot pose, '
    '3 dof, error in the pose\'s tangent frame like its covariance) and every detected pedestrian-step (position, '
    '2 dof). For a consistent estimator its mean is the number of degrees of freedom. The values of one episode '
    'are correlated (a pose error drifts between corrections; the pedestrians of a step share the robot\'s '
    'error), so the bounds take the episodes as the independent samples: dof ± t · SE with SE the standard error '
    'of the pooled mean over episodes (the chi-square bounds of all values as if independent would be several '
    'times too tight). Above the bound the covariance is too small for the errors (overconfident): a planner '
    'keeping the ellipses clear keeps too little clearance. Where the episodes scatter so much that the lower '
    'bound reaches 0 (a few diverging), no pooled mean could be told from a consistent one\'s: inconclusive.'
)


def _rate_cell(value: MeanInterval | None) -> str:
    """'95 % [83, 99]' (Wilson interval)."""
    if value is None or not value.finite:
        return '–'
    return f'{100 * value.mean:.0f} % [{100 * value.low:.0f}, {100 * value.high:.0f}]'


def _seeds(seeds: list[int], limit: int = 8) -> str:
    if not seeds:
        return '–'
    shown = ', '.join(str(seed) for seed in seeds[:limit])
    return shown + (f' (+{len(seeds) - limit})' if len(seeds) > limit else '')


def _closed_loop_table(runs: dict[ClosedLoopVariant, ClosedLoopRun]) -> str:
    """One crowd: every forecaster's outcomes and social metrics, 95 % intervals (Wilson for rates)."""
    config = ClosedLoopConfig()
    header = [
        'forecasts', 'success', 'collision', 'timeout', 'time to goal [s]', 'path [m]', 'jerk [m/s³]',
        f'intimate (< {config.intimate_space:g} m) [s]',
        f'personal ({config.intimate_space:g}–{config.personal_space:g} m) [s]',
        'min distance [m] mean / worst', 'stalled [s]', 'planner fallbacks / episode', 'failed seeds',
    ]
    rows = []
    for variant, run in runs.items():
        s = run.summary
        distance = f'{_cell(s.min_distance, 2)} / {s.min_distance_worst:.2f}'
        rows.append([
            variant.label, *(_rate_cell(v) for v in (s.success, s.collision, s.timeout)),
            _cell(s.time_to_goal, 1), _cell(s.path_length, 1), _cell(s.jerk, 1), _cell(s.intimate_time, 1),
            _cell(s.personal_time, 1), distance, _cell(s.stalled_time, 1), _cell(s.fallbacks, 1),
            _seeds(s.failed_seeds),
        ])
    return _table(header, rows)


CLOSED_LOOP_DEFINITIONS = [
    '- success: the true pose within the goal radius (0.3 m) before 25 s; collision: a true centre distance under '
    '0.65 m (the radii touch) at some tick, counted apart from success (CrowdNav); timeout: goal not reached;',
    '- time to goal over the successful episodes; path: the true path\'s length; jerk: mean norm of the third '
    'derivative of the true position;',
    "- intimate / personal: time the gap between the robot's and the nearest pedestrian's bodies (centre distance "
    "minus both radii) spent under 0.45 m / between 0.45 and 1.2 m, Hall's proxemic zones;",
    '- min distance: smallest centre distance per episode (mean over episodes, and the worst); stalled: time the '
    'robot moved slower than 0.1 m/s; planner fallbacks: ticks whose MPC solve was not optimal (the planner then '
    'runs its fallback command); failed seeds: the episodes that did not succeed.',
]


def closed_loop_table(results: ReportResults, perception: str, crowd: ClosedLoopCrowd) -> ClosedLoopTable | None:
    """The table of ``crowd`` with ``perception``, if it was run."""
    return next((t for t in results.closed_loop or [] if t.perception == perception and t.crowd == crowd), None)


# -- model cards --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CardForecasts:
    """One forecast kind of a shipped model on one split, as its card records it [m]."""

    rmse: dict[Horizon, float]
    ratio: dict[Horizon, float]  # RMSE over CVM's on the same windows
    ade: float
    fde: float
    coverage: dict[int, dict[Horizon, float]] | None  # k-sigma -> horizon -> share; stochastic only


@dataclass(frozen=True)
class CardSplit:
    """A split's metrics in a card: CVM's on the same windows, the deterministic and the stochastic forecast."""

    cvm_rmse: dict[Horizon, float]
    cvm_ade: float
    cvm_fde: float
    deterministic: CardForecasts
    stochastic: CardForecasts


@dataclass(frozen=True)
class ModelCard:
    """What the report shows of a shipped model's card (``dynoslam_predictor/weights/<stem>.json``)."""

    stem: str
    histories: str  # 'estimated' or true tracks
    train_seeds: str | None
    initialised_from_seeds: str | None  # fine-tuned from weights trained on these seeds
    training_minutes: float
    seed: int
    commit: str | None
    splits: dict[str, CardSplit]  # 'test' (true histories), 'test_estimated' (the backend's estimates)


def _card_time(horizon: Horizon) -> str:
    """The card format's name of a horizon: '1.0s'."""
    return f'{horizon.value / 10:.1f}s'


def _card_forecasts(metrics: dict, stochastic: bool) -> CardForecasts:
    """The training code's card format (keys like 'rmse_1.0s', 'coverage_2sigma_2.0s') read once, here."""
    coverage = None
    if stochastic:
        coverage = {k: {h: metrics[f'coverage_{k}sigma_{_card_time(h)}'] for h in HORIZONS} for k in (1, 2)}
    return CardForecasts(
        rmse={h: metrics[f'rmse_{_card_time(h)}'] for h in HORIZONS},
        ratio={h: metrics[f'ratio_{_card_time(h)}'] for h in HORIZONS},
        ade=metrics['ade'],
        fde=metrics['fde'],
        coverage=coverage,
    )


def parse_card(stem: str, card: dict) -> ModelCard:
    """A model card's JSON as a ``ModelCard``."""
    splits = {}
    for split in ('test', 'test_estimated'):
        metrics = card['metrics'].get(split)
        if metrics is None:
            continue
        deterministic = metrics['deterministic']
        splits[split] = CardSplit(
            cvm_rmse={h: deterministic[f'cvm_rmse_{_card_time(h)}'] for h in HORIZONS},
            cvm_ade=deterministic['cvm_ade'],
            cvm_fde=deterministic['cvm_fde'],
            deterministic=_card_forecasts(deterministic, False),
            stochastic=_card_forecasts(metrics['stochastic'], True),
        )
    data = card['data']
    origin = data.get('initialised_from')
    return ModelCard(
        stem=stem,
        histories=data.get('histories', 'true'),
        train_seeds=data.get('train_seeds'),
        initialised_from_seeds=origin['train_seeds'] if origin else None,
        training_minutes=card['training_time_s'] / 60,
        seed=card['seed'],
        commit=card.get('commit'),
        splits=splits,
    )


def model_cards() -> list[ModelCard]:
    """The shipped models' cards (training data, seeds, test metrics)."""
    from dynoslam_predictor.models import WEIGHTS_DIR

    return [parse_card(stem, json.loads((WEIGHTS_DIR / f'{stem}.json').read_text())) for stem in ('mlp', 'gat')]


def _card_table(cards: Sequence[ModelCard], split: str) -> str:
    """Offline forecasts of the shipped models on the test split (``split``: 'test' true histories, or
    'test_estimated' the backend's estimates), as their cards record them; ratios to CVM in brackets."""
    header = ['model', *(f'RMSE {h.label}' for h in HORIZONS), 'ADE / FDE',
              *(f'{k}σ cov. {" / ".join(h.label for h in HORIZONS)}' for k in (1, 2))]
    rows = []
    cvm_shown = False
    for card in cards:
        test = card.splits.get(split)
        if test is None:
            continue
        if not cvm_shown:
            rows.append(['CVM', *(f'{test.cvm_rmse[h]:.3f}' for h in HORIZONS),
                         f'{test.cvm_ade:.3f} / {test.cvm_fde:.3f}', '–', '–'])
            cvm_shown = True
        name = card.stem.upper()
        for forecasts, label in ((test.deterministic, name), (test.stochastic, f'{name} stochastic (mean)')):
            rmse = [f'{forecasts.rmse[h]:.3f} ({forecasts.ratio[h]:.2f})' for h in HORIZONS]
            shares = ['–', '–']
            if forecasts.coverage is not None:
                shares = [' / '.join(f'{100 * forecasts.coverage[k][h]:.1f} %' for h in HORIZONS) for k in (1, 2)]
            rows.append([label, *rmse, f'{forecasts.ade:.3f} / {forecasts.fde:.3f}', *shares])
    return _table(header, rows)


def _card_sources(cards: Sequence[ModelCard]) -> list[str]:
    lines = []
    for card in cards:
        histories = "the backend's estimates" if card.histories == 'estimated' else 'true tracks'
        tuned = (
            f', fine-tuned from weights trained on seeds {card.initialised_from_seeds}'
            if card.initialised_from_seeds
            else ''
        )
        lines.append(f'- `{card.stem}`: trained on {histories} of seeds {card.train_seeds}{tuned}, '
                     f'{card.training_minutes:.0f} min, seed {card.seed}, commit {card.commit}.')
    return lines


# -- ETH/UCY and cost ---------------------------------------------------------------------------------------


def _ethucy_table(runs: dict[Method, EthUcyRun]) -> str:
    header = ['model', 'ETH', 'HOTEL', 'UNIV', 'ZARA1', 'ZARA2', 'average ADE / FDE', 'best of 20', '1σ / 2σ (final)']
    rows = []
    for model in ETHUCY_MODELS:
        run = runs.get(model)
        if run is None or run.result is None:
            rows.append([model.label, *(['–'] * 7), 'not run' if run is None else str(run.error)])
            continue
        folds = [f'{m.ade:.2f} / {m.fde:.2f}' for m in run.result.folds.values()]
        average = run.result.average
        best = '–' if average.best_ade is None else f'{average.best_ade:.2f} / {average.best_fde:.2f}'
        final = '–' if average.final is None else f'{100 * average.final.coverage[1]:.0f} % / ' \
            f'{100 * average.final.coverage[2]:.0f} %'
        rows.append([model.label, *folds, f'{average.ade:.3f} / {average.fde:.3f}', best, final])
    for reference in ETHUCY_REFERENCES:
        name = reference.name + (', best of 20' if reference.best_of_20 else '')
        figure = f'{reference.ade:.2f} / {reference.fde:.2f}'
        rows.append([f'{name} ({reference.provenance.value})', *(['–'] * 5),
                     '–' if reference.best_of_20 else figure, figure if reference.best_of_20 else '–', '–'])
    return _table(header, rows)


def _reference(cost: ReferenceCost | None) -> str:
    """A measured figure of the reference code, with what it measured."""
    return '–' if cost is None else f'{cost.ms:.1f} ({cost.what})'


def _speed_line(cost: CostResults) -> list[str]:
    """The machine's speed at the start of the cost runs, when they measured it (``speed_probe``)."""
    if cost.speed is None:
        return []
    return ['', f'Machine speed at the start: {cost.speed.describe()}; the host is shared and its speed varies '
            '(dynoslam_experiments.speed_probe): compare latencies measured at similar speeds.']


def _cost_table(cost: CostResults, table1: dict[Method, MethodRun] | None) -> str:
    header = ['what', *(f'{n} pedestrians: median / p95 [ms]' for n in COST_CROWDS), 'reference [ms]']
    parts: tuple[tuple[str, Callable[[CrowdCost], Percentiles], ReferenceCost | None], ...] = (
        ('backend update (CVM prior)', lambda c: c.backend, REFERENCE_BACKEND_CV),
        ('stochastic-GAT forecast, 32 samples x 20 steps', lambda c: c.forecast, None),
        ('stochastic-GAT forecast, 20 samples x 20 steps', lambda c: c.forecast_20x20, REFERENCE_FORECAST_20X20),
        ('MPC solve (covariance constraints)', lambda c: c.mpc, REFERENCE_MPC_COVARIANCES),
    )
    rows = []
    for label, part, reference in parts:
        cells = [f'{part(cost.crowds[n]).median:.1f} / {part(cost.crowds[n]).p95:.1f}' for n in COST_CROWDS]
        rows.append([label, *cells, _reference(reference)])
    generation = f'{cost.generation_ms_per_frame:.1f} (1–15 pedestrians)'
    rows.append([REFERENCE_GENERATION.what, generation, '', '', _reference(REFERENCE_GENERATION)])
    online_references = {Method.CVM: REFERENCE_BACKEND_CV, Method.GAT_STOCHASTIC: REFERENCE_BACKEND_STOCHASTIC_GAT}
    for method in (m for m in TABLE_METHODS if table1 and m in table1):
        summary = table1[method].summary
        update, forecast = summary.update_latency_ms, summary.forecast_latency_ms
        if update and forecast:
            label = f'online step, {method.label} prior (update + forecast, percentiles added; 1–15 pedestrians)'
            step = f'{update.median + forecast.median:.1f} / {update.p95 + forecast.p95:.1f}'
            rows.append([label, step, '', '', _reference(online_references.get(method))])
    return _table(header, rows)


# -- goals --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GoalCheck:
    """One goal of the learned-prior work and the figure of this report that decides it."""

    goal: str
    measured: str  # 'not run' without the figure
    met: bool | None  # None: not run

    @property
    def verdict(self) -> str:
        return '–' if self.met is None else 'yes' if self.met else 'no'

    def row(self) -> list[str]:
        return [self.goal, self.measured, '**no**' if self.met is False else self.verdict]


def _check(goal: str, value: float | None, met: Callable[[float], bool], unit: str = '×') -> GoalCheck:
    if value is None:
        return GoalCheck(goal, 'not run', None)
    shown = f'{100 * value:.1f} %' if unit == '%' else f'{value:.3f}' if unit == 'm' else f'{value:.2f} ×'
    return GoalCheck(goal, shown, met(value))


def flow_against_stochastic(runs: dict[Method, MethodRun] | None) -> str:
    """'; against the stochastic GAT: Pred RMSE at 2 s a ×, LM RMSE b × (worse)' from ``runs``, or ''."""
    parts = []
    for name, metric in (('Pred RMSE at 2 s', online_pred_rmse(Horizon.TWO_S)), ('LM RMSE', online_lm_rmse)):
        flow, stochastic = _mean(runs, Method.GAT_FLOW, metric), _mean(runs, Method.GAT_STOCHASTIC, metric)
        if flow is None or stochastic is None:
            return ''
        ratio = flow / stochastic
        word = 'better' if ratio < 1 - AGREEMENT_BAND else 'worse' if ratio > 1 + AGREEMENT_BAND else 'the same'
        parts.append(f'{name} {ratio:.2f} × ({word})')
    return '; against the stochastic GAT: ' + ', '.join(parts)


def prediction_bound(method: Method) -> float:
    """The goal on a learned model's Pred RMSE over CVM's."""
    return GOALS.stochastic_gat_pred_vs_cvm if method is Method.GAT_STOCHASTIC else GOALS.gat_pred_vs_cvm


def prediction_goal(results: ReportResults, method: Method, horizon: Horizon) -> GoalCheck:
    bound = prediction_bound(method)
    ratio = ratio_to_cvm(results.table1, method, online_pred_rmse(horizon))
    goal = f'{method.label} Pred RMSE {horizon.label} ≤ {bound} × CVM (online, as the SLAM\'s prior)'
    return _check(goal, ratio, lambda r: r <= bound)


def coverage_goal(results: ReportResults, level: int, horizon: Horizon) -> GoalCheck:
    ideal, tolerance = IDEAL_COVERAGE[level], GOALS.coverage_tolerance
    share = _mean(results.table1, Method.GAT_STOCHASTIC, coverage(level, horizon))
    share_goal = f'{100 * ideal:.1f} ± {100 * tolerance:.0f} %'
    goal = f"stochastic GAT {level}σ coverage {horizon.label} = {share_goal} (as the SLAM's prior)"
    return _check(goal, share, lambda c: abs(c - ideal) <= tolerance, '%')


def closed_loop_goal_checks(
    summaries: dict[ClosedLoopVariant, ClosedLoopSummary], crowd: ClosedLoopCrowd = GOAL_CROWD
) -> list[GoalCheck]:
    """The closed-loop goals on one table (the report: ``GOAL_CROWD`` with SLAM perception): the stochastic GAT
    collides in at most ``closed_loop_collision_max``, succeeds in at least ``closed_loop_success_min``, and beats
    CVM and the static forecast on collisions and on intimate-space time with non-overlapping 95 % intervals
    (its upper bound below their lower bounds). Empty without the stochastic GAT, CVM and static rows."""
    needed = (ClosedLoopVariant.GAT_STOCHASTIC, ClosedLoopVariant.CVM, ClosedLoopVariant.NONE)
    if any(variant not in summaries for variant in needed):
        return []
    gat, cvm, static = (summaries[v] for v in needed)
    collision_max, success_min = GOALS.closed_loop_collision_max, GOALS.closed_loop_success_min
    where = f'closed loop ({crowd.option}): stochastic GAT'

    def beats(metric: Callable[[ClosedLoopSummary], MeanInterval | None], name: str, unit: str) -> GoalCheck:
        values = [metric(s) for s in (gat, cvm, static)]
        if any(v is None or not v.finite for v in values):
            return GoalCheck(f'{where} beats CVM and static on {name}, intervals apart', 'not measured', None)
        ours, *others = values
        shown = ' vs '.join(
            f'{label} {_scaled(v, unit)}' for label, v in zip(('GAT', 'CVM', 'static'), values, strict=True)
        )
        return GoalCheck(f'{where} beats CVM and static on {name}, 95 % intervals apart', shown,
                         all(ours.high < other.low for other in others))

    return [
        GoalCheck(f'{where} collisions ≤ {100 * collision_max:g} %', _scaled(gat.collision, '%'),
                  gat.collision.mean <= collision_max),
        GoalCheck(f'{where} success ≥ {100 * success_min:g} %', _scaled(gat.success, '%'),
                  gat.success.mean >= success_min),
        beats(lambda s: s.collision, 'collisions', '%'),
        beats(lambda s: s.intimate_time, 'intimate-space time', 's'),
    ]


def _scaled(value: MeanInterval, unit: str) -> str:
    """'5.0 % [0.9, 23.6]' or '1.20 s [0.8, 1.6]'."""
    if unit == '%':
        return f'{100 * value.mean:.1f} % [{100 * value.low:.1f}, {100 * value.high:.1f}]'
    return f'{value.mean:.2f} {unit} [{value.low:.2f}, {value.high:.2f}]'


def closed_loop_goals(results: ReportResults) -> list[GoalCheck]:
    """``closed_loop_goal_checks`` on the goal crowd with SLAM perception (none if it was not run)."""
    table = closed_loop_table(results, 'slam', GOAL_CROWD)
    return [] if table is None else closed_loop_goal_checks({v: r.summary for v, r in table.runs.items()})


def forecast_cost_goal(results: ReportResults) -> GoalCheck | None:
    if results.cost is None:
        return None
    p95, bound, speed = results.cost.crowds[15].forecast.p95, GOALS.forecast_p95_ms, results.cost.speed
    # the verdict is this host's at this hour: its speed beside the figure (it varied 5x in Python across sessions)
    host = '' if speed is None else f' (host: Python loop {speed.python_ms:.1f} ms, {speed.gemm_gflops:.0f} GFLOP/s)'
    return GoalCheck(f'stochastic forecast, 15 pedestrians x 32 samples x 20 steps, p95 ≤ {bound:g} ms',
                     f'{p95:.1f} ms{host}', p95 <= bound)


def goal_checks(results: ReportResults) -> list[GoalCheck]:
    """Each goal of the learned-prior work with the figure of this report that decides it."""
    checks = [prediction_goal(results, m, h) for m in (Method.GAT_STOCHASTIC, Method.GAT) for h in HORIZONS]
    checks += [coverage_goal(results, level, h) for level in GOALS.coverage_levels for h in HORIZONS]
    cvm = None if results.table1 is None or Method.CVM not in results.table1 else results.table1[Method.CVM]
    high = math.inf if cvm is None or cvm.summary.online is None else cvm.summary.online.lm_rmse.high
    for method in (Method.GAT, Method.GAT_STOCHASTIC):
        goal = f'{method.label} LM RMSE, full sensing, no worse than CVM (≤ its upper 95 % bound)'
        checks.append(_check(goal, _mean(results.table1, method, online_lm_rmse), lambda v: v <= high, 'm'))
    bound = GOALS.degraded_lm_vs_cvm
    degraded = ratio_to_cvm(results.degraded, Method.GAT_STOCHASTIC, online_lm_rmse)
    checks.append(_check(f'stochastic GAT LM RMSE, degraded sensing, ≤ {bound} × CVM', degraded, lambda r: r <= bound))
    # issue 14 states the goal on the metric that counts the undetected steps, where the prior alone carries a track
    undetected = ratio_to_cvm(results.degraded, Method.GAT_STOCHASTIC, online_lm_rmse_undetected)
    label = f'stochastic GAT LM RMSE of tracked, undetected pedestrians, degraded sensing, ≤ {bound} × CVM'
    checks.append(_check(label, undetected, lambda r: r <= bound))
    checks += closed_loop_goals(results)
    vs_cvm, best_of_20 = ethucy_goals(results)
    checks += vs_cvm + best_of_20
    checks += [check for check in (forecast_cost_goal(results),) if check is not None]
    if results.tracking:
        from dynoslam_experiments.report_tracking import tracking_goal_checks

        checks += tracking_goal_checks(results.tracking)
    if results.forecasts:
        from dynoslam_experiments.report_forecasts import forecast_goal_checks

        checks += forecast_goal_checks(results.forecasts)
    if results.calibration:
        from dynoslam_experiments.report_calibration import calibration_goal_checks

        checks += calibration_goal_checks(results.calibration)
    return checks


def goal_rows(results: ReportResults) -> list[list[str]]:
    """The goal table's rows."""
    return [check.row() for check in goal_checks(results)]


# -- discussion and headline --------------------------------------------------------------------------------


class Confidence(enum.StrEnum):
    """Verdicts on the coverage of a k-sigma ellipse against the Gaussian ideal (within ``coverage_tolerance``)."""

    CALIBRATED = 'calibrated'
    OVERCONFIDENT = 'overconfident'  # too few truths inside: ellipses too small
    UNDERCONFIDENT = 'underconfident'


def calibration_verdict(level: int, share: float) -> Confidence:
    ideal = IDEAL_COVERAGE[level]
    if share < ideal - GOALS.coverage_tolerance:
        return Confidence.OVERCONFIDENT
    return Confidence.UNDERCONFIDENT if share > ideal + GOALS.coverage_tolerance else Confidence.CALIBRATED


def _levels_phrase(levels: list[int]) -> str:
    if not levels:
        return 'at no level'
    if len(levels) == len(SIGMA_LEVELS):
        return 'at every level'
    return 'at ' + ' and '.join(f'{k}σ' for k in levels) + ' only'


def accuracy_verdict(mean: MeanInterval, paper: float) -> str:
    """'beat' if the whole interval lies below the paper's figure, 'worse than' if above, else 'matched'."""
    return 'beat' if mean.high < paper else 'worse than' if mean.low > paper else 'matched'


def discussion(results: ReportResults) -> list[str]:
    """Where we match the paper, beat it, or do not: statements computed from the results."""
    lines = []
    table1 = results.table1
    if table1:
        windowed = table1[Method.CVM].summary.windowed
        paper = PAPER_TABLE_I[Method.CVM].robot_rmse
        if windowed is not None and windowed.robot_rmse.finite:
            robot = windowed.robot_rmse
            verdict = accuracy_verdict(robot, paper)
            why = (
                ": the paper's figure is mostly the 100 non-converged Adam steps of its code and its 0.1/0.11 s time "
                'bug (of the reference code), not a limit of the method.'
                if verdict == 'beat'
                else '.'
            )
            lines.append(
                f'- **Estimation accuracy ({verdict} the paper).** Solved exactly (GTSAM, Levenberg–Marquardt per '
                f'window) the same windowed protocol gives a robot RMSE of {robot.mean:.3f} m '
                f'[{robot.low:.3f}, {robot.high:.3f}] where the paper reports {paper:.3f} m{why}'
            )
    for runs, name in ((results.table1, 'full sensing'), (results.degraded, 'degraded sensing')):
        for method in (Method.GAT, Method.GAT_STOCHASTIC, Method.GAT_FLOW):
            lm = ratio_to_cvm(runs, method, online_lm_rmse)
            pred = ratio_to_cvm(runs, method, online_pred_rmse(Horizon.TWO_S))
            if lm is None or pred is None:
                continue
            verdict = (
                'better than' if pred < 1 - AGREEMENT_BAND else 'no better than' if pred < 1 + AGREEMENT_BAND
                else 'worse than'
            )
            goal = ''
            if runs is results.table1 and method is not Method.GAT_FLOW:  # the goals: full sensing, shipped priors
                met = prediction_goal(results, method, Horizon.TWO_S).verdict
                goal = f'; goal ≤ {prediction_bound(method)} × CVM: {met}'
            if method is Method.GAT_FLOW:
                goal += flow_against_stochastic(runs)
            lines.append(
                f'- **{method.label}, {name}.** Pred RMSE at 2 s {pred:.2f} × CVM ({verdict} CVM{goal}); LM RMSE '
                f'{lm:.2f} × CVM.'
            )
    for runs, name in ((results.table1, 'full sensing'), (results.degraded, 'degraded sensing')):
        summary = None if runs is None or Method.CVM not in runs else runs[Method.CVM].summary
        parts = []
        for label, nees, dof in (('robot', summary and summary.robot_nees, 3),
                                 ('pedestrian', summary and summary.pedestrian_nees, 2)):
            if nees is not None and math.isfinite(nees.pooled):
                low, high = nees.bounds95
                parts.append(f'{label} {nees.pooled:.2f} = {nees.pooled / dof:.1f} × its {dof} dof '
                             f'({nees.verdict}, bounds [{low:.2f}, {high:.2f}])')
        if parts:
            lines.append(f'- **Filter consistency, CVM prior, {name}.** Pooled NEES {"; ".join(parts)}: see 3a for '
                         'every method and what the bounds mean.')
    if table1 and Method.GAT_STOCHASTIC in table1:
        calibration = table1[Method.GAT_STOCHASTIC].summary.calibration.get(Horizon.TWO_S)
        if calibration is not None and all(calibration.coverage[k].finite for k in SIGMA_LEVELS):
            verdicts = {k: calibration_verdict(k, calibration.coverage[k].mean) for k in SIGMA_LEVELS}
            levels = ', '.join(
                f'{k}σ {100 * calibration.coverage[k].mean:.1f} % (ideal {100 * IDEAL_COVERAGE[k]:.1f} %, '
                f'{verdicts[k]})'
                for k in SIGMA_LEVELS
            )
            calibrated = [k for k in SIGMA_LEVELS if verdicts[k] == Confidence.CALIBRATED]
            lines.append(
                f"- **Calibration.** The stochastic GAT's ellipses at 2 s from the SLAM estimates hold {levels} of "
                f'the true positions: calibrated (within ±{100 * GOALS.coverage_tolerance:.0f} points) '
                f'{_levels_phrase(calibrated)}. The paper gives no calibration.'
            )
    if results.calibration:
        from dynoslam_experiments.report_calibration import calibration_discussion

        lines += calibration_discussion(results.calibration)
    lines.append(
        "- **Windowed protocol with learned priors: not run.** The windowed solver is the paper's protocol with its "
        'own CV factor; a learned prior needs forecasts from estimates, which only the online run provides without '
        'reading ground truth (the reference feeds ground-truth histories here).'
    )
    return lines


def _input_options(settings: ReportSettings) -> str:
    """The command line's inputs that other commands wrote (graph-eval, tracking and forecast pages' JSON)."""
    parts = [] if settings.graph_eval is None else [f'--graph-eval {settings.graph_eval}']
    for option, paths in (('--tracking-eval', settings.tracking_eval), ('--forecast-eval', settings.forecast_eval),
                          ('--calibration-eval', settings.calibration_eval)):
        if paths:
            parts.append(f'{option} {" ".join(str(path) for path in paths)}')
    return ''.join(f' {part}' for part in parts)


def ethucy_goals(results: ReportResults) -> tuple[list[GoalCheck], list[GoalCheck]]:
    """The ETH/UCY goals: the deterministic GAT's ADE and FDE against CVM, the stochastic GAT's best of 20 ADE and
    FDE (each list empty when its runs are missing)."""
    runs = results.ethucy or {}
    gat, stochastic, cvm_run = (runs.get(m) for m in (Method.GAT, Method.GAT_STOCHASTIC, Method.CVM))
    vs_cvm, best_of_20 = [], []
    if gat and gat.result and cvm_run and cvm_run.result:
        model, reference = gat.result.average, cvm_run.result.average
        for name, value, bound in (('ADE', model.ade / reference.ade, GOALS.ethucy.ade_vs_cvm),
                                   ('FDE', model.fde / reference.fde, GOALS.ethucy.fde_vs_cvm)):
            vs_cvm.append(_check(f'ETH/UCY deterministic GAT {name} ≤ {bound} × CVM', value, lambda r, b=bound: r <= b))
    if stochastic and stochastic.result:
        average = stochastic.result.average
        for name, value, bound in (('ADE', average.best_ade, GOALS.ethucy.best_ade),
                                   ('FDE', average.best_fde, GOALS.ethucy.best_fde)):
            best_of_20.append(_check(f'ETH/UCY best of 20 {name} ≤ {bound} m', value, lambda v, b=bound: v <= b, 'm'))
    return vs_cvm, best_of_20


def _ethucy_headline(results: ReportResults) -> str | None:
    """ETH/UCY in one line: the deterministic GAT against CVM, the sampling models' best of 20, with the verdicts
    of ``ethucy_goals``."""
    vs_cvm, best_of_20 = ethucy_goals(results)
    if not (vs_cvm and best_of_20):
        return None
    runs, goals = results.ethucy, GOALS.ethucy
    ade, best_met = vs_cvm[0], all(check.met for check in best_of_20)
    best, flow = runs[Method.GAT_STOCHASTIC].result.average, runs.get(Method.GAT_FLOW)
    text = (f'- ETH/UCY, leave one scene out: deterministic GAT ADE {ade.measured} CVM (goal ≤ {goals.ade_vs_cvm} ×: '
            f'{ade.verdict}); stochastic GAT best of 20 {best.best_ade:.3f} / '
            f'{best.best_fde:.3f} m (goal ≤ {goals.best_ade} / {goals.best_fde} m: {"yes" if best_met else "no"})')
    if flow and flow.result and flow.result.average.best_ade is not None:
        text += f', flow-matching GAT {flow.result.average.best_ade:.3f} / {flow.result.average.best_fde:.3f} m'
    return text + '.'


def headline(results: ReportResults) -> list[str]:
    """The few numbers README shows, with the verdicts of the goals they decide."""
    lines = []
    table1 = results.table1
    if table1:
        cvm, stochastic = table1[Method.CVM].summary, table1[Method.GAT_STOCHASTIC].summary
        paper = PAPER_TABLE_I[Method.CVM]
        robot = None if cvm.windowed is None else cvm.windowed.robot_rmse
        lm = None if cvm.windowed is None else cvm.windowed.lm_rmse
        lines.append(
            f'- Windowed robot RMSE {_cell(robot, 3, False)} m with CVM (paper {paper.robot_rmse:.3f} m), LM RMSE '
            f'{_cell(lm, 3, False)} m (paper {paper.lm_rmse:.3f} m).'
        )
        ratio = ratio_to_cvm(table1, Method.GAT_STOCHASTIC, online_pred_rmse(Horizon.TWO_S))
        if ratio is not None:
            rmse_goal = prediction_goal(results, Method.GAT_STOCHASTIC, Horizon.TWO_S)
            coverage_check = coverage_goal(results, 2, Horizon.TWO_S)
            lines.append(
                f'- Online forecasts from the SLAM estimates, Pred RMSE at 2 s: stochastic GAT '
                f'{_cell(online_pred_rmse(Horizon.TWO_S)(stochastic), 3, False)} m, {ratio:.2f} × CVM (goal ≤ '
                f'{GOALS.stochastic_gat_pred_vs_cvm} × CVM: {rmse_goal.verdict}); 2σ coverage '
                f'{_percent(coverage(2, Horizon.TWO_S)(stochastic))} (ideal {100 * IDEAL_COVERAGE[2]:.1f} ± '
                f'{100 * GOALS.coverage_tolerance:.0f} %: {coverage_check.verdict}).'
            )
    if results.forecasts:
        from dynoslam_experiments.report_forecasts import forecast_headline

        line = forecast_headline(results.forecasts)
        lines += [] if line is None else [line]
    lines += [] if (line := _ethucy_headline(results)) is None else [line]
    if results.calibration:
        from dynoslam_experiments.report_calibration import calibration_headline

        lines += calibration_headline(results.calibration)
    table = closed_loop_table(results, 'slam', GOAL_CROWD)
    checks = closed_loop_goals(results)
    if table is not None and checks:
        gat, cvm_loop, static = (table.runs[v].summary for v in (
            ClosedLoopVariant.GAT_STOCHASTIC, ClosedLoopVariant.CVM, ClosedLoopVariant.NONE))
        met = sum(bool(c.met) for c in checks)
        lines.append(
            f'- Closed loop, {GOAL_CROWD.label}, SLAM perception, {results.settings.closed_loop_episodes} held-out '
            f'episodes: collisions {_percent(gat.collision)} with stochastic-GAT forecasts, '
            f'{_percent(cvm_loop.collision)} with CVM, {_percent(static.collision)} static; success '
            f'{_percent(gat.success)} / {_percent(cvm_loop.success)} / {_percent(static.success)}; closed-loop goals '
            f'met: {met} of {len(checks)}.'
        )
    cost_check = forecast_cost_goal(results)
    if results.cost is not None and cost_check is not None:
        crowd, speed = results.cost.crowds[15], results.cost.speed
        host = '' if speed is None else (
            f' on a host whose fixed Python loop took {speed.python_ms:.1f} ms (speed_probe: the shared host\'s speed '
            'varies between sessions, and the latencies with it)')
        lines.append(
            f'- Cost with 15 pedestrians: backend update p95 {crowd.backend.p95:.1f} ms, stochastic forecast p95 '
            f'{crowd.forecast.p95:.1f} ms (goal ≤ {GOALS.forecast_p95_ms:g} ms: {cost_check.verdict}), MPC solve p95 '
            f'{crowd.mpc.p95:.1f} ms{host}.'
        )
    return lines


# -- the page -----------------------------------------------------------------------------------------------


def graph_section(result: dict[str, Any]) -> list[str]:
    """Section 4b: ``dynoslam graph-eval``'s run of the node graph beside the in-process loop on the same seeds."""
    from dynoslam_experiments.graph_scoring import comparison_table, paired_gap

    first, last = result['seeds']
    verdicts = [f'- {name}: **{verdict}**' for name, verdict in result['goals'].items()]
    if result.get('in_process_per_episode'):  # graph-eval from Dec 24 on keeps the in-process episodes
        verdicts += ['', 'Seed by seed:', '',
                     *paired_gap(result['per_episode'], result['in_process_per_episode']).describe()]
    return [
        '## 4b. Through the ROS graph (processes, DDS, real time) beside the in-process loop',
        '',
        f"`dynoslam graph-eval --episodes {result['episodes']} --seed {first} --model {result['model']}`: each "
        f"held-out seed {first}–{last} run as a user runs it (`dynoslam launch --record`, one process per node, "
        f"rate {result['rate']}) and scored from its bag, then the in-process closed loop with SLAM perception and "
        'the same model on the same seeds. Rates with Wilson 95 % intervals.',
        '',
        comparison_table(result['graph'], result.get('in_process')),
        '',
        *verdicts,
        '',
    ]


def _section_times(results: ReportResults) -> list[str]:
    """A line saying when each section ran, when they did not all run in one go (``dynoslam report --reuse``)."""
    if len(set(results.written.values())) < 2:
        return []
    runs = [f'- {section.value}: {stamp}' for section, stamp in sorted(results.written.items())]
    return ['Sections were run at different times (`--reuse`), with the same settings (a section whose rows ran '
            'apart, `--methods`, lists each run):', '', *runs, '']


def render(results: ReportResults, figures: Sequence[FigureFile], cards: Sequence[ModelCard], written: str) -> str:
    """The Markdown page; ``written`` is the time stamp it shows."""
    settings, host = results.settings, results.machine
    wall = results.wall_time_s
    parts = [
        '# Results',
        '',
        f'Written by `dynoslam report --data {settings.data} --episodes {settings.episodes} '
        f'--closed-loop-episodes {settings.closed_loop_episodes} --closed-loop-crowds '
        f'{" ".join(c.option for c in settings.closed_loop_crowds)} --closed-loop-perceptions '
        f'{" ".join(settings.closed_loop_perceptions)} --closed-loop-seed {settings.closed_loop_seed} '
        f'--workers {settings.workers}{" " + settings.engine.options if settings.engine.options else ""}'
        f'{_input_options(settings)}` on '
        f'{written} in '
        f'{wall.get("total", 0.0) / 60:.1f} min on {host.processor} ({host.cpus} cores, Python {host.python}); do '
        f'not edit by hand. Means over episodes with 95 % intervals; test split of the dataset, shipped weights. The '
        f"paper's numbers are quoted from its Table I.",
        '',
        *_section_times(results),
    ]
    if results.table1 is not None:
        parts += [
            '## 1. Table I, full sensing (360°, no misses)',
            '',
            "### Windowed protocol (the paper's: 20-step windows anchored at the true first pose)",
            '',
            _backend_table(results.table1, windowed=True),
            '',
            'Learned priors have no windowed run (see the discussion).',
            '',
            '### Online protocol (what a robot gets: filtered estimates, forecasts from them)',
            '',
            _backend_table(results.table1, windowed=False),
            '',
        ]
    if results.forecasts:
        from dynoslam_experiments.report_forecasts import forecasts_section

        parts += forecasts_section(results.forecasts)
    if results.degraded is not None:
        parts += [
            '## 2. Degraded sensing (120° field of view, 30 % misses), online',
            '',
            _backend_table(results.degraded, windowed=False),
            '',
        ]
    if results.tracking:
        from dynoslam_experiments.report_tracking import tracking_section

        parts += tracking_section(results.tracking)
    if results.table1 is not None or results.degraded is not None:
        parts += [
            '## 3. Forecast calibration (online, from the SLAM estimates)',
            '',
            'The "no kinematic factor" rows are CVM extrapolations of its estimates (as in Table I); the MLP and '
            'the deterministic GAT give no covariance and have no row.',
            '',
            _calibration_table(results),
            '',
            '## 3a. Filter consistency (NEES, online, filtered estimates)',
            '',
            NEES_EXPLANATION,
            '',
            _nees_table(results),
            '',
        ]
    parts += ['## 3b. Offline forecasts of the shipped models on the test split (their model cards)', '',
              *_card_sources(cards), '', '### From true histories', '', _card_table(cards, 'test'), '']
    if any('test_estimated' in card.splits for card in cards):
        parts += ["### From the backend's estimates (windows cut as the online forecaster sees them)", '',
                  _card_table(cards, 'test_estimated'), '']
    if results.calibration:
        from dynoslam_experiments.report_calibration import calibration_section

        parts += calibration_section(results.calibration)
    if results.closed_loop is not None:
        parts += [
            '## 4. Closed loop on held-out seeds',
            '',
            f'{settings.closed_loop_episodes} episodes per forecaster and crowd, seeds {settings.closed_loop_seed}–'
            f'{settings.closed_loop_seed + settings.closed_loop_episodes - 1} (`HELD_OUT_FIRST_SEED` = '
            f'{HELD_OUT_FIRST_SEED}, dynoslam_common/seeds.py: the shipped models were trained on seeds '
            f'{TRAIN_SEEDS.start}–{TRAIN_SEEDS.stop - 1} and selected on {TEST_SEEDS.start}–{TEST_SEEDS.stop - 1}; no '
            'closed-loop episode is one of them). Every forecaster plans with the same MPC; rates with Wilson 95 % '
            'intervals, the other columns means with Student-t 95 % intervals over episodes.',
            '',
            *CLOSED_LOOP_DEFINITIONS,
            '',
        ]
        for perception in settings.closed_loop_perceptions:
            name = 'SLAM perception (the backend\'s estimates)' if perception == 'slam' else (
                'ground-truth perception (true states within sensor range)')
            parts += [f'### {name}', '']
            for table in results.closed_loop:
                if table.perception == perception:
                    parts += [f'#### {table.crowd.label}', '', _closed_loop_table(table.runs), '']
    if results.graph_eval is not None:
        parts += graph_section(results.graph_eval)
    if results.ethucy is not None:
        parts += [
            '## 5. ETH/UCY, leave one scene out (8 observed, 12 predicted at 2.5 Hz), ADE / FDE [m]',
            '',
            _ethucy_table(results.ethucy),
            '',
        ]
    if results.cost is not None:
        load = results.cost.load_average_1min_before
        parts += ['## 6. Cost (one core per process)', '',
                  f'Load average over the minute before: {load:.2f} (on 2 cores; more than 1 means another process '
                  'was competing for them).', *_speed_line(results.cost), '', _cost_table(results.cost, results.table1),
                  '']
    if figures:
        parts += ['## Figures', '']
        parts += [f'![{f.caption}](figures/{f.name})\n\n*{f.caption}*\n' for f in figures]
    parts += ['## Goals of the learned-prior work, checked', '',
              _table(['goal', 'measured', 'met'], goal_rows(results)), '']
    parts += ['## Discussion', '', *discussion(results), '']
    parts += ['## Wall time', '', _table(['part', 'minutes'], [[k, f'{v / 60:.1f}'] for k, v in wall.items()]), '']
    return '\n'.join(parts)
