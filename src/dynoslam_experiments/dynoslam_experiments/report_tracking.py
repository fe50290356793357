"""The report's tracking section: the backend's own association (sensor without ids), from the JSON that
``dynoslam evaluate --association none --write FILE.md`` writes beside its page (FILE.json).

Pure: typed runs in, Markdown out; the goals' verdicts are computed here from the numbers and ``GOALS``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

from dynoslam_common.metrics import MeanInterval
from dynoslam_common.records import from_json
from dynoslam_experiments.report_page import GoalCheck, _table
from dynoslam_experiments.report_references import GOALS
from dynoslam_experiments.run_results import BackendRun
from dynoslam_experiments.runs import DEGRADED_SENSING, FULL_FIELD_OF_VIEW
from dynoslam_experiments.slam_evaluation import TrackingSummary


def load_tracking_run(path: Path) -> BackendRun:
    """An evaluate run from its FILE.json; a run with ids (no tracking) is refused."""
    run = from_json(BackendRun, json.loads(path.read_text()))
    if run.summary.tracking is None:
        raise ValueError(f'{path}: not a run without ids (dynoslam evaluate --association none)')
    return run


def sensing_label(run: BackendRun) -> str:
    """'full', 'degraded' (the report's degraded sensing) or the field of view and miss probability."""
    fov, miss = run.experiment.field_of_view, run.experiment.miss_probability
    if math.isclose(fov, FULL_FIELD_OF_VIEW) and miss == 0.0:
        return 'full'
    if math.isclose(fov, DEGRADED_SENSING['field_of_view']) and miss == DEGRADED_SENSING['miss_probability']:
        return 'degraded'
    return f'{math.degrees(fov):.0f}° field of view, {100 * miss:.0f} % misses'


def _cell(value: MeanInterval | float | None, digits: int = 3) -> str:
    if value is None:
        return '–'
    if isinstance(value, MeanInterval):
        if math.isnan(value.mean):
            return '–'
        return f'{value.mean:.{digits}f} [{value.low:.{digits}f}, {value.high:.{digits}f}]'
    return '–' if math.isnan(value) else f'{value:.{digits}f}'


def _rows(filtered: TrackingSummary, smoothed: TrackingSummary | None) -> list[list[str]]:
    def row(name: str, attribute: str, digits: int = 3) -> list[str]:
        cells = [_cell(getattr(summary, attribute), digits) if summary else '–' for summary in (filtered, smoothed)]
        return [name, *cells]

    ratio = filtered.robot_rmse_ratio
    return [
        row('MOTA', 'mota'),
        row('MOTA, errors and objects pooled over episodes', 'mota_pooled'),
        row('MOTA after the first second', 'mota_after_startup'),
        row('share of the errors made in the first second', 'startup_error_share', 2),
        row('MOTP [m]', 'motp'),
        row('ID switches per episode', 'id_switches', 2),
        row('false tracks per episode', 'false_tracks', 2),
        row('misses per episode (object-steps)', 'misses', 1),
        row('false positives per episode (track-steps)', 'false_positives', 1),
        row('association precision (detection links)', 'association_precision'),
        row('association recall (detection links)', 'association_recall'),
        row('robot RMSE without ids [m]', 'robot_rmse'),
        row('robot RMSE with the sensor\'s ids, same recordings [m]', 'robot_rmse_with_ids'),
        row('robot RMSE, without minus with ids, paired [m]', 'robot_rmse_difference', 4),
        ['robot RMSE ratio, without / with ids', _cell(ratio), '–'],
    ]


def tracking_goal_checks(runs: Sequence[BackendRun]) -> list[GoalCheck]:
    """The tracking goals, decided by the full-sensing run's filtered (causal) tracks; not run without one."""
    full = next((r for r in runs if sensing_label(r) == 'full'), None)
    tracking = None if full is None else full.summary.tracking
    goals = (
        f'MOTA without ids, full sensing, online ≥ {GOALS.tracking_mota_min}',
        f'ID switches per episode, full sensing ≤ {GOALS.tracking_id_switches_max:g}',
        f'robot RMSE without ids ≤ {GOALS.tracking_rmse_vs_ids_max} × with ids, full sensing',
    )
    if tracking is None:
        return [GoalCheck(goal, 'not run', None) for goal in goals]
    ratio = tracking.robot_rmse_ratio
    return [
        GoalCheck(goals[0], _cell(tracking.mota), tracking.mota.mean >= GOALS.tracking_mota_min),
        GoalCheck(goals[1], _cell(tracking.id_switches, 2),
                  tracking.id_switches.mean <= GOALS.tracking_id_switches_max),
        GoalCheck(goals[2], 'not run' if ratio is None else f'{ratio:.3f} ×',
                  None if ratio is None else ratio <= GOALS.tracking_rmse_vs_ids_max),
    ]


def goal_line(check: GoalCheck) -> str:
    """'- GOAL: MEASURED: **met**' (or **not met**, or not run)."""
    verdict = 'not run' if check.met is None else '**met**' if check.met else '**not met**'
    return f'- {check.goal}: {check.measured}: {verdict}'


def tracking_section(runs: Sequence[BackendRun]) -> list[str]:
    """Section 2b: a table per sensing (filtered and fixed-lag tracks side by side), then the goals."""
    parts = [
        '## 2b. Tracking without ids (the backend\'s own association)',
        '',
        'Detections without ids, associated by the backend (`dynoslam evaluate --association none`, online '
        'protocol, CVM prior). CLEAR-MOT (Bernardin and Stiefelhagen, 2008) against the pedestrians the sensor '
        'could see at each step (range and field of view), 0.5 m matching distance; "filtered" scores the tracks '
        'reported at each step as it happens, "fixed lag" the same steps as the window leaves them (2 s later, '
        'with the moving/static decision of then). Means over episodes with 95 % intervals. The robot RMSE '
        'with ids is the same recordings with the sensor\'s ids. The windowed protocol re-solves windows '
        'anchored at the true pose and has no association run.',
        '',
    ]
    for run in runs:
        tracking = run.summary.tracking
        if tracking is None:
            continue
        first, last = run.seeds
        parts += [
            f'### {sensing_label(run).capitalize()} sensing: {run.summary.episodes} episodes, seeds {first}–{last}',
            '',
            _table(['metric', 'filtered', 'fixed lag'], _rows(tracking, run.summary.smoothed_tracking)),
            '',
        ]
    parts += ['Goals (full sensing, filtered):', '', *map(goal_line, tracking_goal_checks(runs)), '']
    return parts
