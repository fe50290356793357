"""``dynoslam ethucy``: leave-one-scene-out forecasting on ETH/UCY (shipped per-fold weights, or trained per fold)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from dynoslam_common.models import ModelName
from dynoslam_common.records import to_json
from dynoslam_predictor.ethucy import (
    DATA_ENV,
    DT,
    FOLDS,
    MODELS,
    OBSERVED,
    PREDICTED,
    WEIGHTS_DIR,
    FoldTraining,
    cvm_factory,
    default_data_dir,
    evaluate,
    format_table,
    load_files,
    predictor_factory,
    relative_to_cvm,
)
from dynoslam_predictor.provenance import DATA_PLACEHOLDER
from dynoslam_tools.arguments import budget_minutes, non_negative_int, positive_int

HELP = 'leave-one-scene-out forecasting on ETH/UCY'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``dynoslam ethucy``."""
    parser.add_argument('--model', choices=MODELS, default='cvm')
    parser.add_argument('--train', action='store_true', help='train one model per fold (else load shipped weights)')
    parser.add_argument('--data', type=Path, help=f'data directory (default ${DATA_ENV}, else ../shared/data/ethucy)')
    parser.add_argument('--folds', nargs='+', choices=tuple(FOLDS), default=list(FOLDS), help='default: all five')
    parser.add_argument('--seed', type=int, default=0, help='training seed; window at step t samples with seed + t')
    parser.add_argument(
        '--minutes', type=budget_minutes, default=4.0, help="training budget per fold with --train, or 'off'"
    )
    parser.add_argument(
        '--max-steps', type=positive_int, help="optimiser steps per fold at most (default: the training config's)"
    )
    parser.add_argument(
        '--noise-steps', type=non_negative_int, default=200, help='noise-head steps per fold with --train'
    )
    parser.add_argument(
        '--rotation', choices=('on', 'off'), default='on',
        help='with --train: turn every training window by a random angle (augmentation)',
    )
    parser.add_argument(
        '--eval-every', type=positive_int, default=100,
        help='with --train: optimiser steps between validations (early stopping after 6 without improvement)',
    )
    parser.add_argument('--save', action='store_true', help='with --train: write the weights as the shipped ones')
    parser.add_argument(
        '--out', type=Path, default=WEIGHTS_DIR, help='with --save: weights root of the ethucy_<fold> directories'
    )
    parser.add_argument(
        '--train-only', action='store_true', help='with --train: train (and save) each fold, evaluate nothing'
    )
    parser.add_argument(
        '--samples', type=non_negative_int, default=20, help='samples of a stochastic model (best-of-N)'
    )
    parser.add_argument('--json', action='store_true')



def fold_command(args: argparse.Namespace) -> tuple[str, ...]:
    """The ``dynoslam`` arguments that train one fold's model as this run does ('{fold}' for the fold, the data
    directory as ``DATA_PLACEHOLDER``); evaluation changes nothing in the weights, so it is left out."""
    minutes = 'off' if args.minutes is None else repr(args.minutes)
    argv = ['ethucy', '--model', args.model, '--train', '--save', '--train-only', '--folds', '{fold}']
    argv += ['--seed', str(args.seed), '--minutes', minutes, '--noise-steps', str(args.noise_steps)]
    argv += ['--rotation', args.rotation, '--eval-every', str(args.eval_every)]
    if args.max_steps is not None:
        argv += ['--max-steps', str(args.max_steps)]
    return (*argv, '--data', DATA_PLACEHOLDER)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """``dynoslam ethucy``: evaluate, print the table (to stderr with --json) and return the result.

    With ``--train --train-only`` each fold is trained (and saved with ``--save``) and nothing is evaluated.
    """
    data_dir = args.data or default_data_dir()
    training = FoldTraining(
        minutes=args.minutes,
        max_steps=args.max_steps,
        noise_steps=args.noise_steps,
        rotation_augmentation=args.rotation == 'on',
        eval_every=args.eval_every,
        save_to=args.out if args.save else None,
        command=fold_command(args),
        data_dir=data_dir,
    )
    factory = predictor_factory(args.model, args.train, args.seed, training)
    settings = {'model': args.model, 'train': args.train, 'seed': args.seed}
    if args.train:
        settings |= {
            'minutes': args.minutes, 'max_steps': args.max_steps, 'noise_steps': args.noise_steps,
            'rotation': args.rotation, 'eval_every': args.eval_every,
        }
    if args.train and args.train_only:
        for name in args.folds:
            fold = FOLDS[name]
            factory(name, load_files(fold.train, data_dir), load_files(fold.val, data_dir))
        return {**settings, 'folds': list(args.folds), 'data': str(data_dir)}
    samples = args.samples if ModelName.parse(args.model).stochastic else 0  # deterministic models: no sampling
    result = evaluate(factory, args.folds, samples, args.seed, data_dir)
    relative = {}
    if args.model != 'cvm':
        cvm = evaluate(cvm_factory, args.folds, 0, args.seed, data_dir)
        relative = {'relative': to_json(relative_to_cvm(result, cvm))}
    print(format_table(result), file=sys.stderr if args.json else sys.stdout, flush=True)
    settings['samples'] = samples
    return {
        **settings, 'observed': OBSERVED, 'predicted': PREDICTED, 'dt': DT, 'data': str(data_dir),
        **to_json(result), **relative,
    }
