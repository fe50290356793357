"""``dynoslam card``: check that a model card reproduces its weights, and recompute a card's metrics.

``dynoslam card check CARD --data DIR`` re-runs the card's ``provenance.reproduce`` command (``dynoslam train`` or
``dynoslam ethucy``) into a fresh directory and compares the weights (SHA-256, max |difference|) and every metric
with the card's: identical, close or differs (``provenance.compare_runs``).

``dynoslam card metrics CARD --data DIR`` recomputes the card's metrics (validation, test, test on estimated
histories; whichever it has) from its weights with the current evaluation code and rewrites the card in place:
only ``metrics`` and ``metrics_provenance`` change, every other field (known or not) is kept.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from dynoslam_common.models import ModelName
from dynoslam_common.records import to_json
from dynoslam_predictor.flow import ENCODER_STEM
from dynoslam_predictor.models import predictor_from_state
from dynoslam_predictor.provenance import (
    DATA_PLACEHOLDER,
    Comparison,
    GitState,
    Verdict,
    compare_runs,
    deterministic_torch,
    files_sha256,
    git_state,
    numeric_leaves,
    repository_relative,
    resolve_repository_path,
    weights_sha256,
)
from dynoslam_predictor.training import card_config, card_validation_metrics, test_metrics
from dynoslam_tools.arguments import positive_int
from dynoslam_tools.overrides import UsageError

HELP = 'check that a model card reproduces its weights (check), or recompute its metrics (metrics)'


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``dynoslam card check|metrics``."""
    actions = parser.add_subparsers(dest='action', required=True)
    check = actions.add_parser('check', help="re-run the card's reproduce command and compare weights and metrics")
    check.add_argument('card', type=Path, help='model card (.json; its weights are the .pt beside it)')
    check.add_argument('--data', type=Path, required=True, help='the data directory of the run ({data} in its command)')
    check.add_argument('--init', type=Path, help="fine-tunes: the init weights' directory (default: the card's)")
    check.add_argument('--out', type=Path, help='keep the re-run here (default: a temporary directory)')
    check.add_argument('--write', type=Path, metavar='FILE.md', help='also write the verdict as a Markdown page')
    check.add_argument('--json', action='store_true')
    metrics = actions.add_parser('metrics', help="recompute the card's metrics from its weights and rewrite the card")
    metrics.add_argument('cards', type=Path, nargs='+', help='model cards (.json; the weights are the .pt beside)')
    metrics.add_argument('--data', type=Path, required=True, help='the data directory the cards were trained on')
    metrics.add_argument('--workers', type=positive_int, default=1, help='processes estimating histories')
    metrics.add_argument('--dry-run', action='store_true', help='print the changes, do not rewrite the card')
    metrics.add_argument('--json', action='store_true')


@dataclass(frozen=True)
class CheckResult:
    """``card check``: the re-run's comparison with the card and what the check ran on."""

    card: str
    verdict: Verdict
    comparison: Comparison
    command: list[str]  # what was re-run (the card's reproduce command, data directory filled in)
    notes: list[str]  # reasons a difference may be expected: other commit, modified tree, other data or init
    card_commit: str | None
    card_dirty: bool | None
    check_commit: str | None
    check_dirty: bool | None
    rerun_time_s: float  # wall time of the re-run on this machine (load-dependent)


def load_card(path: Path) -> tuple[dict, dict[str, torch.Tensor]]:
    """A card and its weights (the ``.pt`` of the same stem)."""
    card = json.loads(Path(path).read_text())
    return card, torch.load(Path(path).with_suffix('.pt'), weights_only=True)


def write_card(card: dict, path: Path) -> None:
    """The card as ``training.save`` writes it."""
    Path(path).write_text(json.dumps(card, indent=1) + '\n')


def _run_dynoslam(argv: list[str]) -> dict:
    """Run a package command of ``dynoslam`` in this process (as ``dynoslam ARGV`` would); its result."""
    from dynoslam_tools import cli

    args = cli.build_parser(argv[0]).parse_args(argv)
    return importlib.import_module(f'dynoslam_tools.commands.{cli.PACKAGE_COMMANDS[argv[0]]}').run(args)


def _rerun_command(card: dict, args: argparse.Namespace, out: Path) -> tuple[list[str], list[str]]:
    """The card's reproduce command with ``--data``, the init directory and ``--out`` filled in; notes."""
    provenance = card.get('provenance', {})
    if 'reproduce' not in provenance:
        raise UsageError(
            f'{args.card} records no provenance.reproduce (a format-{card.get("format")} card): it cannot be re-run; '
            'retrain it to get a checkable card'
        )
    argv = [str(args.data) if part == DATA_PLACEHOLDER else part for part in provenance['reproduce']]
    notes = []
    if '--init' in argv:
        position = argv.index('--init') + 1
        init = args.init or resolve_repository_path(argv[position])
        argv[position] = str(init)
        flow = card['model'] == ModelName.GAT_FLOW  # its --init holds the frozen encoder, the GAT's weights
        origin = card['data'].get('encoder' if flow else 'initialised_from', {})
        stem = ENCODER_STEM if flow else card['model']
        if not (init / f'{stem}.pt').is_file():
            raise UsageError(f'no init weights {init / stem}.pt: give their directory with --init')
        actual = weights_sha256(torch.load(init / f'{stem}.pt', weights_only=True))
        if origin.get('weights_sha256') not in (None, actual):
            notes.append(f'the init weights in {init} are not the ones the card was fine-tuned from (sha256)')
    return [*argv, '--out', str(out)] + (['--no-progress'] if argv[0] == 'train' else []), notes


def check(args: argparse.Namespace) -> CheckResult:
    """Re-run the card's command into a fresh directory and compare weights and metrics with the card's."""
    card = json.loads(Path(args.card).read_text())
    provenance = card.get('provenance', {})
    code = git_state()
    with tempfile.TemporaryDirectory(prefix='dynoslam_card_check_') as temporary:
        out = args.out or Path(temporary)
        argv, notes = _rerun_command(card, args, out)
        card, state = load_card(args.card)
        print(f'[dynoslam card check] re-running: dynoslam {" ".join(argv)}', file=sys.stderr, flush=True)
        start = time.monotonic()
        _run_dynoslam(argv)
        elapsed = time.monotonic() - start
        rerun, rerun_state = load_card(out / provenance['output'])
    comparison = compare_runs(card['metrics'], state, rerun['metrics'], rerun_state)
    if provenance.get('commit') != code.commit:
        notes.append(f'checked at commit {code.commit}, the card was trained at {provenance.get("commit")}')
    if provenance.get('dirty'):
        notes.append('the card was trained on a modified tree: its commit alone does not hold the code')
    if code.dirty:
        notes.append('checked on a modified tree')
    if provenance.get('data_sha256') != rerun['provenance'].get('data_sha256'):
        notes.append(f'{args.data} does not hold the data the card was trained on (sha256 of the files read)')
    if provenance.get('versions') != rerun['provenance'].get('versions'):
        notes.append(f'other library versions: {rerun["provenance"].get("versions")}')
    return CheckResult(
        card=repository_relative(args.card),
        verdict=comparison.verdict,
        comparison=comparison,
        command=argv,
        notes=notes,
        card_commit=provenance.get('commit'),
        card_dirty=provenance.get('dirty'),
        check_commit=code.commit,
        check_dirty=code.dirty,
        rerun_time_s=elapsed,
    )


def _simulated_metrics(card: dict, predictor, data: Path, workers: int) -> tuple[dict, list[int]]:
    """Validation and test metrics of a ``dynoslam train`` card on the seeds its ``data`` names; seeds read."""
    from dynoslam_experiments.dataset import load_episodes
    from dynoslam_experiments.estimated import ExtractionConfig, extract
    from dynoslam_tools.arguments import parse_seed_ranges

    config, recorded = card_config(card), card['data']
    estimated = recorded.get('histories', 'true') == 'estimated'
    extraction = ExtractionConfig(config.history, config.horizon)
    val_seeds, test_seeds = parse_seed_ranges(recorded['val_seeds']), parse_seed_ranges(recorded.get('test_seeds', ''))
    val = extract(data, val_seeds, extraction, workers) if estimated else load_episodes(data, val_seeds)
    metrics = card_validation_metrics(predictor, card, val)
    if 'test' in card['metrics']:
        windows = card['metrics']['test']['windows']
        metrics['test'] = test_metrics(predictor, card, load_episodes(data, test_seeds), windows)
    if 'test_estimated' in card['metrics']:
        windows = card['metrics']['test_estimated']['windows']
        test = extract(data, test_seeds, extraction, workers)
        metrics['test_estimated'] = test_metrics(predictor, card, test, windows)
    train_seeds = parse_seed_ranges(recorded.get('train_seeds', ''))
    return metrics, train_seeds + val_seeds + test_seeds


def recompute_metrics(path: Path, args: argparse.Namespace, code: GitState) -> dict:
    """The metrics of the card ``path`` from its weights and the current evaluation code (``code``: the tree they
    are computed with, read before any card is rewritten); rewrite the card unless ``--dry-run``."""
    from dynoslam_tools.commands.train import data_sha256

    card, state = load_card(path)
    if card['model'] == ModelName.GAT_FLOW:
        raise UsageError(f'{path}: the metrics of a {ModelName.GAT_FLOW} card are recomputed by re-running it '
                         '(dynoslam card check), not by dynoslam card metrics')
    predictor = predictor_from_state(card, state)
    with deterministic_torch(card.get('provenance', {}).get('threads', 1)):
        if 'fold' in card['data']:  # dynoslam ethucy --train --save: validated on the fold's val files
            from dynoslam_predictor.ethucy import load_files

            metrics = card_validation_metrics(predictor, card, load_files(card['data']['val_files'], args.data))
            files = [args.data / name for name in (*card['data']['train_files'], *card['data']['val_files'])]
            data_hash = files_sha256(files, args.data)
        else:
            metrics, seeds = _simulated_metrics(card, predictor, args.data, args.workers)
            data_hash = data_sha256(args.data, seeds)
    before, after = numeric_leaves(card['metrics']), numeric_leaves(metrics)
    changed = {key: [before.get(key), value] for key, value in after.items() if before.get(key) != value}
    card['metrics'] = {**card['metrics'], **metrics}  # splits this command does not compute are kept
    card['metrics_provenance'] = {
        'commit': code.commit,
        'dirty': code.dirty,
        'modified_files': list(code.modified),
        'command': ['card', 'metrics', repository_relative(path), '--data', DATA_PLACEHOLDER],
        'data_sha256': data_hash,
    }
    if not args.dry_run:
        write_card(card, path)
    return {
        'card': repository_relative(path),
        'written': not args.dry_run,
        'metrics': len(after),
        'changed': changed,
        'metrics_provenance': card['metrics_provenance'],
    }


def run(args: argparse.Namespace) -> dict:
    """``dynoslam card check|metrics``."""
    if args.action == 'metrics':
        code = git_state()  # before the first card is rewritten: the cards are tracked files too
        results = []
        for path in args.cards:
            results.append(recompute_metrics(path, args, code))
            changed = len(results[-1]['changed'])
            print(f'[dynoslam card metrics] {path}: {changed} of {results[-1]["metrics"]} metrics changed', flush=True)
        return {'cards': results}
    result = check(args)
    comparison = result.comparison
    print(
        f'[dynoslam card check] verdict: {result.verdict.value} (weights sha256 '
        f'{"equal" if comparison.weights_identical else "differ"}, max |dw| {comparison.max_weight_difference}, '
        f'max relative metric difference {comparison.max_metric_difference}, '
        f'{len(comparison.differing_metrics)} metrics differ); re-run {result.rerun_time_s:.0f} s',
        flush=True,
    )
    for note in result.notes:
        print(f'[dynoslam card check] note: {note}', flush=True)
    return to_json(result)
