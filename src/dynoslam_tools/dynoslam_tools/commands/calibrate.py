"""``dynoslam calibrate``: fit the stochastic predictor's covariance calibration on validation forecasts, store it
in the model card(s), and score it before/after on held-out forecasts (pages, reliability diagram).

Simulated (``--data sim``): calibration on generated episodes of the card's validation seeds
(``data.val_seeds``), test on held-out seeds (>= HELD_OUT_FIRST_SEED). ETH/UCY (``--data ethucy``): per
leave-one-scene-out fold, calibration on the fold's ``val/`` files (never the held-out scene), test on its
held-out scene, each fold's card calibrated on its own data.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Any

from dynoslam_common.seeds import HELD_OUT_FIRST_SEED
from dynoslam_tools.arguments import invocation, positive_int, without_option
from dynoslam_tools.arguments import parse_seed_ranges as _seed_range

HELP = "fit the stochastic predictor's covariance calibration (model card) and score it on held-out data"
SIM_STEPS = {'1.0s': 10, '2.0s': 20}  # dt 0.1 s
ETHUCY_STEPS = {'1.2s': 3, '2.0s': 5, '4.8s': 12}  # dt 0.4 s: 1 s is not on the grid, 1.2 s is the next step
METHODS = ('scale', 'axes', 'context', 'axes+context')
"""'scale': one factor per step; 'axes': per step one factor per ellipse axis; 'context': one factor per step times
the log-linear context scale; 'axes+context': both (``calibration.FitConfig``)."""
DEFAULT_METHOD = {'sim': 'axes+context', 'ethucy': 'axes'}
"""Chosen by the comparison on the pages (docs/results/calibration_*.md): on simulated held-out episodes the
context brings the NLL and the coverage closest; across ETH/UCY scenes the context scale learnt on the other
scenes does not transfer (NLL at 2 s 1.5 without it, 4.1 with it) and the axes alone do best."""


def fit_config(method: str):
    """The ``FitConfig`` of a method of METHODS."""
    from dynoslam_predictor.calibration import FitConfig

    return FitConfig(context='context' in method, axes='axes' in method)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``dynoslam calibrate``."""
    parser.add_argument('--model', choices=('gat_stochastic', 'mlp_stochastic'), default='gat_stochastic')
    parser.add_argument('--data', choices=('sim', 'ethucy'), default='sim')
    parser.add_argument('--weights', type=Path, default=None, help='sim: weights directory (default: shipped)')
    parser.add_argument('--episodes', type=positive_int, default=30,
                        help="sim: calibration episodes, the first of the card's data.val_seeds")
    parser.add_argument('--test-first-seed', type=int, default=HELD_OUT_FIRST_SEED, help='sim: first test seed')
    parser.add_argument('--test-episodes', type=positive_int, default=30, help='sim: held-out test episodes')
    parser.add_argument('--samples', type=positive_int, default=32, help='Monte-Carlo samples (the service default)')
    parser.add_argument('--method', choices=METHODS, default=None,
                        help='what is fitted (default: axes+context on sim, axes on ethucy)')
    parser.add_argument('--compare', action='store_true', help='also score every other method (a table on the page)')
    parser.add_argument('--ethucy-data', type=Path, default=None, help='ETH/UCY directory (default $DYNOSLAM_ETHUCY)')
    parser.add_argument('--folds', nargs='+', default=None, help='ETH/UCY folds (default: all five)')
    parser.add_argument('--stride', type=positive_int, default=2, help='ETH/UCY: every n-th calibration window')
    parser.add_argument('--test-stride', type=positive_int, default=3, help='ETH/UCY: every n-th test window')
    parser.add_argument('--workers', type=positive_int, default=1, help='sim: episode processes')
    parser.add_argument('--cache', type=Path, default=None, help='keep/reuse forecast errors here (outside the repo)')
    parser.add_argument('--save', action='store_true', help='write the calibration into the model card(s)')
    parser.add_argument('--write', dest='page', type=Path, default=None, help='markdown page of the scores')
    parser.add_argument('--figure', type=Path, default=None, help='reliability diagram (PNG)')
    parser.add_argument('--json', action='store_true')


def _command(args: argparse.Namespace) -> str:
    """The command line that reproduces this run (stored in the card's provenance), without ``--cache DIR``
    (where errors were kept changes nothing, and the directory is outside the repository)."""
    words = without_option(invocation(), '--cache')
    return 'dynoslam ' + ' '.join(shlex.quote(w) for w in words) if words else 'dynoslam calibrate'


def _sim(args: argparse.Namespace) -> tuple[list, list[str], dict]:
    from dynoslam_common.models import ModelName
    from dynoslam_experiments.calibration_report import evaluate
    from dynoslam_experiments.forecast_calibration import simulated_errors
    from dynoslam_predictor.calibration import Provenance, fit, write_to_card
    from dynoslam_predictor.models import WEIGHTS_DIR
    from dynoslam_predictor.provenance import git_state

    git = git_state()  # read once, before any card (a tracked file) is rewritten

    directory = args.weights or WEIGHTS_DIR
    card_path = directory / f'{ModelName.parse(args.model).network}.json'
    card = json.loads(card_path.read_text())
    validation = _seed_range(card['data']['val_seeds'])
    if args.episodes > len(validation):
        raise SystemExit(f'the card has {len(validation)} validation seeds, not {args.episodes}')
    seeds = validation[: args.episodes]
    if args.test_first_seed < HELD_OUT_FIRST_SEED:
        raise SystemExit(f'test seeds must be held out (>= {HELD_OUT_FIRST_SEED})')
    test_seeds = list(range(args.test_first_seed, args.test_first_seed + args.test_episodes))
    cache = None if args.cache is None else args.cache / 'sim'
    print(f'[calibrate] calibration: validation seeds {seeds[0]}-{seeds[-1]}', file=sys.stderr)
    calibration_errors = simulated_errors(args.model, seeds, args.samples, weights=args.weights,
                                          workers=args.workers, cache=cache)
    provenance = Provenance('simulated (backend estimates, full sensing, every 2nd step)',
                            f'{seeds[0]}-{seeds[-1]}', _command(args), git.commit, args.samples,
                            len(calibration_errors.errors), git.dirty)
    calibration = fit(calibration_errors, fit_config(args.method), provenance)
    if args.save:
        write_to_card(card_path, calibration)
    print(f'[calibrate] test: held-out seeds {test_seeds[0]}-{test_seeds[-1]}', file=sys.stderr)
    test = simulated_errors(args.model, test_seeds, args.samples, weights=args.weights, workers=args.workers,
                            cache=cache)
    name = f'seeds {test_seeds[0]}-{test_seeds[-1]}'
    result = evaluate(name, test, calibration, SIM_STEPS)
    if args.compare:
        args.comparison = [(method, evaluate(name, test, fit(calibration_errors, fit_config(method)), SIM_STEPS))
                           for method in METHODS]
    notes = [
        f'Calibration data: validation seeds {seeds[0]}-{seeds[-1]} of the card (`data.val_seeds` '
        f'{card["data"]["val_seeds"]}), {len(calibration_errors.errors)} pedestrian forecasts; test data: held-out '
        f'seeds {test_seeds[0]}-{test_seeds[-1]}, {len(test.errors)} forecasts. Episodes generated on the fly '
        '(`dataset.generate_episode`), run through the backend online (CVM prior, full sensing); the forecaster '
        'input cut at every 2nd step as the SLAM forecaster cuts it; every track with a known true future.',
    ]
    return [result], notes, {'card': str(card_path), 'calibration': calibration.to_dict()}


def _ethucy(args: argparse.Namespace) -> tuple[list, list[str], dict]:
    from dynoslam_experiments.calibration_report import evaluate, mean_result
    from dynoslam_experiments.forecast_calibration import scene_errors, uncalibrated
    from dynoslam_predictor.calibration import ForecastErrors, Provenance, fit, write_to_card
    from dynoslam_predictor.ethucy import DT, FOLDS, default_data_dir, load_files, weights_dir
    from dynoslam_predictor.models import load_predictor
    from dynoslam_predictor.provenance import git_state

    git = git_state()  # read once, before any card (a tracked file) is rewritten

    data_dir = args.ethucy_data or default_data_dir()
    folds = args.folds or list(FOLDS)
    results, notes, saved, per_method = [], [], {}, {}
    for fold in folds:
        spec = FOLDS[fold]
        predictor = uncalibrated(load_predictor(args.model, weights_dir(fold), dt=DT))

        def errors(part: str, files: tuple[str, ...], stride: int, predictor=predictor, fold=fold) -> ForecastErrors:
            path = None if args.cache is None else args.cache / 'ethucy' / f'{fold}_{part}_{args.samples}_{stride}.npz'
            if path is not None and path.is_file():
                return ForecastErrors.load(path)
            found = scene_errors(predictor, load_files(files, data_dir), args.samples, stride=stride)
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                found.save(path)
            return found

        print(f'[calibrate] fold {fold}: calibration on {len(spec.val)} val files', file=sys.stderr)
        calibration_errors = errors('val', spec.val, args.stride)
        provenance = Provenance(f'ETH/UCY fold {fold}, val files (one window in {args.stride})', ', '.join(spec.val),
                                _command(args), git.commit, args.samples, len(calibration_errors.errors),
                                git.dirty)
        calibration = fit(calibration_errors, fit_config(args.method), provenance)
        card_path = weights_dir(fold) / 'gat.json' if args.model == 'gat_stochastic' else weights_dir(fold) / 'mlp.json'
        if args.save:
            write_to_card(card_path, calibration)
        saved[fold] = str(card_path)
        test = errors('test', spec.test, args.test_stride)
        results.append(evaluate(fold, test, calibration, ETHUCY_STEPS))
        if args.compare:
            for method in METHODS:
                per_method.setdefault(method, []).append(
                    evaluate(fold, test, fit(calibration_errors, fit_config(method)), ETHUCY_STEPS))
        notes.append(f'{fold}: calibrated on {len(calibration_errors.errors)} forecasts of {", ".join(spec.val)} '
                     f'(one window in {args.stride}); tested on {len(test.errors)} of {", ".join(spec.test)} '
                     f'(one window in {args.test_stride}).')
    average = mean_result('average', results)
    if args.compare:
        args.comparison = [(method, mean_result('average', items)) for method, items in per_method.items()]
    return [*results, average], notes, {'cards': saved}


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Fit, (with --save) store, score; write the page and the figure if asked."""
    import os

    import torch

    from dynoslam_common.records import to_json
    from dynoslam_experiments.calibration_report import goal_lines, reliability_figure, shape_table, table

    torch.set_num_threads(1)
    load = os.getloadavg()[0]
    args.method = args.method or DEFAULT_METHOD[args.data]
    args.comparison = []
    results, notes, extra = (_sim if args.data == 'sim' else _ethucy)(args)
    headline = results[-1]
    met = all(all(h.met().values()) for h in headline.horizons)
    if args.figure is not None:
        args.figure.parent.mkdir(parents=True, exist_ok=True)
        curves = {h.label: (h.reliability_before, h.reliability_after) for h in headline.horizons}
        data = f'simulated, {headline.name}' if args.data == 'sim' else 'ETH/UCY, mean over folds'
        reliability_figure(args.figure, curves, f'{args.model} ({data})')
    if args.page is not None:
        args.page.parent.mkdir(parents=True, exist_ok=True)
        args.page.write_text(_page(args, results, notes, met, load))
    summary = {
        'model': args.model, 'data': args.data, 'met': met,
        'horizons': to_json({h.label: {'before': h.before, 'after': h.after} for h in headline.horizons}),
        **({} if args.json else {'table': '\n'.join(table(results))}),
    }
    if args.json:
        summary['extra'] = extra
    else:
        print('\n'.join([*table(results), '', *shape_table(results), '', *goal_lines(headline)]), file=sys.stderr)
    return summary


def _page(args, results: list, notes: list[str], met: bool, load: float) -> str:
    from dynoslam_experiments.calibration_report import goal_lines, shape_table, table
    from dynoslam_predictor.calibration import TOLERANCE

    headline = results[-1]
    data = 'simulated held-out episodes' if args.data == 'sim' else 'ETH/UCY (leave-one-scene-out, mean over folds)'
    figure = f'\n![reliability diagram](../figures/{args.figure.name})\n' if args.figure is not None else ''
    lines = [
        f'# Covariance calibration of `{args.model}`: {data}',
        '',
        f'Written by `{_command(args)}` (1-min load average {load:.1f} at the start; 2-core machine shared with '
        'other work; no timings on this page).',
        '',
        *notes,
        '',
        f'Calibration method `{args.method}` (`dynoslam_predictor.calibration`): per forecast step, the Monte-Carlo '
        'covariance\'s eigenvalues scaled by one factor (`scale`), or one per ellipse axis (`axes`), times (with '
        '`context`) a log-linear function of the forecast\'s context (spread, nearest neighbour, speed, known '
        f'history, heading change). {args.samples} samples per forecast.',
        '',
        '## Coverage, NLL and energy score (before → after)',
        '',
        *table(results),
        '',
        '## Shape of the normalised error (d², the squared Mahalanobis radius)',
        '',
        'A Gaussian gives q(86.5 %)/q(39.3 %) = 4 and q(98.9 %)/q(39.3 %) = 9. The last column is the smallest '
        'max-over-levels coverage error that any further common scale of the ellipses could reach on these '
        f'forecasts: above {100 * TOLERANCE:.0f} points, no single Gaussian ellipse per forecast of this '
        'calibration can meet all three levels.',
        '',
        *shape_table(results),
        figure,
        *_comparison(args),
        f'## Goals ({headline.name}: within ±{100 * TOLERANCE:.0f} points of the Gaussian ideal)',
        '',
        *goal_lines(headline),
        '',
        f'All levels at all horizons: **{"met" if met else "not met"}**.',
        '',
    ]
    return '\n'.join(lines)


def _comparison(args) -> list[str]:
    """The methods side by side on the headline set (with --compare)."""
    if not args.comparison:
        return []
    from dynoslam_experiments.calibration_report import table

    rows = table([result for _, result in args.comparison])
    labelled = [rows[0].replace('| set |', '| method |'), rows[1]]
    per_method = len(args.comparison[0][1].horizons)
    for number, row in enumerate(rows[2:]):
        method = args.comparison[number // per_method][0]
        labelled.append('| ' + method + ' |' + row.split('|', 2)[2])
    return ['## Methods compared (same calibration and test data)', '', *labelled, '']
