"""``dynoslam compare``: sampling predictors side by side on the simulated dataset's test split, through the
``Predictor`` protocol (``scoring.score``): ADE/FDE of the mean, best of N, 1/2/3-sigma coverage, NLL and energy
score at the metric times, on true and (from the dataset's cache or the backend) estimated histories.

Both models see the same windows with the same seeds. The test split (seeds 5500-5999) is not trained or
validated on by any shipped simulated model (train 0-5499).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import torch

from dynoslam_common.models import ModelName
from dynoslam_experiments.dataset import load_trajectories
from dynoslam_experiments.estimated import ExtractionConfig, extract
from dynoslam_predictor.calibration import IDEAL, LEVELS, TOLERANCE
from dynoslam_predictor.evaluation import Windows
from dynoslam_predictor.models import WEIGHTS_DIR, load_predictor
from dynoslam_predictor.provenance import deterministic_torch, git_state, repository_root
from dynoslam_predictor.scoring import SampleScores, better, calibrated, score
from dynoslam_tools.arguments import invocation, positive_int, seed_ranges
from dynoslam_tools.commands.train import generated_seeds

HELP = 'sampling predictors side by side on the test split: ADE/FDE, best of N, coverage, NLL, energy score'
HISTORIES = ('true', 'estimated')
TIMES = (1.0, 2.0)  # [s] the metric times of the cards
HISTORY, HORIZON = 5, 20  # the shipped GAT's history and the cards' horizon
SIGMA, NONE = '\u03c3', '\u2013'  # the page's sigma and its dash for an empty cell


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``dynoslam compare``."""
    parser.add_argument('--data', type=Path, required=True, help='simulated dataset directory (dynoslam generate)')
    parser.add_argument('--models', nargs='+', type=ModelName.parse,
                        default=[ModelName.GAT_STOCHASTIC, ModelName.GAT_FLOW],
                        help='sampling models; the first is the reference of the "better" column')
    parser.add_argument('--weights', type=Path, default=WEIGHTS_DIR, help='weights directory (default: shipped)')
    parser.add_argument('--histories', nargs='+', choices=HISTORIES, default=list(HISTORIES))
    parser.add_argument('--windows', type=positive_int, default=3000, help='test windows, evenly spread')
    parser.add_argument('--samples', type=positive_int, default=20, help='samples per forecast (the cards: 20)')
    parser.add_argument('--seed', type=int, default=0, help='window row r is forecast with seed + r')
    parser.add_argument('--threads', type=positive_int, default=1, help='torch threads (default 1)')
    parser.add_argument('--workers', type=positive_int, default=1, help='processes estimating histories if not cached')
    parser.add_argument('--euler-steps', type=positive_int, nargs='*', default=[],
                        help="also score gat_flow with these Euler step counts (its card's count in the main table)")
    parser.add_argument('--variant-histories', choices=HISTORIES, default='estimated',
                        help='the history set the Euler-step variants are scored on')
    parser.add_argument('--write', dest='page', type=Path, metavar='FILE.md', help='write the comparison page')
    parser.add_argument('--json', action='store_true')


def _card(model: ModelName, weights: Path) -> dict:
    return json.loads((weights / f'{model.network}.json').read_text())


def model_lines(models: list[ModelName], weights: Path) -> list[str]:
    """Where each model's weights come from (their card), as table rows."""
    root = repository_root()
    inside = root is not None and weights.resolve().is_relative_to(root)
    where = str(weights.resolve().relative_to(root)) if inside else str(weights)
    note = '' if inside else ' (outside the repository: not shipped)'
    lines = ['| model | weights | card commit (clean) | trained on | steps (stopped by) | time budget |',
             '|---|---|---|---|---|---|']
    for model in models:
        card = _card(model, weights)
        provenance, data, training = card.get('provenance', {}), card['data'], card.get('training', {})
        budget = training.get('max_minutes')
        lines.append(
            f'| `{model}` | `{where}/{model.network}.pt`{note} | {str(provenance.get("commit"))[:10]} '
            f'({"no" if provenance.get("dirty") else "yes"}) | {data.get("histories")} histories, seeds '
            f'{data.get("train_seeds")} (validation {data.get("val_seeds")}) | {provenance.get("steps")} '
            f'({provenance.get("stopped_by")}) | {"off" if budget is None else f"{budget:g} min"} |'
        )
    return lines


ROWS: tuple[tuple[str, str | None, str], ...] = (
    ('ade', None, 'ADE of the mean [m]'),
    ('fde', None, 'FDE of the mean [m]'),
    ('best_ade', None, 'best-of-N ADE [m]'),
    ('best_fde', None, 'best-of-N FDE [m]'),
    *((metric, label, f'{name} at {label}') for label in ('1.0s', '2.0s') for metric, name in (
        ('rmse', 'RMSE of the mean [m]'),
        *((f'coverage_{k}', f'{k}{SIGMA} coverage (Gaussian {100 * IDEAL[k]:.1f} %)') for k in LEVELS),
        ('nll', 'NLL [nats]'),
        ('energy', 'energy score [m]'),
    )),
)


def table(results: list[SampleScores]) -> tuple[list[str], dict[str, int]]:
    """Markdown rows of the metrics of ``results`` side by side, the better of the first two per row, and how
    many rows each of the two wins."""
    names = [r.model for r in results]
    lines = ['| metric | ' + ' | '.join(f'`{n}`' for n in names) + ' | better |',
             '|---|' + '---|' * (len(names) + 1)]
    wins = {name: 0 for name in names[:2]}
    for metric, label, text in ROWS:
        values = [r.value(metric, label) for r in results]
        cells = [f'{100 * v:.1f} %' if metric.startswith('coverage_') else f'{v:.4f}' for v in values]
        verdict = NONE
        if len(results) >= 2:
            winner = better(metric, values[0], values[1])
            if winner >= 0:
                verdict = f'`{names[winner]}`'
                wins[names[winner]] += 1
            else:
                verdict = 'tie'
        lines.append(f'| {text} | ' + ' | '.join(cells) + f' | {verdict} |')
    lines.append('| sample-mean ADE [m] (not the forecast) | '
                 + ' | '.join(f'{r.sample_mean_ade:.4f}' for r in results) + f' | {NONE} |')
    return lines, wins


def calibration_lines(results: list[SampleScores]) -> list[str]:
    """Per model and metric time: which k-sigma levels are within the tolerance of the Gaussian's share."""
    levels = ' | '.join(f'{k}{SIGMA} within ±{100 * TOLERANCE:.0f} points' for k in LEVELS)
    lines = [f'| model | time | {levels} |',
             '|---|---|' + '---|' * len(LEVELS)]
    for result in results:
        for label, step in result.steps.items():
            met = calibrated(step)
            lines.append(f'| `{result.model}` | {label} | ' + ' | '.join(
                f'{"met" if met[k] else "not met"} ({100 * step.coverage[k]:.1f} %)' for k in LEVELS) + ' |')
    return lines


def run(args: argparse.Namespace) -> dict:
    """Score every model on every history set; write the page if asked."""
    load_before = os.getloadavg()[0]
    code = git_state()
    predictors = {model: load_predictor(model, args.weights, dt=0.1) for model in args.models}
    test_seeds = generated_seeds(args.data, 'test')
    sets = {}
    if 'true' in args.histories:
        sets['true'] = Windows(load_trajectories(args.data, 'test'), HISTORY, HORIZON)
    if 'estimated' in args.histories:
        sets['estimated'] = extract(args.data, test_seeds, ExtractionConfig(HISTORY, HORIZON), args.workers)
    results: dict[str, list[SampleScores]] = {}
    with deterministic_torch(args.threads), torch.inference_mode():
        for name, windows in sets.items():
            rows = windows.spread(args.windows)
            results[name] = []
            for model, predictor in predictors.items():
                print(f'[dynoslam compare] {model} on {len(rows)} {name}-history windows', file=sys.stderr, flush=True)
                results[name].append(score(predictor, windows, rows, TIMES, args.samples, args.seed, str(model)))
        variants = _euler_variants(args, predictors, sets)
    load_after = os.getloadavg()[0]
    summary = {
        'models': [str(m) for m in args.models],
        'test_seeds': seed_ranges(test_seeds),
        'commit': code.commit,
        'dirty': code.dirty,
        'load_average_1min': [load_before, load_after],
        'results': {name: [r.to_dict() for r in rs] for name, rs in results.items()},
        'flow_variants': {setting: r.to_dict() for setting, r in variants.items()},
    }
    if args.page is not None:
        args.page.parent.mkdir(parents=True, exist_ok=True)
        args.page.write_text(page(args, results, summary, variants))
    if not args.json:
        summary['results'] = {name: '\n'.join(table(rs)[0]) for name, rs in results.items()}
    return summary


def _euler_variants(args: argparse.Namespace, predictors: dict, sets: dict) -> dict[str, SampleScores]:
    """gat_flow's scores with each ``--euler-steps`` count (at its card's temperature) and with its card's count at
    temperature 1 (uncalibrated), on the ``--variant-histories`` windows."""
    flow = predictors.get(ModelName.GAT_FLOW)
    if flow is None or args.variant_histories not in sets:
        return {}
    windows, default, out = sets[args.variant_histories], (flow.euler_steps, flow.temperature), {}
    rows = windows.spread(args.windows)
    settings = [(steps, default[1]) for steps in args.euler_steps]
    if default[1] != 1.0:
        settings.append((default[0], 1.0))
    try:
        for steps, temperature in settings:
            label = f'K = {steps}, temperature {temperature:.3f}'
            print(f'[dynoslam compare] gat_flow with {label}', file=sys.stderr, flush=True)
            flow.euler_steps, flow.temperature = steps, temperature
            out[label] = score(flow, windows, rows, TIMES, args.samples, args.seed, f'gat_flow, {label}')
    finally:
        flow.euler_steps, flow.temperature = default
    return out


def flow_setting(args: argparse.Namespace) -> str:
    """The card's Euler steps and temperature of gat_flow, as text."""
    flow = _card(ModelName.GAT_FLOW, args.weights)['flow']
    return f'{flow["euler_steps"]}, temperature {flow.get("temperature", 1.0):.3f}'


def variant_lines(variants: dict[str, SampleScores], label: str = '2.0s') -> list[str]:
    """One row per sampling setting: the sample-based scores (the centre does not depend on it)."""
    lines = [f'| sampling | best-of-N ADE [m] | best-of-N FDE [m] | 1{SIGMA} / 2{SIGMA} / 3{SIGMA} coverage at '
             f'{label} | NLL at {label} [nats] | energy score at {label} [m] |', '|---|---|---|---|---|---|']
    for setting, result in variants.items():
        step = result.steps[label]
        coverage = ' / '.join(f'{100 * step.coverage[k]:.1f} %' for k in LEVELS)
        lines.append(f'| {setting} | {result.best_ade:.4f} | {result.best_fde:.4f} | {coverage} | {step.nll:.4f} | '
                     f'{step.energy:.4f} |')
    return lines


def page(args: argparse.Namespace, results: dict[str, list[SampleScores]], summary: dict,
         variants: dict[str, SampleScores] | None = None) -> str:
    """The comparison as a Markdown page."""
    words = invocation()
    command = ' '.join(['dynoslam', *words]) if words[:1] == ['compare'] else 'dynoslam compare'
    before, after = summary['load_average_1min']
    names = ' vs '.join(f'`{m}`' for m in summary['models'])
    lines = [
        f'# {names}: offline scores on the simulated test split',
        '',
        f'Written by `{command}` at commit {str(summary["commit"])[:10]} '
        f'({"modified tree" if summary["dirty"] else "clean tree"}); 1-min load average {before:.1f} at the start, '
        f'{after:.1f} at the end (2-core machine shared with other work; no timings on this page). '
        'Do not edit by hand.',
        '',
        f'Data: `{args.data.name}` test seeds {summary["test_seeds"]} (no model here trained or validated on them), '
        f'{args.windows} windows evenly spread over each set, every pedestrian whose last two positions are known '
        f'forecast {HORIZON} steps of 0.1 s with {args.samples} samples (window row r seeded r + {args.seed}, the same '
        'for every model), each known future step scored (`dynoslam_predictor.scoring`). True histories: the '
        "simulator's tracks; estimated: the backend's online estimates as the SLAM forecaster sees them (half the "
        'episodes with degraded sensing; docs/predictor.md). Coverage: share of truths inside the k-sigma ellipse '
        'of the published mean and covariance; NLL and energy score of that Gaussian; best of N: per forecast the '
        "sample with the smallest ADE (FDE). 'better': lower, or for coverage closer to the Gaussian's share.",
        '',
        '## Models',
        '',
        *model_lines(list(args.models), args.weights),
        '',
    ]
    for name, rs in results.items():
        rows, wins = table(rs)
        lines += [f'## {name.capitalize()} histories ({rs[0].pedestrians} forecasts in {rs[0].windows} windows)', '',
                  *rows, '']
        if len(wins) == 2:
            first, second = wins
            lines += [f'Rows won: `{first}` {wins[first]}, `{second}` {wins[second]} of {len(ROWS)}.', '']
        lines += ['Calibration (the project\'s goal: every level within '
                  f'±{100 * TOLERANCE:.0f} points of the Gaussian\'s share):', '', *calibration_lines(rs), '']
    if variants:
        lines += [f'## Sampling settings of `gat_flow` ({args.variant_histories} histories, same windows and seeds)',
                  '', f'The main tables use the card\'s Euler steps and temperature: K = {flow_setting(args)}.', '',
                  *variant_lines(variants), '']
    return '\n'.join(lines)
