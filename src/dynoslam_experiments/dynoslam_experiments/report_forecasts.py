"""The report's section on the forecasts of the node graph's default pipeline: the backend on its own CVM prior,
the motion predictor forecasting its estimates. From the JSON that ``dynoslam evaluate --prior cvm --forecaster M
--write FILE.md`` writes beside its page (FILE.json), one per forecaster and sensing.

Why a section of its own: table 1's learned rows feed each forecast's first step back into the backend as its
velocity prior, which changes the estimates every later forecast starts from, so table 1 compares forecasts
of different estimates. In the graph the backend keeps its CVM prior by default (``dynamic_slam.motion_prior:
cvm``); here every forecaster sees the same estimates, those of the CVM row, which the table checks (identical
robot RMSE), so the ratios to CVM are of forecasts of the same states.

Pure: typed runs in, Markdown out; the goals' verdicts are computed here from the numbers and ``GOALS``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

from dynoslam_common.metrics import IDEAL_COVERAGE, SIGMA_LEVELS, MeanInterval
from dynoslam_common.records import from_json
from dynoslam_experiments.report_page import GoalCheck, _cell, _table
from dynoslam_experiments.report_references import GOALS, Method
from dynoslam_experiments.report_tracking import goal_line, sensing_label
from dynoslam_experiments.run_results import BackendRun
from dynoslam_experiments.slam_evaluation import HORIZONS, BackendSummary, Horizon

DEFAULT_PRIOR = 'cvm'  # the backend's prior in the graph's default pipeline (dynamic_slam.yaml)
SAME_ESTIMATES_RTOL = 1e-9  # relative agreement of the runs' robot RMSE that shows the estimates are the same


def forecaster_of(run: BackendRun) -> Method:
    """The model whose forecasts ``run`` scored (CVM for the prior's own)."""
    return Method(run.experiment.forecaster or run.experiment.prior)


def load_forecast_run(path: Path) -> BackendRun:
    """An evaluate run from its FILE.json; refused unless the backend ran its CVM prior with online forecasts."""
    run = from_json(BackendRun, json.loads(path.read_text()))
    if run.experiment.prior != DEFAULT_PRIOR:
        raise ValueError(f'{path}: prior {run.experiment.prior!r}, not the graph\'s default {DEFAULT_PRIOR!r} '
                         '(dynoslam evaluate --prior cvm --forecaster M)')
    if run.summary.online_forecasts is None:
        raise ValueError(f'{path}: no online forecasts (dynoslam evaluate --protocol online)')
    return run


def by_sensing(runs: Sequence[BackendRun]) -> dict[str, dict[Method, BackendRun]]:
    """The runs grouped by sensing ('full', 'degraded', ...), then by forecaster (the last run of each wins)."""
    groups: dict[str, dict[Method, BackendRun]] = {}
    for run in runs:
        groups.setdefault(sensing_label(run), {})[forecaster_of(run)] = run
    return groups


def same_estimates(runs: dict[Method, BackendRun]) -> bool:
    """Whether every run of one sensing estimated the same states: the same seeds and robot RMSE (the backend is
    deterministic and ignores a forecaster's priors under its CVM prior)."""
    values = list(runs.values())
    if not values:
        return True
    first = values[0]
    for run in values[1:]:
        if run.seeds != first.seeds or run.summary.online is None or first.summary.online is None:
            return False
        if not math.isclose(run.summary.online.robot_rmse.mean, first.summary.online.robot_rmse.mean,
                            rel_tol=SAME_ESTIMATES_RTOL):
            return False
    return True


def pred_rmse(summary: BackendSummary, horizon: Horizon) -> MeanInterval | None:
    return None if summary.online_forecasts is None else summary.online_forecasts.rmse[horizon]


def ratio_to_cvm(runs: dict[Method, BackendRun], method: Method, horizon: Horizon) -> float | None:
    """``method``'s Pred RMSE over CVM's on the same estimates; None if either is missing."""
    if method not in runs or Method.CVM not in runs:
        return None
    value, reference = pred_rmse(runs[method].summary, horizon), pred_rmse(runs[Method.CVM].summary, horizon)
    return None if value is None or reference is None else value.mean / reference.mean


def _coverage_cell(summary: BackendSummary, horizon: Horizon) -> str:
    calibration = summary.calibration.get(horizon)
    if calibration is None:
        return '–'
    return ' / '.join(f'{100 * calibration.coverage[level].mean:.1f}' for level in SIGMA_LEVELS) + ' %'


def _nll_cell(summary: BackendSummary, horizon: Horizon) -> str:
    calibration = summary.calibration.get(horizon)
    return '–' if calibration is None else f'{calibration.nll.mean:.3f}'


def _rows(runs: dict[Method, BackendRun]) -> list[list[str]]:
    rows = []
    for method in sorted(runs, key=lambda m: list(Method).index(m)):
        summary = runs[method].summary
        ratios = [ratio_to_cvm(runs, method, h) for h in HORIZONS]
        rows.append([
            method.label,
            *(_cell(pred_rmse(summary, h)) for h in HORIZONS),
            *('–' if r is None else f'{r:.3f}' for r in ratios),
            *(_coverage_cell(summary, h) for h in HORIZONS),
            _nll_cell(summary, HORIZONS[-1]),
            _cell(None if summary.online is None else summary.online.robot_rmse, 4, interval=False),
        ])
    return rows


WHERE = "(online, the graph's default backend: CVM prior)"  # how the goal rows tell theirs from table 1's


def deciding_runs(runs: Sequence[BackendRun]) -> dict[Method, BackendRun]:
    """The full-sensing runs by forecaster, which decide the goals; none if they forecast different estimates."""
    full = by_sensing(runs).get('full', {})
    return full if same_estimates(full) else {}


def pred_rmse_check(full: dict[Method, BackendRun], horizon: Horizon) -> GoalCheck:
    """The stochastic GAT's Pred RMSE over CVM's at ``horizon`` against ``GOALS.stochastic_gat_pred_vs_cvm``."""
    bound = GOALS.stochastic_gat_pred_vs_cvm
    goal = f'stochastic GAT Pred RMSE {horizon.label} ≤ {bound} × CVM {WHERE}'
    ratio = ratio_to_cvm(full, Method.GAT_STOCHASTIC, horizon)
    return GoalCheck(goal, 'not run', None) if ratio is None else GoalCheck(goal, f'{ratio:.3f} ×', ratio <= bound)


def coverage_check(full: dict[Method, BackendRun], level: int, horizon: Horizon) -> GoalCheck:
    """The stochastic GAT's ``level``-sigma coverage at ``horizon`` within ``GOALS.coverage_tolerance`` of ideal."""
    ideal, tolerance = IDEAL_COVERAGE[level], GOALS.coverage_tolerance
    goal = f'stochastic GAT {level}σ coverage {horizon.label} = {100 * ideal:.1f} ± {100 * tolerance:.0f} % {WHERE}'
    run = full.get(Method.GAT_STOCHASTIC)
    calibration = None if run is None else run.summary.calibration.get(horizon)
    if calibration is None:
        return GoalCheck(goal, 'not run', None)
    share = calibration.coverage[level].mean
    return GoalCheck(goal, f'{100 * share:.1f} %', abs(share - ideal) <= tolerance)


def forecast_goal_checks(runs: Sequence[BackendRun]) -> list[GoalCheck]:
    """The forecast goals on the default pipeline, decided by the full-sensing runs: the stochastic GAT's Pred RMSE
    over CVM's at each horizon, its mean against the deterministic GAT's, its coverage at every level."""
    full = deciding_runs(runs)
    checks = [pred_rmse_check(full, horizon) for horizon in HORIZONS]
    goal = (f'stochastic GAT mean no worse than the deterministic GAT, Pred RMSE {HORIZONS[-1].label} ≤ its upper '
            f'95 % bound {WHERE}')
    if Method.GAT_STOCHASTIC in full and Method.GAT in full:
        stochastic, deterministic = (pred_rmse(full[m].summary, HORIZONS[-1]) for m in (Method.GAT_STOCHASTIC,
                                                                                        Method.GAT))
        shown = f'{stochastic.mean:.3f} vs {deterministic.mean:.3f} m (bound {deterministic.high:.3f})'
        checks.append(GoalCheck(goal, shown, stochastic.mean <= deterministic.high))
    else:
        checks.append(GoalCheck(goal, 'not run', None))
    checks += [coverage_check(full, level, horizon) for level in GOALS.coverage_levels for horizon in HORIZONS]
    return checks


def forecast_headline(runs: Sequence[BackendRun]) -> str | None:
    """README's line on the graph's forecasts (full sensing): the stochastic GAT's Pred RMSE at 2 s against CVM's
    on the same estimates and its 2-sigma coverage, with the goals' verdicts; None without those runs."""
    full, horizon = deciding_runs(runs), HORIZONS[-1]
    ratio = ratio_to_cvm(full, Method.GAT_STOCHASTIC, horizon)
    if ratio is None:
        return None
    summary = full[Method.GAT_STOCHASTIC].summary
    calibration = summary.calibration.get(horizon)
    coverage = ''
    if calibration is not None:
        coverage = (f'; 2σ coverage {100 * calibration.coverage[2].mean:.1f} % (ideal {100 * IDEAL_COVERAGE[2]:.1f} ± '
                    f'{100 * GOALS.coverage_tolerance:.0f} %: {coverage_check(full, 2, horizon).verdict})')
    return (f"- Forecasts of the graph's pipeline (the backend on its CVM prior, the predictor forecasting its "
            f'estimates), Pred RMSE at {horizon.label}: stochastic GAT {pred_rmse(summary, horizon).mean:.3f} m, '
            f'{ratio:.3f} × CVM on the same estimates (goal ≤ {GOALS.stochastic_gat_pred_vs_cvm} × CVM: '
            f'{pred_rmse_check(full, horizon).verdict}){coverage}.')


def forecasts_section(runs: Sequence[BackendRun]) -> list[str]:
    """Section 1b: a table per sensing, whether its rows share the estimates, then the goals."""
    horizons = [h.label for h in HORIZONS]
    parts = [
        "## 1b. Forecasts of the graph's default pipeline (the backend on its CVM prior)",
        '',
        'In the node graph the backend keeps its CVM prior (`dynamic_slam.motion_prior: cvm`) and the motion '
        'predictor forecasts its estimates for the planner. Table 1\'s learned rows instead feed each forecast\'s '
        'first step back as the backend\'s velocity prior, which changes the estimates the next forecasts start '
        'from; here every forecaster forecasts the same estimates, those of the CVM row '
        '(`dynoslam evaluate --prior cvm --forecaster M --protocol online`), so the ratios compare forecasts of the '
        'same states. The stochastic GAT\'s mean is its noise-free rollout, the deterministic GAT\'s forecast. '
        'Means over episodes with 95 % intervals; coverage of the 1σ / 2σ / 3σ ellipses (ideal '
        + ' / '.join(f'{100 * IDEAL_COVERAGE[level]:.1f}' for level in SIGMA_LEVELS) + ' %).',
        '',
    ]
    header = [
        'forecaster', *(f'Pred RMSE {h}' for h in horizons), *(f'× CVM {h}' for h in horizons),
        *(f'coverage {h}' for h in horizons), f'NLL {horizons[-1]}', 'robot RMSE [m] (same estimates)',
    ]
    for sensing, runs_of in by_sensing(runs).items():
        first = next(iter(runs_of.values()))
        low, high = first.seeds
        agree = 'yes' if same_estimates(runs_of) else '**no: the rows forecast different estimates**'
        parts += [
            f'### {sensing.capitalize()} sensing: {first.summary.episodes} episodes, seeds {low}–{high}',
            '',
            _table(header, _rows(runs_of)),
            '',
            f'Same estimates in every row: {agree}.',
            '',
        ]
    parts += ['Goals (full sensing):', '', *map(goal_line, forecast_goal_checks(runs)), '']
    return parts
