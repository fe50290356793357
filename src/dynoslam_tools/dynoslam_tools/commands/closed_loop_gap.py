"""``dynoslam closed-loop-gap``: the success rate of one closed-loop run against a reference run on the same
seeds, paired per seed (``closed_loop.success_gap``), with the goal's verdict.

Reads the ``.json`` that ``dynoslam closed-loop --write FILE.md`` writes beside its page (the whole
``ClosedLoopRun``: its experiment and the seeds that failed). Why paired: both runs fail the hard seeds, so the
interval of the per-seed difference is much narrower than the two rates' intervals side by side. The runs must
differ only in what is compared (perception, association, forecasts, confidence): a different scenario, crowd,
posts or command delay is refused, as their seeds would not be the same episodes.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import fields
from pathlib import Path
from typing import Any

from dynoslam_common.records import from_json
from dynoslam_experiments.closed_loop import SUCCESS_WITHIN, SuccessGap, success_by_seed, success_gap
from dynoslam_experiments.run_results import ClosedLoopRun
from dynoslam_experiments.runs import ClosedLoopExperiment
from dynoslam_tools.arguments import probability
from dynoslam_tools.overrides import UsageError

HELP = 'success of a closed-loop run against a reference on the same seeds, paired per seed, with the verdict'
COMPARED = ('perception', 'association', 'predictor', 'mean_only', 'confidence')
"""``ClosedLoopExperiment`` fields the two runs may differ in; the rest (scenario, crowd, posts, command delay)
make the episodes, and the engine, workers and episode count do not change a seed's outcome."""
NOT_EPISODE = ('workers', 'engine', 'episodes', 'seed')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``dynoslam closed-loop-gap``."""
    parser.add_argument('run', type=Path, metavar='RUN.json', help='closed-loop run (closed-loop --write beside)')
    parser.add_argument('--reference', type=Path, required=True, metavar='REFERENCE.json',
                        help='the run it is measured against (e.g. ground-truth perception)')
    parser.add_argument('--within', type=probability, default=SUCCESS_WITHIN,
                        help='the goal: success at most this far below the reference (default 0.01, 1 point)')
    parser.add_argument('--write', type=Path, metavar='FILE.md', help='also write the result as a Markdown page')
    parser.add_argument('--json', action='store_true')


def load_run(path: Path) -> ClosedLoopRun:
    """A ``ClosedLoopRun`` from the JSON ``closed-loop --write`` wrote, or a usage error saying what is wrong."""
    try:
        return from_json(ClosedLoopRun, json.loads(path.read_text()))
    except FileNotFoundError:
        raise UsageError(f'{path}: no such file (closed-loop --write FILE.md writes FILE.json beside)') from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as error:
        raise UsageError(f'{path}: not a closed-loop run ({type(error).__name__}: {error})') from None


def episode_differences(run: ClosedLoopExperiment, reference: ClosedLoopExperiment) -> list[str]:
    """The fields that make the episodes and differ between two experiments ("name: a vs b")."""
    skipped = {*COMPARED, *NOT_EPISODE}
    return [
        f'{f.name}: {getattr(run, f.name)} vs {getattr(reference, f.name)}'
        for f in fields(ClosedLoopExperiment)
        if f.name not in skipped and getattr(run, f.name) != getattr(reference, f.name)
    ]


def describe(run: ClosedLoopRun) -> str:
    """One line naming what a run compared: perception, association, forecasts."""
    experiment = run.experiment
    association = ' without ids' if experiment.association == 'none' else ''
    means = ' (means only)' if experiment.mean_only else ''
    return f'{experiment.perception}{association}, {experiment.predictor} forecasts{means}'


def gap_of(run: ClosedLoopRun, reference: ClosedLoopRun, within: float) -> SuccessGap:
    """The paired gap of two runs of the same episodes."""
    differences = episode_differences(run.experiment, reference.experiment)
    if differences:
        raise UsageError('the runs are not of the same episodes: ' + '; '.join(differences))
    run_seeds, reference_seeds = (range(r.seeds[0], r.seeds[1] + 1) for r in (run, reference))
    try:
        return success_gap(
            success_by_seed(run.summary, run_seeds), success_by_seed(reference.summary, reference_seeds), within
        )
    except ValueError as error:  # success_gap's: no seed in common
        raise UsageError(f'{error}: {run.seeds} and {reference.seeds}') from None


def run(args: argparse.Namespace) -> dict[str, Any]:
    """The gap as the page's rows."""
    measured, reference = load_run(args.run), load_run(args.reference)
    gap = gap_of(measured, reference, args.within)
    difference = gap.difference
    return {
        'run': f'{args.run} ({describe(measured)})',
        'reference': f'{args.reference} ({describe(reference)})',
        'seeds in common': gap.seeds,
        'success': f'{measured.summary.success.mean:.3f}',
        'reference success': f'{reference.summary.success.mean:.3f}',
        'difference, paired per seed [points]': f'{100 * difference.mean:+.1f}',
        'its 95 % interval [points]': f'[{100 * difference.low:+.1f}, {100 * difference.high:+.1f}]',
        'only the reference succeeded': gap.only_reference,
        'only the run succeeded': gap.only_perception,
        'goal': f'at most {100 * gap.within:g} point(s) below the reference',
        'verdict': gap.verdict.value,
    }
