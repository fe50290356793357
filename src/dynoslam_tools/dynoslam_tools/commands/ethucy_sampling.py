"""``dynoslam ethucy-sampling``: choose how the per-fold ETH/UCY stochastic GATs draw their samples (the AR(1)
correlation of the rollout noise and a factor on the trained noise scale) on the validation scenes, optionally
store it in the fold cards, and score the choice against the trained sampling on the held-out scenes."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from dynoslam_tools.arguments import invocation, page_command, positive_int

HELP = 'choose the ETH/UCY stochastic GAT sampling on the validation scenes (best of N), store it, score it'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``dynoslam ethucy-sampling``."""
    from dynoslam_predictor.ethucy import DATA_ENV, FOLDS

    parser.add_argument('--model', choices=('gat_stochastic', 'mlp_stochastic'), default='gat_stochastic')
    parser.add_argument('--data', type=Path, help=f'data directory (default ${DATA_ENV}, else ../shared/data/ethucy)')
    parser.add_argument('--folds', nargs='+', choices=tuple(FOLDS), default=list(FOLDS), help='default: all five')
    parser.add_argument('--samples', type=positive_int, default=20, help='N of best-of-N')
    parser.add_argument('--seed', type=int, default=0, help='the window at step t samples with seed + t')
    parser.add_argument('--save', action='store_true', help='write the chosen sampling into the fold cards')
    parser.add_argument('--write', dest='page', type=Path, default=None, help='markdown page of the scores')
    parser.add_argument('--json', action='store_true')


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Tune on validation, (with --save) store, then score the trained and the chosen sampling on the test scenes."""
    import torch

    from dynoslam_predictor import ethucy_sampling
    from dynoslam_predictor.ethucy import GOALS, default_data_dir, weights_dir
    from dynoslam_predictor.provenance import git_state, outputs_of

    torch.set_num_threads(1)
    git = git_state(outputs=outputs_of(weights_dir(args.folds[0]).parent))  # before a card is rewritten
    data_dir = args.data or default_data_dir()
    print('[ethucy-sampling] validation grid', file=sys.stderr, flush=True)
    tuning = ethucy_sampling.tune(args.model, args.folds, data_dir, args.samples, args.seed)
    chosen = tuning.chosen
    if args.save:
        provenance = {'command': page_command(invocation()), 'commit': git.commit, 'dirty': git.dirty}
        for path in ethucy_sampling.save(tuning, provenance):
            print(f'[ethucy-sampling] wrote {path}', file=sys.stderr)
    print('[ethucy-sampling] test scenes: trained and chosen sampling', file=sys.stderr, flush=True)
    trained, chosen_test = ethucy_sampling.score_samplings(
        args.model, [ethucy_sampling.TRAINED, (chosen.correlation, chosen.scale_factor)], args.folds, 'test',
        data_dir, args.samples, args.seed)
    test = {'trained': trained, 'chosen': chosen_test}
    met = {'best_ade': chosen_test.best_ade <= GOALS.best_ade, 'best_fde': chosen_test.best_fde <= GOALS.best_fde}
    result = {
        'model': args.model, 'samples': args.samples, 'seed': args.seed, 'folds': list(args.folds),
        'chosen': {'correlation': chosen.correlation, 'scale_factor': chosen.scale_factor,
                   'validation': _figures(chosen)},
        'trained_validation': _figures(tuning.trained),
        'test': {name: {'mean': _figures(score), 'folds': {f: [*score.folds[f], score.nll[f]] for f in score.folds}}
                 for name, score in test.items()},
        'met': met, 'saved': args.save,
    }
    page = _page(tuning, test, met, GOALS)
    if args.page is not None:
        args.page.parent.mkdir(parents=True, exist_ok=True)
        args.page.write_text(page)
    print(page, file=sys.stderr)
    return result


def _figures(score) -> list[float]:
    """Mean best-of-N ADE, FDE [m] and NLL [nats] over the folds."""
    return [score.best_ade, score.best_fde, score.mean_nll]


def _page(tuning, test: dict, met: dict, goals) -> str:
    """The grid on the validation scenes, the choice, and both samplings (``SamplingScore``) on the held-out
    scenes."""
    factors = sorted({s.scale_factor for s in tuning.scores})
    correlations = sorted({s.correlation for s in tuning.scores})
    chosen = tuning.chosen
    grid = ['| correlation \\ scale factor | ' + ' | '.join(f'{f:g}' for f in factors) + ' |',
            '|---|' + '---|' * len(factors)]
    for correlation in correlations:
        cells = []
        for factor in factors:
            score = tuning.score(correlation, factor)
            text = f'{score.best_ade:.3f} / {score.best_fde:.3f} ({score.mean_nll:.2f})'
            cells.append(f'**{text}**' if score is chosen else text)
        grid.append(f'| {correlation:g} | ' + ' | '.join(cells) + ' |')
    folds = list(test['trained'].folds)
    rows = ['| sampling | ' + ' | '.join(folds) + ' | mean | mean NLL [nats] |',
            '|---|' + '---|' * (len(folds) + 2)]
    for name, label in (('trained', 'trained (independent steps, trained noise scale)'),
                        ('chosen', f'chosen (correlation {chosen.correlation:g}, '
                                   f'{chosen.scale_factor:g} x the noise scale)')):
        score = test[name]
        cells = [f'{score.folds[f][0]:.3f} / {score.folds[f][1]:.3f}' for f in folds]
        rows.append(f'| {label} | ' + ' | '.join(cells)
                    + f' | {score.best_ade:.3f} / {score.best_fde:.3f} | {score.mean_nll:.2f} |')
    verdict = {True: 'met', False: 'not met'}
    lines = [
        f'# Sampling of the ETH/UCY `{tuning.model}` (best of {tuning.samples}), chosen on the validation scenes',
        '',
        f'Written by `{page_command(invocation())}`; do not edit by hand. Shipped per-fold weights; the window at '
        f'step t samples with seed {tuning.seed} + t. The means are the noise-free rollout and do not depend on '
        'the sampling.',
        '',
        'Each rollout\'s noise is an AR(1) sequence over the steps with the given correlation (0: independent '
        'steps, as trained; 1: one draw held for the whole rollout) at the given factor times the fold card\'s '
        'trained noise scale (`dynoslam_predictor.ethucy_sampling`). The choice is the smallest mean over the '
        'folds of best-of-N ADE + FDE on the folds\' `val/` files among the samplings whose forecast Gaussian '
        '(the published mean and covariance) has a mean NLL over the predicted steps no worse than with the '
        f'trained sampling ({tuning.trained.mean_nll:.2f} nats); the held-out scenes are scored afterwards.',
        '',
        f'## Validation scenes: best-of-{tuning.samples} ADE / FDE [m] (NLL [nats]), mean over the folds '
        '(chosen in bold)',
        '',
        *grid,
        '',
        f'## Held-out scenes: best-of-{tuning.samples} ADE / FDE [m]',
        '',
        *rows,
        '',
        '## Goals (chosen sampling, held-out scenes, mean over the folds)',
        '',
        f'- best-of-{tuning.samples} ADE ≤ {goals.best_ade:g} m: {test["chosen"].best_ade:.3f} → '
        f'**{verdict[met["best_ade"]]}**',
        f'- best-of-{tuning.samples} FDE ≤ {goals.best_fde:g} m: {test["chosen"].best_fde:.3f} → '
        f'**{verdict[met["best_fde"]]}**',
        '',
    ]
    return '\n'.join(lines)
