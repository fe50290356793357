"""``dynoslam bench predictor``: forecast latency of every model per torch thread count; with ``--with-graph``
also the stochastic GAT's per ``forecast_workers`` setting while the node graph runs beside it."""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import torch

from dynoslam_common.models import ModelName
from dynoslam_common.seeds import MAIN_JOB_SEED
from dynoslam_experiments.bench_predictor import (
    LATENCY_GOAL_MS,
    MODELS,
    interleaved_latency,
    latency,
    synthetic_history,
)
from dynoslam_experiments.speed_probe import measure
from dynoslam_predictor.models import load_predictor
from dynoslam_predictor.service import limit_blas_threads
from dynoslam_tools.arguments import positive_int

STOCHASTIC = 'gat_stochastic'  # the model the latency goal is about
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
    parser.add_argument(
        '--workers', type=positive_int, nargs='+', default=[2],
        help="threads the stochastic GAT's Monte-Carlo copies are shared among, measured at one torch thread "
        '(the node\'s forecast_workers; 1 is the threads_1 row)',
    )
    parser.add_argument('--weights', type=Path, default=None, help='weights directory (default: the shipped one)')
    parser.add_argument(
        '--with-graph', type=float, default=0.0, metavar='SECONDS',
        help='also measure the stochastic GAT at 1 and each --workers count, in turns at 10 Hz, for SECONDS while '
        '`dynoslam launch --no-predictor` runs episode after episode beside it: the bench stands in for the '
        'predictor node, the rest of the graph loads the machine as it does in use (0: skip)',
    )


def run(args: argparse.Namespace) -> dict:
    """Latency per thread count and model; whether the stochastic GAT meets the p95 goal."""
    previous = torch.get_num_threads()
    results: dict = {'pedestrians': args.pedestrians, 'samples': args.samples, 'steps': args.steps}
    results['load_average_1min_before'] = os.getloadavg()[0]  # other processes on the machine skew the tail
    results['machine_speed_before'] = measure().describe()  # the host's speed varies: figures need it beside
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
        torch.set_num_threads(1)
        limit_blas_threads(1)
        for workers in (w for w in args.workers if w > 1):
            predictor = load_predictor(STOCHASTIC, args.weights, workers=workers)
            history = synthetic_history(args.pedestrians, 5)
            timing = latency(predictor, history, args.steps, args.samples, args.repeats)
            results[f'workers_{workers}'] = {STOCHASTIC: timing}
    finally:
        torch.set_num_threads(previous)
    if args.with_graph > 0:
        results['with_graph'] = _with_graph(args)
    results['load_average_1min_after'] = os.getloadavg()[0]
    results['machine_speed_after'] = measure().describe()
    settings = [key for key in results if key.startswith(('threads_', 'workers_'))]
    best = min(settings, key=lambda key: results[key][STOCHASTIC]['p95_ms'])
    p95 = results[best][STOCHASTIC]['p95_ms']
    results |= {
        'goal_p95_ms': LATENCY_GOAL_MS, 'best_stochastic_p95_ms': p95, 'best_stochastic_setting': best,
        'meets_goal': p95 <= LATENCY_GOAL_MS,
    }
    return results


class _GraphLoop:
    """``dynoslam launch --no-predictor`` on seed after seed (held-out ones) in the background, until stopped."""

    def __init__(self, directory: Path) -> None:
        self.directory, self.episodes = directory, 0
        self.stopping = threading.Event()
        self.process: subprocess.Popen | None = None
        self.lock = threading.Lock()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        seed = MAIN_JOB_SEED
        while not self.stopping.is_set():
            command = [
                sys.executable, '-m', 'dynoslam_tools.cli', 'launch', '--seed', str(seed), '--no-predictor',
                '--bag-dir', str(self.directory), '--log-dir', str(self.directory), '--name', f'seed{seed}',
            ]
            with self.lock:
                if self.stopping.is_set():
                    return
                self.process = subprocess.Popen(
                    command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL
                )
            self.process.wait()
            self.episodes += 1
            seed += 1

    def stop(self) -> None:
        """Stop the running launch as Ctrl-C does (it stops its nodes) and wait for it."""
        with self.lock:
            self.stopping.set()
            if self.process is not None and self.process.poll() is None:
                self.process.send_signal(signal.SIGINT)
        self.thread.join(timeout=60.0)


def _with_graph(args: argparse.Namespace) -> dict:
    """The stochastic GAT at one worker and each ``--workers`` count, in turns, beside the running graph."""
    torch.set_num_threads(1)
    limit_blas_threads(1)
    counts = sorted({1, *args.workers})
    predictors = {f'workers_{w}': load_predictor(STOCHASTIC, args.weights, workers=w) for w in counts}
    history = synthetic_history(args.pedestrians, 5)
    with tempfile.TemporaryDirectory(prefix='bench_with_graph_') as directory:
        graph = _GraphLoop(Path(directory))
        try:
            before = os.getloadavg()[0]
            timing = interleaved_latency(predictors, history, args.steps, args.samples, args.with_graph)
            load = os.getloadavg()[0]
        finally:
            graph.stop()
    return {**timing, 'graph_episodes': graph.episodes, 'load_average_1min_before': before, 'load_average_1min': load}
