"""The inference rollouts compute what ``network.rollout`` computes: numpy (the deterministic forecast) to float32
rounding, the lean torch one (every Monte-Carlo forecast) bitwise."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from dynoslam_experiments.bench_predictor import synthetic_history
from dynoslam_predictor.features import FeatureConfig, state_from_positions
from dynoslam_predictor.inference import (
    MIN_GROUPS_PER_WORKER,
    NumpyRollout,
    TorchRollout,
    lean_rollout,
    parallel_chunks,
)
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


def test_parallel_chunks_share_the_copies_only_where_each_share_is_worth_a_thread() -> None:
    assert parallel_chunks(33, 1) == [(0, 33)]
    assert parallel_chunks(33, 2) == [(0, 16), (16, 33)]  # the default forecast: 16 + 17 copies
    assert parallel_chunks(2 * MIN_GROUPS_PER_WORKER, 2) == [(0, MIN_GROUPS_PER_WORKER), (8, 16)]
    assert parallel_chunks(2 * MIN_GROUPS_PER_WORKER - 1, 2) == [(0, 15)]  # a share under 8 copies: one thread
    assert parallel_chunks(33, 8) == [(0, 8), (8, 16), (16, 25), (25, 33)]  # at most 33 // 8 shares
    for groups, workers in ((1, 2), (40, 3), (97, 5)):
        chunks = parallel_chunks(groups, workers)
        assert chunks[0][0] == 0 and chunks[-1][1] == groups
        assert all(a[1] == b[0] for a, b in itertools.pairwise(chunks))  # contiguous, in order
    with pytest.raises(ValueError, match='workers'):
        TorchRollout(load_predictor('gat').net, workers=0)


def test_two_workers_forecast_what_one_does_to_float_rounding() -> None:
    """The default forecast with its 33 scene copies on two threads: each thread's share is the same rollout of
    the same noise, so the means, samples and covariances agree with the one-thread forecast to float32
    rounding (a matrix product over fewer columns may round differently), and come back in the same order."""
    history = synthetic_history(15, 5)
    history.positions[:3, :4] = np.nan  # late starters, as in a crowd
    one, two = (load_predictor('gat_stochastic', workers=workers) for workers in (1, 2))
    assert two.torch_engine.workers == 2 and one.torch_engine.workers == 1
    expected, forecast = (predictor.predict(history, 20, 32, seed=4) for predictor in (one, two))
    # float32 rounding fed back through 20 steps of attention: ~3e-4 m at most on this scene
    np.testing.assert_allclose(forecast.samples, expected.samples, atol=2e-3)
    np.testing.assert_allclose(forecast.means, expected.means, atol=1e-4)
    np.testing.assert_allclose(forecast.covariances, expected.covariances, atol=1e-3)
    spread = np.abs(expected.samples - expected.means).max()
    assert spread > 0.1  # the samples differ from the mean: the noise reached both shares
    shares = two.predict(history, 20, 8, seed=4)  # 9 copies: one share, the caller's thread, bitwise
    np.testing.assert_array_equal(shares.samples, one.predict(history, 20, 8, seed=4).samples)
