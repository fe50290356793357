"""``dynoslam generate``: the simulated pedestrian dataset (Parquet per episode, resumable, seeded)."""

from __future__ import annotations

import argparse
from pathlib import Path

from dynoslam_common.parallel import add_engine_arguments, engine_config
from dynoslam_experiments.dataset import SPLITS, generate, split_ranges
from dynoslam_tools.arguments import positive_int

HELP = 'generate the simulated pedestrian dataset (Parquet)'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``dynoslam generate``."""
    parser.add_argument('--episodes', type=positive_int, default=6000, help='seeds in the dataset (default 6000)')
    parser.add_argument('--out', type=Path, required=True, help='dataset directory (created; resumed if it exists)')
    parser.add_argument('--seed', type=int, default=0, help='first seed (default 0)')
    parser.add_argument('--workers', type=positive_int, default=1, help='processes (default 1)')
    add_engine_arguments(parser)
    parser.add_argument('--split', choices=('all', *SPLITS), default='all', help='generate only this split')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def run(args: argparse.Namespace) -> dict[str, object]:
    """``dynoslam generate``: the summary of the run."""
    engine = engine_config(args)
    seeds = None if args.split == 'all' else split_ranges(args.seed, args.episodes)[args.split]
    return generate(args.out, args.episodes, args.seed, args.workers, not args.no_progress, seeds, engine)
