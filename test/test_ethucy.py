"""ETH/UCY evaluation: loader grid, windowing, metrics on hand-computed cases, the no-future-leak guarantee and
the CVM on a real scene (data read from $DYNOSLAM_ETHUCY or ../shared/data/ethucy)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import pytest

from dynoslam_predictor import ethucy
from dynoslam_predictor.cvm import CvmPredictor
from dynoslam_predictor.ethucy import (
    FOLDS,
    PREDICTED,
    SCENES,
    EthUcyResult,
    FoldMetrics,
    FoldTraining,
    default_data_dir,
    evaluate,
    evaluate_fold,
    evaluate_scenes,
    history_at,
    load_files,
    load_scene,
    predictor_factory,
    weights_dir,
    windows,
)
from dynoslam_predictor.interface import ForecastBatch, History, Trajectories
from dynoslam_tools.commands.ethucy import add_arguments as add_ethucy_arguments
from dynoslam_tools.commands.ethucy import run as run_ethucy

# Outside CI a clone without the data beside it skips these; in CI (CI=true) missing data is a failure.
needs_data = pytest.mark.skipif(
    not default_data_dir().is_dir() and os.environ.get('CI') != 'true', reason='ETH/UCY data not found'
)


def spans_scene(spans: dict[int, tuple[int, int]], steps: int, velocity: float = 1.0) -> Trajectories:
    """Straight-line walkers along x at ``velocity`` [m/step], walker k on y = k, present on rows [first, last]."""
    positions = np.full((steps, len(spans), 2), np.nan)
    for column, (first, last) in spans.items():
        rows = np.arange(first, last + 1)
        positions[rows, column] = np.column_stack((velocity * rows, np.full(len(rows), float(column))))
    return Trajectories(positions=positions, ids=np.arange(len(spans)), dt=0.4)


# Walker 0 on rows 0..24 (starts 0..5), 1 on 3..22 (start 3), 2 on 10..30 (starts 10, 11).
SCENE = spans_scene({0: (0, 24), 1: (3, 22), 2: (10, 30)}, 31)


class Recorder:
    """Wraps a predictor and keeps a copy of every history it is given."""

    name = 'recorder'

    def __init__(self, inner: CvmPredictor) -> None:
        self.inner = inner
        self.calls: list[tuple[History, int]] = []

    def predict(self, history: History, horizon: int, num_samples: int = 0, seed: int = 0) -> ForecastBatch:
        self.calls.append((History(history.positions.copy(), history.dt, history.robot), horizon))
        return self.inner.predict(history, horizon, num_samples, seed)


class OffsetPredictor:
    """CVM shifted by (1.5, 0) m with unit covariance; samples: the shifted and the unshifted CVM."""

    name = 'offset'

    def predict(self, history: History, horizon: int, num_samples: int = 0, seed: int = 0) -> ForecastBatch:
        cvm = CvmPredictor().predict(history, horizon).means
        means = cvm + np.array([1.5, 0.0])
        covariances = np.broadcast_to(np.eye(2), (*means.shape[:2], 2, 2)).copy()
        return ForecastBatch(means=means, covariances=covariances, samples=np.stack([means, cvm]))


def test_loader_puts_frames_on_a_grid_with_sorted_ids(tmp_path: Path) -> None:
    # frames 100..140 step 10 -> rows 0..4; frame 130 is empty (row 3 all NaN); ids 7 and 3 -> columns [3, 7]
    path = tmp_path / 'scene.txt'
    path.write_text('100\t7\t1.0\t2.0\n100\t3\t5.0\t6.0\n110\t7\t1.5\t2.5\n120\t3\t5.5\t6.5\n140\t3\t7.0\t8.0\n')
    traj = load_scene(path)
    assert traj.positions.shape == (5, 2, 2) and traj.dt == 0.4 and traj.robot is None
    assert traj.ids.tolist() == [3, 7]
    np.testing.assert_array_equal(traj.positions[:, 0, 0], [5.0, np.nan, 5.5, np.nan, 7.0])
    np.testing.assert_array_equal(traj.positions[:, 1, 1], [2.0, 2.5, np.nan, np.nan, np.nan])


@pytest.mark.parametrize('text', ['0 1 0 0\n15 1 1 1\n', '0 1 0 0\n0 1 1 1\n'])
def test_loader_rejects_off_grid_frames_and_duplicates(tmp_path: Path, text: str) -> None:
    path = tmp_path / 'bad.txt'
    path.write_text(text)
    with pytest.raises(ValueError):
        load_scene(path)


def test_windows_are_the_20_step_spans_and_histories_hold_every_present_pedestrian() -> None:
    found = {w.step: w for w in windows(SCENE)}
    assert sorted(found) == [7, 8, 9, 10, 11, 12, 17, 18]  # starts 0..5, 10, 11 plus the 7 observed steps
    assert [found[t].evaluated.tolist() for t in (10, 11, 17)] == [[0, 1], [0], [2]]
    # at step 11: walkers 0 and 1 full, 2 entered at row 10 -> neighbour, NaN before its track
    history = found[11].history
    assert history.positions.shape == (3, 8, 2)
    assert np.isnan(history.positions[2, :6]).all() and np.isfinite(history.positions[2, 6:]).all()
    # at step 10 walker 2 has a single position: not predictable, not in the history
    assert found[10].history.positions.shape[0] == 2
    assert found[17].history.positions.shape[0] == 3  # walkers 0 and 1 are neighbours until they leave
    np.testing.assert_array_equal(found[11].future[0], SCENE.positions[12:24, 0])


def test_straight_walkers_give_zero_error_for_cvm() -> None:
    result = evaluate_scenes([SCENE], CvmPredictor(), num_samples=20)
    assert result.windows == 8 and result.pedestrians == 9
    assert result.ade == pytest.approx(0.0, abs=1e-12) and result.fde == pytest.approx(0.0, abs=1e-12)
    assert result.best_ade == pytest.approx(0.0, abs=1e-12)
    assert result.calibration is None  # zero covariance: coverage undefined


def test_walker_that_stops_has_the_hand_computed_error() -> None:
    # 1 m/step for rows 0..7, then standing still at x = 7 for rows 8..19: CVM error at step k is k metres,
    # so ADE = mean(1..12) = 6.5 and FDE = 12
    positions = np.zeros((20, 1, 2))
    positions[:, 0, 0] = np.minimum(np.arange(20), 7)
    result = evaluate_scenes([Trajectories(positions, np.array([0]), 0.4)], CvmPredictor(), num_samples=0)
    assert result.windows == 1 and result.ade == pytest.approx(6.5) and result.fde == pytest.approx(12.0)
    assert result.best_ade is None and result.best_fde is None  # no samples


def test_best_of_n_and_coverage() -> None:
    # every mean is 1.5 m off with unit covariance: d² = 2.25, outside 1 sigma, inside 2 sigma; one sample is exact
    result = evaluate_scenes([SCENE], OffsetPredictor(), num_samples=2)
    assert result.ade == pytest.approx(1.5) and result.fde == pytest.approx(1.5)
    assert result.best_ade == pytest.approx(0.0, abs=1e-12) and result.best_fde == pytest.approx(0.0, abs=1e-12)
    assert result.calibration.coverage[1] == result.final.coverage[1] == 0.0
    assert result.calibration.coverage[2] == result.final.coverage[2] == 1.0
    assert result.calibration.nll == pytest.approx(0.5 * 2.25 + np.log(2.0 * np.pi))


def test_folds_leave_one_scene_out() -> None:
    assert list(FOLDS) == ['ETH', 'HOTEL', 'UNIV', 'ZARA1', 'ZARA2']
    assert FOLDS['UNIV'].test == ('all_data/students001.txt', 'all_data/students003.txt')
    for fold in FOLDS.values():
        tested = {Path(name).stem for name in fold.test}
        trained = {Path(name).stem.removesuffix('_train') for name in fold.train}
        assert trained == set(SCENES) - tested and len(fold.val) == len(fold.train)
        assert 'crowds_zara03' in trained and 'uni_examples' in trained
    assert weights_dir('ZARA1').name == 'ethucy_zara1'


def test_data_directory_from_the_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    (tmp_path / 'all_data').mkdir()
    (tmp_path / 'all_data' / 'x.txt').write_text('0 1 0 0\n10 1 1 0\n')
    monkeypatch.setenv('DYNOSLAM_ETHUCY', str(tmp_path))
    assert default_data_dir() == tmp_path
    assert load_files(['all_data/x.txt'])[0].positions.shape == (2, 1, 2)


@needs_data
def test_no_history_reads_a_step_after_its_last_observed_one() -> None:
    """Every history the predictor gets equals the one built from the scene cut right after its last observed
    step, so no later position can be in it; the forecasts are bit-identical."""
    recorder = Recorder(CvmPredictor())
    evaluate_fold(FOLDS['ZARA1'], recorder, num_samples=0)
    scene = load_files(FOLDS['ZARA1'].test)[0]
    steps = [window.step for window in windows(scene)]
    assert len(recorder.calls) == len(steps) > 500
    for (seen, horizon), step in zip(recorder.calls, steps, strict=True):
        cut = Trajectories(scene.positions[: step + 1].copy(), scene.ids, scene.dt)
        expected, _ = history_at(cut, step)
        assert horizon == PREDICTED and seen.robot is None
        np.testing.assert_array_equal(seen.positions, expected.positions)
        forecast, reference = recorder.inner.predict(seen, PREDICTED), recorder.inner.predict(expected, PREDICTED)
        assert np.array_equal(forecast.means, reference.means)


@needs_data
def test_poisoned_future_changes_no_history() -> None:
    # positions after the step replaced by 1e6 (where present) or NaN (everywhere): same history, same columns
    scene = load_files(FOLDS['HOTEL'].test)[0]
    for step in range(7, len(scene.positions), 37):
        for poison in (1e6, np.nan):
            positions = scene.positions.copy()
            future = positions[step + 1 :]
            future[np.isfinite(future) | np.isnan(poison)] = poison
            history, agents = history_at(Trajectories(positions, scene.ids, scene.dt), step)
            reference, reference_agents = history_at(scene, step)
            np.testing.assert_array_equal(history.positions, reference.positions)
            np.testing.assert_array_equal(agents, reference_agents)


@needs_data
def test_cvm_on_zara1_matches_the_reference_run() -> None:
    # the 5-fold run gave 0.534 / 1.148 on average (ZARA1: 0.427 / 0.952, 705 windows, 2356 pedestrians)
    calls: list[tuple[str, int, int]] = []

    def factory(fold: str, train: list[Trajectories], val: list[Trajectories]) -> CvmPredictor:
        calls.append((fold, len(train), len(val)))
        return CvmPredictor()

    result = evaluate(factory, folds=['ZARA1'], num_samples=0)
    assert calls == [('ZARA1', 7, 7)]
    zara1 = result.folds['ZARA1']
    assert (zara1.windows, zara1.pedestrians) == (705, 2356)
    assert zara1.ade == pytest.approx(0.427, abs=1e-3) and zara1.fde == pytest.approx(0.952, abs=1e-3)
    assert result.average.ade == zara1.ade


def cli_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_ethucy_arguments(parser)
    return parser.parse_args(list(argv))


@needs_data
def test_run_ethucy_cvm_prints_a_table(capsys: pytest.CaptureFixture[str]) -> None:
    result = run_ethucy(cli_args('--folds', 'HOTEL', '--samples', '0', '--json'))
    assert result['model'] == 'cvm' and result['observed'] == 8 and result['predicted'] == 12
    assert result['folds']['HOTEL']['ade'] == pytest.approx(0.319, abs=1e-3)
    assert '| HOTEL | 445 |' in capsys.readouterr().err


def test_learned_models_are_trained_per_fold_or_loaded_from_the_fold_directory(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    calls: list[tuple] = []

    def train_fold(model: str, fold: str, train: list, val: list, seed: int, training: FoldTraining) -> None:
        calls.append((model, len(train), len(val), seed, training))

    monkeypatch.setattr(ethucy, 'train_fold', train_fold)
    monkeypatch.setattr('dynoslam_predictor.models.load_predictor', lambda *args, **kwargs: calls.append(args))
    monkeypatch.setattr(ethucy, 'WEIGHTS_DIR', tmp_path)
    predictor_factory('gat', True, seed=3, training=FoldTraining(minutes=2.0))('ZARA1', [SCENE], [SCENE, SCENE])
    with pytest.raises(ethucy.MissingWeightsError, match='no shipped gat_stochastic weights'):
        predictor_factory('gat_stochastic', False)('ZARA1', [], [])
    (tmp_path / 'ethucy_zara1').mkdir()
    (tmp_path / 'ethucy_zara1' / 'gat.pt').touch()
    predictor_factory('gat_stochastic', False)('ZARA1', [], [])
    budget = FoldTraining(minutes=2.0, noise_steps=200, save_to=None)
    assert calls == [('gat', 1, 2, 3, budget), ('gat_stochastic', tmp_path / 'ethucy_zara1')]


def test_goals_compare_with_cvm_on_the_same_windows() -> None:
    def fold(ade: float, fde: float, best: tuple[float, float] | tuple[None, None] = (None, None)) -> FoldMetrics:
        return FoldMetrics(1, 1, ade, fde, *best, None, None)

    cvm = EthUcyResult({'ETH': fold(1.0, 2.0)}, fold(0.5, 1.0))
    model = EthUcyResult({'ETH': fold(0.8, 1.9)}, fold(0.4, 0.9, (0.25, 0.6)))
    relative = ethucy.relative_to_cvm(model, cvm)
    assert (relative.folds['ETH'].ade, relative.folds['ETH'].fde) == pytest.approx((0.8, 0.95))
    assert (relative.average.ade, relative.average.fde) == pytest.approx((0.8, 0.9))
    assert relative.vs_cvm_met and relative.best_of_n_met is False  # best FDE 0.6 > 0.55


def test_a_fold_flow_head_trains_on_the_folds_shipped_gat_and_its_card_pins_the_fold_command(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """The wiring of ``--model gat_flow --train``: the fold's windows (history 7, 12 steps of 0.4 s) and the
    fold's shipped GAT as the frozen encoder go to ``flow.train_flow``; the card gets the fold, its files, the
    data fingerprint and the command pinned to the steps run, and is saved under the fold's directory."""
    import json

    import torch

    from dynoslam_predictor import flow
    from dynoslam_predictor.provenance import files_sha256, weights_sha256

    seen: dict = {}

    def fake_train(train, val, seed, encoder_card, encoder_state, config, flow_config, progress):
        seen.update(train=train, val=val, seed=seed, card=encoder_card, state=encoder_state, config=config,
                    flow=flow_config)
        return 'predictor', {'data': {}, 'provenance': {}, 'log': {'steps': 750}}

    monkeypatch.setattr(flow, 'train_flow', fake_train)
    monkeypatch.setattr(flow, 'save_flow', lambda predictor, card, directory: seen.update(saved=(card, directory)))
    for name in (*FOLDS['ZARA1'].train, *FOLDS['ZARA1'].val):
        (tmp_path / 'data' / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / 'data' / name).write_text('0 1 0 0\n')
    command = ('ethucy', '--model', 'gat_flow', '--train', '--folds', '{fold}', '--minutes', '7.0')
    training = FoldTraining(minutes=7.0, eval_every=250, save_to=tmp_path / 'out', command=command,
                            data_dir=tmp_path / 'data')
    assert ethucy.train_fold('gat_flow', 'ZARA1', [SCENE], [SCENE], 5, training) == 'predictor'
    shipped = ethucy.weights_dir('ZARA1')
    assert seen['card'] == json.loads((shipped / 'gat.json').read_text())
    assert weights_sha256(seen['state']) == weights_sha256(torch.load(shipped / 'gat.pt', weights_only=True))
    assert (seen['train'].history, seen['train'].horizon, seen['train'].dt) == (7, 12, 0.4)
    assert seen['flow'].horizon == 12 and seen['config'].metric_times == pytest.approx((2.4, 4.8))
    assert (seen['config'].max_minutes, seen['config'].eval_every, seen['seed']) == (7.0, 250, 5)
    card, directory = seen['saved']
    assert directory == tmp_path / 'out' / 'ethucy_zara1'
    assert card['data']['fold'] == 'ZARA1' and card['data']['encoder'] == 'ethucy_zara1/gat.json'
    assert card['provenance']['reproduce'][card['provenance']['reproduce'].index('--max-steps') + 1] == '750'
    assert 'off' in card['provenance']['reproduce'] and 'ZARA1' in card['provenance']['command']
    files = [tmp_path / 'data' / name for name in (*FOLDS['ZARA1'].train, *FOLDS['ZARA1'].val)]
    assert card['provenance']['data_sha256'] == files_sha256(files, tmp_path / 'data')
