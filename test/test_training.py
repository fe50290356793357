"""Training pipeline on tiny simulated data: the loss falls, a card is written, the weights load back."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from predictor_helpers import simulate_trajectories

from dynoslam_predictor.evaluation import Windows, evaluate
from dynoslam_predictor.models import GatPredictor, load_predictor
from dynoslam_predictor.training import TrainingConfig, save, train

torch.set_num_threads(1)


@pytest.fixture(scope='module')
def scenes() -> list:
    return [simulate_trajectories(seed, max_duration=6.0, num_pedestrians=4) for seed in (11, 12)]


def test_a_few_steps_lower_the_loss_and_write_a_card(scenes: list, tmp_path: Path) -> None:
    small = {'eval_every': 10, 'batch_size': 8, 'val_windows': 40, 'noise_samples': 4, 'num_samples': 8}
    config = TrainingConfig(horizon=10, max_steps=40, noise_steps=3, learning_rate=5e-3, **small)
    predictor, card = train('gat', scenes, scenes, seed=0, config=config, progress=False)
    assert isinstance(predictor, GatPredictor)
    validation = card['metrics']['validation']
    assert card['log']['final_train_loss'] < 0.9 * card['log']['first_train_loss']
    assert card['log']['best_val_ade'] == pytest.approx(validation['ade'])
    assert card['model'] == 'gat' and card['dt'] == pytest.approx(0.1) and card['seed'] == 0
    assert card['noise_scale'] > 0 and 'coverage_2sigma_1.0s' in card['metrics']['validation_stochastic']

    save(predictor, card, tmp_path, 'gat')
    assert json.loads((tmp_path / 'gat.json').read_text())['training']['horizon'] == 10
    assert (tmp_path / 'gat.pt').stat().st_size < 1_000_000
    loaded = load_predictor('gat_stochastic', tmp_path, dt=0.1)
    windows = Windows(scenes, 5, 10)
    rows = windows.spread(40)
    again = evaluate(loaded.net, windows, rows, (1.0,))
    assert again['ade'] == pytest.approx(validation['ade'], rel=1e-6)


def test_training_is_seeded(scenes: list) -> None:
    config = TrainingConfig(
        horizon=5, max_steps=6, eval_every=3, batch_size=4, val_windows=10, noise_steps=0, calibrate=False
    )
    first, _ = train('mlp', scenes[:1], scenes[1:], seed=5, config=config, progress=False)
    second, _ = train('mlp', scenes[:1], scenes[1:], seed=5, config=config, progress=False)
    for a, b in zip(first.net.state_dict().values(), second.net.state_dict().values(), strict=True):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
