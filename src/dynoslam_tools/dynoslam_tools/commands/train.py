"""``dynoslam train``: train the MLP or GAT predictor, or the flow head on the GAT (``--model gat_flow``), on a
generated dataset (CPU), write weights and card."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import torch

from dynoslam_common.models import ModelName
from dynoslam_common.parallel import add_engine_arguments, engine_config
from dynoslam_experiments.dataset import TABLES, episode_path, load_trajectories, split_seeds
from dynoslam_experiments.estimated import ExtractionConfig, extract
from dynoslam_predictor.evaluation import Windows
from dynoslam_predictor.flow import (
    BASES,
    ENCODER_STEM,
    FlowConfig,
    FlowTrainingConfig,
    read_encoder,
    save_flow,
    train_flow,
)
from dynoslam_predictor.models import WEIGHTS_DIR
from dynoslam_predictor.provenance import (
    DATA_PLACEHOLDER,
    commands,
    deterministic_torch,
    files_sha256,
    repository_relative,
    weights_sha256,
)
from dynoslam_predictor.scoring import score
from dynoslam_predictor.training import MODELS, Selection, TrainingConfig, card_config, save, test_metrics, train
from dynoslam_tools.arguments import (
    budget_minutes,
    non_negative_int,
    positive_float,
    positive_int,
    probability,
    seed_ranges,
)

HELP = 'train the MLP or GAT predictor (or the flow head on the GAT) on a generated dataset (CPU)'
FLOW = str(ModelName.GAT_FLOW)


class _ModelDefault:
    """The default of --max-minutes / --max-steps: the model's configuration's value (``resolve_defaults``). Not a
    string: argparse would parse a string default with the option's type."""

    def __repr__(self) -> str:
        return 'model default'


MODEL_DEFAULT = _ModelDefault()


def resolve_defaults(args: argparse.Namespace) -> None:
    """Replace ``MODEL_DEFAULT`` budgets by the model's: ``TrainingConfig`` or (``gat_flow``) ``FlowTrainingConfig``."""
    config = FlowTrainingConfig if args.model == FLOW else TrainingConfig
    for name in ('max_minutes', 'max_steps'):
        if getattr(args, name) is MODEL_DEFAULT:
            setattr(args, name, getattr(config, name))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``dynoslam train``."""
    parser.add_argument('--model', choices=(*MODELS, FLOW), required=True,
                        help=f'{FLOW}: the flow-matching head on the frozen GAT of --init (default: the shipped one)')
    parser.add_argument('--data', type=Path, required=True, help='simulated dataset directory (dynoslam generate)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--out', type=Path, default=WEIGHTS_DIR, help='weights directory (default: the shipped one)')
    parser.add_argument('--limit', type=positive_int, default=None, help='use at most this many training episodes')
    parser.add_argument('--val-fraction', type=probability, default=0.1, help='last episodes of train used to validate')
    parser.add_argument(
        '--test-windows', type=non_negative_int, default=3000, help='test-split windows evaluated (0: none)'
    )
    parser.add_argument(
        '--max-minutes',
        type=budget_minutes,
        default=MODEL_DEFAULT,
        help="wall-clock budget of the mean's training, or 'off' (a card's reproduce command: steps pinned, no "
        f'budget); default {TrainingConfig.max_minutes:g} ({FLOW}: {FlowTrainingConfig.max_minutes:g})',
    )
    parser.add_argument('--max-steps', type=positive_int, default=MODEL_DEFAULT,
                        help=f'default {TrainingConfig.max_steps} ({FLOW}: {FlowTrainingConfig.max_steps})')
    parser.add_argument(
        '--histories',
        choices=('true', 'estimated'),
        default='true',
        help="train on true tracks, or on the backend's own estimates as the SLAM forecaster sees them",
    )
    parser.add_argument('--init', type=Path, help='fine-tune from the weights <INIT>/<model>.pt (and its card)')
    parser.add_argument(
        '--learning-rate', type=positive_float, help='default: the configuration\'s (or the init card\'s)'
    )
    parser.add_argument(
        '--select', type=Selection, choices=list(Selection), default=None,
        help="the validation score early stopping keeps the best state by: 'ade' or 'rmse_horizon' (the RMSE at "
        "2 s); default: the configuration's (or the init card's), the ADE",
    )
    parser.add_argument('--euler-steps', type=positive_int, default=FlowConfig.euler_steps,
                        help=f'{FLOW}: Euler steps of a sample')
    parser.add_argument('--base', choices=BASES, default=FlowConfig.base,
                        help=f"{FLOW}: the trajectory the flow's residual is taken from")
    parser.add_argument('--train-windows', type=positive_int, default=FlowTrainingConfig.train_windows,
                        help=f'{FLOW}: training windows (evenly spread) run through the encoder')
    parser.add_argument('--workers', type=positive_int, default=1, help='processes estimating histories (default 1)')
    add_engine_arguments(parser)
    parser.add_argument('--threads', type=positive_int, default=1, help='torch threads (default 1)')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def generated_seeds(directory: Path, split: str, limit: int | None = None) -> list[int]:
    """Seeds of ``split`` whose episodes exist, in the order ``load_trajectories`` reads them."""
    return [seed for seed in split_seeds(directory, split) if episode_path(directory, 'agents', seed).exists()][:limit]


def command_line(args: argparse.Namespace) -> list[str]:
    """The ``dynoslam`` arguments of this run with every option the weights depend on (the data directory as
    ``DATA_PLACEHOLDER``; no ``--out``, ``--workers`` or progress bar: they change nothing in the weights)."""
    argv = ['train', '--model', args.model, '--data', DATA_PLACEHOLDER, '--seed', str(args.seed)]
    if args.limit is not None:
        argv += ['--limit', str(args.limit)]
    argv += ['--val-fraction', repr(args.val_fraction), '--test-windows', str(args.test_windows)]
    minutes = args.max_minutes
    argv += ['--max-minutes', 'off' if minutes is None else repr(minutes), '--max-steps', str(args.max_steps)]
    argv += ['--histories', args.histories]
    if args.init is not None:
        argv += ['--init', repository_relative(args.init)]
    if args.learning_rate is not None:
        argv += ['--learning-rate', repr(args.learning_rate)]
    if args.select is not None:
        argv += ['--select', str(args.select)]
    if args.model == FLOW:
        if args.init is None:
            argv += ['--init', repository_relative(WEIGHTS_DIR)]
        argv += ['--euler-steps', str(args.euler_steps), '--base', args.base]
        argv += ['--train-windows', str(args.train_windows)]
    return [*argv, '--threads', str(args.threads)]


def data_sha256(directory: Path, seeds: list[int]) -> str:
    """Fingerprint of the dataset files a run reads: the manifest and both tables of ``seeds``."""
    paths = [Path(directory) / 'manifest.json']
    paths += [episode_path(directory, table, seed) for seed in seeds for table in TABLES]
    return files_sha256([path for path in paths if path.exists()], Path(directory))


def run(args: argparse.Namespace) -> dict:
    """``dynoslam train``: train on ``--data``'s train split, evaluate on its test split, save; the card.

    Everything (training and test metrics) runs on ``--threads`` torch threads with deterministic algorithms.
    """
    resolve_defaults(args)
    with deterministic_torch(args.threads):
        return _train_flow(args) if args.model == FLOW else _train_and_test(args)


def _train_and_test(args: argparse.Namespace) -> dict:
    engine = engine_config(args)
    seeds = generated_seeds(args.data, 'train', args.limit)
    split = len(seeds) - max(1, round(args.val_fraction * len(seeds)))
    config, initial_state, origin = TrainingConfig(), None, {}
    if args.init:
        initial_card = json.loads((args.init / f'{args.model}.json').read_text())
        initial_state = torch.load(args.init / f'{args.model}.pt', weights_only=True)
        config = card_config(initial_card)
        initial_code = initial_card.get('provenance', {})
        origin = {
            'initialised_from': {
                'card': repository_relative(args.init / f'{args.model}.json'),
                'commit': initial_code.get('commit', initial_card.get('commit')),
                'dirty': initial_code.get('dirty'),
                'weights_sha256': weights_sha256(initial_state),
                **initial_card['data'],
            }
        }
    config = replace(
        config,
        max_minutes=args.max_minutes,
        max_steps=args.max_steps,
        learning_rate=args.learning_rate or config.learning_rate,
        selection=args.select or config.selection,
    )
    extraction = ExtractionConfig(config.history, config.horizon)
    if args.histories == 'estimated':
        parts = (seeds[:split], seeds[split:])
        train_data, val_data = (extract(args.data, part, extraction, args.workers, engine) for part in parts)
    else:
        scenes = load_trajectories(args.data, 'train', args.limit)
        train_data, val_data = scenes[:split], scenes[split:]
    predictor, card = train(
        args.model, train_data, val_data, args.seed, config, not args.no_progress, initial_state, args.threads
    )
    card['data'] |= {
        'directory': str(args.data),
        'histories': args.histories,
        'train_seeds': seed_ranges(seeds[:split]),
        'val_seeds': seed_ranges(seeds[split:]),
        **origin,
    }
    test_seeds = generated_seeds(args.data, 'test') if args.test_windows else []
    if args.test_windows:
        card['data']['test_seeds'] = seed_ranges(test_seeds)
        card['metrics']['test'] = test_metrics(predictor, card, load_trajectories(args.data, 'test'), args.test_windows)
        if args.histories == 'estimated':
            test_data = extract(args.data, test_seeds, extraction, args.workers, engine)
            card['metrics']['test_estimated'] = test_metrics(predictor, card, test_data, args.test_windows)
    card['provenance'] |= {
        **commands(command_line(args), card['log']['steps'], '--max-minutes', f'{args.model}.json'),
        'data_sha256': data_sha256(args.data, seeds + test_seeds),
    }
    save(predictor, card, args.out, args.model)
    return card


def _train_flow(args: argparse.Namespace) -> dict:
    """``--model gat_flow``: the flow head on the frozen GAT of ``--init``; test scores through the protocol."""
    engine = engine_config(args)
    init = args.init or WEIGHTS_DIR
    encoder_card, encoder_state = read_encoder(init)
    seeds = generated_seeds(args.data, 'train', args.limit)
    split = len(seeds) - max(1, round(args.val_fraction * len(seeds)))
    flow_config = FlowConfig(euler_steps=args.euler_steps, base=args.base)
    config = FlowTrainingConfig(
        train_windows=args.train_windows,
        max_minutes=args.max_minutes,
        max_steps=args.max_steps,
        learning_rate=args.learning_rate or FlowTrainingConfig.learning_rate,
    )
    history, horizon = encoder_card['network']['features']['history'], flow_config.horizon
    extraction = ExtractionConfig(history, horizon)
    if args.histories == 'estimated':
        train_data, val_data = (extract(args.data, part, extraction, args.workers, engine)
                                for part in (seeds[:split], seeds[split:]))
    else:
        scenes = load_trajectories(args.data, 'train', args.limit)
        train_data, val_data = Windows(scenes[:split], history, horizon), Windows(scenes[split:], history, horizon)
    predictor, card = train_flow(train_data, val_data, args.seed, encoder_card, encoder_state, config, flow_config,
                                 not args.no_progress, args.threads)
    card['data'] |= {
        'directory': str(args.data),
        'histories': args.histories,
        'train_seeds': seed_ranges(seeds[:split]),
        'val_seeds': seed_ranges(seeds[split:]),
        'encoder': {
            'card': repository_relative(init / f'{ENCODER_STEM}.json'),
            'commit': encoder_card.get('provenance', {}).get('commit', encoder_card.get('commit')),
            'dirty': encoder_card.get('provenance', {}).get('dirty'),
            'weights_sha256': weights_sha256(encoder_state),
        },
    }
    test_seeds = generated_seeds(args.data, 'test') if args.test_windows else []
    if args.test_windows:
        card['data']['test_seeds'] = seed_ranges(test_seeds)
        sets = {'test': Windows(load_trajectories(args.data, 'test'), history, horizon)}
        if args.histories == 'estimated':
            sets['test_estimated'] = extract(args.data, test_seeds, extraction, args.workers, engine)
        for name, windows in sets.items():
            result = score(predictor, windows, windows.spread(args.test_windows), config.metric_times,
                           flow_config.num_samples, args.seed)
            card['metrics'][name] = result.to_dict()
    card['provenance'] |= {
        **commands(command_line(args), card['log']['steps'], '--max-minutes', f'{FLOW}.json'),
        'data_sha256': data_sha256(args.data, seeds + test_seeds),
    }
    save_flow(predictor, card, args.out)
    return card
