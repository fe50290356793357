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
from dynoslam_predictor.training import Selection, TrainingConfig, card_config, save, train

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


def test_selection_by_the_rmse_at_the_horizon_keeps_its_best_state_and_the_card_says_so(scenes: list) -> None:
    config = TrainingConfig(horizon=10, max_steps=30, eval_every=10, batch_size=8, val_windows=40, noise_steps=0,
                            calibrate=False, learning_rate=5e-3, selection=Selection.RMSE_HORIZON)
    _, card = train('gat', scenes, scenes, seed=0, config=config, progress=False)
    validation = card['metrics']['validation']
    assert card['log']['best_val_rmse_horizon'] == pytest.approx(validation['rmse_1.0s'])  # horizon 10 = 1 s
    assert 'best_val_ade' not in card['log']
    stored = json.loads(json.dumps(card))
    assert stored['training']['selection'] == 'rmse_horizon'
    assert card_config(stored).selection is Selection.RMSE_HORIZON
    del stored['training']['selection']  # a card from before the option was early-stopped by the ADE
    assert card_config(stored).selection is Selection.ADE


def test_the_network_turns_with_the_scene_so_rotation_augmentation_only_teaches_still_agents(scenes: list) -> None:
    """Ego-frame features: a forecast of the turned scene is the turned forecast for every moving agent."""
    from dynoslam_predictor.network import MotionNet, rollout

    net = MotionNet(TrainingConfig().network('gat'))
    windows = Windows(scenes, 5, 10)
    batch = windows.batch(windows.spread(12))
    angles = np.linspace(-3.0, 3.0, len(batch.past))
    turned = batch.rotated(angles)
    with torch.no_grad():
        forecast = rollout(net, batch.state(), 10, batch.dt).numpy()
        forecast_turned = rollout(net, turned.state(), 10, batch.dt).numpy()
    cos, sin = np.cos(angles)[:, None, None], np.sin(angles)[:, None, None]
    x, y = forecast[..., 0], forecast[..., 1]
    back = np.stack([cos * x - sin * y, sin * x + cos * y], -1)
    velocity = batch.past[:, :, -1] - batch.past[:, :, -2]
    moving = np.isfinite(velocity).all(-1) & (np.linalg.norm(np.nan_to_num(velocity), axis=-1) > 1e-3)
    assert moving.sum() > 10
    np.testing.assert_allclose(forecast_turned[moving], back[moving], atol=1e-4)
    np.testing.assert_allclose(turned.rotated(-angles).future, batch.future, atol=1e-12)


def test_rotation_augmentation_is_seeded_and_changes_the_training(scenes: list) -> None:
    config = TrainingConfig(
        horizon=5, max_steps=6, eval_every=3, batch_size=4, val_windows=10, noise_steps=2, noise_samples=2,
        calibrate=False, rotation_augmentation=True,
    )
    runs = [train('gat', scenes[:1], scenes[1:], seed=5, config=config, progress=False)[0] for _ in range(2)]
    plain, _ = train('gat', scenes[:1], scenes[1:], seed=5, progress=False,
                     config=TrainingConfig(**{**config.__dict__, 'rotation_augmentation': False}))
    first, second = (list(run.net.state_dict().values()) for run in runs)
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a.numpy(), b.numpy())
    assert any(not torch.equal(a, b) for a, b in zip(first, plain.net.state_dict().values(), strict=True))


def test_padded_chunks_partition_the_windows_at_the_least_padded_cost() -> None:
    from itertools import combinations

    from dynoslam_predictor.evaluation import padded_chunks

    sizes = np.array([3, 40, 1, 38, 2, 5, 75, 4])
    chunks = padded_chunks(sizes, overhead=500)
    assert sorted(np.concatenate(chunks).tolist()) == list(range(len(sizes)))

    def cost(parts: list) -> float:
        return sum(len(part) * (sizes[part].max() + 1) * sizes[part].max() + 500 for part in parts)

    # Against every split of the size-sorted windows into contiguous chunks (2^7 of them).
    order = np.argsort(-sizes, kind='stable')
    best = min(
        cost([order[a:b] for a, b in zip((0, *cuts), (*cuts, len(order)), strict=True)])
        for count in range(len(order))
        for cuts in combinations(range(1, len(order)), count)
    )
    assert cost(chunks) == pytest.approx(best)
    assert [75] in [sizes[part].tolist() for part in chunks]  # the 75-agent window is not padded into the others
    assert len(padded_chunks(sizes, overhead=1e12)) == 1  # overhead dominating: one batch as before


def test_the_chunked_losses_equal_the_padded_batch_means(scenes: list) -> None:
    """``rollout_loss`` and the NLL sum over chunks of similar window sizes; the value is the padded batch's."""
    from dynoslam_predictor.evaluation import Batch
    from dynoslam_predictor.network import MotionNet, rollout
    from dynoslam_predictor.training import gaussian_nll, rollout_loss

    torch.manual_seed(3)
    net = MotionNet(TrainingConfig().network('gat'))
    torch.nn.init.normal_(net.out.weight, std=0.05)
    windows = Windows(scenes, 5, 10)
    many = windows.batch(windows.spread(8))
    few = Windows(scenes[:1], 5, 10)
    small = few.batch(few.spread(4)[:4])
    small = Batch(small.past[:, :2], small.future[:, :2], small.robot_past, small.dt)  # 2 agents of 4
    agents = many.past.shape[1]
    pad = np.full((len(small.past), agents - 2, *small.past.shape[2:]), np.nan)
    pad_future = np.full((len(small.past), agents - 2, *small.future.shape[2:]), np.nan)
    batch = Batch(
        np.concatenate([many.past, np.concatenate([small.past, pad], 1)]),
        np.concatenate([many.future, np.concatenate([small.future, pad_future], 1)]),
        np.concatenate([many.robot_past, small.robot_past]),
        many.dt,
    )
    assert len(batch.chunks(overhead=0.0)) > 1
    future, known = batch.target()
    padded = ((rollout(net, batch.state(), 10, batch.dt) - future) ** 2).sum(-1)[known].mean()
    assert rollout_loss(net, batch).item() == pytest.approx(padded.item(), rel=1e-5)
    # The NLL draws its Monte-Carlo noise per chunk (other draws than one padded batch): finite, and seeded.
    first = gaussian_nll(net, batch, 2, torch.Generator().manual_seed(0)).item()
    assert np.isfinite(first) and gaussian_nll(net, batch, 2, torch.Generator().manual_seed(0)).item() == first
