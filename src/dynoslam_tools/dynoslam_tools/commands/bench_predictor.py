"""``dynoslam bench predictor``: forecast latency of every model per torch thread count."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import torch

from dynoslam_common.models import ModelName
from dynoslam_experiments.bench_predictor import LATENCY_GOAL_MS, MODELS, latency, synthetic_history
from dynoslam_predictor.models import load_predictor
from dynoslam_predictor.service import limit_blas_threads
from dynoslam_tools.arguments import positive_int

HELP = 'forecast latency of every model (stochastic GAT: samples x pedestrians x steps)'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``dynoslam bench predictor``."""
    parser.add_argument('--pedestrians', type=positive_int, default=15)
    parser.add_argument(
        '--samples', type=positive_int, default=32, help='Monte-Carlo samples of the stochastic forecast'
    )
    parser.add_argument('--steps', type=positive_int, default=20, help='forecast steps')
    parser.add_argument('--repeats', type=positive_int, default=200)
    parser.add_argument(
        '--threads', type=positive_int, nargs='+', default=[1, 2], help='torch thread counts to measure'
    )
    parser.add_argument('--weights', type=Path, default=None, help='weights directory (default: the shipped one)')


def run(args: argparse.Namespace) -> dict:
    """Latency per thread count and model; whether the stochastic GAT meets the p95 goal."""
    previous = torch.get_num_threads()
    results: dict = {'pedestrians': args.pedestrians, 'samples': args.samples, 'steps': args.steps}
    results['load_average_1min_before'] = os.getloadavg()[0]  # other processes on the machine skew the tail
    try:
        for threads in args.threads:
            torch.set_num_threads(threads)
            limit_blas_threads(threads)  # numpy's too, as the node does (the deterministic models run in numpy)
            timing = {}
            for name in MODELS:
                predictor = load_predictor(name, args.weights)
                history = synthetic_history(args.pedestrians, 5)
                samples = args.samples if ModelName.parse(name).stochastic else 0
                timing[name] = latency(predictor, history, args.steps, samples, args.repeats)
            results[f'threads_{threads}'] = timing
    finally:
        torch.set_num_threads(previous)
    results['load_average_1min_after'] = os.getloadavg()[0]
    best = min(results[f'threads_{threads}']['gat_stochastic']['p95_ms'] for threads in args.threads)
    results |= {'goal_p95_ms': LATENCY_GOAL_MS, 'best_stochastic_p95_ms': best, 'meets_goal': best <= LATENCY_GOAL_MS}
    return results
