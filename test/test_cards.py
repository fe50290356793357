"""Model cards that reproduce their weights: provenance, the pinned reproduce command, ``dynoslam card check``
(identical on a re-run, differs with another seed) and ``dynoslam card metrics`` (from the current code)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from predictor_helpers import simulate_trajectories

from dynoslam_experiments.dataset import generate, load_trajectories
from dynoslam_predictor import provenance
from dynoslam_predictor.ethucy import DT, FOLDS
from dynoslam_predictor.provenance import (
    DATA_PLACEHOLDER,
    Verdict,
    compare_runs,
    git_state,
    pin_steps,
    weights_sha256,
)
from dynoslam_predictor.training import TrainingConfig, save, train
from dynoslam_tools import cli
from dynoslam_tools.arguments import parse_seed_ranges, seed_ranges

SMALL = TrainingConfig(
    horizon=5, max_steps=4, eval_every=2, batch_size=4, val_windows=20, noise_steps=2, noise_samples=4,
    num_samples=4, calibration_windows=10,
)


def dynoslam(*argv: str) -> dict:
    """``dynoslam --json ARGV`` in this process; its JSON result."""
    from dynoslam_tools.commands import card

    args = cli.build_parser(argv[0]).parse_args(list(argv))
    module = card if argv[0] == 'card' else __import__(f'dynoslam_tools.commands.{argv[0]}', fromlist=['run'])
    return module.run(args)


@pytest.fixture(scope='module')
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three short episodes of a 24-episode dataset: train seeds 1, 11 (22 of 0-21 missing), test seed 22."""
    out = tmp_path_factory.mktemp('cards_dataset')
    generate(out, 24, 0, workers=1, progress=False, seeds=[1, 11, 22])
    return out


@pytest.fixture(scope='module')
def init(data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small GAT trained by the library (a tiny configuration the CLI then takes from its card)."""
    directory = tmp_path_factory.mktemp('init')
    scenes = load_trajectories(data, 'train')
    predictor, card = train('gat', scenes, scenes, 0, SMALL, progress=False)
    save(predictor, card, directory, 'gat')
    return directory


@pytest.fixture(scope='module')
def tuned(data: Path, init: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``dynoslam train --init`` with a wall-clock budget: the card of a fine-tune."""
    out = tmp_path_factory.mktemp('tuned')
    dynoslam(
        'train', '--model', 'gat', '--data', str(data), '--seed', '1', '--init', str(init), '--val-fraction', '0.5',
        '--test-windows', '30', '--max-steps', '3', '--max-minutes', '30', '--learning-rate', '1e-4',
        '--out', str(out), '--no-progress',
    )
    return out / 'gat.json'


def test_git_state_is_dirty_only_when_a_tracked_file_is_modified(tmp_path: Path) -> None:
    def git(*argv: str) -> None:
        subprocess.run(['git', '-c', 'user.name=t', '-c', 'user.email=t@t', *argv], cwd=tmp_path, check=True,
                       capture_output=True)

    assert git_state(tmp_path) == provenance.GitState(None, None)  # not a repository
    git('init', '-q')
    (tmp_path / 'code.py').write_text('x = 1\n')
    git('add', 'code.py')
    git('commit', '-q', '-m', 'code')
    head = subprocess.run(['git', 'rev-parse', 'HEAD'], cwd=tmp_path, capture_output=True, text=True).stdout.strip()
    assert git_state(tmp_path) == provenance.GitState(head, False)
    (tmp_path / 'notes.txt').write_text('untracked\n')
    assert git_state(tmp_path).dirty is False
    (tmp_path / 'code.py').write_text('x = 2\n')
    assert git_state(tmp_path) == provenance.GitState(head, True, ('code.py',))


def test_freshly_written_weights_do_not_make_a_training_tree_dirty(tmp_path: Path) -> None:
    """Another run's weights beside a training (``outputs``) are not its code; a modified code file still is."""
    def git(*argv: str) -> None:
        subprocess.run(['git', '-c', 'user.name=t', '-c', 'user.email=t@t', *argv], cwd=tmp_path, check=True,
                       capture_output=True)

    git('init', '-q')
    (tmp_path / 'weights').mkdir()
    for name, text in (('code.py', 'x = 1\n'), ('weights/other_fold.pt', 'w1')):
        (tmp_path / name).write_text(text)
    git('add', '.')
    git('commit', '-q', '-m', 'code and weights')
    (tmp_path / 'weights' / 'other_fold.pt').write_text('w2')  # another fold's training saved its weights
    assert git_state(tmp_path).dirty is True
    assert git_state(tmp_path, outputs=('weights/',)).dirty is False
    (tmp_path / 'code.py').write_text('x = 2\n')
    assert git_state(tmp_path, outputs=('weights/',)) == provenance.GitState(
        git_state(tmp_path).commit, True, ('code.py',))
    shipped = ('src/dynoslam_predictor/dynoslam_predictor/weights/',)
    assert provenance.outputs_of(provenance.PACKAGE_DIR / 'weights') == shipped
    assert provenance.outputs_of(Path('/elsewhere/weights')) == ()


def test_a_card_records_a_modified_tree(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Training from a checkout with a modified tracked file writes ``dirty: true`` and that checkout's HEAD."""
    subprocess.run(['git', 'init', '-q'], cwd=tmp_path, check=True)
    (tmp_path / 'code.py').write_text('x = 1\n')
    subprocess.run(['git', 'add', 'code.py'], cwd=tmp_path, check=True)
    subprocess.run(['git', '-c', 'user.name=t', '-c', 'user.email=t@t', 'commit', '-q', '-m', 'c'], cwd=tmp_path,
                   check=True)
    (tmp_path / 'code.py').write_text('x = 2\n')
    monkeypatch.setattr(provenance, 'PACKAGE_DIR', tmp_path)
    scenes = [simulate_trajectories(11, max_duration=4.0, num_pedestrians=3)]
    config = TrainingConfig(horizon=5, max_steps=2, eval_every=1, batch_size=2, val_windows=5, noise_steps=0,
                            calibrate=False)
    _, card = train('mlp', scenes, scenes, 0, config, progress=False)
    assert card['provenance']['dirty'] is True and card['provenance']['commit'] == git_state(tmp_path).commit
    assert card['provenance']['modified_files'] == ['code.py']
    assert card['commit'] == card['provenance']['commit'] and card['format'] == 2


def test_pinned_command_has_the_steps_run_and_no_budget() -> None:
    argv = ['train', '--model', 'mlp', '--max-minutes', '10.0', '--max-steps', '20000']
    assert pin_steps(argv, 6500, '--max-minutes') == ['train', '--model', 'mlp', '--max-minutes', 'off',
                                                       '--max-steps', '6500']
    assert pin_steps(['ethucy', '--minutes', '2.5'], 406, '--minutes') == ['ethucy', '--minutes', 'off',
                                                                           '--max-steps', '406']
    assert parse_seed_ranges(seed_ranges([0, 1, 2, 5, 7, 8])) == [0, 1, 2, 5, 7, 8]
    assert parse_seed_ranges('') == []


def test_comparison_verdicts() -> None:
    state = {'a': torch.tensor([1.0, 2.0]), 'b': torch.zeros(2, 2)}
    metrics = {'validation': {'ade': 0.3, 'rmse_1.0s': 0.4}, 'test': {'windows': 10}}
    same = compare_runs(metrics, state, json.loads(json.dumps(metrics)), {k: v.clone() for k, v in state.items()})
    assert same.verdict is Verdict.IDENTICAL and same.max_weight_difference == 0.0 and same.max_metric_difference == 0
    nudged = {'a': state['a'] + 1e-7, 'b': state['b']}
    close = compare_runs(metrics, state, metrics, nudged)
    assert close.verdict is Verdict.CLOSE and not close.weights_identical
    assert close.max_weight_difference == pytest.approx(1.19e-7, rel=0.1)  # float32 spacing near 2
    far = compare_runs(metrics, state, metrics, {'a': state['a'] + 1e-3, 'b': state['b']})
    assert far.verdict is Verdict.DIFFERS
    other_metric = {'validation': {'ade': 0.31, 'rmse_1.0s': 0.4}, 'test': {'windows': 10}}
    changed = compare_runs(metrics, state, other_metric, state)
    assert changed.verdict is Verdict.DIFFERS and changed.differing_metrics == ('validation.ade',)
    assert compare_runs(metrics, state, metrics, {'a': state['a']}).verdict is Verdict.DIFFERS  # a tensor missing
    assert weights_sha256(state) == same.actual_sha256 != weights_sha256(nudged)


def test_fine_tune_card_records_its_provenance(tuned: Path, init: Path, data: Path) -> None:
    card = json.loads(tuned.read_text())
    recorded = card['provenance']
    assert recorded['command'][:7] == ['train', '--model', 'gat', '--data', DATA_PLACEHOLDER, '--seed', '1']
    assert str(data) not in ' '.join(recorded['command'] + recorded['reproduce'])  # the data directory is an argument
    assert recorded['command'][recorded['command'].index('--max-minutes') + 1] == '30.0'
    reproduce = recorded['reproduce']
    assert reproduce[reproduce.index('--max-minutes') + 1] == 'off'
    assert reproduce[reproduce.index('--max-steps') + 1] == '3' == str(recorded['steps'])
    assert recorded['stopped_by'] == 'max_steps' and recorded['kept_step'] == card['log']['best_step']
    assert recorded['threads'] == 1 and recorded['deterministic_algorithms'] is True and recorded['seed'] == 1
    assert recorded['versions']['torch'] == torch.__version__ and recorded['versions']['numpy'] == np.__version__
    assert recorded['dirty'] == git_state().dirty and recorded['commit'] == git_state().commit
    assert recorded['output'] == 'gat.json' and len(recorded['data_sha256']) == 64
    assert recorded['weights_sha256'] == weights_sha256(torch.load(tuned.with_suffix('.pt'), weights_only=True))
    initial_card = json.loads((init / 'gat.json').read_text())
    origin = card['data']['initialised_from']
    assert origin['commit'] == initial_card['provenance']['commit']
    assert origin['weights_sha256'] == initial_card['provenance']['weights_sha256']


def test_check_reproduces_the_card_and_a_changed_seed_differs(
    tuned: Path, data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    result = dynoslam('card', 'check', str(tuned), '--data', str(data))
    assert result['verdict'] == 'identical', result
    assert result['comparison']['max_weight_difference'] == 0.0 and result['comparison']['differing_metrics'] == []
    assert '--max-minutes' in result['command'] and str(data) in result['command']
    assert 'verdict: identical' in capsys.readouterr().out

    card = json.loads(tuned.read_text())
    reproduce = card['provenance']['reproduce']
    reproduce[reproduce.index('--seed') + 1] = '2'
    card['provenance']['dirty'] = True  # as if trained on a modified tree: the check says so
    changed = tmp_path / 'gat.json'
    changed.write_text(json.dumps(card))
    changed.with_suffix('.pt').write_bytes(tuned.with_suffix('.pt').read_bytes())
    other = dynoslam('card', 'check', str(changed), '--data', str(data))
    assert other['verdict'] == 'differs' and other['comparison']['max_weight_difference'] > 0.0
    assert other['card_dirty'] is True and any('modified tree' in note for note in other['notes'])
    assert not any('modified tree: its commit' in note for note in result['notes']) or result['card_dirty']
    assert 'verdict: differs' in capsys.readouterr().out


def test_card_metrics_recomputes_the_same_metrics_and_keeps_unknown_fields(tuned: Path, data: Path,
                                                                           tmp_path: Path) -> None:
    card = json.loads(tuned.read_text())
    card['calibration'] = {'written by': 'another command'}
    card['metrics']['validation']['ade'] = 1.0  # as an older evaluation code would have had it
    copy = tmp_path / 'gat.json'
    copy.write_text(json.dumps(card))
    copy.with_suffix('.pt').write_bytes(tuned.with_suffix('.pt').read_bytes())
    result = dynoslam('card', 'metrics', str(copy), '--data', str(data))['cards'][0]
    assert result['changed'] == {'validation.ade': [1.0, json.loads(tuned.read_text())['metrics']['validation']['ade']]}
    rewritten = json.loads(copy.read_text())
    assert rewritten['metrics'] == json.loads(tuned.read_text())['metrics']  # the training's own metrics, again
    assert rewritten['calibration'] == {'written by': 'another command'}
    assert rewritten['metrics_provenance']['command'][:2] == ['card', 'metrics']
    assert rewritten['metrics_provenance']['data_sha256'] == card['provenance']['data_sha256']


def test_card_check_refuses_a_card_without_a_reproduce_command(tuned: Path, data: Path, tmp_path: Path) -> None:
    card = json.loads(tuned.read_text())
    del card['provenance']
    old = tmp_path / 'gat.json'
    old.write_text(json.dumps(card))
    assert cli.main(['card', 'check', str(old), '--data', str(data)]) == 2


def _write_ethucy_file(path: Path, seed: int) -> None:
    """A synthetic scene in the ``frame ped_id x y`` format, 0.4 s steps."""
    scene = simulate_trajectories(seed, max_duration=14.0, num_pedestrians=3)
    rows = [
        (frame * 10, ped, *scene.positions[frame * 4, ped])
        for frame in range(len(scene.positions) // 4)
        for ped in range(scene.positions.shape[1])
        if np.isfinite(scene.positions[frame * 4, ped]).all()
    ]
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, np.array(rows), fmt=['%d', '%d', '%.4f', '%.4f'])


def test_ethucy_cards_have_the_same_provenance_and_reproduce(tmp_path: Path) -> None:
    """``dynoslam ethucy --train --save`` on tiny synthetic files of the ETH fold: a checkable card."""
    data = tmp_path / 'ethucy'
    for number, name in enumerate((*FOLDS['ETH'].train, *FOLDS['ETH'].val)):
        _write_ethucy_file(data / name, 30 + number)
    out = tmp_path / 'weights'
    dynoslam('ethucy', '--model', 'mlp', '--train', '--save', '--train-only', '--folds', 'ETH', '--minutes', '20',
             '--max-steps', '2', '--noise-steps', '1', '--data', str(data), '--out', str(out))
    path = out / 'ethucy_eth' / 'mlp.json'
    card = json.loads(path.read_text())
    recorded = card['provenance']
    assert card['dt'] == pytest.approx(DT) and recorded['output'] == 'ethucy_eth/mlp.json'
    assert recorded['reproduce'][recorded['reproduce'].index('--minutes') + 1] == 'off'
    assert recorded['reproduce'][recorded['reproduce'].index('--max-steps') + 1] == str(recorded['steps'])
    assert DATA_PLACEHOLDER in recorded['reproduce'] and str(data) not in recorded['reproduce']
    assert recorded['reproduce'][recorded['reproduce'].index('--rotation') + 1] == 'on'
    assert card['training']['rotation_augmentation'] is True and card['training']['eval_every'] == 100
    page = tmp_path / 'check.md'
    assert cli.main(['card', 'check', str(path), '--data', str(data), '--write', str(page)]) == 0
    assert '| verdict | identical |' in page.read_text()
    assert dynoslam('card', 'metrics', str(path), '--data', str(data))['cards'][0]['changed'] == {}
