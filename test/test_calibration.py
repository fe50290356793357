"""Covariance calibration: the math on synthetic errors with a known answer, the card round-trip, and that the
predictors apply it (numpy and torch rollout paths)."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from dynoslam_predictor.calibration import (
    CARD_FIELD,
    FEATURES,
    IDEAL,
    LEVELS,
    REGIONS_FIELD,
    CovarianceCalibration,
    FitConfig,
    ForecastErrors,
    Provenance,
    calibrated_covariances,
    components,
    coverage,
    energy_score,
    fit,
    fit_axes,
    from_card,
    gaussian_nll,
    mean_norm,
    reliability,
    squared_mahalanobis,
    write_to_card,
)
from dynoslam_predictor.models import WEIGHTS_DIR, forecast_from_samples, load_predictor
from dynoslam_predictor.service import walking_history

torch.set_num_threads(1)
STEPS, DT = 4, 0.1


def rotations(rng: np.random.Generator, count: int) -> np.ndarray:
    angle = rng.uniform(-np.pi, np.pi, count)
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # (n, 2, 2)


def synthetic(rng: np.random.Generator, count: int, major: float, minor: float, mixing: np.ndarray | None = None):
    """Forecast covariances V diag(l1, l2) V^T (random axes, l1 >= l2) for STEPS steps and errors drawn from
    V diag(major l1, minor l2) V^T, times sqrt(mixing) per forecast (a scale mixture) if given."""
    rotation = rotations(rng, count)
    large = rng.uniform(0.05, 0.5, count) ** 2
    small = large * rng.uniform(0.1, 0.9, count)
    covariances = np.einsum('nij,nj,nkj->nik', rotation, np.stack([large, small], -1), rotation)
    z = rng.standard_normal((count, STEPS, 2))
    whitened = z * np.sqrt(np.array([major, minor]))
    if mixing is not None:
        whitened *= np.sqrt(mixing)[:, None, None]
    scaled = whitened * np.sqrt(np.stack([large, small], -1))[:, None]
    errors = np.einsum('nij,ntj->nti', rotation, scaled)
    return errors, np.repeat(covariances[:, None], STEPS, axis=1)


def pasts(rng: np.random.Generator, count: int) -> np.ndarray:
    """Straight tracks walking at 1 m/s (H = 5)."""
    heading = rng.uniform(-np.pi, np.pi, count)
    velocity = np.stack([np.cos(heading), np.sin(heading)], -1)
    return velocity[:, None] * DT * np.arange(6)[None, :, None]


def test_student_t_errors_with_a_scale_revealed_by_the_context_are_calibrated_at_every_level() -> None:
    rng = np.random.default_rng(0)
    count, dof = 8000, 3.0
    # multivariate Student-t: a Gaussian times sqrt(dof / chi2(dof)); the mixing scale is what the forecast's
    # context (here the nearest-neighbour distance, as nearest = exp(log w)) reveals, as in a crowd
    mixing = dof / rng.chisquare(dof, count)
    errors, covariances = synthetic(rng, count, 1.0, 1.0, mixing)
    before = coverage(squared_mahalanobis(errors[:, 1], covariances[:, 1]))
    assert before[3] < IDEAL[3] - 0.05  # heavy tails
    nearest = np.exp(0.5 * np.log(mixing)) - 0.3  # log(nearest + 0.3) = log sqrt(w)
    data = ForecastErrors(errors, covariances, DT, 32, 'synthetic', pasts(rng, count), nearest)
    calibration = fit(data)
    after = calibrated_covariances(data, calibration)
    test_rng = np.random.default_rng(1)
    test_mixing = dof / test_rng.chisquare(dof, count)
    test_errors, test_cov = synthetic(test_rng, count, 1.0, 1.0, test_mixing)
    test = ForecastErrors(test_errors, test_cov, DT, 32, 'test', pasts(test_rng, count),
                          np.sqrt(test_mixing) - 0.3)
    test_after = calibrated_covariances(test, calibration)
    for step in range(STEPS):
        for d2 in (squared_mahalanobis(errors[:, step], after[:, step]),
                   squared_mahalanobis(test_errors[:, step], test_after[:, step])):
            for k, share in coverage(d2).items():
                assert abs(share - IDEAL[k]) < 0.015, (step, k, share)
    assert calibration.weights[:, FEATURES.index('log_nearest')] == pytest.approx(
        calibration.weights[0, 1], rel=0.1
    )


def test_student_t_errors_without_context_cannot_be_calibrated_at_every_level_by_one_gaussian() -> None:
    """The best per-step Gaussian scale of t(3) errors misses a level: the limit the pages state."""
    rng = np.random.default_rng(2)
    count, dof = 8000, 3.0
    mixing = dof / rng.chisquare(dof, count)
    errors, covariances = synthetic(rng, count, 1.0, 1.0, mixing)
    data = ForecastErrors(errors, covariances, DT, 32, 'synthetic')  # no past: no context
    calibration = fit(data)
    assert not calibration.uses_context
    d2 = squared_mahalanobis(errors[:, 0], calibrated_covariances(data, calibration)[:, 0])
    misses = {k: abs(share - IDEAL[k]) for k, share in coverage(d2).items()}
    # analytic: P(d2 <= r s) = 1 - (1 + r s / dof)^(-dof / 2); no s brings all three within 3 points
    grid = np.exp(np.linspace(-4, 4, 4001))
    best = min(max(abs(1 - (1 + k * k * s / dof) ** (-dof / 2) - IDEAL[k]) for k in LEVELS) for s in grid)
    assert best > 0.03
    assert max(misses.values()) >= best - 0.01


def test_anisotropic_gaussian_errors_recover_the_axis_factors() -> None:
    rng = np.random.default_rng(3)
    errors, covariances = synthetic(rng, 8000, 4.0, 0.25)
    data = ForecastErrors(errors, covariances, DT, 32, 'synthetic')
    calibration = fit(data, FitConfig(context=False))
    np.testing.assert_allclose(calibration.major, 4.0, rtol=0.08)
    np.testing.assert_allclose(calibration.minor, 0.25, rtol=0.08)
    d2 = squared_mahalanobis(errors, calibrated_covariances(data, calibration))
    for k, share in coverage(d2.ravel()).items():
        assert abs(share - IDEAL[k]) < 0.01


def test_apply_scales_the_eigenvalues_and_keeps_the_axes() -> None:
    rng = np.random.default_rng(4)
    _, covariances = synthetic(rng, 50, 1.0, 1.0)
    identity = CovarianceCalibration.identity(STEPS, DT)
    np.testing.assert_allclose(identity.apply(covariances), covariances, atol=1e-15)
    calibration = CovarianceCalibration(
        np.full(STEPS, 3.0), np.full(STEPS, 0.5), np.zeros((STEPS, 0)), np.zeros((STEPS, 0)), np.ones((STEPS, 0)),
        DT, (),
    )
    out = calibration.apply(covariances)
    before, vectors = np.linalg.eigh(covariances)
    after, after_vectors = np.linalg.eigh(out)
    np.testing.assert_allclose(after[..., 1], 3.0 * before[..., 1], rtol=1e-10)
    np.testing.assert_allclose(after[..., 0], 0.5 * before[..., 0], rtol=1e-10)
    np.testing.assert_allclose(np.abs(np.sum(vectors * after_vectors, axis=-2)), 1.0, atol=1e-8)
    longer = calibration.apply(np.repeat(covariances, 2, axis=1))  # steps past the last: the last's factors
    np.testing.assert_allclose(longer[:, STEPS:], out, rtol=1e-12)


def test_scores_of_a_calibrated_gaussian() -> None:
    rng = np.random.default_rng(5)
    errors = rng.standard_normal((20000, 2))
    covariances = np.broadcast_to(np.eye(2), (20000, 2, 2))
    d2 = squared_mahalanobis(errors, covariances)
    for k, share in coverage(d2).items():
        assert share == pytest.approx(IDEAL[k], abs=0.01)
    np.testing.assert_allclose(reliability(d2, np.array([0.2, 0.5, 0.9])), [0.2, 0.5, 0.9], atol=0.01)
    assert gaussian_nll(errors, covariances) == pytest.approx(1.0 + math.log(2 * math.pi), abs=0.02)
    # energy score of N(0, I) against its own draws: E|X - Y| - E|X - X'| / 2 = sqrt(pi) / 2 (2-D)
    assert energy_score(errors, covariances) == pytest.approx(math.sqrt(math.pi) / 2, abs=0.03)
    assert energy_score(errors, 0.25 * covariances) > energy_score(errors, covariances)
    # E|N(0, diag(l1, l2))| against a large Monte-Carlo
    y = rng.standard_normal((200000, 2)) * np.sqrt([4.0, 0.25])
    assert mean_norm(np.array([4.0]), np.array([0.25]))[0] == pytest.approx(np.linalg.norm(y, axis=1).mean(), rel=0.01)
    assert mean_norm(np.array([1.0]), np.array([1.0]))[0] == pytest.approx(math.sqrt(math.pi / 2), rel=1e-9)


def test_components_are_the_whitened_errors_along_the_axes() -> None:
    covariances = np.array([[[4.0, 0.0], [0.0, 1.0]], [[1.0, 0.0], [0.0, 9.0]]])
    errors = np.array([[2.0, 1.0], [3.0, 3.0]])
    along, across = components(errors, covariances)
    np.testing.assert_allclose(along, [1.0, 1.0])
    np.testing.assert_allclose(across, [1.0, 9.0])
    assert fit_axes(np.ones(10), np.ones(10))[0] > 0.0


def fitted(rng: np.random.Generator) -> CovarianceCalibration:
    mixing = np.exp(rng.normal(0.0, 0.5, 2000))
    errors, covariances = synthetic(rng, 2000, 2.0, 0.5, mixing)
    data = ForecastErrors(errors, covariances, DT, 32, 'synthetic', pasts(rng, 2000), np.sqrt(mixing))
    provenance = Provenance('synthetic', '0-1', 'test', None, 32, 2000)
    return fit(data, provenance=provenance)


def test_card_round_trip(tmp_path: Path) -> None:
    calibration = fitted(np.random.default_rng(6))
    again = CovarianceCalibration.from_dict(json.loads(json.dumps(calibration.to_dict())))
    for name in ('major', 'minor', 'weights', 'mean', 'std'):
        np.testing.assert_array_equal(getattr(again, name), getattr(calibration, name))
    assert again.provenance == calibration.provenance and again.features == FEATURES
    for stem in ('gat.json', 'gat.pt'):
        shutil.copy(WEIGHTS_DIR / stem, tmp_path / stem)
    original = json.loads((tmp_path / 'gat.json').read_text())
    original.pop(CARD_FIELD, None)
    original.pop(REGIONS_FIELD, None)  # the shipped card's regions are of the raw covariance
    (tmp_path / 'gat.json').write_text(json.dumps(original))
    write_to_card(tmp_path / 'gat.json', calibration)
    card = json.loads((tmp_path / 'gat.json').read_text())
    assert {k: v for k, v in card.items() if k != CARD_FIELD} == original  # nothing else changed
    assert from_card(card).provenance == calibration.provenance
    assert load_predictor('gat_stochastic', tmp_path).calibration is not None
    assert load_predictor('gat', tmp_path).calibration is None  # deterministic: no covariance to calibrate
    with pytest.raises(ValueError, match='format'):
        CovarianceCalibration.from_dict({**calibration.to_dict(), 'format': 99})


@pytest.mark.parametrize('samples', [16, 32])  # a degraded forecast, the full one
def test_the_stochastic_predictor_publishes_the_calibrated_covariance(samples: int, tmp_path: Path) -> None:
    history = walking_history(6, 6, DT)
    history.positions[:2, :3] = np.nan
    predictor = load_predictor('gat_stochastic', tmp_path if False else None)
    predictor.calibration = None
    raw = predictor.predict(history, 20, samples, seed=7)
    calibration = fitted(np.random.default_rng(8))
    predictor.calibration = calibration
    calibrated = predictor.predict(history, 20, samples, seed=7)
    np.testing.assert_array_equal(calibrated.means, raw.means)
    np.testing.assert_array_equal(calibrated.samples, raw.samples)
    from dynoslam_predictor.models import history_past

    expected = calibration.apply_to_forecast(history_past(history, 5), history.robot, raw.covariances)
    np.testing.assert_allclose(calibrated.covariances, expected, rtol=1e-12)
    assert not np.allclose(calibrated.covariances, raw.covariances)
    reference = forecast_from_samples(raw.samples, raw.means)
    np.testing.assert_allclose(raw.covariances, reference.covariances)


def test_radius_shape_and_verdicts_of_the_report() -> None:
    from dynoslam_experiments.calibration_report import evaluate, goal_lines, radius_shape

    rng = np.random.default_rng(9)
    identity = np.broadcast_to(np.eye(2), (20000, 2, 2))
    gaussian = radius_shape(squared_mahalanobis(rng.standard_normal((20000, 2)), identity))
    assert gaussian.ratios == pytest.approx((4.0, 9.0), rel=0.06) and gaussian.attainable < 0.01
    mixing = 3.0 / rng.chisquare(3.0, 20000)
    errors, covariances = synthetic(rng, 20000, 1.0, 1.0, mixing)
    heavy = radius_shape(squared_mahalanobis(errors[:, 0], covariances[:, 0]))
    assert heavy.ratios[1] > 12.0 and heavy.attainable > 0.03
    calibrated = ForecastErrors(*synthetic(rng, 5000, 1.0, 1.0), DT, 32, 'gaussian')
    result = evaluate('gaussian', calibrated, CovarianceCalibration.identity(STEPS, DT), {'0.2s': 2})
    assert all(result.horizons[0].met().values())
    assert all(line.endswith('**met**') for line in goal_lines(result))
    off = CovarianceCalibration(np.full(STEPS, 4.0), np.full(STEPS, 4.0), np.zeros((STEPS, 0)),
                                np.zeros((STEPS, 0)), np.ones((STEPS, 0)), DT, ())
    result = evaluate('too wide', calibrated, off, {'0.2s': 2})
    assert not result.horizons[0].met()[1] and '**not met**' in goal_lines(result)[0]


def test_the_calibrate_command_records_a_reproducible_command_and_maps_methods(monkeypatch) -> None:
    from dynoslam_tools.commands import calibrate

    monkeypatch.setattr('sys.argv', ['dynoslam', 'calibrate', '--data', 'sim', '--cache', '/elsewhere', '--save'])
    assert calibrate._command(None) == 'dynoslam calibrate --data sim --save'  # the cache changes nothing
    assert calibrate._seed_range('1980-1983') == [1980, 1981, 1982, 1983]
    assert calibrate.METHODS[0] == 'none' and calibrate.fit_method(None, 'none') is None  # nothing is fitted
    configs = {method: calibrate.fit_config(method) for method in calibrate.METHODS[1:]}
    assert [(c.axes, c.context) for c in configs.values()] == [(False, False), (True, False), (False, True),
                                                                (True, True)]


def test_cached_ethucy_errors_are_keyed_by_the_model_and_its_weights(tmp_path) -> None:
    """The ETH/UCY ``--cache`` files of the stochastic GAT are not the flow's (a run of the flow once read them)."""
    from dynoslam_tools.commands.calibrate import ethucy_cache_path

    gat = ethucy_cache_path(tmp_path, 'gat_stochastic', 'ETH', 'val', 32, 2)
    assert gat == ethucy_cache_path(tmp_path, 'gat_stochastic', 'ETH', 'val', 32, 2) and gat.parent.name == 'ethucy'
    others = {ethucy_cache_path(tmp_path, 'gat_flow', 'ETH', 'val', 32, 2),
              ethucy_cache_path(tmp_path, 'gat_stochastic', 'HOTEL', 'val', 32, 2),
              ethucy_cache_path(tmp_path, 'gat_stochastic', 'ETH', 'test', 32, 2),
              ethucy_cache_path(tmp_path, 'gat_stochastic', 'ETH', 'val', 16, 2),
              ethucy_cache_path(tmp_path, 'gat_stochastic', 'ETH', 'val', 32, 1)}
    assert gat not in others and len(others) == 5


def test_cached_forecast_errors_are_keyed_by_the_weights(tmp_path) -> None:
    """``--cache`` files of other weights (or another backend: ``estimated.code_fingerprint``) are not reused."""
    from dynoslam_experiments import forecast_calibration

    (tmp_path / 'gat.pt').write_bytes(b'other weights')
    shipped = forecast_calibration._cache_key('gat_stochastic', None)
    assert forecast_calibration._cache_key('gat_stochastic', None) == shipped and len(shipped) == 12
    assert forecast_calibration._cache_key('gat_stochastic', tmp_path) != shipped
