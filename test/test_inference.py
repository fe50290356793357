"""The inference rollouts compute what ``network.rollout`` computes: numpy (the deterministic forecast) to float32
rounding, the lean torch one (every Monte-Carlo forecast) bitwise."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dynoslam_experiments.bench_predictor import synthetic_history
from dynoslam_predictor.features import FeatureConfig, state_from_positions
from dynoslam_predictor.inference import NumpyRollout, TorchRollout, lean_rollout
from dynoslam_predictor.models import forecast_from_samples, history_past, load_predictor
from dynoslam_predictor.network import MotionNet, NetConfig, noise_with_silent_first, rollout
from dynoslam_predictor.service import walking_history

torch.set_num_threads(1)


def both(net: MotionNet, past: np.ndarray, robot: np.ndarray | None, copies: int) -> tuple[np.ndarray, np.ndarray]:
    """(torch, numpy) rollouts of 12 steps of ``copies`` noisy copies of the scene (the first noise-free)."""
    noise = noise_with_silent_first(12, 1, copies, past.shape[1], torch.Generator().manual_seed(3))
    with torch.inference_mode():
        reference = rollout(net, state_from_positions(past, robot, 0.1).repeated(copies), 12, 0.1, noise, 0.8)
    engine = NumpyRollout(net)
    repeat = [None if a is None else np.repeat(a, copies, axis=0) for a in (past, robot)]
    return reference.numpy(), engine(engine.state(*repeat, 0.1), 12, 0.1, noise.numpy(), 0.8)


@pytest.mark.parametrize('name', ['gat', 'mlp'])
def test_numpy_rollout_matches_torch_on_the_shipped_weights(name: str) -> None:
    history = walking_history(7, 6, 0.1)
    history.positions[:2, :3] = np.nan  # two late starters
    net = load_predictor(name).net
    past = history_past(history, net.config.features.history)[None]
    reference, result = both(net, past, history.robot[None, -2:], 5)
    assert result.shape == reference.shape == (5, 7, 12, 2)
    np.testing.assert_allclose(result, reference, atol=1e-3)  # float32 rounding, fed back through 12 steps
    reference, result = both(net, past, None, 1)  # no robot, noise-free
    np.testing.assert_allclose(result, reference, atol=1e-4)


@pytest.mark.parametrize('relative, ego', [(False, True), (True, False)])
def test_numpy_rollout_matches_torch_in_other_feature_configs(relative: bool, ego: bool) -> None:
    torch.manual_seed(0)
    net = MotionNet(NetConfig(features=FeatureConfig(relative_neighbours=relative, ego_frame=ego))).eval()
    for parameter in net.parameters():
        torch.nn.init.normal_(parameter, std=0.1)
    history = walking_history(5, 6, 0.1)
    reference, result = both(net, history_past(history, 5)[None], history.robot[None, -2:], 3)
    assert np.abs(reference).max() < 100.0  # a tame random network
    np.testing.assert_allclose(result, reference, atol=1e-3)


def reference_and_lean(
    net: MotionNet, past: np.ndarray, robot: np.ndarray | None, copies: int, horizon: int, noisy: bool = True,
    scripted: bool = True,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(``network.rollout``, ``TorchRollout``) of ``copies`` copies of every scene of ``past`` (G, A, H + 1, 2);
    ``scripted`` False runs the rollout's Python function instead of its TorchScript."""
    engine = TorchRollout(net)
    assert engine.scripted  # this torch compiles it
    if not scripted:
        engine.function = lean_rollout
    state = state_from_positions(past, robot, 0.1).repeated(copies)
    agents = state.present.shape[1]
    noise = None
    if noisy:
        noise = noise_with_silent_first(horizon, len(past), copies, agents, torch.Generator().manual_seed(5))
    with torch.inference_mode():
        return rollout(net, state, horizon, 0.1, noise, 0.8), engine(state, horizon, 0.1, noise, 0.8)


@pytest.mark.parametrize('name, scripted', [('gat', True), ('mlp', True), ('gat', False)])
def test_torch_rollout_is_bitwise_the_reference_on_the_shipped_weights(name: str, scripted: bool) -> None:
    net = load_predictor(name).net
    history = walking_history(15, 6, 0.1)  # on a 15 m line: pairs beyond the 5 m radius
    history.positions[:3, :3] = np.nan  # late starters
    past = history_past(history, net.config.features.history)[None]
    reference, lean = reference_and_lean(net, past, history.robot[None, -2:], 33, 20, scripted=scripted)
    assert lean.shape == (33, 15, 20, 2)  # the default forecast
    assert torch.equal(lean, reference)
    reference, lean = reference_and_lean(net, past, None, 3, 7, noisy=False, scripted=scripted)  # no robot, no noise
    assert torch.equal(lean, reference)
    scenes = np.repeat(past, 2, axis=0)
    scenes[1, 4, -2:] = np.nan  # a padding agent in the second scene only
    robots = np.stack([history.robot[-2:], np.full((2, 2), np.nan)])  # and no robot there
    reference, lean = reference_and_lean(net, scenes, robots, 4, 10, scripted=scripted)
    assert torch.equal(lean, reference)


@pytest.mark.parametrize('relative, ego, scripted', [(False, True, True), (True, False, True), (False, True, False)])
def test_torch_rollout_is_bitwise_the_reference_in_other_configs(relative: bool, ego: bool, scripted: bool) -> None:
    torch.manual_seed(0)
    net = MotionNet(NetConfig(features=FeatureConfig(relative_neighbours=relative, ego_frame=ego))).eval()
    for parameter in net.parameters():
        torch.nn.init.normal_(parameter, std=0.1)
    history = walking_history(9, 6, 0.1)
    past = history_past(history, 5)[None]
    reference, lean = reference_and_lean(net, past, history.robot[None, -2:], 5, 12, scripted=scripted)
    assert np.abs(reference.numpy()).max() < 100.0  # a tame random network
    assert torch.equal(lean, reference)


def test_the_stochastic_forecast_is_bitwise_the_reference_path() -> None:
    """The default forecast (15 pedestrians, 32 samples, 20 steps): mean and covariance as from the
    ``network.rollout`` path the predictor took before the lean rollout, same weights and seed."""
    predictor = load_predictor('gat_stochastic')
    history = synthetic_history(15, 5)
    forecast = predictor.predict(history, 20, 32, seed=11)
    past = history_past(history, predictor.net.config.features.history)
    state = state_from_positions(past[None], history.robot[None, -2:], predictor.dt).repeated(33)
    noise = noise_with_silent_first(20, 1, 33, 15, torch.Generator().manual_seed(11))
    with torch.inference_mode():
        rollouts = rollout(predictor.net, state, 20, predictor.dt, noise, predictor.noise_scale).double().numpy()
    expected = forecast_from_samples(rollouts[1:], rollouts[0])
    covariances = expected.covariances
    if predictor.calibration is not None:
        covariances = predictor.calibration.apply_to_forecast(past, history.robot, covariances)
    np.testing.assert_array_equal(forecast.means, expected.means)
    np.testing.assert_array_equal(forecast.covariances, covariances)
    np.testing.assert_array_equal(forecast.samples, expected.samples)
