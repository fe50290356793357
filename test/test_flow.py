"""The flow-matching head (``gat_flow``): shapes, training, seeded sampling, PSD covariances, the protocol and
``load_predictor``, the Euler integration against an exact velocity field, and the offline scores."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from dynoslam_common.models import ModelName
from dynoslam_predictor.evaluation import Windows
from dynoslam_predictor.flow import (
    FlowConfig,
    FlowPredictor,
    FlowTrainer,
    FlowTrainingConfig,
    Targets,
    flow_matching_loss,
    integrate,
    new_flow_net,
    save_flow,
    targets,
    train_flow,
)
from dynoslam_predictor.interface import History, Predictor, Trajectories
from dynoslam_predictor.models import load_predictor
from dynoslam_predictor.network import MotionNet, NetConfig
from dynoslam_predictor.scoring import better, calibrated, score

DT = 0.1
HORIZON = 6  # short flows keep the tests fast; the shipped one has 20 steps


@pytest.fixture(autouse=True)
def _one_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def encoder() -> tuple[NetConfig, dict]:
    """A GAT with random (non-zero) output weights, so its rollout is not just constant velocity."""
    config = NetConfig()
    torch.manual_seed(3)
    net = MotionNet(config)
    torch.nn.init.normal_(net.out.weight, std=0.05)
    return config, net.state_dict()


def predictor(base: str = 'gat', hidden: int = 32, samples: int = 8) -> FlowPredictor:
    config, state = encoder()
    net = new_flow_net(config, state, FlowConfig(horizon=HORIZON, hidden=hidden, layers=2, base=base,
                                                 num_samples=samples), seed=0)
    return FlowPredictor(net, DT)


def history(pedestrians: int = 4, seed: int = 0, robot: bool = True) -> History:
    rng = np.random.default_rng(seed)
    start = rng.uniform(-3, 3, (pedestrians, 1, 2))
    velocity = rng.normal(0, 1, (pedestrians, 1, 2))
    positions = start + velocity * DT * np.arange(6)[None, :, None] + rng.normal(0, 0.01, (pedestrians, 6, 2))
    positions[0, :2] = np.nan  # a track that started late
    robot_positions = np.column_stack([np.linspace(0, 0.5, 6), np.zeros(6)]) if robot else None
    return History(positions, DT, robot_positions)


def scenes(count: int = 3, steps: int = 40) -> list[Trajectories]:
    """Pedestrians walking on curved paths (the future is learnable from the past)."""
    out = []
    for number in range(count):
        rng = np.random.default_rng(number)
        t = DT * np.arange(steps)[:, None]
        heading = rng.uniform(-np.pi, np.pi, 3)[None] + 0.4 * t
        speed = rng.uniform(0.8, 1.4, 3)[None]
        start = rng.uniform(-4, 4, (3, 2))
        x = start[None, :, 0] + np.cumsum(speed * np.cos(heading) * DT, axis=0)
        y = start[None, :, 1] + np.cumsum(speed * np.sin(heading) * DT, axis=0)
        out.append(Trajectories(np.stack([x, y], axis=-1), np.arange(3), DT, np.zeros((steps, 2)) - 10.0))
    return out


def test_forecast_shapes_horizon_extension_and_empty_history() -> None:
    model = predictor()
    forecast = model.predict(history(), HORIZON, num_samples=5, seed=1)
    assert forecast.means.shape == (4, HORIZON, 2)
    assert forecast.covariances.shape == (4, HORIZON, 2, 2)
    assert forecast.samples.shape == (5, 4, HORIZON, 2)
    assert np.isfinite(forecast.means).all() and np.isfinite(forecast.covariances).all()
    longer = model.predict(history(), HORIZON + 4, num_samples=5, seed=1)
    assert longer.means.shape == (4, HORIZON + 4, 2)
    np.testing.assert_array_equal(longer.means[:, :HORIZON], forecast.means)
    step = forecast.means[:, -1] - forecast.means[:, -2]  # beyond the flow's horizon: its last displacement
    np.testing.assert_allclose(longer.means[:, -1], forecast.means[:, -1] + 4 * step, atol=1e-5)
    assert model.predict(history(), HORIZON).samples.shape[0] == model.num_samples  # 0 asks for the default
    model.num_samples = 0
    mean_only = model.predict(history(), HORIZON)
    assert mean_only.samples is None and not mean_only.covariances.any()
    np.testing.assert_array_equal(mean_only.means, forecast.means)  # the centre does not depend on the samples
    np.testing.assert_array_equal(model.predict_mean(history(), HORIZON), forecast.means)
    empty = model.predict(History(np.zeros((0, 6, 2)), DT), HORIZON, num_samples=3)
    assert empty.means.shape == (0, HORIZON, 2) and empty.samples.shape == (3, 0, HORIZON, 2)
    with pytest.raises(ValueError, match='dt'):
        model.predict(History(history().positions, 0.2), HORIZON)


def test_the_flow_is_rotation_and_translation_equivariant() -> None:
    """Ego-frame condition, base and target: turning and shifting the scene turns and shifts the samples."""
    model, original = predictor(), history()
    angle, shift = 0.7, np.array([2.0, -1.0])
    turn = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    moved = History(original.positions @ turn.T + shift, DT, original.robot @ turn.T + shift)
    first, second = (model.predict(h, HORIZON, num_samples=4, seed=2) for h in (original, moved))
    np.testing.assert_allclose(second.samples, first.samples @ turn.T + shift, atol=2e-4)
    np.testing.assert_allclose(second.covariances, turn @ first.covariances @ turn.T, atol=2e-5)


def test_sampling_is_deterministic_for_a_seed_and_covariances_are_psd() -> None:
    model = predictor(hidden=64)
    first, again, other = (model.predict(history(6), HORIZON, num_samples=16, seed=s) for s in (7, 7, 8))
    np.testing.assert_array_equal(first.samples, again.samples)
    np.testing.assert_array_equal(first.covariances, again.covariances)
    assert np.abs(first.samples - other.samples).max() > 1e-3
    eigenvalues = np.linalg.eigvalsh(first.covariances)
    assert eigenvalues.min() > 0.0  # 16 samples of a 2-D spread: positive definite
    np.testing.assert_allclose(first.covariances, np.swapaxes(first.covariances, -1, -2))
    centred = first.samples - first.means  # the second moment about the centre (forecast_from_samples)
    np.testing.assert_allclose(first.covariances[..., 0, 1], (centred[..., 0] * centred[..., 1]).mean(axis=0))


def test_one_euler_step_of_the_exact_field_maps_noise_to_the_target() -> None:
    """v = x1 - x0 on the straight path: one Euler step from x0 lands on x1 (and K steps too), numerically."""
    generator = torch.Generator().manual_seed(0)
    x0, x1 = torch.randn((50, 2 * HORIZON), generator=generator), torch.randn((50, 2 * HORIZON), generator=generator)
    condition = torch.zeros(50, 1)

    def exact(x: torch.Tensor, t: torch.Tensor, _: torch.Tensor) -> torch.Tensor:
        return (x1 - x) / (1.0 - t[:, None])  # the conditional field towards x1: x1 - x0 on the path

    for steps in (1, 3):
        np.testing.assert_allclose(integrate(exact, x0, condition, steps).numpy(), x1.numpy(), atol=1e-5)
    assert float(flow_matching_loss(exact, x1, condition, x0, torch.rand(50, generator=generator))) < 1e-10
    constant = integrate(lambda x, t, c: x1 - x0, x0, condition, 1)
    np.testing.assert_allclose(constant.numpy(), x1.numpy(), atol=1e-6)


def test_the_predictor_with_the_exact_field_samples_the_true_future() -> None:
    """Through condition, standardisation, Euler integration and decoding: every sample is the true future."""
    model = predictor()
    past = history(5)
    rng = np.random.default_rng(4)
    future = past.positions[:, -1:] + np.cumsum(rng.normal(0.1, 0.05, (5, HORIZON, 2)), axis=1)
    with torch.inference_mode():
        conditioned = model._conditioned(past)
        x1 = model.net.standardise(torch.as_tensor(future, dtype=torch.float32), conditioned)
    samples = 6

    def exact(x: torch.Tensor, t: torch.Tensor, _: torch.Tensor) -> torch.Tensor:
        return (x1.repeat(len(x) // len(x1), 1) - x) / (1.0 - t[:, None])

    model.net.velocity = exact
    forecast = model.predict(past, HORIZON, num_samples=samples, seed=3)
    np.testing.assert_allclose(forecast.means, future, atol=1e-4)  # the centre: one step from 0
    np.testing.assert_allclose(forecast.samples, np.broadcast_to(future, (samples, *future.shape)), atol=1e-4)
    assert np.abs(forecast.covariances).max() < 1e-7


def test_the_loss_decreases_on_a_small_synthetic_batch() -> None:
    generator = torch.Generator().manual_seed(1)
    condition = torch.randn((256, 64), generator=generator)
    mixing = torch.randn((64, 2 * HORIZON), generator=generator) / 8.0
    residual = condition @ mixing + 0.05 * torch.randn((256, 2 * HORIZON), generator=generator)
    data = Targets(condition, residual)
    model = predictor(hidden=64)
    trainer = FlowTrainer(model.net, data, data, seed=0,
                          config=FlowTrainingConfig(batch_size=64, learning_rate=3e-3, max_steps=300, eval_every=100,
                                                    max_minutes=None))
    before = trainer.validation_loss()
    log = trainer.fit()
    after = trainer.validation_loss()
    assert after < 0.5 * before, (before, after)
    assert log['steps'] == 300 and log['final_train_loss'] < log['first_train_loss']
    assert after == pytest.approx(log['best_val_loss'])  # the best state is kept


def test_targets_are_the_ego_residuals_of_fully_known_futures() -> None:
    model = predictor(base='cvm')
    windows = Windows(scenes(2), 5, HORIZON)
    rows = windows.spread(10)
    data = targets(model.net, windows, rows)
    assert data.condition.shape[1] == model.net.encoder.config.head_hidden
    assert data.residual.shape[1] == 2 * HORIZON and len(data.residual) == len(data.condition) > 0
    # standardise inverts decode: the residual of the first window's first agent decodes to its true future
    past, future, robot = windows.window(int(rows[0]))
    single = History(past, DT, robot)
    with torch.inference_mode():
        conditioned = model._conditioned(single)
        x1 = model.net.standardise(torch.as_tensor(future, dtype=torch.float32), conditioned)
        decoded = model.net.decode(x1, conditioned)
    np.testing.assert_allclose(decoded.numpy(), future, atol=1e-5)
    expected = (x1[0] * model.net.scale + model.net.offset).numpy()
    np.testing.assert_allclose(data.residual[0].numpy(), expected, atol=1e-5)


def test_train_save_and_load_predictor_round_trip(tmp_path) -> None:
    """A tiny run: card fields, the Predictor protocol, ``load_predictor('gat_flow')`` gives the same forecasts."""
    config, state = encoder()
    encoder_card = {'dt': DT, 'network': config.to_dict()}
    windows = Windows(scenes(3), 5, HORIZON)
    training = FlowTrainingConfig(train_windows=40, val_windows=10, batch_size=32, max_steps=40, eval_every=20,
                                  max_minutes=None)
    trained, card = train_flow(windows, windows, 0, encoder_card, state, training,
                               FlowConfig(horizon=HORIZON, hidden=32, layers=2, num_samples=6), progress=False)
    typed: Predictor = trained
    assert typed.name == ModelName.GAT_FLOW and ModelName.parse(typed.name).stochastic
    assert card['model'] == 'gat_flow' and card['provenance']['steps'] == 40 and card['provenance']['threads'] == 1
    assert card['metrics']['validation']['samples'] == 6 and card['parameters'] > 0
    save_flow(trained, card, tmp_path)
    assert json.loads((tmp_path / 'gat_flow.json').read_text())['flow']['horizon'] == HORIZON
    loaded = load_predictor('gat_flow', tmp_path, dt=DT)
    assert isinstance(loaded, FlowPredictor)
    assert loaded.temperature == trained.temperature == card['flow']['temperature']  # fitted, then stored
    assert f"{card['flow']['temperature']:.4f}" in card['log']['temperatures_tried']
    first, second = (p.predict(history(), HORIZON, num_samples=6, seed=5) for p in (trained, loaded))
    np.testing.assert_array_equal(first.samples, second.samples)
    np.testing.assert_array_equal(first.means, second.means)
    with pytest.raises(ValueError, match='dt'):
        load_predictor('gat_flow', tmp_path, dt=0.4)
    # the same seed and steps give bit-identical weights (the card's reproducibility)
    _, again_card = train_flow(windows, windows, 0, encoder_card, state, training,
                                   FlowConfig(horizon=HORIZON, hidden=32, layers=2, num_samples=6), progress=False)
    assert again_card['provenance']['weights_sha256'] == card['provenance']['weights_sha256']


def test_scores_and_verdicts() -> None:
    """Scores through the protocol on the same windows and seeds; which value is better is computed."""
    windows = Windows(scenes(2), 5, HORIZON)
    rows = windows.spread(12)
    model = predictor()
    result = score(model, windows, rows, (0.3, 0.6), num_samples=8, seed=1)
    assert set(result.steps) == {'0.3s', '0.6s'} and result.windows == len(rows) and result.pedestrians > 0
    few = score(model, windows, rows, (0.3, 0.6), num_samples=2, seed=1)  # the first 2 of the same draws
    assert result.best_ade <= few.best_ade and result.best_fde <= few.best_fde and result.ade == few.ade
    assert 0.0 <= result.steps['0.6s'].coverage[1] <= result.steps['0.6s'].coverage[3] <= 1.0
    assert np.isfinite(result.value('nll', '0.6s')) and result.value('coverage_2', '0.6s') >= 0.0
    assert score(model, windows, rows, (0.3, 0.6), num_samples=8, seed=1) == result  # seeded per window
    assert better('ade', 0.2, 0.3) == 0 and better('nll', 1.0, 0.5) == 1 and better('ade', 0.2, 0.2) == -1
    assert better('coverage_1', 0.40, 0.30) == 0 and better('coverage_2', 0.95, 0.85) == 1
    assert better('coverage_1', float('nan'), 0.3) == -1
    with pytest.raises(ValueError):
        better('speed', 1.0, 2.0)
    step = result.steps['0.6s']
    met = calibrated(step)
    assert met == {k: abs(step.coverage[k] - {1: 0.3935, 2: 0.8647, 3: 0.9889}[k]) <= 0.03 for k in (1, 2, 3)}


def test_the_forecast_service_serves_gat_flow_by_name(tmp_path) -> None:
    """``make_predictor('gat_flow', DIR)`` as the predictor node builds it; the service forecasts with it, with
    sampled covariances, and its mean-only path (a node short of time) gives the same centre."""
    from dynoslam_predictor.service import ForecastService, ServiceConfig, make_predictor

    model = predictor()
    config, _ = encoder()
    save_flow(model, {'dt': DT, 'network': config.to_dict(), 'flow': model.net.config.to_dict(),
                      'num_samples': model.num_samples, 'model': 'gat_flow'}, tmp_path)
    service = ForecastService(make_predictor('gat_flow', tmp_path, DT), ServiceConfig(horizon=HORIZON, num_samples=8))
    assert service.stochastic
    assert {m for m in ModelName if m.stochastic} == {'mlp_stochastic', 'gat_stochastic', 'gat_flow'}
    past = history()
    used, forecasts, warnings = service.forecast(list(range(4)), past)
    assert used == 'gat_flow' and not warnings and len(forecasts) == 4
    assert all(np.linalg.eigvalsh(f.covariances).min() > 0 for f in forecasts)
    _, mean_only, _ = service.forecast(list(range(4)), past, mean_only=True)
    np.testing.assert_allclose(mean_only[1].means, forecasts[1].means)


def test_the_comparison_page_counts_the_better_rows() -> None:
    from dynoslam_predictor.scoring import SampleScores, StepResult
    from dynoslam_tools.commands.compare import ROWS, calibration_lines, table

    def result(name: str, ade: float, coverage: dict[int, float]) -> SampleScores:
        step = StepResult(10, 0.5, coverage, 1.0, 0.3)
        return SampleScores(name, 5, 10, 20, ade, 1.0, 0.2, 0.4, ade, {'1.0s': step, '2.0s': step})

    first = result('gat_stochastic', 0.30, {1: 0.55, 2: 0.88, 3: 0.97})
    second = result('gat_flow', 0.25, {1: 0.40, 2: 0.80, 3: 0.99})
    rows, wins = table([first, second])
    assert len(rows) == len(ROWS) + 3
    assert rows[2].endswith('| `gat_flow` |')  # ADE 0.25 < 0.30
    # per time: ADE aside, the flow wins 1 sigma and 3 sigma (closer to 39.3 / 98.9 %), the GAT 2 sigma (88 vs 80);
    # FDE, best of N, RMSE, NLL and energy are equal (ties)
    assert wins == {'gat_stochastic': 2, 'gat_flow': 1 + 2 * 2}
    lines = calibration_lines([first, second])
    assert 'met (88.0 %)' in lines[2] and 'not met (55.0 %)' in lines[2] and 'met (40.0 %)' in lines[4]


def test_the_temperature_scales_the_prior_and_is_fitted_from_the_grid() -> None:
    """With a zero field the samples are the decoded prior draws: temperature 2 gives 4x the covariance; the fit
    returns a tried power of 2 and leaves the predictor's own temperature as it was."""
    from dynoslam_predictor.flow import TEMPERATURE_EXPONENTS, calibrate_temperature

    model = predictor()
    model.net.velocity = lambda x, t, c: torch.zeros_like(x)
    one = model.predict(history(), HORIZON, num_samples=8, seed=4)
    model.temperature = 2.0
    two = model.predict(history(), HORIZON, num_samples=8, seed=4)
    np.testing.assert_allclose(two.covariances, 4.0 * one.covariances, rtol=1e-4, atol=1e-10)
    np.testing.assert_array_equal(two.means, one.means)
    model.temperature = 1.0
    windows = Windows(scenes(2), 5, HORIZON)
    best, tried = calibrate_temperature(model, windows, windows.spread(8), (0.3, 0.6), seed=0)
    assert model.temperature == 1.0 and best in tried and len(tried) == len(TEMPERATURE_EXPONENTS) + 4
    assert tried[best] == min(tried.values())


def test_the_predictor_s_numpy_base_rollout_matches_the_training_one() -> None:
    """Training rolls the base out with ``network.rollout`` (torch), the predictor with the GAT's numpy engine: the
    same trajectory to float precision, so the residuals mean the same at training and at inference."""
    from dynoslam_predictor.features import state_from_positions
    from dynoslam_predictor.models import history_past

    model, past = predictor(base='gat'), history(6)
    with torch.inference_mode():
        served = model._conditioned(past)
        state = state_from_positions(history_past(past, 5)[None], past.robot[None, -2:], DT)
        trained = model.net.condition(state, DT)
    assert torch.abs(served.base).max() > 0.1  # a moving base, not zeros
    np.testing.assert_allclose(served.base.numpy(), trained.base.numpy(), atol=1e-5)
    np.testing.assert_array_equal(served.condition.numpy(), trained.condition.numpy())


def test_card_check_re_runs_a_flow_card_from_its_encoder_init(tmp_path) -> None:
    """``dynoslam card check``'s command for a gat_flow card: ``--init`` holds the encoder (gat.pt), whose hash
    is compared with the card's ``data.encoder``; ``card metrics`` refuses the card."""
    from dynoslam_predictor.provenance import weights_sha256
    from dynoslam_tools.commands.card import _rerun_command, recompute_metrics
    from dynoslam_tools.overrides import UsageError

    config, state = encoder()
    torch.save(state, tmp_path / 'gat.pt')
    card = {'model': 'gat_flow', 'data': {'encoder': {'weights_sha256': weights_sha256(state)}},
            'provenance': {'reproduce': ['train', '--model', 'gat_flow', '--data', '{data}', '--init', 'somewhere']}}
    args = argparse.Namespace(data=Path('/data'), init=tmp_path)
    argv, notes = _rerun_command(card, args, tmp_path / 'out')
    assert argv[:6] == ['train', '--model', 'gat_flow', '--data', '/data', '--init'] and argv[6] == str(tmp_path)
    assert argv[-3:] == ['--out', str(tmp_path / 'out'), '--no-progress'] and notes == []
    card['data']['encoder']['weights_sha256'] = 'another'
    assert _rerun_command(card, args, tmp_path / 'out')[1]  # a note: not the encoder the card was trained on
    model = predictor()
    save_flow(model, {**card, 'dt': DT, 'network': config.to_dict(), 'flow': model.net.config.to_dict(),
                      'num_samples': 8, 'metrics': {}}, tmp_path)
    with pytest.raises(UsageError, match='card check'):
        recompute_metrics(tmp_path / 'gat_flow.json', argparse.Namespace(data=Path('/data')), None)
